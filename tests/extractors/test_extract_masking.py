"""``copper-probe mask-patches`` on a simulated dataset with masks and tiny trained checkpoints."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from copper_probe.cli import main
from copper_probe.diagnostics.masking import mask_patches_document
from copper_probe.errors import UserInputError
from copper_probe.extractors.masking import MaskingConfig, mask_patches, open_mask_sets
from copper_probe.extractors.sampling import SamplingConfig

pytestmark = pytest.mark.slow  # one simulation and three tiny trainings: about 12 s on the 2-core CI machine

SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))
SAMPLING = SamplingConfig(episodes_per_task=1, frames_per_episode=2, attention_frames=0)
FAST = MaskingConfig(sampling=SAMPLING)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
    from copper_probe.training.trainer import TrainConfig, train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("masking")
    env = pytest.MonkeyPatch()
    env.setenv("COPPER_PROBE_CACHE", str(tmp / "cache"))
    ds = tmp / "ds"
    sim = SimulateConfig(("lift_cube", "touch_green"), 2, seed=5, frames=36, image_sizes=SIZES, masks=True)
    write_simulated_dataset(ds, sim, video=False, progress=False)
    ckpts = {}
    for variant in ("full", "no_vision", "no_world"):
        tcfg = TrainConfig(variant=variant, steps=2, batch_size=4, checkpoint_every=2, log_every=2,
                           holdout_per_task=1, warmup=1)  # fmt: skip
        train(ds, tmp / variant, tcfg)
        ckpts[variant] = tmp / variant
    yield {"ds": ds, "tmp": tmp, **ckpts}
    env.undo()
    torch.set_num_threads(threads)


def _opened(world):
    from copper_probe.data.lerobot import open_dataset

    ds = [open_dataset(world["ds"])]
    masks = open_mask_sets([world["ds"]], None)
    return ds, masks


def _run(capsys, *args) -> tuple[int, str, str]:
    rc = main(["mask-patches", *(str(a) for a in args)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_reports_each_variant_with_the_channels_it_has(world, tmp_path, capsys):
    out = tmp_path / "m.json"
    rc, printed, err = _run(capsys, world["full"], world["no_vision"], world["no_world"], "--dataset", world["ds"],
                            "--episodes-per-task", 1, "--frames-per-episode", 2, "--json", out)  # fmt: skip
    assert rc == 0, err
    assert "Patch masking" in printed and "manipulated_object" in printed
    doc = json.loads(out.read_text())
    assert doc["command"] == "mask-patches" and list(doc["results"]) == ["full", "no_vision", "no_world"]
    assert doc["settings"]["fill"] == "median" and doc["settings"]["dilate_px"] == 2
    assert doc["settings"]["regions"] == {"manipulated_object": ["manipulated_object"], "gripper": ["gripper"],
                                          "background": ["background"]}  # fmt: skip
    channels = {i["name"]: i["channels"] for i in doc["inputs"]}
    assert channels == {"full": ["z", "v", "action"], "no_vision": ["z", "action"], "no_world": ["v", "action"]}
    for inp in doc["inputs"]:
        assert inp["decoder_steps"] == 10 and inp["episodes"] == [0, 2]  # one episode per task, seed 0
    for name, regions in doc["results"].items():
        for region, e in regions.items():
            assert e["status"] == "measured", (name, region)
            assert {c for c in ("z", "v", "action") if c in e} == set(channels[name])
            assert set(e["control"]) == set(channels[name]) == set(e["minus_control"])
            n = e["episodes"]
            assert e["action"]["mse"]["n"] == n and len(e["per_episode"]["episode"]) == n
            assert e["frames"] + e["frames_absent"] == 2 * 2
            for c in channels[name]:
                if c != "action":
                    assert 0.0 <= e[c]["normalized_l2"]["mean"] and -1.0 <= e[c]["cosine"]["mean"] <= 1.0 + 1e-9
    # The background fills almost every view; removing it moves z.
    bg = doc["results"]["full"]["background"]
    assert bg["area"]["mean"] > 0.5 and bg["z"]["normalized_l2"]["mean"] > 0.0


def test_the_clean_frames_are_the_frames_extraction_records(world):
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.io import load_export

    ds, masks = _opened(world)
    regions = {"gripper": (3,)}
    record, _, episodes = mask_patches(world["full"], ds, masks, regions, FAST)
    export = extract_checkpoint(world["full"], [world["ds"]], world["tmp"] / "export",
                                ExtractOptions(sampling=SAMPLING, perturbations=("blur",)))["out"]  # fmt: skip
    table = load_export(export)
    sampled = table.perturbed.row.unique()
    assert record["episodes"] == sorted(set(table.episode.tolist()))
    for e in episodes:
        rows = sampled[table.episode[sampled] == e.episode]
        assert table.frame[rows].tolist() == list(e.frames)
        for rep in ("z", "v"):
            torch.testing.assert_close(e.clean[rep], table.reps[rep][rows], atol=1e-5, rtol=1e-5)
        assert tuple(e.clean["action"].shape) == (len(e.frames), *table.action.shape[1:])  # the chunk's shape


def test_unchanged_frames_move_nothing_exactly(world, monkeypatch):
    import copper_probe.extractors.masking as masking

    # Removal that puts back each pixel's own colour: the masked batches are the clean ones, bit for bit.
    monkeypatch.setattr(masking, "inpaint", lambda image, region, *a, **k: image.clone())
    doc = mask_patches_document([world["full"]], [world["ds"]], FAST)
    for region, e in doc["results"]["full"].items():
        for kind in (e, e["control"]):
            assert kind["z"]["normalized_l2"]["mean"] == 0.0 and kind["v"]["normalized_l2"]["mean"] == 0.0
            assert kind["z"]["cosine"]["mean"] == pytest.approx(1.0, abs=1e-12)
            assert kind["action"]["mse"]["mean"] == 0.0, region


def test_a_model_that_ignores_pixels_moves_nothing(world, monkeypatch):
    from copper_probe.extractors.copper import CopperEncoder

    def blind(self, images):
        n = next(iter(images.values())).shape[0]
        return [torch.zeros(n, 3, v.height, v.width) for v in self.cfg.views]

    monkeypatch.setattr(CopperEncoder, "_views", blind)
    doc = mask_patches_document([world["no_world"]], [world["ds"]], FAST)
    for e in doc["results"]["no_world"].values():
        assert e["v"]["normalized_l2"]["mean"] == 0.0 and e["action"]["mse"]["mean"] == 0.0
        assert e["minus_control"]["action"]["mse"]["mean"] == 0.0


def test_control_blocks_have_the_dilated_region_area(world):
    from copper_probe.metrics.masking import dilate

    doc = mask_patches_document([world["full"]], [world["ds"]], FAST)
    ds, (masks,) = _opened(world)
    cams = doc["inputs"][0]["cameras"]
    ids = {"manipulated_object": 1, "gripper": 3, "background": 0}
    checked = 0
    for region, e in doc["results"]["full"].items():
        assert doc["seed"] == 0 and e["control_patches"]
        for episode, frame, view, top, left, rows, cols, area in e["control_patches"]:
            m = masks.load(episode, cams[view])[frame] == ids[region]
            assert int(dilate(m, 2).sum()) == area and rows * cols >= area > 0
            h, w = m.shape
            assert 0 <= top <= h - rows and 0 <= left <= w - cols
            checked += 1
    assert checked >= 6
    # Same inputs and seeds: the same bytes.
    again = mask_patches_document([world["full"]], [world["ds"]], FAST)
    assert json.dumps(again, sort_keys=True) == json.dumps(doc, sort_keys=True)


def _copy_masks(world, dest: Path, edit) -> Path:
    shutil.copytree(world["ds"] / "masks", dest)
    for f in sorted(dest.glob("episode_*/*.npz")):
        with np.load(f) as z:
            m = z["mask"]
        np.savez(f, mask=edit(m))
    return dest


def test_an_empty_class_is_reported_absent(world, tmp_path, capsys):
    masks = _copy_masks(world, tmp_path / "masks", lambda m: np.where(m == 2, 0, m).astype(np.uint8))
    cfg = MaskingConfig(sampling=SAMPLING, regions=("target", "gripper"), control=False)
    doc = mask_patches_document([world["no_vision"]], [world["ds"]], cfg, masks=[masks])
    target = doc["results"]["no_vision"]["target"]
    assert target["status"] == "absent" and target["episodes"] == 0 and target["frames"] == 0
    assert target["frames_absent"] == 4 and "z" not in target and "control" not in target
    assert doc["results"]["no_vision"]["gripper"]["status"] == "measured"
    rc, printed, _ = _run(capsys, world["no_vision"], "--dataset", world["ds"], "--masks", masks, "--regions",
                          "target", "--episodes-per-task", 1, "--frames-per-episode", 2, "--no-control")  # fmt: skip
    assert rc == 0 and "absent: no pixel in any sampled frame" in printed


def test_bad_masks_and_arguments(world, tmp_path, capsys):
    with pytest.raises(UserInputError, match=r"mask folder .*nope does not exist"):
        mask_patches_document([world["full"]], [world["ds"]], FAST, masks=[tmp_path / "nope"])
    small = _copy_masks(world, tmp_path / "small", lambda m: np.ascontiguousarray(m[:, ::2, ::2]))
    with pytest.raises(UserInputError, match=r"is 32x40 but camera observation.images.cam_high frames are 64x80"):
        mask_patches_document([world["full"]], [world["ds"]], FAST, masks=[small])
    with pytest.raises(UserInputError, match=r"unknown region 'cup': expected names among background, "):
        mask_patches_document([world["full"]], [world["ds"]], MaskingConfig(sampling=SAMPLING, regions=("cup",)))
    with pytest.raises(UserInputError, match=r"2 mask folder\(s\) for 1 dataset\(s\)"):
        mask_patches_document([world["full"]], [world["ds"]], FAST, masks=[small, small])
    with pytest.raises(UserInputError, match="MaskingConfig.dilate: expected an integer number of pixels >= 0"):
        MaskingConfig(dilate=-1)
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv, match in (
        (["--masks", tmp_path / "nope"], "does not exist"),
        (["--regions", "cup"], "unknown region 'cup'"),
        (["--fill", "grey"], "invalid choice: 'grey'"),
        (["--frames-per-episode", 0], "--frames-per-episode must be >= 1"),
    ):
        rc, out, err = _run(capsys, world["full"], "--dataset", world["ds"], "--json", tmp_path / "x.json", *argv)
        assert rc == 2 and out == "" and err.count("\n") == 1 and match in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written
