"""The online compactor against an independent numpy restatement of REFERENCE.md section 5.

How the golden is made: the compactor gets seeded random weights (norm gains,
biases and embeddings randomised too, see ``seeded_policy``); those weights go, as
float64 numpy arrays, into ``np_compactor`` below, which re-derives every step from
the reference text alone (band masks from the row/column rule, the sinusoid from its
formula, LayerNorm/RMSNorm/GELU/softmax written out) and shares no code with the
package. fp32 on CPU must agree to 1e-5; bf16 (the released dtype) to the stated
looser tolerance.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from copper_ckpt_helpers import seeded_policy, tiny_inputs

from copper_probe.errors import UserInputError
from copper_probe.models.compactor import Compactor, band_layout
from copper_probe.models.config import tiny_preset

FP32_TOL = 1e-5
# bf16 keeps 8 mantissa bits: z is LayerNorm output (unit scale), so ~3 ulp at 1.0.
BF16_TOL = 6e-2

_erf = np.vectorize(math.erf)


def _layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def _rms(x, w, eps):
    return x / np.sqrt((x**2).mean(-1, keepdims=True) + eps) * w


def _gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _lin(w, prefix, x):
    return x @ w[prefix + ".weight"].T + w[prefix + ".bias"]


def _mha(w, prefix, x, ctx_k, ctx_v, heads, mask, eps):
    """Cross-attention with RMS-normed q/k over the full width; mask [B|1, Q, N] bool (True = visible)."""
    q = _rms(_lin(w, prefix + ".q", x), w[prefix + ".norm_q.weight"], eps)
    k = _rms(_lin(w, prefix + ".k", ctx_k), w[prefix + ".norm_k.weight"], eps)
    v = _lin(w, prefix + ".v", ctx_v)
    b, nq, d = q.shape
    hd = d // heads
    qh = q.reshape(b, nq, heads, hd).transpose(0, 2, 1, 3)
    kh = k.reshape(b, -1, heads, hd).transpose(0, 2, 1, 3)
    vh = v.reshape(b, -1, heads, hd).transpose(0, 2, 1, 3)
    logits = qh @ kh.transpose(0, 1, 3, 2) / math.sqrt(hd)
    logits = np.where(mask[:, None], logits, -np.inf)
    attn = _softmax(logits)
    out = (attn @ vh).transpose(0, 2, 1, 3).reshape(b, nq, d)
    return _lin(w, prefix + ".o", out), attn


def np_queries(w, grids, d):
    """Query order, band masks and initial queries, from the reference's rules."""
    n = sum(h * wd for h, wd in grids)
    rows, masks, offset = [], [], 0
    for view, (gh, gw) in enumerate(grids):
        for s in range((gh + 1) // 2):
            m = np.zeros(n, bool)
            for r in (2 * s, 2 * s + 1):
                if r < gh:
                    m[offset + r * gw : offset + (r + 1) * gw] = True
            rows.append((0, view, 2 * s))
            masks.append(m)
        for s in range((gw + 1) // 2):
            m = np.zeros(n, bool)
            for c in (2 * s, 2 * s + 1):
                if c < gw:
                    m[offset + c : offset + gh * gw : gw] = True
            rows.append((1, view, 2 * s))
            masks.append(m)
        offset += gh * gw
    i = np.arange(d // 2)
    q = []
    for k, (typ, view, pos) in enumerate(rows):
        angle = pos * np.exp(-math.log(1e4) * i / (d // 2))
        sin_pos = np.concatenate([np.cos(angle), np.sin(angle)])
        q.append(w["query_content"][0, k] + w["query_type_embed.weight"][typ] + w["query_view_embed.weight"][view]
                 + sin_pos)  # fmt: skip
    return np.stack(q), np.stack(masks)


def np_compactor(w, grids, heads, s, text, mask, eps=1e-6):
    """REFERENCE.md section 5, steps 1-5: returns z [B,K,d] and the last read attention [B,H,K,N]."""
    x = _lin(w, "conditioning_patch_proj", s)
    m = _lin(w, "conditioning_motivation_proj", text)
    c, _ = _mha(w, "conditioning_patch_to_motivation", x, m, m, heads, np.where(
        mask.any(-1, keepdims=True), mask, np.arange(mask.shape[1]) == 0)[:, None, :], eps)  # fmt: skip
    c = c * mask.any(-1)[:, None, None]
    hidden = _gelu(_lin(w, "conditioning_key_mlp.0", np.concatenate([x, c, x * c], -1)))
    keys = _lin(w, "conditioning_key_mlp.2", hidden)
    values = _lin(w, "conditioning_value_proj", x)
    q0, band = np_queries(w, grids, x.shape[-1])
    q = np.broadcast_to(q0, (s.shape[0],) + q0.shape).copy()
    blocks = sorted({int(k.split(".")[1]) for k in w if k.startswith("conditioning_read_blocks.")})
    attn = None
    for i in blocks:
        p = f"conditioning_read_blocks.{i}"
        normed = _layer_norm(q, w[p + ".norm_q.weight"], w[p + ".norm_q.bias"], eps)
        delta, attn = _mha(w, p + ".read_attn", normed, keys, values, heads, band[None], eps)
        q = q + delta
        h = _layer_norm(q, w[p + ".norm_ffn.weight"], w[p + ".norm_ffn.bias"], eps)
        q = q + _lin(w, p + ".ffn.net.3", _gelu(_lin(w, p + ".ffn.net.0", h)))
    z = _layer_norm(q, w["norm_output.weight"], w["norm_output.bias"], eps)
    return z, attn, band


@pytest.fixture(scope="module")
def odd_setup():
    """Odd grids (3x5, 2x2, 1x3) so the last H/V bands are one row/column wide."""
    cfg = tiny_preset("robotwin", [("a", 48, 80), ("b", 32, 32), ("c", 16, 48)])
    compactor = seeded_policy(cfg, seed=11).compactor
    weights = {k: v.double().numpy() for k, v in compactor.state_dict().items()}
    inputs = tiny_inputs(cfg, batch=3, seed=5)
    inputs["text_mask"][2] = False  # a sample without a single real token
    inputs["text"][2] = 0.0
    return cfg, compactor, weights, inputs


def _run(compactor, inputs, dtype=torch.float32, return_attn=True):
    c = copy.deepcopy(compactor).to(dtype) if dtype != torch.float32 else compactor
    with torch.no_grad():
        return c(inputs["world_tokens"], inputs["text"], inputs["text_mask"], return_attn=return_attn)


def test_band_layout_matches_reference_rule(odd_setup):
    cfg, _compactor, weights, _ = odd_setup
    _, band = np_queries(weights, cfg.grids, cfg.compact_dim)
    assert cfg.num_queries == (2 + 3) + (1 + 1) + (1 + 2) == band.shape[0]
    assert np.array_equal(band_layout(cfg).visible_mask().numpy(), band)


def test_fp32_matches_numpy_restatement(odd_setup):
    cfg, compactor, weights, inputs = odd_setup
    z, attn = _run(compactor, inputs)
    z_ref, attn_ref, _ = np_compactor(weights, cfg.grids, cfg.compact_heads,
                                      inputs["world_tokens"].double().numpy(), inputs["text"].double().numpy(),
                                      inputs["text_mask"].numpy())  # fmt: skip
    dz = np.abs(z.double().numpy() - z_ref).max()
    da = np.abs(attn.double().numpy() - attn_ref).max()
    print(f"fp32 vs numpy: max |dz| = {dz:.3g}, max |dattn| = {da:.3g}")
    assert dz < FP32_TOL and da < FP32_TOL
    assert torch.isfinite(z).all()


def test_bf16_within_stated_tolerance(odd_setup):
    cfg, compactor, weights, inputs = odd_setup
    z, attn = _run(compactor, inputs, dtype=torch.bfloat16)
    z_ref, attn_ref, _ = np_compactor(weights, cfg.grids, cfg.compact_heads,
                                      inputs["world_tokens"].double().numpy(), inputs["text"].double().numpy(),
                                      inputs["text_mask"].numpy())  # fmt: skip
    dz = np.abs(z.double().numpy() - z_ref).max()
    da = np.abs(attn.double().numpy() - attn_ref).max()
    print(f"bf16 vs numpy: max |dz| = {dz:.3g}, max |dattn| = {da:.3g}")
    assert z.dtype == torch.float32  # bf16 weights run as the release's autocast: LayerNorm output in float32
    assert dz < BF16_TOL and da < BF16_TOL


def test_attention_rows_sum_to_one_and_zero_outside_band(odd_setup):
    cfg, compactor, _, inputs = odd_setup
    _, attn = _run(compactor, inputs)
    assert attn.shape == (3, cfg.compact_heads, cfg.num_queries, cfg.num_patches)
    visible = band_layout(cfg).visible_mask()
    assert torch.allclose(attn.sum(-1), torch.ones(()), atol=1e-6)
    assert (attn[..., ~visible] == 0).all()  # exactly zero, not merely small
    assert (attn[..., visible] > 0).all()


def test_explicit_softmax_equals_sdpa(odd_setup):
    _, compactor, _, inputs = odd_setup
    z_explicit, attn = _run(compactor, inputs, return_attn=True)
    z_sdpa, none = _run(compactor, inputs, return_attn=False)
    diff = (z_explicit - z_sdpa).abs().max().item()
    print(f"explicit vs SDPA: max |dz| = {diff:.3g}")
    assert none is None and attn is not None
    assert diff < 1e-6


def test_query_reads_only_its_band(odd_setup):
    cfg, compactor, _, inputs = odd_setup
    z0, _ = _run(compactor, inputs)
    changed = dict(inputs)
    s = inputs["world_tokens"].clone()
    s[:, 7] += 3.0  # patch 7 = view 0, row 1, col 2
    changed["world_tokens"] = s
    z1, _ = _run(compactor, changed)
    sees = band_layout(cfg).visible_mask()[:, 7]
    moved = (z1 - z0).abs().amax(dim=(0, 2)) > 0
    assert torch.equal(moved, sees)


def test_no_valid_text_gives_zero_context_not_nan(odd_setup):
    _, compactor, _, inputs = odd_setup
    z, _ = _run(compactor, inputs)
    assert torch.isfinite(z[2]).all()


def test_legacy_perceiver_keys_present():
    cfg = tiny_preset("libero")
    sd = Compactor(cfg).state_dict()
    d, w = cfg.compact_dim, cfg.world_dim
    assert sd["resampler.layers.0.1.k.weight"].shape == (d, w)
    assert sd["resampler.layers.0.1.q.weight"].shape == (d, d)
    assert sd["resampler.layers.0.1.norm_q.weight"].shape == (d,)
    assert sd["resampler.layers.1.3.net.0.weight"].shape == (d * cfg.compact_mlp_ratio, d)
    assert sd["resampler.layers.1.0.weight"].shape == (d,)
    assert not any(k.startswith("resampler.queries") for k in sd)


def test_missing_text_is_an_error_not_a_fallback(odd_setup):
    _, compactor, _, inputs = odd_setup
    with pytest.raises(UserInputError, match="needs the task text"):
        compactor(inputs["world_tokens"], None, None)


def test_bad_shapes_are_errors(odd_setup):
    _cfg, compactor, _, inputs = odd_setup
    with pytest.raises(UserInputError, match="source tokens have shape"):
        compactor(inputs["world_tokens"][:, :-1], inputs["text"], inputs["text_mask"])
    with pytest.raises(UserInputError, match="text embeddings have shape"):
        compactor(inputs["world_tokens"], inputs["text"][..., :-1], inputs["text_mask"])
    with pytest.raises(UserInputError, match="text mask has shape"):
        compactor(inputs["world_tokens"], inputs["text"], inputs["text_mask"].float())
