"""``copper-probe attention``: the Rerun recording, read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from rerun.chunk import RrdReader
from viz_fixtures import tiny_layout, write_attention_export, write_frames_dataset

from copper_probe.cli import main
from copper_probe.data.lerobot import open_dataset
from copper_probe.errors import UserInputError
from copper_probe.extractors.attention import load_attention_export
from copper_probe.viz.attention import render_maps
from copper_probe.viz.recording import (
    AttentionRecordingConfig,
    check_port_free,
    viewer_command,
    write_attention_recording,
)

VIEWS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


@pytest.fixture(autouse=True)
def _private_home(tmp_path, monkeypatch):
    for var in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        monkeypatch.setenv(var, str(tmp_path / "home"))
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("attn")
    ds = write_frames_dataset(root / "ds", lengths=(7, 5))
    full = write_attention_export(root / "full", ds, attention={0: list(range(7))}, z_patch=0, v_patch=17)
    other = write_attention_export(root / "nofut", ds, attention={0: [0, 3, 6]}, z_patch=22, v_patch=5,
                                   variant="no_future", mv_from_keys=False, seed=1)  # fmt: skip
    return {"ds": ds, "full": full, "other": other, "root": root}


class Recording:
    """Entity -> list of chunks' record batches of one .rrd recording store."""

    def __init__(self, path: Path) -> None:
        reader = RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.batches: dict[str, list] = {}
        for ch in reader.store().stream().to_chunks():
            self.batches.setdefault(ch.entity_path, []).append(ch.to_record_batch())

    def column(self, entity: str, name: str, as_int: bool = False) -> list:
        out = []
        for rb in self.batches[entity]:
            if name in rb.schema.names:
                col = rb.column(name)
                out += (col.cast(pa.int64()) if as_int else col).to_pylist()
        return out

    def images(self, entity: str) -> list[np.ndarray]:
        out = []
        for buf, fmt in zip(self.column(entity, "Image:buffer"), self.column(entity, "Image:format"), strict=True):
            f = fmt[0]
            out.append(np.array(buf[0], dtype=np.uint8).reshape(f["height"], f["width"], 3))
        return out

    def depth(self, entity: str) -> list[np.ndarray]:
        out = []
        for buf, fmt in zip(self.column(entity, "DepthImage:buffer"), self.column(entity, "DepthImage:format"),
                            strict=True):  # fmt: skip
            f = fmt[0]
            out.append(np.array(buf[0], dtype=np.uint8).view(np.float32).reshape(f["height"], f["width"]))
        return out


def test_recording_entities_rows_and_pixels(world, tmp_path, capsys):
    out = tmp_path / "rec" / "attention.rrd"
    assert main(["attention", str(world["full"]), "--episodes", "0", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == {"0": [0, 1, 2, 4, 5, 6]}  # six evenly spaced of the seven frames
    rec = Recording(out)
    assert [r.recording_id for r in rec.recordings] == [summary["recording_id"]]
    assert len(rec.blueprints) == 1
    for view in VIEWS:
        for kind in ("attention_z", "attention_v"):
            for leaf in ("overlay", "map", "patches"):
                entity = f"/episode_0/full/{view}/{kind}/{leaf}"
                assert rec.column(entity, "frame") == [0, 1, 2, 4, 5, 6], entity
        assert len(rec.images(f"/episode_0/camera/{view}/rgb")) == 6
    assert all("attention_z" in e or "attention_v" in e for e in rec.batches if "/full/" in e)

    ds = open_dataset(world["ds"])
    frames = ds.frames(0, [4], list(tiny_layout().camera_keys))
    rgb = [frames[k][0] for k in tiny_layout().camera_keys]
    np.testing.assert_array_equal(rec.images("/episode_0/camera/cam_high/rgb")[3], rgb[0])
    mz = torch.zeros(24, dtype=torch.float64)
    mz[0] = 1.0
    expect = render_maps(mz, rgb, tiny_layout(), "magma", smooth=True)
    for v, view in enumerate(VIEWS):
        np.testing.assert_array_equal(rec.images(f"/episode_0/full/{view}/attention_z/overlay")[3], expect[v].overlay)
        np.testing.assert_array_equal(rec.depth(f"/episode_0/full/{view}/attention_z/map")[3], expect[v].map01)
    hot = rec.depth("/episode_0/full/cam_high/attention_z/map")[0]
    assert np.unravel_index(np.argmax(hot), hot.shape) == (0, 0)  # the one-hot on patch 0 of the front view
    mv_hot = rec.depth("/episode_0/full/cam_left_wrist/attention_v/map")[0]
    r, c = np.unravel_index(np.argmax(mv_hot), mv_hot.shape)
    assert r < 16 and c >= 16  # patch 17: left wrist, row 0, column 1

    # Sampler points: token 0 at (-0.5, -0.5), the rest at the canvas centre, all in the front view.
    points = rec.column("/episode_0/full/cam_high/attention_v/points", "Points2D:positions")
    assert len(points) == 6 and points[0][:2] == [[16.0, 24.0], [32.0, 48.0]] and len(points[0]) == 8

    actions = [row for row in rec.column("/episode_0/action", "Scalars:scalars")]
    assert len(actions) == 7 and actions[2] == [6.0, 7.0, 8.0]
    assert len(rec.column("/episode_0/state", "Scalars:scalars")) == 7
    assert rec.column("/episode_0/instruction", "TextDocument:text") == [["stack block 0"]]
    times = rec.column("/episode_0/full/cam_high/attention_z/overlay", "time", as_int=True)
    assert np.array(times) / 1e9 == pytest.approx([0.0, 0.1, 0.2, 0.4, 0.5, 0.6])


def test_all_steps_no_smooth_and_compare(world, tmp_path):
    out = tmp_path / "cmp.rrd"
    args = ["attention", str(world["full"]), "--compare", str(world["other"]), "--episodes", "0", "--out", str(out)]
    assert main([*args, "--all-steps", "--no-smooth"]) == 0
    rec = Recording(out)
    # Compared: the frames both exports have attention for, each source under its own name.
    for name in ("full", "no_future"):
        assert rec.column(f"/episode_0/{name}/cam_high/attention_v/overlay", "frame") == [0, 3, 6]
    hot = rec.depth("/episode_0/no_future/cam_right_wrist/attention_z/map")[0]
    r, c = np.unravel_index(np.argmax(hot), hot.shape)
    assert r >= 16 and c < 16  # patch 22: right wrist, row 1, column 0
    assert not rec.depth("/episode_0/no_future/cam_high/attention_z/map")[0].any()
    mz = torch.zeros(24, dtype=torch.float64)
    mz[0] = 1.0
    rgb = [rec.images(f"/episode_0/camera/{v}/rgb")[0] for v in VIEWS]
    sharp = render_maps(mz, rgb, tiny_layout(), "magma", smooth=False)
    np.testing.assert_array_equal(rec.depth("/episode_0/full/cam_high/attention_z/map")[0], sharp[0].map01)


def test_smoothing_is_the_default(world, tmp_path):
    src = load_attention_export(world["full"])
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    write_attention_recording([src], a, AttentionRecordingConfig(episodes=(0,), steps=1))
    write_attention_recording([src], b, AttentionRecordingConfig(episodes=(0,), steps=1, smooth=False))
    smooth = Recording(a).depth("/episode_0/full/cam_high/attention_z/map")[0]
    sharp = Recording(b).depth("/episode_0/full/cam_high/attention_z/map")[0]
    # Smoothing spreads the peak: the map falls off more slowly away from patch 0.
    assert smooth.max() == sharp.max() == 1.0 and smooth[8, 24] > sharp[8, 24]


def test_export_reader(world):
    src = load_attention_export(world["other"])
    assert src.name == "no_future" and src.episodes == (0, 1) and src.frames[1] == (0, 1, 2, 3, 4)
    assert src.attention_frames(0) == [0, 3, 6] and src.attention_frames(1) == []
    att = src.attention[0][3]
    assert int(att.mv.argmax()) == 5 and int(att.mz.argmax()) == 22 and tuple(att.coords.shape) == (8, 2)
    assert src.layout == tiny_layout() and src.datasets == (world["ds"],)


def test_export_without_attention_for_the_frames(world, tmp_path, capsys):
    out = tmp_path / "x.rrd"
    assert main(["attention", str(world["full"]), "--episodes", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no attention for episode 1" in err and not out.exists()
    src = [load_attention_export(world["full"]), load_attention_export(world["other"])]
    with pytest.raises(UserInputError, match="in common"):
        # Episode 0 of "other" has frames 0, 3, 6; a copy whose frames share none must fail.
        empty = write_attention_export(tmp_path / "late", world["ds"], attention={0: [1, 2]}, variant="late")
        write_attention_recording([src[1], load_attention_export(empty)], out, AttentionRecordingConfig((0,)))
    bare = write_attention_export(tmp_path / "bare", world["ds"], attention={})
    assert main(["attention", str(bare), "--out", str(out)]) == 2
    assert "holds no attention (no extra.attn_rows" in capsys.readouterr().err


def test_episode_not_in_the_export(world, tmp_path, capsys):
    out = tmp_path / "x.rrd"
    assert main(["attention", str(world["full"]), "--episodes", "0,9", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "episode 9 is not in" in err and "holds episodes 0, 1" in err
    assert not out.exists()
    assert main(["attention", str(world["full"]), "--episodes", "0,0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "names an episode twice" in err


def test_recording_path_that_cannot_be_written(world, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out, msg in ((blocker / "a.rrd", "cannot be written"), (tmp_path, "is a directory"),
                     (tmp_path / "a.txt", "ending in .rrd")):  # fmt: skip
        assert main(["attention", str(world["full"]), "--episodes", "0", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and msg in err
    assert not list(tmp_path.rglob("*.rrd*")) and not list(tmp_path.glob(".*"))


def test_serve_refuses_a_port_in_use(world, tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        out = tmp_path / "x.rrd"
        args = ["attention", str(world["full"]), "--episodes", "0", "--out", str(out), "--serve", "--port", str(port)]
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"port {port} on 127.0.0.1 is not available" in err
        assert not out.exists()
        with pytest.raises(UserInputError, match="pass another --port"):
            check_port_free("127.0.0.1", port)


def test_viewer_commands_bind_localhost_unless_asked():
    cmd = viewer_command(Path("a.rrd"), serve=True)
    assert cmd[1:] == ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", "9090", "--port", "9876", "a.rrd"]
    assert viewer_command(Path("a.rrd"), serve=True, bind="0.0.0.0", port=1)[3:6] == [
        "0.0.0.0",
        "--web-viewer-port",
        "1",
    ]
    assert viewer_command(Path("a.rrd"), serve=False)[1:] == ["a.rrd"]


def test_the_blueprint_lays_out_the_views_as_the_paper(world):
    from copper_probe.viz.recording import build_blueprint

    bp = build_blueprint(tiny_layout(), ["full", "no_future"], [0])
    tab = bp.root_container.contents[0]
    columns = tab.contents[0].contents
    assert [c.name for c in columns] == ["full", "no_future"]
    z_figure = columns[0].contents[0]
    top, bottom = z_figure.contents
    assert [v.origin for v in top.contents] == ["episode_0/full/cam_left_wrist", "episode_0/full/cam_right_wrist"]
    assert bottom.origin == "episode_0/full/cam_high"


def _content(path: Path) -> dict[str, list]:
    """Each entity's rows (every column but rerun's row ids and wall-clock times), sorted.

    The SDK's batcher may cut the rows into chunks differently from run to run, so rows are
    compared, not chunks.
    """
    out: dict[str, list] = {}
    for entity, batches in Recording(path).batches.items():
        if entity == "/__properties":  # the recording's wall-clock start time
            continue
        rows = []
        for rb in batches:
            names = sorted(n for n in rb.schema.names if n not in ("rerun.controls.RowId", "log_time"))
            cols = [(rb.column(n).cast(pa.int64()) if n == "time" else rb.column(n)).to_pylist() for n in names]
            rows += [json.dumps(dict(zip(names, r))) for r in zip(*cols)]
        out[entity] = sorted(rows)
    return out


def test_two_runs_record_the_same_content(world, tmp_path):
    args = ["attention", str(world["full"]), "--compare", str(world["other"]), "--episodes", "0"]
    assert main([*args, "--out", str(tmp_path / "a.rrd")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.rrd")]) == 0
    a, b = Recording(tmp_path / "a.rrd"), Recording(tmp_path / "b.rrd")
    assert a.recordings == b.recordings  # the recording id is a hash of the inputs and options
    assert _content(tmp_path / "a.rrd") == _content(tmp_path / "b.rrd")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_addresses(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp writes them) with a socket listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                fields = line.split()
                addr, hex_port = fields[1].rsplit(":", 1)
                if int(hex_port, 16) == port and fields[3] == "0A":  # 0A: LISTEN
                    found.add(addr)
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_serve_binds_localhost_by_default(world, tmp_path):
    import time
    import urllib.request

    from copper_probe.viz.recording import open_viewer, stop_viewer

    out = tmp_path / "s.rrd"
    write_attention_recording([load_attention_export(world["full"])], out, AttentionRecordingConfig((0,), steps=1))
    web, grpc = _free_port(), _free_port()
    proc = open_viewer(out, serve=True, port=web, grpc_port=grpc)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as reply:
                    assert reply.status == 200
                    break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.2)
        assert _listening_addresses(web) == {"0100007F"}  # 127.0.0.1 only
        assert _listening_addresses(grpc) == {"0100007F"}
    finally:
        stop_viewer(proc)
    # Nothing of the server is left listening.
    assert not _listening_addresses(web) and not _listening_addresses(grpc)


def test_two_view_layout_with_a_sampler_per_view(tmp_path):
    from viz_fixtures import LIBERO_CAMS

    from copper_probe.viz.recording import build_blueprint

    ds = write_frames_dataset(tmp_path / "ds", lengths=(4,), cams=LIBERO_CAMS)
    ex = write_attention_export(tmp_path / "ex", ds, lengths=(4,), z_patch=16 + 3 + 2, v_patch=0, kind="libero")
    src = load_attention_export(ex)
    assert src.layout == tiny_layout("libero") and not src.layout.global_canvas
    out = tmp_path / "l.rrd"
    write_attention_recording([src], out, AttentionRecordingConfig((0,), steps=2))
    rec = Recording(out)
    points = rec.column("/episode_0/full/wrist_image/attention_v/points", "Points2D:positions")
    assert points[0] == [[36.0, 8.0], [24.0, 16.0], [24.0, 16.0], [24.0, 16.0]]  # (0.5, -0.5) then the centre
    assert rec.column("/episode_0/full/image/attention_v/points", "Points2D:positions")[0] == [[32.0, 32.0]] * 4
    hot = rec.depth("/episode_0/full/wrist_image/attention_z/map")[0]  # patch 21: wrist, row 1, column 2
    r, c = np.unravel_index(np.argmax(hot), hot.shape)
    assert hot.shape == (32, 48) and r >= 16 and c >= 32
    figure = rec.images("/episode_0/full/attention_z_figure")[0]
    assert figure.shape == (64, 112, 3)  # the two views in one row, camera order
    row = build_blueprint(src.layout, ["full"], [0]).root_container.contents[0].contents[0].contents[0].contents[0]
    assert [v.origin for v in row.contents] == ["episode_0/full/image", "episode_0/full/wrist_image"]


def test_three_exports_side_by_side_and_panels_name_the_maps(world, tmp_path):
    out = tmp_path / "three.rrd"
    args = ["attention", str(world["full"]), "--compare", str(world["other"]), "--compare", str(world["full"]),
            "--episodes", "0", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    rec = Recording(out)
    for name in ("full_1", "no_future_2", "full_3"):
        assert rec.column(f"/episode_0/{name}/cam_high/attention_z/overlay", "frame"), name
    from copper_probe.extractors.attention import load_attention_export
    from copper_probe.viz.recording import build_blueprint

    layout = load_attention_export(world["full"]).require_layout()
    bp = build_blueprint(layout, ["full", "no_future", "full_3"], [0])
    first = next(iter(_walk(bp)))
    assert "m^Z" in first
    assert "attention_z" not in "".join(n for n in _walk(bp) if n.startswith("m^"))


def _walk(bp):
    """The names of the blueprint's views, depth first (the first is the top-left panel)."""
    names = []

    def visit(node):
        name = getattr(node, "name", None)
        kids = getattr(node, "contents", None)
        if isinstance(kids, (list, tuple)) and kids and not isinstance(kids[0], str):
            for k in kids:
                visit(k)
        elif name is not None:
            names.append(str(name))

    visit(bp.root_container)
    return names


def test_the_viewer_opens_paused_on_the_first_frame(world):
    from urllib.parse import unquote

    from copper_probe.viz.recording import build_blueprint, viewer_url

    bp = build_blueprint(tiny_layout(), ["full"], [0])
    # Paused on the frame timeline the viewer starts at the timeline's first frame (checked in the
    # web viewer); a served recording's address also carries the cursor.
    assert (bp.time_panel.timeline, bp.time_panel.play_state) == ("frame", "paused")
    url = viewer_url(9090, 9876, "127.0.0.1", 3)
    assert url.startswith("http://127.0.0.1:9090/?url=")
    assert unquote(url.split("url=", 1)[1]) == "rerun+http://127.0.0.1:9876/proxy#when=frame@3"
    # The action and state legends (one entry per channel) are hidden, so they cover no data.
    series = bp.root_container.contents[0].contents[1].contents[0]
    action = next(v for v in series.contents if v.name == "action")
    assert action.properties["PlotLegend"].visible.as_arrow_array().to_pylist() == [False]
