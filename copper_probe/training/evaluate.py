"""Do the trained policies act? Held-out action-chunk error and closed-loop success.

* **Action-chunk error**: on the episodes ``copper-probe train`` held out, every
  ``chunk_stride``-th frame, the chunk decoded by the 10-step Euler decoder (start
  noise seeded per frame) against the recorded chunk a_{t:t+H} (the last action
  repeated past the end, as in training), as the mean squared error in the training
  normalisation (z-scored channels: 1.0 is the error of always predicting the mean).
  Per episode, then mean ± Student-t 95% CI over episodes; the same for two
  references computed on the same frames: the training mean (0 in normalised units)
  and holding the current state as the target (q_t repeated).
* **Closed loop**: rollouts in the MuJoCo world from fixed scene seeds (episode
  seeds derived from ``scene_seed``, disjoint from the training dataset's when the
  base seeds differ), decoding a chunk from the current frames and state, executing
  its first ``execute`` actions, until the task succeeds or ``max_frames`` pass.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvalConfig:
    """Settings of ``copper-probe evaluate``."""

    rollouts: int = 10  # closed-loop rollouts per task (0: none)
    scene_seed: int = 1000  # base seed of the rollout scenes
    max_frames: int = 96  # frame budget of one rollout
    execute: int = 8  # actions executed from each decoded chunk
    chunk_stride: int = 4  # held-out frames between scored chunks
    seed: int = 0  # base seed of the decoder's start noise

    def __post_init__(self) -> None:
        for name in ("max_frames", "execute", "chunk_stride"):
            if getattr(self, name) < 1:
                raise UserInputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.rollouts < 0 or self.scene_seed < 0 or self.seed < 0:
            raise UserInputError("--rollouts, --scene-seed and --seed must be >= 0")


class PolicyRunner:
    """A trained checkpoint with its frozen encoders: frames + state -> action chunk."""

    def __init__(self, checkpoint: str | Path) -> None:
        from copper_probe.models.checkpoint import load_policy
        from copper_probe.models.flow import (
            ActionDecoderParts,
            FlowActionDecoder,
            FlowConfig,
            NormalizationStats,
        )
        from copper_probe.models.policy import decoder_layout
        from copper_probe.models.text_encoder import TEXT_EMBEDDINGS_FILE, PrecomputedTextEmbeddings, TextEncoderConfig
        from copper_probe.training.trainer import TRAINING_FILE, pixel_world_encoder

        self.path = Path(checkpoint)
        record_file = self.path / TRAINING_FILE
        if not record_file.is_file():
            raise UserInputError(
                f"{self.path} has no {TRAINING_FILE}; evaluate takes checkpoints written by `copper-probe train`"
            )
        self.record = json.loads(record_file.read_text(encoding="utf-8"))
        loaded = load_policy(self.path, task="all", dtype=torch.float32)
        self.policy, self.cfg = loaded.policy, loaded.config
        if loaded.normalization is None:
            raise UserInputError(f"{self.path} has no normalisation statistics; it was not written by the trainer")
        self.norm_entries = dict(loaded.normalization)  # {"action", "proprio"}: {"mode", "center", "scale"}
        self.norm = {k: NormalizationStats.from_dict(v) for k, v in self.norm_entries.items()}
        self.decoder = FlowActionDecoder(ActionDecoderParts.from_policy(self.policy), decoder_layout(self.cfg),
                                         FlowConfig(num_steps=self.cfg.flow_steps))  # fmt: skip
        self.world = pixel_world_encoder(self.cfg) if self.cfg.use_world else None
        tcfg = TextEncoderConfig(max_length=self.cfg.text_max_tokens, embed_dim=self.cfg.text_dim)
        self.text = PrecomputedTextEmbeddings(self.path / TEXT_EMBEDDINGS_FILE, tcfg)

    @property
    def variant(self) -> str:
        return str(self.cfg.variant)

    @torch.inference_mode()
    def act(self, images: dict[str, np.ndarray], state: np.ndarray, instruction: str, seed: int
            ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """(physical actions [B, H, A], normalised chunk [B, H, A]) for frames {key: uint8 [B, h, w, 3]}, state [B, P]."""
        from copper_probe.data.episodes import preprocess_views
        from copper_probe.training.data import apply_zscore

        cfg = self.cfg
        keys = [v.key for v in cfg.views]
        views = preprocess_views(images, keys, [(v.height, v.width) for v in cfg.views])
        b = views[0].shape[0]
        world = self.world([v.unsqueeze(2) for v in views]) if self.world is not None else None
        got = self.text.encode([instruction] * b)
        enc = self.policy.encode(views if cfg.use_vision else None, world, got.embeddings.float(), got.mask,
                                 return_attn=False)  # fmt: skip
        q = torch.from_numpy(apply_zscore(state, self.norm_entries["proprio"]))
        out = self.decoder.sample(enc.z, enc.v, got.embeddings.float(), got.mask, q, seed=seed,
                                  normalization=self.norm["action"])  # fmt: skip
        return out.actions.numpy(), out.normalized.numpy()


def _ci(values: Sequence[float]) -> dict[str, Any]:
    """{"mean", "sd", "n", "ci95"} over episodes (Student-t half-width; None for one episode)."""
    from copper_probe.metrics.stats import ci95_halfwidth, summarize

    return {**summarize(values), "ci95": ci95_halfwidth(values)}


def chunk_error(runner: PolicyRunner, dataset: str | Path | None, ecfg: EvalConfig) -> dict[str, Any]:
    """Held-out action-chunk MSE (normalised units) with the two references."""
    from copper_probe.data.episodes import map_cameras
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import apply_zscore, chunk_indices

    ds = open_dataset(dataset if dataset is not None else runner.record["dataset"]["path"])
    held = runner.record["heldout_episodes"]
    if not held:
        raise UserInputError(f"{runner.path} was trained with no held-out episodes; retrain with --holdout-per-task 2")
    keys = map_cameras(list(ds.cameras), [v.key for v in runner.cfg.views])
    horizon = runner.cfg.action_horizon
    per_ep: dict[str, list[float]] = {"policy": [], "mean": [], "hold_state": []}
    a_norm = runner.norm_entries["action"]
    for e in held:
        info = ds.episode(e)
        table = ds.table(e, [ds.state_key, ds.action_key])
        actions, states = table[ds.action_key], table[ds.state_key]
        ids = list(range(0, info.length, ecfg.chunk_stride))
        frames = ds.frames(e, ids, keys)
        images = {k_model.key: frames[k] for k, k_model in zip(keys, runner.cfg.views, strict=True)}
        truth = apply_zscore(actions, a_norm)[chunk_indices(info.length, horizon)[ids]]  # (n, H, A)
        _, pred = runner.act(images, states[ids], info.task, seed=ecfg.seed + e)
        hold = apply_zscore(np.repeat(states[ids][:, None, :], horizon, axis=1), a_norm)
        per_ep["policy"].append(float(np.mean((pred - truth) ** 2)))
        per_ep["mean"].append(float(np.mean(truth**2)))
        per_ep["hold_state"].append(float(np.mean((hold - truth) ** 2)))
    return {"episodes": held, "frames_per_episode_stride": ecfg.chunk_stride,
            **{k: {**_ci(v), "per_episode": v} for k, v in per_ep.items()}}  # fmt: skip


def rollout(env: Any, act: Callable[..., tuple[np.ndarray, Any]], ecfg: EvalConfig, noise_seed: int = 0
            ) -> dict[str, Any]:  # fmt: skip
    """One closed-loop episode: decode a chunk from the current frames and state, execute its first
    ``ecfg.execute`` actions, repeat until the task succeeds or ``ecfg.max_frames`` frames pass.

    ``act(images {key: uint8 [1, h, w, 3]}, state [1, P], instruction, seed=...)`` returns
    (actions [1, H, A], anything); chunk k is decoded with seed ``noise_seed + k``.
    """
    success, frames, chunk = False, 0, 0
    while frames < ecfg.max_frames and not success:
        images = {f"observation.images.{c}": img[None] for c, img in env.render().items()}
        actions, _ = act(images, env.state()[None], env.instruction, seed=noise_seed + chunk)
        chunk += 1
        for a in actions[0, : ecfg.execute]:
            env.step(a)
            frames += 1
            if env.success():
                success = True
                break
            if frames >= ecfg.max_frames:
                break
    return {"success": success, "frames": frames, "chunks": chunk}


def closed_loop(runner: PolicyRunner, ecfg: EvalConfig, show_progress: bool = False) -> dict[str, Any]:
    """Success of ``ecfg.rollouts`` rollouts per task from fixed scene seeds."""
    from tqdm import tqdm

    from copper_probe.data.sim.env import make_env
    from copper_probe.data.sim.generate import episode_seed
    from copper_probe.data.sim.scene import LAYOUT_CAMERAS, TASKS

    by_instruction = {v: k for k, v in TASKS.items()}
    tasks = [by_instruction[i] for i in runner.record["instructions"] if i in by_instruction]
    if not tasks:
        raise UserInputError(f"{runner.path} was not trained on simulated tasks ({', '.join(TASKS)}); no rollouts")
    cams = [v.key.removeprefix("observation.images.") for v in runner.cfg.views]
    layout = next((name for name, c in LAYOUT_CAMERAS.items() if list(c) == cams), None)
    if layout is None:
        raise UserInputError(f"{runner.path} views {cams} match no simulated camera layout")
    sizes = {c: (v.height, v.width) for c, v in zip(cams, runner.cfg.views, strict=True)}
    out: dict[str, Any] = {"layout": layout, "scene_seed": ecfg.scene_seed, "tasks": {}}
    jobs = [(t, i) for t in tasks for i in range(ecfg.rollouts)]
    bar = tqdm(jobs, desc=f"rollouts {runner.variant}", unit="rollout", disable=not show_progress)
    results: dict[str, list[dict[str, Any]]] = {t: [] for t in tasks}
    for task, i in bar:
        seed = episode_seed(ecfg.scene_seed, task, i)
        with make_env(task, layout, seed, image_sizes=sizes) as env:
            run = rollout(env, runner.act, ecfg, noise_seed=ecfg.seed + 7919 * i)
        results[task].append({"seed": seed, **run})
    total = 0
    for task, rows in results.items():
        wins = sum(r["success"] for r in rows)
        total += wins
        out["tasks"][task] = {"successes": wins, "rollouts": len(rows), "rate": wins / max(len(rows), 1), "runs": rows}
    out["successes"], out["rollouts"] = total, len(jobs)
    out["rate"] = total / max(len(jobs), 1)
    return out


def evaluate_many(checkpoints: Sequence[str | Path], ecfg: EvalConfig, dataset: str | Path | None = None,
                  show_progress: bool = False) -> dict[str, Any]:  # fmt: skip
    """Both measurements for every checkpoint; keyed by variant name (the folder name on a clash)."""
    out: dict[str, Any] = {"config": asdict(ecfg), "variants": {}}
    for ckpt in checkpoints:
        runner = PolicyRunner(ckpt)
        name = runner.variant if runner.variant not in out["variants"] else Path(ckpt).name
        entry = {"checkpoint": str(ckpt), "steps": runner.record["steps_done"],
                 "chunk_error": chunk_error(runner, dataset, ecfg)}  # fmt: skip
        if ecfg.rollouts:
            entry["closed_loop"] = closed_loop(runner, ecfg, show_progress)
        out["variants"][name] = entry
        logger.info("evaluated %s", name)
    return out


def format_table(result: dict[str, Any]) -> str:
    """The evaluation as a text table (one row per variant)."""
    rows = []
    tasks: list[str] = []
    for v in result["variants"].values():
        for t in v.get("closed_loop", {}).get("tasks", {}):
            if t not in tasks:
                tasks.append(t)
    header = ["variant", "steps", "chunk MSE (held-out)", "ref: mean", "ref: hold state", *tasks, "success"]
    for name, v in result["variants"].items():
        ce = v["chunk_error"]
        half = ce["policy"]["ci95"]
        cells = [name, str(v["steps"]), f"{ce['policy']['mean']:.3f}" + (f" ± {half:.3f}" if half is not None else ""),
                 f"{ce['mean']['mean']:.3f}", f"{ce['hold_state']['mean']:.3f}"]  # fmt: skip
        cl = v.get("closed_loop")
        for t in tasks:
            r = cl["tasks"].get(t) if cl else None
            cells.append(f"{r['successes']}/{r['rollouts']}" if r else "-")
        cells.append(f"{cl['successes']}/{cl['rollouts']}" if cl else "-")
        rows.append(cells)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)
