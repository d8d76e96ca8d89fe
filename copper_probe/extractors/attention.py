"""Reading an export's attention frames back as the maps of PROTOCOL.md section 7.

An export with attention frames (``extract --attention-frames``) stores, per frame,
either the reduced maps (``extra.mz`` / ``extra.mv``) or their inputs: the final read
block's attention (``extra.attn_z``), the current-frame tokens ``v`` and the projected
source patches (``extra.source_keys``); plus the sampler's points (``extra.coords``).
:func:`load_attention_export` turns them into m^Z and m^V with
:mod:`copper_probe.metrics.maps` and reads the view layout from the provenance.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from copper_probe.errors import UserInputError
from copper_probe.io.export import export_sha256, read_manifest
from copper_probe.io.features import file_sha256
from copper_probe.io.layout import ViewLayout
from copper_probe.metrics.maps import map_v, map_z

logger = logging.getLogger(__name__)


MAP_KINDS = ("attention_z", "attention_v")  # entity names of m^Z and m^V


# ---------------------------------------------------------------------- reading exports
@dataclasses.dataclass(frozen=True)
class FrameAttention:
    """The attention of one exported frame."""

    frame: int  # frame index within the episode
    mz: torch.Tensor | None  # m^Z [N], float64
    mv: torch.Tensor | None  # m^V [N], float64
    coords: torch.Tensor | None  # sampler points [T, 2] or [V, T, 2]


@dataclasses.dataclass(frozen=True)
class AttentionExport:
    """What an export directory gives the attention figures."""

    path: Path  # the export directory
    name: str  # label in entity paths and titles (variant, else the directory name)
    sha256: str  # content hash of the export (its manifest's SHA-256)
    layout: ViewLayout | None  # cameras and patch grids; None if the provenance lacks them
    datasets: tuple[Path, ...]  # datasets named in the provenance, in extraction order
    episodes: tuple[int, ...]  # every episode in the export
    frames: Mapping[int, tuple[int, ...]]  # episode -> every exported frame
    attention: Mapping[int, Mapping[int, FrameAttention]]  # episode -> frame -> attention

    def require_layout(self) -> ViewLayout:
        if self.layout is None:
            raise UserInputError(
                f"{self.path}: the manifest's provenance has no view layout ('layout'); "
                "extract again with a toolkit that records it"
            )
        return self.layout

    def attention_frames(self, episode: int) -> list[int]:
        return sorted(self.attention.get(episode, {}))


def _layout_from_provenance(prov: Mapping[str, Any], where: Path, global_canvas: bool) -> ViewLayout | None:
    lay = prov.get("layout")
    if not isinstance(lay, Mapping) or "views" not in lay:
        logger.debug("%s: no view layout in provenance (keys: %s)", where, sorted(prov))
        return None
    try:
        views = list(lay["views"])
        keys = lay.get("camera_keys") or [v["key"] for v in views]
        return ViewLayout(
            camera_keys=tuple(str(k) for k in keys),
            grids=tuple((int(v["grid"][0]), int(v["grid"][1])) for v in views),
            view_origins=tuple((int(v["origin"][0]), int(v["origin"][1])) for v in views),
            canvas=(int(lay["canvas"][0]), int(lay["canvas"][1])),
            global_canvas=global_canvas,
            view_layout="horizontal" if lay.get("view_layout") == "horizontal" else "tshape",
        )
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise UserInputError(
            f"{where}: the provenance's layout is invalid ({type(exc).__name__}: {exc}); expected views with "
            "key, grid and origin, canvas and view_layout as 'copper-probe extract' writes them"
        ) from None


def _datasets_from_provenance(prov: Mapping[str, Any]) -> tuple[Path, ...]:
    value = prov.get("dataset")
    records = value if isinstance(value, list) else [value]
    out = []
    for rec in records:
        if isinstance(rec, Mapping):
            rec = rec.get("path") or rec.get("root")
        if isinstance(rec, str) and rec:
            out.append(Path(rec))
    return tuple(out)


def load_attention_export(root: str | os.PathLike[str], *, verify: bool = True) -> AttentionExport:
    """Read the attention arrays of an export directory (see the module docstring).

    Raises:
        UserInputError: not a complete export, altered shard, inconsistent arrays.
    """
    from safetensors import SafetensorError, safe_open


    root = Path(root)
    if not root.is_dir():
        raise UserInputError(f"{root} is not a directory; pass an export directory written by 'copper-probe extract'")
    manifest = read_manifest(root)
    prov = manifest.get("provenance") or {}
    frames: dict[int, list[int]] = {}
    attention: dict[int, dict[int, FrameAttention]] = {}
    coords_ndim = 2
    for entry in manifest["shards"]:
        path = root / entry["file"]
        if not path.is_file():
            raise UserInputError(
                f"{root}: shard {entry['file']} listed in the manifest is missing; rerun the extraction"
            )
        if verify and file_sha256(path) != entry["sha256"]:
            raise UserInputError(
                f"{root}: shard {entry['file']} does not match the hash in the manifest (altered or truncated); "
                "rerun the extraction"
            )
        try:
            with safe_open(str(path), framework="pt") as fh:
                keys = set(fh.keys())
                get = fh.get_tensor
                episode = get("episode").to(torch.int64)
                frame = get("frame").to(torch.int64)
                for e, f in zip(episode.tolist(), frame.tolist(), strict=True):
                    frames.setdefault(e, []).append(f)
                if "extra.attn_rows" not in keys:
                    continue
                rows = get("extra.attn_rows").to(torch.int64)
                r = int(rows.shape[0])
                n = int(episode.shape[0])
                mz = mv = coords = None
                if "extra.mz" in keys:
                    mz = get("extra.mz").to(torch.float64)
                elif "extra.attn_z" in keys:
                    mz = map_z(get("extra.attn_z"))
                if "extra.mv" in keys:
                    mv = get("extra.mv").to(torch.float64)
                elif "extra.source_keys" in keys and "v" in keys:
                    mv = map_v(get("v")[rows], get("extra.source_keys"))
                if "extra.coords" in keys:
                    coords = get("extra.coords").to(torch.float64)
                    if coords.shape[0] == n and n != r:
                        coords = coords[rows]
                    coords_ndim = coords.ndim - 1
        except SafetensorError as exc:
            raise UserInputError(f"{path} is not a readable safetensors file ({exc}); rerun the extraction") from None
        for name, arr in (("extra.mz/attn_z", mz), ("extra.mv", mv), ("extra.coords", coords)):
            if arr is not None and arr.shape[0] != r:
                raise UserInputError(
                    f"{path}: {name} has {arr.shape[0]} rows but extra.attn_rows has {r}; rerun the extraction"
                )
        if r and (int(rows.min()) < 0 or int(rows.max()) >= n):
            raise UserInputError(f"{path}: extra.attn_rows points outside the shard's {n} rows; rerun the extraction")
        for i, row in enumerate(rows.tolist()):
            e, f = int(episode[row]), int(frame[row])
            attention.setdefault(e, {})[f] = FrameAttention(
                frame=f,
                mz=None if mz is None else mz[i],
                mv=None if mv is None else mv[i],
                coords=None if coords is None else coords[i],
            )
    # The sampler's points are [T, 2] per row on one canvas, [V, T, 2] with a sampler per view.
    global_canvas = coords_ndim != 3
    name = manifest.get("variant") or root.resolve().name
    return AttentionExport(
        path=root,
        name=_safe_name(str(name)),
        sha256=export_sha256(root),
        layout=_layout_from_provenance(prov, root, global_canvas),
        datasets=_datasets_from_provenance(prov),
        episodes=tuple(sorted(frames)),
        frames={e: tuple(sorted(f)) for e, f in frames.items()},
        attention=attention,
    )


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_") or "export"
