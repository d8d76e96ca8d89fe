"""The report's similarity, attention-focus and patch-masking sections equal the functions called directly."""

from __future__ import annotations

import json

import pytest
import torch
from reportmakers import (
    FAST,
    one_torch_thread,  # noqa: F401  (autouse)
    variant_file,
)

from copper_probe.diagnostics.similarity import shared_frame_tables
from copper_probe.errors import UserInputError
from copper_probe.io import load_representations
from copper_probe.metrics.similarity import table_similarity
from copper_probe.reports.report import ReportConfig, build_report, subset_table
from copper_probe.workflows.report import run_report


def _report(tmp_path, inputs, cfg=FAST, name="r"):
    result = run_report(inputs, tmp_path / name, cfg)
    comp = json.loads((tmp_path / name / "comparison.json").read_text())
    return result, comp, (tmp_path / name / "REPORT.md").read_text()


def test_similarity_section_is_table_similarity_of_each_variant_against_the_baseline(tmp_path):
    a, b = variant_file(tmp_path, "shaped"), variant_file(tmp_path, "unshaped")
    result, comp, md = _report(tmp_path, [a, b])
    sim = comp["similarity"]
    assert sim["baseline"] == "shaped" and list(sim["results"]) == ["unshaped"] and sim["not_computed"] == {}
    ta, tb = load_representations(a), load_representations(b)
    for rep in ("z", "v"):
        assert sim["results"]["unshaped"][rep] == json.loads(json.dumps(table_similarity(tb, ta, rep)))
    z = sim["results"]["unshaped"]["z"]
    assert z["frames"] == ta.num_rows and 0.0 <= z["cka"] <= 1.0 and 0.0 <= z["procrustes"] <= 2.0
    assert "## Representation similarity to shaped (on the shared frames)" in md
    assert (f"| unshaped vs shaped | z | {z['frames']} | {z['dims'][0]} / {z['dims'][1]} | {z['cka']:.4f} | "
            f"{z['cka_debiased']:.4f} | {z['procrustes']:.4f} |") in md
    assert result["focus"] is None and result["masking"] is None  # feature files: no attention, no checkpoint
    assert comp["files"]["focus"] is None and comp["files"]["masking"] is None


def test_identical_inputs_are_similar_exactly_and_shared_frames_are_used(tmp_path):
    f = variant_file(tmp_path, "shaped")
    _, comp, _ = _report(tmp_path, [f, f], name="same")
    z = comp["similarity"]["results"]["shaped-2"]["z"]
    assert z["cka"] == pytest.approx(1.0, abs=1e-12) and z["procrustes"] == pytest.approx(0.0, abs=1e-9)
    part = variant_file(tmp_path, "unshaped", episodes=[0, 1, 2, 5])
    _, comp, _ = _report(tmp_path, [f, part], name="part")
    full, sub = load_representations(f), load_representations(part)
    expected = table_similarity(sub, subset_table(full, [0, 1, 2, 5]), "v")
    got = comp["similarity"]["results"]["unshaped"]["v"]
    assert got["frames"] == sub.num_rows and got["cka"] == pytest.approx(expected["cka"], rel=1e-12)
    assert got["procrustes"] == pytest.approx(expected["procrustes"], rel=1e-12)
    a, b = shared_frame_tables(sub, full)
    assert torch.equal(a.frame, b.frame) and torch.equal(a.episode, b.episode) and a.num_rows == sub.num_rows


def test_similarity_can_be_turned_off_and_patch_masking_needs_a_checkpoint(tmp_path):
    a, b = variant_file(tmp_path, "shaped"), variant_file(tmp_path, "unshaped")
    cfg = ReportConfig(n_splits=3, random_draws=2, probes=False, similarity=False)
    _, comp, md = _report(tmp_path, [a, b], cfg)
    assert comp["similarity"] is None and "Representation similarity" not in md
    cfg = ReportConfig(n_splits=3, random_draws=2, probes=False, patch_masking=True)
    with pytest.raises(UserInputError, match=r"--patch-masking runs each input's checkpoint, but .*shaped.npz records "
                                             "none"):  # fmt: skip
        run_report([a, b], tmp_path / "masked", cfg)
    assert not (tmp_path / "masked").exists()
    # Rendering alone cannot rerun checkpoints: the report needs the workflow's runner for patch masking.
    with pytest.raises(TypeError, match="patch_masking runner"):
        build_report([a, b], tmp_path / "masked", cfg)


# ---------------------------------------------------------------------- exports of trained checkpoints
SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.extractors.sampling import SamplingConfig
    from copper_probe.training.trainer import TrainConfig, train

    tmp = tmp_path_factory.mktemp("measures")
    env = pytest.MonkeyPatch()
    env.setenv("COPPER_PROBE_CACHE", str(tmp / "cache"))
    ds = tmp / "ds"
    write_simulated_dataset(ds, SimulateConfig(("lift_cube", "touch_green"), 2, seed=5, frames=36, image_sizes=SIZES,
                                               masks=True), video=False, progress=False)  # fmt: skip
    sampling = SamplingConfig(frames_per_episode=3, attention_frames=2)
    out = {"ds": ds, "tmp": tmp, "sampling": sampling}
    for variant in ("full", "no_future"):
        train(ds, tmp / variant, TrainConfig(variant=variant, steps=2, batch_size=4, checkpoint_every=2, log_every=2,
                                             holdout_per_task=1, warmup=1))  # fmt: skip
        opts = ExtractOptions(sampling=sampling, perturbations=("blur", "illumination"))
        out[f"{variant}_export"] = extract_checkpoint(tmp / variant, [ds], tmp / f"{variant}-export", opts)["out"]
        out[variant] = tmp / variant
    yield out
    env.undo()


@pytest.mark.slow  # two tiny trainings and extractions, then a report with patch masking: about 15 s
def test_focus_and_patch_masking_sections_equal_the_direct_calls(exported, tmp_path):
    from copper_probe.diagnostics import focus as focus_diag
    from copper_probe.diagnostics import masking as masking_diag
    from copper_probe.diagnostics.focus import focus_document
    from copper_probe.diagnostics.masking import mask_patches_document
    from copper_probe.extractors.attention import load_attention_export
    from copper_probe.extractors.masking import MaskingConfig

    exports = [exported["full_export"], exported["no_future_export"]]
    cfg = ReportConfig(n_splits=2, random_draws=1, probes=False, rank=2, patch_masking=True)
    result, comp, md = _report(tmp_path, exports, cfg)
    assert comp["files"]["focus"] == "focus.json" and comp["files"]["masking"] == "masking.json"
    # Attention focus: the document of focus_document on the two exports, masks from DS/masks.
    focus = json.loads((tmp_path / "r" / "focus.json").read_text())
    sources = [load_attention_export(e) for e in exports]
    direct = json.loads(json.dumps(focus_document(sources)))
    assert focus == direct and list(focus["results"]) == ["full", "no_future"]
    assert "\n".join(focus_diag.markdown(direct)) in md
    # Patch masking: mask_patches_document on the recorded checkpoints with the exports' sampling.
    masking = json.loads((tmp_path / "r" / "masking.json").read_text())
    direct = json.loads(json.dumps(mask_patches_document(
        [exported["full"], exported["no_future"]], [exported["ds"]], MaskingConfig(sampling=exported["sampling"]),
        names=["full", "no_future"])))  # fmt: skip
    assert masking["results"] == direct["results"] and masking["settings"] == direct["settings"]
    assert [i["episodes"] for i in masking["inputs"]] == [[0, 1, 2, 3]] * 2
    assert "\n".join(masking_diag.markdown(direct)) in md
    # Similarity of no_future to full on the shared frames.
    sim = comp["similarity"]["results"]["no_future"]
    ta, tb = load_representations(exports[1]), load_representations(exports[0])
    assert sim["z"] == json.loads(json.dumps(table_similarity(ta, tb, "z")))
    for heading in ("## Attention focus", "## Patch masking", "## Representation similarity to full"):
        assert heading in md
    assert (tmp_path / "r" / "REPORT.html").read_text().count("<table>") > 10


@pytest.mark.slow
def test_without_masks_or_patch_masking_the_sections_are_left_out(exported, tmp_path):
    import shutil

    from copper_probe.io.export import read_manifest

    # An export whose recorded dataset has no masks folder: no focus, and the notes say why.
    ds = tmp_path / "ds"
    shutil.copytree(exported["ds"], ds, ignore=shutil.ignore_patterns("masks"))
    export = tmp_path / "export"
    shutil.copytree(exported["full_export"], export)
    manifest = read_manifest(export)
    assert manifest["provenance"]["dataset"][0]["path"]
    text = (export / "manifest.json").read_text().replace(str(exported["ds"]), str(ds))
    (export / "manifest.json").write_text(text)
    cfg = ReportConfig(n_splits=2, random_draws=1, probes=False, rank=2)
    result, comp, md = _report(tmp_path, [export], cfg)
    assert result["focus"] is None and result["masking"] is None and comp["similarity"] is None
    assert any("no mask folder at" in n and "pass --masks DIR" in n for n in comp["notes"])
    assert "## Attention focus" not in md and "## Patch masking" not in md
    # --masks names the folder instead.
    cfg = ReportConfig(n_splits=2, random_draws=1, probes=False, rank=2, masks=(str(exported["ds"] / "masks"),))
    result, _, md = _report(tmp_path, [export], cfg, name="with-masks")
    assert result["focus"] is not None and "## Attention focus" in md
