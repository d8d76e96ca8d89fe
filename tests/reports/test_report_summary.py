"""The report concludes first: a summary of every headline difference with its verdict, the paper's
claims when the variants allow them, focus differences beside their baselines, and estimates
whose denominator or rank is degenerate withheld from rankings."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest
from reportmakers import one_torch_thread, variant_file  # noqa: F401  (autouse)

from copper_probe.cli import main
from copper_probe.diagnostics.focus import differences_markdown, focus_differences
from copper_probe.reports.markdown import _task_section
from copper_probe.reports.summary import direction, summary_markdown, summary_rows


def _stat(mean, low, high, n=5, unit="splits"):
    return {"mean": mean, "low": low, "high": high, "n": n, "unit": unit}


def _comparison(baseline="full", variants=("full", "no_future")):
    temporal = [{"horizon": 16, "cosine": _stat(-0.08, -0.10, -0.06, 40, "episodes"),
                 "displacement": _stat(0.1, 0.05, 0.15, 40, "episodes")},
                {"horizon": 1, "cosine": _stat(0.5, 0.4, 0.6, 40, "episodes")}]  # fmt: skip
    diff = {"temporal": {"z": temporal},
            "geometry": {"z": {"overlap": _stat(0.4, 0.3, 0.5), "energy": _stat(0.1, -0.1, 0.3)},
                         "v": {"overlap": _stat(0.2, 0.1, 0.3), "energy": _stat(0.2, 0.1, 0.3)}},
            "probe_action": {"z": {"r2": _stat(0.05, None, None, 1)}}}  # fmt: skip
    return {"baseline": baseline, "variants": list(variants), "settings": {"main_horizon": 16, "rank": 8},
            "differences": {v: diff for v in variants if v != baseline}}  # fmt: skip


DOCS = {"full": {"geometry": {"results": {"z": {"rank": 8, "dim": 64}, "v": {"rank": 8, "dim": 16}}}}}


def test_directions():
    assert direction(_stat(1, 0.5, 1.5)) == "higher"
    assert direction(_stat(-1, -1.5, -0.5)) == "lower"
    assert direction(_stat(0, -1, 1)) == "not resolved"
    assert direction(_stat(0, None, None)) == "no interval (too few units)"


def test_summary_rows_pick_the_main_horizon_and_withhold_meaningless_ranks():
    rows = summary_rows(_comparison(), DOCS)
    got = [(r["document"], r["rep"], r["stat"], r["verdict"].split(":")[0]) for r in rows]
    assert got == [("temporal", "z", "cosine", "lower"),  # Δ = 16 only, the headline statistic only
                   ("geometry", "z", "overlap", "higher"), ("geometry", "z", "energy", "not resolved"),
                   ("geometry", "v", "overlap", "withheld"), ("geometry", "v", "energy", "withheld"),
                   ("probe_action", "z", "r2", "no interval (too few units)")]  # fmt: skip
    v = next(r for r in rows if r["rep"] == "v")
    assert v["k_over_d"] == "8/16" and "k/D = 8/16 ≥ 0.5" in v["verdict"]


def test_the_summary_is_the_first_table_and_names_the_paper_claims_only_when_they_apply():
    lines = summary_markdown(_comparison(), DOCS)
    assert lines[0] == "## Summary"
    first_table = next(i for i, line in enumerate(lines) if line.startswith("|"))
    assert lines[first_table].startswith("| comparison | measure | rep | difference [95% CI] | n | k/D | verdict |")
    assert "2 of 6 differences from **full** are resolved" in "\n".join(lines)
    assert "### The paper's claims" in lines
    claims = "\n".join(lines[lines.index("### The paper's claims"):])
    assert "| joint-embedding prediction raises z_t's temporal cosine (Δ = 16) | no_future − full | " \
           "-0.0800 [-0.1000, -0.0600] | 40 episodes | reproduces |" in claims
    other = summary_markdown(_comparison("a", ("a", "b")), {})
    assert "### The paper's claims" not in other


def _focus_doc():
    def entry(masses, uniform):
        return {"mass": {"mean": sum(masses) / len(masses)}, "baseline": {"mass": {"mean": uniform}},
                "per_episode": {"episode": list(range(len(masses))), "mass": masses}}  # fmt: skip

    return {"results": {
        "full": {"cam": {"attention_z": {"task_relevant": entry([0.2, 0.3, 0.4], 0.1)},
                         "attention_v": {"task_relevant": entry([0.05, 0.06, 0.07], 0.1)}}},
        "no_future": {"cam": {"attention_z": {"task_relevant": entry([0.1, 0.1, 0.1], 0.1)},
                              "attention_v": {"task_relevant": entry([0.08, 0.09, 0.07], 0.1)}}}}}  # fmt: skip


def test_focus_differences_are_paired_and_flag_maps_at_the_uniform_baseline():
    rows = focus_differences(_focus_doc(), "full")
    z, v = rows
    assert (z["map"], v["map"]) == ("m^Z", "m^V")
    assert z["difference"]["mean"] == pytest.approx(-0.2) and z["difference"]["n"] == 3  # (0.1-0.2+0.1-0.3+0.1-0.4)/3
    assert v["difference"]["mean"] == pytest.approx(0.02)
    assert not z["both_unfocused"] and v["both_unfocused"]  # both m^V sit below the uniform 0.1
    text = "\n".join(differences_markdown(_focus_doc(), "full"))
    assert "## Attention-focus differences (task_relevant mass, variant − full)" in text
    assert re.search(r"\| no_future − full \| m\^V \| cam \| .* \| both unfocused \|", text)


def test_degenerate_r2_is_marked_and_kept_out_of_the_ordering():
    entry = {"metric": "probe_action_r2", "rep": "z", "statistic": "r2",
             "values": {"full": {"all": {"mean": 0.3, "sd": 0.1, "n": 5, "unit": "splits"},
                                 "0": {"mean": -42.0, "sd": 89.0, "n": 5, "unit": "splits"}},
                        "b": {"all": {"mean": 0.2, "sd": 0.1, "n": 5, "unit": "splits"},
                              "0": {"mean": -0.5, "sd": 0.2, "n": 5, "unit": "splits"}}},
             "errors": {}, "differences": {},
             "ordering": {"all": {"text": "full > b"}, "0": {"text": "b > full"}}, "holds_on_tasks": None}  # fmt: skip
    lines = _task_section({"per_task": {"probe_action_r2/z": entry}, "tasks": {"0": [0]}, "baseline": "full"}, {})
    text = "\n".join(lines)
    assert "-42.0000 ± 89.0000 (n=5) (degenerate)" in text and "-0.5000 ± 0.2000 (n=5) |" in text
    ordering = next(line for line in lines if line.startswith("| probe_action_r2 | z | full > b"))
    assert "withheld: R² < -1 (held-out actions barely vary; SS_tot near 0)" in ordering and "b > full" not in ordering


def test_a_report_opens_on_its_summary_in_a_browser(tmp_path, capsys):
    """REPORT.html read back from headless Chromium's DOM: the first table follows the Summary heading,
    the provenance comes last."""
    inputs = [variant_file(tmp_path, "shaped"), variant_file(tmp_path, "unshaped")]
    out = tmp_path / "rep"
    assert main(["report", *map(str, inputs), "--out", str(out), "--splits", "3", "--random-draws", "2",
                 "--no-probes"]) == 0  # fmt: skip
    capsys.readouterr()
    md = (out / "REPORT.md").read_text()
    headings = [line for line in md.splitlines() if line.startswith("## ")]
    assert headings[0] == "## Summary" and headings[-2:] == ["## Inputs and provenance", "## Files"]
    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium); .ci/run installs it")
    dom = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--disable-background-networking", "--dump-dom", (out / "REPORT.html").as_uri()],
                         capture_output=True, text=True, timeout=120).stdout  # fmt: skip
    assert "<table" in dom
    before_first_table = dom[: dom.index("<table")]
    assert before_first_table.count("<h2>") == 1 and "<h2>Summary</h2>" in before_first_table
    assert dom.index("<h2>Inputs and provenance</h2>") > dom.index("<h2>Temporal stability</h2>")
    assert "unshaped − shaped" in before_first_table + dom[dom.index("<table"):dom.index("</table>")]


def test_a_statistic_and_its_interval_share_one_number_style():
    from copper_probe.diagnostics.base import difference_cells
    from copper_probe.formatting import pm, signed_interval, small

    mixed = {"mean": -3.185e-04, "low": -6.568e-04, "high": 0.0199, "n": 40, "unit": "episodes", "excludes_zero": False}
    assert difference_cells(mixed)[1:3] == ["-0.0003", "[-0.0007, 0.0199]"]  # the largest value sets the style
    tiny = {**mixed, "high": 1.992e-05}
    assert difference_cells(tiny)[1:3] == ["-3.185e-04", "[-6.568e-04, 1.992e-05]"]
    assert signed_interval(tiny) == "-3.185e-04 [-6.568e-04, +1.992e-05] (n = 40 episodes)"
    assert pm({"mean": 0.9975, "ci95": 7.162e-04}, spread="ci95", fmt=small) == "0.9975 ± 0.0007"
