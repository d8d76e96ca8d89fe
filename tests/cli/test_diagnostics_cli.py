import json

import numpy as np
import pytest

from copper_probe.cli import main
from copper_probe.io import save_feature_file, write_export
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table

SPEC = SyntheticSpec(tasks=2, episodes_per_task=4, frames=24, frames_per_episode=4, dim=24, temporal_rank=4, horizon=2)


@pytest.fixture(scope="module")
def features(tmp_path_factory):
    d = tmp_path_factory.mktemp("feat")
    return save_feature_file(synthetic_table(SPEC), d / "shaped.npz")


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_temporal_json_keys_csv_and_table(features, tmp_path, capsys):
    js, csv = tmp_path / "t.json", tmp_path / "t.csv"
    rc, out, err = _run(capsys, "temporal", features, "--horizons", "1,2,4", "--json", js, "--csv", csv)
    assert rc == 0, err
    assert "Temporal stability" in out and "[z]" in out and "[v]" in out
    doc = json.loads(js.read_text())
    assert doc["command"] == "temporal" and doc["variant"] == "shaped"
    assert doc["toolkit"]["name"] == "copper-probe" and len(doc["input"]["sha256"]) == 64
    assert doc["episodes"] == list(range(8))
    row = doc["results"]["z"][0]
    assert set(row) == {"horizon", "episodes", "cosine_mean", "cosine_sd", "cosine_ci95",
                        "displacement_mean", "displacement_sd", "displacement_ci95"}
    assert [r["horizon"] for r in doc["results"]["v"]] == [1, 2, 4]
    lines = csv.read_text().splitlines()
    assert lines[0] == "variant,horizon,episodes,cosine_mean,cosine_ci95"
    assert lines[1].startswith("shaped,1,8,")


def test_two_runs_give_byte_identical_json(features, tmp_path, capsys):
    for cmd in (["temporal"], ["geometry", "--ranks", "1,4"], ["paired"], ["probe", "--splits", "2", "--rep", "z"]):
        a, b = tmp_path / "a.json", tmp_path / "b.json"
        assert _run(capsys, *cmd[:1], features, *cmd[1:], "--json", a)[0] == 0
        assert _run(capsys, *cmd[:1], features, *cmd[1:], "--json", b)[0] == 0
        assert a.read_bytes() == b.read_bytes(), cmd


def test_geometry_json_layout_and_bases(features, tmp_path, capsys):
    js, bases = tmp_path / "g.json", tmp_path / "bases.npz"
    rc, out, err = _run(capsys, "geometry", features, "--rank", "4", "--splits", "3", "--variant", "mine",
                        "--json", js, "--export-bases", bases)
    assert rc == 0, err
    doc = json.loads(js.read_text())
    res = doc["results"]["z"]
    assert doc["variant"] == "mine" and res["rank"] == 4
    for key in ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy"):
        assert set(res[key]) == {"mean", "sd", "n"}
    assert res["overlap"]["n"] == 3 and res["random_overlap"]["n"] == 3 * 16
    assert set(res["per_perturbation"]) == {"camera_shift", "illumination", "color_cast", "sensor_noise", "blur"}
    assert [s["rank"] for s in res["sweep"]] == [1, 2, 4, 8, 16] and res["dropped_ranks"] == [32, 64]
    # The shaped variant's perturbations are orthogonal to its temporal channels.
    assert res["overlap"]["mean"] < 0.1 and res["random_overlap"]["mean"] == pytest.approx(4 / 24, abs=0.05)
    with np.load(bases) as npz:
        assert sorted(npz.files) == ["mean", "nuisance_basis", "random_basis", "temporal_basis"]
        assert npz["mean"].shape == (24,) and npz["nuisance_basis"].shape == (24, 16)
    assert doc["bases"]["rank"] == 16


def test_geometry_flat_space(features, capsys):
    rc, out, err = _run(capsys, "geometry", features, "--space", "flat", "--rank", "2", "--ranks", "1,2", "--json", "-")
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["results"]["z"]["dim"] == 4 * 24 and doc["readings"]["space"] == "flat"


def test_paired_and_probe_outputs(features, tmp_path, capsys):
    js = tmp_path / "p.json"
    assert _run(capsys, "paired", features, "--json", js)[0] == 0
    doc = json.loads(js.read_text())
    assert set(doc["results"]) == {"z", "v"}
    assert set(doc["results"]["z"]["normalized_l2"]) == {"mean", "sd", "n"}
    assert doc["results"]["z"]["cosine"]["n"] == 8 * 4 * 5
    rc, out, err = _run(capsys, "probe", features, "--splits", "2", "--json", js)
    assert rc == 0, err
    doc = json.loads(js.read_text())
    assert set(doc["results"]) == {"z", "v", "z+v"}
    assert set(doc["results"]["z+v"]) >= {"r2", "r2_variance_weighted"}
    assert doc["results"]["z"]["r2"]["n"] == 2
    rc, out, err = _run(capsys, "probe", features, "--target", "perturbation", "--rep", "z", "--splits", "2", "--json", js)
    assert rc == 0, err
    doc = json.loads(js.read_text())
    assert doc["results"]["z"]["balanced_accuracy"]["mean"] > 0.9
    assert doc["settings"]["solver"] == "path" and "preconditioned L-BFGS" in doc["readings"]["logistic"]
    assert all(s["fits_short_of_tol"] == 0 for s in doc["results"]["z"]["splits"])
    rc, out, err = _run(capsys, "probe", features, "--target", "perturbation", "--rep", "z", "--splits", "2",
                        "--solver", "full", "--json", js)  # fmt: skip
    assert rc == 0, err
    full = json.loads(js.read_text())
    assert full["settings"]["solver"] == "full" and "plain L-BFGS" in full["readings"]["logistic"]
    assert abs(full["results"]["z"]["balanced_accuracy"]["mean"] - doc["results"]["z"]["balanced_accuracy"]["mean"]) < 0.05
    rc, out, err = _run(capsys, "probe", features, "--target", "perturbation", "--solver", "newton")
    assert rc == 2 and "invalid choice: 'newton'" in err and err.count("\n") == 1
    rc, out, err = _run(capsys, "probe", features, "--target", "perturbation", "--rep", "z", "--splits", "2",
                        "--tol", "1e-7", "--max-iter", "400", "--json", js)  # fmt: skip
    assert rc == 0, err
    tight = json.loads(js.read_text())
    assert tight["settings"]["tol"] == 1e-7 and tight["settings"]["max_iter"] == 400
    assert "gradient tolerance of 1e-07 (at most 400 iterations)" in tight["readings"]["logistic"]
    assert abs(tight["results"]["z"]["balanced_accuracy"]["mean"] - doc["results"]["z"]["balanced_accuracy"]["mean"]) < 0.05
    rc, out, err = _run(capsys, "probe", features, "--target", "perturbation", "--tol", "0")
    assert rc == 2 and err.startswith("copper-probe: error: --tol: expected a finite number > 0") and err.count("\n") == 1
    rc, out, err = _run(capsys, "probe", features, "--target", "perturbation", "--max-iter", "0")
    assert rc == 2 and err.startswith("copper-probe: error: --max-iter: expected an integer >= 1") and err.count("\n") == 1


def test_export_directory_gives_the_same_numbers(features, tmp_path, capsys):
    from copper_probe.io import load_feature_file

    root = write_export(tmp_path / "exp", [load_feature_file(features)])
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert _run(capsys, "geometry", features, "--ranks", "2", "--rank", "2", "--json", a)[0] == 0
    assert _run(capsys, "geometry", root, "--ranks", "2", "--rank", "2", "--json", b)[0] == 0
    assert json.loads(a.read_text())["results"] == json.loads(b.read_text())["results"]


def _bad(tmp_path, **arrays):
    p = tmp_path / "bad.npz"
    np.savez(p, **arrays)
    return p


Z = np.random.default_rng(0).normal(size=(6, 2, 3)).astype(np.float32)
EP = np.array([0, 0, 0, 1, 1, 1])
FR = np.array([0, 1, 2, 0, 1, 2])


@pytest.mark.parametrize("argv,arrays,message", [
    (["temporal", "{missing}"], None, "does not exist"),
    (["temporal", "{f}"], {"z": Z, "episode": EP}, "missing key\\(s\\) frame"),
    (["temporal", "{f}"], {"zz": Z, "episode": EP, "frame": FR}, "unknown keys zz"),
    (["temporal", "{f}"], {"z": Z, "episode": EP[:5], "frame": FR}, "mismatched lengths \\(episode 5, frame 6, z 6 rows\\)"),
    (["temporal", "{f}"], {"z": np.where(np.arange(6)[:, None, None] == 3, np.inf, Z), "episode": EP, "frame": FR}, "NaN or inf"),
    (["temporal", "{f}"], {"z": np.where(np.arange(6)[:, None, None] == 4, 0, Z), "episode": EP, "frame": FR}, "episode 1 frame 1 has a zero representation"),
    (["temporal", "{f}"], {"z": Z, "episode": EP, "frame": np.array([0, 1, 1, 0, 1, 2])}, "duplicate row for episode 0 frame 1"),
    (["temporal", "{f}", "--horizons", "8,16"], {"z": Z, "episode": EP, "frame": FR}, "every episode is too short"),
    (["temporal", "{f}", "--horizons", "a,b"], {"z": Z, "episode": EP, "frame": FR}, "expected comma-separated integers"),
    (["temporal", "{f}"], {"z": Z, "episode": EP, "frame": FR, "task": np.array([0, 0, 0, -1, -1, -1])}, "negative ids"),
    (["paired", "{f}"], {"z": Z, "episode": EP, "frame": FR}, "has no perturbed rows"),
    (["geometry", "{f}"], {"z": Z, "episode": EP, "frame": FR}, "has no perturbed rows"),
    (["probe", "{f}", "--target", "perturbation"], {"z": Z, "episode": EP, "frame": FR}, "has no perturbed rows"),
    (["paired", "{f}"], {"z": Z, "episode": EP, "frame": FR, "perturbed.z": Z[:1], "perturbed.row": np.array([7]),
                          "perturbed.kind": np.array([0]), "perturbed.names": np.array(["blur"])}, "points at no clean row"),
    (["paired", "{f}"], {"z": Z, "episode": EP, "frame": FR, "perturbed.z": Z[:1], "perturbed.row": np.array([1]),
                          "perturbed.kind": np.array([2]), "perturbed.names": np.array(["blur"])}, "unknown kind"),
    (["geometry", "{f}", "--rank", "3", "--splits", "1"], {"z": Z, "episode": EP, "frame": FR, "perturbed.z": Z + 1,
                          "perturbed.row": np.arange(6), "perturbed.kind": np.zeros(6, int), "perturbed.names": np.array(["blur"])},
     "cannot be split into >= 2 training"),
    (["probe", "{f}"], {"z": Z, "episode": EP, "frame": FR}, "has no 'action'"),
    (["temporal", "{f}", "--rep", "v"], {"z": Z, "episode": EP, "frame": FR}, "representation 'v' is not in"),
    (["geometry", "{f}", "--space", "tokens"], {"z": Z, "episode": EP, "frame": FR}, "invalid choice"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, argv, arrays, message):
    f = _bad(tmp_path, **arrays) if arrays else None
    out_json = tmp_path / "out.json"
    argv = [a.format(f=f, missing=tmp_path / "missing.npz") for a in argv] + ["--json", str(out_json)]
    rc, out, err = _run(capsys, *argv)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("copper-probe: error: "), err
    assert __import__("re").search(message, lines[0]), lines[0]
    assert "Traceback" not in err
    assert not out_json.exists()


def test_rank_larger_than_data_allows(features, tmp_path, capsys):
    rc, out, err = _run(capsys, "geometry", features, "--rank", "25", "--json", tmp_path / "x.json")
    assert rc == 2 and "--rank 25 is larger than the data allows (24" in err
    rc, out, err = _run(capsys, "geometry", features, "--ranks", "4,32", "--rank", "4")
    assert rc == 2 and "--ranks 32 larger than the data allows" in err


def test_truncated_and_pickled_inputs(features, tmp_path, capsys):
    cut = tmp_path / "cut.npz"
    cut.write_bytes(features.read_bytes()[:500])
    rc, out, err = _run(capsys, "temporal", cut)
    assert rc == 2 and "truncated or corrupt" in err
    import pickle
    pk = tmp_path / "p.npz"
    pk.write_bytes(pickle.dumps({"z": [1, 2]}))
    rc, out, err = _run(capsys, "temporal", pk)
    assert rc == 2 and "is a pickle" in err


def test_unwritable_json_is_a_user_error(features, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, out, err = _run(capsys, "paired", features, "--json", blocker / "sub" / "out.json")
    assert rc == 2 and "copper-probe: error:" in err


def test_no_command_prints_help_and_exits_2(capsys):
    rc, out, err = _run(capsys)
    assert rc == 2 and "usage: copper-probe" in err
