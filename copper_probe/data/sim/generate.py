"""Roll the scripted experts out and write the episodes as a LeRobot v3.0 dataset.

Episode order is task-major (the tasks as given, then episode 0..N-1 of each). An
episode's seed is a hash (numpy ``SeedSequence``) of (base seed, the task's index in
:data:`~copper_probe.data.sim.scene.TASKS`, episode number), so asking for fewer
tasks or episodes never changes the episodes that remain.

At frame t an episode records the images and state, then the expert's action a_t
(the targets commanded for frame t+1) and steps the simulator.

Files beside the dataset (inside ``OUT``):

- ``OUT/simulation.json``: the configuration, the toolkit version and, per episode,
  its index, task, seed and whether the expert succeeded.
- with masks: ``OUT/masks/info.json`` (class names and cameras) and
  ``OUT/masks/episode_XXXXXX/<camera>.npz``, one array ``mask`` uint8 [T, H, W] per
  camera, frame t aligned with frame t of the dataset's video/images.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from copper_probe import __version__
from copper_probe._atomic import (
    atomic_path,
    atomic_write_text,
    check_writable_folder,
    place_error,
    place_failure,
)
from copper_probe.data.lerobot_write import write_dataset
from copper_probe.data.sim.env import (
    ARM_START_DEFAULT,
    MASK_CLASSES,
    check_arm_start,
    check_blue_size,
    check_finger_width,
    check_push_mark,
    make_env,
)
from copper_probe.data.sim.expert import ReplanningExpert, expert
from copper_probe.data.sim.scene import (
    BLUE_SIZE_DEFAULT,
    FINGER_WIDTH_DEFAULT,
    LAYOUT_CAMERAS,
    TASKS,
    check_task,
    make_layout,
)
from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

ROBOT_TYPE = "copper_sim_cartesian_arm"


@dataclass(frozen=True)
class SimulateConfig:
    """What ``copper-probe simulate`` makes."""

    tasks: tuple[str, ...]  # task names from TASKS, in episode order
    episodes_per_task: int  # episodes of each task, >= 1
    layout: str = "robotwin"  # camera layout: "robotwin" (3 views) or "libero" (2 views)
    seed: int = 0  # base seed; every episode's seed derives from it
    frames: int = 64  # frames per episode
    fps: int = 10  # frames per second of the dataset and the control loop
    image_sizes: tuple[tuple[str, int, int], ...] = field(default=())  # (camera, height, width) overrides
    masks: bool = False  # also render segmentation masks
    action_noise: float = 0.0  # sd (m) of the seeded offsets added to the executed actions (labels stay clean)
    policy: str | None = None  # checkpoint that drives the policy-driven episodes (DAgger), as given
    policy_sha256: str | None = None  # SHA-256 of that checkpoint's model.safetensors
    policy_episodes_per_task: int = 0  # policy-driven, expert-labelled episodes of each task, after the expert's
    policy_execute: int = 8  # actions of each decoded chunk the policy executes before it decodes again
    blue_size: float = BLUE_SIZE_DEFAULT  # side (m) of the blue block's base: the 4 cm cube, or a wider slab
    arm_start: str = ARM_START_DEFAULT  # the arm's start region (env.ARM_STARTS): "over" or "behind" the objects
    push_mark: bool = False  # draw the red block's start footprint in the push task (its goal then shows)
    finger_width: float = FINGER_WIDTH_DEFAULT  # width (m) of each finger pad across the closing direction

    def __post_init__(self) -> None:
        if not self.tasks:
            raise UserInputError(f"tasks: expected at least one of {', '.join(TASKS)}, got none")
        for task in self.tasks:
            check_task(task)
        if len(set(self.tasks)) != len(self.tasks):
            raise UserInputError(f"tasks: expected each task once, got {list(self.tasks)}; remove the repeats")
        if not isinstance(self.episodes_per_task, int) or self.episodes_per_task < 1:
            raise UserInputError(
                f"episodes per task: expected an integer >= 1, got {self.episodes_per_task!r}; pass e.g. --episodes-per-task 10"
            )
        if self.layout not in LAYOUT_CAMERAS:
            raise UserInputError(f"unknown layout {self.layout!r}: expected one of {', '.join(LAYOUT_CAMERAS)}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise UserInputError(f"seed: expected an integer from 0 to 2**32-1, got {self.seed!r}")
        if not isinstance(self.frames, int) or not 2 <= self.frames <= 10_000:
            raise UserInputError(f"frames: expected an integer from 2 to 10000, got {self.frames!r}")
        if not isinstance(self.fps, int) or not 1 <= self.fps <= 50:
            raise UserInputError(f"fps: expected an integer from 1 to 50, got {self.fps!r}")
        if not isinstance(self.action_noise, (int, float)) or not 0.0 <= self.action_noise <= 0.05:
            raise UserInputError(
                f"action noise: expected a standard deviation from 0 to 0.05 m, got {self.action_noise!r}; "
                "pass e.g. --action-noise 0.01"
            )
        if isinstance(self.policy_episodes_per_task, bool) or not isinstance(self.policy_episodes_per_task, int) \
                or self.policy_episodes_per_task < 0:  # fmt: skip
            raise UserInputError(
                f"policy episodes per task: expected an integer >= 0, got {self.policy_episodes_per_task!r}; "
                "pass e.g. --policy-episodes-per-task 100"
            )
        if (self.policy is None) != (self.policy_episodes_per_task == 0):
            raise UserInputError(
                "--policy and --policy-episodes-per-task go together: expected a checkpoint and a count >= 1, got "
                f"{self.policy!r} and {self.policy_episodes_per_task}; pass both, e.g. --policy RUN "
                "--policy-episodes-per-task 100"
            )
        if isinstance(self.policy_execute, bool) or not isinstance(self.policy_execute, int) \
                or not 1 <= self.policy_execute <= 64:  # fmt: skip
            raise UserInputError(f"policy execute: expected an integer from 1 to 64, got {self.policy_execute!r}")
        check_blue_size(self.blue_size)
        check_arm_start(self.arm_start)
        check_finger_width(self.finger_width)
        check_push_mark(self.push_mark)
        make_layout(self.layout, self.sizes())

    def sizes(self) -> dict[str, tuple[int, int]]:
        """The image-size overrides as camera -> (height, width)."""
        return {cam: (h, w) for cam, h, w in self.image_sizes}


@dataclass
class SimulatedEpisode:
    """One rolled-out episode."""

    episode: dict[str, Any]  # the writer's episode dict: task, observation.images.<cam>, state, action
    masks: dict[str, np.ndarray] | None  # camera -> uint8 [T, H, W], or None without masks
    seed: int  # the episode's seed
    success: bool  # expert-driven: whether the task's goal held at the last frame; policy-driven: whether it held at any frame
    driver: str = "expert"  # who drove the arm: "expert" (the scripted expert) or "policy" (labels from the replanning expert)


NOISE_SEGMENT = 8  # frames between two draws of the executed-action offset


# The world's settings that a dataset's recipe records only away from their defaults; evaluate runs in that world.
WORLD_DEFAULTS: dict[str, Any] = {"blue_size": BLUE_SIZE_DEFAULT, "arm_start": ARM_START_DEFAULT, "push_mark": False,
                                  "finger_width": FINGER_WIDTH_DEFAULT}  # fmt: skip


def config_record(config: SimulateConfig) -> dict[str, Any]:
    """The settings as simulation.json records them: every field, less the world's settings at their defaults
    (``blue_size``, ``arm_start``, ``push_mark``, ``finger_width``), so the records of datasets made before those settings existed,
    and their recipes and fingerprints, stay as they were."""
    out = asdict(config)
    for key, default in WORLD_DEFAULTS.items():
        if out[key] == default:
            del out[key]
    return out


def world_settings(simulate: dict[str, Any] | None) -> dict[str, Any]:
    """``make_env``'s world keywords (blue_size, arm_start, push_mark, finger_width) from a recorded simulate config, defaults filled."""
    simulate = simulate or {}
    return {key: simulate.get(key, default) for key, default in WORLD_DEFAULTS.items()}


def episode_seed(seed: int, task: str, episode: int) -> int:
    """The seed of episode ``episode`` of ``task`` under base seed ``seed`` (a 32-bit hash)."""
    check_task(task)
    task_index = list(TASKS).index(task)
    return int(np.random.SeedSequence([seed, task_index, episode]).generate_state(1)[0])


def _recorded(env: Any, images: dict[str, list[np.ndarray]], seg: dict[str, list[np.ndarray]] | None,
              states: list[np.ndarray], actions: list[np.ndarray], *, success: bool, driver: str) -> SimulatedEpisode:  # fmt: skip
    """The frames recorded per camera, state and action, stacked into the writer's episode dict."""
    episode: dict[str, Any] = {"task": env.instruction}
    for cam in env.cameras:
        episode[f"observation.images.{cam}"] = np.stack(images[cam])  # [T, H, W, 3]
    episode["observation.state"] = np.stack(states)  # [T, 5]
    episode["action"] = np.stack(actions)  # [T, 5]
    masks = {cam: np.stack(seg[cam]) for cam in env.cameras} if seg is not None else None
    return SimulatedEpisode(episode=episode, masks=masks, seed=env.seed, success=success, driver=driver)


def simulate_episode(
    task: str,
    layout: str,
    seed: int,
    *,
    frames: int = 64,
    fps: int = 10,
    image_sizes: dict[str, tuple[int, int]] | None = None,
    masks: bool = False,
    action_noise: float = 0.0,
    blue_size: float = BLUE_SIZE_DEFAULT,
    arm_start: str = ARM_START_DEFAULT,
    push_mark: bool = False,
    finger_width: float = FINGER_WIDTH_DEFAULT,
) -> SimulatedEpisode:
    """Roll out the scripted expert for ``frames`` frames.

    With ``action_noise`` > 0 the arm executes the expert's command plus a seeded offset
    (noise injection into the demonstrator, as in DART): every ``NOISE_SEGMENT`` frames
    an offset is drawn, zero with probability 1/2, else normal with sd ``action_noise``
    in x and y and half that in z; yaw and gripper are never perturbed. The recorded
    action is the expert's clean command, so the data label how to recover from states
    the expert alone would not visit. The offsets come from a generator seeded by the
    episode's seed, so the episode stays deterministic.

    The episode dict holds ``observation.images.<cam>`` uint8 [T, H, W, 3],
    ``observation.state`` float32 [T, 5], ``action`` float32 [T, 5] and ``task``.
    """

    with make_env(task, layout, seed, image_sizes=image_sizes, fps=fps, blue_size=blue_size, arm_start=arm_start,
                  push_mark=push_mark, finger_width=finger_width) as env:  # fmt: skip
        policy = expert(env)
        images: dict[str, list[np.ndarray]] = {cam: [] for cam in env.cameras}
        seg: dict[str, list[np.ndarray]] = {cam: [] for cam in env.cameras}
        states, actions = [], []
        noise_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 0xDA27])))
        offset = np.zeros(5)
        for t in range(frames):
            if action_noise > 0 and t % NOISE_SEGMENT == 0:
                draw = noise_rng.normal(0.0, action_noise, size=3) * (1.0, 1.0, 0.5)
                keep = noise_rng.random() < 0.5
                offset[:3] = draw if keep else 0.0
            for cam, img in env.render().items():
                images[cam].append(img)
            if masks:
                for cam, mask in env.render_masks().items():
                    seg[cam].append(mask)
            states.append(env.state())
            action = policy.act()
            actions.append(action)
            env.step(action + offset.astype(np.float32) if action_noise > 0 else action)
        return _recorded(env, images, seg if masks else None, states, actions, success=env.success(), driver="expert")


# (images {"observation.images.<cam>": uint8 [1, H, W, 3]}, state [1, 5], instruction, seed=) -> actions [1, H, 5]
Driver = Callable[..., np.ndarray]


def driven_episode(
    task: str,
    layout: str,
    seed: int,
    driver: Driver,
    *,
    frames: int = 64,
    fps: int = 10,
    image_sizes: dict[str, tuple[int, int]] | None = None,
    masks: bool = False,
    execute: int = 8,
    blue_size: float = BLUE_SIZE_DEFAULT,
    arm_start: str = ARM_START_DEFAULT,
    push_mark: bool = False,
    finger_width: float = FINGER_WIDTH_DEFAULT,
) -> SimulatedEpisode:
    """An episode the policy ``driver`` drives and the replanning expert labels (DAgger's data).

    Every ``execute`` frames the driver decodes an action chunk from what the cameras show
    and the state (start-noise seed: the episode's seed plus the chunk's number); the arm
    executes its actions one per frame, as in closed loop. At every frame the recorded
    action is :class:`~copper_probe.data.sim.expert.ReplanningExpert`'s label for that
    state, stepped from the command the arm is executing, so the data say what the expert
    would do from where the policy's own errors lead. ``success`` is whether the task's
    goal held at any frame.
    """

    with make_env(task, layout, seed, image_sizes=image_sizes, fps=fps, blue_size=blue_size, arm_start=arm_start,
                  push_mark=push_mark, finger_width=finger_width) as env:  # fmt: skip
        labeller = ReplanningExpert(env)
        images: dict[str, list[np.ndarray]] = {cam: [] for cam in env.cameras}
        seg: dict[str, list[np.ndarray]] = {cam: [] for cam in env.cameras}
        states, actions = [], []
        command = env.state().astype(np.float64)
        chunk = np.zeros((0, 5))
        for t in range(frames):
            seen = env.render()
            for cam, img in seen.items():
                images[cam].append(img)
            if masks:
                for cam, mask in env.render_masks().items():
                    seg[cam].append(mask)
            state = env.state()
            states.append(state)
            if t % execute == 0:
                batch = {f"observation.images.{cam}": img[None] for cam, img in seen.items()}
                got = np.asarray(driver(batch, state[None], env.instruction, seed=seed + t // execute))
                if got.ndim != 3 or got.shape[0] != 1 or got.shape[2] != 5 or got.shape[1] < 1:
                    raise UserInputError(f"the driving policy returned actions of shape {list(got.shape)}, expected [1, H, 5]")
                chunk = got[0]
            actions.append(labeller.act(command))
            env.step(chunk[min(t % execute, chunk.shape[0] - 1)])
            ctrl = env.data.ctrl
            command = np.array([*ctrl[:4], ctrl[4]], dtype=np.float64)  # what the arm executes, after the limits
        return _recorded(env, images, seg if masks else None, states, actions, success=bool(env.ever_succeeded),
                         driver="policy")  # fmt: skip


_DRIVER: Driver | None = None  # the policy of the policy-driven jobs, set once per process


def _set_driver(driver: Driver | None) -> None:
    global _DRIVER
    _DRIVER = driver


def _simulate_job(job: tuple[SimulateConfig, str, int, str]) -> SimulatedEpisode:
    config, task, i, who = job
    common = {"frames": config.frames, "fps": config.fps, "image_sizes": config.sizes(), "masks": config.masks,
              "blue_size": config.blue_size, "arm_start": config.arm_start, "push_mark": config.push_mark,
              "finger_width": config.finger_width}
    seed = episode_seed(config.seed, task, i)
    if who == "policy":
        if _DRIVER is None:
            raise RuntimeError("a policy-driven episode was asked for without a driver")
        return driven_episode(task, config.layout, seed, _DRIVER, execute=config.policy_execute, **common)
    return simulate_episode(task, config.layout, seed, action_noise=config.action_noise, **common)


def simulate_episodes(config: SimulateConfig, *, progress: bool = True, workers: int = 1,
                      driver: Driver | None = None) -> Iterator[SimulatedEpisode]:  # fmt: skip
    """Yield every episode of ``config`` in task-major order, with a progress bar on stderr.

    The expert's episodes come first (task-major); then, with ``config.policy_episodes_per_task``,
    that many episodes per task (task-major) that ``driver`` drives and the replanning
    expert labels, on new scenes: episode numbers ``episodes_per_task`` onward of each
    task's seed sequence, so they never repeat an expert episode's scene.

    ``workers`` > 1 rolls episodes out in that many processes (spawned, so each has its
    own MuJoCo and GL context; ``driver`` is pickled to each); every episode depends on its
    own seed only, so the result is the same for any number of workers.
    """
    from tqdm import tqdm

    n, m = config.episodes_per_task, config.policy_episodes_per_task
    if m and driver is None:
        raise UserInputError(
            f"the settings ask for {m} policy-driven episodes per task ({config.policy}) but no policy was given; "
            "make the dataset with copper-probe simulate --policy CKPT, or pass the dataset itself (--dataset DS)"
        )
    jobs = [(config, task, i, "expert") for task in config.tasks for i in range(n)]
    jobs += [(config, task, n + i, "policy") for task in config.tasks for i in range(m)]
    bar = tqdm(total=len(jobs), desc="simulate", unit="episode", disable=not progress)
    if workers <= 1 or len(jobs) < 2:
        _set_driver(driver)
        try:
            for job in jobs:
                bar.set_postfix_str(f"{job[1]} ({job[3]})")
                yield _simulate_job(job)
                bar.update(1)
        finally:
            _set_driver(None)
        bar.close()
        return
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_set_driver,
                                                   initargs=(driver,)) as pool:  # fmt: skip
        for episode in pool.imap(_simulate_job, jobs, chunksize=1):
            yield episode
            bar.update(1)
    bar.close()


def _check_output(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserInputError(f"output folder {out}: expected a folder, got a file; pass another path")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserInputError(
                f"output folder {out} exists and is not empty: expected a new or empty folder; "
                "pass --overwrite to replace it or choose another folder"
            )
        if not (out / "meta" / "info.json").is_file():
            raise UserInputError(
                f"output folder {out} is not a LeRobot dataset (no meta/info.json): --overwrite only replaces "
                "a dataset; empty it yourself or choose another folder"
            )
    # The dataset is staged beside OUT and renamed onto it: that folder must take new files.
    check_writable_folder(out.parent if out.parent.exists() else out, "output folder")


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    """A compressed .npz that numpy reads, with fixed zip timestamps so reruns give identical bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, array in arrays.items():
            entry = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            entry.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(entry, "w") as fh:
                np.lib.format.write_array(fh, np.ascontiguousarray(array), allow_pickle=False)


def _write_masks_info(masks: Path, config: SimulateConfig) -> None:
    info = {
        "classes": list(MASK_CLASSES),
        "cameras": list(LAYOUT_CAMERAS[config.layout]),
        "layout": "masks/episode_{episode_index:06d}/{camera}.npz, array 'mask' uint8 [frames, height, width]",
    }
    atomic_write_text(masks / "info.json", json.dumps(info, indent=2) + "\n")


def _write_episode_masks(masks: Path, index: int, ep: SimulatedEpisode) -> None:
    if ep.masks is None:
        raise RuntimeError(f"episode {index} was simulated without masks")
    for cam, mask in ep.masks.items():
        target = masks / f"episode_{index:06d}" / f"{cam}.npz"
        with atomic_path(target) as tmp:
            _save_npz(tmp, mask=mask)


def write_simulated_dataset(
    out: str | Path,
    config: SimulateConfig,
    *,
    video: bool = True,
    codec: str = "h264",
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 1,
    driver: Driver | None = None,
) -> dict[str, Any]:
    """Simulate ``config`` and write it to ``out`` as a LeRobot v3.0 dataset.

    ``driver`` drives the policy-driven episodes that ``config.policy_episodes_per_task`` asks for.

    Everything is written into a temporary folder beside ``out`` and renamed onto it
    at the end, so ``out`` never holds a half-written dataset. Returns the summary
    that is also written to ``out/simulation.json``.
    """

    out = Path(out)
    _check_output(out, overwrite)
    if video:
        layout = make_layout(config.layout, config.sizes())
        odd = [f"{cam}={h}x{w}" for cam, (h, w) in zip(layout.cameras, layout.sizes, strict=True) if h % 2 or w % 2]
        if odd:
            raise UserInputError(
                f"video storage needs even image sizes (yuv420p), got {', '.join(odd)}; pass even sizes or --image"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    episodes: list[SimulatedEpisode] = []  # what the summary needs of each episode, without its frames or masks
    masks = staging / "masks"

    def stream() -> Iterator[dict[str, Any]]:
        # Each episode goes to the writer (and its masks to disk) as it is simulated, so memory holds one
        # episode's frames at a time, not the dataset's (with PNG storage; video keeps every frame to encode).
        for index, ep in enumerate(simulate_episodes(config, progress=progress, workers=workers, driver=driver)):
            if config.masks:
                _write_episode_masks(masks, index, ep)
            episodes.append(replace(ep, episode={"task": ep.episode["task"]}, masks=None))
            yield ep.episode

    try:
        root = staging / "dataset"
        write_dataset(root, stream(), fps=config.fps, video=video, codec=codec, robot_type=ROBOT_TYPE)
        if config.masks:
            _write_masks_info(masks, config)
            masks.rename(root / "masks")
        summary = {
            "toolkit_version": __version__,
            "config": config_record(config),
            "storage": {"video": video, "codec": codec if video else None},
            "state_names": ["arm_x", "arm_y", "arm_z", "arm_yaw", "gripper"],
            "action_names": ["target_x", "target_y", "target_z", "target_yaw", "target_gripper"],
            "episodes": [
                {"episode_index": i, "task": ep.episode["task"], "seed": ep.seed, "driver": ep.driver,
                 ("expert_success" if ep.driver == "expert" else "policy_success"): ep.success}
                for i, ep in enumerate(episodes)
            ],
        }
        atomic_write_text(root / "simulation.json", json.dumps(summary, indent=2) + "\n")
        if out.exists():
            shutil.rmtree(out)
        root.rename(out)
    except UserInputError:
        raise
    except Exception as exc:
        reason = place_failure(exc, staging)
        if reason is None:
            raise
        raise place_error(out, reason) from exc
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    successes = sum(ep.success for ep in episodes if ep.driver == "expert")
    logger.info("wrote %d episodes to %s (%d expert successes)", len(episodes), out, successes)
    return summary
