"""The viz commands on exports written by ``copper-probe extract`` from tiny checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from viz_fixtures import write_frames_dataset

from copper_probe.cli import main
from copper_probe.extractors.attention import load_attention_export
from copper_probe.viz.explorer import Explorer, load_variants

pytestmark = pytest.mark.slow  # two tiny extractions: about 20 s on the 2-core CI machine


@pytest.fixture(scope="module")
def extracted(tmp_path_factory):
    from copper_probe.extractors.copper import ExtractOptions, extract_checkpoint
    from copper_probe.extractors.sampling import SamplingConfig
    from copper_probe.models.checkpoint import read_checkpoint, resolve_config
    from copper_probe.models.text_encoder import save_text_embeddings
    from copper_probe.training.init import init_checkpoint

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("extracted")
    env = pytest.MonkeyPatch()
    env.setenv("COPPER_PROBE_CACHE", str(tmp / "cache"))
    ds = write_frames_dataset(tmp / "ds", lengths=(36, 34))
    out = {"ds": ds}
    for variant in ("full", "no_future"):
        ckpt = init_checkpoint("tiny-robotwin", tmp / f"ckpt_{variant}", seed=3, dataset=ds, variant=variant)
        cfg = resolve_config(read_checkpoint(ckpt))
        tasks = ["stack block 0", "stack block 1"]
        gen = torch.Generator().manual_seed(0)
        emb = torch.randn(len(tasks), cfg.text_max_tokens, cfg.text_dim, generator=gen)
        text = save_text_embeddings(tmp / f"text_{variant}.safetensors", tasks, emb,
                                    torch.ones(len(tasks), cfg.text_max_tokens, dtype=torch.bool))  # fmt: skip
        opts = ExtractOptions(text_embeddings=str(text), sampling=SamplingConfig(frames_per_episode=2),
                              perturbations=("blur",))  # fmt: skip
        out[variant] = extract_checkpoint(ckpt, [ds], tmp / f"export_{variant}", opts)["out"]
        out[f"ckpt_{variant}"], out[f"text_{variant}"] = ckpt, text
    yield out
    env.undo()
    torch.set_num_threads(threads)


def test_attention_recording_of_two_extracted_checkpoints(extracted, tmp_path, capsys):
    from rerun.chunk import RrdReader

    src = load_attention_export(extracted["full"])
    assert src.attention_frames(0) == [0, 7, 14, 21, 28, 35]  # the extraction keeps six evenly spaced frames
    att = src.attention[0][7]
    # m^Z: mean of probabilities over heads and queries, so it sums to 1 over the patches (float16 storage).
    assert float(att.mz.sum()) == pytest.approx(1.0, abs=1e-2) and float(att.mv.sum()) == pytest.approx(1.0, abs=1e-5)
    out = tmp_path / "cmp.rrd"
    rc = main(["attention", extracted["full"], "--compare", extracted["no_future"], "--episodes", "1",
               "--out", str(out)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    counts: dict[str, int] = {}
    for ch in RrdReader(out).store().stream().to_chunks():
        counts[ch.entity_path] = counts.get(ch.entity_path, 0) + ch.num_rows
    for name in ("full", "no_future"):
        for view in ("cam_high", "cam_left_wrist", "cam_right_wrist"):
            assert counts[f"/episode_1/{name}/{view}/attention_z/overlay"] == 6
            assert counts[f"/episode_1/{name}/{view}/attention_v/overlay"] == 6


def test_explorer_on_extracted_exports(extracted):
    ex = Explorer(load_variants([extracted["full"], extracted["no_future"]]), port=0)
    try:
        assert ex.variant.options == ("full", "no_future")
        ex.frame.value = 35
        assert "m^Z and m^V overlays" in ex.info.content
        assert ex.image.image.shape == (96, 128, 3)  # two T canvases (64 + 32 rows, 64 columns) side by side
        assert np.asarray(ex.image.image).any()
    finally:
        ex.stop()


def test_attention_straight_from_a_checkpoint(extracted, tmp_path, capsys):
    from rerun.chunk import RrdReader

    out = tmp_path / "ckpt.rrd"
    rc = main(["attention", str(extracted["ckpt_full"]), "--dataset", str(extracted["ds"]), "--text-embeddings",
               str(extracted["text_full"]), "--frames-per-episode", "2", "--perturbations", "blur", "--threads", "1",
               "--episodes", "0", "--frames-shown", "3", "--out", str(out), "--json"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == {"0": [0, 14, 35]}  # three of the six attention frames the extraction kept
    frames = [ch.num_rows for ch in RrdReader(out).store().stream().to_chunks()
              if ch.entity_path == "/episode_0/full/cam_high/attention_z/overlay"]  # fmt: skip
    assert sum(frames) == 3
    # The same export as the direct extraction: identical maps.
    direct = load_attention_export(extracted["full"]).attention[0][14]
    cached = load_attention_export(summary["sources"][0]["path"]).attention[0][14]
    assert torch.equal(cached.mz, direct.mz)
    assert torch.equal(cached.mv, direct.mv)
