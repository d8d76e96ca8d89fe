import json

from copper_probe.cli import main


def test_demo_writes_every_diagnostic_and_a_report_with_the_planted_answers(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--synthetic", "--out", str(out), "--episodes-per-task", "3", "--frames", "26"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert f"report: {out / 'report.md'}" in printed
    report = (out / "report.md").read_text()
    for section in ("Temporal stability", "geometry", "Paired", "action probe", "Nuisance probe", "Provenance"):
        assert section in report
    shaped = json.loads((out / "shaped" / "geometry.json").read_text())["results"]["z"]
    unshaped = json.loads((out / "unshaped" / "geometry.json").read_text())["results"]["z"]
    # Planted: shaped perturbations are orthogonal to time, unshaped ones lie inside it.
    assert shaped["energy"]["mean"] < 0.1 < 0.9 < unshaped["energy"]["mean"]
    assert shaped["overlap"]["mean"] < unshaped["overlap"]["mean"]
    for variant in ("shaped", "unshaped"):
        for name in ("temporal", "geometry", "paired", "probe_action", "probe_perturbation"):
            doc = json.loads((out / variant / f"{name}.json").read_text())
            assert doc["variant"] == variant and doc["synthetic"]["episodes_per_task"] == 3
