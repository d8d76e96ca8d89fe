"""Extraction from a tiny Copper-Policy checkpoint on a small LeRobot dataset, end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from extract_helpers import write_text_file, write_tiny_dataset, write_tiny_umt5

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
from copper_probe.extractors.sampling import SamplingConfig
from copper_probe.io import load_export, load_representations
from copper_probe.training.init import init_checkpoint

FPE = 4  # sampled frames per episode: small, and still enough for geometry and probes
BASE = ["--threads", "1", "--frames-per-episode", str(FPE)]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(checkpoint, dataset, text file, tmp root) shared by the module; one torch thread (shared CPU)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("copper")
    ds = write_tiny_dataset(tmp / "ds")
    ckpt = init_checkpoint("tiny-robotwin", tmp / "ckpt", seed=3, dataset=ds)
    text = write_text_file(tmp / "text.safetensors")
    yield ckpt, ds, text, tmp
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("COPPER_PROBE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _opts(text: Path, **kw) -> ExtractOptions:
    kw.setdefault("sampling", SamplingConfig(frames_per_episode=FPE))
    return ExtractOptions(text_embeddings=str(text), **kw)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_extract_cli_writes_the_paper_sampling(setup, tmp_path, capsys):
    ckpt, ds, text, _ = setup
    out = tmp_path / "export"
    rc = main(["extract", str(ckpt), "--dataset", str(ds), "--out", str(out), "--text-embeddings", str(text), *BASE])
    assert rc == 0
    assert "frames/s" in capsys.readouterr().out
    table = load_export(out)
    # 6 episodes x 40 frames recorded; 4 sampled frames x 5 perturbations each.
    assert table.num_rows == 240
    assert table.perturbed.count == 6 * FPE * 5
    assert table.perturbed.names == ("camera_shift", "illumination", "color_cast", "sensor_noise", "blur")
    assert tuple(table.reps["z"].shape[1:]) == (8, 16)  # K = 8 for the tiny T layout, d = 16
    assert tuple(table.reps["v"].shape[1:]) == (8, 32)
    assert tuple(table.action.shape) == (240, 32, 14)
    # Sampled frames are valid: t + 1 exists and a full 32-step chunk fits in 40 frames.
    sampled = table.frame[torch.unique(table.perturbed.row)]
    assert int(sampled.max()) <= 40 - 32
    assert sorted(set(sampled.tolist())) == [0, 3, 5, 8]  # round(linspace(0, 8, 4))
    manifest = json.loads((out / "manifest.json").read_text())
    prov = manifest["provenance"]
    assert prov["checkpoint"]["content_hash"].startswith("sha256:")
    assert prov["extraction"]["world_encoder"]["kind"] == "pixels"
    assert prov["layout"]["K"] == 8 and prov["layout"]["camera_keys"][0] == "observation.images.cam_high"
    assert prov["toolkit"]["name"] == "copper-probe"
    assert len(prov["episodes"]) == 6
    # The action chunk at a row is the dataset's actions from that frame on.
    from copper_probe.data.lerobot import open_dataset

    d = open_dataset(ds)
    row = int((table.frame == 5).nonzero()[0, 0])
    ep = int(table.episode[row])
    np.testing.assert_array_equal(table.action[row].numpy(), d.action_chunk(ep, 5, 32))
    # Attention extras: six frames per episode, probabilities over the band of each query.
    from safetensors.numpy import load_file

    shard = load_file(str(out / "shards" / "shard-00000.safetensors"))
    assert shard["extra.attn_rows"].tolist() == [0, 8, 16, 23, 31, 39]
    attn = shard["extra.attn_z"].astype(np.float32)
    assert attn.shape == (6, 2, 8, 24)
    np.testing.assert_allclose(attn.sum(-1), 1.0, atol=2e-3)
    np.testing.assert_allclose(shard["extra.mv"].sum(-1), 1.0, atol=1e-5)
    assert shard["extra.coords"].shape == (40, 8, 2)


def test_two_runs_are_byte_identical_and_resume_equals_uninterrupted(setup, tmp_path):
    ckpt, ds, text, _ = setup
    full = tmp_path / "full"
    extract_checkpoint(ckpt, [ds], full, _opts(text))

    class Interrupt(Exception):
        pass

    def stop_after_two(index: int) -> None:
        if index == 1:
            raise Interrupt

    part = tmp_path / "part"
    with pytest.raises(Interrupt):
        extract_checkpoint(ckpt, [ds], part, _opts(text), on_shard=stop_after_two)
    assert not (part / "manifest.json").exists()
    assert len(list((part / "shards").glob("shard-*.safetensors"))) == 2
    with pytest.raises(UserInputError, match="not a complete export"):
        load_representations(part)
    # A stray temporary file of a killed write is never read as a shard.
    (part / "shards" / ".shard-00002.safetensors.abc.tmp").write_bytes(b"half")
    summary = extract_checkpoint(ckpt, [ds], part, _opts(text))
    assert summary["shards_written"] == 4
    assert _tree_bytes(part) == _tree_bytes(full)
    again = extract_checkpoint(ckpt, [ds], tmp_path / "again", _opts(text))
    assert again["fingerprint"] == summary["fingerprint"]
    assert _tree_bytes(tmp_path / "again") == _tree_bytes(full)
    assert extract_checkpoint(ckpt, [ds], full, _opts(text))["reused"] is True


def _results(capsys, argv):
    assert main(argv) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    return json.loads(out[: out.rindex("}") + 1])


@pytest.mark.parametrize("command", [
    ["temporal"],
    ["geometry", "--splits", "2", "--ranks", "1,2,4", "--rank", "2", "--random-draws", "2"],
    ["paired"],
    ["probe", "--splits", "2", "--cv-folds", "2"],
])  # fmt: skip
def test_metric_commands_agree_on_checkpoint_export_and_feature_file(setup, tmp_path, capsys, command):
    ckpt, ds, text, _ = setup
    export = tmp_path / "export"
    features = tmp_path / "features.npz"
    rc = main(["extract", str(ckpt), "--dataset", str(ds), "--out", str(export), "--text-embeddings", str(text),
               "--feature-file", str(features), *BASE])  # fmt: skip
    assert rc == 0
    capsys.readouterr()
    from_ckpt = _results(capsys, [*command, str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text),
                                  *BASE, "--json", "-"])  # fmt: skip
    from_export = _results(capsys, [*command, str(export), "--json", "-"])
    from_file = _results(capsys, [*command, str(features), "--json", "-"])
    assert from_ckpt["results"] == from_export["results"] == from_file["results"]
    assert from_ckpt["checkpoint"]["content_hash"] == from_export["checkpoint"]["content_hash"]
    # Without --dataset the checkpoint's only cached export is reused.
    reused = _results(capsys, [*command, str(ckpt), "--threads", "1", "--json", "-"])
    assert reused["results"] == from_ckpt["results"]


def test_checkpoint_without_dataset_or_cache_says_what_to_pass(setup, tmp_path, capsys):
    _, ds, text, _ = setup
    bare = init_checkpoint("tiny-robotwin", tmp_path / "bare", seed=3)  # records no dataset
    assert main(["temporal", str(bare)]) == 2
    assert "records no dataset and has no cached export; pass --dataset DS" in capsys.readouterr().err


def test_checkpoint_uses_the_dataset_it_records(setup, capsys):
    ckpt, ds, text, _ = setup
    # The recorded dataset is found, and init wrote the tiny model's word-table text beside it.
    assert main(["temporal", str(ckpt)]) == 0
    capsys.readouterr()
    doc = _results(capsys, ["temporal", str(ckpt), "--text-embeddings", str(text), *BASE, "--json", "-"])
    assert doc["checkpoint"]["content_hash"] and doc["dataset"]


def test_dataset_flag_with_a_feature_file_is_refused(setup, tmp_path, capsys):
    ckpt, ds, text, _ = setup
    out = tmp_path / "e"
    extract_checkpoint(ckpt, [ds], out, _opts(text))
    assert main(["paired", str(out), "--dataset", str(ds)]) == 2
    assert "apply to a checkpoint input" in capsys.readouterr().err


def test_export_made_by_another_checkpoint_is_refused(setup, tmp_path):
    ckpt, ds, text, _ = setup
    out = tmp_path / "e"
    extract_checkpoint(ckpt, [ds], out, _opts(text))
    other = init_checkpoint("tiny-robotwin", tmp_path / "other", seed=4, dataset=ds)
    before = _tree_bytes(out)
    with pytest.raises(UserInputError, match="holds an extraction with other settings"):
        extract_checkpoint(other, [ds], out, _opts(text))
    assert _tree_bytes(out) == before
    from copper_probe.extractors.resolve import checkpoint_representations

    with pytest.raises(UserInputError, match="was extracted from checkpoint"):
        checkpoint_representations(other, None, out, _opts(text))


def test_surgery_projects_the_basis_out_of_z(setup, tmp_path, capsys):
    ckpt, ds, text, _ = setup
    clean = tmp_path / "clean"
    extract_checkpoint(ckpt, [ds], clean, _opts(text))
    bases_file = tmp_path / "bases.npz"
    rc = main(["geometry", str(clean), "--splits", "2", "--ranks", "1,2,4", "--rank", "2", "--random-draws", "2",
               "--export-bases", str(bases_file)])  # fmt: skip
    assert rc == 0
    capsys.readouterr()
    cut = tmp_path / "cut"
    rc = main(["extract", str(ckpt), "--dataset", str(ds), "--out", str(cut), "--text-embeddings", str(text), *BASE,
               "--surgery", str(bases_file), "--surgery-mode", "nuisance", "--surgery-rank", "2"])  # fmt: skip
    assert rc == 0
    from copper_probe.metrics.surgery import apply_surgery, load_bases

    bases = load_bases(bases_file)
    a, b = load_export(clean), load_export(cut)
    expected = apply_surgery(a.reps["z"].double(), bases, "nuisance", 2).float()
    torch.testing.assert_close(b.reps["z"], expected, rtol=0, atol=1e-5)
    # The removed directions carry nothing afterwards (z - mean is orthogonal to them).
    resid = (b.reps["z"].double() - bases["mean"]) @ bases["nuisance_basis"][:, :2]
    assert float(resid.abs().max()) < 1e-4
    torch.testing.assert_close(b.reps["v"], a.reps["v"], rtol=0, atol=0)
    manifest = json.loads((cut / "manifest.json").read_text())
    assert manifest["provenance"]["extraction"]["surgery"]["rank"] == 2
    assert main(["extract", str(ckpt), "--dataset", str(ds), "--out", str(tmp_path / "x"), "--text-embeddings",
                 str(text), *BASE, "--surgery", str(bases_file), "--surgery-rank", "99"]) == 2  # fmt: skip
    assert "exceeds the bases' rank" in capsys.readouterr().err


def test_optional_representations_ema_read_block_and_dense(setup, tmp_path):
    ckpt, ds, text, _ = setup
    base = load_export(_extract(ckpt, ds, text, tmp_path / "base", reps=("z", "v", "f", "f_k")))
    assert tuple(base.reps["f"].shape[1:]) == (24, 32)  # every world patch, world width 32
    assert tuple(base.reps["f_k"].shape[1:]) == (8, 32)  # one band average per compact token
    # f_k of the first H query of view 0 averages its two patch rows (8 patches of the 4x4 grid).
    torch.testing.assert_close(base.reps["f_k"][:, 0], base.reps["f"][:, :8].mean(dim=1), rtol=0, atol=1e-6)
    ema = load_export(_extract(ckpt, ds, text, tmp_path / "ema", z_source="ema"))
    # init_checkpoint copies nothing between the two compactors: z~ differs from z.
    assert not torch.allclose(ema.reps["z"], base.reps["z"])
    block = load_export(_extract(ckpt, ds, text, tmp_path / "block", read_block=1))
    # The last read block's output, after norm_output (untrained: unit gain, zero bias), is z itself.
    normed = torch.nn.functional.layer_norm(block.reps["z"], (16,), eps=1e-6)
    torch.testing.assert_close(normed, base.reps["z"], rtol=0, atol=1e-5)
    assert json.loads((tmp_path / "block" / "manifest.json").read_text())["provenance"]["extraction"]["z"].startswith(
        "output of read block 1")


def test_mot_layer_hidden_states(setup, tmp_path):
    ckpt, ds, text, _ = setup
    layers = [load_export(_extract(ckpt, ds, text, tmp_path / f"mot{i}", mot_layer=i)) for i in (0, 1)]
    for table in layers:
        assert tuple(table.reps["z"].shape[1:]) == (8, 32)  # the K z slots, MoT width 32
        assert tuple(table.reps["v"].shape[1:]) == (8, 32)  # the |v_t| v slots
    assert not torch.allclose(layers[0].reps["z"], layers[1].reps["z"])
    with pytest.raises(UserInputError, match="--mot-layer 2: the MoT has layers 0..1"):
        extract_checkpoint(ckpt, [ds], tmp_path / "bad", _opts(text, mot_layer=2))
    # The video stream never sees the actions: the captured states ignore the start noise.
    from copper_probe.extractors.copper import CopperEncoder
    from copper_probe.models.checkpoint import load_policy

    loaded = load_policy(ckpt, task="act")
    enc = CopperEncoder(loaded, None, dict, [], _opts(text, mot_layer=1), None, None)
    gen = torch.Generator().manual_seed(0)
    z, v = torch.randn(2, 8, 16, generator=gen), torch.randn(2, 8, 32, generator=gen)
    emb, mask = torch.randn(2, 8, 24, generator=gen), torch.ones(2, 8, dtype=torch.bool)
    first = enc._mot_states(z, v, emb, mask)
    enc._block_out.clear()
    enc.decoder.sample(z, v, emb, mask, torch.zeros(2, 14), seed=7)
    torch.testing.assert_close(enc._block_out[0], first, rtol=0, atol=0)


def _extract(ckpt, ds, text, out, **kw):
    extract_checkpoint(ckpt, ds if isinstance(ds, list) else [ds], out, _opts(text, **kw))
    return out


def test_bf16_checkpoint_in_its_own_dtype_is_close_to_fp32(setup, tmp_path):
    _, ds, text, _ = setup
    bf16 = init_checkpoint("tiny-robotwin", tmp_path / "bf16", seed=3, dataset=ds, dtype=torch.bfloat16)
    opts = {"sampling": SamplingConfig(frames_per_episode=1, max_episodes=1, attention_frames=0)}
    low = load_export(_extract(bf16, ds, text, tmp_path / "low", dtype="checkpoint", **opts))
    high = load_export(_extract(bf16, ds, text, tmp_path / "high", dtype="float32", **opts))
    manifest = json.loads((tmp_path / "low" / "manifest.json").read_text())
    assert manifest["provenance"]["extraction"]["dtype"] == "bfloat16"
    assert low.reps["z"].dtype == torch.float32  # stored widened
    assert not torch.equal(low.reps["z"], high.reps["z"])
    # bf16 keeps 8 bits of mantissa: z (unit-variance LayerNorm output) agrees to a few hundredths.
    torch.testing.assert_close(low.reps["z"], high.reps["z"], rtol=0, atol=0.1)


def test_checkpoint_series_become_variants(setup, tmp_path, capsys):
    ckpt, ds, text, _ = setup
    second = init_checkpoint("tiny-robotwin", tmp_path / "step2", seed=5, dataset=ds)
    out = tmp_path / "series"
    rc = main(["extract", str(ckpt), str(second), "--variant-names", "step1,step2", "--dataset", str(ds),
               "--out", str(out), "--text-embeddings", str(text), *BASE])  # fmt: skip
    assert rc == 0
    assert load_export(out / "step1").variant == "step1"
    assert load_export(out / "step2").variant == "step2"
    assert main(["extract", str(ckpt), str(second), "--variant-names", "a", "--dataset", str(ds), "--out",
                 str(out)]) == 2  # fmt: skip
    assert "--variant-names gives 1 names for 2" in capsys.readouterr().err


def test_bad_inputs_are_one_line_errors(setup, tmp_path, capsys):
    ckpt, ds, text, _ = setup
    odd = write_tiny_dataset(tmp_path / "odd", episodes_per_task=1, cameras=(("front", 64, 64), ("left", 32, 32),
                                                                              ("right", 32, 32)))  # fmt: skip
    with pytest.raises(UserInputError, match="the checkpoint's views are .*pass --cameras"):
        extract_checkpoint(ckpt, [odd], tmp_path / "o1", _opts(text))
    with pytest.raises(UserInputError, match="--cameras names 2 cameras"):
        extract_checkpoint(ckpt, [odd], tmp_path / "o1", _opts(text, cameras=("front", "left")))
    wide = write_tiny_dataset(tmp_path / "wide", episodes_per_task=1, cameras=(("cam_high", 32, 96),
                              ("cam_left_wrist", 32, 32), ("cam_right_wrist", 32, 32)))  # fmt: skip
    with pytest.raises(UserInputError, match="would squash it; pass --resize center_crop"):
        extract_checkpoint(ckpt, [wide], tmp_path / "o2", _opts(text))
    short = write_tiny_dataset(tmp_path / "short", episodes_per_task=1, length=20)
    with pytest.raises(UserInputError, match="too few for one valid frame"):
        extract_checkpoint(ckpt, [short], tmp_path / "o3", _opts(text))
    other_text = write_text_file(tmp_path / "t2.safetensors", tasks=("something else",))
    with pytest.raises(UserInputError, match="lack 2 instruction"):
        extract_checkpoint(ckpt, [ds], tmp_path / "o4", _opts(other_text))
    bare = tmp_path / "bare"  # a checkpoint without the text embeddings init writes beside a tiny model
    shutil.copytree(ckpt, bare)
    (bare / "text_embeddings.safetensors").unlink(missing_ok=True)
    with pytest.raises(UserInputError, match="no text embeddings: .*--text-embeddings FILE"):
        extract_checkpoint(bare, [ds], tmp_path / "o5", ExtractOptions())
    with pytest.raises(UserInputError, match="--reps takes some of"):
        ExtractOptions(reps=("q",))
    with pytest.raises(UserInputError, match="--stride must be >= 1"):
        SamplingConfig(stride=0)
    assert main(["extract", str(ckpt), "--out", str(tmp_path / "o6")]) == 2
    assert "extract needs --dataset DS" in capsys.readouterr().err


def test_unwritable_output_folder(setup, tmp_path):
    ckpt, ds, text, _ = setup
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    # A path below a regular file cannot be created, whoever runs the test (root ignores mode bits).
    with pytest.raises(UserInputError, match="choose a writable --out"):
        extract_checkpoint(ckpt, [ds], blocker / "export", _opts(text))
    with pytest.raises(UserInputError, match="is a file; give a directory"):
        extract_checkpoint(ckpt, [ds], blocker, _opts(text))
    assert blocker.read_text() == "not a folder"


def test_full_disk_keeps_finished_shards_and_resumes(setup, tmp_path, monkeypatch):
    ckpt, ds, text, _ = setup
    import copper_probe.io.safetensors_io as sio

    real = sio.save_safetensors
    calls = {"n": 0}

    def full_after_three(arrays, path, metadata=None):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError(28, "No space left on device")
        return real(arrays, path, metadata)

    from copper_probe.extractors import pipeline

    monkeypatch.setattr(pipeline, "save_safetensors", full_after_three)  # the name the extraction loop writes with
    out = tmp_path / "e"
    with pytest.raises(UserInputError, match="No space left on device; free space .* rerun the same command"):
        extract_checkpoint(ckpt, [ds], out, _opts(text))
    assert len(list((out / "shards").glob("shard-*.safetensors"))) == 3
    monkeypatch.setattr(pipeline, "save_safetensors", real)
    assert extract_checkpoint(ckpt, [ds], out, _opts(text))["shards_written"] == 3
    assert load_export(out).num_rows == 240
    # A shard damaged after it was written (here: emptied) is named on resume with the two ways out.
    (out / "manifest.json").unlink()
    shard = sorted((out / "shards").glob("shard-*.safetensors"))[0]
    shard.write_bytes(b"")
    with pytest.raises(UserInputError, match=r"shard-00000\.safetensors is empty .* delete that shard and rerun the "
                                             r"same command to recompute it, or pass --overwrite"):  # fmt: skip
        extract_checkpoint(ckpt, [ds], out, _opts(text))
    shutil.rmtree(out)


def test_umt5_embeds_each_instruction_once_and_caches_it(setup, tmp_path, monkeypatch):
    ckpt, ds, _, _ = setup
    from copper_probe.models.text_encoder import UMT5TextEncoder

    umt5 = write_tiny_umt5(tmp_path / "umt5")
    calls = []
    real = UMT5TextEncoder._run

    def counting(self, prompt):
        calls.append(prompt)
        return real(self, prompt)

    monkeypatch.setattr(UMT5TextEncoder, "_run", counting)
    sampling = SamplingConfig(frames_per_episode=1, attention_frames=0)
    opts = ExtractOptions(sampling=sampling, text_encoder=str(umt5), text_overflow="truncate")
    first = extract_checkpoint(ckpt, [ds], tmp_path / "a", opts)
    assert len(calls) == 2  # two distinct instructions over six episodes
    second = extract_checkpoint(ckpt, [ds], tmp_path / "b", opts)
    assert len(calls) == 2  # the on-disk cache answered
    assert first["fingerprint"] == second["fingerprint"]
    assert _tree_bytes(tmp_path / "a") == _tree_bytes(tmp_path / "b")
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["provenance"]["extraction"]["text"]["source"] == "umt5"
    with pytest.raises(UserInputError, match="more than max_length=8"):
        extract_checkpoint(ckpt, [ds], tmp_path / "c", ExtractOptions(sampling=sampling, text_encoder=str(umt5)))


def test_released_width_needs_the_vjepa_file(setup, tmp_path):
    _, ds, text, _ = setup
    from copper_probe.models.checkpoint import write_toolkit
    from copper_probe.models.config import tiny_preset
    from copper_probe.models.policy import CopperPolicy
    from copper_probe.training.init import lerobot_cameras

    cams, a, s = lerobot_cameras(ds)
    cfg = tiny_preset("robotwin", cams, a, s).replace(world_dim=1024)
    ckpt = write_toolkit(tmp_path / "wide", cfg, CopperPolicy(cfg).state_dict())
    with pytest.raises(UserInputError, match="V-JEPA 2.1 world encoder .* not found .*pass --world-encoder PATH"):
        extract_checkpoint(ckpt, [ds], tmp_path / "e", _opts(text))


def test_several_datasets_are_keyed_by_dataset_and_episode(setup, tmp_path):
    ckpt, ds, text, _ = setup
    second = write_tiny_dataset(tmp_path / "ds2", episodes_per_task=1, seed=9)
    sampling = SamplingConfig(frames_per_episode=2, attention_frames=0)
    table = load_export(_extract(ckpt, [ds, second], text, tmp_path / "e", sampling=sampling))
    assert table.episodes() == [0, 1, 2, 3, 4, 5, 1_000_000, 1_000_001]
    assert sorted(set(table.task.tolist())) == [0, 1, 1_000_000, 1_000_001]
    manifest = json.loads((tmp_path / "e" / "manifest.json").read_text())
    assert [d["path"] for d in manifest["provenance"]["dataset"]] == [str(Path(ds).absolute()), str(second.absolute())]
    with pytest.raises(UserInputError, match="is given twice"):
        extract_checkpoint(ckpt, [ds, ds], tmp_path / "f", _opts(text))


def test_libero_layout_two_frame_clips(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ds = write_tiny_dataset(tmp_path / "ds", episodes_per_task=1, cameras=(("image", 64, 64), ("wrist_image", 64, 64)))
        ckpt = init_checkpoint("tiny-libero", tmp_path / "ckpt", seed=1, dataset=ds)
        text = write_text_file(tmp_path / "text.safetensors")
        sampling = SamplingConfig(frames_per_episode=2, attention_frames=2)
        table = load_export(_extract(ckpt, [ds], text, tmp_path / "e", sampling=sampling))
    finally:
        torch.set_num_threads(threads)
    assert tuple(table.reps["z"].shape[1:]) == (8, 16)  # 2 views x (2 H + 2 V) bands of a 4 x 4 grid
    assert tuple(table.reps["v"].shape[1:]) == (8, 32)  # 4 sampler tokens per view
    assert table.perturbed.count == 2 * 2 * 5
    manifest = json.loads((tmp_path / "e" / "manifest.json").read_text())
    assert manifest["provenance"]["layout"]["view_layout"] == "horizontal"


def test_an_output_inside_an_input_is_refused_before_anything_is_written(tmp_path):
    from copper_probe.extractors.copper import check_output_outside

    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    for out in (ds, ds / "exports" / "e", ckpt / "e"):
        with pytest.raises(UserInputError, match=r"--out .* lies inside the input .*; an export written there would "
                                                 r"change the input it reads"):  # fmt: skip
            check_output_outside(out, [ds, ckpt])
        assert not (out / "shards").exists()
    check_output_outside(tmp_path / "elsewhere", [ds, ckpt])  # beside them is fine
    with pytest.raises(UserInputError, match="lies inside the input"):
        extract_checkpoint(ckpt, [ds], ds / "out", ExtractOptions())
    assert not (ds / "out").exists()
