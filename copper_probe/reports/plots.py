"""The report's PNG plots, drawn with matplotlib's Agg canvas (no display, no pyplot).

Figures are built as :class:`matplotlib.figure.Figure` on a ``FigureCanvasAgg``, so
nothing touches the global backend of a caller's session. PNG metadata is fixed
(no software version, no time), so equal data gives equal bytes.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from copper_probe._atomic import atomic_path
from copper_probe.metrics.stats import student_t_ppf

DPI = 100
# Figure sizes in inches at DPI; the temporal plot keeps the paper's 1120 × 338 aspect.
SIZES: dict[str, tuple[float, float]] = {
    "temporal_cosine": (11.2, 3.38),
    "geometry_rank": (11.2, 4.0),
    "probe_r2": (8.0, 4.0),
}
# The paper's temporal-cosine figure: colour, marker, dash pattern per variant.
PAPER_STYLES: dict[str, dict[str, Any]] = {
    "full": {"color": "#1976bc", "marker": "o", "linestyle": "-", "name": "Copper-Policy"},
    "no_future": {"color": "#e46432", "marker": "s", "linestyle": (0, (6, 4)), "name": "w/o JE Pred."},
    "no_vision": {"color": "#18a66b", "marker": "^", "linestyle": "-", "name": "w/o Current-Frame Visual"},
    # Dashed like no_future, so a hue far from its orange.
    "no_future_no_vision": {"color": "#7b1fa2", "marker": "D", "linestyle": (0, (6, 4)), "name": "w/o both"},
}
# Other variants, in order of appearance: colours none of the paper's uses.
OTHER_COLOURS = ("#00838f", "#c2185b", "#5d4037", "#616161", "#9e9d24", "#283593", "#ad1457", "#455a64")
OTHER_MARKERS = ("v", "P", "X", "h", "*", "<", ">", "p")


def ci95(stat: Mapping[str, Any]) -> float:
    """The Student-t 95% half-width of a ``{"mean", "sd", "n"}`` summary (0 without a spread): every plot's
    error bar, as the temporal plot's ``cosine_ci95``."""
    sd, n = stat.get("sd"), int(stat.get("n") or 0)
    if sd is None or n < 2:
        return 0.0
    return float(student_t_ppf(0.975, n - 1) * float(sd) / math.sqrt(n))


def variant_styles(labels: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Plot style of each variant label: the paper's for its four names, distinct others otherwise."""
    out: dict[str, dict[str, Any]] = {}
    i = 0
    for label in labels:
        if label in PAPER_STYLES:
            out[label] = {k: v for k, v in PAPER_STYLES[label].items() if k != "name"}
        else:
            out[label] = {"color": OTHER_COLOURS[i % len(OTHER_COLOURS)],
                          "marker": OTHER_MARKERS[i % len(OTHER_MARKERS)], "linestyle": "-"}
            i += 1
    return out


def _figure(kind: str, panels: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=SIZES[kind], dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, panels, squeeze=False)[0]
    return fig, list(axes)


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        # No "Software" entry (it names the matplotlib version); Agg writes no time.
        fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None})
    return path


def _y(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def temporal_plot(documents: Mapping[str, Mapping[str, Any]], path: str | os.PathLike[str]) -> Path | None:
    """Cosine against horizon with 95% intervals, one panel per representation.

    Horizons sit on an evenly spaced axis, as in the paper. Returns None when no
    variant has a temporal document.
    """
    temporal = {lb: d["temporal"] for lb, d in documents.items() if "temporal" in d}
    if not temporal:
        return None
    reps: list[str] = []
    for doc in temporal.values():
        reps += [r for r in doc["results"] if r not in reps]
    horizons = sorted({int(row["horizon"]) for doc in temporal.values() for rows in doc["results"].values() for row in rows})
    pos = {h: i for i, h in enumerate(horizons)}
    styles = variant_styles(list(temporal))
    fig, axes = _figure("temporal_cosine", len(reps))
    for ax, rep in zip(axes, reps):
        for lb, doc in temporal.items():
            rows = doc["results"].get(rep)
            if not rows:
                continue
            st = styles[lb]
            xs = [pos[int(r["horizon"])] for r in rows]
            ys = [_y(r["cosine_mean"]) for r in rows]
            err = [0.0 if r["cosine_ci95"] is None else float(r["cosine_ci95"]) for r in rows]
            ax.errorbar(xs, ys, yerr=err, color=st["color"], marker=st["marker"], linestyle=st["linestyle"],
                        capsize=3, markersize=5, linewidth=1.6, label=lb)
        ax.set_xticks(range(len(horizons)))
        ax.set_xticklabels([str(h) for h in horizons])
        ax.set_xlabel("horizon Δ (frames)")
        ax.set_ylabel(f"cosine of {rep}")
        ax.set_title(f"temporal cosine of {rep} (95% CI over episodes)", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return _save(fig, Path(path))


def geometry_plot(documents: Mapping[str, Mapping[str, Any]], path: str | os.PathLike[str]) -> Path | None:
    """Overlap and energy of the first geometry representation against rank.

    Ranks sit on an evenly spaced axis; error bars are 95% CIs over splits; the dotted
    line is the random-subspace expectation k/D.
    """
    geom = {lb: d["geometry"] for lb, d in documents.items() if "geometry" in d}
    if not geom:
        return None
    rep = next(iter(next(iter(geom.values()))["results"]))
    geom = {lb: d for lb, d in geom.items() if rep in d["results"]}
    ranks = sorted({int(s["rank"]) for d in geom.values() for s in d["results"][rep]["sweep"]})
    pos = {k: i for i, k in enumerate(ranks)}
    styles = variant_styles(list(geom))
    fig, axes = _figure("geometry_rank", 2)
    dims = sorted({int(d["results"][rep]["dim"]) for d in geom.values()})
    for ax, stat in zip(axes, ("overlap", "energy")):
        for lb, doc in geom.items():
            sweep = doc["results"][rep]["sweep"]
            st = styles[lb]
            ax.errorbar([pos[int(s["rank"])] for s in sweep], [_y(s[stat]["mean"]) for s in sweep],
                        yerr=[ci95(s[stat]) for s in sweep],
                        color=st["color"], marker=st["marker"], linestyle=st["linestyle"], capsize=3,
                        markersize=5, linewidth=1.6, label=lb)
        for dim in dims:
            ax.plot(range(len(ranks)), [k / dim for k in ranks], color="#444444", linestyle=":", linewidth=1.4,
                    label=f"random k/D (D = {dim})")
        ax.set_xticks(range(len(ranks)))
        ax.set_xticklabels([str(k) for k in ranks])
        ax.set_xlabel("rank k")
        ax.set_ylabel(stat)
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{stat} of {rep} against rank (95% CI over splits)", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return _save(fig, Path(path))


def bar_positions(reps: Sequence[str], held: Mapping[str, Sequence[str]]) -> tuple[dict[str, list[float]], float]:
    """x of each variant's bars (in ``reps`` order) and the bar width: each representation's group holds only
    the variants that have it, centred on its tick, every bar of one width."""
    width = 0.8 / max(1, max(sum(r in h for h in held.values()) for r in reps))
    xs: dict[str, list[float]] = {lb: [] for lb in held}
    for j, rep in enumerate(reps):
        holders = [lb for lb, h in held.items() if rep in h]
        for i, lb in enumerate(holders):
            xs[lb].append(j + width * (i - (len(holders) - 1) / 2))
    return xs, width


def probe_plot(documents: Mapping[str, Mapping[str, Any]], path: str | os.PathLike[str]) -> Path | None:
    """Action-probe R² (uniform) per representation, one bar per variant that has it (each group centred on
    its representation, bars of one width), 95% CI over splits."""
    probes = {lb: d["probe_action"] for lb, d in documents.items() if "probe_action" in d}
    if not probes:
        return None
    reps: list[str] = []
    for doc in probes.values():
        reps += [r for r in doc["results"] if r not in reps]
    styles = variant_styles(list(probes))
    fig, axes = _figure("probe_r2", 1)
    ax = axes[0]
    xs, width = bar_positions(reps, {lb: list(doc["results"]) for lb, doc in probes.items()})
    for lb, doc in probes.items():
        res = [doc["results"][r]["r2"] for r in reps if r in doc["results"]]
        ax.bar(xs[lb], [_y(s["mean"]) for s in res], width=width * 0.92, color=styles[lb]["color"],
               yerr=[ci95(s) for s in res], capsize=3, label=lb)
    ax.set_xticks(range(len(reps)))
    ax.set_xticklabels(reps)
    ax.set_xlabel("representation")
    ax.set_ylabel("R² on held-out episodes")
    ax.set_title("action-probe R² (uniform over outputs; 95% CI over splits)", fontsize=10)
    ax.axhline(0.0, color="#444444", linewidth=0.8)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, Path(path))


def write_plots(documents: Mapping[str, Mapping[str, Any]], folder: str | os.PathLike[str]) -> dict[str, str]:
    """Every plot the per-variant documents allow, as ``folder/<name>.png``; returns name -> path."""
    folder = Path(folder)
    out: dict[str, str] = {}
    for name, fn in (("temporal_cosine", temporal_plot), ("geometry_rank", geometry_plot), ("probe_r2", probe_plot)):
        p = fn(documents, folder / f"{name}.png")
        if p is not None:
            out[name] = str(p)
    return out
