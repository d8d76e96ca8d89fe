"""The grid sampler against a numpy restatement of REFERENCE.md section 5 (sampler).

How the golden is made: seeded random sampler weights go, as float64 arrays, into
``np_sampler`` below, which builds the canvas from the origin rule, evaluates the
coordinate head, and samples with a hand-written bilinear interpolation using the
stated convention (+-1 are the map's outer edges, patch j centred at (2j+1)/W - 1,
zero outside). No torch op is used on the reference side.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from copper_ckpt_helpers import seeded_policy

from copper_probe.errors import UserInputError
from copper_probe.models.config import get_preset, tiny_preset
from copper_probe.models.sampler import GridSampler


def _lin(w, p, x):
    return x @ w[p + ".weight"].T + w[p + ".bias"]


def _bilinear(fmap, x, y):
    """fmap [C,H,W]; x, y in [-1,1] (x = column) -> [C], zero padding, align_corners=False."""
    c, h, wd = fmap.shape
    ix, iy = ((x + 1) * wd - 1) / 2, ((y + 1) * h - 1) / 2
    x0, y0 = int(np.floor(ix)), int(np.floor(iy))
    out = np.zeros(c)
    for yy, wy in ((y0, 1 - (iy - y0)), (y0 + 1, iy - y0)):
        for xx, wx in ((x0, 1 - (ix - x0)), (x0 + 1, ix - x0)):
            if 0 <= yy < h and 0 <= xx < wd:
                out += wy * wx * fmap[:, yy, xx]
    return out


def _coord_head(w, pooled):
    hidden = np.maximum(_lin(w, "coord_head.0", pooled), 0)
    return 2.0 / (1.0 + np.exp(-_lin(w, "coord_head.2", hidden))) - 1.0


def _coord_enc(w, xy):
    return _lin(w, "coord_encoder.2", np.maximum(_lin(w, "coord_encoder.0", xy), 0))


def np_sampler(w, cfg, patches):
    """patches [B,N,C] float64 -> (tokens, coords, source keys)."""
    b, _, c = patches.shape
    grids = cfg.grids
    offsets = np.cumsum([0] + [h * wd for h, wd in grids])
    views = [patches[:, offsets[i] : offsets[i + 1]].reshape(b, h, wd, c).transpose(0, 3, 1, 2)
             for i, (h, wd) in enumerate(grids)]  # fmt: skip
    t = cfg.sampler_tokens
    if cfg.sampler_global_canvas:
        top_h, top_w = grids[0]
        rows = top_h + max(h for h, _ in grids[1:])
        cols = max(top_w, sum(wd for _, wd in grids[1:]))
        origins = [(0, (cols - top_w) // 2)]
        for i in range(1, len(grids)):
            origins.append((top_h, sum(wd for _, wd in grids[1:i])))
        canvas = np.zeros((b, c, rows, cols))
        for v, (r0, c0), (h, wd) in zip(views, origins, grids, strict=True):
            canvas[:, :, r0 : r0 + h, c0 : c0 + wd] = v
        coords = _coord_head(w, patches.mean(1)).reshape(b, t, 2)
        raw = np.stack([[_bilinear(canvas[i], *coords[i, j]) for j in range(t)] for i in range(b)])
        tokens = _lin(w, "sampled_visual_proj", raw) + _coord_enc(w, coords)
    else:
        toks, cos = [], []
        for vi, v in enumerate(views):
            pooled = v.mean(axis=(2, 3)) + w["view_type_embed_for_coord.weight"][vi]
            xy = _coord_head(w, pooled).reshape(b, t, 2)
            raw = np.stack([[_bilinear(v[i], *xy[i, j]) for j in range(t)] for i in range(b)])
            tok = _lin(w, "sampled_visual_proj", raw) + _coord_enc(w, xy) + w["view_type_embed_for_token.weight"][vi]
            toks.append(tok)
            cos.append(xy)
        tokens, coords = np.concatenate(toks, 1), np.stack(cos, 1)
    return tokens, coords, _lin(w, "sampled_visual_proj", patches)


@pytest.mark.parametrize("kind", ["robotwin", "libero"])
def test_fp32_matches_numpy_restatement(kind):
    cams = ([("top", 48, 80), ("l", 32, 32), ("r", 16, 48)] if kind == "robotwin"
            else [("a", 48, 64), ("b", 48, 64)])  # fmt: skip
    cfg = tiny_preset(kind, cams)
    sampler = seeded_policy(cfg, seed=3).abstract_grid_sampler
    w = {k: v.double().numpy() for k, v in sampler.state_dict().items()}
    patches = torch.randn(2, cfg.num_patches, cfg.dino.hidden_size, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        out = sampler(patches)
    tokens, coords, keys = np_sampler(w, cfg, patches.double().numpy())
    diffs = [np.abs(a.double().numpy() - b).max() for a, b in
             ((out.tokens, tokens), (out.coords, coords), (out.source_keys, keys))]  # fmt: skip
    print(f"{kind} sampler fp32 vs numpy: tokens {diffs[0]:.3g}, coords {diffs[1]:.3g}, keys {diffs[2]:.3g}")
    assert max(diffs) < 1e-5
    expected_coords = (2, 8, 2) if kind == "robotwin" else (2, 2, 4, 2)
    assert tuple(out.coords.shape) == expected_coords
    assert out.tokens.shape == (2, cfg.num_current_tokens, cfg.hidden_dim)
    assert (out.coords.abs() <= 1).all()


def test_patch_centre_samples_the_patch_exactly():
    cfg = tiny_preset("robotwin")
    sampler = seeded_policy(cfg, seed=4).abstract_grid_sampler
    rows, cols = cfg.canvas
    # Point every token at the centre of canvas patch (r, c) = (4, 3): x = (2c+1)/W - 1, y = (2r+1)/H - 1.
    x, y = (2 * 3 + 1) / cols - 1, (2 * 4 + 1) / rows - 1
    u = torch.tensor([(x + 1) / 2, (y + 1) / 2]).repeat(cfg.sampler_tokens)
    with torch.no_grad():
        sampler.coord_head[2].weight.zero_()
        sampler.coord_head[2].bias.copy_(torch.log(u / (1 - u)))
        patches = torch.randn(1, cfg.num_patches, cfg.dino.hidden_size)
        out = sampler(patches)
    # Canvas (4, 3) is the right wrist's (0, 1): view 2 starts at offset 16 + 4, grid 2x2.
    index = cfg.view_patch_offsets[2] + 0 * 2 + 1
    assert cfg.view_origins[2] == (4, 2)
    expected = out.source_keys[0, index] + sampler.coord_encoder(out.coords[0, 0])
    assert torch.allclose(out.tokens[0], expected.expand_as(out.tokens[0]), atol=1e-5)


def test_full_robotwin_canvas_is_tiled():
    cfg = get_preset("robotwin")
    assert cfg.canvas == (24, 20)
    covered = np.zeros(cfg.canvas, bool)
    for (h, w), (r, c) in zip(cfg.grids, cfg.view_origins, strict=True):
        assert not covered[r : r + h, c : c + w].any()
        covered[r : r + h, c : c + w] = True
    assert covered.all()


def test_libero_has_view_type_embeds_and_robotwin_not():
    lib = GridSampler(tiny_preset("libero")).state_dict()
    rob = GridSampler(tiny_preset("robotwin")).state_dict()
    assert "view_type_embed_for_coord.weight" in lib and "view_type_embed_for_token.weight" in lib
    assert not any(k.startswith("view_type") for k in rob)
    assert not any(k.startswith("coord_heads") for k in list(lib) + list(rob))


def test_wrong_input_shape_is_an_error():
    cfg = tiny_preset("robotwin")
    with pytest.raises(UserInputError, match="grid sampler input has shape"):
        GridSampler(cfg)(torch.zeros(1, cfg.num_patches + 1, cfg.dino.hidden_size))
