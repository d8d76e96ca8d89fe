"""The demo's verdicts on the paper's orderings, and its input checks."""

from __future__ import annotations

import json

import pytest

from copper_probe.reports.findings import paper_orderings, verdict


def _d(mean: float, half: float | None, n: int = 5) -> dict:
    if half is None:
        return {"mean": mean, "n": n, "low": None, "high": None}
    return {"mean": mean, "n": n, "low": mean - half, "high": mean + half, "unit": "episodes"}


def test_verdict_needs_the_whole_interval_on_the_paper_side():
    assert verdict(_d(0.3, 0.1), ">") == "reproduces"
    assert verdict(_d(-0.3, 0.1), ">") == "opposite"
    assert verdict(_d(0.05, 0.1), ">").startswith("not resolved")
    assert verdict(_d(-0.3, 0.1), "<") == "reproduces"
    assert verdict(_d(0.3, None, n=1), ">").startswith("not resolved (too few")
    assert verdict(None, ">").startswith("not resolved")


def test_paper_orderings_read_the_comparison():
    comparison = {
        "settings": {"main_horizon": 8, "rank": 8},
        "differences": {"no_future": {
            "temporal": {"z": [{"horizon": 1, "cosine": _d(9.0, 0.1)}, {"horizon": 8, "cosine": _d(-0.2, 0.05)}]},
            "geometry": {"z": {"overlap": _d(0.4, 0.1), "energy": _d(-0.1, 0.05)}},
        }},
    }  # fmt: skip
    splits = lambda vals: [{"r2": v} for v in vals]  # noqa: E731
    documents = {"full": {"probe_action": {"results": {"z": {"splits": splits([0.1, 0.2, 0.3])},
                                                       "v": {"splits": splits([0.5, 0.5, 0.6])}}}}}  # fmt: skip
    checks = paper_orderings(comparison, documents)
    assert [c["verdict"] for c in checks] == ["reproduces", "reproduces", "opposite", "reproduces"]
    assert "(Δ = 8)" in checks[0]["claim"] and checks[0]["stats"]["mean"] == -0.2
    probe = checks[3]["stats"]
    assert probe["mean"] == pytest.approx(1.0 / 3.0) and probe["n"] == 3 and probe["unit"] == "splits"
    # Without no_future or the probe, the checks say so instead of failing.
    # Both probes below R² = 0 on held-out episodes: nothing to rank.
    documents["full"]["probe_action"]["results"]["v"]["splits"] = splits([-0.1, -0.2, -0.1])
    documents["full"]["probe_action"]["results"]["z"]["splits"] = splits([-0.5, -0.4, -0.6])
    last = paper_orderings(comparison, documents)[3]
    assert last["verdict"].startswith("not resolved (held-out R² is below 0 for both: z -0.500, v -0.133")
    empty = paper_orderings({"settings": {"main_horizon": 8, "rank": 8}, "differences": {}}, {})
    assert all(c["verdict"].startswith("not resolved") for c in empty)


def test_the_focus_check_pairs_episodes():
    from copper_probe.reports.findings import _focus_check

    def doc(masses):
        return {"cam": {"attention_z": {"task_relevant": {"per_episode": {"episode": [0, 1, 2, 3], "mass": masses}}}}}

    focus = {"results": {"full": doc([0.5, 0.6, 0.4, 0.5]), "no_future": doc([0.2, 0.4, 0.1, 0.3])}}
    check = _focus_check(focus)
    assert check["claim"].endswith("(m^Z mass, cam)") and check["stats"]["n"] == 4
    assert check["stats"]["mean"] == pytest.approx(-0.25)
    assert verdict(check["stats"], check["expect"]) == "reproduces"
    checks = paper_orderings({"settings": {"main_horizon": 8, "rank": 8}, "differences": {}}, {}, focus)
    assert len(checks) == 5 and checks[4]["verdict"] == "reproduces"
    assert _focus_check({"results": {"full": doc([0.5] * 4)}})["stats"] is None


def test_findings_state_the_probe_grid():
    from copper_probe.reports.findings import findings_markdown

    summary = {"training": "8000 steps each", "episodes": 40, "seed": 0}
    protocol = findings_markdown([], None, summary, training_seed=7, probe_grid=(19, 5))
    assert "The demo's probes search PROTOCOL.md's 19 strengths with 5 grouped folds." in protocol
    reduced = findings_markdown([], None, summary, training_seed=7, probe_grid=(7, 3))
    assert "search 7 strengths with 3 folds" in reduced and "uses PROTOCOL.md's 19 and 5" in reduced


def _loop(per_task: dict[str, int], rollouts: int = 10) -> dict:
    from copper_probe.training.evaluate import wilson_interval

    successes = sum(per_task.values())
    n = rollouts * len(per_task)
    return {"rate": successes / n, "rate_ci95": list(wilson_interval(successes, n)), "rollouts": n,
            "successes": successes,
            "tasks": {t: {"rate": k / rollouts, "rollouts": rollouts, "successes": k} for t, k in per_task.items()}}


def test_the_acting_summary_measures_full_against_the_goal():
    from copper_probe.reports.findings import _acting_summary

    tasks = ("lift_cube", "push_red_left", "stack_red_on_blue", "touch_green")
    ev = {"variants": {"full": {"closed_loop": _loop(dict(zip(tasks, (8, 7, 2, 10))))},
                       "state_only": {"closed_loop": _loop(dict(zip(tasks, (0, 0, 0, 3))))}}}
    text = _acting_summary(ev)
    assert "the tasks need vision, and `full` uses it" in text
    assert "`full` completes 27/40 (68%" in text and "short of the 80%" in text
    assert "weakest task is `stack_red_on_blue` (2/10)" in text
    ev["variants"]["full"]["closed_loop"] = _loop(dict(zip(tasks, (9, 8, 8, 10))))
    assert "35/40 (88%" in _acting_summary(ev) and "at or above the 80%" in _acting_summary(ev)
    # Ties name the first task alphabetically, so the sentence is the same on every run.
    ev["variants"]["full"]["closed_loop"] = _loop(dict(zip(tasks, (1, 1, 5, 10))))
    assert "weakest task is `lift_cube` (1/10)" in _acting_summary(ev)


def test_the_acting_summary_reads_the_clean_evaluation_with_more_rollouts():
    from copper_probe.reports.findings import _acting_summary, findings_markdown

    tasks = ("lift_cube", "push_red_left", "stack_red_on_blue", "touch_green")
    ev = {"config": {"rollouts": 10, "execute": 8, "max_frames": 96, "scene_seed": 1000},
          "variants": {"full": {"closed_loop": _loop(dict(zip(tasks, (8, 7, 2, 10)))), "steps": 8000},
                       "state_only": {"closed_loop": _loop(dict(zip(tasks, (0, 0, 0, 3)))), "steps": 2000}},
          "clean": {"rollouts": 50, "command": "copper-probe evaluate VARIANT --closed-loop-only --rollouts 50",
                    "variants": {"full": _loop(dict(zip(tasks, (27, 25, 11, 50))), rollouts=50),
                                 "state_only": _loop(dict(zip(tasks, (0, 0, 0, 7))), rollouts=50)}}}  # fmt: skip
    text = _acting_summary(ev)
    assert "`full` completes 113/200 (56%" in text and "weakest task is `stack_red_on_blue` (11/50)" in text
    md = findings_markdown([], ev, {"training": "8000 steps each", "episodes": 40, "seed": 0}, training_seed=7,
                           probe_grid=(19, 5))  # fmt: skip
    assert "with 50 per task (the paper's LIBERO protocol" in md and "the first 10 per task are those above" in md
    assert "| `full` | 27/50 | 25/50 | 11/50 | 50/50 | 113/200 (0.56 [" in md
    assert "one training run per variant: they leave out how much" in md


def test_findings_say_whether_a_clean_verdict_survives_a_second_training_run():
    from copper_probe.reports.findings import findings_markdown

    _totals = globals()["_loop"]

    tasks = ("lift_cube", "push_red_left", "stack_red_on_blue", "touch_green")

    def _loop(per_task: dict[str, int], rollouts: int = 10) -> dict:  # with the scenes' outcomes, for the paired checks
        loop = _totals(per_task, rollouts)
        for t, k in per_task.items():
            loop["tasks"][t]["runs"] = [{"seed": 1000 + i, "success": i < k, "frames": 9, "chunks": 2}
                                        for i in range(rollouts)]  # fmt: skip
        return loop

    clean = {"full": _loop(dict(zip(tasks, (40, 40, 40, 50))), rollouts=50),
             "no_future": _loop(dict(zip(tasks, (10, 10, 10, 50))), rollouts=50),
             "no_world": _loop(dict(zip(tasks, (10, 10, 10, 50))), rollouts=50)}  # fmt: skip
    second = {"full": _loop(dict(zip(tasks, (10, 10, 10, 50))), rollouts=50),
              "no_future": _loop(dict(zip(tasks, (40, 40, 40, 50))), rollouts=50),
              "no_world": _loop(dict(zip(tasks, (0, 0, 0, 50))), rollouts=50)}  # fmt: skip
    ev = {"config": {"rollouts": 10, "execute": 8, "max_frames": 96, "scene_seed": 1000},
          "variants": {"full": {"closed_loop": _loop(dict(zip(tasks, (8, 7, 2, 10)))), "steps": 8000}},
          "clean": {"rollouts": 50, "command": "copper-probe evaluate VARIANT --closed-loop-only --rollouts 50",
                    "variants": clean},
          "replicates": {"seed": 1, "rollouts": 50, "command": "copper-probe evaluate RUN --closed-loop-only --rollouts 50",
                         "train": {"full": "copper-probe train TRAIN_DS --out full --variant full --seed 1"},
                         "variants": second}}  # fmt: skip
    md = findings_markdown([], ev, {"training": "8000 steps each", "episodes": 40, "seed": 0}, training_seed=7,
                           probe_grid=(19, 5))  # fmt: skip
    assert "A second training run of every variant, the same recipe with `--seed 1`" in md
    assert "`copper-probe train TRAIN_DS --out full --variant full --seed 1` for `full`" in md
    assert ("success(full) − success(no_future): reproduces in the shipped runs, opposite in the second "
            "(**the verdict changes with the training run**)") in md
    assert "success(full) − success(no_world): reproduces in the shipped runs, reproduces in the second (the same verdict)" in md
    # Replicates of some variants only: the section names which were trained again and which were not.
    part = json.loads(json.dumps(ev))
    part["replicates"]["variants"].pop("no_world")
    md = findings_markdown([], part, {"training": "8000 steps each", "episodes": 40, "seed": 0}, training_seed=7,
                           probe_grid=(19, 5))  # fmt: skip
    assert "A second training run of `full`, `no_future` (not of `no_world`), the same recipe with `--seed 1`" in md
    assert "success(full) − success(no_world): reproduces in the shipped runs" not in md
