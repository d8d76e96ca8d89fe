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
from copper_probe.data.masks import open_masks
from copper_probe.data.sim.generate import (
    SimulateConfig,
    world_settings,
    write_simulated_dataset,
)
from copper_probe.data.sim.scene import LAYOUT_CAMERAS, TASKS
from copper_probe.diagnostics.focus import FocusConfig
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import load_attention_export
from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
from copper_probe.extractors.sampling import SamplingConfig
from copper_probe.models.checkpoint import read_toolkit
from copper_probe.models.shipped import portable_path
from copper_probe.reports.closed_loop import closed_loop_plot
from copper_probe.reports.findings import findings_markdown, paper_orderings
from copper_probe.reports.report import ReportConfig
from copper_probe.viz.recording import (
    AttentionRecordingConfig,
    write_attention_recording,
)
from copper_probe.workflows.report import run_report

logger = logging.getLogger(__name__)

VARIANT_ORDER = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world")  # state_only sees no image: not analysed
DEMO_MARKER = "demo.json"
TRAINING_SCENE_SEED = 7  # base seed of the shipped variants' training dataset (BUILD.md)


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


def training_world(variant: Path) -> dict[str, Any]:
    """The world (blue size, arm start, push mark, finger width) that ``variant`` was trained in, from its
    training.json's dataset recipe, so that the demo's dataset comes from the world the variants know."""
    record = json.loads((Path(variant) / "training.json").read_text(encoding="utf-8"))
    recipe = (record.get("dataset") or {}).get("recipe") or {}
    return world_settings(recipe.get("simulate"))


def run_demo(out: str | os.PathLike[str], cfg: DemoConfig = DemoConfig(), *, variants: str | None = None,
             show_progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Simulate, extract every shipped variant, report, record; returns the summary (also ``demo.json``)."""
    from tqdm import tqdm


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
                         image_sizes=sizes, masks=True, **training_world(found["full"]))  # fmt: skip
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
    # The probes search PROTOCOL.md's grid (ReportConfig's defaults: 19 strengths, 5 grouped folds, the path solver).
    rcfg = ReportConfig(baseline="full", seed=cfg.seed, overwrite=True, patch_masking=cfg.patch_masking,
                        evaluation=str(eval_file) if evaluation and evaluation.get("conditions") else None)  # fmt: skip
    report = run_report([str(p) for p in exports.values()], report_dir, rcfg)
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
        "training": f"{training['train_config']['steps']} steps each; `full` has {training['parameters']:,} trainable "
                    "parameters",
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
        closed_loop_plot(evaluation, root / "closed_loop.png")
    atomic_write_text(findings, findings_markdown(checks, evaluation, summary, training_seed=TRAINING_SCENE_SEED,
                                                  probe_grid=(len(rcfg.probe_alphas), rcfg.probe_cv_folds)))
    summary["findings"] = str(findings)
    atomic_write_text(root / DEMO_MARKER, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary


def _record(exports: dict[str, Path], ds: Path, out: Path, per_task: int) -> str:
    """full beside no_future on the first episode of each task (the dataset is task-major), with the
    segmentation masks and the attention-focus series."""

    names = ["full", "no_future"] if "no_future" in exports else ["full"]
    sources = [load_attention_export(exports[n]) for n in names]
    with_maps = [e for e in sorted(sources[0].episodes) if sources[0].attention_frames(e)]
    episodes = tuple(with_maps[::per_task])
    write_attention_recording(sources, out, AttentionRecordingConfig(episodes=episodes), datasets=[ds],
                              masks=[open_masks(ds / "masks")], focus=FocusConfig())  # fmt: skip
    return str(out)
