"""The two-stream mixture-of-transformers (MoT) of Copper-Policy.

Two expert stacks share one self-attention per layer and keep everything else apart:

* the **video** stream ("Future Expert") carries the current tokens ``[z_t (K) | v_t (32)]``
  and, in training, the noised future compact tokens;
* the **action** stream ("Action Expert") carries the 32 noised action tokens.

Each expert block is a DiT block with six-way timestep modulation (shift, scale, gate for
the self-attention, then shift, scale, gate for the FFN), a cross-attention to the text
context that is added ungated, and an exact-GELU FFN. The structured mask of
:func:`build_joint_mask` decides who reads whom in the joint self-attention.

The state-dict keys of :class:`TwoExpertTransformer` are the ``mot.`` subtree of the
released checkpoints without the prefix::

    experts.{video,action}.blocks.{i}.{self_attn,cross_attn}.{q,k,v,o}.{weight,bias}
    experts.{video,action}.blocks.{i}.{self_attn,cross_attn}.{norm_q,norm_k}.weight
    experts.{video,action}.blocks.{i}.ffn.net.{0,3}.{weight,bias}
    experts.{video,action}.blocks.{i}.modulation
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.blocks import FeedForward, RMSNorm

logger = logging.getLogger(__name__)

STREAMS: tuple[str, str] = ("video", "action")


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class MoTConfig:
    """Widths and depths of the two expert stacks (``good_params`` preset by default)."""

    hidden_dim: int = 1280  # token width of both streams and of the projected text context
    num_layers: int = 30  # blocks per expert; both experts always have the same depth
    num_heads: int = 10  # attention heads, shared by the joint self-attention and cross-attention
    head_dim: int = 128  # channels per head; even, at least 6 so each RoPE axis gets a pair
    video_ffn_dim: int = 5973  # FFN hidden width of the video (Future Expert) stream
    action_ffn_dim: int = 5120  # FFN hidden width of the action (Action Expert) stream
    eps: float = 1e-6  # epsilon of the LayerNorms and the q/k RMSNorms
    rope_theta: float = 10000.0  # RoPE base frequency for both the 3-axis and the 1-axis rotary embedding

    def __post_init__(self) -> None:
        for name in ("hidden_dim", "num_layers", "num_heads", "head_dim", "video_ffn_dim", "action_ffn_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UserInputError(
                    f"MoTConfig.{name} must be a positive integer, got {value!r}; pass an int >= 1"
                )
        if self.head_dim % 2 != 0 or self.head_dim < 6:
            raise UserInputError(
                f"MoTConfig.head_dim must be even and >= 6 (RoPE rotates channel pairs over 3 axes), "
                f"got {self.head_dim}; pick e.g. 8, 16 or 128"
            )
        if not (_is_number(self.eps) and 0.0 < self.eps < 1.0):
            raise UserInputError(f"MoTConfig.eps must be a number in (0, 1), got {self.eps!r}; the release uses 1e-6")
        if not (_is_number(self.rope_theta) and self.rope_theta > 1.0):
            raise UserInputError(
                f"MoTConfig.rope_theta must be a number > 1, got {self.rope_theta!r}; the release uses 10000.0"
            )
        # JSON configs may carry 10000 for 10000.0; store floats so equal configs compare equal.
        object.__setattr__(self, "eps", float(self.eps))
        object.__setattr__(self, "rope_theta", float(self.rope_theta))

    @property
    def inner_dim(self) -> int:
        """Width of q, k and v: ``num_heads * head_dim``."""
        return self.num_heads * self.head_dim

    def ffn_dim(self, stream: str) -> int:
        """FFN hidden width of ``stream`` (``"video"`` or ``"action"``)."""
        if stream not in STREAMS:
            raise UserInputError(f"stream must be one of {STREAMS}, got {stream!r}")
        return self.video_ffn_dim if stream == "video" else self.action_ffn_dim


# ---------------------------------------------------------------------------------------
# Rotary position embedding
# ---------------------------------------------------------------------------------------


def rope_axis_pairs(head_dim: int) -> tuple[int, int, int]:
    """Channel pairs per video RoPE axis ``(frame, row, col)`` for one head.

    Row gets ``(head_dim // 3) // 2`` pairs, frame ``(head_dim - 2 * (head_dim // 3)) // 2``
    and column the rest, so every pair is used even when ``head_dim // 3`` is odd:
    ``(22, 21, 21)`` for ``head_dim = 128``, ``(3, 2, 3)`` for 16.
    """
    pairs = head_dim // 2
    frame = (head_dim - 2 * (head_dim // 3)) // 2
    row = (head_dim // 3) // 2
    return frame, row, pairs - frame - row


def _axis_angles(positions: torch.Tensor, num_pairs: int, theta: float) -> torch.Tensor:
    """Rotation angles ``[S, num_pairs]`` (float64) for integer ``positions [S]`` on one axis."""
    # Frequencies theta^(-i / num_pairs) in float64: bf16/fp32 angles drift at large positions.
    freqs = theta ** (-torch.arange(num_pairs, dtype=torch.float64) / num_pairs)
    return positions.to(torch.float64)[:, None] * freqs[None, :]


def rope_3d(positions: torch.Tensor, head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """Complex rotations for the video stream.

    Args:
        positions: ``[S, 3]`` integer (frame, row, col) per token.
        head_dim: channels per head.
        theta: RoPE base.

    Returns:
        ``[S, head_dim/2]`` complex128, pairs ordered frame | row | col.
    """
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise UserInputError(f"video RoPE positions must be [S, 3] (frame, row, col), got {tuple(positions.shape)}")
    pairs = rope_axis_pairs(head_dim)
    angles = torch.cat([_axis_angles(positions[:, axis], n, theta) for axis, n in enumerate(pairs)], dim=1)
    return torch.polar(torch.ones_like(angles), angles)


def rope_1d(positions: torch.Tensor, head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """Complex rotations ``[S, head_dim/2]`` (complex128) for 1-D integer ``positions [S]``."""
    if positions.ndim != 1:
        raise UserInputError(f"action RoPE positions must be [S], got {tuple(positions.shape)}")
    angles = _axis_angles(positions, head_dim // 2, theta)
    return torch.polar(torch.ones_like(angles), angles)


def apply_rope(x: torch.Tensor, rope: torch.Tensor, num_heads: int) -> torch.Tensor:
    """Rotate adjacent channel pairs of every head.

    Args:
        x: ``[B, S, num_heads * head_dim]``.
        rope: ``[S, head_dim/2]`` complex, from :func:`rope_3d` or :func:`rope_1d`.
        num_heads: number of heads in ``x``.

    Returns:
        ``[B, S, num_heads * head_dim]`` in ``x.dtype``.
    """
    b, s, inner = x.shape
    head_dim = inner // num_heads
    if rope.shape != (s, head_dim // 2):
        raise UserInputError(
            f"RoPE table must be [{s}, {head_dim // 2}] for {s} tokens of head_dim {head_dim}, got {tuple(rope.shape)}"
        )
    # The rotation runs in float64 so bf16 inputs lose nothing beyond their final rounding.
    pairs = torch.view_as_complex(x.to(torch.float64).reshape(b, s, num_heads, head_dim // 2, 2))  # (B, S, nh, hd/2)
    rotated = torch.view_as_real(pairs * rope[None, :, None, :].to(pairs.dtype))  # (B, S, nh, hd/2, 2)
    return rotated.reshape(b, s, inner).to(x.dtype)


# ---------------------------------------------------------------------------------------
# Structured mask
# ---------------------------------------------------------------------------------------


def build_joint_mask(
    num_z: int,
    num_v: int,
    num_future: int,
    num_action: int,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Who may read whom in the joint self-attention (True = may attend).

    Token order is ``[z (num_z) | v (num_v) | future (num_future) | action (num_action)]``;
    the first three groups are the video stream, the last the action stream.

    * current ``z`` and ``v`` read each other (and nothing else);
    * future tokens read ``z`` and all future tokens, never ``v``;
    * action tokens read ``z``, ``v`` and all action tokens, never future tokens;
    * no video token reads an action token.

    Returns:
        ``[S, S]`` bool with ``S = num_z + num_v + num_future + num_action``.
    """
    for name, value in (("num_z", num_z), ("num_v", num_v), ("num_future", num_future), ("num_action", num_action)):
        if value < 0:
            raise UserInputError(f"{name} must be >= 0, got {value}")
    z = slice(0, num_z)
    cur = slice(0, num_z + num_v)
    fut = slice(num_z + num_v, num_z + num_v + num_future)
    act_start = num_z + num_v + num_future
    act = slice(act_start, act_start + num_action)
    size = act_start + num_action
    mask = torch.zeros(size, size, dtype=torch.bool, device=device)
    mask[cur, cur] = True
    mask[fut, z] = True
    mask[fut, fut] = True
    mask[act, cur] = True
    mask[act, act] = True
    return mask


# ---------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------


class Attention(nn.Module):
    """q/k/v/o projections with RMSNorm on q and k over the full inner width.

    Used twice per block: as the stream's share of the joint self-attention (RoPE on q/k)
    and as cross-attention to the projected text context (no RoPE).
    """

    def __init__(self, cfg: MoTConfig) -> None:
        super().__init__()
        self.num_heads = cfg.num_heads
        self.q = nn.Linear(cfg.hidden_dim, cfg.inner_dim)
        self.k = nn.Linear(cfg.hidden_dim, cfg.inner_dim)
        self.v = nn.Linear(cfg.hidden_dim, cfg.inner_dim)
        self.o = nn.Linear(cfg.inner_dim, cfg.hidden_dim)
        self.norm_q = RMSNorm(cfg.inner_dim, eps=cfg.eps)
        self.norm_k = RMSNorm(cfg.inner_dim, eps=cfg.eps)

    def project_q(self, x: torch.Tensor, rope: torch.Tensor | None = None) -> torch.Tensor:
        """``x [B, S, hidden]`` -> normalised (and rotated) queries ``[B, S, inner]``."""
        q = self.norm_q(self.q(x))
        return q if rope is None else apply_rope(q, rope, self.num_heads)

    def project_kv(
        self, x: torch.Tensor, rope: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, S, hidden]`` -> normalised (and rotated) keys and values, each ``[B, S, inner]``."""
        k = self.norm_k(self.k(x))
        if rope is not None:
            k = apply_rope(k, rope, self.num_heads)
        return k, self.v(x)

    def cross(self, x: torch.Tensor, context: torch.Tensor, context_mask: torch.Tensor | None) -> torch.Tensor:
        """Cross-attention ``x [B, S, hidden]`` -> ``[B, S, hidden]`` reading ``context [B, L, hidden]``.

        ``context_mask [B, L]`` bool marks the real context tokens (True).
        """
        q = self.project_q(x)
        k, v = self.project_kv(context)
        mask = None if context_mask is None else context_mask[:, None, None, :]  # (B, 1, 1, L)
        return self.o(multi_head_attention(q, k, v, self.num_heads, mask))


def multi_head_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, num_heads: int, mask: torch.Tensor | None
) -> torch.Tensor:
    """Scaled dot-product attention over heads.

    Args:
        q: ``[B, Sq, inner]``; k, v: ``[B, Sk, inner]``.
        num_heads: heads to split ``inner`` into.
        mask: bool, broadcastable to ``[B, num_heads, Sq, Sk]`` (True = may attend), or None.

    Returns:
        ``[B, Sq, inner]``.
    """
    b, sq, inner = q.shape
    sk = k.shape[1]
    hd = inner // num_heads
    qh = q.reshape(b, sq, num_heads, hd).transpose(1, 2)  # (B, nh, Sq, hd)
    kh = k.reshape(b, sk, num_heads, hd).transpose(1, 2)  # (B, nh, Sk, hd)
    vh = v.reshape(b, sk, num_heads, hd).transpose(1, 2)  # (B, nh, Sk, hd)
    out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=mask)  # (B, nh, Sq, hd)
    return out.transpose(1, 2).reshape(b, sq, inner)  # (B, Sq, inner)


@dataclass(frozen=True)
class _PreAttention:
    """What a block needs after the joint attention: residual input and the modulation chunks."""

    x: torch.Tensor  # [B, S, hidden] block input (the residual stream)
    gate_attn: torch.Tensor  # [B, S|1, hidden] gate on the self-attention output
    shift_ffn: torch.Tensor  # [B, S|1, hidden] shift of the FFN input
    scale_ffn: torch.Tensor  # [B, S|1, hidden] scale of the FFN input
    gate_ffn: torch.Tensor  # [B, S|1, hidden] gate on the FFN output


class ExpertBlock(nn.Module):
    """One layer of one expert; its self-attention is completed jointly by the caller."""

    def __init__(self, cfg: MoTConfig, ffn_dim: int) -> None:
        super().__init__()
        self.hidden_dim = cfg.hidden_dim
        self.norm1 = nn.LayerNorm(cfg.hidden_dim, eps=cfg.eps, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(cfg.hidden_dim, eps=cfg.eps, elementwise_affine=False)
        self.norm3 = nn.LayerNorm(cfg.hidden_dim, eps=cfg.eps, elementwise_affine=False)
        self.self_attn = Attention(cfg)
        self.cross_attn = Attention(cfg)
        self.ffn = FeedForward(cfg.hidden_dim, ffn_dim)
        self.modulation = nn.Parameter(torch.randn(1, 6, cfg.hidden_dim) / cfg.hidden_dim**0.5)

    def modulation_chunks(self, time_mod: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Split ``time_mod [B, S|1, 6*hidden]`` + ``modulation`` into six ``[B, S|1, hidden]`` chunks.

        Order: shift, scale, gate (self-attention), shift, scale, gate (FFN).
        """
        b, s, width = time_mod.shape
        if width != 6 * self.hidden_dim:
            raise UserInputError(
                f"time modulation must be [B, S, {6 * self.hidden_dim}] (6 x hidden), got {tuple(time_mod.shape)}"
            )
        mod = self.modulation.to(time_mod.dtype)[:, None] + time_mod.reshape(b, s, 6, self.hidden_dim)  # (B, S, 6, D)
        return tuple(mod.unbind(dim=2))

    def pre_attention(
        self, x: torch.Tensor, time_mod: torch.Tensor, rope: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, _PreAttention]:
        """Modulated LN1 -> q, k, v ``[B, S, inner]`` (q/k normalised, rotated) and the carry state."""
        shift_a, scale_a, gate_a, shift_f, scale_f, gate_f = self.modulation_chunks(time_mod)
        h = self.norm1(x) * (1 + scale_a) + shift_a
        q = self.self_attn.project_q(h, rope)
        k, v = self.self_attn.project_kv(h, rope)
        return q, k, v, _PreAttention(x=x, gate_attn=gate_a, shift_ffn=shift_f, scale_ffn=scale_f, gate_ffn=gate_f)

    def post_attention(
        self,
        carry: _PreAttention,
        attn_out: torch.Tensor,
        context: torch.Tensor | None,
        context_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """Gated self-attention residual, ungated cross-attention, gated FFN -> ``[B, S, hidden]``.

        ``attn_out [B, S, inner]`` is this stream's rows of the joint attention (before ``o``).
        """
        x = carry.x + carry.gate_attn * self.self_attn.o(attn_out)
        if context is not None:
            x = x + self.cross_attn.cross(self.norm3(x), context, context_mask)
        h = self.norm2(x) * (1 + carry.scale_ffn) + carry.shift_ffn
        return x + carry.gate_ffn * self.ffn(h)


class ExpertStack(nn.Module):
    """``num_layers`` expert blocks of one stream."""

    def __init__(self, cfg: MoTConfig, ffn_dim: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([ExpertBlock(cfg, ffn_dim) for _ in range(cfg.num_layers)])


@dataclass(frozen=True)
class StreamInput:
    """One stream's tokens and conditioning for :class:`TwoExpertTransformer`."""

    tokens: torch.Tensor  # [B, S, hidden] input tokens of the stream
    time_mod: torch.Tensor  # [B, S|1, 6*hidden] time-MLP output (per token, or one row per sample)
    rope: torch.Tensor  # [S, head_dim/2] complex rotations of the stream's tokens
    context: torch.Tensor | None = None  # [B, L, hidden] projected cross-attention context, or None
    context_mask: torch.Tensor | None = None  # [B, L] bool, True on real context tokens, or None

    def check(self, name: str, cfg: MoTConfig) -> None:
        """Raise :class:`UserInputError` on shapes that do not fit ``cfg``."""
        t = self.tokens
        if t.ndim != 3 or t.shape[2] != cfg.hidden_dim:
            raise UserInputError(f"{name} tokens must be [B, S, {cfg.hidden_dim}], got {tuple(t.shape)}")
        b, s, _ = t.shape
        if self.time_mod.ndim != 3 or self.time_mod.shape[0] != b or self.time_mod.shape[1] not in (1, s):
            raise UserInputError(
                f"{name} time_mod must be [{b}, {s} or 1, {6 * cfg.hidden_dim}], got {tuple(self.time_mod.shape)}"
            )
        if self.rope.shape != (s, cfg.head_dim // 2):
            raise UserInputError(
                f"{name} RoPE table must be [{s}, {cfg.head_dim // 2}], got {tuple(self.rope.shape)}"
            )
        if self.context is not None:
            c = self.context
            if c.ndim != 3 or c.shape[0] != b or c.shape[2] != cfg.hidden_dim:
                raise UserInputError(f"{name} context must be [{b}, L, {cfg.hidden_dim}], got {tuple(c.shape)}")
            if self.context_mask is not None:
                m = self.context_mask
                if m.dtype != torch.bool or m.shape != c.shape[:2]:
                    raise UserInputError(
                        f"{name} context_mask must be bool {tuple(c.shape[:2])}, got {m.dtype} {tuple(m.shape)}"
                    )
                if not bool(m.any(dim=1).all()):
                    raise UserInputError(
                        f"{name} context_mask has a sample with no real token; every sample needs at least one "
                        "(the text template always yields tokens)"
                    )


class TwoExpertTransformer(nn.Module):
    """Video and action expert stacks coupled by one masked joint self-attention per layer."""

    def __init__(self, cfg: MoTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.experts = nn.ModuleDict({name: ExpertStack(cfg, cfg.ffn_dim(name)) for name in STREAMS})

    def forward(
        self, video: StreamInput, action: StreamInput, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run both streams.

        Args:
            video: video-stream input, ``Sv`` tokens (current and future).
            action: action-stream input, ``Sa`` tokens.
            mask: ``[Sv + Sa, Sv + Sa]`` bool from :func:`build_joint_mask`. Video rows must not
                read action columns (that is what lets inference cache the video stream).

        Returns:
            ``(video_out [B, Sv, hidden], action_out [B, Sa, hidden])``.
        """
        video.check("video", self.cfg)
        action.check("action", self.cfg)
        sv, sa = video.tokens.shape[1], action.tokens.shape[1]
        self._check_mask(mask, sv, sa)
        video_mask = mask[:sv, :sv]  # (Sv, Sv)
        action_mask = mask[sv:, :]  # (Sa, Sv + Sa)
        xv, xa = video.tokens, action.tokens
        for vblock, ablock in zip(self.experts["video"].blocks, self.experts["action"].blocks):
            qv, kv, vv, carry_v = vblock.pre_attention(xv, video.time_mod, video.rope)
            qa, ka, va, carry_a = ablock.pre_attention(xa, action.time_mod, action.rope)
            # Video rows never read actions, so their attention can skip the action keys.
            out_v = multi_head_attention(qv, kv, vv, self.cfg.num_heads, video_mask)
            out_a = multi_head_attention(
                qa, torch.cat([kv, ka], dim=1), torch.cat([vv, va], dim=1), self.cfg.num_heads, action_mask
            )
            xv = vblock.post_attention(carry_v, out_v, video.context, video.context_mask)
            xa = ablock.post_attention(carry_a, out_a, action.context, action.context_mask)
        return xv, xa

    def prefill_video(
        self, video: StreamInput, mask: torch.Tensor | None = None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Run the video stream alone and return each layer's keys and values.

        Args:
            video: video-stream input (at inference: the current tokens at t = 0).
            mask: ``[Sv, Sv]`` bool, or None for full attention among the video tokens.

        Returns:
            ``num_layers`` pairs ``(k, v)``, each ``[B, Sv, inner]``; k after RMSNorm and RoPE.
        """
        video.check("video", self.cfg)
        sv = video.tokens.shape[1]
        if mask is not None and mask.shape != (sv, sv):
            raise UserInputError(f"video mask must be [{sv}, {sv}], got {tuple(mask.shape)}")
        cache: list[tuple[torch.Tensor, torch.Tensor]] = []
        x = video.tokens
        for block in self.experts["video"].blocks:
            q, k, v, carry = block.pre_attention(x, video.time_mod, video.rope)
            cache.append((k, v))
            x = block.post_attention(
                carry, multi_head_attention(q, k, v, self.cfg.num_heads, mask), video.context, video.context_mask
            )
        logger.debug("cached video keys/values: %d layers x %d tokens", len(cache), sv)
        return cache

    def forward_action_cached(
        self,
        action: StreamInput,
        cache: list[tuple[torch.Tensor, torch.Tensor]],
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """Run the action stream against a cached video stream.

        Args:
            action: action-stream input, ``Sa`` tokens.
            cache: output of :meth:`prefill_video` (``Sv`` cached tokens per layer).
            mask: ``[Sa, Sv + Sa]`` bool, the action rows of the joint mask.

        Returns:
            ``[B, Sa, hidden]``.
        """
        action.check("action", self.cfg)
        if len(cache) != self.cfg.num_layers:
            raise UserInputError(f"video cache must hold {self.cfg.num_layers} layers, got {len(cache)}")
        sa = action.tokens.shape[1]
        sv = cache[0][0].shape[1]
        if mask.dtype != torch.bool or mask.shape != (sa, sv + sa):
            raise UserInputError(f"action mask must be bool [{sa}, {sv + sa}], got {mask.dtype} {tuple(mask.shape)}")
        x = action.tokens
        for block, (k_cached, v_cached) in zip(self.experts["action"].blocks, cache):
            q, k, v, carry = block.pre_attention(x, action.time_mod, action.rope)
            out = multi_head_attention(
                q, torch.cat([k_cached, k], dim=1), torch.cat([v_cached, v], dim=1), self.cfg.num_heads, mask
            )
            x = block.post_attention(carry, out, action.context, action.context_mask)
        return x

    @staticmethod
    def _check_mask(mask: torch.Tensor, sv: int, sa: int) -> None:
        size = sv + sa
        if mask.dtype != torch.bool or mask.shape != (size, size):
            raise UserInputError(
                f"joint mask must be bool [{size}, {size}] for {sv} video + {sa} action tokens, "
                f"got {mask.dtype} {tuple(mask.shape)}; build it with build_joint_mask"
            )
        if bool(mask[:sv, sv:].any()):
            raise UserInputError(
                "joint mask lets video tokens read action tokens; the video stream must never see actions"
            )
