"""``copper-probe inspect | init | convert | verify``."""

from __future__ import annotations

import json

from copper_ckpt_helpers import forget_reference, write_reference, write_tiny_released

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


def test_inspect_reports_the_separately_shipped_encoders(tmp_path, capsys, monkeypatch):
    from copper_probe.models import pretrained
    from copper_probe.models.world_encoder import VJEPA21Architecture

    # The tiny stand-in's world width (32) plays ViT-L's, so the plan looks for the release's V-JEPA file.
    monkeypatch.setattr(pretrained, "VIT_LARGE", VJEPA21Architecture(embed_dim=32, depth=12, num_heads=2, mlp_ratio=1.0))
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


def test_verify_runs_both_implementations(tmp_path, capsys):
    ref = write_reference(tmp_path / "ref")
    path, _ = write_tiny_released(tmp_path / "policy.pt", "tiny-robotwin")
    try:
        assert main(["verify", str(path), "--reference", str(ref), "--preset", "tiny-robotwin", "--json"]) == 0
    finally:
        forget_reference()
    result = json.loads(capsys.readouterr().out)
    for key in ("z_max_abs_diff", "attn_max_abs_diff", "v_max_abs_diff", "coords_max_abs_diff"):
        assert result[key] == 0.0, key
