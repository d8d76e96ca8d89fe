"""Tests of the flow-matching action decoder: schedule, cache, mask routes, variants, normalisation."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from copper_probe.errors import UserInputError
from copper_probe.models.flow import (
    ActionDecoderParts,
    FlowActionDecoder,
    FlowConfig,
    TokenLayout,
    compact_token_positions,
    flow_config_for_preset,
    inference_schedule,
    libero_gripper,
    noised,
    postprocess_actions,
    shifted_sigmas,
    timestep_embedding,
    velocity_target,
)
from copper_probe.models.mot import MoTConfig, TwoExpertTransformer
from copper_probe.models.processor import NormalizationStats

HIDDEN, TEXT, COMPACT, A, P = 32, 12, 8, 3, 4
GRIDS = ((4, 6), (2, 2))  # two views: K = 2 + 3 + 1 + 1 = 7
ORIGINS = ((0, 0), (4, 0))
Z_POS = compact_token_positions(GRIDS, ORIGINS)
K = len(Z_POS)
HORIZON, NUM_V, NF, L = 8, 5, 2, 6


def _parts(num_layers: int = 2, seed: int = 0, state: bool = True, world: bool = True) -> ActionDecoderParts:
    torch.manual_seed(seed)
    cfg = MoTConfig(
        hidden_dim=HIDDEN, num_layers=num_layers, num_heads=2, head_dim=16, video_ffn_dim=40, action_ffn_dim=24
    )
    mot = TwoExpertTransformer(cfg)

    def proj(n_in: int) -> nn.Module:
        return nn.Sequential(nn.Linear(n_in, HIDDEN), nn.GELU(), nn.Linear(HIDDEN, HIDDEN))

    def time_mlp() -> nn.Module:
        return nn.Sequential(nn.Linear(HIDDEN, HIDDEN), nn.SiLU(), nn.Linear(HIDDEN, 6 * HIDDEN))

    parts = ActionDecoderParts(
        mot=mot,
        video_context_proj=proj(TEXT),
        action_context_proj=proj(TEXT),
        video_time_mlp=time_mlp(),
        action_time_mlp=time_mlp(),
        action_in=nn.Linear(A, HIDDEN),
        action_type_embed=nn.Parameter(torch.randn(1, 1, HIDDEN) * 0.1),
        action_head=nn.Linear(HIDDEN, A),
        context_proprio_in=nn.Linear(P, TEXT) if state else None,
        compact_anchor_proj=nn.Linear(COMPACT, HIDDEN) if world else None,
        compact_hidden_query_embed=nn.Parameter(torch.randn(1, K, HIDDEN) * 0.1) if world else None,
        compact_future_in=nn.Linear(COMPACT, HIDDEN) if world else None,
        compact_future_head=nn.Linear(HIDDEN, COMPACT) if world else None,
    )
    for module in (parts.mot, parts.video_context_proj, parts.action_context_proj, parts.video_time_mlp,
                   parts.action_time_mlp, parts.action_in, parts.action_head, parts.context_proprio_in,
                   parts.compact_anchor_proj, parts.compact_future_in, parts.compact_future_head):
        if module is not None:
            module.double()
    parts.action_type_embed.data = parts.action_type_embed.data.double()
    if parts.compact_hidden_query_embed is not None:
        parts.compact_hidden_query_embed.data = parts.compact_hidden_query_embed.data.double()
    return parts


def _layout(**flags) -> TokenLayout:
    return TokenLayout(
        action_dim=A, z_positions=Z_POS, num_future_steps=NF, action_per_frame=4, horizon=HORIZON, num_v=NUM_V, **flags
    )


def _obs(seed: int = 1, batch: int = 2) -> dict:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(batch, L, dtype=torch.bool)
    mask[-1, 4:] = False
    text = torch.randn(batch, L, TEXT, generator=g, dtype=torch.float64) * mask[..., None]
    return dict(
        z=torch.randn(batch, K, COMPACT, generator=g, dtype=torch.float64),
        v=torch.randn(batch, NUM_V, HIDDEN, generator=g, dtype=torch.float64),
        text=text,
        text_mask=mask,
        proprio=torch.randn(batch, P, generator=g, dtype=torch.float64),
    )


def _train_inputs(seed: int = 2, batch: int = 2) -> dict:
    g = torch.Generator().manual_seed(seed)
    return dict(
        noisy_actions=torch.randn(batch, HORIZON, A, generator=g, dtype=torch.float64),
        action_sigma=torch.rand(batch, generator=g, dtype=torch.float64),
        noisy_future=torch.randn(batch, NF, K, COMPACT, generator=g, dtype=torch.float64),
        future_sigma=torch.rand(batch, generator=g, dtype=torch.float64),
    )


def _jitter(x: torch.Tensor, seed: int = 9) -> torch.Tensor:
    """Random offsets; a constant shift of v would be removed exactly by the LayerNorms."""
    return x + torch.randn(x.shape, generator=torch.Generator().manual_seed(seed), dtype=x.dtype)


# ------------------------------------------------------------------ schedule and embeddings


def test_schedule_endpoints_and_shape():
    sig = shifted_sigmas(10)
    assert sig.shape == (11,) and sig[0].item() == 1.0 and sig[-1].item() == 0.0
    assert (sig[1:] < sig[:-1]).all()
    u = 0.5
    assert sig[5].item() == pytest.approx(5 * u / (1 + 4 * u), abs=1e-7)
    t, d = inference_schedule(FlowConfig(), torch.float32)
    assert t.shape == d.shape == (10,) and t[0].item() == 1000.0
    assert d.sum().item() == pytest.approx(-1.0, abs=1e-6) and (d < 0).all()
    assert inference_schedule(FlowConfig(num_steps=20), torch.float32)[0].shape == (20,)
    t16, _ = inference_schedule(FlowConfig(), torch.bfloat16)
    assert t16.dtype == torch.bfloat16 and t16[0].item() == 1000.0


def test_timestep_embedding_known_values():
    emb = timestep_embedding(torch.tensor([0.0, 1.0]), 8)
    assert emb.shape == (2, 8) and emb.dtype == torch.float32
    assert torch.equal(emb[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    freqs = torch.exp(-math.log(1e4) * torch.arange(4) / 4)
    torch.testing.assert_close(emb[1], torch.cat([torch.cos(freqs), torch.sin(freqs)]))
    with pytest.raises(UserInputError, match="timestep embedding width must be even"):
        timestep_embedding(torch.zeros(1), 7)


def test_noised_path_and_velocity_target():
    g = torch.Generator().manual_seed(0)
    clean = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    noise = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    assert torch.equal(noised(clean, noise, torch.zeros(3)), clean)
    assert torch.equal(noised(clean, noise, torch.ones(3)), noise)
    s, h = torch.full((3,), 0.3, dtype=torch.float64), 1e-6
    slope = (noised(clean, noise, s + h) - noised(clean, noise, s)) / h
    torch.testing.assert_close(slope, velocity_target(clean, noise), rtol=0, atol=1e-8)
    per_token = noised(clean, noise, torch.tensor([[0.0, 1.0, 0.0, 1.0]] * 3, dtype=torch.float64))
    assert torch.equal(per_token[:, 1], noise[:, 1]) and torch.equal(per_token[:, 0], clean[:, 0])
    with pytest.raises(UserInputError, match="clean and noise must have one shape"):
        velocity_target(clean, noise[:, :2])
    with pytest.raises(UserInputError, match="clean and noise must have one shape"):
        noised(clean, noise[:1], torch.zeros(1))


def test_flow_config_errors():
    for kwargs, match in [
        ({"num_steps": 0}, "num_steps must be an int >= 1"),
        ({"shift": 0.0}, "shift must be a number > 0"),
        ({"shift": "5"}, "shift must be a number > 0"),
        ({"num_train_timesteps": 1.5}, "num_train_timesteps must be an int >= 1"),
        ({"output_clip": -1.0}, "output_clip must be a number > 0"),
    ]:
        with pytest.raises(UserInputError, match=match):
            FlowConfig(**kwargs)
    with pytest.raises(UserInputError, match="num_steps must be >= 1"):
        shifted_sigmas(0)
    assert FlowConfig(shift=5, output_clip=5) == FlowConfig()


# ------------------------------------------------------------------ layout


def test_compact_token_positions_for_the_released_layouts():
    robotwin = compact_token_positions(((16, 20), (8, 10), (8, 10)), ((0, 0), (16, 0), (16, 10)))
    assert len(robotwin) == 36
    assert robotwin[:8] == tuple((2 * s, 0) for s in range(8))  # front-view H slots
    assert robotwin[8:18] == tuple((0, 2 * s) for s in range(10))  # front-view V slots
    assert robotwin[18:22] == tuple((16 + 2 * s, 0) for s in range(4))  # left wrist H
    assert robotwin[-5:] == tuple((16, 10 + 2 * s) for s in range(5))  # right wrist V
    libero = compact_token_positions(((14, 14), (14, 14)), ((0, 0), (0, 14)))
    assert len(libero) == 28 and libero[14] == (0, 14) and libero[21] == (0, 14)
    with pytest.raises(UserInputError, match="need one origin per view"):
        compact_token_positions(((2, 2),), ())


def test_layout_positions_and_flags():
    lay = _layout()
    assert (lay.num_z, lay.num_v_tokens, lay.has_future, lay.frames) == (K, NUM_V, True, (4, 8))
    cur = lay.current_positions()
    assert cur.shape == (K + NUM_V, 3) and cur[:, 0].eq(0).all()
    assert cur[K:, 1].tolist() == list(range(NUM_V)) and cur[K:, 2].eq(0).all()
    fut = lay.future_positions()
    assert fut.shape == (NF * K, 3) and fut[:K, 0].eq(4).all() and fut[K:, 0].eq(8).all()
    assert torch.equal(fut[:K, 1:], cur[:K, 1:])
    assert _layout(future_frames=[1, 3]).frames == (1, 3)
    as_lists = TokenLayout(action_dim=A, z_positions=[list(p) for p in Z_POS], num_future_steps=NF,
                           action_per_frame=4, horizon=HORIZON, num_v=NUM_V)
    assert as_lists == lay and hash(as_lists) == hash(lay)
    world = _layout(no_world=True)
    assert (world.num_z, world.has_future) == (0, False)
    assert (_layout(no_future=True).has_future, _layout(no_vision=True).num_v_tokens) == (False, 0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"action_dim": 0}, "action_dim must be an int >= 1"),
        ({"horizon": True}, "horizon must be an int >= 1"),
        ({"no_future": 1}, "no_future must be a bool"),
        ({"no_world": True, "no_vision": True}, "no_world together with no_vision"),
        ({"z_positions": ()}, "z_positions is empty"),
        ({"z_positions": ((0, -1),)}, "z_positions entries must be"),
        ({"future_frames": (1,)}, "future_frames must have num_future_steps=2"),
        ({"future_frames": (1, -2)}, "future_frames must be ints >= 0"),
        ({"z_positions": 5}, "z_positions must be a sequence of"),
    ],
)
def test_layout_errors(kwargs, match):
    base = dict(action_dim=A, z_positions=Z_POS, num_future_steps=NF, action_per_frame=4)
    with pytest.raises(UserInputError, match=match):
        TokenLayout(**{**base, **kwargs})


# ------------------------------------------------------------------ inference


def test_kv_prefill_equals_full_recomputation():
    decoder = FlowActionDecoder(_parts(), _layout())
    obs = _obs()
    cached = decoder.sample(**obs, seed=3)
    full = decoder.sample(**obs, seed=3, use_cache=False)
    diff = (cached.normalized - full.normalized).abs().max().item()
    # Tolerance 1e-12 in float64; the two paths run the same operations, so 0 is expected.
    print(f"max |KV-prefill - full recomputation| over 10 steps (float64): {diff:.3e}")
    assert diff <= 1e-12
    assert cached.normalized.shape == (2, HORIZON, A) and cached.seed == 3 and cached.num_steps == 10


def test_sampling_is_deterministic_per_seed():
    decoder = FlowActionDecoder(_parts(), _layout(), FlowConfig(num_steps=4))
    obs = _obs()
    a, b, c = decoder.sample(**obs, seed=7), decoder.sample(**obs, seed=7), decoder.sample(**obs, seed=8)
    assert torch.equal(a.normalized, b.normalized) and torch.equal(a.actions, b.actions)
    assert (a.normalized - c.normalized).abs().max() > 1e-3
    assert (a.seed, c.seed, a.num_steps) == (7, 8, 4)


def test_start_noise_comes_from_the_seeded_generator():
    # With a zero action head the velocity is 0, so the output is the start noise itself.
    parts = _parts()
    nn.init.zeros_(parts.action_head.weight)
    nn.init.zeros_(parts.action_head.bias)
    out = FlowActionDecoder(parts, _layout()).sample(**_obs(), seed=11)
    expected = torch.randn(2, HORIZON, A, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    assert torch.equal(out.normalized, expected)


def test_sample_reads_state_text_z_and_v():
    decoder = FlowActionDecoder(_parts(), _layout(), FlowConfig(num_steps=3))
    obs = _obs()
    base = decoder.sample(**obs, seed=0).normalized
    for key in ("z", "v", "proprio", "text"):
        changed = dict(obs, **{key: _jitter(obs[key])})
        assert (decoder.sample(**changed, seed=0).normalized - base).abs().max() > 1e-4, key
    padded = dict(obs, text=obs["text"].clone())
    padded["text"][-1, 4:] = 9.0  # padding of the last sample is masked out
    assert torch.equal(decoder.sample(**padded, seed=0).normalized, base)


def test_sample_in_bf16_runs():
    parts = _parts()
    for obj in (parts.mot, parts.video_context_proj, parts.action_context_proj, parts.video_time_mlp,
                parts.action_time_mlp, parts.action_in, parts.action_head, parts.context_proprio_in,
                parts.compact_anchor_proj):
        obj.to(torch.bfloat16)
    parts.action_type_embed.data = parts.action_type_embed.data.bfloat16()
    parts.compact_hidden_query_embed.data = parts.compact_hidden_query_embed.data.bfloat16()
    out = FlowActionDecoder(parts, _layout(), FlowConfig(num_steps=2)).sample(**_obs(), seed=0)
    assert out.normalized.dtype == torch.bfloat16 and torch.isfinite(out.normalized).all()


# ------------------------------------------------------------------ training forward and the mask


def test_training_forward_shapes():
    decoder = FlowActionDecoder(_parts(), _layout())
    out = decoder.training_forward(**_obs(), **_train_inputs())
    assert out.action_velocity.shape == (2, HORIZON, A)
    assert out.future_velocity.shape == (2, NF, K, COMPACT)
    per_token = dict(_train_inputs(), action_sigma=torch.rand(2, HORIZON, dtype=torch.float64))
    assert decoder.training_forward(**_obs(), **per_token).action_velocity.shape == (2, HORIZON, A)


def test_future_never_sees_state_and_actions_never_see_future():
    decoder = FlowActionDecoder(_parts(), _layout())
    obs, train = _obs(), _train_inputs()
    base = decoder.training_forward(**obs, **train)
    state = decoder.training_forward(**dict(obs, proprio=obs["proprio"] + 1.0), **train)
    assert torch.equal(state.future_velocity, base.future_velocity)
    assert (state.action_velocity - base.action_velocity).abs().max() > 1e-4
    fut = decoder.training_forward(**obs, **dict(train, noisy_future=train["noisy_future"] + 1.0))
    assert torch.equal(fut.action_velocity, base.action_velocity)
    assert (fut.future_velocity - base.future_velocity).abs().max() > 1e-4
    fsig = decoder.training_forward(**obs, **dict(train, future_sigma=train["future_sigma"] * 0.5))
    assert torch.equal(fsig.action_velocity, base.action_velocity)
    act = decoder.training_forward(**obs, **dict(train, noisy_actions=train["noisy_actions"] + 1.0))
    assert torch.equal(act.future_velocity, base.future_velocity)
    assert (act.action_velocity - base.action_velocity).abs().max() > 1e-4


def test_future_never_reads_v_directly():
    decoder = FlowActionDecoder(_parts(num_layers=1), _layout())
    obs, train = _obs(), _train_inputs()
    base = decoder.training_forward(**obs, **train)
    moved = decoder.training_forward(**dict(obs, v=_jitter(obs["v"])), **train)
    assert torch.equal(moved.future_velocity, base.future_velocity)
    assert (moved.action_velocity - base.action_velocity).abs().max() > 1e-4
    z_moved = decoder.training_forward(**dict(obs, z=_jitter(obs["z"])), **train)
    assert (z_moved.future_velocity - base.future_velocity).abs().max() > 1e-4


def test_training_forward_without_future_matches_inference_velocity():
    # No future tokens and every action at one sigma: the joint forward is one inference step.
    parts = _parts()
    nn.init.zeros_(parts.action_head.bias)
    decoder = FlowActionDecoder(parts, _layout(no_future=True), FlowConfig(num_steps=1))
    obs = _obs()
    noise = torch.randn(2, HORIZON, A, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    out = decoder.training_forward(**obs, noisy_actions=noise, action_sigma=torch.ones(2, dtype=torch.float64))
    assert out.future_velocity is None
    one_step = decoder.sample(**obs, seed=5)
    # One Euler step from sigma 1 to 0: x1 = x0 - v.
    torch.testing.assert_close(one_step.normalized, noise - out.action_velocity, rtol=0, atol=1e-12)


# ------------------------------------------------------------------ ablation variants


def test_no_vision_variant():
    decoder = FlowActionDecoder(_parts(), _layout(no_vision=True), FlowConfig(num_steps=2))
    obs = dict(_obs(), v=None)
    out = decoder.training_forward(**obs, **_train_inputs())
    assert out.future_velocity.shape == (2, NF, K, COMPACT)
    assert decoder.sample(**obs, seed=0).normalized.shape == (2, HORIZON, A)
    with pytest.raises(UserInputError, match="v_t was given but the layout is no_vision"):
        decoder.sample(**_obs(), seed=0)


def test_no_world_variant_needs_no_compact_modules():
    decoder = FlowActionDecoder(_parts(world=False), _layout(no_world=True), FlowConfig(num_steps=2))
    obs = dict(_obs(), z=None)
    train = {k: v for k, v in _train_inputs().items() if "future" not in k}
    out = decoder.training_forward(**obs, **train)
    assert out.future_velocity is None
    cached = decoder.sample(**obs, seed=1)
    full = decoder.sample(**obs, seed=1, use_cache=False)
    assert torch.equal(cached.normalized, full.normalized)
    with pytest.raises(UserInputError, match="z_t was given but the layout is no_world"):
        decoder.sample(**_obs(), seed=0)
    with pytest.raises(UserInputError, match="layout has z tokens but the policy has no compact_anchor_proj"):
        FlowActionDecoder(_parts(world=False), _layout())


def test_no_future_variant_rejects_future_inputs():
    decoder = FlowActionDecoder(_parts(), _layout(no_future=True))
    with pytest.raises(UserInputError, match="future tokens were given but the layout has none"):
        decoder.training_forward(**_obs(), **_train_inputs())


def test_policy_without_state_input():
    decoder = FlowActionDecoder(_parts(state=False), _layout(), FlowConfig(num_steps=2))
    out = decoder.sample(**dict(_obs(), proprio=None), seed=0)
    assert out.normalized.shape == (2, HORIZON, A)
    with pytest.raises(UserInputError, match="state q_t was given but the policy has no context_proprio_in"):
        decoder.sample(**_obs(), seed=0)


# ------------------------------------------------------------------ decoder errors


def test_decoder_input_errors():
    decoder = FlowActionDecoder(_parts(), _layout())
    obs, train = _obs(), _train_inputs()
    cases = [
        (dict(obs, z=obs["z"][:, :-1]), r"z_t must be \[2, 7, d\]"),
        (dict(obs, v=None), r"v_t must be \[2, 5, 32\]"),
        (dict(obs, proprio=None), r"state q_t must be \[2, P\]"),
        (dict(obs, text_mask=obs["text_mask"].long()), "text must be"),
        (dict(obs, z=obs["z"][..., :-1]), "z_t has width 7 but the policy expects 8"),
        (dict(obs, text=obs["text"][..., :-2]), "text has width 10 but the policy expects 12"),
        (dict(obs, proprio=obs["proprio"][:, :-1]), "state q_t has width 3 but the policy expects 4"),
    ]
    for bad, match in cases:
        with pytest.raises(UserInputError, match=match):
            decoder.sample(**bad, seed=0)
    with pytest.raises(UserInputError, match="seed must be an int >= 0"):
        decoder.sample(**obs, seed=-1)
    train_cases = [
        (dict(train, noisy_actions=train["noisy_actions"][:, :-1]), r"noisy_actions must be \[2, 8, 3\]"),
        (dict(train, action_sigma=torch.rand(3)), r"action_sigma must be \[2\] or \[2, 8\]"),
        (dict(train, noisy_future=None), r"noisy_future must be \[2, 2, 7, d\]"),
        (dict(train, future_sigma=torch.rand(2, 1)), r"future_sigma must be \[2\]"),
        (dict(train, noisy_future=train["noisy_future"][..., :-1]), "noisy_future has width 7 but the policy"),
    ]
    for bad, match in train_cases:
        with pytest.raises(UserInputError, match=match):
            decoder.training_forward(**obs, **bad)
    small = _parts()
    small.compact_hidden_query_embed = nn.Parameter(torch.zeros(1, K - 1, HIDDEN, dtype=torch.float64))
    with pytest.raises(UserInputError, match="compact_hidden_query_embed holds 6 slots"):
        FlowActionDecoder(small, _layout())
    headless = _parts()
    headless.compact_future_head = None
    with pytest.raises(UserInputError, match="the policy has no compact_future_in / compact_future_head"):
        FlowActionDecoder(headless, _layout()).training_forward(**obs, **train)


def test_non_finite_outputs_are_errors():
    parts = _parts()
    with torch.no_grad():
        parts.action_head.bias.fill_(float("inf"))
    decoder = FlowActionDecoder(parts, _layout(), FlowConfig(num_steps=1))
    with pytest.raises(UserInputError, match="produced non-finite values"):
        decoder.sample(**_obs(), seed=0)
    with pytest.raises(UserInputError, match="action velocity has non-finite values"):
        decoder.training_forward(**_obs(), **_train_inputs())


def test_parts_from_policy_duck_typed():
    parts = _parts()
    policy = SimpleNamespace(**{k: getattr(parts, k) for k in parts.__dataclass_fields__})
    got = ActionDecoderParts.from_policy(policy)
    assert got.mot is parts.mot and got.compact_future_head is parts.compact_future_head
    assert got.dtype == torch.float64 and got.device.type == "cpu"
    partial = SimpleNamespace(**{k: getattr(parts, k) for k in ("mot", "action_in", "action_head")})
    with pytest.raises(UserInputError, match="policy lacks the action-decoder modules"):
        ActionDecoderParts.from_policy(partial)


# ------------------------------------------------------------------ normalisation and output


def test_postprocess_clips_then_denormalizes():
    x = torch.tensor([[[-7.0, 0.5, 9.0]]])
    assert torch.equal(postprocess_actions(x), torch.tensor([[[-5.0, 0.5, 5.0]]]))
    stats = NormalizationStats("z-score", (1.0, 1.0, 1.0), (2.0, 2.0, 2.0))
    torch.testing.assert_close(
        postprocess_actions(x, 5.0, stats), torch.tensor([[[-9.0, 2.0, 11.0]]]), atol=1e-6, rtol=0
    )


def test_postprocess_gripper_option():
    stats = NormalizationStats("min/max", (-1.0, 0.0), (1.0, 1.0))
    x = torch.tensor([[[0.2, 1.0], [0.2, -1.0]]])  # gripper normalised: 1 -> open (1.0), -1 -> closed (0.0)
    out = postprocess_actions(x, 5.0, stats, gripper="libero")
    assert out[0, :, -1].tolist() == [-1.0, 1.0]
    with pytest.raises(UserInputError, match="gripper must be one of"):
        postprocess_actions(x, gripper="robotwin")
    with pytest.raises(UserInputError, match="LIBERO gripper mapping acts on physical actions"):
        postprocess_actions(x, gripper="libero")
    decoder = FlowActionDecoder(_parts(), _layout(), FlowConfig(num_steps=1))
    with pytest.raises(UserInputError, match="LIBERO gripper mapping acts on physical actions"):
        decoder.sample(**_obs(), seed=0, gripper="libero")
    a_stats = NormalizationStats("min/max", (-1.0,) * A, (1.0,) * A)
    sampled = decoder.sample(**_obs(), seed=0, normalization=a_stats, gripper="libero")
    assert set(sampled.actions[..., -1].unique().tolist()) <= {-1.0, 1.0}


def test_flow_config_for_presets():
    assert flow_config_for_preset("libero").num_steps == 10
    assert flow_config_for_preset("robotwin").num_steps == 10
    assert flow_config_for_preset("realrobot").num_steps == 20
    assert flow_config_for_preset("tiny-robotwin").num_steps == 10
    with pytest.raises(UserInputError, match="unknown preset 'aloha' for the flow sampler"):
        flow_config_for_preset("aloha")


def test_libero_gripper_mapping():
    acts = torch.tensor([[0.1, 0.2, 0.9], [0.3, 0.4, 0.2], [0.0, 0.0, 0.5]])
    out = libero_gripper(acts)
    assert out[:, -1].tolist() == [-1.0, 1.0, 1.0] and torch.equal(out[:, :-1], acts[:, :-1])
    torch.testing.assert_close(libero_gripper(acts, binarize=False)[:, -1], torch.tensor([-0.8, 0.6, 0.0]))
    with pytest.raises(UserInputError, match="gripper channel"):
        libero_gripper(torch.zeros(2, 0))
