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

from copper_probe.data.cameras import map_cameras
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.perturbations import PERTURBATION_NAMES, apply_to_views
from copper_probe.data.sim.env import make_env
from copper_probe.data.sim.generate import (
    WORLD_DEFAULTS,
    episode_seed,
    simulate_episode,
    world_settings,
)
from copper_probe.data.sim.physical import render_moved_camera, render_relit
from copper_probe.data.sim.recipe import dataset_fingerprint, regenerate
from copper_probe.data.sim.scene import LAYOUT_CAMERAS, TASKS
from copper_probe.errors import UserInputError
from copper_probe.extractors.cache import cache_root
from copper_probe.io.features import file_sha256
from copper_probe.metrics.stats import mean_ci
from copper_probe.metrics.surgery import apply_surgery, load_bases
from copper_probe.models.checkpoint import load_policy
from copper_probe.models.flow import (
    ActionDecoderParts,
    FlowActionDecoder,
    FlowConfig,
)
from copper_probe.models.policy import decoder_layout
from copper_probe.models.pretrained import TEXT_EMBEDDINGS_FILE
from copper_probe.models.processor import (
    NormalizationStats,
    apply_zscore,
    chunk_from_relative,
    chunk_to_relative,
    preprocess_views,
    relative_dims,
)
from copper_probe.models.shipped import shipped_name
from copper_probe.models.text_encoder import (
    PrecomputedTextEmbeddings,
    TextEncoderConfig,
)
from copper_probe.training.data import chunk_indices
from copper_probe.training.trainer import (
    BLIND_VARIANTS,
    TRAINING_FILE,
    content_sha256,
    pixel_world_encoder,
)

logger = logging.getLogger(__name__)


# Conditions of the closed-loop study: the clean scene, the five image perturbations of
# PROTOCOL.md section 3 (applied to every observation the policy sees, at the protocol's
# strengths, by the same function extraction applies) and two physical shifts of the
# world (data/sim/physical.py: every camera moved 2 cm to its right; the lights dimmed
# to 0.65 and tinted warm).
PHYSICAL_CONDITIONS = ("moved_camera", "relit")
CONDITIONS = ("clean", *PERTURBATION_NAMES, *PHYSICAL_CONDITIONS)
SURGERY_MODES = ("nuisance", "temporal", "random")


@dataclass(frozen=True)
class EvalConfig:
    """Settings of ``copper-probe evaluate``."""

    rollouts: int = 10  # closed-loop rollouts per task (0: none)
    scene_seed: int = 1000  # base seed of the rollout scenes
    max_frames: int = 96  # frame budget of one rollout
    execute: int = 8  # actions executed from each decoded chunk
    chunk_stride: int = 4  # held-out frames between scored chunks
    seed: int = 0  # base seed of the decoder's start noise
    perturbations: tuple[str, ...] = ()  # conditions beside "clean" (names from CONDITIONS)
    perturbation_seed: int = 0  # base seed of sensor_noise's draws
    surgery: str | None = None  # bases .npz (geometry --export-bases) projected out of z in the loop
    surgery_mode: str = "nuisance"  # which basis: nuisance, temporal or random
    surgery_rank: int = 8  # leading directions removed (0: none)

    def __post_init__(self) -> None:
        for name in ("max_frames", "execute", "chunk_stride"):
            if getattr(self, name) < 1:
                raise UserInputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.rollouts < 0 or self.scene_seed < 0 or self.seed < 0 or self.perturbation_seed < 0:
            raise UserInputError("--rollouts, --scene-seed, --seed and --perturbation-seed must be >= 0")
        object.__setattr__(self, "perturbations", tuple(self.perturbations))
        unknown = [p for p in self.perturbations if p not in CONDITIONS or p == "clean"]
        if unknown:
            raise UserInputError(
                f"--perturbations: unknown condition {unknown[0]!r}; expected some of {', '.join(CONDITIONS[1:])}"
            )
        if len(set(self.perturbations)) != len(self.perturbations):
            raise UserInputError(f"--perturbations: each condition once, got {list(self.perturbations)}")
        if self.surgery_mode not in SURGERY_MODES:
            raise UserInputError(f"--surgery-mode must be one of {', '.join(SURGERY_MODES)}, got {self.surgery_mode!r}")
        if isinstance(self.surgery_rank, bool) or not isinstance(self.surgery_rank, int) or self.surgery_rank < 0:
            raise UserInputError(f"--surgery-rank must be an integer >= 0, got {self.surgery_rank!r}")

    @property
    def conditions(self) -> tuple[str, ...]:
        """"clean" then the perturbations, in CONDITIONS order."""
        return ("clean", *(c for c in CONDITIONS if c in self.perturbations))


# What evaluation reads from a run's training.json (the chunk error also reads its held-out episodes).
RECORD_KEYS = ("train_config", "steps_done", "instructions")


class PolicyRunner:
    """A trained checkpoint with its frozen encoders: frames + state -> action chunk."""

    def __init__(self, checkpoint: str | Path, surgery: str | Path | None = None, surgery_mode: str = "nuisance",
                 surgery_rank: int = 8) -> None:  # fmt: skip

        self.path = Path(checkpoint)
        record_file = self.path / TRAINING_FILE
        if not record_file.is_file():
            raise UserInputError(
                f"{self.path} has no {TRAINING_FILE}; evaluate takes checkpoints written by `copper-probe train`"
            )
        try:
            self.record = json.loads(record_file.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise UserInputError(f"{record_file} is not JSON ({e}); evaluate takes checkpoints written by `copper-probe train`") from None
        missing = [k for k in RECORD_KEYS if not isinstance(self.record, dict) or k not in self.record]
        if missing:
            raise UserInputError(
                f"{record_file} lacks {', '.join(missing)}; evaluate reads the record `copper-probe train` writes "
                "(a run still training has none yet: evaluate it when it finishes)"
            )
        self.blind = (self.record.get("train_config") or {}).get("variant") in BLIND_VARIANTS
        loaded = load_policy(self.path, task="all", dtype=torch.float32)
        self.policy, self.cfg = loaded.policy, loaded.config
        if loaded.normalization is None:
            raise UserInputError(f"{self.path} has no normalisation statistics; it was not written by the trainer")
        self.norm_entries = dict(loaded.normalization)  # {"action", "proprio"}: {"mode", "center", "scale"}
        self.norm = {k: NormalizationStats.from_dict(v) for k, v in self.norm_entries.items()}
        self.relative = relative_dims(self.norm_entries.get("action"))  # action channels stored as a_d - s_d(t)
        self.decoder = FlowActionDecoder(ActionDecoderParts.from_policy(self.policy), decoder_layout(self.cfg),
                                         FlowConfig(num_steps=self.cfg.flow_steps))  # fmt: skip
        self.world = pixel_world_encoder(self.cfg) if self.cfg.use_world else None
        tcfg = TextEncoderConfig(max_length=self.cfg.text_max_tokens, embed_dim=self.cfg.text_dim)
        self.text = PrecomputedTextEmbeddings(self.path / TEXT_EMBEDDINGS_FILE, tcfg)
        self.bases: dict[str, torch.Tensor] | None = None
        self.surgery_mode, self.surgery_rank = surgery_mode, surgery_rank
        self.surgery_record: dict[str, Any] | None = None
        if surgery is not None:
            self.bases = load_surgery(self.path, self.cfg, surgery, surgery_mode, surgery_rank)

            self.surgery_record = {"file": Path(surgery).name, "sha256": file_sha256(surgery), "mode": surgery_mode,
                                   "rank": surgery_rank, "applied_to": "z, channel axis, every decoded chunk"}  # fmt: skip

    def edit_z(self, z: torch.Tensor | None) -> torch.Tensor | None:
        """z_t as the decoder gets it: with the surgery's subspace projected out (rank 0: unchanged)."""
        if z is None or self.bases is None or self.surgery_rank == 0:
            return z

        return apply_surgery(z.double(), self.bases, self.surgery_mode, self.surgery_rank).to(z.dtype)

    @property
    def variant(self) -> str:
        return str(self.cfg.variant)

    @property
    def blue_size(self) -> float:
        """The side of the blue block's base in the world the checkpoint was trained in (its dataset's recipe;
        the 4 cm cube where none is recorded), so closed loop runs in that world."""
        return float(self.sim_world["blue_size"])

    @property
    def sim_world(self) -> dict[str, Any]:
        """``make_env``'s world keywords (blue size, arm start, push mark) of the world the checkpoint was trained in,
        from its dataset's recipe (each at its default where none is recorded), so closed loop runs in that world."""
        recipe = (self.record.get("dataset") or {}).get("recipe") or {}
        return world_settings(recipe.get("simulate"))

    @torch.inference_mode()
    def act(self, images: dict[str, np.ndarray], state: np.ndarray, instruction: str, seed: int,
            row_seeds: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """(physical actions [B, H, A], normalised chunk [B, H, A]) for frames {key: uint8 [B, h, w, 3]}, state [B, P]."""

        cfg = self.cfg
        keys = [v.key for v in cfg.views]
        views = preprocess_views(images, keys, [(v.height, v.width) for v in cfg.views])
        if self.blind:
            views = [torch.zeros_like(x) for x in views]
        b = views[0].shape[0]
        world = self.world([v.unsqueeze(2) for v in views]) if self.world is not None else None
        got = self.text.encode([instruction] * b)
        enc = self.policy.encode(views if cfg.use_vision else None, world, got.embeddings.float(), got.mask,
                                 return_attn=False)  # fmt: skip
        z = self.edit_z(enc.z)
        q = torch.from_numpy(apply_zscore(state, self.norm_entries["proprio"]))
        out = self.decoder.sample(z, enc.v, got.embeddings.float(), got.mask, q, seed=seed,
                                  normalization=self.norm["action"], row_seeds=row_seeds)  # fmt: skip
        # Channels trained relative to the state get it back: the servos take absolute targets.
        return chunk_from_relative(out.actions.numpy(), state, self.relative), out.normalized.numpy()


class PolicyDriver:
    """A checkpoint as the driver of policy-driven simulation (``simulate --policy``): picklable, so
    worker processes each load it once, on first use."""

    def __init__(self, checkpoint: str | Path, runner: PolicyRunner | None = None) -> None:
        self.path = str(checkpoint)
        self._runner = runner  # already loaded (kept in this process only)

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.path, self._runner = state["path"], None

    @property
    def runner(self) -> PolicyRunner:
        if self._runner is None:
            self._runner = PolicyRunner(self.path)
        return self._runner

    def __call__(self, images: dict[str, np.ndarray], state: np.ndarray, instruction: str, seed: int) -> np.ndarray:
        """Physical actions [B, H, A] for frames {key: uint8 [B, h, w, 3]} and state [B, P], decoded at one
        torch thread wherever it runs (results depend on the thread count), so any --workers give one dataset."""
        threads = torch.get_num_threads()
        if threads != 1:
            torch.set_num_threads(1)
        try:
            actions, _ = self.runner.act(images, state, instruction, seed=seed)
        finally:
            if threads != 1:
                torch.set_num_threads(threads)
        return actions


def chunk_error(runner: PolicyRunner, dataset: str | Path | None, ecfg: EvalConfig,
                work_dir: str | Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Held-out action-chunk MSE (normalised units) with the two references.

    The held-out episodes come from ``dataset`` when given; otherwise they are remade from
    the recorded recipe (simulation is deterministic) and checked against the SHA-256 of
    their content recorded at training time.
    """

    held = runner.record["heldout_episodes"]
    if not held:
        raise UserInputError(f"{runner.path} was trained with no held-out episodes; retrain with --holdout-per-task 2")
    horizon = runner.cfg.action_horizon
    per_ep: dict[str, list[float]] = {"policy": [], "mean": [], "hold_state": []}
    a_norm = runner.norm_entries["action"]
    source = "dataset" if dataset is not None else "remade from the recorded recipe"
    for e, (task, length, images_all, states, actions) in zip(held, heldout_episodes(runner, dataset), strict=True):
        ids = list(range(0, length, ecfg.chunk_stride))
        images = {k: v[ids] for k, v in images_all.items()}
        # In the stored form the policy predicts: relative channels as offsets from the chunk's first state.
        rel = runner.relative
        truth = apply_zscore(chunk_to_relative(actions[chunk_indices(length, horizon)[ids]], states[ids], rel), a_norm)
        _, pred = runner.act(images, states[ids], task, seed=ecfg.seed + e)
        hold = apply_zscore(chunk_to_relative(np.repeat(states[ids][:, None, :], horizon, axis=1), states[ids], rel),
                            a_norm)  # fmt: skip
        per_ep["policy"].append(float(np.mean((pred - truth) ** 2)))
        per_ep["mean"].append(float(np.mean(truth**2)))
        per_ep["hold_state"].append(float(np.mean((hold - truth) ** 2)))
    return {"episodes": held, "frames_per_episode_stride": ecfg.chunk_stride, "source": source,
            **{k: {**mean_ci(v), "per_episode": v} for k, v in per_ep.items()}}  # fmt: skip


def remade_dataset(runner: PolicyRunner) -> Path:
    """The checkpoint's training dataset remade from its recipe in the cache (reused when its fingerprint holds)."""

    record = runner.record["dataset"]
    out = cache_root() / "datasets" / str(record["fingerprint"])[:16]
    if (out / "simulation.json").is_file() and dataset_fingerprint(out) == record["fingerprint"]:
        return out
    logger.info("remaking the training dataset of %s in %s", runner.path, out)
    return regenerate(record, out)


def heldout_episodes(runner: PolicyRunner, dataset: str | Path | None) -> Any:
    """Yield (instruction, length, {model camera key: uint8 [T, H, W, 3]}, state [T, P], action [T, A])
    for each held-out episode, from ``dataset`` or remade from the training record's recipe."""

    held = runner.record["heldout_episodes"]
    record = runner.record.get("dataset") or {}
    recipe = record.get("recipe")
    if dataset is None and recipe and (recipe.get("storage") or {}).get("video"):
        # Video frames are not reproduced by re-rendering one episode: remake the whole dataset (deterministic
        # on one machine) into the cache, keyed by its fingerprint, and check the fingerprint.
        dataset = remade_dataset(runner)
    if dataset is not None:
        ds = open_dataset(dataset)
        keys = map_cameras(list(ds.cameras), [v.key for v in runner.cfg.views])
        for e in held:
            info = ds.episode(e)
            table = ds.table(e, [ds.state_key, ds.action_key])
            frames = ds.frames(e, list(range(info.length)), keys)
            images = {k_model.key: frames[k] for k, k_model in zip(keys, runner.cfg.views, strict=True)}
            yield info.task, info.length, images, table[ds.state_key], table[ds.action_key]
        return

    expected = record.get("heldout_sha256") or {}
    if not recipe or not expected:
        raise UserInputError(
            f"{runner.path} records no recipe for its training dataset, so its held-out episodes cannot be "
            "remade; pass the dataset with --dataset DS, or --closed-loop-only"
        )
    sim = recipe["simulate"]
    sizes = {c: (h, w) for c, h, w in sim.get("image_sizes") or ()}
    for e in held:
        task = sim["tasks"][e // sim["episodes_per_task"]]
        i = e % sim["episodes_per_task"]
        ep = simulate_episode(task, sim["layout"], episode_seed(sim["seed"], task, i), frames=sim["frames"],
                              fps=sim["fps"], image_sizes=sizes, action_noise=float(sim.get("action_noise", 0.0)),
                              **runner.sim_world)  # fmt: skip
        keys = [v.key for v in runner.cfg.views]
        images = {k: ep.episode[k] for k in keys}
        state, action = ep.episode["observation.state"], ep.episode["action"]
        got = content_sha256([images[k] for k in keys], state, action)
        if got != expected.get(str(e)):
            raise UserInputError(
                f"held-out episode {e} remade from the recipe differs from the one {runner.path} was trained "
                f"beside (content SHA-256 {got[:12]} vs {str(expected.get(str(e)))[:12]}: another MuJoCo or "
                f"toolkit version); make the dataset with `{recipe['command']}` and pass --dataset, or "
                "--closed-loop-only"
            )
        yield ep.episode["task"], int(state.shape[0]), images, state, action


def observe(env: Any, condition: str, *, seed: int = 0, episode: int = 0, frame: int = 0) -> dict[str, np.ndarray]:
    """What the policy sees under ``condition``: camera -> uint8 [H, W, 3].

    Image perturbations go through ``apply_to_views`` (the function extraction applies,
    PROTOCOL.md section 3's default strengths; sensor noise keyed by (seed, episode,
    frame, view)); the physical conditions re-render the scene.
    """

    if condition == "clean":
        return env.render()
    if condition in PERTURBATION_NAMES:
        clean = env.render()
        cams = list(clean)
        views = apply_to_views(condition, [clean[c] for c in cams], seed=seed, episode=episode, frame=frame)
        return dict(zip(cams, views, strict=True))

    if condition == "moved_camera":
        return render_moved_camera(env, (0.02, 0.0, 0.0))
    if condition == "relit":
        return render_relit(env, 0.65, (1.0, 0.85, 0.7))
    raise UserInputError(f"unknown condition {condition!r}; expected one of {', '.join(CONDITIONS)}")


def rollout_batch(envs: Sequence[Any], act: Callable[..., tuple[np.ndarray, Any]], ecfg: EvalConfig,
                  noise_seeds: Sequence[int], condition: str = "clean", episodes: Sequence[int] | None = None
                  ) -> list[dict[str, Any]]:  # fmt: skip
    """Closed-loop episodes of several scenes of one task in lockstep: every scene still running
    gets its observation (under ``condition``) and state, one batched decode gives each its chunk,
    and each executes the chunk's first ``ecfg.execute`` actions, until its task succeeds or
    ``ecfg.max_frames`` frames pass.

    ``act(images {key: uint8 [B, h, w, 3]}, state [B, P], instruction, seed=..., row_seeds=[...])``
    returns (actions [B, H, A], anything); scene i's chunk k is decoded with start-noise seed
    ``noise_seeds[i] + k``, whatever else is in the batch.
    """
    n = len(envs)
    episodes = list(episodes) if episodes is not None else list(range(n))
    success, done = [False] * n, [False] * n
    frames, chunks = [0] * n, [0] * n
    while not all(done):
        active = [i for i in range(n) if not done[i]]
        seen = [observe(envs[i], condition, seed=ecfg.perturbation_seed, episode=episodes[i], frame=frames[i])
                for i in active]  # fmt: skip
        images = {f"observation.images.{c}": np.stack([o[c] for o in seen]) for c in seen[0]}
        state = np.stack([envs[i].state() for i in active])
        seeds = [noise_seeds[i] + chunks[i] for i in active]
        actions, _ = act(images, state, envs[active[0]].instruction, seed=seeds[0], row_seeds=seeds)
        for j, i in enumerate(active):
            chunks[i] += 1
            for a in actions[j, : ecfg.execute]:
                envs[i].step(a)
                frames[i] += 1
                if envs[i].success():
                    success[i] = True
                    break
                if frames[i] >= ecfg.max_frames:
                    break
            done[i] = success[i] or frames[i] >= ecfg.max_frames
    return [{"success": success[i], "frames": frames[i], "chunks": chunks[i]} for i in range(n)]


def rollout(env: Any, act: Callable[..., tuple[np.ndarray, Any]], ecfg: EvalConfig, noise_seed: int = 0
            ) -> dict[str, Any]:  # fmt: skip
    """One closed-loop episode (a batch of one scene); ``act(images, state, instruction, seed=...)``."""

    def one(images: Any, state: Any, instruction: str, seed: int, row_seeds: Any = None) -> tuple[np.ndarray, Any]:
        return act(images, state, instruction, seed=seed)

    return rollout_batch([env], one, ecfg, [noise_seed])[0]


def wilson_interval(successes: int, n: int) -> list[float] | None:
    """95% Wilson score interval of a success rate (None for n = 0)."""
    if n == 0:
        return None
    z = 1.959963984540054
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [float(max(centre - half, 0.0)), float(min(centre + half, 1.0))]


def _paired_drop(clean: Sequence[bool], other: Sequence[bool]) -> dict[str, Any]:
    """clean − condition success over the same scenes: mean, Student-t 95% half-width, n."""
    diffs = [float(a) - float(b) for a, b in zip(clean, other, strict=True)]
    return mean_ci(diffs)


def scene_layout(runner: PolicyRunner) -> tuple[str, dict[str, tuple[int, int]]]:
    """(the simulated camera layout, camera -> (height, width)) of the checkpoint's views."""
    cams = [v.key.removeprefix("observation.images.") for v in runner.cfg.views]
    layout = next((name for name, c in LAYOUT_CAMERAS.items() if list(c) == cams), None)
    if layout is None:
        raise UserInputError(f"{runner.path} views {cams} match no simulated camera layout")
    return layout, {c: (v.height, v.width) for c, v in zip(cams, runner.cfg.views, strict=True)}


def noise_seeds(ecfg: EvalConfig) -> list[int]:
    """The decoder's start-noise seed of each scene of a task's rollouts (chunk k of scene i: seed i's + k)."""
    return [ecfg.seed + 7919 * i for i in range(ecfg.rollouts)]


def closed_loop(runner: PolicyRunner, ecfg: EvalConfig, show_progress: bool = False) -> dict[str, Any]:
    """Success of ``ecfg.rollouts`` rollouts per task from fixed scene seeds, in every condition."""
    from tqdm import tqdm


    by_instruction = {v: k for k, v in TASKS.items()}
    tasks = [by_instruction[i] for i in runner.record["instructions"] if i in by_instruction]
    if not tasks:
        raise UserInputError(f"{runner.path} was not trained on simulated tasks ({', '.join(TASKS)}); no rollouts")
    layout, sizes = scene_layout(runner)
    jobs = [(cond, t) for cond in ecfg.conditions for t in tasks]
    bar = tqdm(total=len(jobs) * ecfg.rollouts, desc=f"rollouts {runner.variant}", unit="rollout",
               disable=not show_progress)  # fmt: skip
    results: dict[str, dict[str, list[dict[str, Any]]]] = {c: {} for c in ecfg.conditions}
    for cond, task in jobs:
        seeds = [episode_seed(ecfg.scene_seed, task, i) for i in range(ecfg.rollouts)]
        envs = [make_env(task, layout, seed, image_sizes=sizes, **runner.sim_world) for seed in seeds]
        try:
            runs = rollout_batch(envs, runner.act, ecfg, noise_seeds(ecfg),
                                 condition=cond, episodes=list(range(ecfg.rollouts)))  # fmt: skip
        finally:
            for env in envs:
                env.close()
        results[cond][task] = [{"seed": seed, **run} for seed, run in zip(seeds, runs, strict=True)]
        bar.update(ecfg.rollouts)
    bar.close()

    def summary(rows_by_task: dict[str, list[dict[str, Any]]], clean: dict[str, list[dict[str, Any]]] | None
                ) -> dict[str, Any]:  # fmt: skip
        out: dict[str, Any] = {"tasks": {}}
        total = n = 0
        all_ok, all_clean = [], []
        for task, rows in rows_by_task.items():
            wins = sum(r["success"] for r in rows)
            total, n = total + wins, n + len(rows)
            out["tasks"][task] = {"successes": wins, "rollouts": len(rows), "rate": wins / max(len(rows), 1),
                                  "runs": rows}  # fmt: skip
            all_ok += [r["success"] for r in rows]
            if clean is not None:
                all_clean += [r["success"] for r in clean[task]]
        out.update({"successes": total, "rollouts": n, "rate": total / max(n, 1), "rate_ci95": wilson_interval(total, n)})
        if clean is not None:
            out["drop_from_clean"] = _paired_drop(all_clean, all_ok)
        return out

    out: dict[str, Any] = {"layout": layout, "scene_seed": ecfg.scene_seed, **summary(results["clean"], None)}
    out.update({k: v for k, v in runner.sim_world.items() if v != WORLD_DEFAULTS[k]})  # the world, where not the default
    if len(ecfg.conditions) > 1:
        out["conditions"] = {c: summary(results[c], results["clean"] if c != "clean" else None)
                             for c in ecfg.conditions}  # fmt: skip
    if runner.surgery_record is not None:
        out["surgery"] = runner.surgery_record
    return out


def load_surgery(path: Path, cfg: Any, surgery: str | Path, mode: str, rank: int) -> dict[str, torch.Tensor]:
    """The bases for surgery in the loop, checked against the policy (z present, width, rank)."""

    if not cfg.use_world:
        raise UserInputError(f"--surgery edits z, which variant {cfg.variant!r} ({path}) does not have")
    bases = load_bases(surgery)
    if bases["mean"].shape[0] != cfg.compact_dim:
        raise UserInputError(
            f"surgery bases {surgery} are {bases['mean'].shape[0]} wide; z of {path} has {cfg.compact_dim} channels; "
            "fit them with geometry --export-bases on this variant's own export"
        )
    if rank > bases[f"{mode}_basis"].shape[1]:
        raise UserInputError(
            f"--surgery-rank {rank} exceeds the rank {bases[f'{mode}_basis'].shape[1]} of {surgery}; "
            "pass a smaller rank or refit the bases with a larger --rank"
        )
    return bases


def evaluate_many(checkpoints: Sequence[str | Path], ecfg: EvalConfig, dataset: str | Path | None = None,
                  show_progress: bool = False, chunks: bool = True, work_dir: str | Path | None = None
                  ) -> dict[str, Any]:  # fmt: skip
    """Both measurements for every checkpoint; keyed by variant name (the folder name on a clash).

    ``chunks=False`` skips the held-out chunk error (closed loop only: no dataset needed).
    Every checkpoint is opened (and the surgery bases checked) before any rollout runs.
    """
    config = {k: v for k, v in asdict(ecfg).items() if k != "surgery"}
    config["perturbations"] = list(ecfg.perturbations)
    config["surgery"] = Path(ecfg.surgery).name if ecfg.surgery is not None else None
    out: dict[str, Any] = {"config": config, "conditions": list(ecfg.conditions), "variants": {}}
    runners = [PolicyRunner(c, ecfg.surgery, ecfg.surgery_mode, ecfg.surgery_rank) for c in checkpoints]
    for ckpt, runner in zip(checkpoints, runners, strict=True):
        name = runner.variant if runner.variant not in out["variants"] else Path(ckpt).name
        entry: dict[str, Any] = {"checkpoint": _portable(ckpt), "steps": runner.record["steps_done"]}
        if chunks:
            entry["chunk_error"] = chunk_error(runner, dataset, ecfg, work_dir=work_dir)
        if ecfg.rollouts:
            entry["closed_loop"] = closed_loop(runner, ecfg, show_progress)
        out["variants"][name] = entry
        logger.info("evaluated %s", name)
    return out


def _portable(path: str | Path) -> str:
    """A checkpoint as users name it: a shipped variant by its name, else the path as given."""

    return shipped_name(path) or str(path)


