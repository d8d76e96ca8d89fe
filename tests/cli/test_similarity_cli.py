"""``copper-probe similarity`` on two feature files and on exports of the same frames."""

from __future__ import annotations

import json

import pytest
import torch

from copper_probe.cli import main
from copper_probe.io import save_feature_file, write_export
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.io.table import RepresentationTable, validate_table

SPEC = SyntheticSpec(tasks=2, episodes_per_task=3, frames=12, frames_per_episode=3, dim=12, temporal_rank=3, horizon=2)


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(A, B, B with a frame missing): B is A's z rotated in the flat space, rows in another order."""
    d = tmp_path_factory.mktemp("sim")
    a = synthetic_table(SPEC)
    z = a.reps["z"].double()
    flat = z.reshape(z.shape[0], -1)
    q, _ = torch.linalg.qr(torch.randn(flat.shape[1], flat.shape[1], generator=torch.Generator().manual_seed(0),
                                       dtype=torch.float64))  # fmt: skip
    order = torch.randperm(a.num_rows, generator=torch.Generator().manual_seed(1))
    rotated = (flat @ q).reshape(z.shape).float()
    b = validate_table(RepresentationTable(
        reps={"z": rotated[order], "v": torch.randn(a.num_rows, 4, 16, generator=torch.Generator().manual_seed(2))},
        episode=a.episode[order], frame=a.frame[order], variant="rotated",
    ))  # fmt: skip
    fewer = validate_table(RepresentationTable(reps={"z": rotated[1:]}, episode=a.episode[1:], frame=a.frame[1:]))
    return (save_feature_file(a, d / "a.npz"), save_feature_file(b, d / "b.safetensors"),
            save_feature_file(fewer, d / "fewer.npz"), write_export(d / "export_a", [a]))  # fmt: skip


def test_rotated_copy_scores_one_and_zero_and_json_records_settings(pair, tmp_path, capsys):
    a, b, _, _ = pair
    js = tmp_path / "sim.json"
    rc, out, err = _run(capsys, "similarity", a, b, "--json", js, "--permutations", "4", "--seed", "7",
                        "--chunk-rows", "10")
    assert rc == 0, err
    assert "Representation similarity" in out and "debiased CKA" in out
    doc = json.loads(js.read_text())
    assert doc["command"] == "similarity"
    assert doc["inputs"]["a"]["path"] == str(a) and len(doc["inputs"]["b"]["sha256"]) == 64
    assert doc["variant"] == {"a": "shaped", "b": "rotated"}
    assert doc["frames"] == 72 and doc["episodes"] == list(range(6))
    assert doc["settings"]["seed"] == 7 and doc["settings"]["permutations"] == 4 and doc["settings"]["reps"] == ["z", "v"]
    z = doc["results"]["z"]
    assert z["cka"] == pytest.approx(1.0, abs=1e-6) and z["cka_debiased"] == pytest.approx(1.0, abs=1e-6)
    assert z["procrustes"] == pytest.approx(0.0, abs=1e-6)
    assert z["dims"] == [48, 48] and z["frames"] == 72 and z["chunk"]["rows"] == 10
    assert z["baseline"]["seed"] == 7 and z["baseline"]["cka"]["n"] == 4
    # v of b is independent noise: far from a rotated copy.
    assert doc["results"]["v"]["procrustes"] > 0.3 and doc["results"]["v"]["cka"] < 0.5


def test_two_runs_give_byte_identical_json_and_exports_work_too(pair, tmp_path, capsys):
    a, b, _, export = pair
    one, two = tmp_path / "1.json", tmp_path / "2.json"
    assert _run(capsys, "similarity", export, b, "--rep", "z", "--json", one)[0] == 0
    assert _run(capsys, "similarity", export, b, "--rep", "z", "--json", two)[0] == 0
    assert one.read_bytes() == two.read_bytes()
    doc = json.loads(one.read_text())
    assert doc["inputs"]["a"]["format"].startswith("copper-probe-export")
    assert doc["results"]["z"]["cka"] == pytest.approx(1.0, abs=1e-6)
    rc, out, err = _run(capsys, "similarity", a, b, "--rep", "z", "--space", "channel", "--json", "-")
    assert rc == 0, err
    chan = json.loads(out)["results"]["z"]
    # A rotation of the flat space mixes tokens, so token-wise the copy is no longer exact.
    assert chan["samples"] == 72 * 4 and chan["dims"] == [12, 12] and chan["cka"] < 0.99


def test_different_frames_and_bad_flags_are_one_line_exit_2(pair, tmp_path, capsys):
    a, _, fewer, _ = pair
    js = tmp_path / "never.json"
    rc, out, err = _run(capsys, "similarity", a, fewer, "--rep", "z", "--json", js)
    assert rc == 2 and not js.exists()
    assert err.count("\n") == 1
    assert err.startswith(f"copper-probe: error: {a} and {fewer} hold different frames: 1 of the 72 frames of {a} "
                          f"are not in {fewer} (first: dataset 0 episode 0 frame 0); similarity compares")  # fmt: skip
    rc, _, err = _run(capsys, "similarity", a, fewer, "--rep", "v")
    assert rc == 2 and f"representation 'v' is not in {fewer} (it holds: z); pass --rep" in err
    rc, _, err = _run(capsys, "similarity", a, tmp_path / "nope.npz")
    assert rc == 2 and "does not exist" in err and err.count("\n") == 1
    rc, _, err = _run(capsys, "similarity", a, fewer, "--chunk-rows", "0")
    assert rc == 2 and err == "copper-probe: error: --chunk-rows: expected an integer >= 1, got 0\n"
