"""The trainer: determinism, resuming, the joint objective's structure, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.training.data import chunk_indices, future_frames
from copper_probe.training.text import word_table_embeddings, word_vector
from copper_probe.training.trainer import (
    TrainConfig,
    build_policy,
    ema_update,
    lr_at,
    shifted,
    train,
)

SIZES = (("cam_high", 64, 80), ("cam_left_wrist", 32, 48), ("cam_right_wrist", 32, 48))


def _simulate(root: Path, sizes=SIZES, episodes: int = 3, frames: int = 36) -> Path:
    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset

    cfg = SimulateConfig(("lift_cube", "touch_green"), episodes, seed=5, frames=frames, image_sizes=sizes)
    write_simulated_dataset(root, cfg, video=False, progress=False)
    return root


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory) -> Path:
    return _simulate(tmp_path_factory.mktemp("train") / "ds")


def _cfg(**kw) -> TrainConfig:
    base = {"steps": 6, "batch_size": 4, "checkpoint_every": 2, "log_every": 2, "holdout_per_task": 1, "warmup": 2}
    base.update(kw)
    return TrainConfig(**base)


def _files(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in ("model.safetensors", "config.json", "training.json")}


def test_two_runs_give_identical_files(sim_ds, tmp_path):
    a = train(sim_ds, tmp_path / "a", _cfg())
    b = train(sim_ds, tmp_path / "b", _cfg())
    assert a == b
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    assert a["complete"] and a["steps_done"] == 6 and [e["step"] for e in a["log"]] == [2, 4, 6]
    assert set(a["log"][0]) == {"step", "lr", "action", "prediction", "total"}
    # A different seed gives a different model.
    train(sim_ds, tmp_path / "c", _cfg(seed=1))
    assert (tmp_path / "c" / "model.safetensors").read_bytes() != (tmp_path / "a" / "model.safetensors").read_bytes()


def test_interrupted_run_resumes_to_the_uninterrupted_result(sim_ds, tmp_path):
    train(sim_ds, tmp_path / "whole", _cfg())
    part = train(sim_ds, tmp_path / "parts", _cfg(), stop_after=3)  # stops between two log entries
    assert not part["complete"] and part["steps_done"] == 3
    rest = train(sim_ds, tmp_path / "parts", _cfg())
    assert rest["complete"]
    assert _files(tmp_path / "whole") == _files(tmp_path / "parts")


def test_every_checkpoint_carries_its_training_record(sim_ds, tmp_path):
    """A run's folder is complete at each checkpoint: training.json says how far it got, with the log so far."""
    import json

    part = train(sim_ds, tmp_path / "r", _cfg(), stop_after=4)  # stops at the checkpoint of step 4 (every 2)
    on_disk = json.loads((tmp_path / "r" / "training.json").read_text())
    assert on_disk == json.loads(json.dumps(part))
    assert on_disk["steps_done"] == 4 and not on_disk["complete"] and [e["step"] for e in on_disk["log"]] == [2, 4]
    record = tmp_path / "w" / "training.json"
    seen = []  # what the folder says while a run goes on (a step's log entry comes before its checkpoint)
    done = train(sim_ds, tmp_path / "w", _cfg(),
                 on_log=lambda e: seen.append(json.loads(record.read_text())["steps_done"] if record.is_file() else None))
    assert seen == [None, 2, 4]
    final = json.loads(record.read_text())
    assert final["steps_done"] == 6 and final["complete"] and final == json.loads(json.dumps(done))


def test_resume_with_other_settings_is_refused(sim_ds, tmp_path):
    train(sim_ds, tmp_path / "r", _cfg(), stop_after=2)
    with pytest.raises(UserInputError, match=r"other settings \(train_config differ\).*--overwrite"):
        train(sim_ds, tmp_path / "r", _cfg(lr=5e-4))
    with pytest.raises(UserInputError, match="is not empty and holds no run to resume"):
        train(sim_ds, tmp_path / "r", _cfg(), resume=False)
    done = train(sim_ds, tmp_path / "r", _cfg(lr=5e-4), overwrite=True)
    assert done["train_config"]["lr"] == 5e-4 and done["complete"]


@pytest.mark.parametrize(
    ("variant", "has_ema", "has_dino", "has_compactor", "logs_prediction"),
    [("no_future", False, True, True, False), ("no_vision", True, False, True, True),
     ("no_world", False, True, False, False)],
)  # fmt: skip
def test_variants_train_what_they_have(sim_ds, tmp_path, variant, has_ema, has_dino, has_compactor, logs_prediction):
    from safetensors import safe_open

    rec = train(sim_ds, tmp_path / variant, _cfg(variant=variant, steps=2))
    with safe_open(str(tmp_path / variant / "model.safetensors"), framework="pt") as f:
        keys = list(f.keys())
    assert any(k.startswith("compactor_ema.") for k in keys) == has_ema
    assert any(k.startswith("current_spatial_dino_encoder.") for k in keys) == has_dino
    assert any(k.startswith("compactor.") for k in keys) == has_compactor
    assert ("prediction" in rec["log"][-1]) == logs_prediction
    cfg = json.loads((tmp_path / variant / "config.json").read_text())["config"]
    assert cfg["variant"] == variant and cfg["world_encoder"] == "pixels" and cfg["untrained"] is False


def test_training_lowers_the_action_loss(sim_ds, tmp_path):
    rec = train(sim_ds, tmp_path / "long", _cfg(steps=40, batch_size=8, log_every=10, checkpoint_every=40,
                                                 lr=3e-3, warmup=5))  # fmt: skip
    losses = [e["action"] for e in rec["log"]]
    assert losses[-1] < 0.8 * losses[0], losses


def test_heldout_episodes_are_kept_out(sim_ds, tmp_path):
    rec = train(sim_ds, tmp_path / "h", _cfg(steps=1))
    assert len(rec["heldout_episodes"]) == 2  # one per task
    assert not set(rec["heldout_episodes"]) & set(rec["train_episodes"])
    assert sorted(rec["heldout_episodes"] + rec["train_episodes"]) == list(range(6))
    assert rec["frames"] == 4 * 36


def test_training_data_checks_the_model_fits_the_dataset(sim_ds):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import load_training_data
    from copper_probe.training.trainer import dataset_cameras, model_config

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig()).replace(action_dim=7)
    keys = [v.key for v in cfg.views]
    with pytest.raises(UserInputError, match=r"has state \[5\] and action \[5\], the model takes \[5\] and \[7\]"):
        load_training_data(ds, cfg, keys, [0], None)
    with pytest.raises(UserInputError, match="expected at least one episode"):
        load_training_data(ds, cfg, keys, [], None)


def test_ema_update_closed_form():
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = a.weight.detach().clone()
    ema_update(a, b, 0.75)
    assert torch.allclose(a.weight, 0.75 * before + 0.25 * b.weight)
    ema_update(a, b, 0.0)
    assert torch.equal(a.weight, b.weight)


def test_ema_compactor_starts_as_the_online_copy(sim_ds):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.trainer import dataset_cameras, model_config

    ds = open_dataset(sim_ds)
    policy = build_policy(model_config(ds, dataset_cameras(ds), TrainConfig()), seed=0)
    for (k, p), (_, q) in zip(policy.compactor.state_dict().items(), policy.compactor_ema.state_dict().items()):
        assert torch.equal(p, q), k
    assert not any(p.requires_grad for p in policy.compactor_ema.parameters())


def test_action_loss_never_sees_the_future_tokens(sim_ds):
    """The structured mask: the action stream's output does not depend on the noised future tokens."""
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.models.flow import ActionDecoderParts, FlowActionDecoder
    from copper_probe.models.policy import decoder_layout
    from copper_probe.training.trainer import dataset_cameras, model_config

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig())
    policy = build_policy(cfg, seed=0)
    dec = FlowActionDecoder(ActionDecoderParts.from_policy(policy), decoder_layout(cfg))
    g = torch.Generator().manual_seed(0)
    b, k = 2, cfg.num_queries
    z = torch.randn(b, k, cfg.compact_dim, generator=g)
    v = torch.randn(b, cfg.num_current_tokens, cfg.hidden_dim, generator=g)
    text = torch.randn(b, cfg.text_max_tokens, cfg.text_dim, generator=g)
    mask = torch.ones(b, cfg.text_max_tokens, dtype=torch.bool)
    q = torch.randn(b, cfg.proprio_dim, generator=g)
    x = torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g)
    fut = torch.randn(b, cfg.num_future_steps, k, cfg.compact_dim, generator=g, requires_grad=True)
    sig = torch.full((b,), 0.5)
    out = dec.training_forward(z, v, text, mask, q, x, sig, fut, sig)
    (grad,) = torch.autograd.grad(out.action_velocity.sum(), fut, allow_unused=True, retain_graph=True)
    assert grad is None or float(grad.abs().max()) == 0.0
    (grad_f,) = torch.autograd.grad(out.future_velocity.sum(), fut)
    assert float(grad_f.abs().max()) > 0


def test_schedule_and_targets():
    assert float(shifted(torch.tensor(0.0), 5.0)) == 0.0 and float(shifted(torch.tensor(1.0), 5.0)) == 1.0
    assert abs(float(shifted(torch.tensor(0.5), 5.0)) - 2.5 / 3.0) < 1e-7
    cfg = TrainConfig(steps=100, warmup=10, lr=1.0, lr_floor=0.1)
    assert lr_at(0, cfg) == pytest.approx(0.1) and lr_at(9, cfg) == pytest.approx(1.0)
    assert lr_at(99, cfg) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * 89 / 90)))
    assert chunk_indices(5, 3).tolist() == [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]]
    assert future_frames(40, 32, 4)[0].tolist() == [8, 16, 24, 32]
    assert future_frames(40, 32, 4)[20].tolist() == [28, 36, 39, 39]


def test_word_table_is_frozen_and_shares_words():
    emb, mask = word_table_embeddings(["lift the cube", "touch the green target"], 8, 12, seed=3)
    assert emb.shape == (2, 8, 12) and mask.sum(1).tolist() == [3, 4]
    assert torch.equal(emb[0, 1], emb[1, 1])  # "the" in both
    assert torch.equal(emb[0, 1], torch.from_numpy(word_vector("the", 12, 3)))
    assert float(emb[0, 3:].abs().max()) == 0.0
    assert not torch.equal(emb[0, 0], torch.from_numpy(word_vector("lift", 12, 4)))
    with pytest.raises(UserInputError, match="has 9 words, the model takes 8 tokens"):
        word_table_embeddings(["a b c d e f g h i"], 8, 12)
    with pytest.raises(UserInputError, match="empty instruction"):
        word_table_embeddings(["  "], 8, 12)


def test_bad_inputs(sim_ds, tmp_path):
    odd = _simulate(tmp_path / "odd", sizes=(("cam_high", 64, 80), ("cam_left_wrist", 32, 40), ("cam_right_wrist", 32, 48)),
                    episodes=2, frames=4)  # fmt: skip
    with pytest.raises(UserInputError, match=r"cam_left_wrist 32x40 are not multiples of 16.*--image-size"):
        train(odd, tmp_path / "o", _cfg())
    with pytest.raises(UserInputError, match="holding out 3 leaves none to train on"):
        train(sim_ds, tmp_path / "x", _cfg(holdout_per_task=3))
    with pytest.raises(UserInputError, match="unknown variant 'tiny'"):
        TrainConfig(variant="tiny")
    with pytest.raises(UserInputError, match="--steps must be an integer >= 1"):
        TrainConfig(steps=0)
    with pytest.raises(UserInputError, match=r"--ema-decay must lie in \[0, 1\)"):
        TrainConfig(ema_decay=1.0)
    with pytest.raises(UserInputError, match="--lr must be > 0, got 0"):
        TrainConfig(lr=0)
    with pytest.raises(UserInputError, match="--holdout-per-task, --warmup, --seed and --future-weight must be >= 0"):
        TrainConfig(seed=-1)


def test_cli_train_and_its_errors(sim_ds, tmp_path, capsys):
    assert main(["train", str(sim_ds), "--out", str(tmp_path / "c"), "--steps", "2", "--batch-size", "2",
                 "--holdout-per-task", "1", "--log-every", "1"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "full step 2/2 complete; action" in out
    assert main(["train", str(sim_ds), "--out", str(tmp_path / "c"), "--steps", "2", "--variant", "huge"]) == 2
    assert "invalid choice: 'huge'" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "nope"), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_extraction_finds_the_text_embeddings_beside_the_checkpoint(sim_ds, tmp_path):
    from copper_probe.io.export import read_manifest

    train(sim_ds, tmp_path / "m", _cfg(steps=1))
    assert main(["extract", str(tmp_path / "m"), "--dataset", str(sim_ds), "--out", str(tmp_path / "e"),
                 "--episodes-per-task", "1", "--frames-per-episode", "2", "--threads", "1"]) == 0  # fmt: skip
    manifest = read_manifest(tmp_path / "e")
    text = json.dumps(manifest)
    assert "text_embeddings.safetensors" in text and "word-table (seed 0)" in text


def test_shifted_views_are_crops_of_the_edge_padded_frame():
    from copper_probe.training.trainer import shifted_views

    gen = torch.Generator().manual_seed(0)
    v = torch.randint(0, 256, (5, 3, 16, 20), dtype=torch.uint8, generator=gen)
    # No shift draws nothing and gives exactly the model's [-1, 1] views.
    before = gen.get_state()
    (same,) = shifted_views([v], 0, gen)
    assert torch.equal(gen.get_state(), before)
    torch.testing.assert_close(same, v.float() * (2.0 / 255.0) - 1.0, rtol=0, atol=0)
    # A shift of s: every sample is some window of the frame padded by s with its edge pixels.
    s = 3
    (moved,) = shifted_views([v], s, torch.Generator().manual_seed(1))
    padded = torch.nn.functional.pad(v.float(), (s, s, s, s), mode="replicate") * (2.0 / 255.0) - 1.0
    found = []
    for i in range(5):
        hits = [(dy, dx) for dy in range(2 * s + 1) for dx in range(2 * s + 1)
                if torch.equal(padded[i, :, dy : dy + 16, dx : dx + 20], moved[i])]  # fmt: skip
        assert hits, i
        found.append(hits[0])
    assert len(set(found)) > 1  # the offsets differ between samples
    # The same generator state gives the same shifts (runs stay reproducible).
    (again,) = shifted_views([v], s, torch.Generator().manual_seed(1))
    assert torch.equal(again, moved)


def test_augmented_runs_are_reproducible_and_recorded(sim_ds, tmp_path):
    a = train(sim_ds, tmp_path / "a", _cfg(augment_shift=4, steps=4))
    train(sim_ds, tmp_path / "b", _cfg(augment_shift=4, steps=4))
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    assert a["train_config"]["augment_shift"] == 4
    plain = train(sim_ds, tmp_path / "c", _cfg(steps=4))
    assert plain["train_config"]["augment_shift"] == 0 and plain["log"] != a["log"]
    with pytest.raises(UserInputError, match=r"--augment-shift must be an integer >= 0 \(pixels\), got -1"):
        TrainConfig(augment_shift=-1)


def test_unshifted_world_tokens_are_the_precomputed_ones(sim_ds):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import load_training_data
    from copper_probe.training.trainer import (
        dataset_cameras,
        model_config,
        pixel_world_encoder,
        shifted_views,
    )

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig())
    world = pixel_world_encoder(cfg)
    data = load_training_data(ds, cfg, [v.key for v in cfg.views], [0], world)
    rows = torch.tensor([0, 3, 7])
    views = shifted_views([x[rows] for x in data.views], 0, torch.Generator())
    with torch.no_grad():
        again = world([x.unsqueeze(2) for x in views])
    torch.testing.assert_close(again, data.world[rows], rtol=0, atol=1e-6)


def test_pooled_world_tokens_are_recomputed_per_batch_and_equal_the_held_ones(sim_ds):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import load_training_data
    from copper_probe.training.trainer import (
        dataset_cameras,
        model_config,
        pixel_world_encoder,
    )

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig(world_pool=4, world_dim=3 * 16 + 32))
    world = pixel_world_encoder(cfg)
    assert world.config.pixel_projection == "pool" and world.token_dim == 80
    keys = [v.key for v in cfg.views]
    data = load_training_data(ds, cfg, keys, [0, 1], world)
    assert data.world is None and data.world_encoder is world  # not held: recomputed from the uint8 views
    decoded = ds.frames(0, [0, 3], keys)
    from copper_probe.models.processor import preprocess_views

    per_view = preprocess_views(decoded, keys, [(v.height, v.width) for v in cfg.views])
    with torch.no_grad():
        held = world([v.unsqueeze(2) for v in per_view])
    torch.testing.assert_close(data.world_tokens(torch.tensor([0, 3])), held, rtol=0, atol=1e-6)
    plain = model_config(ds, dataset_cameras(ds), TrainConfig())
    no_world = load_training_data(ds, plain.with_variant("no_world"), keys, [0], None)
    with pytest.raises(UserInputError, match="reads no world tokens"):
        no_world.world_tokens(torch.tensor([0]))


def test_pooled_runs_are_reproducible_recorded_and_evaluated(sim_ds, tmp_path):
    from copper_probe.training.evaluate import PolicyRunner

    pooled = {"world_pool": 4, "world_dim": 80}
    a = train(sim_ds, tmp_path / "a", _cfg(steps=4, **pooled))
    train(sim_ds, tmp_path / "b", _cfg(steps=4, **pooled))
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    assert a["world_encoder"] == {"kind": "pixels", "projection": "pool", "pool": 4, "out_dim": 80, "seed": 0,
                                  "patch_size": 16, "position_dims": 32}  # fmt: skip
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    assert cfg["config"]["world_pixel_pool"] == 4 and cfg["config"]["world_dim"] == 80
    runner = PolicyRunner(tmp_path / "a")
    assert runner.world is not None and runner.world.config.pixel_pool == 4
    plain = train(sim_ds, tmp_path / "c", _cfg(steps=4))
    assert plain["world_encoder"]["projection"] == "orthogonal" and plain["log"] != a["log"]


def test_state_dropout_hides_the_state_of_the_drawn_samples_only(sim_ds):
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.models.flow import ActionDecoderParts, FlowActionDecoder
    from copper_probe.models.policy import decoder_layout
    from copper_probe.training.data import load_training_data
    from copper_probe.training.trainer import (
        dataset_cameras,
        model_config,
        pixel_world_encoder,
        training_loss,
    )

    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig(variant="no_future"))
    policy = build_policy(cfg, seed=0)
    data = load_training_data(ds, cfg, [v.key for v in cfg.views], [0, 1], pixel_world_encoder(cfg))
    text = word_table_embeddings(data.instructions, cfg.text_max_tokens, cfg.text_dim, 0)
    seen = []

    class Recording(FlowActionDecoder):
        def training_forward(self, z, v, emb, mask, state, *rest):
            seen.append(state.clone())
            return super().training_forward(z, v, emb, mask, state, *rest)

    dec = Recording(ActionDecoderParts.from_policy(policy), decoder_layout(cfg))
    rows = torch.arange(16)
    for p in (0.0, 0.5):
        training_loss(policy, dec, data, rows, text, TrainConfig(variant="no_future", state_dropout=p),
                      torch.Generator().manual_seed(3))  # fmt: skip
    plain, dropped = seen
    torch.testing.assert_close(plain, data.state[rows], rtol=0, atol=0)
    # Draws come after the noise and the noise levels: replay the generator to know which samples were hidden.
    g = torch.Generator().manual_seed(3)
    torch.randn(data.chunks[rows].shape, generator=g)
    torch.rand(16, generator=g)
    hidden = torch.rand(16, generator=g) < 0.5
    assert 0 < int(hidden.sum()) < 16
    assert torch.equal(dropped[hidden], torch.zeros_like(dropped[hidden]))
    assert torch.equal(dropped[~hidden], data.state[rows][~hidden])
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(UserInputError, match=r"--state-dropout must lie in \[0, 1\), got"):
            TrainConfig(state_dropout=bad)


def test_early_frames_are_drawn_in_the_stated_proportion_and_uniform_keeps_the_default_draws():
    from copper_probe.training.trainer import draw_rows, frame_weights

    frame = torch.arange(40) % 20  # two episodes of 20 frames
    assert frame_weights(frame, TrainConfig()) is None
    assert frame_weights(frame, TrainConfig(early_frames=5)) is None  # weight 1: uniform
    assert frame_weights(frame, TrainConfig(early_weight=3.0)) is None  # no early frames: uniform
    # Uniform is exactly the default run's draws, so default runs keep their bytes.
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    assert torch.equal(draw_rows(None, 40, 8, g1), torch.randint(40, (8,), generator=g2))
    w = frame_weights(frame, TrainConfig(early_frames=5, early_weight=3.0))
    assert w.tolist() == ([3.0] * 5 + [1.0] * 15) * 2
    rows = draw_rows(w, 40, 200_000, torch.Generator().manual_seed(0))
    # 10 early frames of weight 3 against 30 of weight 1: the early share is 30 / 60 = 1/2.
    share = float((frame[rows] < 5).double().mean())
    assert abs(share - 0.5) < 0.005
    again = draw_rows(w, 40, 200_000, torch.Generator().manual_seed(0))
    assert torch.equal(rows, again)
    for bad in (-1, 2.5, True):
        with pytest.raises(UserInputError, match=r"--early-frames must be an integer >= 0 \(frames\), got"):
            TrainConfig(early_frames=bad)
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(UserInputError, match=r"--early-weight must be a finite number >= 1 \(1: uniform\), got"):
            TrainConfig(early_weight=bad)


def test_early_frame_oversampling_is_recorded_and_changes_the_run(sim_ds, tmp_path):
    plain = train(sim_ds, tmp_path / "p", _cfg(steps=4))
    early = train(sim_ds, tmp_path / "e", _cfg(steps=4, early_frames=6, early_weight=4.0))
    assert early["train_config"]["early_frames"] == 6 and early["train_config"]["early_weight"] == 4.0
    assert plain["train_config"]["early_frames"] == 0 and early["log"] != plain["log"]


def test_train_cli_rejects_a_bad_early_weight_in_one_line(tmp_path, capsys):
    from copper_probe.cli import main

    code = main(["train", str(tmp_path), "--out", str(tmp_path / "o"), "--early-frames", "16", "--early-weight", "0.5"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--early-weight must be a finite number >= 1" in err[0]
    assert not (tmp_path / "o").exists()


def test_holding_the_pooled_world_tokens_trains_the_same_model(sim_ds, tmp_path):
    """--hold-world computes the pooled tokens once, from the uint8 views, as every batch would recompute them:
    the run's files are byte-identical with and without it, and a run resumes across the two."""
    from copper_probe.data.lerobot import open_dataset
    from copper_probe.training.data import load_training_data
    from copper_probe.training.trainer import (
        dataset_cameras,
        model_config,
        pixel_world_encoder,
    )

    pooled = {"world_pool": 4, "world_dim": 3 * 16 + 32}
    ds = open_dataset(sim_ds)
    cfg = model_config(ds, dataset_cameras(ds), TrainConfig(**pooled))
    world = pixel_world_encoder(cfg)
    keys = [v.key for v in cfg.views]
    held = load_training_data(ds, cfg, keys, [0, 1], world, hold_pooled=True)
    again = load_training_data(ds, cfg, keys, [0, 1], world)
    assert held.world is not None and held.world_encoder is None and again.world is None
    rows = torch.arange(held.num_frames)
    assert torch.equal(held.world_tokens(rows), again.world_tokens(rows))  # exactly, not to a tolerance

    train(sim_ds, tmp_path / "recomputed", _cfg(**pooled))
    train(sim_ds, tmp_path / "held", _cfg(**pooled), hold_world=True)
    assert _files(tmp_path / "recomputed") == _files(tmp_path / "held")
    train(sim_ds, tmp_path / "mixed", _cfg(**pooled), stop_after=3, hold_world=True)
    train(sim_ds, tmp_path / "mixed", _cfg(**pooled))
    assert _files(tmp_path / "mixed") == _files(tmp_path / "held")


def test_weights_average_closed_form_and_its_ramp():
    from copper_probe.training.trainer import weights_ema_decay, weights_ema_update

    assert weights_ema_decay(0.999, 0) == pytest.approx(0.1)  # the first update keeps 10% of the start
    assert weights_ema_decay(0.999, 90) == pytest.approx(91 / 100)
    assert weights_ema_decay(0.9, 10_000) == 0.9  # the ramp ends at the stated decay
    net = torch.nn.BatchNorm1d(2)  # floating parameters and an integer buffer
    average = {k: t.detach().clone() for k, t in net.state_dict().items()}
    start = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.fill_(3.0)
        net.num_batches_tracked.fill_(7)
    weights_ema_update(average, net, 0.75)
    assert torch.allclose(average["weight"], 0.75 * start + 0.25 * 3.0)
    assert int(average["num_batches_tracked"]) == 7  # integers are copied, not averaged


def test_weights_average_is_what_checkpoints_hold_and_resumes_exactly(sim_ds, tmp_path):
    from safetensors.torch import load_file

    from copper_probe.training.trainer import ONLINE_FILE

    whole = train(sim_ds, tmp_path / "whole", _cfg(weights_ema=0.5))
    assert whole["train_config"]["weights_ema"] == 0.5
    saved = load_file(str(tmp_path / "whole" / "model.safetensors"))
    online = load_file(str(tmp_path / "whole" / "resume" / ONLINE_FILE))
    assert set(saved) == set(online)
    moved = [k for k in saved if saved[k].is_floating_point() and not torch.equal(saved[k], online[k])]
    assert moved, "the checkpoint must hold the average, not the online weights"
    train(sim_ds, tmp_path / "plain", _cfg())
    plain = load_file(str(tmp_path / "plain" / "model.safetensors"))
    assert all(torch.equal(plain[k], online[k]) for k in plain)  # the average does not change the optimisation
    # Interrupted between checkpoints and resumed: the same average, byte for byte.
    train(sim_ds, tmp_path / "parts", _cfg(weights_ema=0.5), stop_after=3)
    train(sim_ds, tmp_path / "parts", _cfg(weights_ema=0.5))
    assert _files(tmp_path / "whole") == _files(tmp_path / "parts")


def test_bad_weights_average_is_refused_in_one_line(sim_ds, tmp_path, capsys):
    with pytest.raises(UserInputError, match=r"--weights-ema must lie in \[0, 1\) \(0: off, e.g. 0.999\), got 1.0"):
        TrainConfig(weights_ema=1.0)
    assert main(["train", str(sim_ds), "--out", str(tmp_path / "c"), "--weights-ema", "-0.5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--weights-ema must lie in [0, 1)" in err and not (tmp_path / "c").exists()


def test_the_prediction_weight_changes_only_variants_that_predict(sim_ds, tmp_path):
    """λ weighs the Future Expert's loss: a variant without it trains the same weights whatever λ says."""
    weights = {}
    for variant in ("no_future", "full"):
        for lam in (1.0, 0.1):
            folder = tmp_path / f"{variant}_{lam}"
            record = train(sim_ds, folder, _cfg(variant=variant, future_weight=lam))
            assert record["train_config"]["future_weight"] == lam
            weights[variant, lam] = (folder / "model.safetensors").read_bytes()
    assert weights["no_future", 1.0] == weights["no_future", 0.1]
    assert weights["full", 1.0] != weights["full", 0.1]
