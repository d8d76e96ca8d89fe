"""``copper-probe train``: the paper's joint objective on a small Copper-Policy.

One training step (the Method section's joint objective):

1. z_t = C_phi(f(o_t), e_s) from the online compactor and v_t = S_xi(g_psi(o_t)) from
   the current-frame encoder and grid sampler, both with gradients (f is frozen:
   its tokens S are computed once, when the data is loaded);
2. the stop-gradient targets z~ = C_phi'(f(o_{t+tau}), e_s) of the EMA compactor at the
   N_f future nodes (variants with joint-embedding prediction only);
3. noise levels u for the action chunk and the future tokens, drawn uniformly and
   mapped through the inference schedule's shift (u -> s u / (1 + (s - 1) u), s = 5),
   the straight path x_u = (1 - u) x + u eps, and one joint forward of the two
   experts under the structured mask;
4. loss = ||v^a - (eps_a - a+)||^2 + lambda ||v^z - (eps - z~)||^2 (means over
   elements), AdamW, gradient clipping, then the EMA update phi' <- m phi' + (1 - m) phi.

The world encoder is the pixels themselves (``world_encoder = "pixels"``: each 16 x 16
patch, ImageNet-normalised, mapped by a fixed seeded orthogonal matrix to the
compactor's input width), the source space the paper allows. The text encoder is
the frozen word table of :mod:`copper_probe.training.text`.

Everything is deterministic for a seed at a fixed torch thread count: the
initialisation, the batches and the noise come from generators seeded from it.
A run writes, in ``OUT/``: the checkpoint (``config.json`` + ``model.safetensors``,
the toolkit format, every ``checkpoint_every`` steps and at the end), the text
embeddings, ``training.json`` (the settings, the held-out episodes, the loss log)
and ``resume/`` (optimizer, generator and step), from which an interrupted run
continues to the result an uninterrupted one gives.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from copper_probe._atomic import atomic_path, atomic_write_text
from copper_probe._device import busy_note
from copper_probe.data.cameras import map_cameras
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.sim.recipe import dataset_record
from copper_probe.errors import UserInputError
from copper_probe.io.features import file_sha256
from copper_probe.models.checkpoint import read_toolkit, write_toolkit
from copper_probe.models.config import DinoConfig, tiny_preset
from copper_probe.models.flow import (
    ActionDecoderParts,
    FlowActionDecoder,
    FlowConfig,
    noised,
    velocity_target,
)
from copper_probe.models.policy import CopperPolicy, decoder_layout
from copper_probe.models.pretrained import TEXT_EMBEDDINGS_FILE
from copper_probe.models.world_encoder import build_world_encoder
from copper_probe.models.world_encoder import (
    pixel_world_encoder as shared_pixel_world_encoder,
)
from copper_probe.training.data import load_training_data
from copper_probe.training.feature_cache import FeatureCache
from copper_probe.training.text import word_table_embeddings, write_word_table

logger = logging.getLogger(__name__)

TRAINING_FILE = "training.json"
RESUME_DIR = "resume"
ONLINE_FILE = "online.safetensors"  # under resume/: the online weights when checkpoints hold their average
SPEED_FILE = "speed.json"  # wall-clock steps/s of the last call (not shipped: it differs run to run)
VARIANTS = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world", "state_only")
# Reference policies that see no image: the model of no_world fed blank (all-zero) views
# in training and in closed loop, so only the state and the instruction reach it.
BLIND_VARIANTS = ("state_only",)
PIXEL_SEED = 0  # seed of the frozen pixel projection; extraction rebuilds it from the config


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (all recorded in ``training.json``)."""

    variant: str = "full"  # one of VARIANTS
    steps: int = 3000  # optimizer steps
    batch_size: int = 32
    lr: float = 1e-3  # peak learning rate (AdamW)
    warmup: int = 100  # linear warm-up steps, then cosine decay to lr_floor * lr
    lr_floor: float = 0.1
    weight_decay: float = 0.01
    grad_clip: float = 1.0  # max global gradient norm
    ema_decay: float = 0.99  # m of the EMA compactor update
    weights_ema: float = 0.0  # > 0: checkpoints hold an exponential average of every weight with this decay (0: the online weights)
    future_weight: float = 1.0  # lambda of the prediction loss
    time_shift: float = 5.0  # shift of the noise-level distribution
    holdout_per_task: int = 2  # episodes per task kept out of training (for the action-chunk error)
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 50
    world_dim: int = 128  # width of the frozen pixel source (the compactor's input), position code included
    world_position_dims: int = 32  # of which channels hold the fixed 2-D position code of each patch
    world_pool: int = 0  # > 0: each patch's channels are the means of its world_pool x world_pool pixel cells
    text_seed: int = 0  # seed of the word table
    # Model widths (applied to the tiny preset's structure; recorded with the run).
    compact_dim: int = 64  # d: width of z_t (compact_heads x 16)
    hidden_dim: int = 64  # MoT width d_v (num_heads x 16)
    dino_dim: int = 32  # current-frame encoder width
    ffn_mult: int = 2  # MoT FFN width / hidden_dim
    augment_shift: int = 0  # random shift of each view by up to this many pixels per sample (0: none)
    state_dropout: float = 0.0  # probability per sample that the policy sees the mean state instead of its own
    early_frames: int = 0  # the first this many frames of each episode are drawn early_weight times as often
    early_weight: float = 1.0  # sampling weight of those frames against 1 for the rest (1: uniform)
    # Action channels trained relative to the state at the chunk's first frame (a_d - s_d(t)); () = absolute.
    relative_actions: tuple[int, ...] = ()
    init_sha256: str | None = None  # SHA-256 of the model.safetensors the weights start from (--init), None: fresh

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise UserInputError(f"unknown variant {self.variant!r}; expected one of {', '.join(VARIANTS)}")
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "world_dim", "compact_dim", "hidden_dim",
                     "dino_dim", "ffn_mult"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise UserInputError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        for name in ("lr", "grad_clip", "time_shift"):
            if not getattr(self, name) > 0:
                raise UserInputError(f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise UserInputError(f"--ema-decay must lie in [0, 1), got {self.ema_decay!r}")
        if not 0.0 <= self.weights_ema < 1.0:
            raise UserInputError(f"--weights-ema must lie in [0, 1) (0: off, e.g. 0.999), got {self.weights_ema!r}")
        for name in ("compact_dim", "hidden_dim", "dino_dim"):
            if getattr(self, name) % 16:
                raise UserInputError(f"--{name.replace('_', '-')} must be a multiple of 16, got {getattr(self, name)}")
        if not isinstance(self.augment_shift, int) or isinstance(self.augment_shift, bool) or self.augment_shift < 0:
            raise UserInputError(f"--augment-shift must be an integer >= 0 (pixels), got {self.augment_shift!r}")
        if not 0.0 <= self.state_dropout < 1.0:
            raise UserInputError(f"--state-dropout must lie in [0, 1), got {self.state_dropout!r}")
        early = self.early_frames
        if not isinstance(early, int) or isinstance(early, bool) or early < 0:
            raise UserInputError(f"--early-frames must be an integer >= 0 (frames), got {early!r}")
        if not (math.isfinite(self.early_weight) and self.early_weight >= 1.0):
            raise UserInputError(f"--early-weight must be a finite number >= 1 (1: uniform), got {self.early_weight!r}")
        rel = self.relative_actions
        if not isinstance(rel, (tuple, list)) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                                                        for d in rel) or len(set(rel)) != len(rel):
            raise UserInputError(
                f"--relative-actions must name distinct channel indices >= 0 (e.g. 0,1,2,3), got {rel!r}"
            )
        object.__setattr__(self, "relative_actions", tuple(rel))
        pool = self.world_pool
        if not isinstance(pool, int) or isinstance(pool, bool) or pool < 0 or (pool and 16 % pool):
            raise UserInputError(f"--world-pool must be 0 or a divisor of the 16-pixel patch (2, 4, 8), got {pool!r}")
        need = 3 * (16 // pool) ** 2 + self.world_position_dims if pool else self.world_dim
        if self.world_dim != need:
            raise UserInputError(
                f"--world-pool {pool} makes tokens of 3·{16 // pool}² cell means + {self.world_position_dims} "
                f"position channels = {need}; set world_dim={need} (got {self.world_dim}; the CLI sets it)"
            )
        if self.holdout_per_task < 0 or self.warmup < 0 or self.seed < 0 or self.future_weight < 0:
            raise UserInputError("--holdout-per-task, --warmup, --seed and --future-weight must be >= 0")


# ---- model and data ---------------------------------------------------------------------


def model_config(ds: Any, cams: list[tuple[str, int, int]], tcfg: TrainConfig) -> Any:
    """The tiny Copper-Policy for this dataset: structure from its camera count, sizes from its data."""

    kind = "robotwin" if len(cams) >= 3 else "libero"
    action_dim = int(ds.action_shape[0]) if ds.action_shape else None
    state_dim = int(ds.state_shape[0]) if ds.state_shape else None
    cfg = tiny_preset(kind, cams, action_dim, state_dim)
    cfg = cfg.replace(world_encoder="pixels", world_dim=tcfg.world_dim, dataset_path=None, **model_widths(tcfg))
    if tcfg.variant in BLIND_VARIANTS:
        return cfg.with_variant("no_world").replace(variant=tcfg.variant)
    return cfg.with_variant(tcfg.variant)


def model_widths(tcfg: TrainConfig) -> dict[str, Any]:
    """PolicyConfig fields set by the run's width settings (heads of 16 channels everywhere)."""

    d, h = tcfg.compact_dim, tcfg.hidden_dim
    return {
        "world_position_dims": tcfg.world_position_dims, "world_pixel_pool": tcfg.world_pool,
        "compact_dim": d, "compact_heads": d // 16, "compact_head_dim": 16, "compact_comparator_dim": 4 * d,
        "hidden_dim": h, "num_heads": h // 16, "head_dim": 16,
        "video_ffn_dim": tcfg.ffn_mult * h, "action_ffn_dim": tcfg.ffn_mult * h,
        "sampler_coord_hidden": 2 * h, "sampler_coord_embed_hidden": h,
        "dino": DinoConfig(hidden_size=tcfg.dino_dim, num_layers=2, num_heads=tcfg.dino_dim // 16, patch_size=14,
                           num_registers=4, image_size=56),
    }  # fmt: skip


def pixel_world_encoder(cfg: Any) -> Any:
    """The frozen pixel-patch source f, as extraction rebuilds it from the config."""

    wcfg, _ = shared_pixel_world_encoder(cfg, PIXEL_SEED)
    return build_world_encoder(wcfg)


def world_record(cfg: Any) -> dict[str, Any]:
    """The frozen pixel source as ``training.json`` records it."""
    record = {"kind": "pixels", "projection": "pool" if cfg.world_pixel_pool else "orthogonal",
              "out_dim": cfg.world_dim, "seed": PIXEL_SEED, "patch_size": cfg.image_patch_size,
              "position_dims": cfg.world_position_dims}  # fmt: skip
    if cfg.world_pixel_pool:
        record["pool"] = cfg.world_pixel_pool
    return record


def dataset_cameras(ds: Any) -> list[tuple[str, int, int]]:
    """(key, height, width) of every camera; sizes must already be multiples of 16."""
    cams = [(k, c.height, c.width) for k, c in ds.cameras.items()]
    bad = [f"{k} {h}x{w}" for k, h, w in cams if h % 16 or w % 16]
    if bad:
        raise UserInputError(
            f"{ds.root}: cameras {', '.join(bad)} are not multiples of 16, which training needs so that the "
            "closed-loop renders match the data; simulate with e.g. --image-size cam_left_wrist=32x48"
        )
    return cams


def holdout_episodes(ds: Any, per_task: int, seed: int) -> tuple[list[int], list[int]]:
    """(train, held-out) episode indices: ``per_task`` episodes of each task held out, seeded."""
    by_task: dict[str, list[int]] = {}
    for e in ds.episodes:
        by_task.setdefault(e.task, []).append(e.episode_index)
    held: list[int] = []
    for k, task in enumerate(sorted(by_task)):
        eps = sorted(by_task[task])
        if per_task and len(eps) <= per_task:
            raise UserInputError(
                f"task {task!r} has {len(eps)} episodes; holding out {per_task} leaves none to train on; "
                "lower --holdout-per-task or simulate more episodes"
            )
        order = torch.randperm(len(eps), generator=torch.Generator().manual_seed(seed * 1009 + k)).tolist()
        held.extend(eps[i] for i in order[:per_task])
    held = sorted(held)
    held_set = set(held)
    train = sorted(e.episode_index for e in ds.episodes if e.episode_index not in held_set)
    return train, held


def episode_sha256(ds: Any, episode: int, cameras: list[str]) -> str:
    """SHA-256 of one episode's decoded content: every camera's uint8 frames, then state and action (float32)."""
    length = ds.episode(episode).length
    frames = ds.frames(episode, list(range(length)), list(cameras))
    table = ds.table(episode, [ds.state_key, ds.action_key])
    return content_sha256([frames[c] for c in cameras], table[ds.state_key], table[ds.action_key])


def content_sha256(images: list[Any], state: Any, action: Any) -> str:
    """SHA-256 of images (uint8 [T, H, W, 3] each), state and action ([T, *] as float32), in that order."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for arr in images:
        h.update(np.ascontiguousarray(np.asarray(arr, dtype=np.uint8)).tobytes())
    for arr in (state, action):
        h.update(np.ascontiguousarray(np.asarray(arr, dtype=np.float32)).tobytes())
    return h.hexdigest()


def build_policy(cfg: Any, seed: int) -> Any:
    """A freshly initialised policy; the EMA compactor starts as a copy of the online one."""

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = CopperPolicy(cfg)
    if policy.compactor_ema is not None:
        policy.compactor_ema.load_state_dict(policy.compactor.state_dict())
    return policy


# ---- one step -----------------------------------------------------------------------------


def shifted(u: torch.Tensor, shift: float) -> torch.Tensor:
    """u -> s u / (1 + (s - 1) u), the inference schedule's shift applied to uniform draws."""
    return shift * u / (1 + (shift - 1) * u)


def shifted_views(views: list[torch.Tensor], shift: int, gen: torch.Generator) -> list[torch.Tensor]:
    """Each view of each sample moved by a random whole-pixel offset in [-shift, shift]², edges replicated.

    Args:
        views: uint8 [B, 3, h, w] per view, as ``TrainingData.views`` holds them.
        shift: the largest offset in pixels (0 returns the views unchanged, drawing nothing).
        gen: the run's generator (offsets drawn per sample and view, in that order).

    Returns:
        float32 [B, 3, h, w] per view in [-1, 1], as ``TrainingData.model_views`` gives them.
    """
    out = []
    for v in views:
        x = v.to(torch.float32)
        if shift:
            b, _, h, w = x.shape
            padded = torch.nn.functional.pad(x, (shift, shift, shift, shift), mode="replicate")
            offsets = torch.randint(0, 2 * shift + 1, (b, 2), generator=gen).tolist()
            x = torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offsets)])
        out.append(x * (2.0 / 255.0) - 1.0)
    return out


def training_loss(policy: Any, decoder: Any, data: Any, rows: torch.Tensor, text: tuple[torch.Tensor, torch.Tensor],
                  tcfg: TrainConfig, gen: torch.Generator,
                  world_encoder: Any | None = None) -> tuple[torch.Tensor, dict[str, float]]:  # fmt: skip
    """The joint loss on the frames ``rows`` [B] of ``data``; returns (loss, {name: value}).

    With ``tcfg.augment_shift`` the views are shifted (:func:`shifted_views`) and the world
    tokens of the current frame are recomputed from the shifted views by ``world_encoder``
    (the frozen source that made ``data.world``); the prediction targets stay unshifted.
    """

    cfg = policy.cfg
    b = rows.shape[0]
    emb, mask = text[0][data.task[rows]], text[1][data.task[rows]]  # (B, L, D), (B, L)
    z = v = None
    views = None
    if tcfg.augment_shift and (cfg.use_world or cfg.use_vision):
        views = shifted_views([x[rows] for x in data.views], tcfg.augment_shift, gen)
    if cfg.use_world:
        source = data.world_tokens(rows)
        if views is not None:
            if world_encoder is None:
                raise UserInputError("--augment-shift with world input needs the frozen world encoder")
            with torch.no_grad():
                source = world_encoder([x.unsqueeze(2) for x in views])
        z, _ = policy.compactor(policy.normalize_world(source), emb, mask)  # (B, K, d)
    if cfg.use_vision:
        views = views if views is not None else data.model_views(rows)
        if tcfg.variant in BLIND_VARIANTS:
            views = [torch.zeros_like(x) for x in views]
        v = policy.abstract_grid_sampler(policy.current_spatial_dino_encoder(views)).tokens
    clean = data.chunks[rows]  # (B, H, A)
    noise = torch.randn(clean.shape, generator=gen)
    sigma = shifted(torch.rand(b, generator=gen), tcfg.time_shift)
    future = future_sigma = target_f = None
    if cfg.use_future:
        idx = data.future_index[rows]  # (B, N_f)
        n_f = idx.shape[1]
        with torch.no_grad():
            src = policy.normalize_world(data.world_tokens(idx.reshape(-1)))  # (B*N_f, N, C)
            rep = lambda t: t.repeat_interleave(n_f, dim=0)  # noqa: E731 - one row per target node
            z_target, _ = policy.compactor_ema(src, rep(emb), rep(mask))  # (B*N_f, K, d)
            z_target = z_target.reshape(b, n_f, *z_target.shape[1:])  # (B, N_f, K, d)
        noise_f = torch.randn(z_target.shape, generator=gen)
        future_sigma = shifted(torch.rand(b, generator=gen), tcfg.time_shift)
        future = noised(z_target, noise_f, future_sigma)
        target_f = velocity_target(z_target, noise_f)
    state = data.state[rows]
    if tcfg.state_dropout:
        # The normalised state is z-scored, so 0 is the training mean: the arm's own position is hidden
        # and the sample must be read from the images. Drawn only when on, so other runs keep their draws.
        hidden = torch.rand(b, generator=gen) < tcfg.state_dropout
        state = state.masked_fill(hidden[:, None], 0.0)
    out = decoder.training_forward(z, v, emb, mask, state, noised(clean, noise, sigma), sigma,
                                   future, future_sigma)  # fmt: skip
    action_loss = torch.mean((out.action_velocity.float() - velocity_target(clean, noise)) ** 2)
    parts = {"action": float(action_loss.detach())}
    loss = action_loss
    if target_f is not None:
        pred_loss = torch.mean((out.future_velocity.float() - target_f) ** 2)
        parts["prediction"] = float(pred_loss.detach())
        loss = loss + tcfg.future_weight * pred_loss
    parts["total"] = float(loss.detach())
    return loss, parts


def frame_weights(frame: torch.Tensor, tcfg: TrainConfig) -> torch.Tensor | None:
    """Sampling weight of every training frame (``frame`` [F]: index inside its episode), or None for uniform.

    The first ``early_frames`` frames of each episode, where the arm travels to the object and the
    chunk depends on where the object is, weigh ``early_weight``; the rest weigh 1.
    """
    if not tcfg.early_frames or tcfg.early_weight == 1.0:
        return None
    w = torch.ones(frame.shape[0], dtype=torch.float64)
    w[frame < tcfg.early_frames] = tcfg.early_weight
    return w


def draw_rows(weights: torch.Tensor | None, n: int, batch: int, gen: torch.Generator) -> torch.Tensor:
    """``batch`` frame rows of ``n``, with replacement: uniform (the default's draws) or by ``weights``."""
    if weights is None:
        return torch.randint(n, (batch,), generator=gen)
    return torch.multinomial(weights, batch, replacement=True, generator=gen)


@torch.no_grad()
def ema_update(ema: torch.nn.Module, online: torch.nn.Module, decay: float) -> None:
    """phi' <- m phi' + (1 - m) phi, parameter by parameter (buffers copied)."""
    for p_ema, p in zip(ema.parameters(), online.parameters(), strict=True):
        p_ema.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
    for b_ema, b in zip(ema.buffers(), online.buffers(), strict=True):
        b_ema.copy_(b)


def weights_ema_decay(decay: float, updates: int) -> float:
    """The decay of the ``updates``-th update of the weights' average: min(m, (1 + t) / (10 + t)).

    The ramp keeps the first steps' weights (a random initialisation) from dominating the
    average of a run whose window 1 / (1 - m) is a sizeable part of its length.
    """
    return min(decay, (1.0 + updates) / (10.0 + updates))


@torch.no_grad()
def weights_ema_update(average: dict[str, torch.Tensor], policy: torch.nn.Module, decay: float) -> None:
    """a <- m a + (1 - m) w for every floating tensor of ``policy``'s state dict (others copied)."""
    for name, t in policy.state_dict().items():
        a = average[name]
        if a.is_floating_point():
            a.mul_(decay).add_(t.detach(), alpha=1.0 - decay)
        else:
            a.copy_(t)


def lr_at(step: int, tcfg: TrainConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based): linear warm-up, then cosine to lr_floor."""
    if step < tcfg.warmup:
        return tcfg.lr * (step + 1) / tcfg.warmup
    span = max(tcfg.steps - tcfg.warmup, 1)
    frac = min((step - tcfg.warmup) / span, 1.0)
    return tcfg.lr * (tcfg.lr_floor + (1 - tcfg.lr_floor) * 0.5 * (1 + math.cos(math.pi * frac)))


# ---- checkpoint and resume ----------------------------------------------------------------


def _policy_tensors(policy: Any) -> dict[str, torch.Tensor]:
    return {k: t.detach().clone().contiguous() for k, t in policy.state_dict().items()}


def _save_resume(out: Path, step: int, policy: Any, opt: torch.optim.Optimizer, gen: torch.Generator,
                 log: list[dict[str, Any]], window: dict[str, float], identity: dict[str, Any],
                 averaged: bool = False) -> None:  # fmt: skip
    """Optimizer moments, generator state and step, written atomically under OUT/resume/.

    With ``averaged`` the checkpoint holds the weights' average, so the online weights are kept
    here too (``online.safetensors``).
    """
    from safetensors.torch import save_file

    folder = out / RESUME_DIR
    folder.mkdir(parents=True, exist_ok=True)
    if averaged:
        with atomic_path(folder / ONLINE_FILE) as tmp:
            save_file(_policy_tensors(policy), str(tmp))
    names = {id(p): n for n, p in policy.named_parameters()}
    tensors: dict[str, torch.Tensor] = {"generator": gen.get_state().clone()}
    steps: dict[str, float] = {}
    for group in opt.param_groups:
        for p in group["params"]:
            state = opt.state.get(p)
            if not state:
                continue
            name = names[id(p)]
            tensors[f"exp_avg.{name}"] = state["exp_avg"].contiguous()
            tensors[f"exp_avg_sq.{name}"] = state["exp_avg_sq"].contiguous()
            steps[name] = float(state["step"])
    with atomic_path(folder / "optimizer.safetensors") as tmp:
        save_file(tensors, str(tmp))
    meta = {"step": step, "adam_steps": steps, "log": log, "window": window, "identity": identity}
    atomic_write_text(folder / "state.json", json.dumps(meta, sort_keys=True) + "\n")


def _with_new_defaults(old: Any, new: dict[str, Any]) -> Any:
    """A stored run identity with the settings added to TrainConfig since it was written filled in, where the new
    run leaves them at their defaults: a run from an older toolkit resumes unless a new setting is really used."""
    if not isinstance(old, dict) or not isinstance(old.get("train_config"), dict):
        return old
    defaults = json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(TrainConfig)}))
    added = {k: v for k, v in new["train_config"].items()
             if k not in old["train_config"] and k in defaults and v == defaults[k]}  # fmt: skip
    return {**old, "train_config": {**old["train_config"], **added}} if added else old


def _load_resume(out: Path, policy: Any, opt: torch.optim.Optimizer, gen: torch.Generator,
                 identity: dict[str, Any], average: dict[str, torch.Tensor] | None = None,
                 ) -> tuple[int, list[dict[str, Any]], dict[str, float]]:  # fmt: skip
    """Restore a run from OUT/resume/; with ``average`` the checkpoint's weights fill it and the
    online weights come from ``online.safetensors``."""
    from safetensors.torch import load_file

    folder = out / RESUME_DIR
    meta = json.loads((folder / "state.json").read_text(encoding="utf-8"))
    if _with_new_defaults(meta.get("identity"), identity) != identity:
        old, new = meta.get("identity") or {}, identity
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        raise UserInputError(
            f"{out} holds a run with other settings ({', '.join(diff)} differ); resume with the same settings, "
            "or pass --overwrite to start again"
        )
    raw = read_toolkit(out)
    if average is not None:
        for name, t in raw.tensors.items():
            average[name].copy_(t)
        policy.load_state_dict(load_file(str(folder / ONLINE_FILE)), strict=True)
    else:
        policy.load_state_dict(raw.tensors, strict=True)
    tensors = load_file(str(folder / "optimizer.safetensors"))
    params = dict(policy.named_parameters())
    for name, step in meta["adam_steps"].items():
        opt.state[params[name]] = {"step": torch.tensor(step), "exp_avg": tensors[f"exp_avg.{name}"].clone(),
                                   "exp_avg_sq": tensors[f"exp_avg_sq.{name}"].clone()}  # fmt: skip
    gen.set_state(tensors["generator"])
    return int(meta["step"]), list(meta["log"]), dict(meta.get("window") or {})


def _write_checkpoint(out: Path, cfg: Any, policy: Any, normalization: dict[str, Any],
                      average: dict[str, torch.Tensor] | None = None) -> None:  # fmt: skip
    tensors = _policy_tensors(policy) if average is None else {k: t.clone().contiguous() for k, t in average.items()}
    write_toolkit(out, cfg, tensors, normalization)


# ---- the run --------------------------------------------------------------------------------


def train(dataset: str | Path, out: str | Path, tcfg: TrainConfig, *, resume: bool = True, overwrite: bool = False,
          stop_after: int | None = None, show_progress: bool = False,
          on_log: Callable[[dict[str, Any]], None] | None = None,
          init: str | Path | None = None, hold_world: bool = False,
          feature_cache: str | Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Train one variant on a LeRobot dataset; returns the ``training.json`` record.

    Args:
        dataset: a LeRobot dataset folder whose cameras are multiples of 16 pixels.
        out: the checkpoint folder.
        resume: continue a run found in ``out`` (same settings); otherwise refuse a non-empty ``out``.
        overwrite: start afresh even if ``out`` holds a run.
        stop_after: stop (checkpointed) after this many steps of this call, for tests of resuming.
        init: a checkpoint of this trainer with the same model to start the weights (online and EMA
            compactor alike) from, instead of the seeded initialisation; ``tcfg.init_sha256`` must be
            its model.safetensors' SHA-256 (:func:`init_settings` gives it). The optimizer starts afresh.
        hold_world: hold a pooled pixel source's tokens in memory instead of recomputing them each batch (the
            same numbers, faster steps, ~70 KB more per frame); not a setting of the run, so a run resumes
            with or without it.
        feature_cache: a folder where the decoded views and held world tokens are written once and memory-mapped
            by every later run on the same data (:mod:`copper_probe.training.feature_cache`): concurrent runs share
            one copy in memory and skip decoding. The same numbers; not a setting of the run.
    """
    import shutil

    from tqdm import tqdm


    out = Path(out)
    ds = open_dataset(dataset)
    cams = dataset_cameras(ds)
    cfg = model_config(ds, cams, tcfg)
    keys = map_cameras(list(ds.cameras), [v.key for v in cfg.views])
    outside = [d for d in tcfg.relative_actions if d >= min(cfg.action_dim, cfg.proprio_dim)]
    if outside:
        raise UserInputError(
            f"--relative-actions {','.join(map(str, tcfg.relative_actions))}: channels {outside} are outside the "
            f"{cfg.action_dim} action and {cfg.proprio_dim} state channels of {dataset}; name channels present in both"
        )
    train_eps, held = holdout_episodes(ds, tcfg.holdout_per_task, tcfg.seed)
    identity = {"train_config": dataclasses.asdict(tcfg), "model_config": cfg.to_dict(),
                "train_episodes": train_eps, "torch_threads": torch.get_num_threads()}  # fmt: skip
    identity = json.loads(json.dumps(identity))  # as state.json holds it (tuples as lists), so a resume compares equal
    has_run = (out / RESUME_DIR / "state.json").is_file()
    if out.exists() and any(out.iterdir()):
        if overwrite:
            shutil.rmtree(out)
        elif not (resume and has_run):
            raise UserInputError(f"{out} is not empty and holds no run to resume; pass --overwrite or a new folder")
    out.mkdir(parents=True, exist_ok=True)

    world = pixel_world_encoder(cfg) if cfg.use_world else None
    dataset_rec = {**dataset_record(ds.root), "episodes": len(ds.episodes), "cameras": keys,
                   "heldout_sha256": {str(e): episode_sha256(ds, e, keys) for e in held}}  # fmt: skip
    cache = FeatureCache(feature_cache) if feature_cache is not None else None
    data = load_training_data(ds, cfg, keys, train_eps, world, show_progress=show_progress, hold_pooled=hold_world,
                              relative=tcfg.relative_actions, cache=cache,
                              fingerprint=dataset_rec["fingerprint"])  # fmt: skip
    text = word_table_embeddings(data.instructions, cfg.text_max_tokens, cfg.text_dim, tcfg.text_seed)
    all_instructions = sorted({e.task for e in ds.episodes})
    write_word_table(out / TEXT_EMBEDDINGS_FILE, all_instructions, cfg.text_max_tokens, cfg.text_dim, tcfg.text_seed)

    policy = build_policy(cfg, tcfg.seed)
    if init is not None:
        start_from(policy, init, _trained(cfg), tcfg)
    policy.train()
    if policy.compactor_ema is not None:
        policy.compactor_ema.eval()
    decoder = FlowActionDecoder(ActionDecoderParts.from_policy(policy), decoder_layout(cfg),
                                FlowConfig(num_steps=cfg.flow_steps))  # fmt: skip
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    gen = torch.Generator().manual_seed(tcfg.seed + 1)
    step, log, window = 0, [], {}
    # The weights' average starts at the starting weights (seeded or --init) and is restored on resume.
    average = {k: t.detach().clone() for k, t in policy.state_dict().items()} if tcfg.weights_ema else None
    if has_run and resume and not overwrite:
        step, log, window = _load_resume(out, policy, opt, gen, identity, average)
        logger.info("resuming %s at step %d of %d", out, step, tcfg.steps)
    n = data.num_frames
    weights = frame_weights(data.frame, tcfg)

    def record_at(step: int) -> dict[str, Any]:
        return {
            "format": "copper_probe.training",
            "train_config": dataclasses.asdict(tcfg),
            "dataset": dataset_rec,
            "train_episodes": train_eps,
            "heldout_episodes": held,
            "instructions": all_instructions,
            "text_encoder": {"kind": "word-table", "seed": tcfg.text_seed, "file": TEXT_EMBEDDINGS_FILE},
            "world_encoder": world_record(cfg),
            "frames": n,
            "steps_done": step,
            "complete": step >= tcfg.steps,
            "torch_version": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "parameters": sum(p.numel() for p in params),
            "log": log,
        }

    bar = tqdm(total=tcfg.steps, initial=step, desc=f"train {tcfg.variant}{busy_note()}", unit="step", disable=not show_progress)
    t0 = time.perf_counter()
    done_here = 0
    while step < tcfg.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, tcfg)
        rows = draw_rows(weights, n, tcfg.batch_size, gen)
        loss, parts = training_loss(policy, decoder, data, rows, text, tcfg, gen, world)
        if not math.isfinite(parts["total"]):
            raise UserInputError(f"training diverged at step {step} (loss {parts['total']}); lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, tcfg.grad_clip)
        opt.step()
        if policy.compactor_ema is not None:
            ema_update(policy.compactor_ema, policy.compactor, tcfg.ema_decay)
        if average is not None:
            weights_ema_update(average, policy, weights_ema_decay(tcfg.weights_ema, step))
        step += 1
        done_here += 1
        for k, val in parts.items():
            window[k] = window.get(k, 0.0) + val
        if step % tcfg.log_every == 0 or step == tcfg.steps:
            count = tcfg.log_every if step % tcfg.log_every == 0 else step % tcfg.log_every
            entry = {"step": step, "lr": lr_at(step - 1, tcfg), **{k: v / count for k, v in sorted(window.items())}}
            log.append(entry)
            window = {}
            logger.info("step %d: %s", step, ", ".join(f"{k} {v:.4f}" for k, v in entry.items() if k != "step"))
            bar.set_postfix(loss=f"{entry['total']:.4f}")
            if on_log is not None:
                on_log(entry)
        bar.update(1)
        stopping = stop_after is not None and done_here >= stop_after
        if step % tcfg.checkpoint_every == 0 or step == tcfg.steps or stopping:
            _write_checkpoint(out, _trained(cfg), policy, data.normalization, average)
            # Every checkpoint is a complete folder that evaluate and extract take (``steps_done`` says where).
            atomic_write_text(out / TRAINING_FILE, json.dumps(record_at(step), indent=2, sort_keys=True) + "\n")
            _save_resume(out, step, policy, opt, gen, log, window, identity, averaged=average is not None)
        if stopping:
            break
    bar.close()
    record = record_at(step)
    atomic_write_text(out / TRAINING_FILE, json.dumps(record, indent=2, sort_keys=True) + "\n")
    elapsed = time.perf_counter() - t0
    logger.info("trained %s to step %d in %.1f s (this call, %.2f steps/s)", tcfg.variant, step, elapsed,
                done_here / max(elapsed, 1e-9))  # fmt: skip
    if done_here:
        # Wall-clock speed of this call, beside (not inside) the deterministic record.
        speed = {"steps": done_here, "seconds": round(elapsed, 1), "steps_per_second": round(done_here / elapsed, 3),
                 "torch_threads": torch.get_num_threads(), "frames": n}  # fmt: skip
        atomic_write_text(out / SPEED_FILE, json.dumps(speed, sort_keys=True) + "\n")
    return record


def init_settings(init: str | Path | None) -> dict[str, str]:
    """TrainConfig fields for ``--init CKPT``: the SHA-256 of its weights (checked to exist)."""
    if init is None:
        return {}
    weights = Path(init) / "model.safetensors"
    if not weights.is_file():
        raise UserInputError(f"--init {init}: expected a checkpoint folder written by `copper-probe train`, found no {weights.name}")
    return {"init_sha256": file_sha256(weights)}


def start_from(policy: Any, init: str | Path, cfg: Any, tcfg: TrainConfig) -> None:
    """Load ``init``'s weights into ``policy`` after checking it is the same model (strict keys)."""
    init = Path(init)
    got = file_sha256(init / "model.safetensors") if (init / "model.safetensors").is_file() else None
    if got != tcfg.init_sha256:
        raise UserInputError(f"--init {init}: its model.safetensors has SHA-256 {str(got)[:12]}, the settings say "
                             f"{str(tcfg.init_sha256)[:12]}; pass the checkpoint the settings were made from")  # fmt: skip
    raw = read_toolkit(init)
    theirs, ours = raw.config.to_dict() if raw.config is not None else {}, cfg.to_dict()
    diff = sorted(k for k in set(theirs) | set(ours) if k != "dataset_path" and theirs.get(k) != ours.get(k))
    if diff:
        raise UserInputError(
            f"--init {init} is another model ({', '.join(diff[:6])}{' …' if len(diff) > 6 else ''} differ); "
            "start from a checkpoint trained with the same --variant, --world-pool and dataset cameras"
        )
    policy.load_state_dict(raw.tensors, strict=True)  # the same config builds the same keys
    logger.info("starting %s from the weights of %s", tcfg.variant, init)


def _trained(cfg: Any) -> Any:
    return cfg.replace(untrained=False, init_seed=None)
