"""The toolkit's export directory: sharded safetensors plus a manifest.

Layout::

    EXPORT/
      manifest.json                 written last; its presence marks the export complete
      shards/shard-00000.safetensors
      shards/shard-00001.safetensors
      ...

Each shard is itself a valid feature file (same keys as
:mod:`copper_probe.io.features`, ``perturbed.row`` local to the shard) holding whole
episodes, so shards can be written by independent processes (one per rank or per
episode batch) and read with ``safetensors.safe_open``, which memory-maps the file.
Every shard is written to a temporary name and renamed, and its SHA-256 is recorded
in the manifest, so a half-written or altered shard is never read as complete.

``manifest.json`` keys: ``format`` ("copper-probe-export"), ``format_version`` (1),
``variant``, ``perturbation_names``, ``reps`` (name -> per-row shape), ``rows``,
``perturbed_rows``, ``shards`` (list of ``file``, ``rows``, ``perturbed_rows``,
``episodes``, ``sha256``) and ``provenance`` (free-form, JSON).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from copper_probe._atomic import atomic_write_text
from copper_probe.errors import UserInputError
from copper_probe.io.features import (
    _read_safetensors,
    file_sha256,
    table_from_arrays,
    table_to_arrays,
)
from copper_probe.io.safetensors_io import save_safetensors
from copper_probe.io.table import REP_NAMES, RepresentationTable

EXPORT_FORMAT = "copper-probe-export"
EXPORT_FORMAT_VERSION = 1
MANIFEST = "manifest.json"


def is_export_dir(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a directory that looks like an export (complete or not)."""
    p = Path(path)
    return p.is_dir() and ((p / MANIFEST).exists() or (p / "shards").is_dir())


class ExportWriter:
    """Writes an export directory shard by shard; ``finalize`` writes the manifest.

    Args:
        root: the export directory (created if missing).
        overwrite: allow writing into a directory that already holds a manifest.
    """

    def __init__(self, root: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        self.root = Path(root)
        if (self.root / MANIFEST).exists() and not overwrite:
            raise UserInputError(
                f"{self.root} already holds a complete export; choose another --out or pass --overwrite"
            )
        try:
            (self.root / "shards").mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserInputError(f"cannot create export directory {self.root}: {exc.strerror}; choose a writable --out") from exc
        if overwrite:
            (self.root / MANIFEST).unlink(missing_ok=True)

    def shard_path(self, index: int) -> Path:
        return self.root / "shards" / f"shard-{index:05d}.safetensors"

    def write_shard(self, index: int, table: RepresentationTable) -> dict[str, Any]:
        """Write ``table`` (whole episodes) as shard ``index``; returns its manifest entry."""
        arrays, meta = table_to_arrays(table)
        episodes = sorted(set(table.episode.tolist()))
        meta = {**meta, "episodes": json.dumps(episodes)}
        path = self.shard_path(index)
        save_safetensors(arrays, path, meta)
        return self._entry(path, table.num_rows, 0 if table.perturbed is None else table.perturbed.count, episodes)

    def _entry(self, path: Path, rows: int, perturbed: int, episodes: Sequence[int]) -> dict[str, Any]:
        return {
            "file": path.relative_to(self.root).as_posix(),
            "rows": rows,
            "perturbed_rows": perturbed,
            "episodes": list(episodes),
            "sha256": file_sha256(path),
        }

    def completed_shards(self) -> dict[int, dict[str, Any]]:
        """Shards already on disk (from an interrupted run), by index, with their entries.

        Temporary files of an interrupted write are removed; only renamed (complete)
        shards count.
        """
        done: dict[int, dict[str, Any]] = {}
        for tmp in (self.root / "shards").glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        for path in sorted((self.root / "shards").glob("shard-*.safetensors")):
            arrays, meta = _read_safetensors(path)
            index = int(path.stem.split("-")[1])
            p_rows = int(arrays["perturbed.row"].shape[0]) if "perturbed.row" in arrays else 0
            done[index] = self._entry(path, int(arrays["episode"].shape[0]), p_rows, json.loads(meta["episodes"]))
        return done

    def finalize(
        self,
        entries: Sequence[Mapping[str, Any]],
        *,
        variant: str | None,
        perturbation_names: Sequence[str],
        reps: Mapping[str, Sequence[int]],
        provenance: Mapping[str, Any],
    ) -> Path:
        """Write ``manifest.json`` (atomically) listing ``entries`` in order."""
        entries = sorted(entries, key=lambda e: e["file"])
        manifest = {
            "format": EXPORT_FORMAT,
            "format_version": EXPORT_FORMAT_VERSION,
            "variant": variant,
            "perturbation_names": list(perturbation_names),
            "reps": {k: list(v) for k, v in reps.items()},
            "rows": sum(int(e["rows"]) for e in entries),
            "perturbed_rows": sum(int(e["perturbed_rows"]) for e in entries),
            "shards": [dict(e) for e in entries],
            "provenance": dict(provenance),
        }
        path = self.root / MANIFEST
        atomic_write_text(path, json.dumps(manifest, indent=2, sort_keys=False) + "\n")
        return path


def write_export(
    root: str | os.PathLike[str],
    tables: Sequence[RepresentationTable],
    *,
    provenance: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write one shard per table and the manifest; returns the export directory."""
    if not tables:
        raise UserInputError("an export needs at least one shard")
    writer = ExportWriter(root, overwrite=overwrite)
    first = tables[0]
    names = first.perturbed.names if first.perturbed is not None else ()
    entries = [writer.write_shard(i, t) for i, t in enumerate(tables)]
    writer.finalize(
        entries,
        variant=first.variant,
        perturbation_names=names,
        reps={k: list(v.shape[1:]) for k, v in first.reps.items()},
        provenance=provenance or {},
    )
    return writer.root


def read_manifest(root: str | os.PathLike[str]) -> dict[str, Any]:
    """The validated ``manifest.json`` of a complete export.

    The manifest is untrusted input: its structure is checked (an object whose ``shards``
    is a non-empty list of objects with a string ``file`` and a 64-hex ``sha256``) and
    every shard's ``file`` must resolve, symlinks included, to a file inside the
    export's own ``shards/`` folder, so a manifest can never make the toolkit open
    (or reveal the hash of) a file outside its export.
    """
    root = Path(root)
    path = root / MANIFEST
    try:
        exists = path.exists()
        is_file = path.is_file()
    except OSError as exc:  # e.g. a symlink loop
        raise UserInputError(f"{path} cannot be read ({exc.strerror or exc}); rerun the extraction") from None
    if not exists and path.is_symlink():
        raise UserInputError(f"{path} is a symlink that resolves to nothing (a loop or a missing target); replace it "
                             f"with the export's own {MANIFEST} or rerun the extraction")  # fmt: skip
    if not exists:
        raise UserInputError(
            f"{root} is not a complete export (no {MANIFEST}): the extraction that writes it did not "
            "finish; rerun it with the same arguments to resume"
        )
    if not is_file:
        raise UserInputError(f"{path} is not a file; an export's {MANIFEST} is the JSON file extraction writes last")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path} is not valid JSON ({exc}); rerun the extraction") from None
    except RecursionError:
        raise UserInputError(f"{path} nests JSON too deeply to be a manifest; rerun the extraction") from None
    except OSError as exc:
        raise UserInputError(f"{path} cannot be read ({exc.strerror or exc}); rerun the extraction") from None
    if not isinstance(manifest, dict):
        raise UserInputError(f"{path}: expected a JSON object, got {type(manifest).__name__}; rerun the extraction")
    if manifest.get("format") != EXPORT_FORMAT or manifest.get("format_version") != EXPORT_FORMAT_VERSION:
        raise UserInputError(
            f"{path}: expected format {EXPORT_FORMAT} version {EXPORT_FORMAT_VERSION}, got "
            f"{manifest.get('format')!r} version {manifest.get('format_version')!r}"
        )
    shards = manifest.get("shards")
    if not isinstance(shards, list) or not shards:
        raise UserInputError(f"{path}: 'shards' must be a non-empty list of shard entries, got {_kind(shards)}")
    for i, entry in enumerate(shards):
        if not isinstance(entry, dict):
            raise UserInputError(f"{path}: shard entry {i} must be an object, got {_kind(entry)}")
        for key, ok in (("file", isinstance(entry.get("file"), str) and entry.get("file")),
                        ("sha256", isinstance(entry.get("sha256"), str) and _HEX64.fullmatch(entry["sha256"] or ""))):
            if not ok:
                raise UserInputError(
                    f"{path}: shard entry {i} needs {key!r} ({'a relative path under shards/' if key == 'file' else '64 hex digits'}), "
                    f"got {_kind(entry.get(key))}; rerun the extraction"
                )  # fmt: skip
        for key in ("rows", "episodes"):
            if key in entry and (isinstance(entry[key], bool) or not isinstance(entry[key], (int, list))):
                raise UserInputError(f"{path}: shard entry {i} field {key!r} has the wrong type ({_kind(entry[key])})")
        shard_path(root, entry)
    for key in ("variant",):
        if manifest.get(key) is not None and not isinstance(manifest[key], str):
            raise UserInputError(f"{path}: {key!r} must be a string or null, got {_kind(manifest[key])}")
    names = manifest.get("perturbation_names", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise UserInputError(f"{path}: 'perturbation_names' must be a list of strings, got {_kind(names)}")
    if not isinstance(manifest.get("provenance", {}), dict):
        raise UserInputError(f"{path}: 'provenance' must be an object, got {_kind(manifest.get('provenance'))}")
    _check_schema(path, "provenance", manifest.get("provenance", {}), PROVENANCE_SCHEMA)
    return manifest


_NUMBER = (int, float)
# The parts of an export's provenance the toolkit reads, with their JSON types; a part may be
# absent or null, and anything else it holds is kept as given. (dict, {...}): an object of these
# fields; [X]: a list of X; a tuple of types: the leaf's types.
PROVENANCE_SCHEMA: dict[str, Any] = {
    "checkpoint": (dict, {"path": (str,), "content_hash": (str,), "preset": (str,), "variant": (str,),
                          "untrained": (bool,), "init_seed": (int,), "format": (str,)}),
    # One record per dataset as extraction writes it; older and hand-made exports give one record or a name.
    "dataset": (list, dict, str),
    "extraction": (dict, {"checkpoint": (dict, {}), "datasets": [(dict, {})], "sampling": (dict, {}),
                          "horizon": (int,), "perturbations": (dict, {}), "reps": [(str,)], "world_encoder": (dict, {}),
                          "text": (dict, {}), "dtype": (str,), "device": (str,), "resize": (str,), "cameras": [(list, str)],
                          "variant": (str,), "fingerprint": (str,)}),
    "layout": (dict, {"views": [(dict, {"key": (str,), "height": (int,), "width": (int,), "grid": [(int,)],
                                        "origin": [(int,)], "patch_offset": (int,)})],
                      "camera_keys": [(str,)], "world_patch_size": (int,), "dino_patch_size": (int,),
                      "dino_image_sizes": [(list,)], "dino_grids": [(list,)], "canvas": [(int,)], "view_layout": (str,),
                      "K": (int,), "N": (int,), "v_tokens": (int,), "resize": (str,), "extras": (dict, {})}),
    "episodes": [(dict, {"id": (int,), "dataset": (int,), "episode": (int,), "task": (int,), "instruction": (str,),
                         "length": (int,), "frames": (int,), "sampled": [(int,)]})],
    "readings": (dict, {}),
    "toolkit": (dict, {"name": (str,), "version": (str,)}),
}  # fmt: skip


def _type_name(spec: Any) -> str:
    if isinstance(spec, list):
        return "a list"
    if isinstance(spec, tuple) and spec and spec[0] is dict:
        return "an object"
    return " or ".join("a number" if t in _NUMBER else {str: "a string", bool: "true/false", list: "a list",
                                                        dict: "an object"}.get(t, t.__name__) for t in spec)  # fmt: skip


def _check_schema(path: Path, where: str, value: Any, spec: Any) -> None:
    """``value`` against a PROVENANCE_SCHEMA entry; null stands for absent."""
    if value is None:
        return
    if isinstance(spec, dict):
        spec = (dict, spec)
    if isinstance(spec, list):
        ok = isinstance(value, list)
    elif spec[0] is dict and len(spec) == 2 and isinstance(spec[1], dict):
        ok = isinstance(value, dict)
    else:
        ok = isinstance(value, spec) and not (isinstance(value, bool) and bool not in spec)
    if not ok:
        raise UserInputError(
            f"{path}: {where} must be {_type_name(spec)}, got {_kind(value)}; the manifest was altered: rerun the "
            "extraction"
        )
    if isinstance(spec, list):
        for i, item in enumerate(value):
            _check_schema(path, f"{where}[{i}]", item, spec[0])
    elif spec[0] is dict and len(spec) == 2 and isinstance(spec[1], dict):
        for key, sub in spec[1].items():
            if key in value:
                _check_schema(path, f"{where}.{key}", value[key], sub)


_HEX64 = re.compile(r"[0-9a-f]{64}")


def _kind(value: Any) -> str:
    return "nothing" if value is None else f"{type(value).__name__} {str(value)[:40]!r}"


def shard_path(root: str | os.PathLike[str], entry: dict[str, Any]) -> Path:
    """The file of a manifest's shard entry, which must lie inside ``root/shards/`` (symlinks resolved)."""
    root = Path(root)
    name = str(entry.get("file"))
    base = (root / "shards").resolve()
    try:
        target = (root / name).resolve()
    except (OSError, RuntimeError) as exc:  # symlink loops
        raise UserInputError(f"{root}: shard {name!r} cannot be resolved ({exc}); rerun the extraction") from None
    if Path(name).is_absolute() or base not in target.parents:
        raise UserInputError(
            f"{root}: shard {name!r} lies outside the export's shards/ folder; a manifest may only name files "
            "under shards/ (rerun the extraction)"
        )
    return root / name


def check_shard_entry(root: Path, entry: Mapping[str, Any], arrays: Mapping[str, np.ndarray],
                      meta: Mapping[str, str], manifest: Mapping[str, Any]) -> None:  # fmt: skip
    """What the manifest says of a shard (rows, perturbed rows, episodes, representation shapes,
    perturbation names) must be what the shard holds; a disagreement is an altered manifest."""
    name = entry["file"]

    def refuse(what: str, said: Any, held: Any) -> None:
        raise UserInputError(
            f"{root}: {MANIFEST} says shard {name} has {what} {said!r}, the shard holds {held!r}; the manifest "
            "was altered or belongs to another export: rerun the extraction"
        )

    if "episode" not in arrays:
        raise UserInputError(f"{root}: shard {name} has no 'episode' array; it is not a shard of an export")
    rows = int(arrays["episode"].shape[0]) if arrays["episode"].ndim else 0
    if "rows" in entry and entry["rows"] != rows:
        refuse("rows", entry["rows"], rows)
    p_rows = int(arrays["perturbed.row"].shape[0]) if "perturbed.row" in arrays else 0
    if "perturbed_rows" in entry and entry["perturbed_rows"] != p_rows:
        refuse("perturbed_rows", entry["perturbed_rows"], p_rows)
    episodes = sorted({int(e) for e in np.asarray(arrays["episode"]).reshape(-1).tolist()})
    if "episodes" in entry and entry["episodes"] != episodes:
        refuse("episodes", entry["episodes"], episodes)
    reps = manifest.get("reps")
    if reps is not None:
        held = {k: list(arrays[k].shape[1:]) for k in REP_NAMES if k in arrays}
        if not isinstance(reps, dict) or {k: v for k, v in reps.items()} != held:
            refuse("representations", reps, held)
    names = manifest.get("perturbation_names")
    if names is not None and "perturbed.names" in meta:
        held_names = [s for s in meta["perturbed.names"].split(",") if s]
        if list(names) != held_names:
            refuse("perturbation names", names, held_names)


def _check_totals(root: Path, manifest: Mapping[str, Any], parts: Sequence[Mapping[str, Any]]) -> None:
    for key, field in (("rows", "episode"), ("perturbed_rows", "perturbed.row")):
        total = sum(int(a[field].shape[0]) if field in a else 0 for a in parts)
        if key in manifest and manifest[key] != total:
            raise UserInputError(
                f"{root}: {MANIFEST} says {key} = {manifest[key]!r}, its shards hold {total}; the manifest was "
                "altered: rerun the extraction"
            )


class _Header:
    """A tensor's shape, from a safetensors header, without its data."""

    def __init__(self, shape: Sequence[int]) -> None:
        self.shape = tuple(shape)
        self.ndim = len(self.shape)


def check_export_structure(root: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest, checked against its shards' headers and episode ids only (no representation is read).

    What :func:`load_export` checks of the structure, at the cost of reading headers: for
    ``doctor`` and other quick looks. Hashes are not checked (that needs every byte).
    """
    from safetensors import SafetensorError, safe_open

    root = Path(root)
    manifest = read_manifest(root)
    parts = []
    for entry in manifest["shards"]:
        path = shard_path(root, entry)
        if not path.is_file():
            raise UserInputError(f"{root}: shard {entry['file']} listed in {MANIFEST} is missing; rerun the extraction")
        try:
            with safe_open(str(path), framework="np") as fh:
                meta = dict(fh.metadata() or {})
                arrays: dict[str, Any] = {k: _Header(fh.get_slice(k).get_shape()) for k in fh.keys()}  # noqa: SIM118
                if "episode" in arrays and arrays["episode"].ndim == 1 and arrays["episode"].shape[0] <= 1 << 24:
                    arrays["episode"] = fh.get_tensor("episode")
                elif "episode" in arrays:
                    raise UserInputError(f"{root}: shard {entry['file']} has an 'episode' array of shape "
                                         f"{list(arrays['episode'].shape)}; expected one id per row: rerun the extraction")  # fmt: skip
        except (SafetensorError, OSError, ValueError) as exc:
            raise UserInputError(f"{root}: shard {entry['file']} is not a readable safetensors file ({exc}); "
                                 "rerun the extraction") from None  # fmt: skip
        check_shard_entry(root, entry, arrays, meta, manifest)
        parts.append(arrays)
    _check_totals(root, manifest, parts)
    return manifest


def export_sha256(root: str | os.PathLike[str]) -> str:
    """Content hash of an export: the SHA-256 of its manifest (which holds every shard's hash)."""
    return hashlib.sha256((Path(root) / MANIFEST).read_bytes()).hexdigest()


def load_export(root: str | os.PathLike[str], *, verify: bool = True) -> RepresentationTable:
    """Read a complete export directory into one validated table.

    Args:
        root: the export directory.
        verify: check each shard's SHA-256 against the manifest.

    Raises:
        UserInputError: incomplete export, missing or altered shard, bad values.
    """
    root = Path(root)
    manifest = read_manifest(root)
    parts: list[dict[str, np.ndarray]] = []
    names: str | None = None
    variant = manifest.get("variant")
    for entry in manifest["shards"]:
        path = shard_path(root, entry)
        if not path.is_file():
            raise UserInputError(f"{root}: shard {entry['file']} listed in {MANIFEST} is missing; rerun the extraction")
        if verify and file_sha256(path) != entry["sha256"]:
            raise UserInputError(
                f"{root}: shard {entry['file']} does not match the hash in {MANIFEST} (altered or "
                "truncated); rerun the extraction"
            )
        arrays, meta = _read_safetensors(path)
        check_shard_entry(root, entry, arrays, meta, manifest)
        if "perturbed.names" in meta:
            if names is not None and meta["perturbed.names"] != names:
                raise UserInputError(
                    f"{root}: shard {entry['file']} names perturbations {meta['perturbed.names']!r}, an earlier "
                    f"shard {names!r}; every shard of an export must use the same perturbation list"
                )
            names = meta["perturbed.names"]
        parts.append(arrays)
    if not parts:
        raise UserInputError(f"{root}: the export lists no shards; rerun the extraction")
    _check_totals(root, manifest, parts)
    keys = set(parts[0])
    for i, arrays in enumerate(parts[1:], start=1):
        if set(arrays) != keys:
            raise UserInputError(f"{root}: shard {i} has keys {sorted(arrays)}, shard 0 has {sorted(keys)}")
    merged: dict[str, np.ndarray] = {}
    offset = 0
    rows = []
    for arrays in parts:
        if "perturbed.row" in arrays:
            rows.append(arrays["perturbed.row"].astype(np.int64) + offset)
        offset += int(arrays["episode"].shape[0])
    for key in keys:
        merged[key] = np.concatenate([a[key] for a in parts], axis=0)
    if rows:
        merged["perturbed.row"] = np.concatenate(rows)
    meta = {"perturbed.names": names or ",".join(manifest.get("perturbation_names", []))} if "perturbed.row" in keys else {}
    if variant:
        meta["variant"] = variant
    source = {
        "path": str(root),
        "format": f"{EXPORT_FORMAT}/{EXPORT_FORMAT_VERSION}",
        "sha256": export_sha256(root),
        "provenance": manifest.get("provenance", {}),
    }
    return table_from_arrays(merged, meta, source)

