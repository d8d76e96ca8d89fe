"""Tests of the two-stream MoT: key tree, RoPE, mask, block maths and the video KV cache."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from copper_probe.errors import UserInputError
from copper_probe.models.mot import (
    MoTConfig,
    StreamInput,
    TwoExpertTransformer,
    apply_rope,
    build_joint_mask,
    rope_1d,
    rope_3d,
    rope_axis_pairs,
)

TINY = MoTConfig(hidden_dim=32, num_layers=2, num_heads=2, head_dim=16, video_ffn_dim=40, action_ffn_dim=24)
# Token counts of the toy sequences: z | v | future (2 steps x NZ) and the actions.
NZ, NV, NF, NA, NL = 3, 4, 6, 5, 7


def _model(cfg: MoTConfig = TINY, seed: int = 0, dtype: torch.dtype = torch.float64) -> TwoExpertTransformer:
    torch.manual_seed(seed)
    model = TwoExpertTransformer(cfg).to(dtype)
    # Non-trivial RMSNorm gains so a wrong norm placement cannot hide behind ones.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm_" in name:
                p.uniform_(0.5, 1.5)
    return model.eval()


def _positions() -> tuple[torch.Tensor, torch.Tensor]:
    z = [(0, 2 * s, 0) for s in range(NZ)]
    v = [(0, i, 0) for i in range(NV)]
    fut = [(f, r, c) for f in (2, 4) for (_, r, c) in z]
    return torch.tensor(z + v + fut), torch.arange(NA)


def _inputs(cfg: MoTConfig = TINY, seed: int = 1, dtype: torch.dtype = torch.float64, num_future: int = NF):
    g = torch.Generator().manual_seed(seed)
    d = cfg.hidden_dim
    sv = NZ + NV + num_future

    def rnd(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g, dtype=dtype)

    pos_v, pos_a = _positions()
    video = dict(
        tokens=rnd(2, sv, d),
        time_mod=rnd(2, sv, 6 * d) * 0.3,
        rope=rope_3d(pos_v[:sv], cfg.head_dim),
        context=rnd(2, NL, d),
        context_mask=torch.tensor([[True] * NL, [True] * 4 + [False] * (NL - 4)]),
    )
    action = dict(
        tokens=rnd(2, NA, d),
        time_mod=rnd(2, NA, 6 * d) * 0.3,
        rope=rope_1d(pos_a, cfg.head_dim),
        context=rnd(2, NL + 1, d),
        context_mask=torch.tensor([[True] * (NL + 1), [True] * 5 + [False] * (NL - 5) + [True]]),
    )
    return video, action


def _run(model, video: dict, action: dict, num_future: int = NF):
    mask = build_joint_mask(NZ, NV, num_future, NA)
    with torch.no_grad():
        return model(StreamInput(**video), StreamInput(**action), mask)


# ------------------------------------------------------------------ config and key tree


def test_full_size_key_tree_and_parameter_count_on_meta():
    with torch.device("meta"):
        model = TwoExpertTransformer(MoTConfig())
    sd = model.state_dict()
    # Expected from REFERENCE.md section 3: per block two attentions of four 1280x1280 Linears
    # (+bias) and two 1280 RMSNorm gains, an FFN 1280->F->1280, modulation 6x1280.
    d, L = 1280, 30
    attn = 4 * (d * d + d) + 2 * d
    ffn_video = d * 5973 + 5973 + 5973 * d + d
    ffn_action = d * 5120 + 5120 + 5120 * d + d
    expected = L * (2 * attn + ffn_video + 6 * d) + L * (2 * attn + ffn_action + 6 * d)
    assert expected == 1_640_166_390
    assert sum(p.numel() for p in model.parameters()) == expected
    # 2 experts x 30 blocks x (2 attentions x 10 tensors + 4 FFN tensors + modulation).
    assert len(sd) == 2 * 30 * (2 * 10 + 4 + 1) == 1500
    pre = "experts.video.blocks.29."
    assert sd[pre + "self_attn.q.weight"].shape == (1280, 1280)
    assert sd[pre + "cross_attn.norm_k.weight"].shape == (1280,)
    assert sd[pre + "ffn.net.0.weight"].shape == (5973, 1280)
    assert sd[pre + "ffn.net.3.weight"].shape == (1280, 5973)
    assert sd[pre + "modulation"].shape == (1, 6, 1280)
    assert sd["experts.action.blocks.0.ffn.net.0.weight"].shape == (5120, 1280)
    assert not any("norm1" in k or "norm2" in k or "norm3" in k for k in sd)
    assert {k.split(".")[1] for k in sd} == {"video", "action"}


def test_tiny_model_round_trips_its_state_dict_exactly():
    a, b = _model(seed=0), _model(seed=5)
    b.load_state_dict(a.state_dict(), strict=True)
    video, action = _inputs()
    for x, y in zip(_run(a, video, action), _run(b, video, action)):
        assert torch.equal(x, y)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("hidden_dim", 0, "hidden_dim must be a positive integer"),
        ("num_layers", 2.0, "num_layers must be a positive integer"),
        ("num_heads", True, "num_heads must be a positive integer"),
        ("head_dim", 7, "head_dim must be even and >= 6"),
        ("head_dim", 4, "head_dim must be even and >= 6"),
        ("video_ffn_dim", -3, "video_ffn_dim must be a positive integer"),
        ("eps", 0.0, "eps must be a number in"),
        ("eps", 1, "eps must be a number in"),
        ("eps", "1e-6", "eps must be a number in"),
        ("rope_theta", 1.0, "rope_theta must be a number > 1"),
        ("rope_theta", True, "rope_theta must be a number > 1"),
    ],
)
def test_config_rejects_bad_values(field, value, match):
    with pytest.raises(UserInputError, match=match):
        MoTConfig(**{field: value})


def test_config_stores_floats_so_json_ints_compare_equal():
    cfg = MoTConfig(rope_theta=10000)
    assert cfg == MoTConfig() and isinstance(cfg.rope_theta, float)


def test_config_ffn_dim_rejects_unknown_stream():
    assert TINY.ffn_dim("video") == 40 and TINY.ffn_dim("action") == 24
    with pytest.raises(UserInputError, match="stream must be one of"):
        TINY.ffn_dim("future")


# ------------------------------------------------------------------ RoPE


def test_rope_axis_split_of_the_release():
    assert rope_axis_pairs(128) == (22, 21, 21)
    for hd in range(6, 130, 2):
        f, r, c = rope_axis_pairs(hd)
        assert min(f, r, c) >= 1 and f + r + c == hd // 2


def _rotate_reference(x: np.ndarray, angles: np.ndarray, num_heads: int) -> np.ndarray:
    """Plain restatement: rotate channels (2i, 2i+1) of every head by angles[s, i]."""
    out = x.copy()
    b, s, inner = x.shape
    hd = inner // num_heads
    for h in range(num_heads):
        for i in range(hd // 2):
            c0, c1 = h * hd + 2 * i, h * hd + 2 * i + 1
            cos, sin = np.cos(angles[:, i]), np.sin(angles[:, i])
            out[:, :, c0] = x[:, :, c0] * cos - x[:, :, c1] * sin
            out[:, :, c1] = x[:, :, c0] * sin + x[:, :, c1] * cos
    return out


def _angles_reference(pos: np.ndarray, head_dim: int, theta: float = 1e4) -> np.ndarray:
    """Angles [S, head_dim/2]: frame | row | col pairs, pair i of an n-pair axis at theta^(-i/n)."""
    cols = []
    for axis, n in enumerate(rope_axis_pairs(head_dim)):
        for i in range(n):
            cols.append(pos[:, axis] * theta ** (-i / n))
    return np.stack(cols, axis=1)


def test_rope_3d_matches_plain_rotation():
    g = torch.Generator().manual_seed(0)
    pos = torch.randint(0, 40, (9, 3), generator=g)
    x = torch.randn(2, 9, 2 * 16, generator=g, dtype=torch.float64)
    got = apply_rope(x, rope_3d(pos, 16), num_heads=2).numpy()
    want = _rotate_reference(x.numpy(), _angles_reference(pos.numpy().astype(np.float64), 16), 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_rope_1d_uses_all_pairs_with_release_frequencies():
    table = rope_1d(torch.tensor([0, 1]), 128)
    assert table.dtype == torch.complex128 and table.shape == (2, 64)
    assert torch.equal(table[0], torch.ones(64, dtype=torch.complex128))
    freqs = torch.angle(table[1])
    expected = 1e4 ** (-torch.arange(64, dtype=torch.float64) / 64)
    torch.testing.assert_close(freqs, expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("kind", ["1d", "3d"])
def test_rope_scores_depend_only_on_position_differences(kind):
    g = torch.Generator().manual_seed(3)
    hd = 16
    q = torch.randn(1, 6, hd, generator=g, dtype=torch.float64)
    k = torch.randn(1, 6, hd, generator=g, dtype=torch.float64)
    if kind == "1d":
        pos = torch.randint(0, 50, (6,), generator=g)
        shifted = pos + 17

        def table(p):
            return rope_1d(p, hd)
    else:
        pos = torch.randint(0, 30, (6, 3), generator=g)
        shifted = pos + torch.tensor([5, 11, 2])

        def table(p):
            return rope_3d(p, hd)

    def scores(p):
        return apply_rope(q, table(p), 1) @ apply_rope(k, table(p), 1).transpose(1, 2)

    base = scores(pos)
    # A common shift of all positions leaves every q.k score unchanged ...
    diff = (base - scores(shifted)).abs().max().item()
    print(f"max |score change| under a common position shift ({kind}): {diff:.3e}")
    assert diff < 1e-10
    # ... while moving one token relative to the others changes its scores.
    moved = pos.clone()
    moved[0] = moved[0] + 3
    assert (base[0, 0, 1:] - scores(moved)[0, 0, 1:]).abs().max() > 1e-3


def test_rope_rejects_bad_shapes():
    with pytest.raises(UserInputError, match=r"video RoPE positions must be \[S, 3\]"):
        rope_3d(torch.zeros(4, 2, dtype=torch.long), 16)
    with pytest.raises(UserInputError, match=r"action RoPE positions must be \[S\]"):
        rope_1d(torch.zeros(4, 1, dtype=torch.long), 16)
    with pytest.raises(UserInputError, match="RoPE table must be"):
        apply_rope(torch.zeros(1, 3, 32), rope_1d(torch.arange(4), 16), 2)


# ------------------------------------------------------------------ mask


def test_joint_mask_structure():
    m = build_joint_mask(2, 3, 4, 2)
    z, v, f, a = slice(0, 2), slice(2, 5), slice(5, 9), slice(9, 11)
    assert m[z, z].all() and m[z, v].all() and m[v, z].all() and m[v, v].all()
    assert not m[z, f].any() and not m[v, f].any() and not m[z, a].any() and not m[v, a].any()
    assert m[f, z].all() and m[f, f].all() and not m[f, v].any() and not m[f, a].any()
    assert m[a, z].all() and m[a, v].all() and m[a, a].all() and not m[a, f].any()
    assert int(m.sum()) == 25 + 4 * 2 + 16 + 2 * 5 + 4
    with pytest.raises(UserInputError, match="num_v must be >= 0"):
        build_joint_mask(1, -1, 0, 1)


def _perturb(d: dict, rows: slice) -> dict:
    out = dict(d)
    tokens = d["tokens"].clone()
    g = torch.Generator().manual_seed(99)
    tokens[:, rows] += 3.0 * torch.randn(tokens[:, rows].shape, generator=g, dtype=tokens.dtype)
    out["tokens"] = tokens
    return out


def test_video_stream_never_sees_actions():
    model = _model()
    video, action = _inputs()
    v0, _ = _run(model, video, action)
    changed = _perturb(action, slice(None))
    changed["context"] = changed["context"] + 1.0  # the action side's text + state context too
    v1, a1 = _run(model, video, changed)
    assert torch.equal(v0, v1)
    assert (a1 - _run(model, video, action)[1]).abs().max() > 1e-3


def test_actions_never_see_future_tokens():
    model = _model()
    video, action = _inputs()
    v0, a0 = _run(model, video, action)
    v1, a1 = _run(model, _perturb(video, slice(NZ + NV, None)), action)
    assert torch.equal(a0, a1)
    assert (v1[:, NZ + NV :] - v0[:, NZ + NV :]).abs().max() > 1e-3  # the future rows did change


def test_future_tokens_never_read_v_directly():
    # In one layer the future rows read z and future only: perturbing v changes nothing there.
    one = _model(MoTConfig(**{**TINY.__dict__, "num_layers": 1}))
    video, action = _inputs()
    v0, a0 = _run(one, video, action)
    v1, a1 = _run(one, _perturb(video, slice(NZ, NZ + NV)), action)
    assert torch.equal(v0[:, NZ + NV :], v1[:, NZ + NV :])
    assert (v1[:, :NZ] - v0[:, :NZ]).abs().max() > 1e-3  # z reads v
    assert (a1 - a0).abs().max() > 1e-3  # actions read v
    # Deeper, v reaches the future rows only through z, as the paper's asymmetric interface says.
    deep = _model()
    d0, _ = _run(deep, video, action)
    d1, _ = _run(deep, _perturb(video, slice(NZ, NZ + NV)), action)
    assert (d1[:, NZ + NV :] - d0[:, NZ + NV :]).abs().max() > 1e-6


def test_allowed_inputs_reach_their_readers():
    model = _model()
    video, action = _inputs()
    v0, a0 = _run(model, video, action)
    v1, a1 = _run(model, _perturb(video, slice(0, NZ)), action)
    assert (v1[:, NZ + NV :] - v0[:, NZ + NV :]).abs().max() > 1e-3  # future reads z
    assert (a1 - a0).abs().max() > 1e-3  # actions read z
    ctx = dict(video)
    ctx["context"] = video["context"] + 1.0
    v2, a2 = _run(model, ctx, action)
    assert (v2 - v0).abs().max() > 1e-3 and (a2 - a0).abs().max() > 1e-3  # video text reaches actions via K/V


def test_padded_context_tokens_are_ignored():
    model = _model()
    video, action = _inputs()
    v0, a0 = _run(model, video, action)
    changed_v, changed_a = dict(video), dict(action)
    changed_v["context"] = video["context"].clone()
    changed_v["context"][1, 4:] += 5.0  # sample 1's padding of the video context
    changed_a["context"] = action["context"].clone()
    changed_a["context"][1, 5:NL] += 5.0  # sample 1's padding of the action context
    v1, a1 = _run(model, changed_v, changed_a)
    assert torch.equal(v0, v1) and torch.equal(a0, a1)


# ------------------------------------------------------------------ block maths against a plain restatement


def _rms(x, w, eps):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * w


def _attend(q, k, v, heads, allowed):
    b, sq, inner = q.shape
    hd = inner // heads
    out = torch.zeros_like(q)
    for h in range(heads):
        sl = slice(h * hd, (h + 1) * hd)
        scores = q[..., sl] @ k[..., sl].transpose(1, 2) / math.sqrt(hd)
        scores = scores.masked_fill(~allowed, float("-inf"))
        out[..., sl] = torch.softmax(scores, dim=-1) @ v[..., sl]
    return out


def _rot(x, pos3d_or_1d, heads, hd):
    p = pos3d_or_1d.numpy().astype(np.float64)
    if p.ndim == 1:
        ang = np.stack([p * 1e4 ** (-i / (hd // 2)) for i in range(hd // 2)], axis=1)
    else:
        ang = _angles_reference(p, hd)
    return torch.from_numpy(_rotate_reference(x.numpy(), ang, heads))


def _reference_forward(model, video, action, mask):
    """Joint attention over the concatenated sequence, written out step by step."""
    cfg = model.cfg
    d, heads, hd, eps = cfg.hidden_dim, cfg.num_heads, cfg.head_dim, cfg.eps
    pos_v, pos_a = _positions()
    pos = {"video": pos_v[: video["tokens"].shape[1]], "action": pos_a}
    x = {"video": video["tokens"], "action": action["tokens"]}
    io = {"video": video, "action": action}
    for layer in range(cfg.num_layers):
        parts = {}
        for name in ("video", "action"):
            blk = model.experts[name].blocks[layer]
            b, s, _ = x[name].shape
            mod = blk.modulation[0] + io[name]["time_mod"].reshape(b, s, 6, d)
            sh1, sc1, g1, sh2, sc2, g2 = (mod[:, :, i] for i in range(6))
            h = F.layer_norm(x[name], (d,), eps=eps) * (1 + sc1) + sh1
            sa = blk.self_attn
            q = _rot(_rms(sa.q(h), sa.norm_q.weight, eps), pos[name], heads, hd)
            k = _rot(_rms(sa.k(h), sa.norm_k.weight, eps), pos[name], heads, hd)
            parts[name] = (q, k, sa.v(h), g1, sh2, sc2, g2)
        sv = x["video"].shape[1]
        q_all = torch.cat([parts["video"][0], parts["action"][0]], 1)
        k_all = torch.cat([parts["video"][1], parts["action"][1]], 1)
        v_all = torch.cat([parts["video"][2], parts["action"][2]], 1)
        mixed = _attend(q_all, k_all, v_all, heads, mask)
        rows = {"video": mixed[:, :sv], "action": mixed[:, sv:]}
        for name in ("video", "action"):
            blk = model.experts[name].blocks[layer]
            _, _, _, g1, sh2, sc2, g2 = parts[name]
            y = x[name] + g1 * blk.self_attn.o(rows[name])
            ca, ctx = blk.cross_attn, io[name]["context"]
            cq = _rms(ca.q(F.layer_norm(y, (d,), eps=eps)), ca.norm_q.weight, eps)
            ck = _rms(ca.k(ctx), ca.norm_k.weight, eps)
            allowed = io[name]["context_mask"][:, None, :].expand(-1, y.shape[1], -1)
            y = y + ca.o(_attend(cq, ck, ca.v(ctx), heads, allowed))
            h2 = F.layer_norm(y, (d,), eps=eps) * (1 + sc2) + sh2
            w0, w3 = blk.ffn.net[0], blk.ffn.net[3]
            y = y + g2 * w3(0.5 * w0(h2) * (1 + torch.erf(w0(h2) / math.sqrt(2))))  # exact GELU
            x[name] = y
    return x["video"], x["action"]


def test_forward_equals_plain_joint_attention_restatement():
    model = _model()
    video, action = _inputs()
    mask = build_joint_mask(NZ, NV, NF, NA)
    got_v, got_a = _run(model, video, action)
    with torch.no_grad():
        want_v, want_a = _reference_forward(model, video, action, mask)
    diff = max((got_v - want_v).abs().max().item(), (got_a - want_a).abs().max().item())
    print(f"max |factorised MoT - plain joint attention| (float64): {diff:.3e}")
    assert diff < 1e-10


# ------------------------------------------------------------------ KV cache


def test_prefill_and_cached_action_stream_equal_the_joint_forward():
    model = _model()
    video, action = _inputs(num_future=0)  # inference: current tokens only
    mask = build_joint_mask(NZ, NV, 0, NA)
    sv = NZ + NV
    v_full, a_full = _run(model, video, action, num_future=0)
    with torch.no_grad():
        cache = model.prefill_video(StreamInput(**video), mask[:sv, :sv])
        a_cached = model.forward_action_cached(StreamInput(**action), cache, mask[sv:])
    assert len(cache) == TINY.num_layers and cache[0][0].shape == (2, sv, TINY.inner_dim)
    diff = (a_cached - a_full).abs().max().item()
    print(f"max |cached - recomputed| action stream (float64): {diff:.3e}")
    assert diff == 0.0  # the same operations in the same order


def test_per_sample_time_modulation_broadcasts():
    model = _model()
    video, action = _inputs(num_future=0)
    row = video["time_mod"][:, :1]
    per_token = dict(video, time_mod=row.expand_as(video["time_mod"]).clone())
    per_sample = dict(video, time_mod=row)
    v0, a0 = _run(model, per_token, action, num_future=0)
    v1, a1 = _run(model, per_sample, action, num_future=0)
    torch.testing.assert_close(v0, v1, rtol=0, atol=1e-12)
    torch.testing.assert_close(a0, a1, rtol=0, atol=1e-12)


def test_bf16_forward_runs_and_tracks_float64():
    ref = _model()
    low = _model(dtype=torch.bfloat16)
    low.load_state_dict(ref.state_dict())
    video, action = _inputs()
    v64, a64 = _run(ref, video, action)
    cast = {k: (t.to(torch.bfloat16) if t.is_floating_point() else t) for k, t in video.items()}
    cast_a = {k: (t.to(torch.bfloat16) if t.is_floating_point() else t) for k, t in action.items()}
    v16, a16 = _run(low, cast, cast_a)
    assert v16.dtype == torch.bfloat16 and torch.isfinite(v16).all() and torch.isfinite(a16).all()
    rel = ((a16.double() - a64).norm() / a64.norm()).item()
    print(f"relative error bf16 vs float64 action stream: {rel:.3e}")
    assert rel < 0.05


# ------------------------------------------------------------------ errors


def test_stream_and_mask_errors():
    model = _model()
    video, action = _inputs()
    mask = build_joint_mask(NZ, NV, NF, NA)
    bad = dict(video, tokens=video["tokens"][..., :-1])
    with pytest.raises(UserInputError, match=r"video tokens must be \[B, S, 32\]"):
        model(StreamInput(**bad), StreamInput(**action), mask)
    bad = dict(action, time_mod=action["time_mod"][:, :2])
    with pytest.raises(UserInputError, match="action time_mod must be"):
        model(StreamInput(**video), StreamInput(**bad), mask)
    bad = dict(action, rope=action["rope"][:-1])
    with pytest.raises(UserInputError, match="action RoPE table must be"):
        model(StreamInput(**video), StreamInput(**bad), mask)
    bad = dict(video, context_mask=video["context_mask"].long())
    with pytest.raises(UserInputError, match="video context_mask must be bool"):
        model(StreamInput(**bad), StreamInput(**action), mask)
    empty = video["context_mask"].clone()
    empty[1] = False
    with pytest.raises(UserInputError, match="context_mask has a sample with no real token"):
        model(StreamInput(**dict(video, context_mask=empty)), StreamInput(**action), mask)
    bad = dict(video, context=video["context"][:1])
    with pytest.raises(UserInputError, match="video context must be"):
        model(StreamInput(**bad), StreamInput(**action), mask)
    with pytest.raises(UserInputError, match="joint mask must be bool"):
        model(StreamInput(**video), StreamInput(**action), mask[:-1, :-1])
    leaky = mask.clone()
    leaky[0, -1] = True
    with pytest.raises(UserInputError, match="video tokens read action tokens"):
        model(StreamInput(**video), StreamInput(**action), leaky)


def test_cache_errors():
    model = _model()
    video, action = _inputs(num_future=0)
    sv = NZ + NV
    with pytest.raises(UserInputError, match="video mask must be"):
        model.prefill_video(StreamInput(**video), torch.ones(sv + 1, sv + 1, dtype=torch.bool))
    cache = model.prefill_video(StreamInput(**video))
    with pytest.raises(UserInputError, match="video cache must hold 2 layers"):
        model.forward_action_cached(StreamInput(**action), cache[:1], torch.ones(NA, sv + NA, dtype=torch.bool))
    with pytest.raises(UserInputError, match="action mask must be bool"):
        model.forward_action_cached(StreamInput(**action), cache, torch.ones(NA, sv, dtype=torch.bool))
    block = model.experts["video"].blocks[0]
    with pytest.raises(UserInputError, match=r"time modulation must be \[B, S, 192\]"):
        block.modulation_chunks(torch.zeros(1, 1, 10))
