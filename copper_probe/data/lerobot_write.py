"""Write LeRobot v3.0 datasets that LeRobot itself (0.4.4) opens.

The layout follows what ``LeRobotDataset.create / save_episode / finalize`` writes:

* ``meta/info.json`` (codebase_version "v3.0", features, paths, totals),
* ``meta/tasks.parquet`` (task text as the pandas index, column ``task_index``),
* ``meta/episodes/chunk-000/file-000.parquet`` (one row per episode: tasks, length,
  data file indices, global row range, per camera the video file indices and the
  episode's ``from_timestamp``/``to_timestamp``, and per-episode ``stats/...``),
* ``meta/stats.json`` (min, max, mean, std, count, q01, q10, q50, q90, q99 per feature),
* ``data/chunk-000/file-000.parquet`` (one row group per episode; image-mode cameras
  as PNG in a struct ``{bytes, path}``),
* ``videos/<camera>/chunk-000/file-000.mp4`` (video mode: every episode of a camera
  in one stream, yuv420p, a keyframe every 2 frames as LeRobot encodes them).

Statistics are exact over all frames (LeRobot aggregates per-episode statistics and
samples image frames, so its numbers differ slightly); image statistics are per
channel on values scaled to [0, 1], shape [3, 1, 1].

The dataset is written into a temporary folder beside ``root`` and renamed onto it
at the end, so an interrupted write leaves nothing at ``root``. Parquet and JSON
bytes are deterministic for the same input; mp4 bytes are deterministic with the
same FFmpeg/encoder build (checked in the tests for H.264 and AV1 with one thread, and
for H.264 across processes that rendered with EGL first; x264 runs without its
macroblock-tree rate control, which reads uninitialised memory).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence, Sized
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
CAMERA_PREFIX = "observation.images."
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
_CODECS = {"h264": "libx264", "av1": "libsvtav1"}
_NUMERIC_DTYPES = ("float32", "float64", "int64", "int32", "bool")
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


@dataclass(frozen=True)
class VideoOptions:
    """How video-mode cameras are encoded."""

    codec: Literal["h264", "av1"] = "h264"  # H.264 (libx264) or AV1 (libsvtav1), both decodable by LeRobot
    crf: int = 23  # constant rate factor; lower is closer to the input (LeRobot records with 30)
    gop: int = 2  # keyframe interval in frames; 2 as LeRobot, so a seek decodes at most 2 frames
    threads: int = 1  # encoder threads; 1 keeps the bytes reproducible

    def __post_init__(self) -> None:
        if self.codec not in _CODECS:
            raise UserInputError(f"video codec: expected one of {', '.join(_CODECS)}, got {self.codec!r}")
        limit = 51 if self.codec == "h264" else 63
        if not 0 <= self.crf <= limit:
            raise UserInputError(f"video crf: expected 0..{limit} for {self.codec}, got {self.crf}")
        if self.gop < 1:
            raise UserInputError(f"video gop: expected >= 1 frames, got {self.gop}")
        if self.threads < 1:
            raise UserInputError(f"video threads: expected >= 1, got {self.threads}")


def _prepended(box: list[Any], rest: Iterator[Any]) -> Iterator[Any]:
    """The one item in ``box``, then ``rest``; the item is let go once yielded (``itertools.chain`` would keep
    it until ``rest`` ends)."""
    yield box.pop()
    yield from rest


def _key_order(first: dict[str, Any]) -> tuple[list[str], list[str], list[str]]:
    """(keys, ordered, cameras) of episode 0: cameras first, then state and action, then the others by name."""
    keys = [k for k in first if k != "task"] if isinstance(first, dict) else []
    cameras = sorted(k for k in keys if k.startswith(CAMERA_PREFIX))
    # Cameras first, then state and action, then the other arrays by name: one order for every input order.
    others = sorted(k for k in keys if not k.startswith(CAMERA_PREFIX) and k not in ("observation.state", "action"))
    ordered = cameras + [k for k in ("observation.state", "action") if k in keys] + others
    reserved = {"timestamp", "frame_index", "episode_index", "index", "task_index"} & set(keys)
    if reserved:
        raise UserInputError(
            f"episode key {min(reserved)!r} is written by the writer itself; remove it from the episode dicts"
        )
    return keys, ordered, cameras


def _check_episode(episode: Any, n: int, order: tuple[list[str], list[str], list[str]],
                   features: dict[str, dict[str, Any]], video: bool) -> None:  # fmt: skip
    """Validate episode ``n`` against episode 0's keys and the features so far (filled in from episode 0)."""
    keys, ordered, cameras = order
    if not isinstance(episode, dict) or not isinstance(episode.get("task"), str) or not episode["task"]:
        raise UserInputError(
            f"episode {n}: expected a dict with a non-empty 'task' string, got {type(episode).__name__} without one"
        )
    if sorted(k for k in episode if k != "task") != sorted(keys):
        raise UserInputError(
            f"episode {n} has keys {sorted(k for k in episode if k != 'task')}, episode 0 has {sorted(keys)}; "
            "give every episode the same keys"
        )
    lengths = {k: len(np.asarray(episode[k])) for k in ordered}
    if len(set(lengths.values())) != 1 or 0 in lengths.values():
        raise UserInputError(
            f"episode {n}: expected every array to have the same number of frames T >= 1, got {lengths}"
        )
    for key in ordered:
        array = np.asarray(episode[key])
        if key in cameras:
            if array.dtype != np.uint8 or array.ndim != 4 or array.shape[-1] != 3:
                raise UserInputError(
                    f"episode {n} {key}: expected uint8 [T, H, W, 3], got {array.dtype} {array.shape}"
                )
            shape = tuple(int(s) for s in array.shape[1:])
            if video and (shape[0] % 2 or shape[1] % 2):
                raise UserInputError(
                    f"episode {n} {key}: yuv420p video needs an even height and width, got {shape[0]}x{shape[1]}; "
                    "crop a row/column or write with video=False"
                )
            spec = {
                "dtype": "video" if video else "image",
                "shape": shape,
                "names": ["height", "width", "channels"],
            }
        else:
            if array.dtype.name not in _NUMERIC_DTYPES or array.ndim not in (1, 2):
                raise UserInputError(
                    f"episode {n} {key}: expected a [T] or [T, D] array of {', '.join(_NUMERIC_DTYPES)}, "
                    f"got {array.dtype} {array.shape}"
                )
            shape = (1,) if array.ndim == 1 else (int(array.shape[1]),)
            names = None if array.ndim == 1 else [f"{key.split('.')[-1]}_{i}" for i in range(shape[0])]
            spec = {"dtype": array.dtype.name, "shape": shape, "names": names}
        if key in features and (features[key]["shape"] != spec["shape"] or features[key]["dtype"] != spec["dtype"]):
            raise UserInputError(
                f"episode {n} {key}: {spec['dtype']} {spec['shape']} differs from episode 0's "
                f"{features[key]['dtype']} {features[key]['shape']}; "
                "every episode must have the same shapes"
            )
        features[key] = spec


def _check_episodes(episodes: Sequence[dict[str, Any]], video: bool) -> dict[str, dict[str, Any]]:
    """Validate the episodes; returns the user features {key: {dtype, shape, names}} in a fixed order."""
    if not episodes:
        raise UserInputError("write_dataset needs at least one episode; got none")
    order = _key_order(episodes[0])
    features: dict[str, dict[str, Any]] = {}
    for n, episode in enumerate(episodes):
        _check_episode(episode, n, order, features, video)
    return features


def _stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot statistics of a numeric feature, values [N] or [N, D] -> each [D] (count [1])."""
    flat = values.reshape(len(values), -1).astype(np.float64)  # (N, D)
    integer = np.issubdtype(values.dtype, np.integer)
    out = {
        # LeRobot keeps integer features' extremes as integers.
        "min": values.reshape(len(values), -1).min(axis=0).astype(np.int64) if integer else flat.min(axis=0),
        "max": values.reshape(len(values), -1).max(axis=0).astype(np.int64) if integer else flat.max(axis=0),
        "mean": flat.mean(axis=0),
        "std": flat.std(axis=0),
        "count": np.asarray([len(values)], dtype=np.int64),
    }
    for q in _QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(flat, q, axis=0)
    return out


def _image_histogram(images: np.ndarray) -> np.ndarray:
    """Per-channel counts of each uint8 value: images [N, H, W, 3] -> int64 [3, 256]."""
    return np.stack([np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)])


def _image_stats(histogram: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """LeRobot image statistics per channel on [0, 1], each [3, 1, 1], from a [3, 256] histogram.

    Exact, and what ``_stats`` would give on the pixels, without sorting millions of
    them: quantiles interpolate linearly between order statistics as ``np.quantile``.
    """
    values = np.arange(256, dtype=np.float64) / 255.0
    pixels = histogram.sum(axis=1)  # (3,)
    mean = (histogram * values).sum(axis=1) / pixels
    out = {
        "min": values[np.argmax(histogram > 0, axis=1)],
        "max": values[255 - np.argmax(histogram[:, ::-1] > 0, axis=1)],
        "mean": mean,
        "std": np.sqrt((histogram * (values[None] - mean[:, None]) ** 2).sum(axis=1) / pixels),
        "count": np.asarray([frames], dtype=np.int64),
    }
    cumulative = np.cumsum(histogram, axis=1)  # (3, 256)
    for q in _QUANTILES:
        position = q * (pixels - 1)
        low, high = np.floor(position).astype(np.int64), np.ceil(position).astype(np.int64)
        # The k-th smallest pixel (0-based) is the first value whose cumulative count exceeds k.
        at_low = np.array([values[np.searchsorted(cumulative[c], low[c], side="right")] for c in range(3)])
        at_high = np.array([values[np.searchsorted(cumulative[c], high[c], side="right")] for c in range(3)])
        out[f"q{round(q * 100):02d}"] = at_low + (position - low) * (at_high - at_low)
    return {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in out.items()}  # (3, 1, 1) as LeRobot stores them


def _encode_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buffer = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise RuntimeError("OpenCV failed to encode a PNG")
    return buffer.tobytes()


def _hf_feature(spec: dict[str, Any]) -> dict[str, Any]:
    """The Hugging Face ``datasets`` feature description LeRobot stores in the parquet schema."""
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": spec["dtype"], "_type": "Value"}
    if spec["shape"] == (1,):
        return value
    return {"feature": value, "length": spec["shape"][0], "_type": "List"}


def _arrow_type(spec: dict[str, Any]) -> Any:
    import pyarrow as pa

    if spec["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
    return scalar if spec["shape"] == (1,) else pa.list_(scalar, spec["shape"][0])


def _data_schema(features: dict[str, dict[str, Any]]) -> Any:
    import pyarrow as pa

    fields = [pa.field(k, _arrow_type(s)) for k, s in features.items() if s["dtype"] != "video"]
    hf = {"info": {"features": {k: _hf_feature(s) for k, s in features.items() if s["dtype"] != "video"}}}
    return pa.schema(fields, metadata={"huggingface": json.dumps(hf)})


def _index_columns(length: int, episode: int, start: int, task: int, fps: int) -> dict[str, np.ndarray]:
    """The columns LeRobot adds to every frame of an episode, each [T]."""
    frame_index = np.arange(length, dtype=np.int64)
    return {
        "timestamp": (frame_index / fps).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(length, episode, dtype=np.int64),
        "index": start + frame_index,
        "task_index": np.full(length, task, dtype=np.int64),
    }


def _episode_table(
    episode: dict[str, Any],
    features: dict[str, dict[str, Any]],
    index: int,
    start: int,
    task: int,
    fps: int,
    schema: Any,
) -> Any:
    import pyarrow as pa

    length = len(np.asarray(episode[next(iter(features))]))
    columns = {}
    for key, spec in features.items():
        if spec["dtype"] == "video":
            continue
        if spec["dtype"] == "image":
            columns[key] = [
                {"bytes": _encode_png(frame), "path": f"frame_{t:06d}.png"}
                for t, frame in enumerate(np.asarray(episode[key]))
            ]
        else:
            array = np.ascontiguousarray(episode[key], dtype=spec["dtype"])
            if spec["shape"] == (1,):
                columns[key] = pa.array(array.reshape(length))
            else:
                columns[key] = pa.FixedSizeListArray.from_arrays(pa.array(array.reshape(-1)), spec["shape"][0])
    columns |= {k: pa.array(v) for k, v in _index_columns(length, index, start, task, fps).items()}
    return pa.Table.from_pydict(columns, schema=schema)


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes a frame indexed by task text (pandas itself is not needed)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema(
        [("task_index", pa.int64()), ("__index_level_0__", pa.large_string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    table = pa.Table.from_pydict({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}, schema=schema)
    pq.write_table(table, path)


def _encode_video(path: Path, frames: list[np.ndarray], fps: int, options: VideoOptions) -> None:
    """Encode frames (each uint8 [T_e, H, W, 3]) as one continuous mp4 stream."""
    import av

    height, width = frames[0].shape[1:3]
    codec_options = {"g": str(options.gop), "crf": str(options.crf)}
    if options.codec == "av1":
        # SVT-AV1 prints its configuration to stderr unless told otherwise (1 = errors only).
        os.environ.setdefault("SVT_LOG", "1")
        codec_options["preset"] = "12"  # LeRobot's speed preset for libsvtav1
        codec_options["svtav1-params"] = f"lp={options.threads}"
    else:
        codec_options["threads"] = str(options.threads)
        # x264's macroblock-tree rate control reads an uninitialised stack buffer on
        # small frames (valgrind: "use of uninitialised value ... created by a stack
        # allocation" under the lookahead), so its output followed whatever an earlier
        # library, such as the EGL renderer, had left on the stack: the same frames gave
        # different mp4s in different processes. Without it the bytes depend on the frames only.
        codec_options["mbtree"] = "0"
    path.parent.mkdir(parents=True, exist_ok=True)
    # bitexact keeps FFmpeg's version string out of the file; faststart puts the index
    # first, as LeRobot's files have it.
    with av.open(str(path), "w", options={"fflags": "+bitexact", "movflags": "+faststart"}) as container:
        stream = container.add_stream(_CODECS[options.codec], rate=Fraction(fps), options=codec_options)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.codec_context.time_base = Fraction(1, fps)
        pts = 0
        for episode_frames in frames:
            for image in episode_frames:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
                frame.pts = pts
                frame.time_base = Fraction(1, fps)
                pts += 1
                for packet in stream.encode(frame):
                    container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _json_ready(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {key: {name: value.tolist() for name, value in entry.items()} for key, entry in stats.items()}


def write_dataset(
    root: str | Path,
    episodes: Iterable[dict[str, Any]],
    *,
    fps: int,
    video: bool,
    codec: Literal["h264", "av1"] = "h264",
    crf: int = 23,
    gop: int = 2,
    robot_type: str | None = None,
) -> Path:
    """Write episodes as a LeRobot v3.0 dataset at ``root`` (which must not exist yet).

    Each episode is a dict: ``task`` (str), ``observation.images.<cam>`` uint8
    [T, H, W, 3], ``observation.state`` [T, S], ``action`` [T, A], and any other
    numeric [T] or [T, D] arrays. ``video`` chooses mp4 files (``codec`` h264 or
    av1, quality ``crf``, a keyframe every ``gop`` frames) or PNG images inside the
    parquet. ``episodes`` may be any iterable: with PNG images each episode is checked and
    written as it arrives and only its numbers are kept (for the statistics), so a generator
    writes a dataset larger than memory; video keeps them all (one mp4 per camera). Returns ``root``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    target = Path(root)
    if target.exists():
        raise UserInputError(f"{target} already exists; write the dataset to a new folder or remove the old one first")
    if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or fps < 1:
        raise UserInputError(f"fps: expected a whole number >= 1 (LeRobot stores an integer), got {fps!r}")
    options = VideoOptions(codec=codec, crf=crf, gop=gop)
    if video:
        # One mp4 per camera holds every episode's frames, encoded after the tables: keep them all.
        episodes = list(episodes)
        features = _check_episodes(episodes, video)
        first = episodes[0]
        stream: Iterator[dict[str, Any]] = iter(episodes)
    else:
        # PNG frames go into the table episode by episode: check each as it arrives and keep none of its images.
        stream = iter(episodes)
        first = next(stream, None)
        features = _check_episodes([first] if first is not None else [], video)
        stream = _prepended([first], stream)
    order = _key_order(first)
    del first  # the stream holds episode 0 until it is written, and nothing after
    cameras = [k for k, s in features.items() if s["dtype"] in ("image", "video")]
    videos = [k for k, s in features.items() if s["dtype"] == "video"]
    tasks: list[str] = []  # in order of first appearance

    index_features = {
        "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
        "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
        "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
        "index": {"dtype": "int64", "shape": (1,), "names": None},
        "task_index": {"dtype": "int64", "shape": (1,), "names": None},
    }
    all_features = {**features, **index_features}
    for key in videos:
        h, w, c = features[key]["shape"]
        features[key]["info"] = {
            "video.height": h,
            "video.width": w,
            "video.codec": codec,
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": int(fps),
            "video.channels": c,
            "has_audio": False,
        }

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        schema = _data_schema(all_features)
        data_file = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True)
        lengths: list[int] = []
        starts: list[int] = []
        episode_rows: list[dict[str, Any]] = []
        totals: dict[str, np.ndarray] = {}  # camera -> pixel histogram over all episodes
        numeric_all: dict[str, list[np.ndarray]] = {}  # feature -> each episode's values
        total_hint = len(episodes) if isinstance(episodes, Sized) else None
        with pq.ParquetWriter(data_file, schema) as writer:
            for n, episode in enumerate(tqdm(stream, desc="writing episodes", unit="ep", total=total_hint, disable=None)):
                if n and not video:
                    _check_episode(episode, n, order, features, video)
                if episode["task"] not in tasks:
                    tasks.append(episode["task"])
                task = tasks.index(episode["task"])
                starts.append(starts[-1] + lengths[-1] if starts else 0)
                lengths.append(len(np.asarray(episode[cameras[0] if cameras else next(iter(features))])))
                table = _episode_table(episode, features, n, int(starts[n]), task, int(fps), schema)
                writer.write_table(table)
                row: dict[str, Any] = {
                    "episode_index": n,
                    "tasks": [episode["task"]],
                    "length": lengths[n],
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": int(starts[n]),
                    "dataset_to_index": int(starts[n] + lengths[n]),
                }
                for key in videos:
                    row[f"videos/{key}/chunk_index"] = 0
                    row[f"videos/{key}/file_index"] = 0
                    row[f"videos/{key}/from_timestamp"] = float(starts[n]) / fps
                    row[f"videos/{key}/to_timestamp"] = float(starts[n] + lengths[n]) / fps
                numeric = {k: np.asarray(episode[k]) for k in features if k not in cameras}
                numeric |= _index_columns(lengths[n], n, int(starts[n]), task, int(fps))
                for key, values in numeric.items():
                    numeric_all.setdefault(key, []).append(values)
                histograms = {k: _image_histogram(np.asarray(episode[k])) for k in cameras}
                for key, histogram in histograms.items():
                    totals[key] = totals.get(key, 0) + histogram
                per_episode = {k: _image_stats(h, lengths[n]) for k, h in histograms.items()}
                per_episode |= {k: _stats(v) for k, v in numeric.items()}
                for key, entry in per_episode.items():
                    for name, value in entry.items():
                        row[f"stats/{key}/{name}"] = value.tolist()
                row["meta/episodes/chunk_index"] = 0
                row["meta/episodes/file_index"] = 0
                episode_rows.append(row)

        for key in videos:
            _encode_video(
                tmp / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                [np.asarray(e[key]) for e in episodes],
                int(fps),
                options,
            )

        episodes_file = tmp / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        episodes_file.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(episode_rows), episodes_file)
        _write_tasks(tmp / "meta" / "tasks.parquet", tasks)

        total = int(sum(lengths))
        stats = {k: _image_stats(totals[k], total) for k in cameras}
        stats |= {k: _stats(np.concatenate(v)) for k, v in numeric_all.items()}
        (tmp / "meta" / "stats.json").write_text(json.dumps(_json_ready(stats), indent=4) + "\n", encoding="utf-8")

        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": len(lengths),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": int(fps),
            "splits": {"train": f"0:{len(lengths)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if videos else None,
            "features": {k: {**s, "shape": list(s["shape"])} for k, s in all_features.items()},
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4, ensure_ascii=False) + "\n", encoding="utf-8")
        os.chmod(tmp, 0o755)  # mkdtemp makes a private folder; a dataset is meant to be shared
        os.rename(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(tmp)
        raise
    logger.info("wrote %d episodes (%d frames) to %s", len(lengths), total, target)
    return target
