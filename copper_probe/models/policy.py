"""The top-level Copper-Policy module and the extraction of z_t, v_t and the read attention.

Attribute names are the released checkpoint's top-level keys (REFERENCE.md section 3),
so ``CopperPolicy(cfg).state_dict()`` has exactly the released key tree (without the
``dit.*`` aliases of ``mot.*``, which the checkpoint reader folds in). A policy can be
built with only some of its parts: extraction needs neither the MoT nor the action
heads, which are most of the 4 GB.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.compactor import QUERY_TYPE_H, Compactor, band_layout
from copper_probe.models.config import PolicyConfig
from copper_probe.models.dino import CurrentFrameEncoder
from copper_probe.models.flow import TokenLayout
from copper_probe.models.mot import MoTConfig, TwoExpertTransformer
from copper_probe.models.sampler import GridSampler

if TYPE_CHECKING:  # the MoT and decoder modules are imported only when built
    from copper_probe.models.flow import TokenLayout
    from copper_probe.models.mot import MoTConfig

logger = logging.getLogger(__name__)

WORLD_PARTS = ("compactor", "compact_anchor_proj", "compact_hidden_query_embed")
FUTURE_PARTS = ("compactor_ema", "compact_future_in", "compact_future_head")
VISION_PARTS = ("current_spatial_dino_encoder", "abstract_grid_sampler")
DECODER_PARTS = (
    "mot", "video_context_proj", "action_context_proj", "video_time_mlp", "action_time_mlp",
    "action_in", "action_type_embed", "action_head", "context_proprio_in",
)  # fmt: skip
BUFFER_PARTS = ("_dino_spatial_mean", "_dino_spatial_scale")
ALL_PARTS = WORLD_PARTS + FUTURE_PARTS + VISION_PARTS + DECODER_PARTS + BUFFER_PARTS

# What each task builds and loads; the variant may have fewer of them.
TASK_PARTS: dict[str, tuple[str, ...]] = {
    "extract": WORLD_PARTS + VISION_PARTS + BUFFER_PARTS,
    "act": WORLD_PARTS + VISION_PARTS + DECODER_PARTS + BUFFER_PARTS,
    "all": ALL_PARTS,
}


def variant_parts(cfg: PolicyConfig) -> tuple[str, ...]:
    """The top-level parts a model of this variant has, in ``ALL_PARTS`` order."""
    have = set(DECODER_PARTS + BUFFER_PARTS)
    if cfg.use_world:
        have |= set(WORLD_PARTS)
    if cfg.use_future:
        have |= set(FUTURE_PARTS)
    if cfg.use_vision:
        have |= set(VISION_PARTS)
    return tuple(p for p in ALL_PARTS if p in have)


def part_of(key: str) -> str:
    """The top-level part a state-dict key belongs to."""
    return key.split(".", 1)[0]


def _mot_config(cfg: PolicyConfig) -> MoTConfig:
    return MoTConfig(
        hidden_dim=cfg.hidden_dim,
        num_layers=cfg.num_layers,
        num_heads=cfg.num_heads,
        head_dim=cfg.head_dim,
        video_ffn_dim=cfg.video_ffn_dim,
        action_ffn_dim=cfg.action_ffn_dim,
        eps=cfg.eps,
    )


@dataclass(frozen=True)
class Encoded:
    """What one batch of observations gives the analysis (None where the variant lacks it)."""

    z: torch.Tensor | None  # z_t [B, K, d]: online compactor output after norm_output
    v: torch.Tensor | None  # v_t [B, |v_t|, d_v]: grid-sampler tokens
    coords: torch.Tensor | None  # sampler points, x = column, y = row in [-1, 1]: [B,T,2] or [B,V,T,2]
    attn: torch.Tensor | None  # final read block's probabilities [B, H, K, N] (when asked for)
    source_keys: torch.Tensor | None  # k_p for m^V: sampled_visual_proj(DINO patch p) [B, N, d_v]
    anchor: torch.Tensor | None  # MoT current tokens [z_proj | v] [B, K + |v_t|, d_v]


class CopperPolicy(nn.Module):
    """Copper-Policy with the released attribute names.

    Args:
        cfg: the model config.
        parts: the top-level parts to build (default: all that the variant has);
            parts outside it are None, so a loader can materialise only what a task needs.
    """

    def __init__(self, cfg: PolicyConfig, parts: Collection[str] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        unknown = set(parts or ()) - set(ALL_PARTS)
        if unknown:
            raise UserInputError(f"unknown policy parts {sorted(unknown)}; expected some of {list(ALL_PARTS)}")
        have = variant_parts(cfg)
        build = [p for p in have if parts is None or p in parts]
        self.built_parts = tuple(build)
        d, h, k = cfg.compact_dim, cfg.hidden_dim, cfg.num_queries

        def want(name: str) -> bool:
            return name in build

        self.compactor = Compactor(cfg) if want("compactor") else None
        if want("compactor_ema"):
            # The EMA target of joint-embedding prediction: frozen, unused at inference.
            self.compactor_ema = Compactor(cfg).requires_grad_(False)
        else:
            self.compactor_ema = None
        self.compact_anchor_proj = nn.Linear(d, h) if want("compact_anchor_proj") else None
        self.compact_hidden_query_embed = (
            nn.Parameter(torch.randn(1, k, h) * 0.02) if want("compact_hidden_query_embed") else None
        )
        self.compact_future_in = nn.Linear(d, h) if want("compact_future_in") else None
        self.compact_future_head = nn.Linear(h, d) if want("compact_future_head") else None
        self.current_spatial_dino_encoder = CurrentFrameEncoder(cfg) if want("current_spatial_dino_encoder") else None
        self.abstract_grid_sampler = GridSampler(cfg) if want("abstract_grid_sampler") else None
        if want("mot"):
            self.mot = TwoExpertTransformer(_mot_config(cfg))
        else:
            self.mot = None
        for stream in ("video", "action"):
            name = f"{stream}_context_proj"
            setattr(self, name, nn.Sequential(nn.Linear(cfg.text_dim, h), nn.GELU(), nn.Linear(h, h))
                    if want(name) else None)  # fmt: skip
            name = f"{stream}_time_mlp"
            setattr(self, name, nn.Sequential(nn.Linear(h, h), nn.SiLU(), nn.Linear(h, 6 * h))
                    if want(name) else None)  # fmt: skip
        self.action_in = nn.Linear(cfg.action_dim, h) if want("action_in") else None
        self.action_type_embed = nn.Parameter(torch.randn(1, 1, h) * 0.02) if want("action_type_embed") else None
        self.action_head = nn.Linear(h, cfg.action_dim) if want("action_head") else None
        # The state token is one text-width vector appended to the action stream's context.
        self.context_proprio_in = nn.Linear(cfg.proprio_dim, cfg.text_dim) if want("context_proprio_in") else None
        # (S - mean) / scale normalises world tokens before the compactor when mean is non-empty.
        self.register_buffer(
            "_dino_spatial_mean", torch.zeros(cfg.dino_spatial_mean_dim) if want("_dino_spatial_mean") else None
        )
        self.register_buffer("_dino_spatial_scale", torch.tensor(1.0) if want("_dino_spatial_scale") else None)

    def _need(self, *names: str, why: str) -> None:
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            have = set(variant_parts(self.cfg))
            absent = [n for n in missing if n not in have]
            if absent:
                raise UserInputError(
                    f"{why} needs {absent}, which the {self.cfg.variant!r} variant does not have; "
                    "use a checkpoint of a variant that has them"
                )
            raise UserInputError(
                f"{why} needs {missing}, which were not loaded; load the policy with task='extract' (or 'all')"
            )

    def normalize_world(self, world_tokens: torch.Tensor) -> torch.Tensor:
        """S [B, N, world_dim] -> (S - mean) / scale when the checkpoint carries a mean, else S."""
        mean = self._dino_spatial_mean
        if mean is None or mean.numel() == 0:
            return world_tokens
        return (world_tokens - mean.to(world_tokens.dtype)) / self._dino_spatial_scale.to(world_tokens.dtype)

    @torch.no_grad()
    def encode(
        self,
        views: Sequence[torch.Tensor] | None,
        world_tokens: torch.Tensor | None,
        text: torch.Tensor | None,
        text_mask: torch.Tensor | None,
        return_attn: bool = True,
    ) -> Encoded:
        """The representations of one batch of observations.

        Args:
            views: one [B, 3, H_v, W_v] tensor per camera (values in [-1, 1]), model order;
                may be None for a variant without current-frame vision.
            world_tokens: S [B, N, world_dim], the world encoder's patch tokens of all views.
            text: [B, L, text_dim] prompt embeddings; text_mask: [B, L] bool.
            return_attn: also compute the final read block's attention (explicit softmax).

        Returns:
            ``Encoded`` with z [B,K,d], v [B,|v_t|,d_v], coords, attn [B,H,K,N],
            source_keys [B,N,d_v] and the MoT current tokens.
        """
        cfg = self.cfg
        z = attn = z_proj = None
        if cfg.use_world:
            self._need("compactor", "compact_anchor_proj", "compact_hidden_query_embed", "_dino_spatial_mean",
                       why="z_t extraction")  # fmt: skip
            if world_tokens is None:
                raise UserInputError("z_t extraction needs the world-encoder tokens S [B, N, D]; got none")
            s = self.normalize_world(world_tokens)
            z, attn = self.compactor(s, text, text_mask, return_attn=return_attn)
            proj_dtype = self.compact_anchor_proj.weight.dtype  # z is float32 after a low-precision compactor
            z_proj = self.compact_anchor_proj(z.to(proj_dtype)) + self.compact_hidden_query_embed.to(proj_dtype)
        v = coords = keys = None
        if cfg.use_vision:
            self._need("current_spatial_dino_encoder", "abstract_grid_sampler", why="v_t extraction")
            if views is None:
                raise UserInputError("v_t extraction needs the camera views; got none")
            out = self.abstract_grid_sampler(self.current_spatial_dino_encoder(views))
            v, coords, keys = out.tokens, out.coords, out.source_keys
        pieces = [t for t in (z_proj, v) if t is not None]
        anchor = torch.cat([p.to(pieces[0].dtype) for p in pieces], dim=1)  # (B, K + |v_t|, d_v)
        return Encoded(z=z, v=v, coords=coords, attn=attn, source_keys=keys, anchor=anchor)


def z_rope_positions(cfg: PolicyConfig) -> tuple[tuple[int, int], ...]:
    """Canvas (row, col) of each compact token for RoPE: view origin + (2s, 0) for H, (0, 2s) for V."""

    lay = band_layout(cfg)
    out = []
    for typ, view, slot in zip(lay.type_ids, lay.view_ids, lay.slot_ids, strict=True):
        r0, c0 = cfg.view_origins[view]
        out.append((r0 + cfg.band_rows * slot, c0) if typ == QUERY_TYPE_H else (r0, c0 + cfg.band_cols * slot))
    return tuple(out)


def decoder_layout(cfg: PolicyConfig) -> TokenLayout:
    """The action decoder's ``TokenLayout`` for this config (the token budget's three groups)."""

    # RoPE frame of future step k is (k + 1) * a, as in the release and TokenLayout.frames: a, 2a, ..., N_f * a.
    future_frames = tuple(k * cfg.action_per_frame for k in range(1, cfg.num_future_steps + 1)) or None
    return TokenLayout(
        action_dim=cfg.action_dim,
        z_positions=z_rope_positions(cfg) if cfg.use_world else (),
        num_future_steps=max(cfg.num_future_steps, 1),
        action_per_frame=cfg.action_per_frame,
        horizon=cfg.action_horizon,
        num_v=max(cfg.num_current_tokens, 1),
        future_frames=future_frames,
        no_future=not cfg.use_future,
        no_vision=not cfg.use_vision,
        no_world=not cfg.use_world,
    )


def build_on_meta(cfg: PolicyConfig, parts: Collection[str] | None = None) -> CopperPolicy:
    """The policy with every tensor on the meta device (no memory, no init cost)."""
    with torch.device("meta"):
        return CopperPolicy(cfg, parts)


def expected_shapes(cfg: PolicyConfig) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the full state dict of this config (computed on the meta device)."""
    return {k: tuple(v.shape) for k, v in build_on_meta(cfg).state_dict().items()}
