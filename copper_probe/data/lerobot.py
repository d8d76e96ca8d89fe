"""Read LeRobot datasets (format v2.1 and v3.0) from a local folder.

Only pyarrow, PyAV and OpenCV are used; the ``lerobot`` package is never imported, so
the reader installs beside whatever torch a checkpoint needs.

Layouts (``meta/info.json`` names the version in ``codebase_version``):

* v2.1: ``meta/episodes.jsonl`` (episode_index, tasks, length), ``meta/tasks.jsonl``
  (task_index, task), one parquet per episode at ``info["data_path"]`` and one mp4
  per episode and camera at ``info["video_path"]``, both formatted with
  ``episode_chunk = episode_index // chunks_size``.
* v3.0: ``meta/episodes/chunk-XXX/file-XXX.parquet`` (one row per episode with the
  data file indices and, per camera, the video file indices and the episode's
  ``from_timestamp``/``to_timestamp`` inside the concatenated mp4),
  ``meta/tasks.parquet`` (the task text is the pandas index, ``task_index`` a
  column), several episodes per data parquet and per mp4.

Image-mode cameras are PNG (or JPEG) bytes in a parquet struct ``{bytes, path}``.
Video frames are matched by timestamp: frame ``i`` of an episode lies at
``from_timestamp + i / fps`` in its mp4, accepted within half a frame.
"""

from __future__ import annotations

import json
import logging
import math
import string
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np

from copper_probe.data.cameras import map_cameras
from copper_probe.errors import UserInputError

logger = logging.getLogger(__name__)

SUPPORTED_VERSIONS: tuple[str, ...] = ("v2.1", "v3.0")


@dataclass(frozen=True)
class CameraInfo:
    """One camera stream of a dataset."""

    key: str  # full feature key, e.g. "observation.images.wrist_image"
    height: int  # pixels
    width: int  # pixels
    channels: int  # 3 for RGB
    storage: Literal["video", "image"]  # mp4 files, or encoded images inside the parquet
    codec: str | None  # video codec named by info.json ("av1", "h264", ...); None for images


@dataclass(frozen=True)
class EpisodeInfo:
    """One episode as listed by the dataset's metadata."""

    episode_index: int  # the dataset's own episode id
    length: int  # number of frames
    task_indices: tuple[int, ...]  # indices into LeRobotDataset.tasks, in metadata order
    tasks: tuple[str, ...]  # the instruction texts, same order

    @property
    def task_index(self) -> int:
        """The episode's first (normally only) task index."""
        return self.task_indices[0]

    @property
    def task(self) -> str:
        """The episode's first (normally only) instruction."""
        return self.tasks[0]


@dataclass(frozen=True)
class _VideoSpan:
    """Where an episode of one camera lies in an mp4."""

    path: Path  # the mp4
    from_timestamp: float  # seconds into the file where the episode's frame 0 lies
    to_timestamp: float  # seconds into the file where the episode ends


@dataclass(frozen=True)
class _EpisodeFiles:
    """The files holding one episode."""

    data: Path  # parquet with the episode's rows
    videos: dict[str, _VideoSpan]  # camera key -> span; video-mode cameras only


def _read_json(path: Path, expect: type | None = None) -> Any:
    """A metadata JSON file; with ``expect``, its top level must be of that type."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        if isinstance(exc, FileNotFoundError) and not path.is_symlink():
            raise UserInputError(
                f"expected the LeRobot metadata file {path}, found nothing; "
                "point at the dataset's root folder (the one holding meta/)"
            ) from None
        raise UserInputError(
            f"cannot read the LeRobot metadata file {path} ({exc.strerror or type(exc).__name__}"
            f"{'; it is a symlink that resolves to nothing' if path.is_symlink() else ''}); restore the file from "
            "the original dataset"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise UserInputError(f"{path} is not valid JSON ({exc}); restore the file from the original dataset") from None
    if expect is not None and not isinstance(value, expect):
        raise UserInputError(
            f"{path}: expected a JSON {'object' if expect is dict else expect.__name__}, found a "
            f"{type(value).__name__}; restore the file from the original dataset"
        )
    return value


# The fields a LeRobot path template may use, and the widest zero-padding a sane one asks for.
_PATH_FIELDS = {"episode_chunk", "episode_index", "video_key", "chunk_index", "file_index"}
_MAX_PATH_WIDTH = 32


def path_template(info: dict[str, Any], key: str, default: str, where: Path) -> str:
    """``info[key]`` (or ``default``) checked as a LeRobot path template: known fields, small widths, relative.

    Raises:
        UserInputError: not a string, an unknown field, an absurd format spec, or a path leaving the dataset.
    """
    template = info.get(key) or default
    if not isinstance(template, str):
        raise UserInputError(f"{where}: {key} must be a path template string, found {type(template).__name__}")
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as exc:
        raise UserInputError(f"{where}: {key} {template!r} is not a format template ({exc}); fix the metadata") from None
    for _, field, spec, conversion in parts:
        if field is None:
            continue
        if field not in _PATH_FIELDS:
            raise UserInputError(
                f"{where}: {key} {template!r} uses the field {{{field}}}; expected only "
                f"{', '.join(sorted(_PATH_FIELDS))}; fix the metadata"
            )
        width = "".join(ch for ch in (spec or "") if ch.isdigit())
        if conversion or (spec and not (spec.endswith("d") or spec == "")) or (width and int(width) > _MAX_PATH_WIDTH):
            raise UserInputError(
                f"{where}: {key} {template!r} has the format spec {spec!r} for {{{field}}}; expected an integer "
                f"padding such as 03d (at most {_MAX_PATH_WIDTH} wide); fix the metadata"
            )
    if template.startswith("/") or ".." in Path(template).parts:
        raise UserInputError(f"{where}: {key} {template!r} leaves the dataset folder; expected a relative path inside it")
    return template


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserInputError(
            f"expected the LeRobot v2.1 metadata file {path}, found nothing; the dataset is incomplete"
        ) from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise UserInputError(
                f"{path} line {number} is not valid JSON ({exc}); restore the file from the original dataset"
            ) from None
    return rows


def read_parquet(path: Path, columns: list[str] | None = None) -> Any:
    """Read a parquet file into a ``pyarrow.Table``, turning damage into a clear error."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise UserInputError(
            f"expected the parquet file {path}, found nothing; the dataset is incomplete, copy it again"
        )
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise UserInputError(
            f"cannot read parquet {path} ({exc}); the file is damaged, copy the dataset again"
        ) from None


# Limits on what info.json may declare: far above any robot dataset, far below what would exhaust memory.
MAX_FEATURE_DIM = 1 << 16
MAX_FEATURE_ELEMENTS = 1 << 26
_SPECIAL_DTYPES = ("video", "image", "string")


def _known_dtype(dtype: Any) -> bool:
    """A LeRobot feature dtype: video, image, string, or a numpy dtype name (float32, int64, bool, ...)."""
    if not isinstance(dtype, str):
        return False
    if dtype in _SPECIAL_DTYPES:
        return True
    try:
        return np.dtype(dtype).kind in "biuf" and dtype.isidentifier()
    except TypeError:
        return False


def _video_codecs() -> frozenset[str]:
    import av

    return frozenset(av.codecs_available)


def check_features(features: Mapping[str, Any], where: Path, fps: float | None = None) -> None:
    """info.json's ``features``: each an object with a known dtype and a bounded shape; video codecs known."""
    if not features:
        raise UserInputError(f"{where}: 'features' is empty; a LeRobot dataset declares its columns there")
    for key, feature in features.items():
        if not isinstance(feature, dict):
            raise UserInputError(
                f"{where}: feature {key!r} must be an object with dtype and shape, got {type(feature).__name__}; "
                "the metadata is damaged"
            )
        dtype, shape = feature.get("dtype"), feature.get("shape")
        if not _known_dtype(dtype):
            raise UserInputError(
                f"{where}: feature {key!r} has dtype {str(dtype)[:40]!r}; expected video, image, string or a numeric "
                "type name such as float32 or int64"
            )
        ok = isinstance(shape, list) and all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= MAX_FEATURE_DIM
                                             for s in shape)  # fmt: skip
        if not ok or math.prod(shape) > MAX_FEATURE_ELEMENTS:
            raise UserInputError(
                f"{where}: feature {key!r} has shape {str(shape)[:60]}; expected a list of integers from 1 to "
                f"{MAX_FEATURE_DIM} with at most {MAX_FEATURE_ELEMENTS} elements in all"
            )
        names = feature.get("names")
        if names is not None and not isinstance(names, (list, dict)):
            raise UserInputError(f"{where}: feature {key!r} has names {names!r}; expected a list, an object or null")
        if dtype in ("video", "image") and isinstance(names, list) and not all(isinstance(n, str) for n in names):
            raise UserInputError(f"{where}: camera {key!r} has names {names!r}; expected strings such as 'height'")
        info = feature.get("info", feature.get("video_info"))
        if info is not None and not isinstance(info, dict):
            raise UserInputError(f"{where}: feature {key!r} has info {info!r}; expected an object or null")
        codec = (info or {}).get("video.codec")
        video_fps = (info or {}).get("video.fps")
        if dtype == "video" and video_fps is not None and fps is not None:
            if isinstance(video_fps, bool) or not isinstance(video_fps, (int, float)) or abs(video_fps - fps) > 1e-6 * fps:
                raise UserInputError(
                    f"{where}: camera {key!r} declares video.fps {video_fps!r} but the dataset's fps is {fps:g}; "
                    "the metadata contradicts itself: fix it or copy the dataset again"
                )
        if dtype == "video" and codec is not None:
            if not isinstance(codec, str) or codec not in _video_codecs():
                raise UserInputError(
                    f"{where}: camera {key!r} declares video codec {codec!r}, which no installed decoder knows "
                    "(LeRobot writes av1, h264 or hevc); fix the metadata or install an FFmpeg that decodes it"
                )


def _task_list(value: Any, where: Path, episode: int) -> tuple[str, ...]:
    """An episode's ``tasks``: a list of task strings (a bare string would read as its characters)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or not all(isinstance(t, str) for t in value):
        raise UserInputError(
            f"{where}: episode {episode} has tasks {str(value)[:60]!r}; expected a list of task strings, "
            "e.g. [\"lift the cube\"]; the metadata is damaged"
        )
    return tuple(value)


def _is_numeric(arrow_type: Any) -> bool:
    """Whether a pyarrow type is numbers (or fixed lists of numbers, to any depth)."""
    import pyarrow as pa

    while pa.types.is_list(arrow_type) or pa.types.is_large_list(arrow_type) or pa.types.is_fixed_size_list(arrow_type):
        arrow_type = arrow_type.value_type
    if isinstance(arrow_type, pa.ExtensionType):
        arrow_type = arrow_type.storage_type
    return bool(pa.types.is_integer(arrow_type) or pa.types.is_floating(arrow_type) or pa.types.is_boolean(arrow_type))


def _column_to_numpy(column: Any, where: str) -> np.ndarray:
    """A numeric pyarrow column (scalars or fixed-length, possibly nested, lists) as an array.

    ``where`` names the file and column in error messages. Returns shape [rows, *feature_shape].
    """
    import pyarrow as pa

    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(array.type, pa.ExtensionType):
        array = array.storage
    if array.null_count:
        raise UserInputError(
            f"{where} has {array.null_count} missing values; "
            "LeRobot numeric columns are never empty, the dataset is damaged"
        )
    shape: list[int] = [len(array)]
    while pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        lengths = np.asarray(array.value_lengths()) if not pa.types.is_fixed_size_list(array.type) else None
        width = array.type.list_size if lengths is None else (int(lengths[0]) if len(lengths) else 0)
        if lengths is not None and len(lengths) and not (lengths == width).all():
            raise UserInputError(
                f"{where}: expected fixed-length lists, "
                f"found lengths {sorted(set(lengths.tolist()))}; "
                "the dataset is not a valid LeRobot dataset"
            )
        shape.append(width)
        array = array.flatten()
    if not _is_numeric(array.type):
        raise UserInputError(
            f"{where} holds {array.type} values, not numbers; only numeric columns are read as arrays "
            "(cameras are read with frames(), and must be declared as image or video in info.json)"
        )
    values = array.to_numpy(zero_copy_only=False)
    return values.reshape(shape)  # (rows, *feature_shape)


class LeRobotDataset:
    """A LeRobot dataset folder, opened read-only. Use :func:`open_dataset`."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.info: dict[str, Any] = _read_json(root / "meta" / "info.json", expect=dict)
        version = self.info.get("codebase_version")
        if version not in SUPPORTED_VERSIONS:
            raise UserInputError(
                f"{root / 'meta' / 'info.json'}: expected codebase_version one of {', '.join(SUPPORTED_VERSIONS)}, "
                f"found {version!r}; convert the dataset with LeRobot's conversion scripts"
            )
        self.version: str = version
        try:
            if isinstance(self.info.get("fps"), bool):
                raise TypeError(f"fps is {self.info['fps']!r}")
            fps = float(self.info["fps"])
            # LeRobot stores an integer fps; keep it an int so JSON summaries match info.json.
            self.fps: float | int = int(fps) if fps.is_integer() else fps
            self.features: dict[str, dict[str, Any]] = dict(self.info["features"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserInputError(
                f"{root / 'meta' / 'info.json'} lacks a valid 'fps' or 'features' ({exc}); the metadata is damaged"
            ) from None
        if not self.fps > 0:
            raise UserInputError(f"{root / 'meta' / 'info.json'}: expected fps > 0, found {self.fps}; fix the metadata")
        check_features(self.features, root / "meta" / "info.json", self.fps)
        self.cameras: dict[str, CameraInfo] = self._cameras()
        try:
            if self.version == "v2.1":
                self.tasks, episodes, self._files = self._read_meta_v21()
            else:
                self.tasks, episodes, self._files = self._read_meta_v30()
        except (KeyError, TypeError, ValueError) as exc:
            raise UserInputError(
                f"the episode or task metadata in {root / 'meta'} lacks a valid field ({type(exc).__name__}: {exc}); "
                "the metadata is damaged, copy the dataset again"
            ) from None
        ids = [e.episode_index for e in episodes]
        if len(set(ids)) != len(ids):
            repeated = sorted({i for i in ids if ids.count(i) > 1})
            raise UserInputError(
                f"episode {repeated[0]} is listed twice in {root / 'meta'}; "
                "the metadata is damaged, copy the dataset again"
            )
        self.episodes: list[EpisodeInfo] = sorted(episodes, key=lambda e: e.episode_index)
        self._by_index = {e.episode_index: e for e in self.episodes}
        self._tables: dict[Path, Any] = {}
        if self.episodes:
            self._check_columns(self._files[self.episodes[0].episode_index].data)

    def _check_columns(self, path: Path) -> None:
        """A data file's columns are the features info.json declares (videos aside): read from its footer only."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not path.is_file():
            return  # reading the episode names the missing file
        try:
            names = pq.read_schema(path).names
        except (pa.ArrowException, OSError) as exc:
            raise UserInputError(f"cannot read parquet {path} ({exc}); the file is damaged, copy the dataset again") from None
        undeclared = [c for c in names if c not in self.features and not c.startswith("__")]
        absent = [k for k, f in self.features.items() if f.get("dtype") != "video" and k not in names]
        if undeclared or absent:
            what = (f"has column {undeclared[0]!r}, which info.json's features do not declare" if undeclared
                    else f"lacks the column of feature {absent[0]!r}, which info.json declares")  # fmt: skip
            raise UserInputError(
                f"{path} {what}; the metadata does not describe this data: fix it or copy the dataset again"
            )

    def __repr__(self) -> str:
        return (
            f"LeRobotDataset({str(self.root)!r}, version={self.version}, "
            f"episodes={len(self.episodes)}, cameras={list(self.cameras)})"
        )

    # ----------------------------------------------------------------- metadata

    def _cameras(self) -> dict[str, CameraInfo]:
        cameras = {}
        for key, feature in self.features.items():
            dtype = feature.get("dtype")
            if dtype not in ("video", "image"):
                continue
            shape = list(feature.get("shape", []))
            names = list(feature.get("names") or [])
            if len(shape) != 3:
                raise UserInputError(
                    f"{self.root / 'meta' / 'info.json'}: camera {key} has shape {shape}, expected 3 numbers; "
                    "fix the metadata"
                )
            # LeRobot writes names ["height", "width", "channels"]; older exports put channels first.
            if names[:1] == ["channels"] or (not names and shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4)):
                channels, height, width = shape
            else:
                height, width, channels = shape
            codec = None
            if dtype == "video":
                video_info = feature.get("info") or feature.get("video_info") or {}
                codec = video_info.get("video.codec")
            cameras[key] = CameraInfo(key, int(height), int(width), int(channels), dtype, codec)
        return cameras

    def _feature_shape(self, key: str | None) -> tuple[int, ...] | None:
        if key is None:
            return None
        return tuple(int(s) for s in self.features[key].get("shape", ()))

    @property
    def state_key(self) -> str | None:
        """The proprioceptive state feature (``observation.state``), if present."""
        return "observation.state" if "observation.state" in self.features else None

    @property
    def action_key(self) -> str | None:
        """The action feature (``action``), if present."""
        return "action" if "action" in self.features else None

    @property
    def state_shape(self) -> tuple[int, ...] | None:
        """Shape of one state vector, e.g. (8,)."""
        return self._feature_shape(self.state_key)

    @property
    def action_shape(self) -> tuple[int, ...] | None:
        """Shape of one action vector, e.g. (7,)."""
        return self._feature_shape(self.action_key)

    @cached_property
    def robot_type(self) -> str | None:
        """The robot named by info.json, if any."""
        return self.info.get("robot_type")

    def _read_meta_v21(self) -> tuple[dict[int, str], list[EpisodeInfo], dict[int, _EpisodeFiles]]:
        meta = self.root / "meta"
        tasks = {int(row["task_index"]): str(row["task"]) for row in _read_jsonl(meta / "tasks.jsonl")}
        by_text = {text: index for index, text in tasks.items()}
        chunks_size = int(self.info.get("chunks_size", 1000))
        where = meta / "info.json"
        data_path = path_template(self.info, "data_path",
                                  "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", where)  # fmt: skip
        video_path = path_template(self.info, "video_path",
                                   "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4", where)  # fmt: skip
        episodes, files = [], {}
        for row in _read_jsonl(meta / "episodes.jsonl"):
            index = int(row["episode_index"])
            texts = _task_list(row.get("tasks", []), meta / "episodes.jsonl", index)
            missing = [t for t in texts if t not in by_text]
            if missing:
                raise UserInputError(
                    f"{meta / 'episodes.jsonl'}: episode {index} names task {missing[0]!r}, absent from tasks.jsonl; "
                    "the metadata is damaged"
                )
            episodes.append(EpisodeInfo(index, int(row["length"]), tuple(by_text[t] for t in texts), texts))
            chunk = index // chunks_size
            videos = {
                key: _VideoSpan(
                    self.root / video_path.format(episode_chunk=chunk, video_key=key, episode_index=index),
                    0.0,
                    math.inf,
                )
                for key, cam in self.cameras.items()
                if cam.storage == "video"
            }
            files[index] = _EpisodeFiles(self.root / data_path.format(episode_chunk=chunk, episode_index=index), videos)
        return tasks, episodes, files

    def _read_meta_v30(self) -> tuple[dict[int, str], list[EpisodeInfo], dict[int, _EpisodeFiles]]:
        import pyarrow as pa

        meta = self.root / "meta"
        tasks_table = read_parquet(meta / "tasks.parquet")
        names = tasks_table.column_names
        # pandas writes its index as a column ("task", or "__index_level_0__" when unnamed).
        text_column = "task" if "task" in names else next((n for n in names if n != "task_index"), None)
        if "task_index" not in names or text_column is None:
            raise UserInputError(
                f"{meta / 'tasks.parquet'}: expected columns task and task_index, found {names}; "
                "the metadata is damaged"
            )
        tasks = {
            int(i): str(t)
            for i, t in zip(
                tasks_table.column("task_index").to_pylist(), tasks_table.column(text_column).to_pylist(), strict=True
            )
        }
        by_text = {text: index for index, text in tasks.items()}
        episode_files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not episode_files:
            raise UserInputError(
                f"expected episode metadata in {meta / 'episodes'}/chunk-XXX/file-XXX.parquet, found none; "
                "the dataset is incomplete"
            )
        tables = []
        for path in episode_files:
            table = read_parquet(path)
            wanted = [c for c in table.column_names if not c.startswith("stats/")]
            tables.append(table.select(wanted))
        table = pa.concat_tables(tables, promote_options="default")
        columns = table.to_pydict()
        where = meta / "info.json"
        data_path = path_template(self.info, "data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                                  where)  # fmt: skip
        video_path = path_template(self.info, "video_path",
                                   "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", where)  # fmt: skip
        episodes, files = [], {}
        for row in range(table.num_rows):
            index = int(columns["episode_index"][row])
            texts = _task_list(columns["tasks"][row], meta / "episodes", index)
            missing = [t for t in texts if t not in by_text]
            if missing:
                raise UserInputError(
                    f"{meta / 'episodes'}: episode {index} names task {missing[0]!r}, absent from tasks.parquet; "
                    "the metadata is damaged"
                )
            episodes.append(EpisodeInfo(index, int(columns["length"][row]), tuple(by_text[t] for t in texts), texts))
            data = self.root / data_path.format(
                chunk_index=columns["data/chunk_index"][row], file_index=columns["data/file_index"][row]
            )
            videos = {}
            for key, cam in self.cameras.items():
                if cam.storage != "video":
                    continue
                prefix = f"videos/{key}/"
                if prefix + "chunk_index" not in columns:
                    raise UserInputError(
                        f"{meta / 'episodes'}: camera {key} has no video file columns; the metadata is damaged"
                    )
                path = self.root / video_path.format(
                    video_key=key,
                    chunk_index=columns[prefix + "chunk_index"][row],
                    file_index=columns[prefix + "file_index"][row],
                )
                videos[key] = _VideoSpan(
                    path, float(columns[prefix + "from_timestamp"][row]), float(columns[prefix + "to_timestamp"][row])
                )
            files[index] = _EpisodeFiles(data, videos)
        return tasks, episodes, files

    # ----------------------------------------------------------------- access

    def episode(self, episode: int) -> EpisodeInfo:
        """The metadata of one episode; a clear error when it does not exist."""
        try:
            return self._by_index[int(episode)]
        except KeyError:
            ids = [e.episode_index for e in self.episodes]
            shown = f"{ids[0]}..{ids[-1]}" if ids else "none"
            raise UserInputError(
                f"episode {episode} does not exist in {self.root} (episodes: {shown}, {len(ids)} in all); "
                "pick one listed by 'copper-probe dataset'"
            ) from None

    def _episode_rows(self, episode: int, columns: list[str] | None = None) -> Any:
        import pyarrow.compute as pc

        info = self.episode(episode)
        path = self._files[info.episode_index].data
        if path not in self._tables:
            self._check_columns(path)
            self._tables = {path: read_parquet(path)}  # one file at a time bounds memory for big datasets
        table = self._tables[path]
        if "episode_index" not in table.column_names:
            raise UserInputError(f"{path} has no episode_index column; it is not a LeRobot data file")
        rows = table.filter(pc.equal(table.column("episode_index"), info.episode_index))
        if "frame_index" in rows.column_names:
            rows = rows.sort_by("frame_index")
        if rows.num_rows != info.length:
            raise UserInputError(
                f"{path}: episode {info.episode_index} has {rows.num_rows} rows but the metadata says {info.length}; "
                "the dataset is damaged, copy it again"
            )
        if "task_index" in rows.column_names:
            used = {int(t) for t in pc.unique(rows.column("task_index")).to_pylist() if t is not None}
            unknown = sorted(used - set(self.tasks))
            if unknown:
                raise UserInputError(
                    f"{path}: episode {info.episode_index} has frames of task_index {unknown[0]}, which names no task "
                    f"(tasks: {', '.join(str(i) for i in sorted(self.tasks))}); the dataset is damaged, copy it again"
                )
            other = sorted(used - set(info.task_indices))
            if other:
                raise UserInputError(
                    f"{path}: episode {info.episode_index} has frames of task {other[0]} ({self.tasks[other[0]]!r}), "
                    f"but its metadata lists only {list(info.tasks)}; the data and metadata disagree, copy the "
                    "dataset again"
                )
        if "frame_index" in rows.column_names:
            frame_index = rows.column("frame_index").to_numpy()
            if not np.array_equal(frame_index, np.arange(info.length)):
                raise UserInputError(
                    f"{path}: episode {info.episode_index} has frame_index values other than 0..{info.length - 1} "
                    "(repeated or missing frames); the dataset is damaged, copy it again"
                )
        if columns is not None:
            rows = rows.select(columns)
        return rows

    def table(self, episode: int, columns: list[str] | None = None) -> dict[str, np.ndarray]:
        """The numeric columns of one episode, in frame order.

        Returns {column: array [T, *feature_shape]}: by default every non-image column,
        e.g. ``observation.state`` [T, S], ``action`` [T, A], ``timestamp`` [T],
        ``frame_index`` [T], ``task_index`` [T].
        """
        rows = self._episode_rows(episode)
        if columns is None:
            columns = [c for c in rows.column_names if c not in self.cameras and _is_numeric(rows.schema.field(c).type)]
        missing = [c for c in columns if c not in rows.column_names]
        if missing:
            raise UserInputError(
                f"column {missing[0]!r} is not in {self._files[int(episode)].data} "
                f"(columns: {', '.join(rows.column_names)}); pick one of those"
            )
        images = [c for c in columns if c in self.cameras]
        if images:
            raise UserInputError(f"column {images[0]!r} is a camera; read it with frames(), not table()")
        path = self._files[int(episode)].data
        out = {c: _column_to_numpy(rows.column(c), f"{path} column {c}") for c in columns}
        for c, values in out.items():
            declared = tuple(self.features[c]["shape"]) if c in self.features else None
            held = tuple(values.shape[1:])
            # A scalar column is declared [1] by LeRobot; its values come back as [T].
            if declared is not None and held != declared and not (declared == (1,) and held == ()):
                raise UserInputError(
                    f"{path} column {c}: info.json declares shape {list(declared)}, the data holds "
                    f"{list(values.shape[1:]) or [1]} per frame; the metadata does not describe this data, fix it or "
                    "copy the dataset again"
                )
        return out

    def action_chunk(self, episode: int, t: int, horizon: int) -> np.ndarray:
        """The actions a_{t:t+horizon} of one episode, shape [horizon, A]."""
        if self.action_key is None:
            raise UserInputError(
                f"{self.root} has no 'action' feature (features: {', '.join(self.features)}); "
                "use a dataset with actions"
            )
        if horizon < 1:
            raise UserInputError(f"expected horizon >= 1, got {horizon}")
        length = self.episode(episode).length
        if horizon > length:
            raise UserInputError(
                f"an action chunk of {horizon} is longer than episode {episode} ({length} frames); "
                f"use horizon <= {length}"
            )
        if not 0 <= t <= length - horizon:
            raise UserInputError(
                f"an action chunk of {horizon} from frame {t} needs frames {t}..{t + horizon - 1}, "
                f"but episode {episode} has frames 0..{length - 1}; "
                f"use t <= {length - horizon}"
            )
        actions = self.table(episode, [self.action_key])[self.action_key]
        return actions[t : t + horizon]

    def resolve_cameras(self, cameras: list[str] | None) -> list[str]:
        """Full camera keys for ``cameras`` (full keys or suffixes); all cameras when None."""
        if cameras is None:
            return list(self.cameras)

        return map_cameras(list(self.cameras), cameras)

    def frames(
        self, episode: int, frame_ids: list[int] | np.ndarray, cameras: list[str] | None = None
    ) -> dict[str, np.ndarray]:
        """Decode the frames ``frame_ids`` of one episode.

        Only the requested frames are decoded (plus, for video, the frames between a
        keyframe and each requested one). Returns {camera key: uint8 [n, H, W, 3]} in
        the order of ``frame_ids``; ``cameras`` takes full keys or suffixes.
        """
        info = self.episode(episode)
        ids = [int(i) for i in np.asarray(frame_ids).reshape(-1)]
        bad = [i for i in ids if not 0 <= i < info.length]
        if bad:
            raise UserInputError(
                f"frame {bad[0]} is past the end of episode {info.episode_index}, "
                f"which has frames 0..{info.length - 1}; ask for frames inside it"
            )
        keys = self.resolve_cameras(cameras)
        out = {}
        for key in keys:
            cam = self.cameras[key]
            if cam.storage == "image":
                out[key] = self._image_frames(info, key, ids)
            else:
                out[key] = _decode_video_frames(self._files[info.episode_index].videos[key], ids, self.fps, cam)
        return out

    def _image_frames(self, info: EpisodeInfo, key: str, ids: list[int]) -> np.ndarray:
        import cv2

        rows = self._episode_rows(info.episode_index, [key])
        cam = self.cameras[key]
        column = rows.column(key)
        path = self._files[info.episode_index].data
        result = np.empty((len(ids), cam.height, cam.width, 3), dtype=np.uint8)
        for n, frame in enumerate(ids):
            cell = column[frame].as_py()
            data = cell.get("bytes") if isinstance(cell, dict) else None
            if not data:
                raise UserInputError(
                    f"{path}: camera {key} frame {frame} of episode {info.episode_index} holds no embedded "
                    "image bytes; re-export the dataset with images embedded"
                )
            image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise UserInputError(
                    f"{path}: camera {key} frame {frame} of episode {info.episode_index} is not a decodable image; "
                    "the file is damaged"
                )
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            if image.shape[:2] != (cam.height, cam.width):
                raise UserInputError(
                    f"{path}: camera {key} frame {frame} is {image.shape[0]}x{image.shape[1]}, "
                    f"info.json says {cam.height}x{cam.width}; fix the metadata"
                )
            result[n] = image
        return result


def _decode_video_frames(span: _VideoSpan, ids: list[int], fps: float, cam: CameraInfo) -> np.ndarray:
    """Decode frames ``ids`` of an episode from its mp4; returns uint8 [n, H, W, 3]."""
    import av

    if not span.path.is_file():
        raise UserInputError(
            f"expected the video {span.path} for camera {cam.key}, found nothing; the dataset is incomplete, "
            "copy it again"
        )
    half = 0.5 / fps
    pending = sorted(set(ids))
    times = {i: span.from_timestamp + i / fps for i in pending}
    found: dict[int, np.ndarray] = {}
    decoded = 0  # frames the decoder produced, to show that only the wanted stretch is decoded
    try:
        with av.open(str(span.path)) as container:
            if not container.streams.video:
                raise UserInputError(f"{span.path} holds no video stream; the file is damaged, copy the dataset again")
            stream = container.streams.video[0]
            rate = float(stream.average_rate) if stream.average_rate else None
            if rate is not None and abs(rate - fps) > 0.01 * fps:
                raise UserInputError(
                    f"{span.path} runs at {rate:g} frames/s, info.json says fps {fps:g}; frames would be read at the "
                    "wrong times: fix fps in info.json or re-encode the video"
                )
            time_base = float(stream.time_base)
            frames: Any = None  # the running decoder; continued while the next wanted frame is near
            position = -math.inf  # time of the last decoded frame
            from_start = False  # whether the running decoder started at the file's beginning
            # Most frames a seek has had to decode before reaching its target (the keyframe
            # spacing seen so far): decoding forward is cheaper than a seek within that gap.
            lead_in = 0
            while pending:
                target = times[pending[0]]
                # position is -inf only on a decoder that was just (re)started: keep it.
                if frames is None or (
                    position > -math.inf and (target < position - half or (target - position) * fps > lead_in + 1.5)
                ):
                    # backward=True lands on the keyframe at or before the target.
                    container.seek(max(0, round(target / time_base)), stream=stream, backward=True, any_frame=False)
                    frames, position, from_start = container.decode(stream), -math.inf, target <= 0
                fresh = after_seek = position == -math.inf
                since_start = 0
                for frame in frames:
                    if frame.time is None:
                        continue
                    decoded += 1
                    since_start += 1
                    position = frame.time
                    if position < target - half:
                        fresh = False
                        continue
                    if position <= target + half:
                        found[pending.pop(0)] = frame.to_ndarray(format="rgb24")  # (H, W, 3)
                        if after_seek:
                            lead_in = max(lead_in, since_start - 1)
                        break
                    if fresh and not from_start:
                        # The seek overshot (unusual keyframe index): decode from the beginning.
                        container.seek(0, stream=stream, backward=True, any_frame=False)
                        frames, position, from_start = container.decode(stream), -math.inf, True
                        break
                    raise UserInputError(
                        f"{span.path}: no frame at {target:.4f}s (frame {pending[0]} of camera {cam.key}); "
                        "the video does not match the episode's timestamps, re-encode the dataset"
                    )
                else:
                    raise UserInputError(
                        f"{span.path} ends at {max(position, 0.0):.4f}s, "
                        f"before frame {pending[0]} of camera {cam.key} at {target:.4f}s; "
                        "the video is shorter than its episode: the file is damaged or truncated, "
                        "copy the dataset again"
                    )
    except av.error.FFmpegError as exc:
        raise UserInputError(
            f"cannot decode video {span.path} ({exc}); the file is damaged, copy the dataset again"
        ) from None
    logger.debug("%s: decoded %d frames for %d requested", span.path.name, decoded, len(found))
    result = np.stack([found[i] for i in ids])  # (n, H, W, 3)
    if result.shape[1:3] != (cam.height, cam.width):
        raise UserInputError(
            f"{span.path}: frames are {result.shape[1]}x{result.shape[2]}, "
            f"info.json says {cam.height}x{cam.width} for {cam.key}; fix the metadata"
        )
    return result


def open_dataset(root: str | Path) -> LeRobotDataset:
    """Open a LeRobot v2.1 or v3.0 dataset folder (the one holding ``meta/``)."""
    path = Path(root)
    if not path.is_dir():
        raise UserInputError(
            f"expected a LeRobot dataset folder, {path} does not exist or is not a folder; "
            "give the folder that holds meta/info.json"
        )
    return LeRobotDataset(path)
