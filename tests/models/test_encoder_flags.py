"""The encoder flags (``--world-encoder``, ``--text-encoder``, ``--text-tokenizer``,
``--text-embeddings``): ``pretrained.resolve_encoders`` and what ``inspect`` reports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from copper_ckpt_helpers import write_tiny_released

from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.models.inspect import inspect_checkpoint
from copper_probe.models.pretrained import TextEncoderFiles, resolve_encoders
from copper_probe.models.text_encoder import save_text_embeddings

VJEPA = "vjepa2_1_vitl_dist_vitG_384.pt"


def _touch(path: Path, text: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _text_folder(folder: Path) -> Path:
    """The files the locator looks for (it reads none of them)."""
    _touch(folder / "tokenizer" / "tokenizer_config.json", "{}")
    _touch(folder / "tokenizer" / "tokenizer.json", "{}")
    _touch(folder / "text_encoder" / "config.json", "{}")
    _touch(folder / "text_encoder" / "model.safetensors")
    return folder


def _release_tree(tmp_path: Path) -> Path:
    root = tmp_path / "pretrained_weights"
    _touch(root / "copper_policy" / "libero" / "policy.pt")
    _touch(root / "world_encoder" / "vjepa2_1_vit_large_384" / VJEPA)
    _text_folder(root / "text_encoder" / "wan22_ti2v_5b")
    return root


def test_the_release_tree_is_found_from_the_checkpoint(tmp_path):
    root = _release_tree(tmp_path)
    found = resolve_encoders(root / "copper_policy" / "libero" / "policy.pt")
    assert found["root"] == root
    world, text = found["world"], found["text"]
    assert (world["kind"], world["source"], world["error"]) == ("vjepa2_1", "search", None)
    assert world["path"] == root / "world_encoder" / "vjepa2_1_vit_large_384" / VJEPA
    assert (text["kind"], text["source"]) == ("umt5", "search")
    base = root / "text_encoder" / "wan22_ti2v_5b"
    assert text["path"] == base / "text_encoder"
    assert text["files"] == TextEncoderFiles(model_dir=base / "text_encoder", tokenizer_dir=base / "tokenizer")
    assert "pretrained_weights/text_encoder/wan22_ti2v_5b" in text["release_path"]


def test_explicit_choices_win_over_the_tree(tmp_path):
    root = _release_tree(tmp_path)
    ckpt = root / "copper_policy" / "libero" / "policy.pt"
    other_world = _touch(tmp_path / "elsewhere" / "encoder.pt")
    other_text = _text_folder(tmp_path / "wan")
    tok = _text_folder(tmp_path / "tok") / "tokenizer"
    found = resolve_encoders(ckpt, other_world, other_text, tok)
    assert (found["world"]["path"], found["world"]["source"]) == (other_world, "flag")
    assert found["text"]["files"] == TextEncoderFiles(model_dir=other_text / "text_encoder", tokenizer_dir=tok)
    assert found["text"]["source"] == "flag"
    pixels = resolve_encoders(ckpt, "pixels", need_text=False)
    assert pixels["text"] is None
    assert {k: pixels["world"][k] for k in ("kind", "path", "source", "release_path")} == {
        "kind": "pixels", "path": None, "source": "flag", "release_path": None}  # fmt: skip
    emb = _touch(tmp_path / "emb.safetensors")
    pre = resolve_encoders(ckpt, embeddings=emb, need_world=False)
    assert pre["world"] is None and (pre["text"]["kind"], pre["text"]["path"]) == ("precomputed", emb)


def test_strict_raises_the_locator_errors_and_lenient_records_them(tmp_path):
    lonely = _touch(tmp_path / "lonely" / "policy.pt")
    with pytest.raises(UserInputError, match=r"V-JEPA 2\.1 world encoder vjepa2_1_vitl_dist_vitG_384\.pt not found "
                                             r"\(searched: no pretrained_weights/ folder was found\)"):  # fmt: skip
        resolve_encoders(lonely)
    with pytest.raises(UserInputError, match=r"umT5 text encoder not found .*pass --text-encoder PATH"):
        resolve_encoders(lonely, need_world=False)
    found = resolve_encoders(lonely, strict=False)
    assert found["root"] is None
    assert found["world"]["path"] is None and "world encoder" in found["world"]["error"]
    assert found["text"]["path"] is None and "umT5 text encoder not found" in found["text"]["error"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"world": "absent.pt"}, r"world encoder vjepa2_1_vitl_dist_vitG_384\.pt not found \(searched: .*absent\.pt\)"),
        ({"text": "absent"}, r"umT5 text encoder not found \(searched: .*absent; expected config\.json"),
        ({"tokenizer": "absent"}, r"umT5 tokenizer not found at .*absent: expected tokenizer_config\.json"),
        ({"embeddings": "absent.safetensors"}, r"precomputed text embeddings not found: expected a \.safetensors"),
        ({"text": ".", "embeddings": "e.safetensors"}, r"pass --text-encoder or --text-embeddings, not both"),
        ({"tokenizer": ".", "embeddings": "e.safetensors"}, r"only read with the umT5 encoder.*drop --text-tokenizer"),
        ({"pretrained_root": "absent"}, r"pretrained weights folder .*absent does not exist"),
    ],
)
def test_explicit_paths_that_are_wrong_always_raise(tmp_path, kwargs, message):
    with pytest.raises(UserInputError, match=message):
        resolve_encoders(None, strict=False, **{k: tmp_path / v for k, v in kwargs.items()})


def _embeddings(path: Path) -> Path:
    mask = torch.tensor([[True, True, False]])
    return save_text_embeddings(path, ["pick up the cup"], torch.ones(1, 3, 24) * mask[..., None], mask)


def test_inspect_honours_the_flags(tmp_path, capsys):
    path, _ = write_tiny_released(tmp_path / "policy.pt", "tiny-robotwin")
    world = _touch(tmp_path / "my_vjepa.pt")
    emb = _embeddings(tmp_path / "emb.safetensors")
    assert main(["inspect", str(path), "--preset", "tiny-robotwin", "--json"]) == 0
    before = json.loads(capsys.readouterr().out)["extraction"]["external"]
    # Without a flag the 32-wide model reads pixel patches, as extraction plans it; the text encoder is not found.
    assert [e["found"] for e in before] == ["pixels", None]
    assert main(["inspect", str(path), "--preset", "tiny-robotwin", "--world-encoder", str(world),
                 "--text-embeddings", str(emb), "--json"]) == 0  # fmt: skip
    after = json.loads(capsys.readouterr().out)["extraction"]["external"]
    assert [(e["kind"], e["found"], e["source"]) for e in after] == [
        ("vjepa2_1", str(world), "flag"), ("precomputed", str(emb), "flag")]  # fmt: skip
    assert main(["inspect", str(path), "--preset", "tiny-robotwin", "--world-encoder", str(world)]) == 0
    out = capsys.readouterr().out
    assert f"world encoder (V-JEPA 2.1 ViT-L): found at {world} (given)" in out
    assert "text encoder (umT5 + tokenizer): not found (the release keeps it at pretrained_weights/" in out


def test_inspect_a_preset_with_pixels_and_a_text_folder(tmp_path, capsys):
    text = _text_folder(tmp_path / "wan")
    assert main(["inspect", "--preset", "tiny-libero", "--world-encoder", "pixels", "--text-encoder", str(text)]) == 0
    out = capsys.readouterr().out
    assert "uses the world encoder (pixel patches): no file needed" in out
    assert f"text encoder (umT5 + tokenizer): found at {text / 'text_encoder'} (given)" in out


def test_inspect_refuses_a_flag_that_names_nothing(tmp_path, capsys):
    path, _ = write_tiny_released(tmp_path / "policy.pt", "tiny-robotwin")
    for flag, message in (("--world-encoder", "world encoder vjepa2_1_vitl_dist_vitG_384.pt not found (searched: "),
                          ("--text-encoder", "umT5 text encoder not found (searched: "),
                          ("--text-tokenizer", "umT5 tokenizer not found at "),
                          ("--text-embeddings", "precomputed text embeddings not found")):  # fmt: skip
        assert main(["inspect", str(path), "--preset", "tiny-robotwin", flag, str(tmp_path / "absent")]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, flag
    with pytest.raises(UserInputError, match=r"umT5 tokenizer not found at .*absent"):
        inspect_checkpoint(path, "tiny-robotwin", text_tokenizer=tmp_path / "absent")
