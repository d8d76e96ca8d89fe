"""The flat feature file: one ``.npz`` or ``.safetensors`` any framework can write.

Keys (README "Feature files" documents them for users):

================  ==============  ==============================================
key               dtype, shape    meaning
================  ==============  ==============================================
z, v, f, f_k      float [N, ...]  representations of the clean rows (at least
                                  one of z, v); [N, K, d] keeps the token axis
episode           int [N]         episode id
frame             int [N]         frame id, distinct within an episode
task              int [N]         optional, non-negative task id
action            float [N, H, A] optional, the action chunk starting at the frame
variant           string          optional (npz: 0-d string array; safetensors:
                                  metadata ``variant``)
perturbed.<rep>   float [M, ...]  optional perturbed views of some rows
perturbed.row     int [M]         clean row each view perturbs
perturbed.kind    int [M]         0-based index into perturbed.names
perturbed.names   strings         npz: string array; safetensors: metadata
                                  ``perturbed.names``, comma-separated
extra.*           anything        ignored by the toolkit
================  ==============  ==============================================

Loading never executes code: npz is read with ``allow_pickle=False`` and
safetensors holds raw tensors only.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe._atomic import atomic_path
from copper_probe.errors import UserInputError
from copper_probe.io.safetensors_io import save_safetensors
from copper_probe.io.table import (
    REP_NAMES,
    PerturbedViews,
    RepresentationTable,
    check_row_counts,
    validate_table,
)

FEATURE_SUFFIXES: tuple[str, ...] = (".npz", ".safetensors")
_ROW_KEYS = ("episode", "frame", "task", "action")
_PERTURBED_FIELDS = ("row", "kind", "names")
_KNOWN = frozenset(REP_NAMES) | frozenset(_ROW_KEYS) | {"variant"} | {
    f"perturbed.{k}" for k in (*REP_NAMES, *_PERTURBED_FIELDS)
}


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def available_memory_bytes() -> int:
    """Memory the kernel says a new allocation can take now (MemAvailable), else physical memory."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return 1 << 62


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _npz_entry_header(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[Any, int]:
    """(shape, fortran, dtype) and the data's byte count, read from one entry's .npy header only."""
    key = info.filename[: -len(".npy")]
    with zf.open(info) as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except (ValueError, SyntaxError, TypeError) as exc:
            raise UserInputError(
                f"{path}: entry '{info.filename}' is not a readable .npy array ({exc}); rewrite the file with numpy.savez"
            ) from exc
        header_len = fh.tell()
    if dtype.hasobject:
        raise UserInputError(
            f"{path}: key '{key}' is an object array that needs pickle, which is never "
            "loaded; store it as a numeric or fixed-width string array"
        )
    nbytes = dtype.itemsize
    for size in shape:
        nbytes *= int(size)
    if info.file_size != header_len + nbytes:
        raise UserInputError(
            f"{path}: key '{key}' declares shape {tuple(shape)} of {dtype.str} ({nbytes:,} bytes) but its entry "
            f"holds {max(info.file_size - header_len, 0):,} bytes of data (truncated or forged); rewrite the file "
            "with numpy.savez"
        )
    return (tuple(int(d) for d in shape), bool(fortran), dtype), nbytes


def _read_npz_entry(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, header: Any, nbytes: int) -> np.ndarray:
    """The entry's array, decompressed into a buffer of exactly its declared size and no further."""
    shape, fortran, dtype = header
    flat = np.empty(nbytes // dtype.itemsize if dtype.itemsize else 0, dtype=dtype)
    buf = memoryview(flat.view(np.uint8) if nbytes else bytearray())
    key = info.filename[: -len(".npy")]
    with zf.open(info) as fh:
        fh.seek(info.file_size - nbytes)  # past the header, whose length the size check fixed
        done = 0
        while done < nbytes:
            got = fh.readinto(buf[done : done + (1 << 24)])
            if not got:
                raise UserInputError(
                    f"{path}: key '{key}' ends after {done:,} of its {nbytes:,} bytes (truncated); "
                    "rewrite the file with numpy.savez"
                )
            done += got
        if fh.read(1):
            raise UserInputError(
                f"{path}: key '{key}' holds more bytes than its shape {shape} declares (forged); "
                "rewrite the file with numpy.savez"
            )
    if fortran:
        return flat.reshape(shape[::-1]).transpose()
    return flat.reshape(shape)


def read_npz(path: Path, keys: Collection[str] | None = None, check_rows: bool = False) -> dict[str, np.ndarray]:
    """The arrays of an npz archive (those named in ``keys``, else all but ``extra.*``), read without
    pickle and only after every header checks out.

    Each entry's .npy header is read first; its declared size must equal the bytes the entry
    holds, the per-row keys must agree on N, and the total must fit in available memory, all
    before any data is read. So a header declaring terabytes, or a small deflated entry that
    would expand to gigabytes of mismatched rows, is refused without allocating or
    decompressing it. ``check_rows``: the feature-file keys must agree on their row count.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            infos = [i for i in zf.infolist() if not i.is_dir()]
            names = [i.filename for i in infos]
            if keys is None:
                infos = [i for i in infos if not i.filename.startswith("extra.")]  # ignored, never read
            else:
                infos = [i for i in infos if i.filename[: -len(".npy")] in keys]
            bad = [n for n in names if not n.endswith(".npy")]
            if bad:
                raise UserInputError(
                    f"{path}: entry '{bad[0]}' is not an .npy array; an npz archive holds only <key>.npy entries "
                    "(write it with numpy.savez)"
                )
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise UserInputError(f"{path}: entry '{dup[0]}' appears twice; write the archive with numpy.savez")
            headers = {i.filename[: -len(".npy")]: (i, *_npz_entry_header(path, zf, i)) for i in infos}
            if check_rows:
                check_row_counts(str(path), {k: h[1][0] for k, h in headers.items()})
            total = sum(h[2] for h in headers.values())
            free = available_memory_bytes()
            if total > free:
                raise UserInputError(
                    f"{path}: its arrays declare {_gib(total)} but only {_gib(free)} of memory is available; "
                    "split the file or free memory"
                )
            arrays = {k: _read_npz_entry(path, zf, info, header, nbytes) for k, (info, header, nbytes) in headers.items()}
    except UserInputError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, NotImplementedError, ValueError) as exc:
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as fh:
                head = fh.read(2)
            if head[:1] == b"\x80":
                raise UserInputError(
                    f"{path} is a pickle, not an npz archive; pickles are never loaded "
                    "(they can run code): save with numpy.savez or safetensors"
                ) from exc
        raise UserInputError(
            f"{path} is not a readable npz archive (truncated or corrupt: {exc}); rewrite it with numpy.savez"
        ) from exc
    return arrays


def _read_npz(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A feature file's arrays (rows checked before reading) and its string metadata."""
    arrays = read_npz(path, check_rows=True)
    meta: dict[str, str] = {}
    for key in ("variant", "perturbed.names"):
        if key in arrays:
            value = arrays.pop(key)
            if value.dtype.kind not in "US":
                raise UserInputError(f"{path}: '{key}' must be a string array, got dtype {value.dtype}")
            meta[key] = str(value) if value.ndim == 0 else ",".join(str(s) for s in value.reshape(-1))
    return arrays, meta


def _read_safetensors(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="np") as fh:
            meta = dict(fh.metadata() or {})
            keys = [k for k in fh.keys() if not k.startswith("extra.")]
            shapes = {k: tuple(fh.get_slice(k).get_shape()) for k in keys}
            # The library has checked every tensor's offsets against the file's size; before
            # copying anything, check that the rows agree and that the copy fits in memory.
            check_row_counts(str(path), shapes)
            total = os.path.getsize(path)
            free = available_memory_bytes()
            if total > free:
                raise UserInputError(
                    f"{path}: its arrays take {_gib(total)} but only {_gib(free)} of memory is available; "
                    "split the file or free memory"
                )
            arrays = {key: fh.get_tensor(key) for key in keys}
    except UserInputError:
        raise
    except (SafetensorError, OSError, ValueError, TypeError) as exc:
        raise UserInputError(
            f"{path} is not a readable safetensors file (truncated or corrupt: {exc}); "
            "rewrite it with safetensors.numpy.save_file or safetensors.torch.save_file"
        ) from exc
    return arrays, meta


def _to_tensor(path: Path, key: str, a: np.ndarray) -> torch.Tensor:
    if a.dtype.kind in "fc":
        if a.dtype.kind == "c":
            raise UserInputError(f"{path}: '{key}' is complex; store real floats")
        # float16/bfloat16 inputs are widened: metrics accumulate in float32 or better.
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64 if a.dtype == np.float64 else np.float32))
    if a.dtype.kind in "iu":
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64))
    if a.dtype.kind == "b":
        return torch.from_numpy(np.ascontiguousarray(a))
    raise UserInputError(f"{path}: '{key}' has unsupported dtype {a.dtype}; store numbers")


def table_from_arrays(
    arrays: Mapping[str, np.ndarray], meta: Mapping[str, str], source: dict[str, Any]
) -> RepresentationTable:
    """Build and validate a table from the feature-file keys (see module docstring)."""
    path = Path(source.get("path", "input"))
    arrays = {k: v for k, v in arrays.items() if not k.startswith("extra.")}
    unknown = sorted(set(arrays) - _KNOWN)
    if unknown:
        raise UserInputError(
            f"{path}: unknown keys {', '.join(unknown)}; expected z/v/f/f_k, episode, frame, "
            "task, action, perturbed.<rep|row|kind|names> (prefix other data with 'extra.')"
        )
    missing = [k for k in ("episode", "frame") if k not in arrays]
    if missing:
        raise UserInputError(
            f"{path}: missing key(s) {', '.join(missing)}; a feature file needs episode [N] and frame [N] "
            f"beside z and/or v (found: {', '.join(sorted(arrays)) or 'nothing'})"
        )
    t = {k: _to_tensor(path, k, a) for k, a in arrays.items()}
    reps = {k: t[k] for k in REP_NAMES if k in t}
    if not reps:
        raise UserInputError(
            f"{path}: no representation found; expected at least one of z, v "
            f"(found: {', '.join(sorted(arrays))})"
        )
    p_reps = {k: t[f"perturbed.{k}"] for k in REP_NAMES if f"perturbed.{k}" in t}
    p_fields = [k for k in ("perturbed.row", "perturbed.kind") if k in t]
    perturbed = None
    if p_reps or p_fields or "perturbed.names" in meta:
        need = [k for k in ("perturbed.row", "perturbed.kind") if k not in t]
        if "perturbed.names" not in meta:
            need.append("perturbed.names")
        if need:
            raise UserInputError(
                f"{path}: perturbed views need {', '.join(need)} as well; "
                "give perturbed.<rep>, perturbed.row, perturbed.kind and perturbed.names together"
            )
        names = tuple(s.strip() for s in meta["perturbed.names"].split(",")) if meta["perturbed.names"] else ()
        perturbed = PerturbedViews(reps=p_reps, row=t["perturbed.row"], kind=t["perturbed.kind"], names=names)
    table = RepresentationTable(
        reps=reps,
        episode=t["episode"],
        frame=t["frame"],
        task=t.get("task"),
        action=t.get("action"),
        variant=meta.get("variant") or None,
        perturbed=perturbed,
        source=source,
    )
    return validate_table(table)


def load_feature_file(path: str | os.PathLike[str]) -> RepresentationTable:
    """Read a feature file (``.npz`` or ``.safetensors``) into a validated table.

    Raises:
        UserInputError: missing or unreadable file, wrong keys, bad values.
    """
    p = Path(path)
    if not p.is_file():
        raise UserInputError(
            f"feature file {p} does not exist; pass an existing .npz/.safetensors file or an export directory"
        )
    if p.suffix == ".npz":
        arrays, meta = _read_npz(p)
        fmt = "npz"
    elif p.suffix == ".safetensors":
        arrays, meta = _read_safetensors(p)
        fmt = "safetensors"
    else:
        raise UserInputError(
            f"{p}: unknown file type '{p.suffix}'; expected a .npz or .safetensors feature file or an export directory"
        )
    source = {"path": str(p), "format": f"feature-file/{fmt}", "sha256": file_sha256(p)}
    return table_from_arrays(arrays, meta, source)


def table_to_arrays(table: RepresentationTable) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The feature-file arrays and string metadata of a table (inverse of table_from_arrays)."""
    arrays: dict[str, np.ndarray] = {k: v.numpy() for k, v in table.reps.items()}
    arrays["episode"] = table.episode.numpy()
    arrays["frame"] = table.frame.numpy()
    if table.task is not None:
        arrays["task"] = table.task.numpy()
    if table.action is not None:
        arrays["action"] = table.action.numpy()
    meta: dict[str, str] = {}
    if table.variant:
        meta["variant"] = table.variant
    if table.perturbed is not None:
        p = table.perturbed
        for k, v in p.reps.items():
            arrays[f"perturbed.{k}"] = v.numpy()
        arrays["perturbed.row"] = p.row.numpy()
        arrays["perturbed.kind"] = p.kind.numpy()
        meta["perturbed.names"] = ",".join(p.names)
    return arrays, meta


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An uncompressed npz with fixed entry timestamps, so equal arrays give equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def save_feature_file(table: RepresentationTable, path: str | os.PathLike[str]) -> Path:
    """Write a table as a feature file, atomically; the suffix picks the format."""
    p = Path(path)
    arrays, meta = table_to_arrays(table)
    if p.suffix == ".safetensors":
        save_safetensors(arrays, p, meta or None)
    elif p.suffix == ".npz":
        out = dict(arrays)
        if "variant" in meta:
            out["variant"] = np.array(meta["variant"])
        if "perturbed.names" in meta:
            out["perturbed.names"] = np.array(table.perturbed.names if table.perturbed else [], dtype=str)
        with atomic_path(p) as tmp:
            _write_npz(tmp, out)
    else:
        raise UserInputError(f"{p}: a feature file must end in .npz or .safetensors")
    return p
