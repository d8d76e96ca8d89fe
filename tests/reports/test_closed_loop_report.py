"""The closed-loop study rendered: paired drops and surgery checks with known answers, tables, plot."""

from __future__ import annotations

import pytest

from copper_probe.reports.closed_loop import (
    closed_loop_checks,
    closed_loop_markdown,
    closed_loop_plot,
)
from copper_probe.reports.findings import verdict
from copper_probe.training.evaluate import wilson_interval

TASKS = ("lift_cube", "touch_green")
SEEDS = (11, 12, 13)
CONDS = ("clean", "blur", "relit")


def _loop(outcome) -> dict:
    """A closed_loop result where outcome(cond, task, seed) -> bool."""
    conds = {}
    for c in CONDS:
        tasks = {t: {"runs": [{"seed": s, "success": bool(outcome(c, t, s)), "frames": 10, "chunks": 2} for s in SEEDS]}
                 for t in TASKS}  # fmt: skip
        for t in tasks.values():
            t["successes"] = sum(r["success"] for r in t["runs"])
            t["rollouts"] = len(t["runs"])
            t["rate"] = t["successes"] / t["rollouts"]
        wins = sum(t["successes"] for t in tasks.values())
        conds[c] = {"tasks": tasks, "successes": wins, "rollouts": 6, "rate": wins / 6,
                    "rate_ci95": wilson_interval(wins, 6)}  # fmt: skip
        if c != "clean":
            conds[c]["drop_from_clean"] = {"mean": 0.0, "ci95": None, "n": 6}
    return {**conds["clean"], "conditions": conds}


def _doc(full, no_future, surgery=None) -> dict:
    doc = {"conditions": list(CONDS), "variants": {"full": {"closed_loop": _loop(full), "steps": 1},
                                                   "no_future": {"closed_loop": _loop(no_future), "steps": 1}}}  # fmt: skip
    if surgery:
        doc["surgery"] = {"variant": "full", "rank": 8, "bases": {"fitted_on": "test"},
                          **{m: _loop(f) for m, f in surgery.items()}}  # fmt: skip
    return doc


def test_robust_full_against_fragile_no_future_reproduces():
    doc = _doc(lambda c, t, s: True, lambda c, t, s: c == "clean",
               {"none": lambda c, t, s: True, "nuisance": lambda c, t, s: True, "random": lambda c, t, s: c == "clean",
                "temporal": lambda c, t, s: False})  # fmt: skip
    checks = closed_loop_checks(doc)
    assert [c["difference"] for c in checks] == ["drop(no_future) − drop(full)",
                                                 "success(nuisance removed) − success(random removed)",
                                                 "success(nuisance removed) − success(temporal removed)"]
    robust, surgery, temporal = checks
    # The scene is the unit: n = scenes, each averaged over the two shifted conditions.
    assert robust["stats"]["mean"] == 1.0 and robust["stats"]["n"] == len(TASKS) * len(SEEDS)
    assert verdict(robust["stats"], robust["expect"]) == "reproduces"
    assert surgery["stats"]["mean"] == 1.0 and verdict(surgery["stats"], ">") == "reproduces"
    assert temporal["stats"]["mean"] == 1.0 and temporal["stats"]["n"] == len(TASKS) * len(SEEDS)
    assert temporal["stats"]["unit"] == "scenes (mean over 3 conditions)"


def test_one_scene_is_one_unit_whatever_the_conditions():
    # Scene 11 favours full under both shifts, the others are even: the mean over 6 scenes is 1/6.
    doc = _doc(lambda c, t, s: True, lambda c, t, s: c == "clean" or not (t == "lift_cube" and s == 11))
    stats = closed_loop_checks(doc)[0]["stats"]
    assert stats["n"] == 6 and stats["mean"] == pytest.approx(1 / 6)


def test_the_opposite_and_the_unresolved():
    opposite = closed_loop_checks(_doc(lambda c, t, s: c == "clean", lambda c, t, s: True))[0]
    assert opposite["stats"]["mean"] == -1.0 and verdict(opposite["stats"], ">") == "opposite"
    nothing = closed_loop_checks(_doc(lambda c, t, s: False, lambda c, t, s: False))[0]
    assert nothing["stats"]["mean"] == 0.0
    assert verdict(nothing["stats"], ">").startswith("not resolved")


def test_tables_and_plot(tmp_path):
    doc = _doc(lambda c, t, s: s != 13, lambda c, t, s: c == "clean",
               {"none": lambda c, t, s: True, "nuisance": lambda c, t, s: True, "random": lambda c, t, s: False})
    md = closed_loop_markdown(doc)
    assert "| `full` | 4/6 (0.67 [" in md and "| nuisance |" in md and "| random |" in md
    assert "drop +0.00" in md
    png = closed_loop_plot(doc, tmp_path / "cl.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = closed_loop_plot(doc, tmp_path / "cl2.png")
    assert png.read_bytes() == again.read_bytes()


def test_report_section_rejects_a_non_evaluation(tmp_path):
    from copper_probe.errors import UserInputError
    from copper_probe.reports.report import closed_loop_section

    bad = tmp_path / "x.json"
    bad.write_text("[]")
    with pytest.raises(UserInputError, match="expected a `copper-probe evaluate --json` document"):
        closed_loop_section(bad, tmp_path)


def _clean_only(outcome) -> dict:
    """A clean-only closed_loop result (as `evaluate --closed-loop-only` writes) where outcome(task, seed) -> bool."""
    loop = _loop(lambda c, t, s: outcome(t, s))
    loop.pop("conditions")
    return loop


def test_clean_ablation_checks_pair_the_same_scenes():
    from copper_probe.reports.closed_loop import clean_checks, clean_markdown

    assert clean_checks({"variants": {}}) == []
    # full succeeds everywhere; no_future on lift_cube only; no_world on one scene of six.
    clean = {"rollouts": 3, "command": "copper-probe evaluate VARIANT --closed-loop-only --rollouts 3",
             "variants": {"full": _clean_only(lambda t, s: True),
                          "no_future": _clean_only(lambda t, s: t == "lift_cube"),
                          "no_world": _clean_only(lambda t, s: (t, s) == ("touch_green", 11))}}  # fmt: skip
    checks = clean_checks({"variants": {}, "clean": clean})
    assert [c["difference"] for c in checks] == ["success(full) − success(no_future)", "success(full) − success(no_world)"]
    assert "(3 rollouts per task)" in checks[0]["claim"]
    prediction, world = checks
    assert prediction["stats"]["n"] == len(TASKS) * len(SEEDS) and prediction["stats"]["unit"] == "scenes"
    assert prediction["stats"]["mean"] == pytest.approx(0.5) and world["stats"]["mean"] == pytest.approx(5 / 6)
    # A variant no better than full the other way: the sign follows.
    clean["variants"]["no_future"] = _clean_only(lambda t, s: True)
    clean["variants"]["full"] = _clean_only(lambda t, s: (t, s) == ("lift_cube", 11))
    flipped = clean_checks({"variants": {}, "clean": clean})[0]
    assert flipped["stats"]["mean"] == pytest.approx(-5 / 6) and verdict(flipped["stats"], ">") == "opposite"
    table = clean_markdown({"clean": clean})
    assert "| `full` | 1/3 | 0/3 | 1/6 (0.17 [" in table and table.count("\n") == 4


def test_second_training_runs_are_tabled_and_checked_on_their_own_scenes():
    from copper_probe.reports.closed_loop import replicate_checks, replicate_markdown

    assert replicate_checks({"clean": {}}) == []
    shipped = {"full": _clean_only(lambda t, s: True), "no_future": _clean_only(lambda t, s: t == "lift_cube")}
    # The second runs: full on lift_cube only (3/6), no_future everywhere (6/6): the ordering flips.
    second = {"full": _clean_only(lambda t, s: t == "lift_cube"), "no_future": _clean_only(lambda t, s: True),
              "no_world": _clean_only(lambda t, s: False)}  # fmt: skip
    doc = {"clean": {"rollouts": 3, "variants": shipped},
           "replicates": {"seed": 1, "rollouts": 3, "train": {"full": "copper-probe train TRAIN_DS --seed 1"},
                          "command": "copper-probe evaluate RUN --closed-loop-only --rollouts 3", "variants": second}}
    table = replicate_markdown(doc)
    assert "| variant | shipped run | run with `--seed 1` | mean of the two | second − shipped |" in table
    assert "| `full` | 6/6 (1.00 [" in table and "| 0.75 | -0.500 |" in table  # (6 + 3) / 12, 3/6 − 6/6
    assert "| `no_future` | 3/6 (0.50 [" in table and "| 0.75 | +0.500 |" in table
    assert "| `no_world` | – | 0/6 (0.00 [" in table  # no shipped clean run to pair with
    checks = replicate_checks(doc)
    assert [c["difference"] for c in checks] == ["success(full) − success(no_future)", "success(full) − success(no_world)"]
    assert checks[0]["stats"]["mean"] == pytest.approx(-0.5) and checks[1]["stats"]["mean"] == pytest.approx(0.5)
