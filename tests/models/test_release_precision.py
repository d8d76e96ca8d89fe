"""The release's low-precision run, mirrored: bf16 weights under autocast, float32 world tokens,
LayerNorm, softmax and the query residual in float32 (what CUDA autocast gives the released
compactor). Checked on the CPU against float64, at the released LIBERO width, beside the
pure-bf16 cast the toolkit used before."""

from __future__ import annotations

import copy

import pytest
import torch

from copper_probe.models import compactor as compactor_module
from copper_probe.models.compactor import Compactor
from copper_probe.models.config import get_preset


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm())


@pytest.fixture(scope="module")
def released_width():
    torch.manual_seed(0)
    cfg = get_preset("libero")
    model = Compactor(cfg).eval()
    g = torch.Generator().manual_seed(1)
    source = torch.randn(2, cfg.num_patches, cfg.world_dim, generator=g)
    text = torch.randn(2, cfg.text_max_tokens, cfg.text_dim, generator=g) * 0.1
    mask = torch.arange(cfg.text_max_tokens)[None] < torch.tensor([20, 9])[:, None]
    with torch.no_grad():
        ref = copy.deepcopy(model).double()(source.double(), text.double(), mask, return_attn=True)
    return model, source, text, mask, ref


def test_mixed_precision_halves_the_error_of_a_pure_bf16_cast(released_width):
    model, source, text, mask, (z_ref, attn_ref) = released_width
    bf16 = copy.deepcopy(model).to(torch.bfloat16)
    with torch.no_grad():
        z, attn = bf16(source, text, mask, return_attn=True)
        # The previous behaviour, for the comparison: every op in bf16.
        with compactor_module.pure_low_precision():
            z_pure, _ = bf16(source.to(torch.bfloat16), text.to(torch.bfloat16), mask, return_attn=True)
    assert z_pure.dtype == torch.bfloat16
    assert z.dtype == torch.float32 and attn.dtype == torch.float32  # LayerNorm / softmax outputs
    err, err_pure = _relative(z, z_ref), _relative(z_pure, z_ref)
    # Measured: 2.9e-3 against 8.0e-3 (the GPU figures: 4.0e-3 against 8.5e-3).
    assert err < 4.5e-3, err
    assert err_pure > 2 * err, (err, err_pure)
    assert _relative(attn, attn_ref) < 1e-2
    rows = attn.sum(dim=-1)
    assert torch.allclose(rows, torch.ones_like(rows), atol=1e-5)  # float32 probabilities sum to 1
    outside = ~compactor_module.band_layout(model.cfg).visible_mask()
    assert bool((attn[..., outside] == 0).all())


def test_the_float32_path_is_unchanged_by_the_low_precision_rules(released_width):
    model, source, text, mask, (z_ref, _) = released_width
    with torch.no_grad():
        z, _ = model(source, text, mask)
        z_attn, _ = model(source, text, mask, return_attn=True)
    assert z.dtype == torch.float32
    assert _relative(z, z_ref) < 1e-5
    assert torch.allclose(z, z_attn, atol=1e-5)  # SDPA and the explicit softmax agree in float32


def test_bf16_extraction_keeps_world_tokens_in_float32(tmp_path):
    """An extraction in bf16 lands within the mixed-precision bound of the float32 one."""
    import sys
    from pathlib import Path

    from copper_probe.cli import main
    from copper_probe.io import load_export

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "extractors"))
    import extract_helpers as helpers

    ckpt, ds, text = helpers.tiny_setup(tmp_path, episodes_per_task=1)
    exports = {}
    for dtype in ("float32", "bfloat16"):
        out = tmp_path / dtype
        argv = ["extract", str(ckpt), "--dataset", str(ds), "--text-embeddings", str(text), "--out", str(out),
                "--dtype", dtype, "--perturbations", "blur"]  # fmt: skip
        assert main(argv) == 0
        exports[dtype] = load_export(out)
    z32, z16 = exports["float32"].reps["z"], exports["bfloat16"].reps["z"]
    assert _relative(z16, z32) < 2e-2
