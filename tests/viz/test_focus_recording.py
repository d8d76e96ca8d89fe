"""Attention focus in the Rerun recording (``copper-probe attention --masks``), read back with RrdReader."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rerun.chunk import RrdReader
from viz_fixtures import (
    CLASSES,
    write_attention_export,
    write_frames_dataset,
    write_masks,
)

from copper_probe.cli import main
from copper_probe.data.masks import open_masks
from copper_probe.extractors.attention import load_attention_export
from copper_probe.viz.recording import (
    AttentionRecordingConfig,
    write_attention_recording,
)

VIEWS = {"cam_high": (64, 64), "cam_left_wrist": (32, 32), "cam_right_wrist": (32, 32)}


@pytest.fixture(autouse=True)
def _private_home(tmp_path, monkeypatch):
    for var in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(tmp_path / "home"))
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("focusrec")
    ds = write_frames_dataset(root / "ds", lengths=(7, 5))
    full = write_attention_export(root / "full", ds, attention={0: list(range(7))}, z_patch=0, v_patch=17)
    return {"ds": ds, "full": full, "masks": write_masks(root / "masks")}


def _rows(path) -> dict[str, list]:
    """Entity -> its rows' (frame, first value) pairs, for Scalars and SegmentationImage entities."""
    out: dict[str, list] = {}
    for ch in RrdReader(path).store().stream().to_chunks():
        rb = ch.to_record_batch()
        names = rb.schema.names
        value = next((n for n in names if n in ("Scalars:scalars", "SegmentationImage:buffer")), None)
        if value is None or "frame" not in names:
            continue
        frames = rb.column("frame").to_pylist()
        values = rb.column(value).to_pylist()
        out.setdefault(ch.entity_path, []).extend(zip(frames, values, strict=True))
    return {k: sorted(v, key=lambda r: r[0]) for k, v in out.items()}


def test_focus_series_and_mask_overlay(world, tmp_path, capsys):
    out = tmp_path / "focus.rrd"
    rc = main(["attention", str(world["full"]), "--episodes", "0", "--out", str(out), "--masks", str(world["masks"]),
               "--json"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["focus"]["q"] == 10.0 and summary["focus"]["masks"][0]["classes"] == CLASSES
    rows = _rows(out)
    focus = [e for e in rows if "focus" in e]
    assert focus, "no focus entities in the recording"
    steps = [0, 1, 2, 4, 5, 6]
    # m^Z is one-hot on patch 0 (the front view's top-left 16x16 patch): the positive part of its bicubic
    # image lies within two patches of it, in the object's 48x48 block, so all of the view's mass is on the
    # object, and the top 10% (410 of 4096 pixels) lie inside it: IoU = 410 / 2304.
    mass = rows["/episode_0/full/cam_high/attention_z/focus/manipulated_object/mass"]
    iou = rows["/episode_0/full/cam_high/attention_z/focus/manipulated_object/iou"]
    assert [f for f, _ in mass] == steps and [f for f, _ in iou] == steps
    assert [v[0] for _, v in mass] == pytest.approx([1.0] * 6, abs=1e-12)
    assert [v[0] for _, v in iou] == pytest.approx([410 / 2304] * 6, abs=1e-12)
    assert [v[0] for _, v in rows["/episode_0/full/cam_high/attention_z/focus/background/mass"]] == pytest.approx(
        [0.0] * 6, abs=1e-12
    )
    # The baselines: the object's area share (2304 / 4096) and the gripper's (1/2) in the wrists.
    base = rows["/episode_0/camera/cam_high/focus/manipulated_object/baseline_mass"]
    assert [v[0] for _, v in base] == pytest.approx([2304 / 4096] * 6, abs=1e-15)
    grip = rows["/episode_0/camera/cam_left_wrist/focus/gripper/baseline_mass"]
    assert [v[0] for _, v in grip] == pytest.approx([0.5] * 6, abs=1e-15)
    # A region absent from a view has no series; every value is a share in [0, 1].
    assert not any("cam_high" in e and "/gripper/" in e for e in focus)
    assert not any("/target/" in e for e in focus)
    for entity in focus:
        assert all(0.0 <= v[0] <= 1.0 for _, v in rows[entity]), entity
    for view in VIEWS:
        assert [f for f, _ in rows[f"/episode_0/full/{view}/attention_v/focus/task_relevant/mass"]] == steps
    # m^Z puts no attention on the wrist views: a view without mass has no focus.
    assert not any("wrist/attention_z/focus" in e for e in focus)
    # The masks themselves, one segmentation image per drawn step.
    for view, (h, w) in VIEWS.items():
        seg = rows[f"/episode_0/camera/{view}/mask"]
        assert [f for f, _ in seg] == steps
        img = np.array(seg[0][1][0], dtype=np.uint8).reshape(h, w)
        assert (img[:48, :48] == 1).all() if view == "cam_high" else (img[h // 2 :] == 3).all()
    # The figures are unchanged: every overlay is still there, one per step.
    counts: dict[str, int] = {}
    for ch in RrdReader(out).store().stream().to_chunks():
        counts[ch.entity_path] = counts.get(ch.entity_path, 0) + ch.num_rows
    for view in VIEWS:
        for kind in ("attention_z", "attention_v"):
            assert counts[f"/episode_0/full/{view}/{kind}/overlay"] == 6


def test_recording_without_masks_has_no_focus_and_keeps_its_id(world, tmp_path):
    src = load_attention_export(world["full"])
    cfg = AttentionRecordingConfig(episodes=(0,), steps=2)
    plain = write_attention_recording([src], tmp_path / "a.rrd", cfg)
    with_masks = write_attention_recording([src], tmp_path / "b.rrd", cfg, masks=[open_masks(world["masks"])])
    assert "focus" not in plain and plain["recording_id"] != with_masks["recording_id"]
    assert not any("focus" in e or e.endswith("/mask") for e in _rows(tmp_path / "a.rrd"))


def test_masks_that_do_not_fit_the_frames(world, tmp_path, capsys):
    bad = tmp_path / "bad"
    write_masks(bad)
    np.savez(bad / "episode_000000" / "cam_right_wrist.npz", mask=np.zeros((7, 16, 16), np.uint8))
    out = tmp_path / "x.rrd"
    rc = main(["attention", str(world["full"]), "--episodes", "0", "--out", str(out), "--masks", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "is 16x16 but camera observation.images.cam_right_wrist frames are 32x32" in err
    assert not out.exists()


def test_the_blueprint_adds_the_masks_and_a_focus_plot():
    from viz_fixtures import tiny_layout

    from copper_probe.viz.recording import build_blueprint

    tab = build_blueprint(tiny_layout(), ["full"], [0], masks=True).root_container.contents[0]
    series, text = tab.contents[1].contents
    assert [v.name for v in series.contents] == ["full m^Z focus", "full m^V focus", "full peak/uniform", "action",
                                                 "state"]  # fmt: skip
    assert text.name == "instruction"
    z_focus = series.contents[0]
    assert "$origin/full/cam_high/attention_z/focus/task_relevant/mass" in z_focus.contents
    assert "$origin/camera/cam_high/focus/task_relevant/baseline_mass" in z_focus.contents
    assert not any("attention_v" in c for c in z_focus.contents)  # one map per tab: six series, all named
    assert len(z_focus.contents) == 6
    front = tab.contents[0].contents[0].contents[0].contents[1]  # the m^Z figure's front view
    assert front.contents == ["$origin/attention_z/overlay", "/episode_0/camera/cam_high/mask"]


def _static(path, column: str) -> dict[str, list]:
    """Entity -> the values of a static ``column`` (e.g. the legend names of its series)."""
    out: dict[str, list] = {}
    for ch in RrdReader(path).store().stream().to_chunks():
        rb = ch.to_record_batch()
        if column in rb.schema.names and "frame" not in rb.schema.names:
            out[ch.entity_path] = rb.column(column).to_pylist()[-1]
    return out


def test_each_view_has_its_map_scale_and_every_series_a_legend_name(world, tmp_path):
    out = tmp_path / "scale.rrd"
    src = load_attention_export(world["full"])
    write_attention_recording([src], out, AttentionRecordingConfig(episodes=(0,), steps=None),
                              masks=[open_masks(world["masks"])])  # fmt: skip
    rows = _rows(out)
    # m^Z is one-hot on patch 0 of the front view's 4 x 4 patches: its peak is 16 times a flat map's.
    scale = rows["/episode_0/full/cam_high/attention_z/scale/peak_over_uniform"]
    assert [f for f, _ in scale] == list(range(7))
    assert [v[0] for _, v in scale] == pytest.approx([16.0] * 7, abs=1e-9)
    # The wrists hold none of m^Z's mass: no scale (as no focus) for them.
    assert not any("wrist/attention_z/scale" in e for e in rows)
    for view in VIEWS:
        values = [v[0] for _, v in rows[f"/episode_0/full/{view}/attention_v/scale/peak_over_uniform"]]
        assert len(values) == 7 and all(v >= 1.0 for v in values), view
    names = _static(out, "SeriesLines:names")
    assert names["/episode_0/full/cam_high/attention_z/scale/peak_over_uniform"] == ["m^Z high"]
    assert names["/episode_0/full/cam_left_wrist/attention_v/focus/task_relevant/mass"] == ["m^V left wrist"]
    assert names["/episode_0/camera/cam_right_wrist/focus/task_relevant/baseline_mass"] == ["uniform right wrist"]
    plotted = [e for e in rows if e.endswith(("/task_relevant/mass", "/task_relevant/baseline_mass",
                                              "/peak_over_uniform"))]  # fmt: skip
    assert plotted and all(e in names for e in plotted)  # every plotted series is named in its legend
