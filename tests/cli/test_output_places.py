"""Output places that cannot take the output: one line, exit 2, and nothing left behind.

``/sys`` refuses new files even to root, so the unwritable place is real; a full disk is
made by writers that fail part-way with the errors a full disk gives.
"""

from __future__ import annotations

import errno
import sys
from pathlib import Path

import pytest

from copper_probe.cli import main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "extractors"))
from extract_helpers import tiny_setup  # noqa: E402

UNWRITABLE = Path("/sys/copper-probe-test")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return tiny_setup(tmp_path_factory.mktemp("places"))


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if not line.startswith("WARNING")]
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["simulate", str(UNWRITABLE / "ds"), "--tasks", "touch_green", "--episodes-per-task", "1"], "output folder"),
        (["init", str(UNWRITABLE / "ckpt"), "--preset", "tiny-robotwin"], "init: output folder"),
        (["convert", "{ckpt}", str(UNWRITABLE / "policy.pt")], "convert: destination"),
        (["convert", "{ckpt}", str(UNWRITABLE / "folder")], "convert: destination"),
        (["extract", "{ckpt}", "--dataset", "{ds}", "--text-embeddings", "{text}", "--out", str(UNWRITABLE / "exp")],
         "--out"),
        (["extract", "{ckpt}", "--dataset", "{ds}", "--text-embeddings", "{text}", "--out", "{tmp}/exp",
          "--feature-file", str(UNWRITABLE / "f.npz")], "--feature-file"),
    ],
)
def test_an_unwritable_place_is_refused_before_any_work(setup, tmp_path, capsys, argv, flag):
    ckpt, ds, text = setup
    argv = [a.format(ckpt=ckpt, ds=ds, text=text, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    _one_line_error(capsys, flag, "cannot be written (Permission denied); choose a writable location")
    assert not (tmp_path / "exp").exists()  # extract stopped before planning, not after extracting


def _full_disk_after(nbytes: int):
    """A writer that puts ``nbytes`` in the file, then fails as a full disk does."""

    def write(path) -> None:
        with open(path, "wb") as fh:
            fh.write(b"\0" * nbytes)
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    return write


def test_init_on_a_full_disk_leaves_no_folder(tmp_path, capsys, monkeypatch):
    import safetensors.torch

    monkeypatch.setattr(safetensors.torch, "save_file", lambda tensors, path, metadata=None: _full_disk_after(100)(path))
    out = tmp_path / "new" / "ckpt"
    assert main(["init", str(out), "--preset", "tiny-robotwin"]) == 2
    _one_line_error(capsys, f"cannot write {out / 'model.safetensors'}: No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_convert_on_a_full_disk_that_torch_reports_in_its_own_words(setup, tmp_path, capsys, monkeypatch):
    """torch's zip writer says 'unexpected pos'; the folder's free space tells what happened."""
    import torch

    from copper_probe import _atomic

    ckpt, _, _ = setup

    def failing_save(obj, path, *args, **kwargs):
        Path(path).write_bytes(b"PK\3\4")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 62400 vs 62288")

    monkeypatch.setattr(torch, "save", failing_save)
    monkeypatch.setattr(_atomic, "_free_bytes", lambda folder: 0)
    dst = tmp_path / "policy.pt"
    assert main(["convert", str(ckpt), str(dst)]) == 2
    _one_line_error(capsys, f"cannot write {dst}: No space left on device (0 bytes free)")
    assert list(tmp_path.iterdir()) == []


def test_an_unrecognised_runtime_error_stays_an_internal_error(setup, tmp_path, capsys, monkeypatch):
    import torch

    ckpt, _, _ = setup
    monkeypatch.setattr(torch, "save", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("some bug")))
    assert main(["convert", str(ckpt), str(tmp_path / "policy.pt")]) == 1
    _one_line_error(capsys, "internal error in 'convert': RuntimeError: some bug")
    assert list(tmp_path.iterdir()) == []


def test_a_feature_file_on_a_full_disk_leaves_neither_file_nor_folder(setup, tmp_path, capsys, monkeypatch):
    from copper_probe.io import features

    ckpt, ds, text = setup
    monkeypatch.setattr(features, "_write_npz", lambda path, arrays: _full_disk_after(64)(path))
    target = tmp_path / "features" / "f.npz"
    argv = ["extract", str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text), "--out", str(tmp_path / "exp"),
            "--feature-file", str(target)]  # fmt: skip
    assert main(argv) == 2
    _one_line_error(capsys, f"cannot write {target}: No space left on device")
    assert not target.parent.exists()
    assert (tmp_path / "exp" / "manifest.json").is_file()  # the export itself is complete and reusable


def test_simulate_on_a_full_disk_leaves_no_dataset_and_no_staging(tmp_path, capsys, monkeypatch):
    from copper_probe.data.sim import generate

    def full(root, *args, **kwargs):
        Path(root).mkdir(parents=True)
        _full_disk_after(1000)(Path(root) / "data.parquet")

    monkeypatch.setattr(generate, "write_dataset", full)
    out = tmp_path / "ds"
    argv = ["simulate", str(out), "--tasks", "touch_green", "--episodes-per-task", "1", "--frames", "8", "--image"]
    assert main(argv) == 2
    _one_line_error(capsys, f"cannot write {out}: No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_a_place_error_outside_a_writer_is_one_line(tmp_path, capsys, monkeypatch):
    """An OSError of the place raised anywhere (here: reading a dataset) is the user's to fix: one line, exit 2."""
    from copper_probe.cli import dataset as dataset_cli

    info = tmp_path / "ds" / "meta" / "info.json"

    def denied(root):
        raise PermissionError(errno.EACCES, "Permission denied", str(info))

    monkeypatch.setattr(dataset_cli, "describe", denied)
    assert main(["dataset", str(tmp_path / "ds")]) == 2
    _one_line_error(capsys, f"{info}: Permission denied; free space, or choose a place this user can write and read")
