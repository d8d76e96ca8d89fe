"""The abstract grid sampler: DINO patches -> v_t (REFERENCE.md sections 3 and 5).

A coordinate head reads the mean DINO patch and predicts T points in [-1, 1]
(x = column, y = row); the patch map is sampled there bilinearly
(``grid_sample``, align_corners=False, zero padding: +-1 are the map's outer edges
and patch j is centred at (2j+1)/W - 1), projected to the MoT width and given a
coordinate embedding. RoboTwin samples one stitched T-shaped canvas; LIBERO samples
each view with a shared head and view-type embeddings.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.config import PolicyConfig


@dataclass(frozen=True)
class SamplerOutput:
    """What the sampler gives the policy and the m^V attention map."""

    tokens: torch.Tensor  # v_t [B, |v_t|, hidden]
    coords: torch.Tensor  # [B, T, 2] (canvas) or [B, V, T, 2] (per view); x = column, y = row, in [-1, 1]
    source_keys: torch.Tensor  # k_p = sampled_visual_proj(DINO patch p): [B, N, hidden]


class GridSampler(nn.Module):
    """``abstract_grid_sampler``: coordinate head, bilinear sampling, projection, coordinate encoder."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        src, hid = cfg.dino.hidden_size, cfg.hidden_dim
        self.coord_head = nn.Sequential(
            nn.Linear(src, cfg.sampler_coord_hidden),
            nn.ReLU(),
            nn.Linear(cfg.sampler_coord_hidden, 2 * cfg.sampler_tokens),
            nn.Sigmoid(),
        )
        self.sampled_visual_proj = nn.Linear(src, hid)
        self.coord_encoder = nn.Sequential(
            nn.Linear(2, cfg.sampler_coord_embed_hidden), nn.ReLU(), nn.Linear(cfg.sampler_coord_embed_hidden, hid)
        )
        if not cfg.sampler_global_canvas:
            self.view_type_embed_for_coord = nn.Embedding(cfg.num_views, src)
            self.view_type_embed_for_token = nn.Embedding(cfg.num_views, hid)
            nn.init.zeros_(self.view_type_embed_for_coord.weight)
            nn.init.zeros_(self.view_type_embed_for_token.weight)

    def canvas(self, patches: torch.Tensor) -> torch.Tensor:
        """Place each view's patch map on the zero canvas: [B,N,C] -> [B,C,rows,cols]."""
        b, _, c = patches.shape
        rows, cols = self.cfg.canvas
        out = patches.new_zeros(b, c, rows, cols)
        for (gh, gw), off, (r0, c0) in zip(self.cfg.grids, self.cfg.view_patch_offsets, self.cfg.view_origins,
                                           strict=True):  # fmt: skip
            view = patches[:, off : off + gh * gw].reshape(b, gh, gw, c).permute(0, 3, 1, 2)  # (B, C, gh, gw)
            out[:, :, r0 : r0 + gh, c0 : c0 + gw] = view
        return out

    def _sample(self, feature_map: torch.Tensor, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feature_map [B,C,h,w], pooled [B,C] -> (raw samples [B,T,C], coords [B,T,2])."""
        b = pooled.shape[0]
        coords = self.coord_head(pooled).view(b, self.cfg.sampler_tokens, 2) * 2.0 - 1.0  # (B, T, 2)
        grid = coords.unsqueeze(1)  # (B, 1, T, 2): one output row of T points
        raw = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return raw.squeeze(2).transpose(1, 2), coords  # (B, T, C)

    def forward(self, patches: torch.Tensor) -> SamplerOutput:
        """patches: DINO patch tokens [B, N, C] of all views in camera order -> SamplerOutput."""
        cfg = self.cfg
        if patches.ndim != 3 or patches.shape[1:] != (cfg.num_patches, cfg.dino.hidden_size):
            raise UserInputError(
                f"grid sampler input has shape {tuple(patches.shape)}; expected [B, {cfg.num_patches}, "
                f"{cfg.dino.hidden_size}] (DINO patches of all views)"
            )
        b, _, c = patches.shape
        if cfg.sampler_global_canvas:
            raw, coords = self._sample(self.canvas(patches), patches.mean(dim=1))
            tokens = self.sampled_visual_proj(raw) + self.coord_encoder(coords)
        else:
            token_list, coord_list = [], []
            for view, ((gh, gw), off) in enumerate(zip(cfg.grids, cfg.view_patch_offsets, strict=True)):
                own = patches[:, off : off + gh * gw]  # (B, gh*gw, C)
                pooled = own.mean(dim=1) + self.view_type_embed_for_coord.weight[view].to(own.dtype)
                fmap = own.reshape(b, gh, gw, c).permute(0, 3, 1, 2)  # (B, C, gh, gw)
                raw, xy = self._sample(fmap, pooled)
                tok = self.sampled_visual_proj(raw) + self.coord_encoder(xy)
                token_list.append(tok + self.view_type_embed_for_token.weight[view].to(tok.dtype))
                coord_list.append(xy)
            tokens = torch.cat(token_list, dim=1)  # (B, V*T, hidden)
            coords = torch.stack(coord_list, dim=1)  # (B, V, T, 2)
        return SamplerOutput(tokens=tokens, coords=coords, source_keys=self.sampled_visual_proj(patches))
