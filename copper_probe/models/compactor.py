"""The online compactor C: world tokens + text -> z_t (REFERENCE.md sections 3 and 5).

K learned queries, one per 2-row (H) or 2-column (V) band of each view's patch grid,
read text-conditioned keys through four read blocks whose attention is confined to
the query's band by an additive 0/-inf bias. The final block's attention is the
paper's m^Z source; asking for it switches that block to an explicit softmax (SDPA
never materialises the probabilities), and both paths are tested equal.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.blocks import FeedForward, RMSNorm
from copper_probe.models.config import PolicyConfig

QUERY_TYPE_H = 0  # query_type_embed row of a horizontal-band query
QUERY_TYPE_V = 1  # ... of a vertical-band query
QUERY_TYPE_G = 2  # ... of a global query (the released layout has none)
LOW_PRECISION = (torch.bfloat16, torch.float16)
_MIXED = {"on": True}  # False inside pure_low_precision()


def _mixed(dtype: torch.dtype) -> bool:
    """Whether ``dtype`` gets the release's mixed-precision rules (float32 norms, softmax and residual)."""
    return _MIXED["on"] and dtype in LOW_PRECISION


@contextlib.contextmanager
def pure_low_precision() -> Iterator[None]:
    """Every op in the weights' dtype, no float32 islands: for comparing code line by line with another
    implementation run the same way (``verify --dtype bfloat16``), not for extraction."""
    previous = _MIXED["on"]
    _MIXED["on"] = False
    try:
        yield
    finally:
        _MIXED["on"] = previous


def layer_norm(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """``norm(x)``, in float32 (and returning float32) when x or the norm's weights are low precision.

    This is what CUDA autocast does to LayerNorm, and what the release's bf16 run gets; CPU
    autocast does not, so the toolkit states it here and both devices agree.
    """
    if not (_mixed(x.dtype) or _mixed(norm.weight.dtype)):
        return norm(x)
    weight = norm.weight.float() if norm.weight is not None else None
    bias = norm.bias.float() if norm.bias is not None else None
    return F.layer_norm(x.float(), norm.normalized_shape, weight, bias, norm.eps)


def low_precision_autocast(dtype: torch.dtype, device: torch.device) -> contextlib.AbstractContextManager[None]:
    """Autocast to ``dtype`` for low-precision weights (linear layers and matmuls in it); else nothing."""
    if not _mixed(dtype):
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, num_heads: int,
            bias: torch.Tensor | None, return_attn: bool) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
    """Multi-head attention of q [B,Q,D] over k, v [B,N,D] with an additive bias [B|1,1|H,Q,N].

    Returns (out [B,Q,D], probabilities [B,H,Q,N] or None). The explicit softmax runs
    only when the probabilities are asked for.
    """
    b, nq, d = q.shape
    nk = k.shape[1]
    hd = d // num_heads
    qh = q.view(b, nq, num_heads, hd).transpose(1, 2)  # (B, H, Q, hd)
    kh = k.view(b, nk, num_heads, hd).transpose(1, 2)  # (B, H, N, hd)
    vh = v.view(b, nk, num_heads, hd).transpose(1, 2)  # (B, H, N, hd)
    low = _mixed(q.dtype)
    if return_attn or low:
        logits = (qh @ kh.transpose(-2, -1)) * (hd**-0.5)  # (B, H, Q, N)
        if low:  # the release's autocast runs the softmax in float32 on low-precision logits
            logits = logits.float()
        if bias is not None:
            logits = logits + bias
        attn = logits.softmax(dim=-1)
        out = attn.to(vh.dtype) @ vh  # (B, H, Q, hd)
        if not return_attn:
            attn = None
    else:
        attn = None
        out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=bias)
    return out.transpose(1, 2).reshape(b, nq, d), attn  # (B, Q, D)


class CrossAttention(nn.Module):
    """q/k/v/o projections with RMSNorm on the full q and k width (before the head split)."""

    def __init__(self, dim: int, context_dim: int, num_heads: int, head_dim: int, eps: float) -> None:
        super().__init__()
        inner = num_heads * head_dim
        self.num_heads = num_heads
        self.q = nn.Linear(dim, inner)
        self.k = nn.Linear(context_dim, inner)
        self.v = nn.Linear(context_dim, inner)
        self.o = nn.Linear(inner, dim)
        self.norm_q = RMSNorm(inner, eps, gain_in_input_dtype=False)
        self.norm_k = RMSNorm(inner, eps, gain_in_input_dtype=False)

    def forward(self, x: torch.Tensor, keys: torch.Tensor, values: torch.Tensor,
                bias: torch.Tensor | None = None, return_attn: bool = False,
                ) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
        """x [B,Q,dim] reads keys/values [B,N,context_dim] -> (out [B,Q,dim], attn [B,H,Q,N] | None)."""
        q = self.norm_q(self.q(x))
        k = self.norm_k(self.k(keys))
        v = self.v(values)
        out, attn = _attend(q, k, v, self.num_heads, bias, return_attn)
        return self.o(out), attn


class ReadBlock(nn.Module):
    """q += read_attn(LN(q), keys, values, band bias); q += FFN(LN(q))."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, mlp_ratio: int, eps: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim, eps=eps)
        self.read_attn = CrossAttention(dim, dim, num_heads, head_dim, eps)
        self.norm_ffn = nn.LayerNorm(dim, eps=eps)
        self.ffn = FeedForward(dim, dim * mlp_ratio)

    def forward(self, q: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, bias: torch.Tensor,
                return_attn: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
        """q [B,K,d], keys/values [B,N,d], bias [1,1,K,N] -> (q [B,K,d], attn [B,H,K,N] | None)."""
        delta, attn = self.read_attn(layer_norm(self.norm_q, q), keys, values, bias, return_attn)
        q = q + delta
        q = q + self.ffn(layer_norm(self.norm_ffn, q))
        return q, attn


class LegacyPerceiver(nn.Module):
    """The released compactor's frozen Perceiver layers, kept only so the keys load.

    The release runs them when no text is given; this toolkit never does (a z_t
    without the task would silently be a different representation), so the module
    has parameters and no forward.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d = cfg.compact_dim
        self.layers = nn.ModuleList(
            nn.ModuleList([
                nn.LayerNorm(d, eps=cfg.eps),
                CrossAttention(d, cfg.world_dim, cfg.compact_heads, cfg.compact_head_dim, cfg.eps),
                nn.LayerNorm(d, eps=cfg.eps),
                FeedForward(d, d * cfg.compact_mlp_ratio),
            ])
            for _ in range(cfg.compact_depth)
        )  # fmt: skip


@dataclass(frozen=True)
class BandLayout:
    """Which patches each compact query reads, in query order."""

    type_ids: tuple[int, ...]  # QUERY_TYPE_H / QUERY_TYPE_V per query
    view_ids: tuple[int, ...]  # camera index per query
    slot_ids: tuple[int, ...]  # band index within its view and type
    visible: tuple[tuple[int, ...], ...]  # patch indices (into the N source tokens) per query
    num_patches: int  # N

    def visible_mask(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """[K, N] bool: True where query k may read patch n."""
        mask = torch.zeros(len(self.visible), self.num_patches, dtype=torch.bool, device=device)
        for k, cols in enumerate(self.visible):
            mask[k, list(cols)] = True
        return mask


def band_layout(cfg: PolicyConfig) -> BandLayout:
    """The released query order: per view, its H slots then its V slots.

    H slot s of a view reads rows band_rows*s .. band_rows*(s+1)-1 of that view; V slot
    s reads the same range of columns. Patch index = view offset + row * gw + col.
    """
    types, views, slots, visible = [], [], [], []
    for view, ((gh, gw), offset) in enumerate(zip(cfg.grids, cfg.view_patch_offsets, strict=True)):
        n_h, n_v = math.ceil(gh / cfg.band_rows), math.ceil(gw / cfg.band_cols)
        for s in range(n_h):
            rows = range(s * cfg.band_rows, min((s + 1) * cfg.band_rows, gh))
            types.append(QUERY_TYPE_H)
            views.append(view)
            slots.append(s)
            visible.append(tuple(offset + r * gw + c for r in rows for c in range(gw)))
        for s in range(n_v):
            cols = range(s * cfg.band_cols, min((s + 1) * cfg.band_cols, gw))
            types.append(QUERY_TYPE_V)
            views.append(view)
            slots.append(s)
            visible.append(tuple(offset + r * gw + c for r in range(gh) for c in cols))
    return BandLayout(tuple(types), tuple(views), tuple(slots), tuple(visible), cfg.num_patches)


def sinusoid(dim: int, position: torch.Tensor) -> torch.Tensor:
    """[cos | sin] embedding, frequencies exp(-ln(1e4) * i / (dim/2)): position [...] -> [..., dim] fp32."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=position.device) / half)
    angles = position.float().unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


class Compactor(nn.Module):
    """The task-conditioned online compactor; ``compactor_ema`` is a second instance."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d, k = cfg.compact_dim, cfg.num_queries
        self.cfg = cfg
        self.layout = band_layout(cfg)
        self.resampler = LegacyPerceiver(cfg)
        self.query_content = nn.Parameter(torch.zeros(1, k, d))
        self.query_type_embed = nn.Embedding(3, d)
        self.query_view_embed = nn.Embedding(cfg.num_views, d)
        self.norm_output = nn.LayerNorm(d, eps=cfg.eps)
        self.conditioning_patch_proj = nn.Linear(cfg.world_dim, d)
        self.conditioning_motivation_proj = nn.Linear(cfg.text_dim, d)
        self.conditioning_patch_to_motivation = CrossAttention(d, d, cfg.compact_heads, cfg.compact_head_dim, cfg.eps)
        # The released comparator width is max(4d, 1536); small trained variants may set their own.
        comparator = cfg.compact_comparator_dim or max(4 * d, 1536)
        self.conditioning_key_mlp = nn.Sequential(nn.Linear(3 * d, comparator), nn.GELU(), nn.Linear(comparator, d))
        self.conditioning_value_proj = nn.Linear(d, d)
        self.conditioning_read_blocks = nn.ModuleList(
            ReadBlock(d, cfg.compact_heads, cfg.compact_head_dim, cfg.compact_mlp_ratio, cfg.eps)
            for _ in range(cfg.compact_depth)
        )
        nn.init.normal_(self.query_content, std=0.02)
        nn.init.normal_(self.query_type_embed.weight, std=0.02)
        nn.init.normal_(self.query_view_embed.weight, std=0.02)

    def queries(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """The K initial queries [1,K,d]: content + type + view + sinusoid(2 * slot)."""
        lay = self.layout
        type_ids = torch.tensor(lay.type_ids, device=device)
        view_ids = torch.tensor(lay.view_ids, device=device)
        step = torch.tensor(
            [self.cfg.band_rows if t == QUERY_TYPE_H else self.cfg.band_cols for t in lay.type_ids], device=device
        )
        position = torch.tensor(lay.slot_ids, device=device) * step
        q = self.query_content.to(dtype)
        q = q + self.query_type_embed(type_ids).to(dtype).unsqueeze(0)
        q = q + sinusoid(self.cfg.compact_dim, position).to(dtype).unsqueeze(0)
        return q + self.query_view_embed(view_ids).to(dtype).unsqueeze(0)

    def band_bias(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """[1,1,K,N] additive bias: 0 inside a query's band, -inf outside."""
        visible = self.layout.visible_mask(device)
        bias = torch.zeros(visible.shape, dtype=dtype, device=device).masked_fill(~visible, float("-inf"))
        return bias[None, None]  # (1, 1, K, N)

    def forward(self, source: torch.Tensor, text: torch.Tensor | None, text_mask: torch.Tensor | None,
                return_attn: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
        """Compress world tokens under a task.

        Args:
            source: S [B, N, world_dim], world-encoder tokens of all views in camera order.
            text: [B, L, text_dim] prompt embeddings (zero past the real length).
            text_mask: [B, L] bool, True on real tokens.
            return_attn: also return the final read block's probabilities.

        Returns:
            z [B, K, d] after ``norm_output``, and attn [B, H, K, N] (or None).
        """
        if text is None or text_mask is None:
            raise UserInputError(
                "the compactor needs the task text and its mask: got none; the release would silently "
                "fall back to its legacy Perceiver, a different z_t. Pass text [B,L,D] and mask [B,L]"
            )
        b, n, dw = source.shape
        if (n, dw) != (self.cfg.num_patches, self.cfg.world_dim):
            raise UserInputError(
                f"compactor source tokens have shape {tuple(source.shape)}; expected [B, {self.cfg.num_patches}, "
                f"{self.cfg.world_dim}] (all views' world patches in camera order)"
            )
        if text.ndim != 3 or text.shape[0] != b or text.shape[2] != self.cfg.text_dim:
            raise UserInputError(
                f"text embeddings have shape {tuple(text.shape)}; expected [{b}, L, {self.cfg.text_dim}]"
            )
        if text_mask.shape != text.shape[:2] or text_mask.dtype != torch.bool:
            raise UserInputError(
                f"text mask has shape {tuple(text_mask.shape)} and dtype {text_mask.dtype}; expected "
                f"bool [{b}, {text.shape[1]}]"
            )
        dtype = self.conditioning_patch_proj.weight.dtype
        if _mixed(dtype):
            # The release's low-precision run: bf16 weights under autocast, world tokens and text
            # as they come (float32), LayerNorm, softmax and the query residual in float32.
            with low_precision_autocast(dtype, source.device):
                return self._forward(source.float(), text.float(), text_mask, torch.float32, return_attn)
        return self._forward(source.to(dtype), text.to(dtype), text_mask, dtype, return_attn)

    def _forward(self, source: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor, dtype: torch.dtype,
                 return_attn: bool) -> tuple[torch.Tensor, torch.Tensor | None]:  # fmt: skip
        """The forward pass; ``dtype`` is that of the query residual, the biases and the context gate."""
        b = source.shape[0]
        x = self.conditioning_patch_proj(source)  # (B, N, d)
        m = self.conditioning_motivation_proj(text)  # (B, L, d)
        has_text = text_mask.any(dim=-1)  # (B,)
        # A sample without a single real token would make every logit -inf (NaN);
        # open its first slot and zero its context below, as the release does.
        safe = text_mask.clone()
        safe[~has_text, 0] = True
        text_bias = torch.zeros(safe.shape, dtype=dtype, device=x.device).masked_fill(~safe, float("-inf"))
        c, _ = self.conditioning_patch_to_motivation(x, m, m, text_bias[:, None, None, :])  # (B, N, d)
        c = c * has_text.to(c.dtype)[:, None, None]
        keys = self.conditioning_key_mlp(torch.cat([x, c, x * c], dim=-1))  # (B, N, d)
        values = self.conditioning_value_proj(x)  # (B, N, d)
        q = self.queries(dtype, x.device).expand(b, -1, -1)  # (B, K, d)
        bias = self.band_bias(dtype, x.device)
        attn = None
        last = len(self.conditioning_read_blocks) - 1
        for i, block in enumerate(self.conditioning_read_blocks):
            q, attn = block(q, keys, values, bias, return_attn=return_attn and i == last)
        return layer_norm(self.norm_output, q), attn
