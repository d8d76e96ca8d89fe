"""A released policy.pt whose tensor records are cut short is refused, not read from the next record's bytes."""

from __future__ import annotations

import sys
import zipfile
from pathlib import Path

import pytest
import torch

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.io.torch_files import safe_torch_load, storage_records
from copper_probe.models.checkpoint import convert, load_policy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "extractors"))
import extract_helpers as helpers  # noqa: E402


def _rewrite(src: Path, dst: Path, change) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            zout.writestr(info, change(info.filename, zin.read(info.filename)))


def test_storage_records_read_every_storage_without_running_the_pickle(tmp_path):
    shared = torch.randn(4, 4).to(torch.bfloat16)
    payload = {"state_dict": {"mot.a": shared, "dit.a": shared, "b": torch.zeros(3, dtype=torch.int64),
                              "c": torch.ones(2, dtype=torch.float16), "d": torch.ones(5)[1:]},
               "step": 3, "model_config": {"x": [1, 2, (3, 4)]}}  # fmt: skip
    torch.save(payload, tmp_path / "p.pt")
    with zipfile.ZipFile(tmp_path / "p.pt") as zf:
        records = storage_records(zf.read("p/data.pkl"))
    # The aliased tensor is one storage; the sliced one keeps its whole 5-element storage.
    assert records == [("torch BFloat16Storage", "0", 16), ("torch LongStorage", "1", 3),
                       ("torch HalfStorage", "2", 2), ("torch FloatStorage", "3", 5)]  # fmt: skip


@pytest.mark.parametrize("cut", [4, 0])
def test_a_cut_record_is_refused_with_its_sizes(tmp_path, cut):
    torch.save({"state_dict": {"a": torch.arange(8.0), "b": torch.arange(100.0, 108.0)}}, tmp_path / "p.pt")
    _rewrite(tmp_path / "p.pt", tmp_path / "cut.pt", lambda name, data: data[:cut] if name == "p/data/0" else data)
    with pytest.raises(UserInputError, match=rf"tensor storage '0' holds {cut} bytes where its header declares 32 "
                                             r"\(8 x 4\); the file is truncated or damaged"):  # fmt: skip
        safe_torch_load(tmp_path / "cut.pt", "checkpoint", resave="x")
    assert safe_torch_load(tmp_path / "p.pt", "checkpoint", resave="x")["state_dict"]["b"][0] == 100.0


def test_a_released_checkpoint_with_a_truncated_weight_is_refused_by_every_command(tmp_path, capsys):
    ckpt, ds, text = helpers.tiny_setup(tmp_path)
    good = convert(ckpt, tmp_path / "policy.pt")
    assert load_policy(good).config.preset == "tiny-robotwin"
    with zipfile.ZipFile(good) as zf:
        key = next(n for n in zf.namelist() if "/data/" in n and zf.getinfo(n).file_size > 64)
    _rewrite(good, tmp_path / "cut.pt", lambda name, data: data[: len(data) // 2] if name == key else data)
    for argv in (["inspect", str(tmp_path / "cut.pt")],
                 ["extract", str(tmp_path / "cut.pt"), "--dataset", str(ds), "--text-embeddings", str(text),
                  "--out", str(tmp_path / "exp")]):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"tensor storage '{key.rsplit('/', 1)[1]}' holds" in err and "truncated or damaged" in err
        assert err.count("\n") == 1
    assert not (tmp_path / "exp").exists()
