"""train --feature-cache: views and held world tokens written once, memory-mapped after, the same numbers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.training.feature_cache import FeatureCache
from copper_probe.training.trainer import TrainConfig, train
from tests.training.test_trainer import _cfg, _files, _simulate

POOLED = {"world_pool": 4, "world_dim": 3 * 16 + 32}


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory) -> Path:
    return _simulate(tmp_path_factory.mktemp("cache") / "ds")


def _loaded(sim_ds: Path, cache: FeatureCache | None, episodes=(0, 1), hold: bool = True, **tcfg):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.data.sim.recipe import dataset_fingerprint
    from copper_probe.training.data import load_training_data
    from copper_probe.training.trainer import (
        dataset_cameras,
        model_config,
        pixel_world_encoder,
    )

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig(**tcfg))
    world = pixel_world_encoder(cfg) if cfg.use_world else None
    keys = [v.key for v in cfg.views]
    return load_training_data(ds, cfg, keys, list(episodes), world, hold_pooled=hold, cache=cache,
                              fingerprint=dataset_fingerprint(sim_ds))  # fmt: skip


def _entries(root: Path) -> list[str]:
    return sorted(p.name.split("-")[0] for p in root.iterdir())


def test_a_cached_load_maps_exactly_what_a_plain_load_computes(sim_ds, tmp_path):
    plain = _loaded(sim_ds, None, **POOLED)
    cache = FeatureCache(tmp_path / "cache")
    first = _loaded(sim_ds, cache, **POOLED)  # writes the entries
    assert _entries(tmp_path / "cache") == ["views", "world"]
    second = _loaded(sim_ds, cache, **POOLED)  # maps them
    for got in (first, second):
        assert all(torch.equal(a, b) for a, b in zip(plain.views, got.views, strict=True))
        assert torch.equal(plain.world, got.world)  # exactly, not to a tolerance
        assert torch.equal(plain.chunks, got.chunks) and torch.equal(plain.state, got.state)
    # The second load reads the files, which are the arrays the entry records.
    entry = next((tmp_path / "cache").glob("world-*"))
    meta = json.loads((entry / "entry.json").read_text())
    assert meta["tensors"]["world"]["shape"] == list(plain.world.shape)
    assert np.array_equal(np.load(entry / "world.npy"), plain.world.numpy())
    # Copy-on-write: writing into a mapped tensor leaves the file as it was.
    second.world[0] += 1.0
    assert np.array_equal(np.load(entry / "world.npy"), plain.world.numpy())


def test_the_key_separates_inputs_and_shares_views_across_sources(sim_ds, tmp_path):
    cache = FeatureCache(tmp_path / "cache")
    _loaded(sim_ds, cache, **POOLED)
    _loaded(sim_ds, cache, episodes=(0,), **POOLED)  # other episodes: new entries of both kinds
    assert _entries(tmp_path / "cache") == ["views", "views", "world", "world"]
    _loaded(sim_ds, cache, variant="no_world", **POOLED)  # no world: the views of episodes 0, 1 are shared
    assert _entries(tmp_path / "cache") == ["views", "views", "world", "world"]
    _loaded(sim_ds, cache, world_pool=2, world_dim=3 * 64 + 32)  # another source, the same views
    assert _entries(tmp_path / "cache") == ["views", "views", "world", "world", "world"]
    _loaded(sim_ds, cache, hold=False, **POOLED)  # recomputed per batch: nothing new to hold
    assert len(list((tmp_path / "cache").iterdir())) == 5


def test_training_with_the_cache_gives_the_same_files_and_resumes_across_it(sim_ds, tmp_path):
    train(sim_ds, tmp_path / "plain", _cfg(**POOLED), hold_world=True)
    cache = tmp_path / "cache"
    train(sim_ds, tmp_path / "cached", _cfg(**POOLED), hold_world=True, feature_cache=cache)
    assert _files(tmp_path / "plain") == _files(tmp_path / "cached")
    train(sim_ds, tmp_path / "mixed", _cfg(**POOLED), stop_after=3, hold_world=True)
    train(sim_ds, tmp_path / "mixed", _cfg(**POOLED), hold_world=True, feature_cache=cache)  # maps the entries
    assert _files(tmp_path / "mixed") == _files(tmp_path / "plain")


def test_an_interrupted_write_leaves_no_entry(sim_ds, tmp_path, monkeypatch):
    import copper_probe.training.data as data

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(data, "_held_tokens", boom)
    with pytest.raises(KeyboardInterrupt):
        _loaded(sim_ds, FeatureCache(tmp_path / "cache"), **POOLED)
    assert list((tmp_path / "cache").iterdir()) == []  # neither entry, nor a temporary folder
    monkeypatch.undo()
    assert _loaded(sim_ds, FeatureCache(tmp_path / "cache"), **POOLED).world is not None


def test_a_cache_entry_that_disagrees_is_refused_in_one_line(sim_ds, tmp_path):
    cache = FeatureCache(tmp_path / "cache")
    _loaded(sim_ds, cache, **POOLED)
    entry = next((tmp_path / "cache").glob("views-*"))
    meta = json.loads((entry / "entry.json").read_text())
    meta["tensors"]["view0"]["shape"][0] += 1
    (entry / "entry.json").write_text(json.dumps(meta))
    with pytest.raises(UserInputError, match=r"views-.*holds tensors .* for other inputs.*delete the folder"):
        _loaded(sim_ds, cache, **POOLED)
    (entry / "entry.json").write_text("{not json")
    with pytest.raises(UserInputError, match=r"entry.json: not a feature cache entry.*delete .* to rebuild it"):
        _loaded(sim_ds, cache, **POOLED)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserInputError, match=r"--feature-cache .*file: expected a folder, found a file"):
        FeatureCache(tmp_path / "file")


def test_a_truncated_tensor_file_is_refused(sim_ds, tmp_path):
    cache = FeatureCache(tmp_path / "cache")
    _loaded(sim_ds, cache, **POOLED)
    path = next((tmp_path / "cache").glob("world-*")) / "world.npy"
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(UserInputError, match=r"world.npy: unreadable .*delete .* to rebuild it"):
        _loaded(sim_ds, cache, **POOLED)


def test_train_cli_feature_cache_that_is_a_file_exits_2_in_one_line(sim_ds, tmp_path, capsys):
    from copper_probe.cli import main

    (tmp_path / "f").write_text("x")
    code = main(["train", str(sim_ds), "--out", str(tmp_path / "o"), "--steps", "2", "--feature-cache",
                 str(tmp_path / "f")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "expected a folder, found a file" in err[0]
