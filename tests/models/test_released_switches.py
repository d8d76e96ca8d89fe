"""A released payload whose computing switches take values the bundled model does not implement is
refused by name, not loaded and run differently."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from copper_probe.cli import main
from copper_probe.models.checkpoint import load_policy, read_checkpoint, write_released

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "extractors"))
import extract_helpers as helpers  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("switches")
    ckpt, _, _ = helpers.tiny_setup(root, episodes_per_task=1)
    return root, read_checkpoint(ckpt)


def _payload(tiny, name, **model_config):
    root, raw = tiny
    overrides = dict(raw.config_overrides) or {"copper_probe_config": raw.config.to_dict()}
    return write_released(root / f"{name}.pt", raw.tensors, model_config, overrides, step=1, dit_aliases=False)


@pytest.mark.parametrize(("switch", "value", "implemented"), [
    ("mot_structure_mode", "fastwam_joint", "'fastwam'"),
    ("video_context_uses_proprio", True, "false (proprio on the action side only)"),
    ("compact_attention_mode", "competitive", "'standard'"),
    ("enable_fp32_modules", True, "false (bf16 weights under autocast"),
    ("compact_spatial_mode", "v_anchor", "'axis_spatial' (7v7h)"),
    ("proprio_injection_mode", "action_prefix", "'context'"),
    ("video_context_uses_proprio", 1, "false"),
])  # fmt: skip
def test_an_unimplemented_switch_is_refused_by_name(tiny, capsys, switch, value, implemented):
    path = _payload(tiny, f"{switch}-{value}", **{switch: value})
    assert main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert f"{switch}={value!r}" in err and implemented in err and "so it is refused" in err


def test_a_compact_layout_other_than_the_models_is_refused(tiny, capsys):
    path = _payload(tiny, "layout", compact_view_rope_layout="horizontal")  # the tiny robotwin model is a T shape
    assert main(["inspect", str(path)]) == 2
    assert "compact_view_rope_layout='horizontal' differs from the model's view layout" in capsys.readouterr().err


def test_the_released_values_load(tiny):
    path = _payload(tiny, "released", mot_structure_mode="fastwam", video_context_uses_proprio=False,
                    compact_attention_mode="standard", enable_fp32_modules=False, compact_spatial_mode="7v7h",
                    compact_token_layout="spatial_global", compact_token_scope="hybrid",
                    compact_conditioning_mode="patch_motivation_key", compact_view_rope_layout=None,
                    legacy_batched_view_dino_encoder=False)  # fmt: skip
    assert load_policy(path).config.preset == "tiny-robotwin"
