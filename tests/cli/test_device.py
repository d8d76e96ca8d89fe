"""A device torch cannot use is one line and exit 2, before any work, in every command that takes --device."""

from __future__ import annotations

import pytest
import torch

from copper_probe._device import check_device
from copper_probe.cli import main
from copper_probe.errors import UserInputError


@pytest.mark.parametrize(("text", "message"), [
    ("bogus", "is not a torch device; pass cpu, cuda or cuda:N"),
    ("cuda:x", "is not a torch device"),
    ("meta", "device type 'meta' is not supported"),
])  # fmt: skip
def test_bad_device_names(text, message):
    with pytest.raises(UserInputError, match=message):
        check_device(text)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda():
    with pytest.raises(UserInputError, match="sees no CUDA device here; pass --device cpu"):
        check_device("cuda:7")
    assert check_device("cpu") == "cpu"


@pytest.mark.parametrize("command", [["extract", "ckpt", "--out", "OUT"], ["similarity", "a.npz", "b.npz"],
                                     ["mask-patches", "ckpt", "--dataset", "DS"]])  # fmt: skip
def test_commands_stop_before_any_work(tmp_path, capsys, command):
    args = [str(tmp_path / a) if a.isupper() or a.endswith((".npz", "ckpt")) else a for a in command]
    assert main([*args, "--device", "bogus"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--device 'bogus' is not a torch device" in err
    assert not (tmp_path / "OUT").exists()


def test_the_progress_line_says_when_the_machine_is_busy(monkeypatch):
    import os

    from copper_probe._device import busy_note

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(os, "getloadavg", lambda: (4.6, 3.0, 2.0))
    assert busy_note(2) == " [busy: load 4.6 on 2 cores, 2 torch threads; --threads 1 may be faster]"
    assert busy_note(1) == " [busy: load 4.6 on 2 cores, 1 torch thread]"
    monkeypatch.setattr(os, "getloadavg", lambda: (1.2, 1.0, 1.0))
    assert busy_note(2) == ""

    def no_load():
        raise OSError("no load average here")

    monkeypatch.setattr(os, "getloadavg", no_load)
    assert busy_note(2) == ""
