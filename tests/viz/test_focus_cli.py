"""``copper-probe focus`` end to end: a simulated dataset with masks, a tiny checkpoint, its export."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from copper_probe.cli import main
from copper_probe.extractors.attention import load_attention_export

pytestmark = pytest.mark.slow  # one simulation and one tiny extraction: about 10 s on the 2-core CI machine

VIEWS = ("cam_high", "cam_left_wrist", "cam_right_wrist")
SIZES = {"cam_high": (32, 48), "cam_left_wrist": (16, 32), "cam_right_wrist": (16, 32)}
CLASSES = ("background", "manipulated_object", "target", "gripper")
REGIONS = (*CLASSES, "task_relevant")
STAT_KEYS = {"mean", "sd", "ci95", "n"}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.extractors.sampling import SamplingConfig
    from copper_probe.models.checkpoint import read_checkpoint, resolve_config
    from copper_probe.models.text_encoder import save_text_embeddings
    from copper_probe.training.init import init_checkpoint

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("focus")
    env = pytest.MonkeyPatch()
    env.setenv("COPPER_PROBE_CACHE", str(tmp / "cache"))
    sim = SimulateConfig(tasks=("lift_cube", "stack_red_on_blue"), episodes_per_task=2, frames=34, masks=True,
                         image_sizes=tuple((c, h, w) for c, (h, w) in SIZES.items()))  # fmt: skip
    ds = tmp / "ds"
    write_simulated_dataset(ds, sim, video=False, progress=False)
    ckpt = init_checkpoint("tiny-robotwin", tmp / "ckpt", seed=3, dataset=ds)
    cfg = resolve_config(read_checkpoint(ckpt))
    tasks = ["lift the cube", "stack the red block on the blue block"]
    emb = torch.randn(len(tasks), cfg.text_max_tokens, cfg.text_dim, generator=torch.Generator().manual_seed(0))
    text = save_text_embeddings(tmp / "text.safetensors", tasks, emb,
                                torch.ones(len(tasks), cfg.text_max_tokens, dtype=torch.bool))  # fmt: skip
    opts = ExtractOptions(text_embeddings=str(text), sampling=SamplingConfig(frames_per_episode=2),
                          perturbations=("blur",))  # fmt: skip
    export = extract_checkpoint(ckpt, [ds], tmp / "export", opts)["out"]
    yield {"ds": ds, "ckpt": ckpt, "text": text, "export": export, "tmp": tmp}
    env.undo()
    torch.set_num_threads(threads)


def _run(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["focus", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_document_structure_ranges_and_the_area_share_baseline(world, tmp_path, capsys):
    out = tmp_path / "focus.json"
    rc, text, err = _run(capsys, str(world["export"]), "--masks", str(world["ds"] / "masks"), "--json", str(out))
    assert rc == 0, err
    assert "Attention focus — top 10% region" in text and "task_relevant" in text
    doc = json.loads(out.read_text())
    assert doc["command"] == "focus" and doc["q"] == 10.0 and doc["seed"] is None
    assert doc["settings"]["regions"]["task_relevant"] == ["manipulated_object", "target", "gripper"]
    assert doc["inputs"][0]["checkpoint"]["content_hash"] and doc["masks"][0]["classes"] == list(CLASSES)
    assert list(doc["results"]) == ["full"]
    src = load_attention_export(world["export"])
    assert src.episodes == (0, 1, 2, 3) and doc["settings"]["episodes"]["full"] == [0, 1, 2, 3]
    res = doc["results"]["full"]
    assert list(res) == list(VIEWS)
    for view in VIEWS:
        assert list(res[view]) == ["attention_z", "attention_v"]
        for kind in ("attention_z", "attention_v"):
            assert list(res[view][kind]) == list(REGIONS)
            for region, e in res[view][kind].items():
                stats = [e["mass"], e["iou"], e["baseline"]["mass"], e["baseline"]["iou"]]
                for s in stats:
                    assert set(s) == STAT_KEYS and s["n"] == e["mass"]["n"]
                    if s["n"]:
                        assert 0.0 <= s["mean"] <= 1.0
                for key in ("mass", "iou", "baseline_mass", "baseline_iou"):
                    assert all(0.0 <= x <= 1.0 for x in e["per_episode"][key])
            share = doc["view_share"]["full"][view][kind]
            assert set(share) == STAT_KEYS and 0.0 < share["mean"] < 1.0
        # The random-map baseline of the mass is the mask's area share, computed here from the files.
        for region, ids in (("gripper", [3]), ("task_relevant", [1, 2, 3]), ("target", [2])):
            per_episode = []
            for e in src.episodes:
                with np.load(world["ds"] / "masks" / f"episode_{e:06d}" / f"{view}.npz") as npz:
                    masks = npz["mask"][src.attention_frames(e)]  # (6, H, W)
                assert masks.shape[1:] == SIZES[view]
                shares = [np.isin(m, ids).mean() for m in masks if np.isin(m, ids).any()]
                if shares:
                    per_episode.append(float(np.mean(shares)))
            got = res[view]["attention_z"][region]["baseline"]["mass"]
            assert got["n"] == len(per_episode)
            if per_episode:
                assert got["mean"] == pytest.approx(float(np.mean(per_episode)), abs=1e-12)
                assert res[view]["attention_v"][region]["baseline"]["mass"]["mean"] == got["mean"]
    # Only the stacking episodes (2, 3) have a target; lifting the cube has none.
    assert res["cam_high"]["attention_z"]["target"]["per_episode"]["episode"] == [2, 3]
    # An untrained model's m^Z is nearly uniform over a view: its mass is near the area share.
    rel = res["cam_high"]["attention_z"]["task_relevant"]
    assert abs(rel["mass"]["mean"] - rel["baseline"]["mass"]["mean"]) < 0.05


def test_defaults_repeat_bytes_and_q(world, tmp_path, capsys):
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    assert _run(capsys, str(world["export"]), "--masks", str(world["ds"] / "masks"), "--json", str(a))[0] == 0
    # Without --masks: DS/masks of the dataset the export records.
    assert _run(capsys, str(world["export"]), "--json", str(b))[0] == 0
    assert a.read_bytes() == b.read_bytes()
    rc, _, err = _run(capsys, str(world["export"]), "--q", "50", "--episodes", "2,3", "--json", str(c))
    assert rc == 0, err
    doc = json.loads(c.read_text())
    assert doc["q"] == 50.0 and doc["settings"]["episodes"]["full"] == [2, 3]
    bg = doc["results"]["full"]["cam_high"]["attention_z"]["background"]
    assert bg["mass"]["n"] == 2 and 0.0 <= bg["iou"]["mean"] <= 1.0
    rc, text, _ = _run(capsys, str(world["export"]), "--json", "-")
    assert rc == 0 and json.loads(text)["command"] == "focus"


def test_straight_from_the_checkpoint(world, capsys):
    rc, text, err = _run(capsys, str(world["ckpt"]), "--dataset", str(world["ds"]), "--text-embeddings",
                         str(world["text"]), "--frames-per-episode", "2", "--perturbations", "blur", "--threads", "1",
                         "--json", "-")  # fmt: skip
    assert rc == 0, err
    doc = json.loads(text)
    direct = json.loads(_run(capsys, str(world["export"]), "--json", "-")[1])
    assert doc["results"] == direct["results"]  # the same extraction settings give the same frames and maps


def test_bad_masks_and_arguments(world, tmp_path, capsys):
    masks = tmp_path / "masks"
    shutil.copytree(world["ds"] / "masks", masks)
    (masks / "episode_000001" / "cam_left_wrist.npz").unlink()
    rc, _, err = _run(capsys, str(world["export"]), "--masks", str(masks))
    assert rc == 2 and err.count("\n") == 1
    assert "no mask for episode 1 camera observation.images.cam_left_wrist" in err
    np.savez(masks / "episode_000001" / "cam_left_wrist.npz", mask=np.zeros((34, 8, 16), np.uint8))
    rc, _, err = _run(capsys, str(world["export"]), "--masks", str(masks))
    assert rc == 2 and err.count("\n") == 1
    assert "is 8x16 but camera observation.images.cam_left_wrist frames are 16x32" in err
    rc, _, err = _run(capsys, str(world["export"]), "--relevant", "cup")
    assert rc == 2 and "unknown mask class 'cup'" in err
    rc, _, err = _run(capsys, str(world["export"]), "--q", "0")
    assert rc == 2 and "--q: expected a percentage of the view's pixels in (0, 100]" in err
    rc, _, err = _run(capsys, str(world["export"]), "--episodes", "9")
    assert rc == 2 and "episode 9 has no attention" in err
    rc, _, err = _run(capsys, str(world["export"]), "--masks", str(tmp_path / "none"))
    assert rc == 2 and "does not exist" in err
    out = tmp_path / "never.json"
    assert _run(capsys, str(world["export"]), "--masks", str(masks), "--json", str(out))[0] == 2
    assert not out.exists()
