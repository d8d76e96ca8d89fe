"""A manifest is untrusted: no read outside the export, no traceback, one line and exit 2."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.io.export import load_export, read_manifest, write_export
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table


@pytest.fixture(scope="module")
def export(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("trust")
    return write_export(root / "export", [synthetic_table(SyntheticSpec(episodes_per_task=3))])


def _edit(src: Path, dst: Path, change) -> Path:
    shutil.copytree(src, dst)
    manifest = json.loads((dst / "manifest.json").read_text())
    change(manifest)
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def _set_file(value):
    def change(m):
        m["shards"][0]["file"] = value
    return change


CASES = [
    ("../../../../etc/passwd", _set_file("../../../../etc/passwd"), "lies outside the export's shards/ folder"),
    ("absolute", _set_file("/etc/passwd"), "lies outside the export's shards/ folder"),
    ("other export", _set_file("../other/shards/shard-00000.safetensors"), "lies outside the export's shards/ folder"),
    ("manifest itself", _set_file("manifest.json"), "lies outside the export's shards/ folder"),
    ("no file", lambda m: m["shards"][0].pop("file"), "needs 'file'"),
    ("no sha256", lambda m: m["shards"][0].pop("sha256"), "needs 'sha256'"),
    ("bad sha256", lambda m: m["shards"][0].update(sha256="abc"), "needs 'sha256'"),
    ("shards a dict", lambda m: m.update(shards={"a": 1}), "'shards' must be a non-empty list"),
    ("shards empty", lambda m: m.update(shards=[]), "'shards' must be a non-empty list"),
    ("entry a string", lambda m: m.update(shards=["shard-00000.safetensors"]), "shard entry 0 must be an object"),
    ("file null", _set_file(None), "needs 'file'"),
    ("variant a list", lambda m: m.update(variant=[1]), "'variant' must be a string or null"),
    ("names a string", lambda m: m.update(perturbation_names="blur"), "'perturbation_names' must be a list"),
    ("provenance a list", lambda m: m.update(provenance=[]), "'provenance' must be an object"),
]


@pytest.mark.parametrize(("name", "change", "message"), CASES, ids=[c[0] for c in CASES])
def test_bad_manifests_are_refused_by_name(export, tmp_path, name, change, message, capsys):
    bad = _edit(export, tmp_path / "bad", change)
    with pytest.raises(UserInputError, match=message):
        load_export(bad)
    assert main(["temporal", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message.split("'")[0] in err


def test_a_symlink_out_of_the_export_is_refused(export, tmp_path):
    bad = _edit(export, tmp_path / "bad", lambda m: None)
    outside = tmp_path / "outside.safetensors"
    shutil.copy(bad / "shards" / "shard-00000.safetensors", outside)
    (bad / "shards" / "shard-00000.safetensors").unlink()
    os.symlink(outside, bad / "shards" / "shard-00000.safetensors")
    with pytest.raises(UserInputError, match="lies outside the export's shards/ folder"):
        read_manifest(bad)


def test_odd_manifest_files(export, tmp_path, capsys):
    nested = tmp_path / "nested"
    shutil.copytree(export, nested)
    (nested / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(UserInputError, match="nests JSON too deeply|expected a JSON object"):
        read_manifest(nested)
    folder = tmp_path / "folder"
    shutil.copytree(export, folder)
    (folder / "manifest.json").unlink()
    (folder / "manifest.json").mkdir()
    with pytest.raises(UserInputError, match="is not a file"):
        read_manifest(folder)
    loop = tmp_path / "loop"
    shutil.copytree(export, loop)
    (loop / "manifest.json").unlink()
    os.symlink(loop / "manifest.json", loop / "manifest.json")
    with pytest.raises(UserInputError, match="is a symlink that resolves to nothing"):
        read_manifest(loop)
    for bad in (nested, folder, loop):
        assert main(["temporal", str(bad)]) == 2
        assert capsys.readouterr().err.count("\n") == 1


def test_the_good_export_still_loads(export):
    assert load_export(export).num_rows > 0


def test_a_manifest_symlink_loop_is_named_as_such(export, tmp_path):
    dst = Path(shutil.copytree(export, tmp_path / "looped"))
    (dst / "manifest.json").unlink()
    (dst / "other.json").symlink_to(dst / "manifest.json")
    (dst / "manifest.json").symlink_to(dst / "other.json")
    with pytest.raises(UserInputError, match=r"manifest\.json is a symlink that resolves to nothing \(a loop or a "
                                             r"missing target\)"):  # fmt: skip
        read_manifest(dst)
