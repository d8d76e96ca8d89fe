import json

import pytest
from reportmakers import (
    listing,
    one_torch_thread,  # noqa: F401  (autouse)
    variant_export,
    variant_file,
)
from tablemakers import rotating_table

from copper_probe.cli import main
from copper_probe.io import save_feature_file

FAST = ["--splits", "3", "--random-draws", "2", "--no-probes"]


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli-inputs")
    return [variant_file(d, "shaped"), variant_file(d, "unshaped")]


def test_report_cli_writes_the_folder_the_csv_and_json(inputs, tmp_path, capsys):
    out = tmp_path / "rep"
    rc, printed, err = _run(capsys, "report", *inputs, "--out", out, "--baseline", "unshaped", "--horizons", "1,4,16", *FAST)
    assert rc == 0, err
    assert f"report: {out / 'REPORT.md'}" in printed and f"html: {out / 'REPORT.html'}" in printed
    assert sorted(p.name for p in out.iterdir()) == [
        "REPORT.html", "REPORT.md", "comparison.json", "plots", "shaped", "temporal_metrics.csv", "unshaped"]
    comp = json.loads((out / "comparison.json").read_text())
    assert comp["baseline"] == "unshaped" and list(comp["differences"]) == ["shaped"]
    assert comp["settings"]["horizons"] == [1, 4, 16] and comp["settings"]["probes"] is False
    # The figure script's layout: header, then one block of rows per variant in input order.
    lines = (out / "temporal_metrics.csv").read_text().splitlines()
    assert lines[0] == "variant,horizon,episodes,cosine_mean,cosine_ci95"
    assert [ln.split(",")[:3] for ln in lines[1:]] == [
        [v, h, "8"] for v in ("shaped", "unshaped") for h in ("1", "4", "16")]
    rows = json.loads((out / "unshaped" / "temporal.json").read_text())["results"]["z"]
    assert lines[4:] == [f"unshaped,{r['horizon']},8,{r['cosine_mean']!r},{r['cosine_ci95']!r}" for r in rows]
    assert "### At Δ = 16" in (out / "REPORT.md").read_text()


def test_two_runs_are_byte_identical(inputs, tmp_path, capsys):
    for name in ("a", "b"):
        argv = ["--rep", "z", "--splits", "2", "--random-draws", "1", "--no-probes"]
        assert _run(capsys, "report", *inputs, "--out", tmp_path / name, *argv)[0] == 0
    files = listing(tmp_path / "a")
    assert files == listing(tmp_path / "b") and "plots/temporal_cosine.png" in files
    for f in files:
        if (tmp_path / "a" / f).is_file():
            assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_overwrite_replaces_a_report_and_is_required(tmp_path, capsys):
    f = save_feature_file(rotating_table([0.1, 0.2, 0.3], frames=20), tmp_path / "rot.npz")
    out = tmp_path / "rep"
    assert _run(capsys, "report", f, "--out", out)[0] == 0
    assert "perturbation" not in json.loads((out / "comparison.json").read_text())["documents"]["rot"]
    rc, _, err = _run(capsys, "report", f, "--out", out, "--horizons", "1,2")
    assert rc == 2 and "already holds a report; pass --overwrite" in err
    assert _run(capsys, "report", f, "--out", out, "--horizons", "1,2", "--overwrite")[0] == 0
    assert json.loads((out / "comparison.json").read_text())["settings"]["horizons"] == [1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep", "rot.npz"]
    notes = json.loads((out / "comparison.json").read_text())["notes"]
    assert "rot: no geometry (the input has none of z with perturbed views)" in notes
    # An explicit representation drops the diagnostics whose data the input lacks ...
    assert _run(capsys, "report", f, "--out", tmp_path / "z", "--rep", "z")[0] == 0
    assert list(json.loads((tmp_path / "z" / "comparison.json").read_text())["documents"]["rot"]) == ["temporal"]
    # ... but one the input does not hold is an error.
    rc, _, err = _run(capsys, "report", f, "--out", tmp_path / "v", "--rep", "v")
    assert rc == 2 and "representation 'v' is not in" in err and not (tmp_path / "v").exists()


def _bad(capsys, tmp_path, argv, match):
    before = listing(tmp_path)
    rc, out, err = _run(capsys, "report", *argv)
    assert rc == 2 and out == ""
    assert err.startswith("copper-probe: error: ") and err.count("\n") == 1
    assert match in err, err
    assert listing(tmp_path) == before
    return err


def test_no_inputs(tmp_path, capsys):
    _bad(capsys, tmp_path, ["--out", tmp_path / "r"], "report needs at least one input")


def test_a_missing_export(inputs, tmp_path, capsys):
    _bad(capsys, tmp_path, [inputs[0], tmp_path / "nope", "--out", tmp_path / "r"], "nope does not exist")


def test_mixed_datasets(tmp_path, capsys):
    a = variant_export(tmp_path, "shaped", "libero")
    b = variant_export(tmp_path, "unshaped", "robotwin")
    _bad(capsys, tmp_path, [a, b, "--out", tmp_path / "r"], "different datasets (shaped: libero; unshaped: robotwin)")


def test_an_unknown_baseline(inputs, tmp_path, capsys):
    _bad(capsys, tmp_path, [*inputs, "--out", tmp_path / "r", "--baseline", "full"],
         "--baseline 'full' is not one of the inputs' variants (shaped, unshaped)")


def test_an_unwritable_out(inputs, tmp_path, capsys):
    (tmp_path / "file.txt").write_text("x")
    _bad(capsys, tmp_path, [*inputs, "--out", tmp_path / "file.txt" / "r"], "cannot write the report into")
    _bad(capsys, tmp_path, [*inputs, "--out", tmp_path / "file.txt"], "is a file, not a folder")


def test_an_out_folder_that_is_not_a_report(inputs, tmp_path, capsys):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "keep.txt").write_text("mine")
    _bad(capsys, tmp_path, [*inputs, "--out", tmp_path / "data", "--overwrite"], "exists and is not a report folder")


def test_bad_options(inputs, tmp_path, capsys):
    _bad(capsys, tmp_path, [*inputs, "--out", tmp_path / "r", "--horizons", "0,2"], "--horizons: expected positive integers")
    _bad(capsys, tmp_path, [*inputs, "--out", tmp_path / "r", "--rep", "z", "--rank", "0"], "--rank: expected an integer >= 1")
    _bad(capsys, tmp_path, [*inputs], "the following arguments are required: --out")
