"""Structural fuzz of the three JSON files a user hands the toolkit: an export's manifest.json,
a dataset's meta/info.json and a checkpoint's config.json.

Every field (to three levels) is removed, and replaced by each wrong JSON type, and the
whole file is replaced by absurd nesting. Every outcome must be exit 0 with the same
results as the intact file, or exit 2 with one line of error; never a traceback or an
internal error, and never a file written or changed.
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.errors import UserInputError

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "extractors"))
import extract_helpers as helpers  # noqa: E402

WRONG = (None, True, -1, 1.5, "x", [], {}, [[[[[]]]]], 10**30)
DEPTH = 3
DEEP = "[" * 100_000 + "]" * 100_000
# The parts of a document that are results; provenance the input carries may be echoed as given.
RESULT_KEYS = ("results", "settings", "episodes", "frame_spacing", "features", "cameras", "tasks", "total_frames",
               "counts")  # fmt: skip


def mutations(doc, path=()):
    """(path, what, mutated document) for every field removed or retyped, to DEPTH levels."""
    if isinstance(doc, dict):
        for key, value in doc.items():
            removed = copy.deepcopy(doc)
            del removed[key]
            yield (*path, key), "removed", removed
            for wrong in WRONG:
                if wrong == value and type(wrong) is type(value):
                    continue
                changed = copy.deepcopy(doc)
                changed[key] = wrong
                yield (*path, key), repr(wrong), changed
            if isinstance(value, (dict, list)) and len(path) + 1 < DEPTH:
                for sub_path, what, sub in mutations(value, (*path, key)):
                    changed = copy.deepcopy(doc)
                    changed[key] = sub
                    yield sub_path, what, changed
    elif isinstance(doc, list) and doc:
        for sub_path, what, sub in mutations(doc[0], (*path, 0)):
            changed = copy.deepcopy(doc)
            changed[0] = sub
            yield sub_path, what, changed


def snapshot(root: Path):
    return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


def results(text: str):
    doc = json.loads(text)
    return {k: doc.get(k) for k in RESULT_KEYS}


def fuzz(capsys, target: Path, argv, watched: Path, library_read=None, exit_codes=(0, 2)):
    """Run argv for every mutation of target; return the cases that broke the rule."""
    original = target.read_text()
    assert main(argv) == 0
    base = results(capsys.readouterr().out)
    base_read = library_read() if library_read else None
    cases = [(p, w, json.dumps(d)) for p, w, d in mutations(json.loads(original))]
    cases += [(("<file>",), "a list", "[]"), (("<file>",), "nested 100000 deep", DEEP), (("<file>",), "null", "null")]
    broken = []
    try:
        for path, what, text in cases:
            target.write_text(text)
            before = snapshot(watched)
            code = main(argv)
            out, err = capsys.readouterr()
            lines = [line for line in err.splitlines() if line.strip() and not line.startswith("WARNING")]
            ok = code in exit_codes and "internal error" not in err and "Traceback" not in err
            if code == 0 and argv[0] != "doctor":
                ok = ok and results(out) == base
            if code == 2 and argv[0] != "doctor":
                ok = ok and len(lines) == 1
            if library_read is not None:
                got = library_read()
                ok = ok and (got == "refused" or got == base_read or (isinstance(got, dict) and got.items() <= base_read.items()))
            if snapshot(watched) != before:
                ok = False
            if not ok:
                broken.append((path, what, code, (lines or ["<no error line>"])[-1][:160]))
    finally:
        target.write_text(original)
    return broken, len(cases)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    ckpt, ds, text = helpers.tiny_setup(root)
    out = root / "exp"
    argv = ["extract", str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text), "--out", str(out),
            "--episodes-per-shard", "3"]  # fmt: skip
    assert main(argv) == 0
    return ckpt, ds, out


@pytest.mark.slow
@pytest.mark.parametrize("command", ["temporal", "doctor"])
def test_manifest_fuzz(setup, capsys, command):
    _, _, export = setup
    argv = ["temporal", str(export), "--json", "-"] if command == "temporal" else ["doctor", "--export", str(export), "--json", "-"]
    broken, n = fuzz(capsys, export / "manifest.json", argv, export)
    assert n > 400 and broken == [], "\n".join(map(str, broken[:40]))


def _dataset_reader(root: Path):
    from copper_probe.data.lerobot import open_dataset

    def read():
        try:
            ds = open_dataset(root)
            episode = ds.episodes[0].episode_index
            table = ds.table(episode)
            frames = ds.frames(episode, [0, 3])
        except UserInputError:
            return "refused"
        # Cameras a damaged features entry drops are absent, not wrong: compare what is read.
        out = {f"table:{k}": (v.shape, float(np.asarray(v, dtype=np.float64).sum())) for k, v in table.items()}
        out.update({f"frames:{k}": (v.shape, int(v.sum())) for k, v in frames.items()})
        return out

    return read


@pytest.mark.slow
def test_info_json_fuzz(setup, capsys):
    _, ds, _ = setup
    broken, n = fuzz(capsys, ds / "meta" / "info.json", ["dataset", str(ds), "--json", "-"], ds, _dataset_reader(ds))
    assert n > 400 and broken == [], "\n".join(map(str, broken[:40]))


@pytest.mark.slow
def test_config_json_fuzz(setup, capsys):
    ckpt, _, _ = setup
    broken, n = fuzz(capsys, ckpt / "config.json", ["inspect", str(ckpt), "--json", "-"], ckpt)
    assert n > 400 and broken == [], "\n".join(map(str, broken[:40]))


def test_the_fuzzer_sees_a_broken_rule(setup, capsys, monkeypatch):
    """The harness itself: a reader that crashes on one mutation is reported, not passed."""
    _, _, export = setup
    from copper_probe.io import export as export_io

    real = export_io.read_manifest

    def fragile(root):
        manifest = real(root)
        if manifest.get("variant") == "x":
            raise KeyError("variant")  # a bug, on one input only
        return manifest

    monkeypatch.setattr(export_io, "read_manifest", fragile)
    monkeypatch.setattr(sys.modules[__name__], "WRONG", ("x",))
    monkeypatch.setattr(sys.modules[__name__], "DEPTH", 1)
    broken, _ = fuzz(capsys, export / "manifest.json", ["temporal", str(export), "--json", "-"], export)
    assert [(b[0], b[1], b[2]) for b in broken] == [(("variant",), "'x'", 1)]
