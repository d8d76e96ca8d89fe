"""``copper-probe demo``: the paper's representation analysis on the shipped trained variants.

Five small Copper-Policy variants (``full``, ``no_future``, ``no_vision``,
``no_future_no_vision``, ``no_world``) ship with the toolkit, trained by
``copper-probe train`` on a simulated dataset (``copper_probe/assets/variants/BUILD.md``).
The demo:

1. simulates a fresh dataset in the same MuJoCo world, from scene seeds the
   training data did not use (LeRobot v3.0, H.264, with segmentation masks);
2. extracts z_t, v_t and attention from every variant on it;
3. runs every diagnostic and writes the comparison report (``copper-probe report``,
   baseline ``full``);
4. writes a Rerun recording of the attention maps of ``full`` beside ``no_future``;
5. states, from the paired differences and their 95% intervals, whether the
   paper's orderings reproduce at this scale (``FINDINGS.md``), next to the shipped
   evaluation of whether the policies act.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from copper_probe._atomic import atomic_write_text
from copper_probe.errors import UserInputError
from copper_probe.formatting import signed_interval
from copper_probe.metrics.stats import mean_ci
from copper_probe.models.shipped import portable_path

logger = logging.getLogger(__name__)

VARIANT_ORDER = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world")  # state_only sees no image: not analysed
DEMO_MARKER = "demo.json"
TRAINING_SCENE_SEED = 7  # base seed of the shipped variants' training dataset (BUILD.md)
# The probes' strength grid and folds in the demo: PROTOCOL.md's 19 strengths and 5 folds cost about 10x more
# (the nuisance probe's logistic fits); the report's probe tables say when the grid is reduced.
DEMO_PROBE_ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)
DEMO_PROBE_FOLDS = 3
DEMO_PROBE_MAX_ITER = 50


def variants_root() -> Path:
    """The folder of the shipped variants (inside the installed package)."""
    return Path(__file__).resolve().parents[1] / "assets" / "variants"


def shipped_variants(root: str | os.PathLike[str] | None = None) -> dict[str, Path]:
    """name -> checkpoint folder of every shipped variant, in the paper's order."""
    base = Path(root) if root is not None else variants_root()
    found = {n: base / n for n in VARIANT_ORDER if (base / n / "config.json").is_file()}
    if "full" not in found:
        raise UserInputError(
            f"no trained variants in {base} (expected {', '.join(VARIANT_ORDER)} checkpoint folders); "
            "rebuild them with tools/train_variants.sh, or run `copper-probe demo --synthetic`"
        )
    return found


@dataclass(frozen=True)
class DemoConfig:
    """What the demo makes."""

    seed: int = 0  # base seed of the demo's scenes, splits and random baselines
    episodes_per_task: int = 10  # simulated episodes of each task
    frames: int = 64  # frames per episode (>= the action horizon + 2)
    frames_per_episode: int = 16  # sampled frames per episode for geometry and probes
    attention_frames: int = 6  # frames per episode whose attention is kept
    recording: bool = True  # write the Rerun recording
    patch_masking: bool = True  # the report's patch-masking table (reruns each variant on masked frames)
    batch_size: int = 16

    def __post_init__(self) -> None:
        if self.seed == TRAINING_SCENE_SEED:
            raise UserInputError(
                f"--seed {TRAINING_SCENE_SEED} is the training dataset's scene seed; pick another so the demo "
                "measures scenes the variants did not see"
            )
        if self.episodes_per_task < 5:
            raise UserInputError(
                f"--episodes-per-task must be >= 5 (5 splits hold out one episode per task), got {self.episodes_per_task}"
            )
        if self.frames < 34:
            raise UserInputError(f"--frames must be >= 34 (action chunks of 32 plus the next frame), got {self.frames}")


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserInputError(f"--out {out} is a file; give a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / DEMO_MARKER).is_file():
        raise UserInputError(f"--out {out} is not empty and holds no earlier demo; give a new or empty folder")


def _verdict(d: dict[str, Any] | None, expect: str) -> str:
    """'reproduces', 'opposite' or 'not resolved' for a difference whose sign should be ``expect``."""
    if d is None or d.get("low") is None:
        return "not resolved (too few units for an interval)"
    lo, hi = d["low"], d["high"]
    if (expect == ">" and lo > 0) or (expect == "<" and hi < 0):
        return "reproduces"
    if (expect == ">" and hi < 0) or (expect == "<" and lo > 0):
        return "opposite"
    return "not resolved (the 95% interval contains 0)"


def _focus_check(focus: dict[str, Any] | None) -> dict[str, Any]:
    """The paper's qualitative claim, measured: z_t's attention mass on the task-relevant pixels of the
    first view, paired over episodes (no_future − full)."""

    claim = "joint-embedding prediction keeps z_t's attention on the task-relevant pixels (m^Z mass"
    stats, view = None, None
    res = (focus or {}).get("results", {})
    if "full" in res and "no_future" in res and res["full"]:
        view = next(iter(res["full"]))
        try:
            a = res["no_future"][view]["attention_z"]["task_relevant"]["per_episode"]
            b = res["full"][view]["attention_z"]["task_relevant"]["per_episode"]
        except KeyError:
            a = b = None
        if a and b:
            ma, mb = dict(zip(a["episode"], a["mass"], strict=True)), dict(zip(b["episode"], b["mass"], strict=True))
            both = sorted(set(ma) & set(mb))
            if both:
                stats = mean_ci([ma[e] - mb[e] for e in both], difference=True, unit="episodes")
    return {"claim": f"{claim}, {view or 'first view'})", "difference": "no_future − full", "expect": "<",
            "stats": stats}  # fmt: skip


def paper_orderings(comparison: dict[str, Any], documents: dict[str, dict[str, Any]],
                    focus: dict[str, Any] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The paper's two predictions (and, with ``focus``, its attention claim) as checks on the
    comparison (differences: variant − full)."""

    checks: list[dict[str, Any]] = []
    h = comparison["settings"]["main_horizon"]
    nf = comparison["differences"].get("no_future", {})
    row = next((r for r in nf.get("temporal", {}).get("z", []) if r["horizon"] == h), None)
    checks.append({"claim": f"joint-embedding prediction raises z_t's temporal cosine (Δ = {h})",
                   "difference": "no_future − full", "expect": "<", "stats": row["cosine"] if row else None})  # fmt: skip
    for stat in ("overlap", "energy"):
        checks.append({"claim": f"joint-embedding prediction lowers the perturbation–temporal {stat} of z_t "
                                f"(rank {comparison['settings']['rank']})",
                       "difference": "no_future − full", "expect": ">",
                       "stats": nf.get("geometry", {}).get("z", {}).get(stat)})  # fmt: skip
    probe = documents.get("full", {}).get("probe_action")
    stats = None
    r2 = {}
    if probe and "z" in probe["results"] and "v" in probe["results"]:
        zs = [float(s["r2"]) for s in probe["results"]["z"]["splits"]]
        vs = [float(s["r2"]) for s in probe["results"]["v"]["splits"]]
        stats = mean_ci([b - a for a, b in zip(zs, vs, strict=True)], difference=True, unit="splits")
        r2 = {"z": sum(zs) / len(zs), "v": sum(vs) / len(vs)}
    checks.append({"claim": "v_t carries more linearly decodable action information than z_t (full)",
                   "difference": "R²(v) − R²(z)", "expect": ">", "stats": stats, "r2": r2})  # fmt: skip
    probe_check = checks[-1]
    if focus is not None:
        checks.append(_focus_check(focus))
    for c in checks:
        c["verdict"] = _verdict(c["stats"], c["expect"])
    if r2 and max(r2.values()) <= 0:
        # Both probes do worse than the training mean on held-out episodes: there is no decodable
        # action information to rank, whatever the sign of the difference.
        probe_check["verdict"] = (f"not resolved (held-out R² is below 0 for both: z {r2['z']:+.3f}, v {r2['v']:+.3f}; "
                                 "neither predicts the chunk linearly here)")
    return checks


def findings_markdown(checks: list[dict[str, Any]], evaluation: dict[str, Any] | None, summary: dict[str, Any]) -> str:
    """FINDINGS.md: the orderings with their intervals, then whether the policies act."""
    from copper_probe.training.evaluate import format_table

    lines = ["# copper-probe demo: does the paper's effect appear at this scale?", "",
             f"Five Copper-Policy variants trained here on simulated data ({summary['training']}), measured on "
             f"{summary['episodes']} fresh episodes (scene seed {summary['seed']}; training used "
             f"{TRAINING_SCENE_SEED}). Differences are paired over the same episodes (temporal) or the same "
             "deterministic splits (geometry, probe), with Student-t 95% intervals. A claim *reproduces* only "
             "when its whole interval has the paper's sign; a negative or unresolved result is reported as such. "
             f"(The demo's probes search {len(DEMO_PROBE_ALPHAS)} strengths with {DEMO_PROBE_FOLDS} folds, as its "
             "probe tables state; `copper-probe report` uses PROTOCOL.md's 19 and 5.)",
             "", "| claim | difference | mean [95% CI] | verdict |", "|---|---|---|---|"]  # fmt: skip
    for c in checks:
        lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | {signed_interval(c['stats'])} | "
                     f"**{c['verdict']}** |")  # fmt: skip
    lines += ["", "The full tables, per-task values and plots: [report/REPORT.md](report/REPORT.md).", ""]
    if evaluation is not None:
        cfg = evaluation["config"]
        lines += ["## Do the trained policies act?", "",
                  "Measured by `copper-probe evaluate` when the variants were trained (see "
                  "`copper_probe/assets/variants/BUILD.md`): action-chunk MSE on held-out training-set episodes in "
                  "normalised units (references: predicting the mean, holding the current state), and closed-loop "
                  f"successes of {cfg['rollouts']} rollouts per task (10-step decoder, {cfg['execute']} actions "
                  f"executed per chunk, at most {cfg['max_frames']} frames, scene seed {cfg['scene_seed']}).",
                  "", "```", format_table(evaluation), "```", ""]  # fmt: skip
        lines += [_acting_summary(evaluation), ""]
        if evaluation.get("conditions") and len(evaluation["conditions"]) > 1:
            from copper_probe.reports.closed_loop import (
                CAVEAT,
                closed_loop_checks,
                closed_loop_markdown,
            )

            lines += ["## The paper's headline in closed loop", "",
                      "The same rollouts (same scene seeds) with every observation the policy sees perturbed "
                      "(PROTOCOL.md section 3's five image perturbations, by the function extraction applies) or "
                      "the world re-rendered (every camera moved 2 cm; lights dimmed and tinted), and `full` with "
                      "a subspace of z_t projected out in every decoded chunk (`evaluate --surgery`). Regenerate: "
                      f"`{evaluation.get('regenerate', 'python tools/closed_loop_study.py WORK_DIR')}`.", "",
                      closed_loop_markdown(evaluation), "![success per condition](closed_loop.png)", "",
                      "| claim | difference | mean [95% CI] | verdict |", "|---|---|---|---|"]  # fmt: skip
            for c in closed_loop_checks(evaluation):
                lines.append(f"| {c['claim']} | {c['difference']} (paper: {c['expect']} 0) | "
                             f"{signed_interval(c['stats'])} | **{_verdict(c['stats'], c['expect'])}** |")  # fmt: skip
            lines += ["", CAVEAT, ""]
    return "\n".join(lines)


def _acting_summary(evaluation: dict[str, Any]) -> str:
    """One honest sentence on whether the variants act, from the evaluation's numbers."""
    rows = evaluation["variants"]
    rates = {n: v["closed_loop"]["rate"] for n, v in rows.items() if "closed_loop" in v}
    below = [n for n, v in rows.items() if "chunk_error" in v
             and v["chunk_error"]["policy"]["mean"] < min(v["chunk_error"]["mean"]["mean"], v["chunk_error"]["hold_state"]["mean"])]
    scored = sum("chunk_error" in v for v in rows.values())
    text = (f"Open loop, {len(below)} of {scored} policies decode held-out chunks with less error than both "
            "references. ")  # fmt: skip
    if "state_only" in rates and "full" in rates:
        text += (f"The state-only reference (no image) completes {rates['state_only']:.0%} of its rollouts, "
                 f"`full` {rates['full']:.0%}: " + ("the tasks need vision, and `full` uses it. "
                 if rates["full"] - rates["state_only"] >= 0.3 else "`full` is not clearly above what the state "
                 "alone allows. "))  # fmt: skip
        rates = {n: r for n, r in rates.items() if n != "state_only"}
    if rates:
        best = max(rates.values())
        text += (f"Closed loop, the best variant completes {best:.0%} of its rollouts"
                 + (": at this scale the variants do **not** act reliably, so the representation findings above "
                    "describe policies that have learned the demonstrations' action statistics without mastering "
                    "the tasks." if best < 0.5 else "."))  # fmt: skip
    return text


def run_demo(out: str | os.PathLike[str], cfg: DemoConfig = DemoConfig(), *, variants: str | None = None,
             show_progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Simulate, extract every shipped variant, report, record; returns the summary (also ``demo.json``)."""
    from tqdm import tqdm

    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
    from copper_probe.data.sim.scene import LAYOUT_CAMERAS, TASKS
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.extractors.sampling import SamplingConfig
    from copper_probe.models.checkpoint import read_toolkit
    from copper_probe.reports.report import ReportConfig, build_report

    root = Path(out)
    _check_out(root)
    found = shipped_variants(variants)
    model = read_toolkit(found["full"]).config
    cams = [v.key.removeprefix("observation.images.") for v in model.views]
    layout = next(name for name, c in LAYOUT_CAMERAS.items() if list(c) == cams)
    sizes = tuple((c, v.height, v.width) for c, v in zip(cams, model.views, strict=True))
    stages = ["dataset", *(f"extract {n}" for n in found), "report", *(["recording"] if cfg.recording else [])]
    bar = tqdm(stages, desc="demo", unit="stage", disable=not show_progress)
    it = iter(bar)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / DEMO_MARKER, json.dumps({"status": "running", "config": asdict(cfg)}) + "\n")

    next(it)
    bar.set_postfix_str("simulate")
    ds = root / "dataset"
    sim = SimulateConfig(tuple(TASKS), cfg.episodes_per_task, layout=layout, seed=cfg.seed, frames=cfg.frames,
                         image_sizes=sizes, masks=True)  # fmt: skip
    sim_summary = write_simulated_dataset(ds, sim, overwrite=True, progress=False)
    exports: dict[str, Path] = {}
    opts = ExtractOptions(sampling=SamplingConfig(frames_per_episode=cfg.frames_per_episode,
                                                  attention_frames=cfg.attention_frames),
                          batch_size=cfg.batch_size)  # fmt: skip
    for name, ckpt in found.items():
        next(it)
        bar.set_postfix_str(name)
        exports[name] = root / "exports" / name
        extract_checkpoint(ckpt, [ds], exports[name], opts, overwrite=True)
    next(it)
    bar.set_postfix_str("diagnostics")
    report_dir = root / "report"
    eval_file = Path(found["full"]).parent / "evaluation.json"
    evaluation = json.loads(eval_file.read_text(encoding="utf-8")) if eval_file.is_file() else None
    rcfg = ReportConfig(baseline="full", seed=cfg.seed, overwrite=True, probe_alphas=DEMO_PROBE_ALPHAS,
                        probe_cv_folds=DEMO_PROBE_FOLDS, probe_max_iter=DEMO_PROBE_MAX_ITER,
                        patch_masking=cfg.patch_masking,
                        evaluation=str(eval_file) if evaluation and evaluation.get("conditions") else None)  # fmt: skip
    report = build_report([str(p) for p in exports.values()], report_dir, rcfg)
    recording = None
    if cfg.recording:
        next(it)
        bar.set_postfix_str("attention")
        recording = _record(exports, ds, root / "attention.rrd", cfg.episodes_per_task)
    bar.close()

    comparison = json.loads(Path(report["comparison"]).read_text(encoding="utf-8"))
    documents = {label: {c: json.loads(Path(p).read_text(encoding="utf-8")) for c, p in docs.items()}
                 for label, docs in report["documents"].items()}  # fmt: skip
    focus = json.loads(Path(report["focus"]).read_text(encoding="utf-8")) if report.get("focus") else None
    checks = paper_orderings(comparison, documents, focus)
    training = json.loads((found["full"] / "training.json").read_text(encoding="utf-8"))
    summary = {
        "status": "complete",
        "config": asdict(cfg),
        "seed": cfg.seed,
        "episodes": len(sim_summary["episodes"]),
        "expert_successes": sum(e["expert_success"] for e in sim_summary["episodes"]),
        "training": f"{training['train_config']['steps']} steps each, {training['parameters']:,} trainable parameters",
        "variants": {n: portable_path(p) for n, p in found.items()},
        "dataset": str(ds),
        "exports": {n: str(p) for n, p in exports.items()},
        "report": report["report"],
        "html": report["html"],
        "recording": recording,
        "orderings": checks,
    }
    findings = root / "FINDINGS.md"
    if evaluation is not None and evaluation.get("conditions"):
        from copper_probe.reports.closed_loop import closed_loop_plot

        closed_loop_plot(evaluation, root / "closed_loop.png")
    atomic_write_text(findings, findings_markdown(checks, evaluation, summary))
    summary["findings"] = str(findings)
    atomic_write_text(root / DEMO_MARKER, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary


def _record(exports: dict[str, Path], ds: Path, out: Path, per_task: int) -> str:
    """full beside no_future on the first episode of each task (the dataset is task-major), with the
    segmentation masks and the attention-focus series."""
    from copper_probe.data.masks import open_masks
    from copper_probe.extractors.attention import load_attention_export
    from copper_probe.diagnostics.focus import FocusConfig
    from copper_probe.viz.recording import (
        AttentionRecordingConfig,
        write_attention_recording,
    )

    names = ["full", "no_future"] if "no_future" in exports else ["full"]
    sources = [load_attention_export(exports[n]) for n in names]
    with_maps = [e for e in sorted(sources[0].episodes) if sources[0].attention_frames(e)]
    episodes = tuple(with_maps[::per_task])
    write_attention_recording(sources, out, AttentionRecordingConfig(episodes=episodes), datasets=[ds],
                              masks=[open_masks(ds / "masks")], focus=FocusConfig())  # fmt: skip
    return str(out)
