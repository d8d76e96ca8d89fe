"""Patch masking of Copper-Policy checkpoints (``copper-probe mask-patches``).

For every sampled frame (the episode-level sampling of extraction,
:mod:`copper_probe.extractors.sampling`: episodes per task drawn with one seed,
``frames_per_episode`` evenly spaced valid frames, so the frames are those every
other diagnostic reads) and every region (the manipulated object, the gripper, the
background, or any class of the masks), the region is removed from every camera
view of the frame as stored, before the model's resizing
(:func:`copper_probe.metrics.masking.inpaint`, the region dilated first), and the
checkpoint computes z_t and v_t exactly as extraction does
(:class:`copper_probe.extractors.copper.CopperEncoder`, same world encoder, text
embeddings, resize and cameras) and decodes the action chunk with its flow decoder
(the checkpoint's Euler steps, 10 for the released presets, start noise from one
seed shared by the clean and every masked decode). The distances of masked against
clean (:mod:`copper_probe.metrics.masking`) are averaged per episode over the frames
where the region is present in at least one view, then summarised over episodes
(mean, sd, n, Student-t 95% CI), per variant, beside the same for a random block of
the same area in every view (the control).

Masks come from a mask folder per dataset (:mod:`copper_probe.data.masks`; by
default ``<dataset>/masks`` as ``simulate --masks`` writes it). A variant without z
(``no_world``) reports v and the action only, one without v (``no_vision``) z and
the action.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from copper_probe.data.masks import MaskSet, open_masks
from copper_probe.errors import UserInputError
from copper_probe.extractors.cache import cached_checkpoint_hash
from copper_probe.extractors.copper import (
    CopperEncoder,
    ExtractOptions,
    _text_source,
    _world_encoder,
    check_sizes,
    map_views,
)
from copper_probe.extractors.pipeline import CLEAN, FrameBatch, FrameItem
from copper_probe.extractors.sampling import EpisodePlan, SamplingConfig, plan_datasets
from copper_probe.metrics.focus import mask_regions, region_masks
from copper_probe.metrics.masking import (
    BACKGROUND_CLASS,
    DEFAULT_BLUR_SIGMA,
    DEFAULT_DILATE_PX,
    DEFAULT_FILL,
    DEFAULT_REGIONS,
    check_fill,
    chunk_mse,
    control_rng,
    dilate,
    episode_means,
    inpaint,
    random_patch,
    representation_shift,
)
from copper_probe.metrics.stats import ATTENTION_KEYS, mean_ci
from copper_probe.models.checkpoint import load_policy
from copper_probe.models.flow import (
    ActionDecoderParts,
    FlowActionDecoder,
    FlowConfig,
)
from copper_probe.models.policy import decoder_layout
from copper_probe.models.processor import NormalizationStats

logger = logging.getLogger(__name__)

CHANNELS = ("z", "v", "action")  # what a region's removal can move
STATS: dict[str, tuple[str, ...]] = {"z": ("normalized_l2", "cosine"), "v": ("normalized_l2", "cosine"),
                                     "action": ("mse",)}  # fmt: skip


@dataclass(frozen=True)
class MaskingConfig:
    """What ``copper-probe mask-patches`` removes and how the checkpoint is run."""

    regions: tuple[str, ...] | None = None  # region names (mask classes, task_relevant); None: DEFAULT_REGIONS present
    sampling: SamplingConfig = field(default_factory=lambda: SamplingConfig(attention_frames=0))  # episodes, frames
    fill: str = DEFAULT_FILL  # "median" (background median colour) or "blur"
    dilate: int = DEFAULT_DILATE_PX  # pixels the region grows by before removal
    blur_sigma: float = DEFAULT_BLUR_SIGMA  # σ of the blur fill as a share of the shorter image side
    control: bool = True  # also remove a random block of the same area (the control)
    control_seed: int = 0  # seed of the control blocks (with episode, frame, view, region)
    decoder_seed: int = 0  # the start noise of an episode's chunks uses decoder_seed + its global episode id
    actions: bool = True  # decode action chunks (needs the checkpoint's MoT)
    device: str = "cpu"  # torch device
    dtype: str | None = None  # float32 / bfloat16 / float16 / checkpoint; None: bf16 on GPU, fp32 on CPU
    resize: str = "direct"  # how frames reach the model's size: "direct" or "center_crop"
    cameras: tuple[str, ...] | None = None  # dataset camera per model view (None: by key)
    world_encoder: str = "auto"  # "auto", "pixels" or a V-JEPA 2.1 file
    text_embeddings: str | None = None  # precomputed text embeddings (None: beside the checkpoint, else umT5)
    text_encoder: str | None = None  # umT5 folder
    text_cache: str | None = None  # text embedding cache folder
    text_overflow: str | None = None  # too-long instruction: truncate or error
    preset: str | None = None  # preset of a released checkpoint (None: from its config)

    def __post_init__(self) -> None:
        check_fill(self.fill, self.dilate, self.blur_sigma)
        for name in ("control_seed", "decoder_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise UserInputError(f"--{name.replace('_', '-')} must be an integer >= 0, got {value!r}")
        if self.regions is not None:
            if not self.regions:
                raise UserInputError("--regions needs at least one region, e.g. --regions manipulated_object,gripper")
            if len(set(self.regions)) != len(self.regions):
                raise UserInputError(f"--regions names a region twice ({', '.join(self.regions)}); name each once")
        self.extract_options()  # device, dtype and resize are checked with extraction's messages

    def extract_options(self) -> Any:
        """The extraction settings the encoder runs with (z and v, no attention, no perturbation)."""

        return ExtractOptions(sampling=self.sampling, reps=("z", "v"), device=self.device, dtype=self.dtype,
                              resize=self.resize, cameras=self.cameras, world_encoder=self.world_encoder,
                              text_embeddings=self.text_embeddings, text_encoder=self.text_encoder,
                              text_cache=self.text_cache, text_overflow=self.text_overflow, preset=self.preset)  # fmt: skip

    def removal_record(self) -> dict[str, Any]:
        """JSON-able removal settings (shared by every input of a document)."""
        return {"fill": self.fill, "dilate_px": self.dilate,
                "blur_sigma": self.blur_sigma if self.fill == "blur" else None, "control": self.control,
                "control_seed": self.control_seed if self.control else None, "decoder_seed": self.decoder_seed,
                "actions": self.actions}  # fmt: skip


# ---------------------------------------------------------------------- the model
class MaskingRunner:
    """One checkpoint as extraction builds it, plus its action decoder: frames -> z, v, chunk."""

    def __init__(self, checkpoint: str | os.PathLike[str], datasets: Sequence[Any],
                 plans_for: Callable[[int], list[EpisodePlan]], cfg: MaskingConfig) -> None:  # fmt: skip
        """Load ``checkpoint`` for the opened ``datasets``.

        Args:
            plans_for: callable (horizon) -> episode plans, so the plans use this checkpoint's chunk length.
        """

        opts = cfg.extract_options()
        self.path = Path(checkpoint)
        loaded = load_policy(self.path, task="act" if cfg.actions else "extract", preset=opts.preset,
                             dtype=opts.torch_dtype)  # fmt: skip
        loaded.policy.to(opts.device)
        self.loaded, self.cfg, self.opts = loaded, loaded.config, opts
        self.dtype = next(loaded.policy.parameters()).dtype
        cameras = []
        for ds in datasets:
            keys = map_views(self.cfg, ds, opts.cameras)
            check_sizes(self.cfg, ds, keys, opts.resize)
            cameras.append(keys)
        if any(c != cameras[0] for c in cameras[1:]):
            raise UserInputError(f"the datasets name their cameras differently ({cameras}); mask them one at a time")
        self.cameras: list[str] = cameras[0]
        self.plans: list[EpisodePlan] = plans_for(self.cfg.action_horizon)
        world, self.world_record = (_world_encoder(self.cfg, opts, self.path, self.dtype) if self.cfg.use_world
                                    else (None, None))  # fmt: skip
        self.text_record, load_text = _text_source(self.cfg, opts, self.path, [p.instruction for p in self.plans])
        self.encoder = CopperEncoder(loaded, world, load_text, self.cameras, opts, None, None)
        self.content_hash = cached_checkpoint_hash(self.path, opts.preset)
        self.decoder = self._decoder() if cfg.actions else None
        self.decoder_seed = cfg.decoder_seed
        self.proprio = self._proprio_stats()

    def _decoder(self) -> Any:
        if getattr(self.loaded.policy, "mot", None) is None:
            raise UserInputError(f"{self.path} holds no action decoder (MoT); pass --no-actions to measure z and v only")
        return FlowActionDecoder(ActionDecoderParts.from_policy(self.loaded.policy), decoder_layout(self.cfg),
                                 FlowConfig(num_steps=self.cfg.flow_steps))  # fmt: skip

    def _proprio_stats(self) -> Any:
        norm = self.loaded.normalization or {}
        return NormalizationStats.from_dict(norm["proprio"]) if "proprio" in norm else None

    @property
    def channels(self) -> tuple[str, ...]:
        """The channels this variant has, in CHANNELS order."""
        have = {"z": self.cfg.use_world, "v": self.cfg.use_vision, "action": self.decoder is not None}
        return tuple(c for c in CHANNELS if have[c])

    @property
    def needs_state(self) -> bool:
        return self.decoder is not None and self.loaded.policy.context_proprio_in is not None

    @property
    def clip_frames(self) -> int:
        return self.encoder.clip_frames

    @torch.inference_mode()
    def run(self, plan: EpisodePlan, frames: Sequence[int], images: Mapping[str, np.ndarray],
            previous: Mapping[str, np.ndarray] | None, state: np.ndarray | None) -> dict[str, torch.Tensor]:  # fmt: skip
        """z [F, K, d], v [F, L, d_v] and the normalised chunk ``action`` [F, H, A] of one episode's frames.

        ``images`` / ``previous``: dataset camera key -> uint8 [F, H, W, 3]; ``state`` [F, P] or None.
        The start noise of the chunks is drawn with ``decoder_seed + plan.episode_id`` for the whole batch,
        so the same frames decode with the same noise whatever was removed from them.
        """

        batch = FrameBatch(items=[FrameItem(plan, int(t), CLEAN, False) for t in frames], images=dict(images),
                           previous=None if previous is None else dict(previous), state=state,
                           instructions=[plan.instruction] * len(frames))  # fmt: skip
        reps = self.encoder.encode(batch).reps
        out = {k: reps[k].detach().float().cpu() for k in ("z", "v") if k in reps}
        if self.decoder is not None:
            dev = self.opts.device
            text = self.encoder.text[plan.instruction]
            emb = text[0].to(dev, self.dtype).unsqueeze(0).expand(len(frames), -1, -1)  # (F, L, D)
            mask = text[1].to(dev).unsqueeze(0).expand(len(frames), -1)  # (F, L)
            proprio = None
            if self.needs_state:
                q = torch.as_tensor(state, dtype=torch.float32)
                if self.proprio is not None:
                    q = self.proprio.normalize(q)
                proprio = q.to(dev, self.dtype)
            z = reps["z"].to(dev, self.dtype) if "z" in reps else None
            v = reps["v"].to(dev, self.dtype) if "v" in reps else None
            seed = self.decoder_seed + int(plan.episode_id)
            out["action"] = self.decoder.sample(z, v, emb, mask, proprio, seed=seed).normalized.float().cpu()
        return out

    def record(self) -> dict[str, Any]:
        """The checkpoint and how it ran (for the document's inputs)."""
        return {
            "checkpoint": str(self.path),
            "content_hash": self.content_hash,
            "preset": self.cfg.preset,
            "variant": self.cfg.variant,
            "untrained": self.cfg.untrained,
            "channels": list(self.channels),
            "decoder_steps": self.cfg.flow_steps if self.decoder is not None else None,
            "horizon": self.cfg.action_horizon,
            "state_normalisation": (None if not self.needs_state else
                                    "checkpoint proprio statistics" if self.proprio is not None else
                                    "none (the checkpoint has no proprio statistics: raw state)"),  # fmt: skip
            "world_encoder": self.world_record,
            "text": {k: v for k, v in self.text_record.items() if k != "cache"},
            "cameras": list(self.cameras),
            "resize": self.opts.resize,
            "dtype": str(self.dtype).replace("torch.", ""),
            "device": torch.device(self.opts.device).type,
        }


# ---------------------------------------------------------------------- one episode
@dataclass
class EpisodeMasking:
    """Per-frame results of one episode (regions in order; F sampled frames)."""

    episode: int  # global episode id
    frames: tuple[int, ...]  # the sampled frame ids
    present: torch.Tensor  # bool [R, F]: the region has a pixel in at least one view
    area: torch.Tensor  # float64 [R, F]: share of all views' pixels removed (dilated region)
    shifts: dict[str, dict[str, torch.Tensor]]  # "<channel>.<stat>" -> region / control -> float64 [R, F]
    patches: list[list[int]]  # control blocks: [region index, frame, view, top, left, rows, cols, area]
    clean: dict[str, torch.Tensor]  # the clean z, v, action of the frames


def _frame_regions(masks: Sequence[torch.Tensor], t: int, regions: Mapping[str, Sequence[int]],
                   background_ids: Sequence[int] | None, px: int) -> tuple[list[torch.Tensor], list[torch.Tensor],
                                                                          list[torch.Tensor | None]]:  # fmt: skip
    """Per view: the regions bool [R, H, W], dilated bool [R, H, W], and the background bool [H, W] (or None)."""
    raw, grown, background = [], [], []
    for m in masks:
        reg = region_masks(m[t], regions)  # (R, H, W)
        raw.append(reg)
        grown.append(torch.stack([dilate(r, px) for r in reg]))
        background.append(None if background_ids is None else region_masks(m[t], {"bg": background_ids})[0])
    return raw, grown, background


def measure_episode(runner: MaskingRunner, ds: Any, plan: EpisodePlan, masks: MaskSet,
                    regions: Mapping[str, Sequence[int]], background_ids: Sequence[int] | None,
                    cfg: MaskingConfig) -> EpisodeMasking:  # fmt: skip
    """Remove each region (and its control) from every view of the episode's sampled frames and measure the moves.

    Raises:
        UserInputError: missing or mismatched masks, a dataset without the state the decoder needs.
    """
    frames = list(plan.sampled)
    cams = runner.cameras
    sizes = [(ds.cameras[c].height, ds.cameras[c].width) for c in cams]
    view_masks = [masks.load(plan.episode_index, c, size=s, length=plan.length) for c, s in zip(cams, sizes, strict=True)]
    two = runner.clip_frames == 2
    prev_ids = [max(t - 1, 0) for t in frames]
    ids = sorted(set(frames) | (set(prev_ids) if two else set()))
    decoded = ds.frames(plan.episode_index, ids, cams)
    at = {t: i for i, t in enumerate(ids)}
    state = None
    if runner.needs_state:
        if ds.state_key is None:
            raise UserInputError(f"{ds.root} has no observation.state; the checkpoint's action decoder reads the state")
        table = np.asarray(ds.table(plan.episode_index, [ds.state_key])[ds.state_key], dtype=np.float32)
        state = table[frames]
    names = list(regions)
    n_r, n_f = len(names), len(frames)

    def images_of(which: Sequence[int]) -> dict[str, np.ndarray]:
        return {c: np.ascontiguousarray(decoded[c][[at[t] for t in which]]) for c in cams}

    clean_now = images_of(frames)
    clean_prev = images_of(prev_ids) if two else None
    clean = runner.run(plan, frames, clean_now, clean_prev, state)
    present = torch.zeros(n_r, n_f, dtype=torch.bool)
    area = torch.zeros(n_r, n_f, dtype=torch.float64)
    # Per (region or control) the frames with that region removed, built view by view.
    edited = {kind: [{c: clean_now[c].copy() for c in cams} for _ in names] for kind in ("region", "control")}
    edited_prev = ({kind: [{c: clean_prev[c].copy() for c in cams} for _ in names] for kind in ("region", "control")}
                   if clean_prev is not None else None)  # fmt: skip
    patches: list[list[int]] = []
    total_pixels = sum(h * w for h, w in sizes)

    def remove(target: np.ndarray, image: np.ndarray, region: torch.Tensor, background: torch.Tensor | None) -> None:
        target[...] = inpaint(torch.from_numpy(image), region, cfg.fill, background, cfg.blur_sigma).numpy()

    for i, t in enumerate(frames):
        raw, grown, background = _frame_regions(view_masks, t, regions, background_ids, cfg.dilate)
        prev = _frame_regions(view_masks, prev_ids[i], regions, background_ids, cfg.dilate) if two else None
        for r in range(n_r):
            present[r, i] = any(bool(reg[r].any()) for reg in raw)
            area[r, i] = sum(int(g[r].sum()) for g in grown) / total_pixels
            for v, c in enumerate(cams):
                region = grown[v][r]
                remove(edited["region"][r][c][i], clean_now[c][i], region, background[v])
                if prev is not None and edited_prev is not None:
                    remove(edited_prev["region"][r][c][i], clean_prev[c][i], prev[1][v][r], prev[2][v])
                if not cfg.control:
                    continue
                size = int(region.sum())
                h, w = sizes[v]
                patch, box = random_patch(h, w, size, control_rng(cfg.control_seed, plan.episode_id, t, v, r))
                if size:
                    patches.append([r, int(t), v, *box, size])
                remove(edited["control"][r][c][i], clean_now[c][i], patch, background[v])
                if prev is not None and edited_prev is not None:
                    # One block for both frames of a clip: the control removes the same pixels twice.
                    remove(edited_prev["control"][r][c][i], clean_prev[c][i], patch, prev[2][v])
    shifts: dict[str, dict[str, torch.Tensor]] = {}
    kinds = ("region", "control") if cfg.control else ("region",)
    for kind in kinds:
        for r in range(n_r):
            moved = runner.run(plan, frames, edited[kind][r], None if edited_prev is None else edited_prev[kind][r],
                               state)  # fmt: skip
            for channel in runner.channels:
                if channel == "action":
                    values = {"mse": chunk_mse(clean["action"], moved["action"])}
                else:
                    l2, cos = representation_shift(clean[channel], moved[channel], channel)
                    values = {"normalized_l2": l2, "cosine": cos}
                for stat, x in values.items():
                    key = f"{channel}.{stat}"
                    shifts.setdefault(key, {}).setdefault(kind, torch.zeros(n_r, n_f, dtype=torch.float64))[r] = x
    return EpisodeMasking(episode=plan.episode_id, frames=tuple(frames), present=present, area=area, shifts=shifts,
                          patches=patches, clean=clean)  # fmt: skip


# ---------------------------------------------------------------------- aggregation
def region_entry(episodes: Sequence[EpisodeMasking], r: int, channels: Sequence[str], control: bool) -> dict[str, Any]:
    """Mean ± 95% CI over episodes of region ``r``'s moves, the control's and their difference."""
    rows = [e for e in episodes if bool(e.present[r].any())]
    frames = sum(int(e.present[r].sum()) for e in episodes)
    absent = sum(int((~e.present[r]).sum()) for e in episodes)
    entry: dict[str, Any] = {"status": "measured" if rows else "absent", "episodes": len(rows), "frames": frames,
                             "frames_absent": absent}  # fmt: skip
    if not rows:  # no pixel of the region in any sampled frame: nothing was removed, so nothing to report
        return entry
    per: dict[str, list[Any]] = {"episode": [e.episode for e in rows], "frames": [int(e.present[r].sum()) for e in rows]}
    per["area"] = [episode_means(e.area[r], e.present[r]) for e in rows]
    entry["area"] = mean_ci(per["area"], allow_empty=True, keys=ATTENTION_KEYS)
    diffs: dict[str, dict[str, Any]] = {}
    for kind in ("region", "control") if control else ("region",):
        out: dict[str, Any] = {}
        for channel in channels:
            for stat in STATS[channel]:
                key = f"{channel}.{stat}"
                vals = [episode_means(e.shifts[key][kind][r], e.present[r]) for e in rows]
                per[key if kind == "region" else f"control.{key}"] = vals
                out.setdefault(channel, {})[stat] = mean_ci(vals, allow_empty=True, keys=ATTENTION_KEYS)
        if kind == "region":
            entry.update(out)
        else:
            entry["control"] = out
    if control:
        for channel in channels:
            for stat in STATS[channel]:
                key = f"{channel}.{stat}"
                d = [a - b for a, b in zip(per[key], per[f"control.{key}"], strict=True)]
                diffs.setdefault(channel, {})[stat] = mean_ci(d, difference=True, allow_empty=True, keys=ATTENTION_KEYS)
        entry["minus_control"] = diffs
        # [episode, frame, view, top, left, rows, cols, area] of every block removed in a frame where r is present.
        entry["control_patches"] = [[e.episode, *p[1:]] for e in rows for p in e.patches
                                    if p[0] == r and bool(e.present[r, e.frames.index(p[1])])]  # fmt: skip
    entry["per_episode"] = per
    return entry


def resolve_regions(classes: Sequence[str], requested: Sequence[str] | None) -> dict[str, tuple[int, ...]]:
    """Region name -> class ids of the regions to remove.

    Raises:
        UserInputError: a requested region that the masks do not name, or none of the defaults present.
    """
    available = mask_regions(classes)
    if requested is None:
        chosen = [r for r in DEFAULT_REGIONS if r in available]
        if not chosen:
            raise UserInputError(
                f"the masks name none of the default regions {', '.join(DEFAULT_REGIONS)} (classes: "
                f"{', '.join(classes)}); pass --regions with names among {', '.join(available)}"
            )
        return {r: available[r] for r in chosen}
    unknown = [r for r in requested if r not in available]
    if unknown:
        raise UserInputError(
            f"unknown region {unknown[0]!r}: expected names among {', '.join(available)} (the masks' classes and "
            "their task-relevant union); fix --regions"
        )
    return {r: available[r] for r in requested}


def open_mask_sets(roots: Sequence[Path], masks: Sequence[str | os.PathLike[str] | MaskSet] | None) -> list[MaskSet]:
    """One mask folder per dataset: ``masks`` in dataset order, or ``<dataset>/masks``; classes must agree.

    Raises:
        UserInputError: a missing folder, a count that differs from the datasets', disagreeing classes.
    """
    if masks:
        if len(masks) != len(roots):
            raise UserInputError(
                f"{len(masks)} mask folder(s) for {len(roots)} dataset(s): expected one --masks per --dataset, in "
                "the same order"
            )
        sets = [m if isinstance(m, MaskSet) else open_masks(m) for m in masks]
    else:
        sets = [open_masks(Path(r) / "masks") for r in roots]
    for ms in sets[1:]:
        if ms.classes != sets[0].classes:
            raise UserInputError(
                f"mask folder {ms.root} names classes {list(ms.classes)}, {sets[0].root} {list(sets[0].classes)}: "
                "expected one class list for every folder; make the info.json files agree"
            )
    return sets


def mask_patches(checkpoint: str | os.PathLike[str], datasets: Sequence[Any], mask_sets: Sequence[MaskSet],
                 regions: Mapping[str, tuple[int, ...]], cfg: MaskingConfig
                 ) -> tuple[dict[str, Any], dict[str, Any], list[EpisodeMasking]]:  # fmt: skip
    """(input record, results per region, per-episode detail) of one checkpoint.

    Raises:
        UserInputError: any bad input (checkpoint, cameras, masks, state).
    """

    selections: list[dict[str, Any]] = []

    def plans_for(horizon: int) -> list[EpisodePlan]:
        plans, records = plan_datasets(datasets, horizon, cfg.sampling)
        selections.extend(records)
        return plans

    runner = MaskingRunner(checkpoint, datasets, plans_for, cfg)
    classes = mask_sets[0].classes
    background_ids = (classes.index(BACKGROUND_CLASS),) if BACKGROUND_CLASS in classes else None
    episodes = []
    for plan in tqdm(runner.plans, desc=f"mask-patches {runner.cfg.variant}", unit="episode", disable=None):
        episodes.append(measure_episode(runner, datasets[plan.dataset], plan, mask_sets[plan.dataset], regions,
                                        background_ids, cfg))  # fmt: skip
    results = {name: region_entry(episodes, r, runner.channels, cfg.control) for r, name in enumerate(regions)}
    record = {**runner.record(), "sampling": cfg.sampling.record(), "selection": selections,
              "episodes": [p.episode_id for p in runner.plans]}  # fmt: skip
    logger.info("mask-patches %s: %d episodes, regions %s", checkpoint, len(episodes), ", ".join(regions))
    return record, results, episodes


