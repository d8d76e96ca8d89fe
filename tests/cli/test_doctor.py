"""``copper-probe doctor`` on a tiny checkpoint, dataset and export, healthy and broken."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "extractors"))
from extract_helpers import write_text_file, write_tiny_dataset  # noqa: E402

from copper_probe import doctor  # noqa: E402
from copper_probe.cli import main  # noqa: E402

SIZES = ["--stride", "4", "--frames-per-episode", "4", "--attention-frames", "2"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A tiny checkpoint, its dataset (2 episodes), text embeddings and an export extracted from them."""
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.extractors.sampling import SamplingConfig
    from copper_probe.models.checkpoint import checkpoint_hash
    from copper_probe.training.init import init_checkpoint

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("doctor")
    env = pytest.MonkeyPatch()
    env.setenv("COPPER_PROBE_CACHE", str(tmp / "cache"))
    ds = write_tiny_dataset(tmp / "ds", episodes_per_task=1)
    ckpt = init_checkpoint("tiny-robotwin", tmp / "ckpt", seed=3, dataset=ds)
    text = write_text_file(tmp / "text.safetensors")
    opts = ExtractOptions(text_embeddings=str(text),
                          sampling=SamplingConfig(stride=4, frames_per_episode=4, attention_frames=2))  # fmt: skip
    export = Path(extract_checkpoint(ckpt, [ds], tmp / "export", opts)["out"])
    yield {"tmp": tmp, "ds": ds, "ckpt": ckpt, "text": text, "export": export, "hash": checkpoint_hash(ckpt)}
    env.undo()
    torch.set_num_threads(threads)


def _run(capsys, *argv):
    rc = main(["doctor", *(str(a) for a in argv)])
    out = capsys.readouterr()
    return rc, out.out.splitlines(), out.err


def test_a_healthy_tiny_setup_passes_every_check(setup, capsys):
    s = setup
    rc, lines, err = _run(capsys, s["ckpt"], "--dataset", s["ds"], "--export", s["export"], "--text-embeddings",
                          s["text"], "--out", s["tmp"] / "new_export", *SIZES)  # fmt: skip
    assert rc == 0, lines
    checks = [line.split(": ", 2) for line in lines[:-1]]
    assert [c[1] for c in checks] == ["checkpoint", "keys", "dataset", "world encoder", "text encoder", "cameras",
                                      "export", "diagnostics", "disk", "mujoco"]  # fmt: skip
    assert all(c[0] == "ok" for c in checks), lines
    assert lines[-1] == "0 error(s), 0 warning(s), 10 ok"
    assert lines[0] == f"ok: checkpoint: {s['ckpt']} opens (toolkit format, preset tiny-robotwin, variant full, untrained)"
    assert lines[3] == "ok: world encoder: pixel patches projected to width 32 (no file needed)"
    assert lines[4] == f"ok: text encoder: precomputed embeddings {s['text']} holds all 2 instructions of the dataset"
    assert lines[5] == ("ok: cameras: cam_high <- cam_high (64x64 -> 64x64); cam_left_wrist <- cam_left_wrist "
                        "(32x32 -> 32x32); cam_right_wrist <- cam_right_wrist (32x32 -> 32x32); frame 0 of episode 0 "
                        "decodes")  # fmt: skip
    assert lines[6] == f"ok: export: {s['export']} was extracted from this checkpoint ({s['hash']}; 20 rows, variant full)"
    assert lines[7] == ("ok: diagnostics: the export feeds temporal, geometry, paired, probe, similarity, focus, "
                        "mask-patches")  # fmt: skip
    assert lines[8].startswith("ok: disk: ") and f"free at {s['tmp']}, the export needs about " in lines[8]


def test_the_size_estimate_is_close_to_what_extraction_wrote(setup):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.models.checkpoint import read_checkpoint, resolve_config

    s = setup
    cfg = resolve_config(read_checkpoint(s["ckpt"]))
    opts = doctor.DoctorOptions(stride=4, frames_per_episode=4, attention_frames=2)
    estimate = doctor.estimate_export_bytes(cfg, [open_dataset(s["ds"])], opts)
    written = sum(p.stat().st_size for p in (s["export"] / "shards").iterdir())
    assert 0.9 * written < estimate < 1.3 * written


def test_json_lists_every_check_and_the_exit_code(setup, capsys):
    s = setup
    rc = main(["doctor", str(s["ckpt"]), "--dataset", str(s["ds"]), "--text-embeddings", str(s["text"]), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["exit_code"] == 0 and doc["command"] == "doctor"
    assert doc["counts"] == {"ok": 8, "warning": 0, "error": 0}
    assert [c["name"] for c in doc["checks"]] == ["checkpoint", "keys", "dataset", "world encoder", "text encoder",
                                                  "cameras", "disk", "mujoco"]
    assert all(set(c) == {"name", "status", "message"} for c in doc["checks"])
    rc = main(["doctor", str(s["tmp"] / "missing"), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 2 and doc["exit_code"] == 2 and doc["counts"]["error"] == 1


def test_a_missing_checkpoint_is_an_error_line_and_exit_2(setup, capsys):
    missing = setup["tmp"] / "no_such_ckpt"
    rc, lines, _ = _run(capsys, missing, "--dataset", setup["ds"])
    assert rc == 2
    assert lines[0] == f"error: checkpoint: checkpoint {missing} does not exist; give a policy.pt file or a toolkit folder"
    # What needs the checkpoint is not checked; the dataset still is.
    assert not any(line.split(": ")[1] in ("keys", "cameras", "world encoder") for line in lines[:-1])
    assert lines[1].startswith("ok: dataset: ")


def test_a_checkpoint_with_a_missing_key_is_an_error_line(setup, capsys):
    from safetensors.torch import load_file, save_file

    broken = setup["tmp"] / "broken_ckpt"
    shutil.copytree(setup["ckpt"], broken, dirs_exist_ok=True)
    tensors = load_file(str(broken / "model.safetensors"))
    key = sorted(k for k in tensors if k.startswith("compactor."))[0]
    del tensors[key]
    save_file(tensors, str(broken / "model.safetensors"))
    rc, lines, _ = _run(capsys, broken, "--dataset", setup["ds"], "--text-embeddings", setup["text"])
    assert rc == 2
    assert lines[1] == (f"error: keys: {broken} does not match a 'tiny-robotwin' model (variant 'full'): 1 missing "
                        f"({key}); pick the preset/variant it was trained with (--preset, --variant) or fix the file")  # fmt: skip
    assert lines[-1].startswith("1 error(s), 0 warning(s)")


def test_dataset_cameras_that_match_no_view_are_an_error_until_mapped(setup, capsys):
    other = write_tiny_dataset(setup["tmp"] / "other_cams", episodes_per_task=1, length=8,
                               cameras=(("front", 64, 64), ("left", 32, 32), ("right", 32, 32)))  # fmt: skip
    rc, lines, _ = _run(capsys, setup["ckpt"], "--dataset", other, "--text-embeddings", setup["text"])
    assert rc == 2
    cams = [line for line in lines[:-1] if line.split(": ")[1] == "cameras"]
    assert cams == [f"error: cameras: {other} has cameras observation.images.front, observation.images.left, "
                    "observation.images.right; the checkpoint's views are observation.images.cam_high, "
                    "observation.images.cam_left_wrist, observation.images.cam_right_wrist; pass --cameras with one "
                    "dataset camera per view, in that order"]  # fmt: skip
    rc, lines, _ = _run(capsys, setup["ckpt"], "--dataset", other, "--text-embeddings", setup["text"],
                        "--cameras", "front,left,right")  # fmt: skip
    assert rc == 0, lines
    assert [line for line in lines[:-1] if line.split(": ")[1] == "cameras"][0].startswith("ok: cameras: cam_high <- front")


def test_an_export_of_another_checkpoint_is_an_error_line(setup, capsys):
    from copper_probe.io import write_export
    from copper_probe.io.synthetic import SyntheticSpec, synthetic_table
    from copper_probe.models.checkpoint import checkpoint_hash
    from copper_probe.training.init import init_checkpoint

    s = setup
    other = init_checkpoint("tiny-robotwin", s["tmp"] / "other_ckpt", seed=4, dataset=s["ds"])
    other_hash = checkpoint_hash(other)
    assert other_hash != s["hash"]
    export = write_export(s["tmp"] / "other_export", [synthetic_table(SyntheticSpec())],
                          provenance={"checkpoint": {"content_hash": other_hash}})  # fmt: skip
    rc, lines, _ = _run(capsys, s["ckpt"], "--export", export)
    assert rc == 2
    assert f"error: export: {export} was extracted from checkpoint {other_hash}, not from {s['ckpt']} ({s['hash']}); " \
           f"pass the export of this checkpoint or extract a new one with copper-probe extract {s['ckpt']} " \
           "--out NEW_EXPORT" in lines
    rc, lines, _ = _run(capsys, other, "--export", export, "--text-embeddings", s["text"])
    assert rc == 0, lines
    assert any(line.startswith(f"ok: export: {export} was extracted from this checkpoint") for line in lines)
    rc, lines, _ = _run(capsys, s["ckpt"], "--export", s["tmp"])
    assert rc == 2 and f"error: export: {s['tmp']} is not a complete export (no manifest.json): the extraction that " \
                       "writes it did not finish; rerun it with the same arguments to resume" in lines


def test_an_unreadable_dataset_is_an_error_line(setup, capsys):
    bad = setup["tmp"] / "bad_ds"
    (bad / "meta").mkdir(parents=True)
    (bad / "meta" / "info.json").write_text("{codebase_version: v3.0")
    try:
        json.loads("{codebase_version: v3.0")
    except json.JSONDecodeError as exc:
        reason = str(exc)
    rc, lines, _ = _run(capsys, setup["ckpt"], "--dataset", bad, "--text-embeddings", setup["text"])
    assert rc == 2
    assert f"error: dataset: {bad / 'meta' / 'info.json'} is not valid JSON ({reason}); restore the file from the " \
           "original dataset" in lines
    assert not any(line.split(": ")[1] == "cameras" for line in lines[:-1])
    rc, lines, _ = _run(capsys, "--dataset", setup["tmp"] / "nowhere")
    assert rc == 2 and lines[0] == (f"error: dataset: expected a LeRobot dataset folder, {setup['tmp'] / 'nowhere'} "
                                    "does not exist or is not a folder; give the folder that holds meta/info.json")  # fmt: skip


def test_too_little_disk_is_an_error_and_little_to_spare_a_warning(setup, monkeypatch):
    from collections import namedtuple

    from copper_probe.data.lerobot import open_dataset
    from copper_probe.models.checkpoint import read_checkpoint, resolve_config

    cfg = resolve_config(read_checkpoint(setup["ckpt"]))
    ds = [open_dataset(setup["ds"])]
    opts = doctor.DoctorOptions(out=str(setup["tmp"] / "x" / "y"))
    need = doctor.estimate_export_bytes(cfg, ds, opts)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(doctor.shutil, "disk_usage", lambda p: usage(10**12, 0, 999))
    check = doctor.check_disk(cfg, ds, opts)
    assert check.line() == (f"error: disk: 999 B free at {setup['tmp']}, the export needs about "
                            f"{doctor._bytes(need)}; free space or pass --out on a larger disk")  # fmt: skip
    monkeypatch.setattr(doctor.shutil, "disk_usage", lambda p: usage(10**12, 0, int(1.2 * need)))
    assert doctor.check_disk(cfg, ds, opts).status == "warning"
    monkeypatch.setattr(doctor.shutil, "disk_usage", lambda p: usage(10**12, 0, 2 * need))
    assert doctor.check_disk(cfg, ds, opts).status == "ok"


def test_mujoco_that_cannot_render_is_a_warning_unless_the_run_simulates(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no_such_backend")
    soft, hard = doctor.check_mujoco(simulate=False), doctor.check_mujoco(simulate=True)
    assert soft.status == "warning" and hard.status == "error"
    assert hard.message.startswith("cannot render with MUJOCO_GL=no_such_backend (no_such_backend: ")
    assert soft.message.endswith("(only copper-probe simulate needs it); install its libraries (libegl1 for egl, "
                                 "libosmesa6 for osmesa) or set MUJOCO_GL to a working backend")  # fmt: skip


def test_a_device_torch_cannot_see_is_an_error_line(capsys):
    rc, lines, _ = _run(capsys, "--device", "cuda:99")
    assert rc == 2
    device = [line for line in lines if line.startswith("error: device: cuda:99 requested but torch ")]
    assert len(device) == 1 and device[0].endswith("pass --device cpu") or device[0].endswith("pass an index below that")
    rc, lines, _ = _run(capsys, "--device", "tpu-ish")
    assert rc == 2 and "error: device: 'tpu-ish' is not a torch device; pass cpu, cuda or cuda:N" in lines
    rc, _, err = _run(capsys, "--stride", "0")
    assert rc == 2 and err == "copper-probe: error: --stride must be >= 1, got 0\n"


def test_the_diagnostics_check_says_what_an_export_lacks(setup, capsys):
    from copper_probe.io import write_export
    from copper_probe.io.synthetic import SyntheticSpec, synthetic_table

    table = synthetic_table(SyntheticSpec())
    bare = write_export(setup["tmp"] / "bare_export", [table.__class__(**{**table.__dict__, "perturbed": None})])
    rc, lines, _ = _run(capsys, "--export", bare)
    line = next(x for x in lines if x.startswith("ok: diagnostics: "))
    assert line.startswith("ok: diagnostics: the export feeds temporal, probe, similarity; not ")
    assert "geometry (needs perturbed views (extract samples frames with the five perturbations))" in line
    assert "focus (needs attention frames (extract --attention-frames))" in line
    assert "mask-patches (needs the checkpoint it was extracted from, in its provenance)" in line
