import json
import math

import pytest
import torch
from reportmakers import (
    FAST,
    SPEC,
    listing,
    one_torch_thread,  # noqa: F401  (autouse)
    variant_export,
    variant_file,
)

from copper_probe.errors import UserInputError
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.metrics.splits import episode_splits, episode_tasks
from copper_probe.metrics.stats import student_t_ppf
from copper_probe.reports.report import (
    ReportConfig,
    build_report,
    dataset_identity,
    subset_table,
)


@pytest.fixture(scope="module")
def shaped_vs_unshaped(tmp_path_factory):
    d = tmp_path_factory.mktemp("svu")
    inputs = [variant_file(d, "shaped"), variant_file(d, "unshaped")]
    build_report(inputs, d / "report", FAST)
    return d / "report", json.loads((d / "report" / "comparison.json").read_text())


def test_planted_geometry_difference_has_the_right_sign_and_excludes_zero(shaped_vs_unshaped):
    _, comp = shaped_vs_unshaped
    assert comp["baseline"] == "shaped" and comp["variants"] == ["shaped", "unshaped"]
    geo = comp["differences"]["unshaped"]["geometry"]["z"]
    for stat in ("overlap", "energy"):
        d = geo[stat]
        assert d["n"] == 3 and d["unit"] == "splits"
        assert d["mean"] > 0.5 and d["low"] > 0 and d["excludes_zero"] is True
    # The unshaped variant drifts faster: lower temporal cosine at Δ = 16 on every shared episode.
    t16 = next(r for r in comp["differences"]["unshaped"]["temporal"]["z"] if r["horizon"] == 16)["cosine"]
    assert t16["n"] == 8 and t16["high"] < 0 and t16["excludes_zero"] is True


def test_differences_are_the_per_split_differences_of_the_documents(shaped_vs_unshaped):
    out, comp = shaped_vs_unshaped
    a = json.loads((out / "shaped" / "geometry.json").read_text())["results"]["z"]["splits"]
    b = json.loads((out / "unshaped" / "geometry.json").read_text())["results"]["z"]["splits"]
    assert [s["test_episodes"] for s in a] == [s["test_episodes"] for s in b]
    diffs = [y["overlap"] - x["overlap"] for x, y in zip(a, b)]
    d = comp["differences"]["unshaped"]["geometry"]["z"]["overlap"]
    mean = sum(diffs) / 3
    sd = math.sqrt(sum((x - mean) ** 2 for x in diffs) / 2)
    assert d["mean"] == pytest.approx(mean, rel=1e-12)
    assert d["ci95"] == pytest.approx(student_t_ppf(0.975, 2) * sd / math.sqrt(3), rel=1e-12)


def test_per_task_ordering_holds_for_the_planted_answers(shaped_vs_unshaped):
    _, comp = shaped_vs_unshaped
    assert comp["tasks"] == {"0": [0, 1, 2, 3], "1": [4, 5, 6, 7]}
    overlap = comp["per_task"]["geometry_overlap/z"]
    for scope in ("all", "0", "1"):
        assert overlap["ordering"][scope]["text"] == "unshaped > shaped"
        assert overlap["values"]["unshaped"][scope]["unit"] == "splits"
        assert overlap["differences"]["unshaped"][scope]["excludes_zero"] is True
    assert overlap["holds_on_tasks"] == {"holds": ["0", "1"], "fails": [], "not_computable": []}
    cos = comp["per_task"]["temporal_cosine/z"]
    assert cos["ordering"]["0"]["groups"] == [["shaped"], ["unshaped"]]
    assert cos["values"]["shaped"]["0"]["n"] == 4
    # Within a task, geometry is refitted on that task's episodes alone.
    assert overlap["values"]["shaped"]["0"]["mean"] != overlap["values"]["shaped"]["all"]["mean"]


def test_report_markdown_has_every_table_and_the_ordering(shaped_vs_unshaped):
    out, _ = shaped_vs_unshaped
    md = (out / "REPORT.md").read_text()
    for heading in ("## Inputs and provenance", "### At Δ = 16", "### At rank 8", "## Paired perturbation",
                    "### Differences from shaped at rank 8", "### Ordering of the variants", "same ordering on every task"):
        assert heading in md
    assert ("| geometry_overlap | z | unshaped > shaped | unshaped > shaped | unshaped > shaped | yes (2 of 2 tasks) "
            "| 3 of 3 |") in md
    assert "probes off (--no-probes)" in md and "seed 0" in md
    assert "8 episodes that all 2 inputs share (every input has exactly these)" in md
    for p in ("plots/temporal_cosine.png", "plots/geometry_rank.png"):
        assert f"]({p})" in md and (out / p).is_file()
    assert not (out / "plots" / "probe_r2.png").exists()


def test_identical_inputs_give_differences_exactly_zero(tmp_path):
    f = variant_file(tmp_path, "shaped")
    build_report([f, f], tmp_path / "r", FAST)
    comp = json.loads((tmp_path / "r" / "comparison.json").read_text())
    assert comp["variants"] == ["shaped", "shaped-2"]
    d = comp["differences"]["shaped-2"]
    values = [row[s]["mean"] for row in d["temporal"]["z"] for s in ("cosine", "displacement")]
    values += [d["geometry"]["z"][s]["mean"] for s in ("overlap", "energy")]
    values += [d["paired"][r][s]["mean"] for r in ("z", "v") for s in ("cosine", "normalized_l2")]
    values += [x["mean"] for e in comp["per_task"].values() for x in e["differences"]["shaped-2"].values()]
    assert values and all(v == 0.0 for v in values)
    assert comp["per_task"]["geometry_overlap/z"]["ordering"]["1"]["text"] == "shaped = shaped-2"
    assert (tmp_path / "r" / "shaped" / "temporal.json").is_file() and (tmp_path / "r" / "shaped-2" / "temporal.json").is_file()


def test_different_episode_sets_use_the_shared_episodes(tmp_path):
    a = variant_file(tmp_path, "shaped")
    b = variant_file(tmp_path, "unshaped", episodes=[0, 1, 2, 3, 4, 5])
    build_report([a, b], tmp_path / "r", FAST)
    comp = json.loads((tmp_path / "r" / "comparison.json").read_text())
    assert comp["shared_episodes"] == [0, 1, 2, 3, 4, 5]
    assert comp["differences"]["unshaped"]["temporal"]["z"][0]["cosine"]["n"] == 6
    assert comp["tasks"] == {"0": [0, 1, 2, 3], "1": [4, 5]}
    # The baseline's own document keeps all 8 episodes; its shared-episode geometry is refitted.
    assert json.loads((tmp_path / "r" / "shaped" / "geometry.json").read_text())["episodes"] == list(range(8))
    assert comp["differences"]["unshaped"]["geometry"]["z"]["overlap"]["excludes_zero"] is True
    # Task 1 keeps two shared episodes: too few for splits of its own, and the report says so.
    overlap = comp["per_task"]["geometry_overlap/z"]
    assert "cannot be split" in overlap["errors"]["1"] and "1" not in overlap["values"]["shaped"]
    assert overlap["holds_on_tasks"] == {"holds": ["0"], "fails": [], "not_computable": ["1"]}
    assert comp["per_task"]["temporal_cosine/z"]["values"]["shaped"]["1"]["n"] == 2
    md = (tmp_path / "r" / "REPORT.md").read_text()
    assert "6 episodes that all 2 inputs share (shaped has 8, unshaped has 6)" in md
    assert "| geometry_overlap | z | unshaped > shaped | unshaped > shaped | n/a | no (1 of 2 tasks; 1 not computable) | 2 of 2 |" in md
    assert "Not computable: geometry_overlap z on task 1:" in md


def test_exports_show_their_provenance_and_mixed_datasets_can_be_allowed(tmp_path):
    a = variant_export(tmp_path, "shaped", {"path": "/data/a"})
    b = variant_export(tmp_path, "unshaped", {"path": "/data/b"})
    cfg = ReportConfig(n_splits=2, random_draws=1, probes=False, reps=("z",), allow_mixed=True)
    build_report([a, b], tmp_path / "r", cfg)
    comp = json.loads((tmp_path / "r" / "comparison.json").read_text())
    rec = comp["inputs"][0]
    assert rec["format"] == "copper-probe-export/1" and len(rec["sha256"]) == 64
    assert rec["dataset"] == {"path": "/data/a"} and rec["checkpoint"] == {"path": "ck"}
    md = (tmp_path / "r" / "REPORT.md").read_text()
    assert f"`{a}`" in md and rec["sha256"] in md
    assert '- **shaped**: checkpoint `{"path": "ck"}`; dataset `{"path": "/data/a"}`' in md


def test_probes_give_per_split_differences_and_a_plot(tmp_path):
    a, b = variant_file(tmp_path, "shaped"), variant_file(tmp_path, "unshaped")
    cfg = ReportConfig(n_splits=2, random_draws=2, reps=("z",), probe_alphas=(1.0,), probe_cv_folds=2, probe_max_iter=5)
    result = build_report([a, b], tmp_path / "r", cfg)
    comp = json.loads((tmp_path / "r" / "comparison.json").read_text())
    act = json.loads((tmp_path / "r" / "unshaped" / "probe_action.json").read_text())["results"]["z"]
    base = json.loads((tmp_path / "r" / "shaped" / "probe_action.json").read_text())["results"]["z"]
    d = comp["differences"]["unshaped"]["probe_action"]["z"]["r2"]
    assert d["n"] == 2 and d["mean"] == pytest.approx((act["r2"]["mean"] - base["r2"]["mean"]), abs=1e-12)
    assert comp["differences"]["unshaped"]["probe_perturbation"]["z"]["balanced_accuracy"]["n"] == 2
    assert set(comp["per_task"]["probe_action_r2/z"]["values"]["shaped"]) == {"all", "0", "1"}
    assert "probe_r2" in result["plots"]
    md = (tmp_path / "r" / "REPORT.md").read_text()
    assert "## Action probes" in md and "## Nuisance probe" in md and "### Probe differences from shaped" in md


def test_tasks_that_disagree_between_inputs_are_refused(tmp_path):
    import dataclasses

    from copper_probe.io import save_feature_file

    t = synthetic_table(SyntheticSpec(variant="unshaped", **SPEC))
    swapped = save_feature_file(dataclasses.replace(t, task=1 - t.task), tmp_path / "swapped.npz")
    before = listing(tmp_path)
    with pytest.raises(UserInputError, match=r"episode 0 is task 0 in shaped but task 1 in unshaped; the inputs do not"):
        build_report([variant_file(tmp_path, "shaped"), swapped], tmp_path / "r", FAST)
    assert listing(tmp_path) == sorted([*before, "shaped.npz"])


def test_subset_table_keeps_rows_views_and_gives_equal_splits():
    t = synthetic_table(SyntheticSpec(variant="shaped", **SPEC))
    s = subset_table(t, [1, 2, 5, 6])
    assert s.episodes() == [1, 2, 5, 6] and s.num_rows == 4 * 24
    assert s.perturbed.count == 4 * 4 * 5
    # Every perturbed view still points at a clean row of its own episode and frame.
    rows_t = t.perturbed.row[torch.isin(t.episode[t.perturbed.row], torch.tensor([1, 2, 5, 6]))]
    assert torch.equal(s.frame[s.perturbed.row], t.frame[rows_t])
    assert torch.equal(s.reps["z"], t.reps["z"][torch.isin(t.episode, torch.tensor([1, 2, 5, 6]))])
    forced = subset_table(t, [1, 2, 5, 6], {1: 0, 2: 0, 5: 0, 6: 0})
    assert set(forced.task.tolist()) == {0}
    assert episode_splits(episode_tasks(s.episode, s.task), 3) == episode_splits(episode_tasks(s.episode, s.task), 3)


def test_dataset_identity_reads_strings_and_mappings(tmp_path):
    from copper_probe.io import load_representations

    assert dataset_identity(load_representations(variant_export(tmp_path, "shaped", {"path": "/data/a", "x": 1}))) == "path=/data/a"
    assert dataset_identity(load_representations(variant_export(tmp_path, "unshaped", "libero"))) == "libero"
    assert dataset_identity(load_representations(variant_file(tmp_path, "shaped"))) is None


def test_mixed_datasets_are_refused_unless_allowed(tmp_path):
    a = variant_export(tmp_path, "shaped", {"path": "/data/a"})
    b = variant_export(tmp_path, "unshaped", {"path": "/data/b"})
    before = listing(tmp_path)
    with pytest.raises(UserInputError, match=r"different datasets \(shaped: path=/data/a; unshaped: path=/data/b\).*--allow-mixed"):
        build_report([a, b], tmp_path / "r", FAST)
    assert listing(tmp_path) == before


def test_bad_settings_are_user_errors():
    with pytest.raises(UserInputError, match="temporal.horizons: expected positive integers"):
        ReportConfig(horizons=(0, 4))
    with pytest.raises(UserInputError, match="GeometryConfig.rank: expected an integer >= 1"):
        ReportConfig(rank=0)
    with pytest.raises(UserInputError, match="--splits must be >= 1"):
        ReportConfig(n_splits=0)
    with pytest.raises(UserInputError, match="--stride must be >= 1"):
        ReportConfig(stride=0)
    with pytest.raises(UserInputError, match=r"--test-fraction must lie in \(0, 1\), got 1.0"):
        ReportConfig(test_fraction=1.0)
    with pytest.raises(UserInputError, match="expected a representation or a '\\+'-joined list"):
        ReportConfig(reps=("z+",))


def test_a_failure_while_writing_leaves_nothing(tmp_path, monkeypatch):
    import copper_probe.reports.report as report_module

    f = variant_file(tmp_path, "shaped")
    before = listing(tmp_path)

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(report_module, "write_plots", broken)  # the name build_report calls
    with pytest.raises(OSError, match="No space left"):
        build_report([f], tmp_path / "nested" / "r", ReportConfig(n_splits=2, random_draws=1, probes=False, reps=("v",)))
    assert listing(tmp_path) == before


def test_html_is_self_contained_with_the_plots_embedded(shaped_vs_unshaped):
    out, _ = shaped_vs_unshaped
    page = (out / "REPORT.html").read_text()
    md = (out / "REPORT.md").read_text()
    assert "http://" not in page and "https://" not in page
    assert page.count('<img alt="') == 2 and page.count('src="data:image/png;base64,') == 2
    tables = sum(1 for a, b in zip([""] + md.splitlines(), md.splitlines()) if b.startswith("|") and not a.startswith("|"))
    assert page.count("<table>") == tables > 10


def test_orderings_and_unique_labels():
    from copper_probe.reports.report import _ordering, _rank_order, _unique

    values = {"no_future": 0.68, "full": 0.79, "no_vision": 0.79, "x": 0.5}
    assert _ordering(values) == "full = no_vision > no_future > x"
    assert _rank_order(values) == [["full", "no_vision"], ["no_future"], ["x"]]
    assert _unique(["a", "b", "a", "a", "a-2"]) == ["a", "b", "a-3", "a-4", "a-2"]
    assert _unique(["plots", "x"], reserved=("plots",)) == ["plots-2", "x"]
