"""Finding the separately shipped encoders in pretrained_weights/ trees or from explicit paths.

The trees are built in tmp_path with empty placeholder files: finding reads names and
the shard index, never the weights. One test loads the golden V-JEPA checkpoint from a
found tree end to end.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.models.pretrained import (
    TextEncoderFiles,
    find_encoders,
    find_pretrained_root,
    find_text_encoder,
    find_world_encoder,
)

GOLDEN_CKPT = Path(__file__).resolve().parents[1] / "fixtures" / "vjepa_golden" / "vjepa2_1_tiny.pt"
VJEPA = "vjepa2_1_vitl_dist_vitG_384.pt"


def _touch(path: Path, text: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _tokenizer(folder: Path) -> Path:
    _touch(folder / "tokenizer_config.json", "{}")
    _touch(folder / "tokenizer.json", "{}")
    return folder


def _model(folder: Path, shards: int = 0) -> Path:
    _touch(folder / "config.json", "{}")
    if shards:
        names = [f"model-{i + 1:05d}-of-{shards:05d}.safetensors" for i in range(shards)]
        weight_map = {f"w{i}": name for i, name in enumerate(names)}
        _touch(folder / "model.safetensors.index.json", json.dumps({"weight_map": weight_map}))
        for name in names:
            _touch(folder / name)
    else:
        _touch(folder / "model.safetensors")
    return folder


def _release_tree(tmp_path: Path) -> Path:
    """The layout tools/download_weights.py of the release produces."""
    root = tmp_path / "pretrained_weights"
    _touch(root / "copper_policy" / "libero" / "policy.pt")
    _touch(root / "world_encoder" / "vjepa2_1_vit_large_384" / VJEPA)
    _touch(root / "world_encoder" / "vjepa2_1_vit_large_384" / "source" / "hubconf.py")
    _tokenizer(root / "text_encoder" / "wan22_ti2v_5b" / "tokenizer")
    _model(root / "text_encoder" / "wan22_ti2v_5b" / "text_encoder", shards=3)
    return root


def test_release_tree_is_found_from_the_checkpoint(tmp_path):
    root = _release_tree(tmp_path)
    found = find_encoders(root / "copper_policy" / "libero" / "policy.pt")
    assert found.root == root.absolute()
    assert found.world_encoder == root.absolute() / "world_encoder" / "vjepa2_1_vit_large_384" / VJEPA
    text = found.text_encoder
    assert text == TextEncoderFiles(
        model_dir=root.absolute() / "text_encoder" / "wan22_ti2v_5b" / "text_encoder",
        tokenizer_dir=root.absolute() / "text_encoder" / "wan22_ti2v_5b" / "tokenizer",
    )
    assert [p.name for p in text.weight_files()] == [f"model-0000{i}-of-00003.safetensors" for i in (1, 2, 3)]


def test_pretrained_weights_beside_a_checkout(tmp_path):
    root = _release_tree(tmp_path / "Copper-Policy")
    _touch(tmp_path / "Copper-Policy" / "copper_policy" / "robotwin" / "policy.pt")
    assert (
        find_pretrained_root(tmp_path / "Copper-Policy" / "copper_policy" / "robotwin" / "policy.pt") == root.absolute()
    )


def test_encoder_folders_beside_copper_policy_without_the_name(tmp_path):
    base = tmp_path / "downloads"
    _touch(base / "copper_policy" / "libero" / "policy.pt")
    _touch(base / "world_encoder" / VJEPA)
    assert find_pretrained_root(base / "copper_policy" / "libero" / "policy.pt") == base.absolute()
    assert find_encoders(base / "copper_policy" / "libero" / "policy.pt", need_text=False).world_encoder == (
        base.absolute() / "world_encoder" / VJEPA
    )


def test_flat_layouts(tmp_path):
    root = tmp_path / "pretrained_weights"
    _touch(root / "world_encoder" / VJEPA)
    _model(root / "text_encoder")
    _tokenizer(root / "text_encoder" / "tokenizer")
    assert find_world_encoder(root=root) == root / "world_encoder" / VJEPA
    assert find_text_encoder(root=root) == TextEncoderFiles(root / "text_encoder", root / "text_encoder" / "tokenizer")


def test_wan_folder_layout(tmp_path):
    wan = tmp_path / "Wan2.2-TI2V-5B-Diffusers"
    _model(wan / "text_encoder")
    _tokenizer(wan / "tokenizer")
    expected = TextEncoderFiles(wan / "text_encoder", wan / "tokenizer")
    assert find_text_encoder(wan) == expected
    # The model folder itself, with its tokenizer beside it.
    assert find_text_encoder(wan / "text_encoder") == expected


def test_explicit_paths_win(tmp_path):
    root = _release_tree(tmp_path)
    elsewhere = _touch(tmp_path / "mine" / "encoder.pt")
    tok = _tokenizer(tmp_path / "mine" / "tok")
    found = find_encoders(root / "copper_policy" / "libero" / "policy.pt", world_encoder=elsewhere, text_tokenizer=tok)
    assert found.world_encoder == elsewhere
    assert found.text_encoder.tokenizer_dir == tok
    assert find_world_encoder(root / "world_encoder") == root / "world_encoder" / "vjepa2_1_vit_large_384" / VJEPA


def test_explicit_root(tmp_path):
    root = _release_tree(tmp_path / "a")
    found = find_encoders(pretrained_root=root)
    assert found.root == root and found.world_encoder.name == VJEPA


def test_only_needed_encoders_are_looked_for(tmp_path):
    root = tmp_path / "pretrained_weights"
    _touch(root / "world_encoder" / VJEPA)
    found = find_encoders(pretrained_root=root, need_text=False)
    assert found.text_encoder is None and found.world_encoder is not None
    assert find_encoders(need_world=False, need_text=False) == type(found)(
        root=None, world_encoder=None, text_encoder=None
    )


def test_missing_world_encoder_names_the_file_and_the_release_path(tmp_path):
    root = tmp_path / "pretrained_weights"
    _model(root / "text_encoder")
    _tokenizer(root / "text_encoder" / "tokenizer")
    with pytest.raises(
        UserInputError,
        match=r"world encoder vjepa2_1_vitl_dist_vitG_384\.pt not found \(searched: .*world_encoder.*\); the Copper-Policy "
        r"release keeps it at pretrained_weights/world_encoder/vjepa2_1_vit_large_384/vjepa2_1_vitl_dist_vitG_384\.pt"
        r".*pass --world-encoder PATH",
    ) as info:
        find_encoders(pretrained_root=root)
    assert "\n" not in str(info.value)


def test_no_tree_at_all(tmp_path):
    with pytest.raises(UserInputError, match=r"searched: no pretrained_weights/ folder was found"):
        find_encoders(tmp_path / "lonely" / "policy.pt")
    with pytest.raises(UserInputError, match=r"umT5 text encoder not found \(searched: no pretrained_weights/ folder"):
        find_text_encoder()


def test_explicit_missing_paths(tmp_path):
    with pytest.raises(UserInputError, match=rf"searched: {tmp_path / 'nope.pt'}"):
        find_world_encoder(tmp_path / "nope.pt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserInputError, match=r"vjepa2_1_vit_large_384/vjepa2_1_vitl_dist_vitG_384\.pt"):
        find_world_encoder(tmp_path / "empty")
    with pytest.raises(
        UserInputError, match=r"umT5 text encoder not found .*text_encoder/wan22_ti2v_5b/\{tokenizer,text_encoder\}/"
    ):
        find_text_encoder(tmp_path / "empty")


def test_missing_pretrained_root(tmp_path):
    with pytest.raises(UserInputError, match=r"pretrained weights folder .* does not exist"):
        find_encoders(pretrained_root=tmp_path / "absent")


def test_missing_tokenizer(tmp_path):
    root = tmp_path / "pretrained_weights"
    _model(root / "text_encoder" / "wan22_ti2v_5b" / "text_encoder")
    with pytest.raises(
        UserInputError, match=r"umT5 tokenizer not found .*expected tokenizer_config\.json.*--text-tokenizer PATH"
    ):
        find_text_encoder(root=root)


def test_missing_shard_is_named(tmp_path):
    root = _release_tree(tmp_path)
    (root / "text_encoder" / "wan22_ti2v_5b" / "text_encoder" / "model-00002-of-00003.safetensors").unlink()
    with pytest.raises(
        UserInputError, match=r"incomplete: 1 of 3 shards missing \(model-00002-of-00003\.safetensors\)"
    ):
        find_text_encoder(root=root)


def test_broken_index(tmp_path):
    root = _release_tree(tmp_path)
    _touch(root / "text_encoder" / "wan22_ti2v_5b" / "text_encoder" / "model.safetensors.index.json", "{}")
    with pytest.raises(UserInputError, match=r"is not a safetensors index \(KeyError\)"):
        find_text_encoder(root=root)


def test_pickle_only_text_weights_are_refused(tmp_path):
    model = tmp_path / "te"
    _touch(model / "config.json", "{}")
    _touch(model / "pytorch_model.bin")
    _tokenizer(model / "tokenizer")
    with pytest.raises(UserInputError, match=r"ships pickle weights \(pytorch_model\.bin\)"):
        find_text_encoder(model)


def test_no_weights(tmp_path):
    model = tmp_path / "te"
    _touch(model / "config.json", "{}")
    _tokenizer(model / "tokenizer")
    with pytest.raises(UserInputError, match=r"has no model\.safetensors or model\.safetensors\.index\.json"):
        find_text_encoder(model)


def test_found_world_encoder_loads(tmp_path):
    from copper_probe.models.world_encoder import (
        VJEPA21Architecture,
        WorldEncoderConfig,
        build_world_encoder,
    )

    root = tmp_path / "pretrained_weights"
    target = root / "world_encoder" / "vjepa2_1_vit_large_384" / VJEPA
    target.parent.mkdir(parents=True)
    shutil.copyfile(GOLDEN_CKPT, target)
    path = find_encoders(pretrained_root=root, need_text=False).world_encoder
    tiny = VJEPA21Architecture(embed_dim=32, depth=12, num_heads=2, mlp_ratio=1.0)
    encoder = build_world_encoder(WorldEncoderConfig(weights=str(path), vjepa=tiny))
    assert encoder(torch.zeros(1, 3, 1, 32, 32)).shape == (1, 4, 32)
