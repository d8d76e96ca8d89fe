"""The demo on the shipped variants (workflows/demo.py): its input checks, the shipped assets, and end to end."""

from __future__ import annotations

import pytest

from copper_probe.errors import UserInputError
from copper_probe.workflows.demo import DemoConfig, shipped_variants


def test_demo_config_and_variant_errors(tmp_path):
    with pytest.raises(UserInputError, match="--seed 7 is the training dataset's scene seed"):
        DemoConfig(seed=7)
    with pytest.raises(UserInputError, match="--episodes-per-task must be >= 5"):
        DemoConfig(episodes_per_task=3)
    with pytest.raises(UserInputError, match="--frames must be >= 34"):
        DemoConfig(frames=20)
    with pytest.raises(UserInputError, match="no trained variants in .*tools/train_variants.sh"):
        shipped_variants(tmp_path)
    from copper_probe.workflows.demo import _check_out

    (tmp_path / "f").write_text("x")
    with pytest.raises(UserInputError, match="is a file; give a folder"):
        _check_out(tmp_path / "f")


def test_the_demo_simulates_the_world_the_variants_were_trained_in(tmp_path):
    import json

    from copper_probe.workflows.demo import training_world

    shipped = training_world(shipped_variants()["full"])
    # The shipped variants' world: the 8 cm slab, the push mark and 5 cm finger pads (BUILD.md).
    assert shipped == {"blue_size": 0.08, "arm_start": "over", "push_mark": True, "finger_width": 0.05}
    world = {"arm_start": "behind", "push_mark": True, "finger_width": 0.05, "blue_size": 0.08}
    (tmp_path / "training.json").write_text(json.dumps({"dataset": {"recipe": {"simulate": {"seed": 7, **world}}}}))
    assert training_world(tmp_path) == world
    (tmp_path / "training.json").write_text(json.dumps({"dataset": {"recipe": None}}))  # not simulated: the default
    assert training_world(tmp_path) == {"blue_size": 0.04, "arm_start": "over", "push_mark": False, "finger_width": 0.024}


def test_the_shipped_variants_are_complete():
    import json

    from copper_probe.models.config import PolicyConfig
    from copper_probe.models.shipped import variants_root

    found = shipped_variants()
    assert list(found) == ["full", "no_future", "no_vision", "no_future_no_vision", "no_world"]
    recipes = set()
    for name in (*found, "state_only"):
        path = variants_root() / name
        rec = json.loads((path / "training.json").read_text())
        assert rec["complete"] and rec["train_config"]["variant"] == name
        raw = json.loads((path / "config.json").read_text())["config"]
        assert raw["variant"] == name and not raw["untrained"] and raw.get("dataset_path") is None
        cfg = PolicyConfig.from_dict(raw)
        # A space where rank 8 means something: d >= 64 and K >= 16 (random overlap at rank 8 <= 1/8).
        assert cfg.compact_dim >= 64 and (cfg.num_queries >= 16 or not cfg.use_world)
        assert (path / "model.safetensors").stat().st_size < 8 * 2**20
        # The training dataset is named by its recipe and fingerprint, never by a path.
        assert rec["dataset"]["recipe"]["command"].startswith("copper-probe simulate ")
        assert len(rec["dataset"]["fingerprint"]) == 64 and "path" not in rec["dataset"]
        assert set(rec["dataset"]["heldout_sha256"]) == {str(e) for e in rec["heldout_episodes"]}
        recipes.add(json.dumps(rec["dataset"]["recipe"], sort_keys=True))
        same = {k: v for k, v in rec["train_config"].items() if k not in ("variant", "steps")}
        recipes.add(json.dumps(same, sort_keys=True))
    assert len(recipes) == 2  # one dataset recipe and one training recipe for every variant
    evaluation = json.loads((variants_root() / "evaluation.json").read_text())
    assert set(evaluation["variants"]) == {*found, "state_only"}
    assert evaluation["conditions"][0] == "clean" and len(evaluation["conditions"]) == 8
    assert {"none", "nuisance", "temporal", "random"} <= set(evaluation["surgery"])


@pytest.mark.slow
def test_demo_on_the_shipped_variants_end_to_end(tmp_path, capsys):
    """The README's first command, at its smallest: every output is written and the verdicts are readable."""
    import json

    from copper_probe.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--episodes-per-task", "5", "--frames", "40"]) == 0
    printed = capsys.readouterr().out
    for line in ("findings:", "report:", "html:", "recording:", "dataset:"):
        assert line in printed
    summary = json.loads((out / "demo.json").read_text())
    assert summary["status"] == "complete" and summary["episodes"] == 20
    assert set(summary["exports"]) == {"full", "no_future", "no_vision", "no_future_no_vision", "no_world"}
    verdicts = [c["verdict"] for c in summary["orderings"]]
    assert len(verdicts) == 5 and all(v.split(" ")[0] in ("reproduces", "opposite", "not") for v in verdicts)
    # Every claim had an interval to judge (no 'n/a' row): the comparison covers z of full and no_future.
    assert all(c["stats"] is not None and c["stats"]["n"] >= 5 for c in summary["orderings"])
    findings = (out / "FINDINGS.md").read_text()
    assert "Do the trained policies act?" in findings and "chunk MSE (held-out)" in findings
    assert "The paper's headline in closed loop" in findings and (out / "closed_loop.png").is_file()
    report = (out / "report" / "REPORT.md").read_text()
    for section in ("Temporal stability", "Perturbation–temporal geometry", "Action probes", "Nuisance probe",
                    "Representation similarity", "Attention focus", "Patch masking", "Per task",
                    "Closed loop: success per condition"):
        assert section in report
    # The recording holds both variants' overlays, the masks and the focus series.
    from rerun.chunk import RrdReader

    paths = {str(ch.entity_path) for ch in RrdReader(str(out / "attention.rrd")).store().stream().to_chunks()}
    assert any("full" in p and "attention_z" in p for p in paths)
    assert any("no_future" in p and "attention_z" in p for p in paths)
    assert any("/focus/" in p for p in paths) and any(p.endswith("/mask") for p in paths)
    # A second run into the same folder replaces the first; a foreign non-empty folder is refused.
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "busy")]) == 2
    assert "is not empty and holds no earlier demo" in capsys.readouterr().err
