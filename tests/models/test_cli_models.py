"""``copper-probe inspect | init | convert | verify``."""

from __future__ import annotations

import json
import sys

from copper_ckpt_helpers import write_tiny_released

from copper_probe.cli import main


def test_inspect_preset_json_gives_the_released_counts(capsys):
    assert main(["inspect", "--preset", "robotwin", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["parameters"]["total"] == 2_027_590_852
    assert (info["K"], info["v_tokens"], info["N_f"], info["token_budget"]) == (36, 32, 4, 244)
    assert info["parameters"]["per_part"]["current_spatial_dino_encoder"] == 304_372_736
    assert next(v["key"] for v in info["views"]) == "observation.images.cam_high"
    assert info["key_check"] == "ok" and info["extraction"]["missing_parts"] == []
    assert info["format"] == "preset"


def test_inspect_a_released_file_as_text(tmp_path, capsys):
    path, _ = write_tiny_released(tmp_path / "policy.pt", "tiny-robotwin", dtype=__import__("torch").bfloat16)
    assert main(["inspect", str(path), "--preset", "tiny-robotwin"]) == 0
    out = capsys.readouterr().out
    assert "K = 8" in out and "bfloat16" in out and "[released]" in out and "key check:     ok" in out
    assert main(["inspect", str(path), "--preset", "tiny-robotwin", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["step"] == 1234 and info["dtype"] == "bfloat16"


def test_init_is_deterministic_and_marked_untrained(tmp_path, capsys):
    assert main(["init", str(tmp_path / "a"), "--preset", "tiny-libero", "--seed", "5"]) == 0
    assert main(["init", str(tmp_path / "b"), "--preset", "tiny-libero", "--seed", "5"]) == 0
    assert main(["init", str(tmp_path / "c"), "--preset", "tiny-libero", "--seed", "6"]) == 0
    for name in ("model.safetensors", "config.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "model.safetensors").read_bytes() != (tmp_path / "c" / "model.safetensors").read_bytes()
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())["config"]
    assert cfg["untrained"] is True and cfg["init_seed"] == 5
    assert "untrained" in capsys.readouterr().out


def test_init_sizes_a_tiny_model_from_a_lerobot_dataset(tmp_path, capsys):
    meta = tmp_path / "ds" / "meta"
    meta.mkdir(parents=True)
    features = {
        "observation.images.top": {"dtype": "video", "shape": [96, 128, 3], "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "video", "shape": [48, 64, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [6]},
        "action": {"dtype": "float32", "shape": [5]},
    }
    (meta / "info.json").write_text(json.dumps({"features": features}))
    assert main(["init", str(tmp_path / "m"), "--preset", "tiny-robotwin", "--dataset", str(tmp_path / "ds")]) == 0
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "m"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [(v["key"], v["height"], v["width"]) for v in info["views"]] == [
        ("observation.images.top", 96, 128), ("observation.images.wrist", 48, 64)]  # fmt: skip
    assert info["parameters"]["per_part"]["action_head"] == 5 * 32 + 5
    assert main(["init", str(tmp_path / "x"), "--preset", "robotwin", "--dataset", str(tmp_path / "ds")]) == 2
    assert "use tiny-*" in capsys.readouterr().err
    assert main(["init", str(tmp_path / "y"), "--preset", "tiny-libero", "--dataset", str(tmp_path)]) == 2
    assert "meta/info.json" in capsys.readouterr().err


def test_convert_both_ways(tmp_path, capsys):
    path, _ = write_tiny_released(tmp_path / "policy.pt", "tiny-libero")
    assert main(["convert", str(path), str(tmp_path / "tk"), "--preset", "tiny-libero"]) == 0
    first = capsys.readouterr().out
    assert main(["convert", str(tmp_path / "tk"), str(tmp_path / "back.pt")]) == 0
    second = capsys.readouterr().out
    assert first.split("(")[-1] == second.split("(")[-1]  # same content hash


def test_errors_are_one_line_exit_2(tmp_path, capsys):
    assert main(["inspect"]) == 2
    assert "needs a checkpoint path or --preset" in capsys.readouterr().err
    assert main(["inspect", "--preset", "nope"]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err
    (tmp_path / "ck").mkdir()
    assert main(["verify", str(tmp_path / "ck"), "--reference", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "is not the released Copper-Policy code" in err and err.count("\n") == 1


def test_inspect_reports_the_separately_shipped_encoders(tmp_path, capsys):
    root = tmp_path / "pretrained_weights"
    (root / "copper_policy" / "robotwin").mkdir(parents=True)
    (root / "world_encoder").mkdir()
    (root / "world_encoder" / "vjepa2_1_vitl_dist_vitG_384.pt").write_bytes(b"")
    path, _ = write_tiny_released(root / "copper_policy" / "robotwin" / "policy.pt", "tiny-robotwin")
    assert main(["inspect", str(path), "--preset", "tiny-robotwin", "--json"]) == 0
    world, text = json.loads(capsys.readouterr().out)["extraction"]["external"]
    assert world["found"].endswith("world_encoder/vjepa2_1_vitl_dist_vitG_384.pt")
    assert text["found"] is None and "text_encoder" in text["release_path"]
    assert main(["inspect", str(path), "--preset", "tiny-robotwin"]) == 0
    out = capsys.readouterr().out
    assert "world encoder (V-JEPA 2.1 ViT-L): found at" in out and "text encoder (umT5 + tokenizer): not found" in out


# A stand-in for the released package: the toolkit's own modules behind the released
# constructor keywords and call signatures. It checks verify's plumbing (keywords,
# strict weight transfer, the attention capture), not parity: the differences must be 0.
_STAND_IN_CCL = '''
import torch
from torch import nn
from copper_probe.models.compactor import Compactor, ReadBlock
from copper_probe.models.config import PolicyConfig, ViewSpec, get_preset


def _cfg(kw):
    views = tuple(ViewSpec(f"v{i}", 16 * h, 16 * w) for i, (h, w) in enumerate(kw["per_view_grid_sizes"]))
    return get_preset("tiny-robotwin").replace(
        views=views, world_dim=kw["input_dim"], compact_dim=kw["output_dim"], compact_depth=kw["depth"],
        compact_heads=kw["num_heads"], compact_head_dim=kw["head_dim"], compact_mlp_ratio=int(kw["mlp_ratio"]),
        text_dim=kw["conditioning_dim"], band_rows=kw["spatial_band_rows"], band_cols=kw["spatial_band_cols"],
        view_layout={"horizontal": "horizontal", "robotwin_tshape": "tshape"}[kw["view_rope_layout"]])


class _Block(ReadBlock):
    def forward(self, query_tokens, *, key_tokens, value_tokens, attn_bias=None, return_attn=False):
        q, attn = super().forward(query_tokens, key_tokens, value_tokens, attn_bias, return_attn)
        return (q, attn) if return_attn else q


class CompactControlLatent(Compactor):
    def __init__(self, **kw):
        cfg = _cfg(kw)
        assert kw["num_tokens"] == cfg.num_queries
        super().__init__(cfg)
        self.conditioning_read_blocks = nn.ModuleList(
            _Block(cfg.compact_dim, cfg.compact_heads, cfg.compact_head_dim, cfg.compact_mlp_ratio, cfg.eps)
            for _ in range(cfg.compact_depth))

    def forward(self, tokens, conditioning_context=None, conditioning_mask=None):
        x = self.conditioning_patch_proj(tokens)
        m = self.conditioning_motivation_proj(conditioning_context)
        bias = torch.zeros(conditioning_mask.shape).masked_fill(~conditioning_mask, float("-inf"))[:, None, None]
        c, _ = self.conditioning_patch_to_motivation(x, m, m, bias)
        keys = self.conditioning_key_mlp(torch.cat([x, c, x * c], dim=-1))
        values = self.conditioning_value_proj(x)
        q = self.queries(x.dtype, x.device).expand(x.shape[0], -1, -1)
        for block in self.conditioning_read_blocks:
            q = block(q, key_tokens=keys, value_tokens=values, attn_bias=self.band_bias(x.dtype, x.device))
        return self.norm_output(q)
'''
_STAND_IN_CSM = '''
from copper_probe.models.config import ViewSpec, get_preset
from copper_probe.models.sampler import GridSampler


class AbstractConditionedGridSampler(GridSampler):
    def __init__(self, **kw):
        views = tuple(ViewSpec(f"v{i}", 16 * h, 16 * w) for i, (h, w) in enumerate(kw["per_view_grid_sizes"]))
        base = get_preset("tiny-robotwin")
        super().__init__(base.replace(views=views, hidden_dim=kw["hidden_dim"], sampler_tokens=kw["num_tokens"],
                                      sampler_global_canvas=kw["global_canvas"]))

    def forward(self, spatial_tokens):
        out = super().forward(spatial_tokens)
        return out.tokens, out.coords
'''


def test_verify_runs_both_implementations(tmp_path, capsys):
    modules = tmp_path / "ref" / "wan_va" / "modules"
    modules.mkdir(parents=True)
    (tmp_path / "ref" / "wan_va" / "__init__.py").write_text("")
    (modules / "__init__.py").write_text("")
    (modules / "compact_control_latent.py").write_text(_STAND_IN_CCL)
    (modules / "compact_semantic_mot_model.py").write_text(_STAND_IN_CSM)
    path, _ = write_tiny_released(tmp_path / "policy.pt", "tiny-robotwin")
    try:
        assert main(["verify", str(path), "--reference", str(tmp_path / "ref"), "--preset", "tiny-robotwin",
                     "--json"]) == 0  # fmt: skip
    finally:
        # Later tests must not see the stand-in package.
        for name in [m for m in sys.modules if m == "wan_va" or m.startswith("wan_va.")]:
            del sys.modules[name]
    result = json.loads(capsys.readouterr().out)
    for key in ("z_max_abs_diff", "attn_max_abs_diff", "v_max_abs_diff", "coords_max_abs_diff"):
        assert result[key] == 0.0, key
