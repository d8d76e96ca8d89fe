"""A dataset whose metadata and data disagree is refused with a line naming both sides, not read quietly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from copper_probe.data.lerobot import open_dataset
from copper_probe.errors import UserInputError

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot" / "written_h264"
DATA = Path("data/chunk-000/file-000.parquet")
EPISODES = Path("meta/episodes/chunk-000/file-000.parquet")


@pytest.fixture
def ds(tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    return root


def _info(root, change):
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    change(info)
    path.write_text(json.dumps(info))


def _rewrite(path: Path, column: str, values) -> None:
    table = pq.read_table(path)
    i = table.column_names.index(column)
    field = table.schema.field(i)
    table = table.set_column(i, field.name, pa.array(values, type=field.type))
    pq.write_table(table, path)


def test_the_intact_fixture_reads(ds):
    d = open_dataset(ds)
    assert d.table(0)["observation.state"].shape == (10, 4)


def test_a_declared_shape_the_data_does_not_have(ds):
    _info(ds, lambda info: info["features"]["observation.state"].update(shape=[50]))
    d = open_dataset(ds)
    with pytest.raises(UserInputError, match=r"column observation.state: info.json declares shape \[50\], the data "
                                             r"holds \[4\] per frame"):  # fmt: skip
        d.table(0)
    with pytest.raises(UserInputError, match=r"declares shape \[50\]"):
        d.table(0, ["observation.state"])  # the column alone, as extraction reads it


def test_a_frame_task_index_that_names_no_task(ds):
    n = pq.read_table(ds / DATA).num_rows
    _rewrite(ds / DATA, "task_index", [7] * n)
    with pytest.raises(UserInputError, match=r"episode 0 has frames of task_index 7, which names no task \(tasks: 0, 1\)"):
        open_dataset(ds).table(0)


def test_frames_of_another_task_than_the_episodes_metadata(ds):
    n = pq.read_table(ds / DATA).num_rows
    _rewrite(ds / DATA, "task_index", [1] * n)  # episode 0 is "push the red block to the left" (task 0)
    with pytest.raises(UserInputError, match=r"episode 0 has frames of task 1 \('lift the cube'\), but its metadata "
                                             r"lists only \['push the red block to the left'\]"):  # fmt: skip
        open_dataset(ds).table(0)


def test_an_episode_whose_tasks_are_a_bare_string(ds):
    table = pq.read_table(ds / EPISODES)
    i = table.column_names.index("tasks")
    texts = [t[0] for t in table.column("tasks").to_pylist()]
    pq.write_table(table.set_column(i, "tasks", pa.array(texts, type=pa.string())), ds / EPISODES)
    with pytest.raises(UserInputError, match=r"episode 0 has tasks 'push the red block to the left'; expected a list "
                                             r"of task strings"):  # fmt: skip
        open_dataset(ds)


def test_an_unknown_video_codec(ds):
    _info(ds, lambda info: info["features"]["observation.images.image"]["info"].update({"video.codec": "h266x"}))
    with pytest.raises(UserInputError, match=r"camera 'observation.images.image' declares video codec 'h266x', which "
                                             r"no installed decoder knows"):  # fmt: skip
        open_dataset(ds)


def test_a_video_fps_that_contradicts_the_datasets(ds):
    _info(ds, lambda info: info["features"]["observation.images.image"]["info"].update({"video.fps": 30}))
    with pytest.raises(UserInputError, match=r"declares video.fps 30 but the dataset's fps is 10"):
        open_dataset(ds)


def test_a_dataset_fps_the_videos_do_not_run_at(ds):
    def twenty(info):
        info["fps"] = 20
        for feature in info["features"].values():
            if feature.get("dtype") == "video":
                feature["info"]["video.fps"] = 20

    _info(ds, twenty)
    d = open_dataset(ds)
    with pytest.raises(UserInputError, match=r"runs at 10 frames/s, info.json says fps 20; frames would be read at "
                                             r"the wrong times"):  # fmt: skip
        d.frames(0, [0, 1])


@pytest.mark.parametrize(("change", "message"), [
    (lambda i: i["features"].pop("observation.state"),
     r"has column 'observation.state', which info.json's features do not declare"),
    (lambda i: i["features"].update({"observation.effort": {"dtype": "float32", "shape": [3], "names": None}}),
     r"lacks the column of feature 'observation.effort', which info.json declares"),
    (lambda i: i.update(features={}), r"'features' is empty"),
    (lambda i: i.update(fps=True), r"lacks a valid 'fps' or 'features'"),
    (lambda i: i["features"]["action"].update(dtype="complex64"), r"feature 'action' has dtype 'complex64'"),
    (lambda i: i["features"]["action"].update(shape=[10**9]), r"feature 'action' has shape \[1000000000\]; expected"),
    (lambda i: i["features"]["action"].update(shape="3"), r"feature 'action' has shape 3; expected a list"),
    (lambda i: i["features"].update(action=[3]), r"feature 'action' must be an object with dtype and shape"),
    (lambda i: i["features"]["observation.images.image"].update(names=[1, 2, 3]),
     r"camera 'observation.images.image' has names \[1, 2, 3\]; expected strings"),
])  # fmt: skip
def test_features_that_do_not_describe_the_data(ds, change, message):
    _info(ds, change)
    with pytest.raises(UserInputError, match=message):
        open_dataset(ds)
