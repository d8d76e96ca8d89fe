"""Text and Markdown tables of the ``mask-patches`` document (:mod:`copper_probe.extractors.masking`).

One row per variant, region, channel and measure: the move when the region is
removed, the move when a random block of the same area is removed, their
per-episode difference and whether its 95% interval excludes 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from copper_probe.reports.tables import render

MASKING_HEADERS = ("variant", "region", "channel", "measure", "episodes", "removed area", "masked (95% CI)",
                   "random patch (95% CI)", "masked − random (95% CI)", "CI excludes 0")  # fmt: skip
_MEASURE_NAMES = {"normalized_l2": "normalized L2", "cosine": "cosine", "mse": "chunk MSE"}


def _num(x: float | None) -> str:
    if x is None:
        return "—"
    return f"{x:.3e}" if 0 < abs(x) < 1e-3 else f"{x:.4f}"


def _ci(s: Mapping[str, Any] | None) -> str:
    if not s or s.get("mean") is None:
        return "—"
    return _num(s["mean"]) if s.get("ci95") is None else f"{_num(s['mean'])} ± {_num(s['ci95'])}"


def _rows(doc: Mapping[str, Any]) -> list[list[str]]:
    from copper_probe.extractors.masking import CHANNELS, STATS

    rows = []
    for name, regions in doc["results"].items():
        for region, e in regions.items():
            if e["status"] == "absent":
                rows.append([name, region, "—", "absent: no pixel in any sampled frame", "0", "—", "—", "—", "—", "—"])
                continue
            for channel in CHANNELS:
                if channel not in e:
                    continue
                for stat in STATS[channel]:
                    ctrl = (e.get("control") or {}).get(channel, {}).get(stat)
                    diff = (e.get("minus_control") or {}).get(channel, {}).get(stat)
                    excl = "—" if not diff or diff["excludes_zero"] is None else ("yes" if diff["excludes_zero"] else "no")
                    rows.append([name, region, channel, _MEASURE_NAMES[stat], str(e["episodes"]), _ci(e["area"]),
                                 _ci(e[channel][stat]), _ci(ctrl), _ci(diff), excl])  # fmt: skip
    return rows


def _note(doc: Mapping[str, Any]) -> str:
    st = doc["settings"]
    fill = ("filled with the background's median colour" if st["fill"] == "median"
            else f"filled with the frame blurred by sigma = {st['blur_sigma']:g} of the shorter side")  # fmt: skip
    control = ("a random block of the same area per view (seed "
               f"{st['control_seed']})" if st["control"] else "no random-patch control")  # fmt: skip
    return (f"Each region removed from every view (dilated by {st['dilate_px']} px, {fill}); control: {control}. "
            "Normalized L2 ||r_masked − r_clean|| / ||r_clean|| and cosine of z (flattened) and v (mean-pooled); "
            "chunk MSE between the action chunks decoded from the masked and the clean frames (same start noise, "
            "normalised units). Mean ± 95% CI over episodes; removed area: share of the views' pixels.")


def masking_table(doc: Mapping[str, Any]) -> str:
    """The document as a plain-text table."""
    return "\n".join(["Patch masking — how far z, v and the action chunk move when a region is removed", "",
                      _note(doc), "", render(MASKING_HEADERS, _rows(doc))])  # fmt: skip


def masking_markdown(doc: Mapping[str, Any]) -> list[str]:
    """The document as Markdown lines: a heading, a note and one table (for reports)."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    out = ["## Patch masking (mean ± 95% CI over episodes)", "", _note(doc), ""]
    out += [line(MASKING_HEADERS), "|" + "|".join("---" for _ in MASKING_HEADERS) + "|", *(line(r) for r in _rows(doc))]
    return [*out, ""]
