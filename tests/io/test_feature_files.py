import json
import pickle

import numpy as np
import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.io import (
    load_export,
    load_feature_file,
    load_representations,
    save_feature_file,
    write_export,
)
from copper_probe.io.export import ExportWriter
from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
from copper_probe.io.table import RepresentationTable


def _small():
    return synthetic_table(SyntheticSpec(tasks=2, episodes_per_task=2, frames=14, frames_per_episode=3, horizon=2))


def _assert_tables_equal(a: RepresentationTable, b: RepresentationTable):
    assert set(a.reps) == set(b.reps)
    for k in a.reps:
        assert torch.equal(a.reps[k], b.reps[k])
    for f in ("episode", "frame", "task", "action"):
        assert torch.equal(getattr(a, f), getattr(b, f))
    assert a.variant == b.variant
    assert a.perturbed.names == b.perturbed.names
    assert torch.equal(a.perturbed.row, b.perturbed.row) and torch.equal(a.perturbed.kind, b.perturbed.kind)
    for k in a.perturbed.reps:
        assert torch.equal(a.perturbed.reps[k], b.perturbed.reps[k])


@pytest.mark.parametrize("suffix", [".npz", ".safetensors"])
def test_feature_file_round_trip_is_exact_and_deterministic(tmp_path, suffix):
    t = _small()
    p1 = save_feature_file(t, tmp_path / f"a{suffix}")
    p2 = save_feature_file(t, tmp_path / f"b{suffix}")
    assert p1.read_bytes() == p2.read_bytes()
    back = load_feature_file(p1)
    _assert_tables_equal(t, back)
    assert back.source["format"] == f"feature-file/{suffix[1:]}" and len(back.source["sha256"]) == 64


def test_npz_written_by_plain_numpy_is_read(tmp_path):
    p = tmp_path / "plain.npz"
    np.savez(p, z=np.ones((4, 3, 2), np.float16), episode=np.array([0, 0, 1, 1], np.int32), frame=np.array([0, 1, 0, 1]),
             variant=np.array("full"), **{"perturbed.z": np.full((1, 3, 2), 2.0, np.float32), "perturbed.row": np.array([2]),
                                          "perturbed.kind": np.array([0]), "perturbed.names": np.array(["blur"]),
                                          "extra.note": np.array([1])})
    t = load_representations(p)
    assert t.reps["z"].dtype == torch.float32 and t.variant == "full" and t.perturbed.names == ("blur",)


def test_safetensors_metadata_names_are_comma_separated(tmp_path):
    from safetensors.numpy import save_file

    p = tmp_path / "f.safetensors"
    save_file({"v": np.ones((2, 4), np.float32), "episode": np.array([0, 1]), "frame": np.array([0, 0]),
               "perturbed.v": np.ones((2, 4), np.float32), "perturbed.row": np.array([0, 1]), "perturbed.kind": np.array([0, 1])},
              str(p), metadata={"perturbed.names": "camera_shift,blur", "variant": "no_future"})
    t = load_representations(p)
    assert t.perturbed.names == ("camera_shift", "blur") and t.variant == "no_future"


def test_export_round_trip_and_shards(tmp_path):
    t = _small()
    from copper_probe.io.table import PerturbedViews

    halves = []
    for eps in ((0, 1), (2, 3)):
        rows = torch.isin(t.episode, torch.tensor(eps)).nonzero()[:, 0]
        local = {int(r): i for i, r in enumerate(rows.tolist())}
        pm = torch.isin(t.perturbed.row, rows)
        halves.append(RepresentationTable(
            reps={k: v[rows] for k, v in t.reps.items()}, episode=t.episode[rows], frame=t.frame[rows],
            task=t.task[rows], action=t.action[rows], variant=t.variant,
            perturbed=PerturbedViews(reps={k: v[pm] for k, v in t.perturbed.reps.items()},
                                     row=torch.tensor([local[int(r)] for r in t.perturbed.row[pm]]),
                                     kind=t.perturbed.kind[pm], names=t.perturbed.names)))
    root = write_export(tmp_path / "exp", halves, provenance={"checkpoint": {"path": "ckpt/", "sha256": "ab"}})
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["rows"] == t.num_rows and len(manifest["shards"]) == 2
    back = load_export(root)
    _assert_tables_equal(t, back)
    assert back.source["provenance"]["checkpoint"]["sha256"] == "ab"
    with pytest.raises(UserInputError, match="already holds a complete export"):
        ExportWriter(root)
    # Resuming sees the finished shards and drops half-written temporaries.
    (root / "shards" / ".shard-00002.safetensors.123.tmp").write_bytes(b"partial")
    done = ExportWriter(root, overwrite=True).completed_shards()
    assert sorted(done) == [0, 1] and done[1]["episodes"] == [2, 3]
    assert not list((root / "shards").glob(".*.tmp"))


def test_export_errors(tmp_path):
    t = _small()
    root = write_export(tmp_path / "exp", [t])
    shard = root / "shards" / "shard-00000.safetensors"
    data = shard.read_bytes()
    shard.write_bytes(data[:-10])
    with pytest.raises(UserInputError, match="does not match the hash"):
        load_export(root)
    shard.unlink()
    with pytest.raises(UserInputError, match="is missing; rerun"):
        load_export(root)
    (root / "manifest.json").unlink()
    with pytest.raises(UserInputError, match="is not a complete export"):
        load_representations(root)
    (tmp_path / "plain").mkdir()
    with pytest.raises(UserInputError, match="is a directory but not an export"):
        load_representations(tmp_path / "plain")
    bad = tmp_path / "bad"
    (bad / "shards").mkdir(parents=True)
    (bad / "manifest.json").write_text(json.dumps({"format": "other", "format_version": 9}))
    with pytest.raises(UserInputError, match="expected format copper-probe-export version 1"):
        load_export(bad)


def _npz(tmp_path, **arrays):
    p = tmp_path / "f.npz"
    np.savez(p, **arrays)
    return p


BASE = {"z": np.ones((4, 2), np.float32), "episode": np.array([0, 0, 1, 1]), "frame": np.array([0, 1, 0, 1])}


@pytest.mark.parametrize("change,message", [
    ({"episode": None}, "missing key\\(s\\) episode"),
    ({"episodes": np.array([0, 0, 1, 1])}, "unknown keys episodes"),
    ({"z": None, "Z": np.ones((4, 2))}, "unknown keys Z"),
    ({"frame": np.array([0, 1, 0])}, "mismatched lengths \\(episode 4, frame 3, z 4 rows\\)"),
    ({"z": np.ones((3, 2), np.float32)}, "mismatched lengths \\(episode 4, frame 4, z 3 rows\\)"),
    ({"z": np.array([[1, 2]] * 4, np.float32) * np.array([[1], [1], [np.nan], [1]], np.float32)}, "'z' has NaN or inf values \\(first at row 2\\)"),
    ({"frame": np.array([0, 1, 1, 1])}, "duplicate row for episode 1 frame 1"),
    ({"task": np.array([0, 0, -1, -1])}, "'task' has negative ids"),
    ({"episode": np.array([0.0, 0, 1, 1])}, "'episode' must be an integer array"),
    ({"perturbed.z": np.ones((1, 2), np.float32), "perturbed.row": np.array([9]), "perturbed.kind": np.array([0]),
      "perturbed.names": np.array(["blur"])}, "perturbed.row holds 9, which points at no clean row"),
    ({"perturbed.z": np.ones((1, 2), np.float32), "perturbed.row": np.array([1]), "perturbed.kind": np.array([3]),
      "perturbed.names": np.array(["blur"])}, "perturbed.kind holds 3, an unknown kind"),
    ({"perturbed.z": np.ones((1, 2), np.float32), "perturbed.row": np.array([1])}, "perturbed views need perturbed.kind, perturbed.names"),
    ({"perturbed.z": np.ones((1, 3), np.float32), "perturbed.row": np.array([1]), "perturbed.kind": np.array([0]),
      "perturbed.names": np.array(["blur"])}, "perturbed.z must have shape \\[1, 2\\]"),
    ({"action": np.ones((4, 3), np.float32)}, "'action' must have shape \\[4, H, A\\]"),
    ({"z": None}, "no representation found"),
    ({"z": np.ones(4, np.float32)}, "'z' must have shape \\[4, ...\\]"),
])
def test_bad_feature_files(tmp_path, change, message):
    arrays = dict(BASE)
    for k, v in change.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    with pytest.raises(UserInputError, match=message):
        load_feature_file(_npz(tmp_path, **arrays))


def test_pickles_and_object_arrays_are_refused_without_running_code(tmp_path):
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    p = tmp_path / "evil.npz"
    p.write_bytes(pickle.dumps({"z": Evil()}))
    with pytest.raises(UserInputError, match="is a pickle, not an npz archive"):
        load_feature_file(p)
    assert not marker.exists()
    obj = tmp_path / "obj.npz"
    np.savez(obj, z=np.array([Evil()], dtype=object), episode=np.array([0]), frame=np.array([0]))
    marker.unlink(missing_ok=True)
    with pytest.raises(UserInputError, match="object array that needs pickle"):
        load_feature_file(obj)
    assert not marker.exists()


def test_truncated_and_unknown_files(tmp_path):
    t = _small()
    for suffix in (".npz", ".safetensors"):
        p = save_feature_file(t, tmp_path / f"t{suffix}")
        p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
        with pytest.raises(UserInputError, match="truncated or corrupt"):
            load_feature_file(p)
    with pytest.raises(UserInputError, match="does not exist"):
        load_representations(tmp_path / "missing.npz")
    (tmp_path / "x.pt").write_bytes(b"123")
    with pytest.raises(UserInputError, match="unknown file type '.pt'"):
        load_feature_file(tmp_path / "x.pt")
    with pytest.raises(UserInputError, match="must end in .npz or .safetensors"):
        save_feature_file(t, tmp_path / "x.h5")


def test_shards_with_different_perturbation_lists_are_refused(tmp_path):
    from copper_probe.io.table import PerturbedViews

    t = _small()
    renamed = RepresentationTable(
        reps=t.reps, episode=t.episode + 100, frame=t.frame, task=t.task, action=t.action, variant=t.variant,
        perturbed=PerturbedViews(reps=t.perturbed.reps, row=t.perturbed.row, kind=t.perturbed.kind,
                                 names=tuple(f"x{i}" for i in range(5))))
    root = write_export(tmp_path / "exp", [t, renamed])
    with pytest.raises(UserInputError, match=r"shard shards/shard-00001.safetensors has perturbation names "
                                             r"\['camera_shift'.*the shard holds \['x0', 'x1'"):  # fmt: skip
        load_export(root)
    # Without the manifest's list, the shards are compared with each other.
    manifest = json.loads((root / "manifest.json").read_text())
    del manifest["perturbation_names"]
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UserInputError, match="every shard of an export must use the same perturbation list"):
        load_export(root)
