"""``copper-probe explore``: the PCA, the GUI handlers, and the page in headless Chromium."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import threading

import numpy as np
import pytest
import torch
from viz_fixtures import tiny_layout, write_attention_export, write_frames_dataset

from copper_probe.cli import main
from copper_probe.data.lerobot import open_dataset
from copper_probe.errors import UserInputError
from copper_probe.io.table import flatten_rep
from copper_probe.viz.attention import colormap_table, compose_canvas, render_maps
from copper_probe.viz.explorer import (
    Explorer,
    fit_pca,
    load_variants,
    project,
    time_colours,
)


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    root = tmp_path_factory.mktemp("explore")
    ds = write_frames_dataset(root / "ds", lengths=(12, 9))
    full = write_attention_export(root / "full", ds, lengths=(12, 9), attention={0: [0, 5, 11], 1: [2]},
                                  perturbed_rows=3)  # fmt: skip
    other = write_attention_export(root / "nofut", ds, lengths=(12, 9), attention={}, variant="no_future", seed=3,
                                   perturbed_rows=2)  # fmt: skip
    return {"ds": ds, "full": full, "other": other}


@pytest.fixture()
def explorer(exports):
    ex = Explorer(load_variants([exports["full"], exports["other"]]), host="127.0.0.1", port=0)
    yield ex
    ex.stop()


def test_pca_of_points_on_a_line():
    u = torch.tensor([0.0, 3.0, 4.0], dtype=torch.float64) / 5.0
    t = torch.linspace(-2.0, 3.0, 11, dtype=torch.float64)
    x = 7.0 + t[:, None] * u  # (11, 3): a line through (7, 7, 7)
    p = fit_pca(x)
    assert torch.allclose(p.axes[0], u, rtol=0, atol=1e-12)  # sign fixed: the 0.8 loading is positive
    assert p.explained[0] == pytest.approx(1.0) and p.explained[1] == pytest.approx(0.0, abs=1e-20)
    assert torch.allclose(fit_pca(-x).axes[0], u, rtol=0, atol=1e-12)
    pts = project(p, x)
    assert pts.shape == (11, 3) and float(np.abs(pts).max()) == pytest.approx(1.0)
    np.testing.assert_allclose(pts[:, 0], (t - t.mean()).numpy() / 2.5, atol=1e-6)
    # Fewer feature columns than three axes: the missing axes are zero.
    q = fit_pca(torch.tensor([[0.0, 1.0], [1.0, 0.0], [2.0, 2.0]]))
    assert q.axes.shape == (3, 2) and not q.axes[2].any()
    with pytest.raises(UserInputError, match="at least 2 rows"):
        fit_pca(torch.zeros(1, 4))
    assert p.method == "exact" and p.seed is None


def test_randomized_pca_is_seeded_and_finds_the_same_axes():
    gen = torch.Generator().manual_seed(1)
    basis = torch.linalg.qr(torch.randn(40, 3, generator=gen, dtype=torch.float64))[0].T  # (3, 40) orthonormal
    x = (torch.randn(200, 3, generator=gen, dtype=torch.float64) * torch.tensor([5.0, 3.0, 1.0])) @ basis
    exact = fit_pca(x)
    fast = fit_pca(x, exact_max=0, seed=7)
    assert fast.method == "randomized" and fast.seed == 7
    assert torch.allclose(fast.axes, exact.axes, rtol=0, atol=1e-4)  # same axes, same signs
    again = fit_pca(x, exact_max=0, seed=7)
    assert torch.equal(again.axes, fast.axes) and again.scale == fast.scale


def test_time_colours_run_along_viridis():
    c = time_colours(5)
    np.testing.assert_array_equal(c[0], colormap_table("viridis")[0])
    np.testing.assert_array_equal(c[-1], colormap_table("viridis")[255])
    assert time_colours(1).shape == (1, 3)


def test_gui_actions_redraw_the_scene_and_the_frame(explorer, exports):
    ex = explorer
    assert ex.variant.options == ("full", "no_future") and ex.rep.options == ("z", "v")
    # Two curves + two state clouds, the perturbed points and their links.
    assert len(ex._nodes) == 6
    ex._episode_boxes[1].value = False
    assert ex.shown_episodes() == [0] and len(ex._nodes) == 4
    ex.show_perturbed.value = False
    assert len(ex._nodes) == 2

    # The slider shows frame 5 of episode 0 with both overlays (m^Z left, m^V right).
    ex.frame.value = 5
    assert "frame 5" in ex.info.content and "m^Z and m^V overlays" in ex.info.content
    ds = open_dataset(exports["ds"])
    decoded = ds.frames(0, [5], list(tiny_layout().camera_keys))
    rgb = [decoded[k][0] for k in tiny_layout().camera_keys]
    att = ex.variants["full"].attention.attention[0][5]
    expect = np.concatenate(
        [compose_canvas([v.overlay for v in render_maps(m, rgb, tiny_layout(), c)], "tshape")
         for m, c in ((att.mz, "magma"), (att.mv, "viridis"))], axis=1,
    )  # fmt: skip
    np.testing.assert_array_equal(ex.image.image, expect)
    table = ex.variants["full"].table
    row = int(torch.nonzero((table.episode == 0) & (table.frame == 5))[0, 0])
    pos = project(ex.projection("full", "z"), flatten_rep("z", table.reps["z"][row : row + 1]))[0]
    np.testing.assert_allclose(ex._marker.position, pos, atol=1e-6)

    # A frame without attention shows the plain T canvas.
    ex.frame.value = 4
    assert "no attention stored" in ex.info.content
    decoded = ds.frames(0, [4], list(tiny_layout().camera_keys))
    np.testing.assert_array_equal(ex.image.image, compose_canvas([decoded[k][0] for k in tiny_layout().camera_keys],
                                                                 "tshape"))  # fmt: skip

    # Another variant and representation: its own PCA, its own episodes, every box ticked again.
    ex.variant.value = "no_future"
    ex.rep.value = "v"
    assert ex.shown_episodes() == [0, 1] and len(ex._nodes) == 4
    ex.focus.value = "1"
    assert ex.frame.max == 8
    ex.frame.value = 8
    assert "no_future" in ex.info.content and "episode 1 · frame 8" in ex.info.content
    assert not torch.equal(ex.projection("no_future", "v").axes, ex.projection("full", "v").axes)


def test_explorer_refuses_a_port_in_use(exports, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(UserInputError, match=f"port {port} on 127.0.0.1 is not available"):
            Explorer(load_variants([exports["full"]]), port=port)
        assert main(["explore", str(exports["full"]), "--port", str(port)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "pass another --port" in err


def test_explore_needs_export_directories(tmp_path, capsys):
    assert main(["explore", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a directory" in err
    assert main(["explore", str(tmp_path)]) == 2
    assert "not a complete export" in capsys.readouterr().err


def _screenshot(cmd: list[str], tries: int = 2, timeout: float = 90.0) -> None:
    """Run headless Chromium; on a loaded machine it can hang, so its process group is killed and retried."""
    for attempt in range(tries):
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            assert proc.wait(timeout=timeout) == 0
            return
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            if attempt == tries - 1:
                raise


@pytest.mark.slow
# CI installs Debian's chromium (.ci/run), so there a missing browser is a failure, not a skip.
@pytest.mark.skipif(shutil.which("chromium") is None and not os.environ.get("CI"),
                    reason="Debian's chromium is not installed (apt-get install chromium)")
def test_page_renders_in_headless_chromium(explorer, tmp_path):
    connected = threading.Event()
    dialogs = []

    def on_connect(client):
        dialog = explorer.open_enlarged(client)  # the enlarged frame opens on a real page's client, and closes
        dialogs.append(dialog)
        dialog.close()
        connected.set()

    explorer.server.on_client_connect(on_connect)
    shot = tmp_path / "shot.png"
    cmd = [
        "chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--no-first-run", "--virtual-time-budget=10000", f"--screenshot={shot}",
        "--window-size=1200,800", f"--user-data-dir={tmp_path / 'profile'}", f"http://127.0.0.1:{explorer.port}/",
    ]  # fmt: skip
    _screenshot(cmd)
    assert connected.is_set()  # the page opened the viser websocket
    # Chromium may open the page's websocket more than once (a reconnect); each client's dialog opened and closed.
    assert dialogs and all(d.closed for d in dialogs)
    import cv2

    image = cv2.cvtColor(cv2.imread(str(shot)), cv2.COLOR_BGR2RGB)
    assert image.shape == (800, 1200, 3)
    # The 3D canvas (left of the GUI panel, clear of the notice and the axes gizmo) holds drawn curves:
    # many pixels that are far from the white background, in many colours.
    scene = image[160:720, 80:840].astype(np.int16)
    drawn = np.abs(scene - 255).max(axis=2) > 40
    assert drawn.sum() > 500
    assert len(np.unique(scene[drawn].reshape(-1, 3), axis=0)) > 20


def test_frames_of_an_unreachable_dataset_give_a_note(exports, tmp_path):
    import dataclasses

    (variant,) = load_variants([exports["full"]], datasets=[tmp_path / "gone"])
    ex = Explorer([variant], port=0)
    try:
        before = np.asarray(ex.image.image).copy()
        ex.frame.value = 5
        assert "the dataset cannot be read" in ex.info.content and "gone" in ex.info.content
        np.testing.assert_array_equal(ex.image.image, before)
        ex.variants["full"] = dataclasses.replace(
            variant, attention=dataclasses.replace(variant.attention, layout=None)
        )
        image, note = ex.frame_image("full", 0, 5)
        assert image is None and note.startswith("the export's provenance has no camera layout")
    finally:
        ex.stop()


def test_camera_framing_sees_a_sphere_of_points_whole():
    from copper_probe.viz.explorer import camera_framing

    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    centre = np.array([0.3, -0.2, 0.1])
    pts = centre + 0.4 * d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([pts, centre + 0.4 * np.eye(3), centre - 0.4 * np.eye(3)])  # the box is exactly +-0.4
    fov = np.pi / 3
    look_at, position, radius = camera_framing(pts, fov, direction=(0.0, -2.0, 0.0), margin=1.0)
    np.testing.assert_allclose(look_at, centre, atol=1e-12)
    assert radius == pytest.approx(0.4, abs=1e-12)
    # At distance r / sin(fov / 2) the sphere touches the view's top and bottom.
    np.testing.assert_allclose(position, centre + np.array([0.0, -0.8, 0.0]), atol=1e-12)
    # One point still gives a usable view; no points is refused.
    _, _, r1 = camera_framing(np.zeros((1, 3)), fov)
    assert r1 == 0.05
    with pytest.raises(UserInputError, match=r"points \[n >= 1, 3\]"):
        camera_framing(np.zeros((0, 3)), fov)


def test_the_camera_slides_clear_of_the_panel():
    from copper_probe.viz.explorer import PANEL_SHARE, _clear_of_panel

    at, pos = _clear_of_panel(np.zeros(3), np.array([0.0, -2.0, 0.0]), np.pi / 2, 1.5)
    # Looking along +y with +z up, right is +x; half the page's width at distance 2 is 2 * tan(45°) * 1.5.
    np.testing.assert_allclose(at, [3.0 * PANEL_SHARE, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pos - at, [0.0, -2.0, 0.0], atol=1e-12)


def test_legend_fade_point_size_axes_and_the_episode_toggle(explorer):
    from copper_probe.viz.explorer import _KIND_COLOURS, faded

    ex = explorer
    names = ex.variants["full"].table.perturbed.names
    assert names and all(n in ex.legend.content for n in names) and "faded" in ex.legend.content
    assert "first frame" in ex.legend.content and "last frame" in ex.legend.content
    points = next(n for n in ex._nodes if n.name.endswith("/perturbed/points"))
    kinds = ex.variants["full"].table.perturbed.kind.numpy()
    np.testing.assert_array_equal(points.colors, faded(_KIND_COLOURS[kinds % len(_KIND_COLOURS)]))
    ex.fade_perturbed.value = False
    points = next(n for n in ex._nodes if n.name.endswith("/perturbed/points"))
    np.testing.assert_array_equal(points.colors, _KIND_COLOURS[kinds % len(_KIND_COLOURS)])
    assert "faded" not in ex.legend.content
    ex.show_perturbed.value = False
    assert not any(n in ex.legend.content for n in names)  # no perturbed states drawn, none named

    states = [n for n in ex._nodes if n.name.endswith("/states")]
    before = states[0].point_size
    ex.point_size.value = 2.0
    assert [n for n in ex._nodes if n.name.endswith("/states")][0].point_size == pytest.approx(2 * before)

    labels = [n.text for n in ex._axis_nodes if hasattr(n, "text")]
    shares = ex.projection("full", "z").explained
    assert labels == [f"PC{i + 1} ({100 * shares[i]:.0f}%)" for i in range(3)]

    ex.show_all(False)
    assert ex.shown_episodes() == [] and ex._nodes == []
    ex.show_all(True)
    assert ex.shown_episodes() == [0, 1] and len(ex._nodes) == 4


def test_the_camera_frames_the_drawn_states(explorer):
    from copper_probe.viz.explorer import PAGE_ASPECT, PANEL_SHARE

    ex = explorer
    ex.frame_camera()
    cam = ex.server.initial_camera
    pos, at, fov = np.asarray(cam.position, float), np.asarray(cam.look_at, float), float(cam.fov)
    # Project every drawn point with a pinhole camera (up +z, the page's aspect) into normalised device coordinates.
    f = (at - pos) / np.linalg.norm(at - pos)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    v = ex._drawn_points().astype(float) - pos
    depth = v @ f
    assert (depth > 0).all()  # every point lies in front of the camera
    x = (v @ r) / (depth * np.tan(fov / 2) * PAGE_ASPECT)
    y = (v @ u) / (depth * np.tan(fov / 2))
    # All of them inside the page and left of the control panel (the right PANEL_SHARE of the width) ...
    assert np.abs(y).max() <= 1 and x.min() >= -1 and x.max() <= 1 - 2 * PANEL_SHARE
    # ... and filling it: the cloud spans more than a third of the visible height or width.
    assert max(y.max() - y.min(), (x.max() - x.min()) / (2 - 2 * PANEL_SHARE) * 2) > 2 / 3


def test_slider_marks_name_the_frames_with_maps_and_the_frame_enlarges(explorer, exports):
    from copper_probe.viz.explorer import attention_marks

    assert attention_marks([0, 1, 2, 3, 4, 5], {0, 5}) == ((0, "0"), (5, "5"))
    assert attention_marks([3, 4], set()) is None
    assert attention_marks(list(range(64)), set(range(64))) == tuple(range(64))  # too many to label
    ex = explorer
    assert "attention maps at frames 0, 5, 11" in ex.info.content
    ex.focus.value = "1"
    assert "attention maps at frames 2 (the slider's marks)" in ex.info.content
    ex.focus.value = "0"
    ex.frame.value = 5
    image, note = ex.enlarged_image(scale=2)
    panels, _ = ex.frame_panels("full", 0, 5)
    assert note == "m^Z and m^V overlays (top to bottom)" and len(panels) == 2
    h, w = panels[0].shape[:2]
    assert image.shape == (2 * (2 * h + 4), 2 * w, 3)
    np.testing.assert_array_equal(image[: 2 * h : 2, ::2], panels[0])
    np.testing.assert_array_equal(image[2 * (h + 4) :: 2, ::2], panels[1])
    np.testing.assert_array_equal(np.asarray(ex.image.image), np.concatenate(panels, axis=1))


def test_connected_pages_get_the_framed_camera(explorer, monkeypatch):
    import contextlib

    from copper_probe.viz.explorer import _clear_of_panel, camera_framing

    class Camera:
        def __init__(self, aspect):
            self._aspect, self.calls = aspect, []

        @property
        def aspect(self):
            assert self._aspect is not None  # as viser's, before the page has reported its canvas
            return self._aspect

        def __setattr__(self, name, value):
            if name in ("position", "look_at"):
                self.calls.append((name, value))
            object.__setattr__(self, name, value)

    class Client:
        def __init__(self, aspect):
            self.camera = Camera(aspect)

        def atomic(self):
            return contextlib.nullcontext()

    clients = {1: Client(2.0), 2: Client(None)}
    monkeypatch.setattr(explorer.server, "get_clients", lambda: clients)
    explorer.frame_camera()
    fov = explorer.server.initial_camera.fov
    look_at, position, _ = camera_framing(explorer._drawn_points(), fov)
    for client, aspect in ((clients[1], 2.0), (clients[2], 1.6)):
        at, pos = _clear_of_panel(look_at, position, fov, aspect)
        # The position is set before the point to look at (viser moves look_at along with a new position).
        assert [c[0] for c in client.camera.calls] == ["position", "look_at"]
        np.testing.assert_allclose(client.camera.calls[0][1], pos, atol=1e-9)
        np.testing.assert_allclose(client.camera.calls[1][1], at, atol=1e-9)
