"""The focus document on small exports with known attention (copper_probe.diagnostics.focus)."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
import torch.nn.functional as F
from viz_fixtures import (
    CLASSES,
    write_attention_export,
    write_frames_dataset,
    write_masks,
)

from copper_probe.data.masks import open_masks
from copper_probe.diagnostics import focus as focus_diag
from copper_probe.diagnostics.focus import (
    FocusConfig,
    center_crop_box,
    crop,
    focus_document,
)
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import load_attention_export
from copper_probe.models.processor import resize_views


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("focusdoc")
    ds = write_frames_dataset(root / "ds", lengths=(7, 5))
    full = write_attention_export(root / "full", ds, attention={0: [0, 3, 6], 1: [0, 4]}, z_patch=0, v_patch=17)
    nofut = write_attention_export(root / "nofut", ds, attention={0: [0, 3, 6], 1: [0, 4]}, z_patch=22, v_patch=5,
                                   variant="no_future", mv_from_keys=False, seed=1)  # fmt: skip
    return {"ds": ds, "full": full, "nofut": nofut, "masks": write_masks(root / "masks")}


@pytest.mark.parametrize("size,target", [((20, 40), (20, 20)), ((40, 20), (10, 10)), ((30, 45), (16, 16))])
def test_center_crop_box_is_the_crop_of_resize_views(size, target):
    img = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(0))
    box = center_crop_box(*size, *target)
    cut = crop(img, box)
    assert tuple(cut.shape[-2:]) == box[2:]
    if box[2:] != target:
        cut = F.interpolate(cut, size=target, mode="bilinear", antialias=True, align_corners=False)
    assert torch.equal(resize_views(img, target, "center_crop"), cut)


def test_two_variants_closed_form_values(world):
    sources = [load_attention_export(world["full"]), load_attention_export(world["nofut"])]
    doc = focus_document(sources, FocusConfig(), masks=[open_masks(world["masks"])])
    assert list(doc["results"]) == ["full", "no_future"]
    obj = doc["results"]["full"]["cam_high"]["attention_z"]["manipulated_object"]
    # One-hot m^Z on the front view's patch 0: all of the view's mass on the 48x48 object block, in both
    # episodes, so sd = 0 and the 95% interval has zero width; the uniform map puts 2304 / 4096 there.
    assert obj["mass"] == {"mean": pytest.approx(1.0, abs=1e-12), "sd": pytest.approx(0.0, abs=1e-12),
                           "ci95": pytest.approx(0.0, abs=1e-11), "n": 2}  # fmt: skip
    assert obj["iou"]["mean"] == pytest.approx(410 / 2304, abs=1e-12)
    assert obj["baseline"]["mass"]["mean"] == pytest.approx(2304 / 4096, abs=1e-15)
    assert obj["mass_minus_baseline"]["mean"] == pytest.approx(1 - 2304 / 4096, abs=1e-12)
    assert obj["per_episode"]["episode"] == [0, 1] and obj["per_episode"]["frames"] == [3, 2]
    assert obj["frames"] == 5
    # The front view holds all of m^Z: its view share is 1, the wrists' 0 and their m^Z has no focus.
    assert doc["view_share"]["full"]["cam_high"]["attention_z"]["mean"] == pytest.approx(1.0)
    assert doc["frames"]["full"]["cam_left_wrist"]["attention_z"] == {"frames": 0, "frames_without_mass": 5}
    assert doc["results"]["full"]["cam_left_wrist"]["attention_z"]["gripper"]["mass"]["n"] == 0
    # no_future: m^Z one-hot on patch 22, the right wrist's bottom-left patch: most of the mass on the gripper
    # (the bottom half), the rest on the background, which together make up the view.
    wrist = doc["results"]["no_future"]["cam_right_wrist"]["attention_z"]
    grip, bg = wrist["gripper"], wrist["background"]
    assert grip["baseline"]["mass"]["mean"] == 0.5 and grip["mass_minus_baseline"]["mean"] > 0.3
    assert grip["mass"]["mean"] + bg["mass"]["mean"] == pytest.approx(1.0, abs=1e-12)
    assert grip["iou"]["mean"] > grip["baseline"]["iou"]["mean"]
    # A region that no frame shows (the target) has no values at all.
    assert doc["results"]["full"]["cam_high"]["attention_v"]["target"]["mass"] == {
        "mean": None, "sd": None, "ci95": None, "n": 0}  # fmt: skip
    json.dumps(doc, allow_nan=False)  # NaN-free
    table = focus_diag.text(doc)
    assert "no_future" in table and "1.000 ± 0.000" in table
    md = focus_diag.markdown(doc)
    assert md[0].startswith("## Attention focus (top 10% region") and md[4].startswith("| variant | map | view |")


def test_without_the_dataset_the_layout_gives_the_sizes(world, tmp_path):
    src = load_attention_export(world["full"])
    doc = focus_document([src], FocusConfig(episodes=(0,)), masks=[open_masks(world["masks"])],
                         datasets=[tmp_path / "gone"])  # fmt: skip
    assert doc["results"]["full"]["cam_high"]["attention_z"]["manipulated_object"]["mass"]["n"] == 1


def test_errors(world, tmp_path):
    src = load_attention_export(world["full"])
    masks = [open_masks(world["masks"])]
    # Episode 1000000 is episode 0 of the extraction's second dataset, which has no mask folder.
    second = dataclasses.replace(src, episodes=(1_000_000,), frames={1_000_000: src.frames[0]},
                                 attention={1_000_000: src.attention[0]})  # fmt: skip
    with pytest.raises(UserInputError, match="episode 1000000 comes from dataset 1 .* 1 mask folder"):
        focus_document([second], FocusConfig(), masks=masks)
    other = tmp_path / "other"
    write_masks(other)
    (other / "info.json").write_text(json.dumps({"classes": [*CLASSES, "table"]}))
    with pytest.raises(UserInputError, match="names classes .* another"):
        focus_document([src, src], FocusConfig(), masks=[*masks, open_masks(other)])
    with pytest.raises(UserInputError, match="holds no attention"):
        focus_document([load_attention_export(write_attention_export(tmp_path / "bare", world["ds"], attention={}))],
                       FocusConfig(), masks=masks)  # fmt: skip
    short = tmp_path / "short"
    write_masks(short, lengths=(3, 5))
    with pytest.raises(UserInputError, match="has 3 frames but the episode has 7"):
        focus_document([src], FocusConfig(), masks=[open_masks(short)])
    with pytest.raises(UserInputError, match="names an episode twice"):
        FocusConfig(episodes=(0, 0))
