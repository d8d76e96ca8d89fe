"""The LeRobot v3.0 writer: exact round trips, LeRobot's layout, determinism, atomicity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from copper_probe.data import lerobot_write
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.lerobot_write import VideoOptions, write_dataset
from copper_probe.errors import UserInputError

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"
IMAGE, WRIST = "observation.images.image", "observation.images.wrist_image"


def fixture_episodes() -> list[dict]:
    """The fixtures' input episodes, as LeRobot returned them from its lossless image dataset."""
    with np.load(FIXTURES / "v30_image_lerobot_read.npz") as data:
        arrays = {k: data[k] for k in data.files}
    tasks = json.loads((FIXTURES / "v30_image_lerobot_read.json").read_text())["tasks_per_frame"]
    episodes = []
    for e in np.unique(arrays["episode_index"]):
        rows = np.flatnonzero(arrays["episode_index"] == e)
        episode = {k: arrays[k][rows] for k in (IMAGE, WRIST, "observation.state", "action")}
        episode["task"] = tasks[rows[0]]
        episodes.append(episode)
    return episodes


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_image_mode_round_trip_is_exact(tmp_path):
    episodes = fixture_episodes()
    extra = [np.linspace(0, 1, len(e["action"]), dtype=np.float64) for e in episodes]
    for e, reward in zip(episodes, extra, strict=True):
        e["next.reward"] = reward
    write_dataset(tmp_path / "ds", episodes, fps=10, video=False, robot_type="synthetic")
    ds = open_dataset(tmp_path / "ds")
    assert ds.version == "v3.0" and ds.fps == 10 and ds.robot_type == "synthetic"
    assert ds.tasks == {0: "push the red block to the left", 1: "lift the cube"}
    assert [(e.episode_index, e.length, e.task) for e in ds.episodes] == [
        (0, 10, "push the red block to the left"),
        (1, 8, "lift the cube"),
        (2, 12, "push the red block to the left"),
    ]
    for n, episode in enumerate(episodes):
        table = ds.table(n)
        for key in ("observation.state", "action", "next.reward"):
            assert table[key].dtype == episode[key].dtype
            np.testing.assert_array_equal(table[key], episode[key])
        np.testing.assert_array_equal(table["frame_index"], np.arange(len(episode["action"])))
        np.testing.assert_array_equal(table["timestamp"], (np.arange(len(episode["action"])) / 10).astype(np.float32))
        frames = ds.frames(n, range(len(episode["action"])))
        for key in (IMAGE, WRIST):
            np.testing.assert_array_equal(frames[key], episode[key])


@pytest.mark.parametrize("codec", ["h264", "av1"])
def test_video_mode_round_trip_within_codec_error(tmp_path, codec):
    episodes = fixture_episodes()
    write_dataset(tmp_path / "ds", episodes, fps=10, video=True, codec=codec)
    ds = open_dataset(tmp_path / "ds")
    assert {c.storage for c in ds.cameras.values()} == {"video"}
    assert {c.codec for c in ds.cameras.values()} == {codec}
    for n, episode in enumerate(episodes):
        np.testing.assert_array_equal(ds.table(n)["action"], episode["action"])
        frames = ds.frames(n, range(len(episode["action"])))
        for key in (IMAGE, WRIST):
            err = np.abs(frames[key].astype(int) - episode[key].astype(int))
            # The sharp 8-pixel squares lose colour to 4:2:0 chroma subsampling at these
            # tiny sizes; the mean error stays small (LeRobot's own AV1 fixture: 3.5 to 7.2).
            assert err.mean() < 10, (key, err.mean())
            psnr = 10 * np.log10(255**2 / np.mean(err.astype(float) ** 2))
            assert psnr > 18, (key, psnr)


def test_video_frames_are_the_right_frames(tmp_path):
    # Each frame is closest to its own input frame, not a neighbour: no off-by-one in time.
    episodes = fixture_episodes()
    write_dataset(tmp_path / "ds", episodes, fps=10, video=True, codec="h264", crf=18)
    ds = open_dataset(tmp_path / "ds")
    for n, episode in enumerate(episodes):
        decoded = ds.frames(n, range(len(episode["action"])), ["image"])[IMAGE].astype(float)
        source = episode[IMAGE].astype(float)
        errors = np.abs(decoded[:, None] - source[None]).mean(axis=(2, 3, 4))  # (decoded, source)
        np.testing.assert_array_equal(errors.argmin(axis=1), np.arange(len(source)))


@pytest.mark.parametrize("video,codec", [(False, "h264"), (True, "h264"), (True, "av1")])
def test_bytes_are_deterministic(tmp_path, video, codec):
    episodes = fixture_episodes()
    write_dataset(tmp_path / "a", episodes, fps=10, video=video, codec=codec)
    write_dataset(tmp_path / "b", episodes, fps=10, video=video, codec=codec)
    a, b = files_of(tmp_path / "a"), files_of(tmp_path / "b")
    assert list(a) == list(b)
    for name in a:
        assert a[name] == b[name], name


def test_layout_matches_lerobot(tmp_path):
    """Same files, info keys, parquet columns and types as LeRobot 0.4.4 writes for the same episodes."""
    import pyarrow.parquet as pq

    write_dataset(tmp_path / "ds", fixture_episodes(), fps=10, video=True, codec="av1", robot_type="synthetic")
    ours, theirs = tmp_path / "ds", FIXTURES / "v30_av1"
    assert sorted(files_of(ours)) == sorted(files_of(theirs))
    info_ours = json.loads((ours / "meta" / "info.json").read_text())
    info_theirs = json.loads((theirs / "meta" / "info.json").read_text())
    assert info_ours == info_theirs | {"features": info_ours["features"]}
    assert list(info_ours["features"]) == list(info_theirs["features"])
    for key, feature in info_theirs["features"].items():
        mine = info_ours["features"][key]
        assert {k: mine[k] for k in ("dtype", "shape")} == {k: feature[k] for k in ("dtype", "shape")}, key
        assert mine.get("info") == feature.get("info"), key
    for relative in (
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
    ):
        schema_ours = pq.read_schema(ours / relative)
        schema_theirs = pq.read_schema(theirs / relative)
        assert schema_ours.names == schema_theirs.names, relative
        assert schema_ours.types == schema_theirs.types, relative
    cols = [
        c for c in pq.read_schema(ours / "meta/episodes/chunk-000/file-000.parquet").names if not c.startswith("stats/")
    ]
    np.testing.assert_equal(
        pq.read_table(ours / "meta/episodes/chunk-000/file-000.parquet", columns=cols).to_pydict(),
        pq.read_table(theirs / "meta/episodes/chunk-000/file-000.parquet", columns=cols).to_pydict(),
    )
    stats_ours = json.loads((ours / "meta" / "stats.json").read_text())
    stats_theirs = json.loads((theirs / "meta" / "stats.json").read_text())
    assert sorted(stats_ours) == sorted(stats_theirs)
    for key in stats_theirs:
        assert sorted(stats_ours[key]) == sorted(stats_theirs[key]), key
        # min, max, mean and count are exact in both (LeRobot aggregates std and quantiles approximately).
        for name in ("min", "max", "mean", "count"):
            np.testing.assert_allclose(
                stats_ours[key][name], stats_theirs[key][name], rtol=1e-6, atol=1e-6, err_msg=f"{key} {name}"
            )


def test_committed_writer_fixtures_still_match_the_writer(tmp_path):
    """The datasets LeRobot read (committed evidence) hold the same data the writer writes today."""
    import pyarrow.parquet as pq

    for name, video in (("written_image", False), ("written_h264", True)):
        write_dataset(
            tmp_path / name, fixture_episodes(), fps=10, video=video, codec="h264", crf=23, robot_type="synthetic"
        )
        for relative in (
            "data/chunk-000/file-000.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "meta/tasks.parquet",
        ):
            assert pq.read_table(tmp_path / name / relative).equals(pq.read_table(FIXTURES / name / relative)), (
                name,
                relative,
            )
        for relative in ("meta/info.json", "meta/stats.json"):
            assert (tmp_path / name / relative).read_text() == (FIXTURES / name / relative).read_text(), (
                name,
                relative,
            )


def test_stats_are_exact(tmp_path):
    episodes = fixture_episodes()
    write_dataset(tmp_path / "ds", episodes, fps=10, video=False)
    stats = json.loads((tmp_path / "ds" / "meta" / "stats.json").read_text())
    state = np.concatenate([e["observation.state"] for e in episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["q50"], np.median(state, 0), rtol=1e-12)
    assert stats["observation.state"]["count"] == [30]
    pixels = np.concatenate([e[IMAGE] for e in episodes]).reshape(-1, 3) / 255.0  # (N*H*W, 3)
    expected = {"min": pixels.min(0), "max": pixels.max(0), "mean": pixels.mean(0), "std": pixels.std(0)}
    expected |= {f"q{round(q * 100):02d}": np.quantile(pixels, q, axis=0) for q in (0.01, 0.1, 0.5, 0.9, 0.99)}
    for name, value in expected.items():
        assert np.asarray(stats[IMAGE][name]).shape == (3, 1, 1), name
        np.testing.assert_allclose(
            np.asarray(stats[IMAGE][name]).reshape(3), value, rtol=1e-12, atol=1e-12, err_msg=name
        )
    assert stats[IMAGE]["count"] == [30]
    # Per-episode statistics in the episodes parquet, from the same histograms.
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "ds" / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    q10 = np.asarray(table.column(f"stats/{WRIST}/q10").to_pylist()[1]).reshape(3)
    np.testing.assert_allclose(q10, np.quantile(episodes[1][WRIST].reshape(-1, 3) / 255.0, 0.1, axis=0), rtol=1e-12)


def test_failure_leaves_nothing_behind(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("encoder died")

    monkeypatch.setattr(lerobot_write, "_encode_video", broken)
    with pytest.raises(RuntimeError, match="encoder died"):
        write_dataset(tmp_path / "ds", fixture_episodes(), fps=10, video=True)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- bad input


def one_episode(**changes) -> dict:
    episode = {
        "task": "lift the cube",
        IMAGE: np.zeros((4, 8, 10, 3), np.uint8),
        "observation.state": np.zeros((4, 2), np.float32),
        "action": np.zeros((4, 3), np.float32),
    }
    episode.update(changes)
    return {k: v for k, v in episode.items() if v is not None}


def test_existing_target(tmp_path):
    (tmp_path / "ds").mkdir()
    with pytest.raises(UserInputError, match=r"ds already exists; write the dataset to a new folder"):
        write_dataset(tmp_path / "ds", [one_episode()], fps=10, video=False)


@pytest.mark.parametrize(
    "episodes,message",
    [
        ([], "needs at least one episode"),
        ([one_episode(task="")], r"episode 0: expected a dict with a non-empty 'task' string"),
        ([one_episode(), one_episode(action=None)], r"episode 1 has keys .* episode 0 has"),
        (
            [one_episode(action=np.zeros((5, 3), np.float32))],
            r"episode 0: expected every array to have the same number of frames",
        ),
        (
            [one_episode(**{IMAGE: np.zeros((4, 8, 10, 3), np.float32)})],
            r"episode 0 observation.images.image: expected uint8 \[T, H, W, 3\]",
        ),
        ([one_episode(action=np.zeros((4, 3), np.complex64))], r"episode 0 action: expected a \[T\] or \[T, D\] array"),
        (
            [one_episode(action=np.zeros((4, 3, 2), np.float32))],
            r"episode 0 action: expected a \[T\] or \[T, D\] array",
        ),
        (
            [one_episode(), one_episode(action=np.zeros((4, 2), np.float32))],
            r"episode 1 action: float32 \(2,\) differs from episode 0's float32 \(3,\)",
        ),
        ([one_episode(frame_index=np.arange(4))], r"episode key 'frame_index' is written by the writer itself"),
    ],
)
def test_bad_episodes(tmp_path, episodes, message):
    with pytest.raises(UserInputError, match=message):
        write_dataset(tmp_path / "ds", episodes, fps=10, video=False)
    assert not (tmp_path / "ds").exists()


def test_odd_sizes_need_image_mode(tmp_path):
    odd = one_episode(**{IMAGE: np.zeros((4, 7, 10, 3), np.uint8)})
    with pytest.raises(UserInputError, match=r"yuv420p video needs an even height and width, got 7x10; .* video=False"):
        write_dataset(tmp_path / "ds", [odd], fps=10, video=True)
    write_dataset(tmp_path / "ok", [odd], fps=10, video=False)
    np.testing.assert_array_equal(open_dataset(tmp_path / "ok").frames(0, [0])[IMAGE], odd[IMAGE][:1])


@pytest.mark.parametrize("fps", [0, 2.5, True])
def test_bad_fps(tmp_path, fps):
    with pytest.raises(UserInputError, match=r"fps: expected a whole number >= 1"):
        write_dataset(tmp_path / "ds", [one_episode()], fps=fps, video=False)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"codec": "vp9"}, r"video codec: expected one of h264, av1, got 'vp9'"),
        ({"crf": 52}, r"video crf: expected 0..51 for h264, got 52"),
        ({"codec": "av1", "crf": 64}, r"video crf: expected 0..63 for av1, got 64"),
        ({"gop": 0}, r"video gop: expected >= 1 frames"),
        ({"threads": 0}, r"video threads: expected >= 1"),
    ],
)
def test_bad_video_options(kwargs, message):
    with pytest.raises(UserInputError, match=message):
        VideoOptions(**kwargs)


@pytest.mark.parametrize("video", [False, True])
def test_a_generator_writes_the_same_files_as_a_list(tmp_path, video):
    episodes = fixture_episodes()
    write_dataset(tmp_path / "list", episodes, fps=10, video=video)
    write_dataset(tmp_path / "gen", (e for e in fixture_episodes()), fps=10, video=video)
    assert files_of(tmp_path / "list") == files_of(tmp_path / "gen")


def test_image_mode_keeps_no_episode_it_has_written(tmp_path):
    """With PNG frames the writer holds one episode at a time: earlier episodes' frames are freed as it goes."""
    import gc
    import weakref

    base = fixture_episodes()
    refs: list[weakref.ref] = []
    alive_before: list[int] = []  # earlier episodes' frame arrays still alive when episode n is asked for

    def stream():
        for n in range(8):
            gc.collect()
            alive_before.append(sum(r() is not None for r in refs[:-1]))  # the one just yielded may be in use
            episode = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in base[n % len(base)].items()}
            refs.append(weakref.ref(episode[IMAGE]))
            yield episode

    write_dataset(tmp_path / "ds", stream(), fps=10, video=False)
    assert alive_before == [0] * 8
    assert len(open_dataset(tmp_path / "ds").episodes) == 8


def test_a_bad_episode_late_in_a_generator_is_named_and_nothing_is_written(tmp_path):
    episodes = fixture_episodes()
    bad = dict(episodes[1])
    bad["action"] = bad["action"][:, :2]

    def stream():
        yield from episodes
        yield bad

    with pytest.raises(UserInputError, match=rf"episode {len(episodes)} action: float32 \(2,\) differs from episode 0's"):
        write_dataset(tmp_path / "ds", stream(), fps=10, video=False)
    assert not (tmp_path / "ds").exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(UserInputError, match="needs at least one episode; got none"):
        write_dataset(tmp_path / "ds", iter([]), fps=10, video=False)
