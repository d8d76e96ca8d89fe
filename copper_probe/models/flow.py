"""The flow-matching action decoder of Copper-Policy.

Inference (the released ``fastwam`` path):

1. the video stream ("Future Expert") runs once over the current tokens ``[z_t | v_t]`` at
   t = 0 with the text-only context and caches each layer's keys and values;
2. starting from seeded noise ``x ~ N(0, I)`` of shape ``[B, 32, A]``, each of the N Euler
   steps runs only the action stream, which attends to the cache and to its own tokens and
   cross-attends to the text plus one state token; ``x += v * (sigma_{i+1} - sigma_i)`` on
   the shifted schedule ``sigma = 5u / (1 + 4u)``, ``u = linspace(1, 0, N + 1)``;
3. the chunk is clipped to +-5 and, given the checkpoint's statistics, denormalised.

Training (:meth:`FlowActionDecoder.training_forward`) denoises future compact tokens and
actions jointly under the structured mask and returns both velocity predictions.

The decoder owns no parameters: it reads the policy's modules through
:class:`ActionDecoderParts`, so the policy's state-dict keys stay where the release has them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.mot import (
    StreamInput,
    TwoExpertTransformer,
    _is_number,
    build_joint_mask,
    rope_1d,
    rope_3d,
)
from copper_probe.models.processor import NormalizationStats

logger = logging.getLogger(__name__)

GRIPPER_MODES: tuple[str, ...] = ("none", "libero")


# ---------------------------------------------------------------------------------------
# Schedule and timestep embedding
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlowConfig:
    """The Euler sampler of the action decoder."""

    num_steps: int = 10  # Euler steps at inference; the released real-robot server uses 20
    shift: float = 5.0  # schedule shift s in sigma = s*u / (1 + (s-1)*u)
    num_train_timesteps: int = 1000  # the model sees t = sigma * num_train_timesteps
    output_clip: float = 5.0  # |normalised action| bound applied before denormalisation

    def __post_init__(self) -> None:
        if isinstance(self.num_steps, bool) or not isinstance(self.num_steps, int) or self.num_steps < 1:
            raise UserInputError(
                f"FlowConfig.num_steps must be an int >= 1, got {self.num_steps!r}; the release uses 10"
            )
        if not _is_number(self.shift) or not self.shift > 0.0:
            raise UserInputError(f"FlowConfig.shift must be a number > 0, got {self.shift!r}; the release uses 5.0")
        if (
            isinstance(self.num_train_timesteps, bool)
            or not isinstance(self.num_train_timesteps, int)
            or self.num_train_timesteps < 1
        ):
            raise UserInputError(
                f"FlowConfig.num_train_timesteps must be an int >= 1, got {self.num_train_timesteps!r}; "
                "the release uses 1000"
            )
        if not _is_number(self.output_clip) or not self.output_clip > 0.0:
            raise UserInputError(
                f"FlowConfig.output_clip must be a number > 0, got {self.output_clip!r}; the release uses 5.0"
            )
        object.__setattr__(self, "shift", float(self.shift))
        object.__setattr__(self, "output_clip", float(self.output_clip))


# Euler steps the released deployments use; the real-robot server runs twice as many.
PRESET_FLOW_STEPS: dict[str, int] = {"libero": 10, "robotwin": 10, "realrobot": 20}


def flow_config_for_preset(preset: str) -> FlowConfig:
    """The released sampler settings of ``preset`` (``libero``, ``robotwin``, ``realrobot``, or ``tiny-*``)."""
    base = preset.removeprefix("tiny-")
    if base not in PRESET_FLOW_STEPS:
        raise UserInputError(
            f"unknown preset {preset!r} for the flow sampler; expected one of {sorted(PRESET_FLOW_STEPS)} "
            "(optionally prefixed with 'tiny-')"
        )
    return FlowConfig(num_steps=PRESET_FLOW_STEPS[base])


def shifted_sigmas(num_steps: int, shift: float = 5.0) -> torch.Tensor:
    """Noise levels ``[num_steps + 1]`` (float32) from 1 (pure noise) down to 0 (clean).

    ``sigma = shift * u / (1 + (shift - 1) * u)`` with ``u = linspace(1, 0, num_steps + 1)``.
    """
    if num_steps < 1:
        raise UserInputError(f"num_steps must be >= 1, got {num_steps}")
    u = torch.linspace(1.0, 0.0, num_steps + 1, dtype=torch.float32)
    return shift * u / (1.0 + (shift - 1.0) * u)


def inference_schedule(cfg: FlowConfig, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Model timesteps and Euler step sizes for :class:`FlowConfig`.

    Returns:
        ``(timesteps [N], deltas [N])`` in ``dtype``: ``t_i = 1000 * sigma_i`` and
        ``delta_i = sigma_{i+1} - sigma_i`` (negative). Both are computed in float32 and cast
        once, as the release does, so a bf16 model sees the same rounded values.
    """
    sigmas = shifted_sigmas(cfg.num_steps, cfg.shift)
    timesteps = sigmas[:-1] * float(cfg.num_train_timesteps)
    deltas = sigmas[1:] - sigmas[:-1]
    return timesteps.to(dtype), deltas.to(dtype)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``[..., dim]`` (float32) of timesteps ``t [...]``, laid out [cos | sin].

    Frequencies are ``exp(-ln(1e4) * i / (dim/2))`` for ``i < dim/2``.
    """
    if dim < 2 or dim % 2 != 0:
        raise UserInputError(f"timestep embedding width must be even and >= 2, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    angles = t.to(torch.float32)[..., None] * freqs  # (..., half)
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


def noised(clean: torch.Tensor, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Point on the straight path ``(1 - sigma) * clean + sigma * noise``.

    ``sigma`` broadcasts from the left: ``[B]`` for per-sample or ``[B, S]`` for per-token levels.
    """
    if clean.shape != noise.shape:
        raise UserInputError(f"clean and noise must have one shape, got {tuple(clean.shape)} and {tuple(noise.shape)}")
    s = sigma.to(clean.dtype).reshape(*sigma.shape, *([1] * (clean.ndim - sigma.ndim)))
    return (1 - s) * clean + s * noise


def velocity_target(clean: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The flow-matching regression target ``noise - clean`` (d/dsigma of :func:`noised`)."""
    if clean.shape != noise.shape:
        raise UserInputError(f"clean and noise must have one shape, got {tuple(clean.shape)} and {tuple(noise.shape)}")
    return noise - clean


# ---------------------------------------------------------------------------------------
# Token layout
# ---------------------------------------------------------------------------------------


def compact_token_positions(
    grid_sizes: tuple[tuple[int, int], ...],
    view_origins: tuple[tuple[int, int], ...],
    band_rows: int = 2,
    band_cols: int = 2,
) -> tuple[tuple[int, int], ...]:
    """Canvas (row, col) of each compact token, in the compactor's query order.

    Per view: its ``ceil(gh / band_rows)`` H-band queries at ``origin + (band_rows * s, 0)``,
    then its ``ceil(gw / band_cols)`` V-band queries at ``origin + (0, band_cols * s)``.
    """
    if len(grid_sizes) != len(view_origins):
        raise UserInputError(
            f"need one origin per view: got {len(grid_sizes)} grids and {len(view_origins)} origins"
        )
    positions: list[tuple[int, int]] = []
    for (gh, gw), (row0, col0) in zip(grid_sizes, view_origins):
        positions.extend((row0 + band_rows * s, col0) for s in range(-(-gh // band_rows)))
        positions.extend((row0, col0 + band_cols * s) for s in range(-(-gw // band_cols)))
    return tuple(positions)


@dataclass(frozen=True)
class TokenLayout:
    """Which tokens the two streams carry, and where RoPE puts them.

    Under ``no_world`` the video stream still encodes ``v_t`` (the action stream reads it
    through that stream's cached keys and values), it just carries no ``z_t`` and no future
    tokens; the paper describes the variant as "the Action Expert sees only current-frame
    features and language".
    """

    action_dim: int  # A: channels of one action
    z_positions: tuple[tuple[int, int], ...]  # canvas (row, col) per compact token; len = K
    num_future_steps: int  # N_f: future target nodes per sample in training
    action_per_frame: int  # actions per video frame; future step k sits at frame k * this
    horizon: int = 32  # action tokens per chunk
    num_v: int = 32  # current-frame tokens v_t from the grid sampler
    future_frames: tuple[int, ...] | None = None  # RoPE frame of each future step; None = k*action_per_frame
    no_future: bool = False  # ablation "w/o joint-embedding prediction": no future tokens, no prediction
    no_vision: bool = False  # ablation "w/o current-frame visual features": no v_t tokens
    no_world: bool = False  # ablation "w/o world input & future expert": no z_t tokens, no future tokens

    def __post_init__(self) -> None:
        for name in ("action_dim", "num_future_steps", "action_per_frame", "horizon", "num_v"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UserInputError(f"TokenLayout.{name} must be an int >= 1, got {value!r}")
        for name in ("no_future", "no_vision", "no_world"):
            if not isinstance(getattr(self, name), bool):
                raise UserInputError(f"TokenLayout.{name} must be a bool, got {getattr(self, name)!r}")
        if self.no_world and self.no_vision:
            raise UserInputError(
                "TokenLayout: no_world together with no_vision leaves the action expert no visual token; "
                "drop one of the two flags"
            )
        try:
            # JSON gives lists; keep tuples so equal layouts compare and hash equal.
            object.__setattr__(self, "z_positions", tuple(tuple(p) for p in self.z_positions))
            if self.future_frames is not None:
                object.__setattr__(self, "future_frames", tuple(self.future_frames))
        except TypeError as err:
            raise UserInputError(
                f"TokenLayout.z_positions must be a sequence of (row, col) pairs and future_frames a sequence "
                f"of ints, got {self.z_positions!r} and {self.future_frames!r}"
            ) from err
        if not self.z_positions and not self.no_world:
            raise UserInputError("TokenLayout.z_positions is empty; give the K compact-token positions or set no_world")
        for pos in self.z_positions:
            if len(pos) != 2 or any(isinstance(p, bool) or not isinstance(p, int) or p < 0 for p in pos):
                raise UserInputError(
                    f"TokenLayout.z_positions entries must be (row, col) ints >= 0, got {pos!r}; "
                    "build them with compact_token_positions"
                )
        if self.future_frames is not None:
            if len(self.future_frames) != self.num_future_steps:
                raise UserInputError(
                    f"TokenLayout.future_frames must have num_future_steps={self.num_future_steps} entries, "
                    f"got {len(self.future_frames)}"
                )
            if any(isinstance(f, bool) or not isinstance(f, int) or f < 0 for f in self.future_frames):
                raise UserInputError(f"TokenLayout.future_frames must be ints >= 0, got {self.future_frames!r}")

    @property
    def num_z(self) -> int:
        """Compact tokens in the video stream (0 under ``no_world``)."""
        return 0 if self.no_world else len(self.z_positions)

    @property
    def num_v_tokens(self) -> int:
        """Current-frame tokens in the video stream (0 under ``no_vision``)."""
        return 0 if self.no_vision else self.num_v

    @property
    def has_future(self) -> bool:
        """Whether training carries future tokens (and a prediction loss)."""
        return not (self.no_future or self.no_world)

    @property
    def frames(self) -> tuple[int, ...]:
        """RoPE frame index of each future step."""
        if self.future_frames is not None:
            return self.future_frames
        return tuple(k * self.action_per_frame for k in range(1, self.num_future_steps + 1))

    def current_positions(self) -> torch.Tensor:
        """``[num_z + num_v_tokens, 3]`` (frame, row, col): z on the canvas, v at rows 0..31, col 0."""
        z = [(0, r, c) for r, c in self.z_positions[: self.num_z]]
        v = [(0, i, 0) for i in range(self.num_v_tokens)]
        return torch.tensor(z + v, dtype=torch.long).reshape(-1, 3)

    def future_positions(self) -> torch.Tensor:
        """``[num_future_steps * K, 3]``: step k repeats the z positions at its own frame."""
        rows = [(f, r, c) for f in self.frames for r, c in self.z_positions]
        return torch.tensor(rows, dtype=torch.long).reshape(-1, 3)


# ---------------------------------------------------------------------------------------
# The policy's modules the decoder reads
# ---------------------------------------------------------------------------------------


_REQUIRED_PARTS: tuple[str, ...] = (
    "mot",
    "video_context_proj",
    "action_context_proj",
    "video_time_mlp",
    "action_time_mlp",
    "action_in",
    "action_type_embed",
    "action_head",
)
_OPTIONAL_PARTS: tuple[str, ...] = (
    "context_proprio_in",
    "compact_anchor_proj",
    "compact_hidden_query_embed",
    "compact_future_in",
    "compact_future_head",
)


@dataclass
class ActionDecoderParts:
    """References to the policy's modules (owned, saved and loaded by the policy)."""

    mot: TwoExpertTransformer  # the two expert stacks (`mot.*`)
    video_context_proj: nn.Module  # text 4096 -> hidden for the video stream's cross-attention
    action_context_proj: nn.Module  # [text; state token] 4096 -> hidden for the action stream
    video_time_mlp: nn.Module  # sinusoid(hidden) -> 6*hidden modulation of the video stream
    action_time_mlp: nn.Module  # sinusoid(hidden) -> 6*hidden modulation of the action stream
    action_in: nn.Module  # A -> hidden
    action_type_embed: torch.Tensor  # [1, 1, hidden] added to every action token
    action_head: nn.Module  # hidden -> A velocity
    context_proprio_in: nn.Module | None = None  # P -> 4096 state token; None when the policy has no state
    compact_anchor_proj: nn.Module | None = None  # 384 -> hidden for z_t; None under no_world
    compact_hidden_query_embed: torch.Tensor | None = None  # [1, K, hidden] slot embedding of z tokens
    compact_future_in: nn.Module | None = None  # 384 -> hidden for noised future tokens
    compact_future_head: nn.Module | None = None  # hidden -> 384 future velocity

    @classmethod
    def from_policy(cls, policy: Any) -> ActionDecoderParts:
        """Collect the parts from any object that has them as attributes (the top-level policy)."""
        missing = [name for name in _REQUIRED_PARTS if getattr(policy, name, None) is None]
        if missing:
            raise UserInputError(
                f"policy lacks the action-decoder modules {missing}; load a checkpoint that includes the MoT "
                "and its heads (extraction-only loads leave them out)"
            )
        return cls(
            **{n: getattr(policy, n) for n in _REQUIRED_PARTS},
            **{n: getattr(policy, n, None) for n in _OPTIONAL_PARTS},
        )

    @property
    def dtype(self) -> torch.dtype:
        """Working dtype: that of the MoT parameters."""
        return next(self.mot.parameters()).dtype

    @property
    def device(self) -> torch.device:
        """Device of the MoT parameters."""
        return next(self.mot.parameters()).device


@dataclass(frozen=True)
class ActionSample:
    """One sampled action chunk."""

    normalized: torch.Tensor  # [B, horizon, A] raw decoder output in the training normalisation
    actions: torch.Tensor  # [B, horizon, A] clipped to +-output_clip, denormalised and gripper-mapped if asked
    seed: int  # seed of the start noise
    num_steps: int  # Euler steps taken


@dataclass(frozen=True)
class TrainingOutput:
    """Velocity predictions of the joint training forward."""

    action_velocity: torch.Tensor  # [B, horizon, A]
    future_velocity: torch.Tensor | None  # [B, N_f, K, compact_dim], None without future tokens


# ---------------------------------------------------------------------------------------
# The decoder
# ---------------------------------------------------------------------------------------


class FlowActionDecoder:
    """Flow-matching action decoder over the two-stream MoT."""

    def __init__(self, parts: ActionDecoderParts, layout: TokenLayout, flow: FlowConfig | None = None) -> None:
        self.parts = parts
        self.layout = layout
        self.flow = flow if flow is not None else FlowConfig()
        cfg = parts.mot.cfg
        self.hidden_dim = cfg.hidden_dim
        if layout.num_z and (parts.compact_anchor_proj is None or parts.compact_hidden_query_embed is None):
            raise UserInputError(
                "the layout has z tokens but the policy has no compact_anchor_proj / compact_hidden_query_embed; "
                "set no_world for a policy without world input"
            )
        if layout.num_z and parts.compact_hidden_query_embed is not None:
            k_embed = parts.compact_hidden_query_embed.shape[1]
            if k_embed < len(layout.z_positions):
                raise UserInputError(
                    f"compact_hidden_query_embed holds {k_embed} slots but the layout has K={len(layout.z_positions)}"
                )
        self._current_rope = rope_3d(layout.current_positions(), cfg.head_dim, cfg.rope_theta)
        self._action_rope = rope_1d(torch.arange(layout.horizon), cfg.head_dim, cfg.rope_theta)

    # -- token builders -------------------------------------------------------------------

    def _current_tokens(self, z: torch.Tensor | None, v: torch.Tensor | None, batch: int) -> torch.Tensor:
        """``[B, num_z + num_v_tokens, hidden]`` video-stream tokens of the current frame."""
        lay, parts = self.layout, self.parts
        chunks = []
        if lay.num_z:
            if z is None or z.ndim != 3 or z.shape[:2] != (batch, lay.num_z):
                raise UserInputError(
                    f"z_t must be [{batch}, {lay.num_z}, d], got {None if z is None else tuple(z.shape)}; "
                    "pass the compactor output (or set no_world)"
                )
            assert parts.compact_anchor_proj is not None and parts.compact_hidden_query_embed is not None
            _check_width("z_t", z, parts.compact_anchor_proj)
            tokens = parts.compact_anchor_proj(z.to(parts.dtype))  # (B, K, hidden)
            chunks.append(tokens + parts.compact_hidden_query_embed[:, : lay.num_z].to(tokens.dtype))
        elif z is not None:
            raise UserInputError("z_t was given but the layout is no_world; drop z_t or clear no_world")
        if lay.num_v_tokens:
            if v is None or tuple(v.shape) != (batch, lay.num_v_tokens, self.hidden_dim):
                raise UserInputError(
                    f"v_t must be [{batch}, {lay.num_v_tokens}, {self.hidden_dim}], "
                    f"got {None if v is None else tuple(v.shape)}; pass the grid-sampler output (or set no_vision)"
                )
            chunks.append(v.to(parts.dtype))
        elif v is not None:
            raise UserInputError("v_t was given but the layout is no_vision; drop v_t or clear no_vision")
        return torch.cat(chunks, dim=1)

    def _action_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Noised actions ``[B, horizon, A]`` -> tokens ``[B, horizon, hidden]``."""
        tokens = self.parts.action_in(x.to(self.parts.dtype))
        return tokens + self.parts.action_type_embed.to(tokens.dtype)

    def _future_tokens(self, future: torch.Tensor) -> torch.Tensor:
        """Noised future compact tokens ``[B, N_f, K, d]`` -> ``[B, N_f * K, hidden]``."""
        parts = self.parts
        heads = (parts.compact_future_in, parts.compact_future_head, parts.compact_hidden_query_embed)
        if any(p is None for p in heads):
            raise UserInputError(
                "the policy has no compact_future_in / compact_future_head / compact_hidden_query_embed; "
                "train it with no_future or load a checkpoint with the future expert's heads"
            )
        _check_width("noisy_future", future, parts.compact_future_in)
        b, n, k, _ = future.shape
        tokens = parts.compact_future_in(future.to(parts.dtype))  # (B, N_f, K, hidden)
        tokens = tokens + parts.compact_hidden_query_embed[:, None, :k].to(tokens.dtype)
        return tokens.reshape(b, n * k, self.hidden_dim)  # (B, N_f*K, hidden)

    def _time_mod(self, mlp: nn.Module, sigma_t: torch.Tensor) -> torch.Tensor:
        """Model timesteps ``[B, S]`` -> modulation ``[B, S, 6*hidden]`` in the working dtype."""
        return mlp(timestep_embedding(sigma_t, self.hidden_dim).to(self.parts.dtype))

    def _contexts(
        self, text: torch.Tensor, text_mask: torch.Tensor, proprio: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Projected cross-attention contexts and masks for the video and action streams.

        Returns ``(video_ctx [B, L, hidden], video_mask [B, L], action_ctx [B, L+1, hidden],
        action_mask [B, L+1])``; the action side carries the state token last (none without state).
        """
        parts = self.parts
        if text.ndim != 3 or text_mask.shape != text.shape[:2] or text_mask.dtype != torch.bool:
            raise UserInputError(
                f"text must be [B, L, D] with a bool mask [B, L], got {tuple(text.shape)} and "
                f"{text_mask.dtype} {tuple(text_mask.shape)}"
            )
        _check_width("text", text, parts.video_context_proj)
        text = text.to(parts.dtype)
        action_text, action_mask = text, text_mask
        if parts.context_proprio_in is not None:
            if proprio is None or proprio.ndim != 2 or proprio.shape[0] != text.shape[0]:
                raise UserInputError(
                    f"state q_t must be [{text.shape[0]}, P] (normalised), got "
                    f"{None if proprio is None else tuple(proprio.shape)}"
                )
            _check_width("state q_t", proprio, parts.context_proprio_in)
            state_token = parts.context_proprio_in(proprio.to(parts.dtype))[:, None]  # (B, 1, text_dim)
            action_text = torch.cat([text, state_token], dim=1)
            action_mask = torch.cat([text_mask, text_mask.new_ones(text_mask.shape[0], 1)], dim=1)
        elif proprio is not None:
            raise UserInputError("a state q_t was given but the policy has no context_proprio_in; drop it")
        return parts.video_context_proj(text), text_mask, parts.action_context_proj(action_text), action_mask

    def _action_stream(
        self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor
    ) -> StreamInput:
        return StreamInput(
            tokens=self._action_tokens(x),
            time_mod=self._time_mod(self.parts.action_time_mlp, t),
            rope=self._action_rope,
            context=ctx,
            context_mask=ctx_mask,
        )

    # -- inference ------------------------------------------------------------------------

    @torch.no_grad()
    def sample(
        self,
        z: torch.Tensor | None,
        v: torch.Tensor | None,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        proprio: torch.Tensor | None,
        seed: int,
        normalization: NormalizationStats | None = None,
        gripper: str = "none",
        use_cache: bool = True,
        row_seeds: Sequence[int] | None = None,
    ) -> ActionSample:
        """Decode one action chunk per sample.

        Args:
            z: ``[B, K, d]`` compact tokens z_t (None under ``no_world``).
            v: ``[B, num_v, hidden]`` grid-sampler tokens v_t (None under ``no_vision``).
            text: ``[B, L, 4096]`` umT5 embeddings, zero past the real length.
            text_mask: ``[B, L]`` bool, True on real tokens.
            proprio: ``[B, P]`` normalised state q_t (None when the policy has no state input).
            seed: seed of the ``torch.Generator`` that draws the start noise ``[B, horizon, A]``.
            normalization: action statistics; when given, ``actions`` is in physical units.
            gripper: ``"none"`` or ``"libero"`` (see :func:`postprocess_actions`).
            use_cache: prefill the video stream once (the released path); False recomputes both
                streams at every step, for checking the cache.
            row_seeds: one start-noise seed per sample (instead of ``seed`` for the whole batch), so
                that a sample's noise does not depend on the batch it is decoded in.

        Returns:
            :class:`ActionSample` with ``normalized`` and ``actions`` of shape ``[B, horizon, A]``.
        """
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise UserInputError(f"seed must be an int >= 0, got {seed!r}")
        _check_gripper(gripper, normalization)
        parts, lay = self.parts, self.layout
        batch = text.shape[0]
        dtype, device = parts.dtype, parts.device
        current = self._current_tokens(z, v, batch)
        video_ctx, video_ctx_mask, action_ctx, action_ctx_mask = self._contexts(text, text_mask, proprio)
        sv = current.shape[1]
        mask = build_joint_mask(lay.num_z, lay.num_v_tokens, 0, lay.horizon, device=device)
        video = StreamInput(
            tokens=current,
            # The current tokens are clean: one t = 0 modulation row per sample.
            time_mod=self._time_mod(parts.video_time_mlp, torch.zeros(batch, 1, device=device)),
            rope=self._current_rope,
            context=video_ctx,
            context_mask=video_ctx_mask,
        )
        cache = parts.mot.prefill_video(video, mask[:sv, :sv]) if use_cache else None

        if row_seeds is None:
            generator = torch.Generator(device=device).manual_seed(seed)
            x = torch.randn(batch, lay.horizon, lay.action_dim, generator=generator, device=device, dtype=dtype)
        else:
            # One generator per row: row i's start noise is what seed=row_seeds[i] gives a batch of one.
            if len(row_seeds) != batch:
                raise UserInputError(f"row_seeds: expected {batch} seeds, one per sample, got {len(row_seeds)}")
            x = torch.cat([torch.randn(1, lay.horizon, lay.action_dim, device=device, dtype=dtype,
                                       generator=torch.Generator(device=device).manual_seed(int(s)))
                           for s in row_seeds])  # fmt: skip
        timesteps, deltas = inference_schedule(self.flow, dtype)
        for t_i, d_i in zip(timesteps.to(device), deltas.to(device)):
            action = self._action_stream(x, t_i.expand(batch, lay.horizon), action_ctx, action_ctx_mask)
            if cache is not None:
                out = parts.mot.forward_action_cached(action, cache, mask[sv:, :])
            else:
                _, out = parts.mot(video, action, mask)
            x = x + parts.action_head(out) * d_i
        if not bool(torch.isfinite(x).all()):
            raise UserInputError(
                f"the action decoder produced non-finite values (dtype {dtype}); check the checkpoint's weights "
                "and inputs, or run in float32"
            )
        logger.debug("sampled %d action chunks in %d steps (seed %d)", batch, self.flow.num_steps, seed)
        return ActionSample(
            normalized=x,
            actions=postprocess_actions(x, self.flow.output_clip, normalization, gripper),
            seed=seed,
            num_steps=self.flow.num_steps,
        )

    # -- training -------------------------------------------------------------------------

    def training_forward(
        self,
        z: torch.Tensor | None,
        v: torch.Tensor | None,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        proprio: torch.Tensor | None,
        noisy_actions: torch.Tensor,
        action_sigma: torch.Tensor,
        noisy_future: torch.Tensor | None = None,
        future_sigma: torch.Tensor | None = None,
    ) -> TrainingOutput:
        """Joint denoising of future compact tokens and actions under the structured mask.

        Args:
            z, v, text, text_mask, proprio: as in :meth:`sample`.
            noisy_actions: ``[B, horizon, A]`` from :func:`noised`.
            action_sigma: ``[B]`` or ``[B, horizon]`` noise levels in [0, 1].
            noisy_future: ``[B, N_f, K, d]`` noised EMA targets (None without future tokens).
            future_sigma: ``[B]`` noise level of the future tokens.

        Returns:
            :class:`TrainingOutput` with velocities to regress on :func:`velocity_target`.
        """
        parts, lay = self.parts, self.layout
        batch = text.shape[0]
        device = parts.device
        if tuple(noisy_actions.shape) != (batch, lay.horizon, lay.action_dim):
            raise UserInputError(
                f"noisy_actions must be [{batch}, {lay.horizon}, {lay.action_dim}], got {tuple(noisy_actions.shape)}"
            )
        action_t = self._per_token_t(action_sigma, batch, lay.horizon, "action_sigma")
        current = self._current_tokens(z, v, batch)
        video_ctx, video_ctx_mask, action_ctx, action_ctx_mask = self._contexts(text, text_mask, proprio)
        num_current = current.shape[1]
        video_t = torch.zeros(batch, num_current, device=device)
        video_rope = self._current_rope
        num_future = 0
        if lay.has_future:
            k = len(lay.z_positions)
            if noisy_future is None or tuple(noisy_future.shape[:3]) != (batch, lay.num_future_steps, k):
                raise UserInputError(
                    f"noisy_future must be [{batch}, {lay.num_future_steps}, {k}, d], got "
                    f"{None if noisy_future is None else tuple(noisy_future.shape)}; or set no_future"
                )
            if future_sigma is None or tuple(future_sigma.shape) != (batch,):
                raise UserInputError(
                    f"future_sigma must be [{batch}], got {None if future_sigma is None else tuple(future_sigma.shape)}"
                )
            future = self._future_tokens(noisy_future)
            num_future = future.shape[1]
            current = torch.cat([current, future], dim=1)
            future_t = (future_sigma.to(device, torch.float32) * self.flow.num_train_timesteps)[:, None]
            video_t = torch.cat([video_t, future_t.expand(batch, num_future)], dim=1)
            video_rope = torch.cat(
                [video_rope, rope_3d(lay.future_positions(), parts.mot.cfg.head_dim, parts.mot.cfg.rope_theta)]
            )
        elif noisy_future is not None or future_sigma is not None:
            raise UserInputError("future tokens were given but the layout has none (no_future / no_world)")
        video = StreamInput(
            tokens=current,
            time_mod=self._time_mod(parts.video_time_mlp, video_t),
            rope=video_rope,
            context=video_ctx,
            context_mask=video_ctx_mask,
        )
        action = self._action_stream(noisy_actions, action_t, action_ctx, action_ctx_mask)
        mask = build_joint_mask(lay.num_z, lay.num_v_tokens, num_future, lay.horizon, device=device)
        video_out, action_out = parts.mot(video, action, mask)
        future_velocity = None
        if num_future:
            pred = parts.compact_future_head(video_out[:, num_current:])  # (B, N_f*K, d)
            future_velocity = pred.reshape(batch, lay.num_future_steps, len(lay.z_positions), -1)
        action_velocity = parts.action_head(action_out)
        for name, value in (("action", action_velocity), ("future", future_velocity)):
            if value is not None and not bool(torch.isfinite(value).all()):
                raise UserInputError(f"the {name} velocity has non-finite values; check the inputs and weights")
        return TrainingOutput(action_velocity=action_velocity, future_velocity=future_velocity)

    def _per_token_t(self, sigma: torch.Tensor, batch: int, length: int, name: str) -> torch.Tensor:
        """Noise levels ``[B]`` or ``[B, length]`` -> model timesteps ``[B, length]``."""
        if tuple(sigma.shape) == (batch,):
            sigma = sigma[:, None].expand(batch, length)
        elif tuple(sigma.shape) != (batch, length):
            raise UserInputError(f"{name} must be [{batch}] or [{batch}, {length}], got {tuple(sigma.shape)}")
        return sigma.to(self.parts.device, torch.float32) * self.flow.num_train_timesteps


# ---------------------------------------------------------------------------------------
# Output: clip, denormalise, gripper convention
# ---------------------------------------------------------------------------------------


def postprocess_actions(
    x: torch.Tensor,
    clip: float = 5.0,
    normalization: NormalizationStats | None = None,
    gripper: str = "none",
) -> torch.Tensor:
    """Clip the decoder output ``[B, T, A]`` to ``+-clip``, denormalise it, map the gripper.

    ``gripper`` is ``"none"`` or ``"libero"`` (:func:`libero_gripper`, binarised, as the
    LIBERO evaluation does); the mapping acts on physical values, so it needs ``normalization``.
    """
    _check_gripper(gripper, normalization)
    out = x.clamp(-clip, clip)
    if normalization is not None:
        out = normalization.denormalize(out)
    return libero_gripper(out) if gripper == "libero" else out


def _check_width(name: str, x: torch.Tensor, module: nn.Module) -> None:
    """Raise a readable error when ``x``'s last axis does not fit the first Linear of ``module``."""
    first = next((m for m in module.modules() if isinstance(m, nn.Linear)), None)
    if first is not None and x.shape[-1] != first.in_features:
        raise UserInputError(
            f"{name} has width {x.shape[-1]} but the policy expects {first.in_features}; "
            "check that the inputs come from the encoders this checkpoint was trained with"
        )


def _check_gripper(gripper: str, normalization: NormalizationStats | None) -> None:
    if gripper not in GRIPPER_MODES:
        raise UserInputError(f"gripper must be one of {GRIPPER_MODES}, got {gripper!r}")
    if gripper == "libero" and normalization is None:
        raise UserInputError(
            "the LIBERO gripper mapping acts on physical actions; pass the checkpoint's action statistics"
        )


def libero_gripper(actions: torch.Tensor, binarize: bool = True, threshold: float = 0.5) -> torch.Tensor:
    """LIBERO's gripper convention on denormalised actions ``[..., 7]``.

    Training data store the gripper as 1 = open; the simulator wants -1 = open, +1 = close.
    With ``binarize`` the last channel becomes -1 where it exceeds ``threshold`` and +1
    elsewhere; without, it becomes ``1 - 2 * g``.
    """
    if actions.shape[-1] < 1:
        raise UserInputError("actions need a gripper channel on the last axis")
    g = actions[..., -1]
    mapped = torch.where(g > threshold, -1.0, 1.0).to(actions.dtype) if binarize else 1.0 - 2.0 * g
    return torch.cat([actions[..., :-1], mapped[..., None]], dim=-1)
