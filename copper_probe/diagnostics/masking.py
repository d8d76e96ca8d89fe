"""``mask-patches``: how far z, v and the decoded chunk move when a mask region is removed.

The measurement (rerunning a checkpoint on frames with a region filled in, and on
frames with a random block of the same area filled in) is
:mod:`copper_probe.extractors.masking`; here it becomes the result document, and the
document its text and Markdown tables: one row per variant, region, channel and
measure with the move when the region is removed, the move when a random block of
the same area is removed, their per-episode difference and whether its 95% interval
excludes 0.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from copper_probe import __version__
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.masks import MaskSet
from copper_probe.diagnostics.base import option
from copper_probe.errors import UserInputError
from copper_probe.extractors.copper import _dataset_record
from copper_probe.extractors.masking import (
    CHANNELS,
    STATS,
    MaskingConfig,
    mask_patches,
    open_mask_sets,
    resolve_regions,
)
from copper_probe.formatting import pm, small, text_table
from copper_probe.metrics.masking import FILL_MODES
from copper_probe.parsing import str_list

MASKING_COMMAND = "mask-patches"
NAME = MASKING_COMMAND
HELP = "patch masking: how far z, v and the decoded action chunk move when a mask region is removed"
_D = MaskingConfig()


@dataclasses.dataclass(frozen=True)
class MaskingOptions:
    """What ``mask-patches`` removes and measures (the defaults are :class:`MaskingConfig`'s)."""

    regions: tuple[str, ...] | None = option(
        _D.regions, "--regions", parse=str_list, metavar="A,B",
        help="regions to remove: mask classes or task_relevant (default: manipulated_object,gripper,background "
        "where the masks have them)")  # fmt: skip
    fill: str = option(_D.fill, "--fill", choices=FILL_MODES,
                       help="median: the background's per-frame median colour (default); blur: a Gaussian blur")
    dilate: int = option(_D.dilate, "--dilate", metavar="PX", help="pixels the region grows by (default {default})")
    blur_sigma: float = option(_D.blur_sigma, "--blur-sigma",
                               help="with --fill blur: sigma as a share of the shorter image side (default {default})")
    control: bool = option(_D.control, "--no-control", action="store_false",
                           help="skip the random same-area patch control")
    control_seed: int = option(_D.control_seed, "--control-seed", help="seed of the random patches (default {default})")
    decoder_seed: int = option(_D.decoder_seed, "--decoder-seed",
                               help="base seed of the decoder's start noise (+ the global episode id; default {default})")
    actions: bool = option(_D.actions, "--no-actions", action="store_false",
                           help="measure z and v only (no action decoding)")


MASKING_HEADERS = ("variant", "region", "channel", "measure", "episodes", "removed area", "masked (95% CI)",
                   "random patch (95% CI)", "masked − random (95% CI)", "CI excludes 0")  # fmt: skip
_MEASURE_NAMES = {"normalized_l2": "normalized L2", "cosine": "cosine", "mse": "chunk MSE"}


def _rows(doc: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for name, regions in doc["results"].items():
        for region, e in regions.items():
            if e["status"] == "absent":
                rows.append([name, region, "—", "absent: no pixel in any sampled frame", "0", "—", "—", "—", "—", "—"])
                continue
            for channel in CHANNELS:
                if channel not in e:
                    continue
                for stat in STATS[channel]:
                    ctrl = (e.get("control") or {}).get(channel, {}).get(stat)
                    diff = (e.get("minus_control") or {}).get(channel, {}).get(stat)
                    excl = "—" if not diff or diff["excludes_zero"] is None else ("yes" if diff["excludes_zero"] else "no")
                    rows.append([name, region, channel, _MEASURE_NAMES[stat], str(e["episodes"]), pm(e["area"], spread="ci95", fmt=small),
                                 pm(e[channel][stat], spread="ci95", fmt=small), pm(ctrl, spread="ci95", fmt=small), pm(diff, spread="ci95", fmt=small), excl])  # fmt: skip
    return rows


def _note(doc: Mapping[str, Any]) -> str:
    st = doc["settings"]
    fill = ("filled with the background's median colour" if st["fill"] == "median"
            else f"filled with the frame blurred by sigma = {st['blur_sigma']:g} of the shorter side")  # fmt: skip
    control = ("a random block of the same area per view (seed "
               f"{st['control_seed']})" if st["control"] else "no random-patch control")  # fmt: skip
    return (f"Each region removed from every view (dilated by {st['dilate_px']} px, {fill}); control: {control}. "
            "Normalized L2 ||r_masked − r_clean|| / ||r_clean|| and cosine of z (flattened) and v (mean-pooled); "
            "chunk MSE between the action chunks decoded from the masked and the clean frames (same start noise, "
            "normalised units). Mean ± 95% CI over episodes; removed area: share of the views' pixels.")


def text(doc: Mapping[str, Any]) -> str:
    """The document as a plain-text table."""
    return "\n".join(["Patch masking — how far z, v and the action chunk move when a region is removed", "",
                      _note(doc), "", text_table(MASKING_HEADERS, _rows(doc))])  # fmt: skip


def markdown(doc: Mapping[str, Any]) -> list[str]:
    """The document as Markdown lines: a heading, a note and one table (for reports)."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    out = ["## Patch masking (mean ± 95% CI over episodes)", "", _note(doc), ""]
    out += [line(MASKING_HEADERS), "|" + "|".join("---" for _ in MASKING_HEADERS) + "|", *(line(r) for r in _rows(doc))]
    return [*out, ""]


def mask_patches_document(checkpoints: Sequence[str | os.PathLike[str]], datasets: Sequence[str | os.PathLike[str]],
                          cfg: MaskingConfig = MaskingConfig(),
                          masks: Sequence[str | os.PathLike[str] | MaskSet] | None = None,
                          names: Sequence[str] | None = None,
                          configs: Sequence[MaskingConfig] | None = None) -> dict[str, Any]:  # fmt: skip
    """The ``mask-patches`` result of one or more checkpoints (variants) on the same datasets.

    Args:
        checkpoints: released ``policy.pt`` files or toolkit folders.
        datasets: LeRobot dataset roots, in the order episode ids count them.
        cfg: regions, removal, sampling and model settings.
        masks: one mask folder per dataset (default ``<dataset>/masks``).
        names: one name per checkpoint (default: the variant, made unique).
        configs: per checkpoint settings instead of ``cfg`` (the report passes each export's sampling); their
            regions and removal settings must equal ``cfg``'s.

    Returns:
        the JSON-ready document (see the README's "Patch masking").

    Raises:
        UserInputError: any bad input.
    """

    if not checkpoints:
        raise UserInputError("mask-patches needs at least one checkpoint")
    if not datasets:
        raise UserInputError("mask-patches needs --dataset DS (a LeRobot dataset root with masks; repeat for several)")
    if names is not None and len(names) != len(checkpoints):
        raise UserInputError(f"{len(names)} names for {len(checkpoints)} checkpoints; give one name each")
    per_cfg = list(configs) if configs is not None else [cfg] * len(checkpoints)
    if len(per_cfg) != len(checkpoints) or any(
        c.removal_record() != cfg.removal_record() or c.regions != cfg.regions for c in per_cfg
    ):
        raise ValueError("configs must give one setting per checkpoint, with cfg's regions and removal settings")
    roots = [Path(d) for d in datasets]
    resolved = [r.resolve() for r in roots]
    repeated = sorted({str(r) for r in resolved if resolved.count(r) > 1})
    if repeated:
        raise UserInputError(f"--dataset {repeated[0]} is given twice; name each dataset once")
    opened = [open_dataset(r) for r in roots]
    mask_sets = open_mask_sets(roots, masks)
    regions = resolve_regions(mask_sets[0].classes, cfg.regions)
    records, results = [], {}
    for ckpt, c in zip(checkpoints, per_cfg, strict=True):
        record, res, _ = mask_patches(ckpt, opened, mask_sets, regions, c)
        records.append(record)
        results[len(results)] = res
    labels = _unique_names(list(names) if names is not None else [str(r["variant"]) for r in records])
    classes = mask_sets[0].classes
    return {
        "command": MASKING_COMMAND,
        "toolkit": {"name": "copper-probe", "version": __version__},
        "inputs": [{"name": n, **r} for n, r in zip(labels, records, strict=True)],
        "datasets": [_dataset_record(ds) for ds in opened],
        "masks": [ms.record() for ms in mask_sets],
        "seed": cfg.control_seed if cfg.control else None,
        "settings": {**cfg.removal_record(), "classes": list(classes),
                     "regions": {r: [classes[i] for i in ids] for r, ids in regions.items()}},  # fmt: skip
        "readings": MASKING_READINGS,
        "results": {n: results[i] for i, n in enumerate(labels)},
    }


# ---------------------------------------------------------------------- the document
MASKING_READINGS: dict[str, str] = {
    "frames": "the sampled frames of extraction: episodes per task drawn with the sampling seed, frames_per_episode "
    "evenly spaced valid frames (a next frame and a full action chunk exist)",
    "removal": "every camera view of the frame as stored (before resizing); the region's class pixels dilated by "
    "dilate_px (square element), then filled",
    "fill_median": "one colour per view and frame: the per-channel (lower) median of the background-class pixels "
    "outside the dilated region; else of the background pixels, of every pixel outside it, of the whole frame",
    "fill_blur": "the frame blurred by a Gaussian of sigma = blur_sigma x the shorter image side, inside the region",
    "two_frame_clips": "a two-frame world clip has both frames masked, each with its own frame's mask (the control: "
    "the same block in both)",
    "z_v": "normalised L2 ||r_masked - r_clean|| / ||r_clean|| and cosine, z flattened token-major, v mean-pooled "
    "over its tokens (PROTOCOL.md section 6)",
    "action": "mean squared difference over the H x A entries of the decoded chunk, in the checkpoint's normalised "
    "units; clean and masked decoded with the same start noise (seed decoder_seed + global episode id, one draw for "
    "the episode's batch of frames) by the checkpoint's Euler steps",
    "control": "per view a block of exactly the dilated region's pixel count at a uniformly random position (seeded "
    "by control_seed, episode, frame, view, region), filled the same way; blocks listed in control_patches",
    "absent": "a frame whose region has no pixel in any view is left out (frames_absent); a region absent from every "
    "frame is reported with status 'absent' and no values",
    "aggregation": "mean over an episode's frames where the region is present, then mean, sd (ddof 1), n and the "
    "Student-t 95% half-width ci95 across episodes; minus_control: per-episode region - control differences",
}


def _unique_names(names: Sequence[str]) -> list[str]:
    out: list[str] = []
    for n in names:
        name, i = n, 2
        while name in out:
            name, i = f"{n}-{i}", i + 1
        out.append(name)
    return out
