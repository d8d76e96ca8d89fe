"""The frozen world encoders: V-JEPA 2.1 parity with the public code, pixels, user modules.

The golden in tests/fixtures/vjepa_golden was made by tools/make_vjepa_golden.py, which
runs the public facebookresearch/vjepa2 V-JEPA 2.1 VisionTransformer (outside this
repository) on seeded random weights of a tiny config with the same code paths
(tubelet-1 image embedding for T = 1, tubelet-2 for T = 2, interpolated 3-axis RoPE,
modality embeddings, the last norms_block as output norm). copper_probe's own module
must reproduce it: float32 to 1e-4 absolute (bit-identical on the machine that made
it), bf16 under autocast to 0.03 absolute (two bf16 ulps at the outputs' magnitude ~2.7).
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from copper_probe.errors import UserInputError
from copper_probe.models.world_encoder import (
    VIT_LARGE,
    PixelPatchEncoder,
    VJEPA21Architecture,
    VJEPA21ViT,
    WorldEncoderConfig,
    build_world_encoder,
    load_vjepa2_1,
    two_frame_clip,
)

GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "vjepa_golden"
TINY_CKPT = GOLDEN / "vjepa2_1_tiny.pt"


def _golden() -> tuple[dict[str, torch.Tensor], dict]:
    with safe_open(str(GOLDEN / "golden.safetensors"), framework="pt") as handle:
        tensors = {k: handle.get_tensor(k) for k in handle.keys()}  # noqa: SIM118 (not iterable)
        provenance = json.loads(handle.metadata()["provenance"])
    return tensors, provenance


GOLDEN_TENSORS, PROVENANCE = _golden()
TINY = VJEPA21Architecture(
    embed_dim=PROVENANCE["config"]["embed_dim"],
    depth=PROVENANCE["config"]["depth"],
    num_heads=PROVENANCE["config"]["num_heads"],
    mlp_ratio=PROVENANCE["config"]["mlp_ratio"],
)


def _pixels(case: str) -> torch.Tensor:
    # The same conversion the golden script applied to its uint8 pixels.
    return GOLDEN_TENSORS[f"{case}_pixels_u8"].float() * (2.0 / 255.0) - 1.0


def _tiny(precision: str = "float32", weights: Path = TINY_CKPT):
    return build_world_encoder(WorldEncoderConfig(weights=str(weights), vjepa=TINY, precision=precision))


def _tiny_state() -> dict[str, torch.Tensor]:
    return dict(torch.load(TINY_CKPT, weights_only=True)["ema_encoder"])


def _same_weights(a, b) -> bool:
    sa, sb = a.backbone.state_dict(), b.backbone.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.fixture(scope="module")
def tiny_fp32():
    return _tiny()


# ---------------------------------------------------------------- golden parity


@pytest.mark.parametrize("case", ["image", "video"])
def test_fp32_matches_public_vjepa2_1(tiny_fp32, case):
    out = tiny_fp32(_pixels(case))
    ref = GOLDEN_TENSORS[f"{case}_fp32"]
    diff = (out - ref).abs().max().item()
    print(f"V-JEPA 2.1 {case} fp32 max |diff| = {diff:.3g}")
    assert out.dtype == torch.float32
    assert out.shape == ref.shape
    assert diff <= 1e-4


@pytest.mark.parametrize("precision,suffix", [("bfloat16_autocast", "bf16_autocast"), ("bfloat16", "bf16")])
@pytest.mark.parametrize("case", ["image", "video"])
def test_bf16_matches_public_vjepa2_1(case, precision, suffix):
    out = _tiny(precision)(_pixels(case))
    ref = GOLDEN_TENSORS[f"{case}_{suffix}"].float()
    diff = (out - ref).abs().max().item()
    print(f"V-JEPA 2.1 {case} {precision} max |diff| = {diff:.3g}")
    assert out.dtype == torch.float32  # the release returns .float() tokens
    assert diff <= 0.03


def test_golden_is_sensitive_to_the_frame_count(tiny_fp32):
    # The same frame as T=1 (image embedding) and as a repeated T=2 clip (video
    # embedding) must differ: the two paths have their own weights.
    frame = _pixels("image")
    as_image = tiny_fp32(frame)
    as_clip = tiny_fp32(frame.repeat(1, 1, 2, 1, 1))
    assert as_image.shape == as_clip.shape
    assert (as_image - as_clip).abs().max() > 0.1


# ---------------------------------------------------------------- shapes


def test_single_frame_and_two_frame_shapes(tiny_fp32):
    image = torch.zeros(3, 3, 1, 64, 80)
    clip = torch.zeros(3, 3, 2, 64, 80)
    long_clip = torch.zeros(1, 3, 4, 64, 80)
    assert tiny_fp32(image).shape == (3, 4 * 5, 32)
    assert tiny_fp32(clip).shape == (3, 4 * 5, 32)
    assert tiny_fp32(long_clip).shape == (1, 2 * 4 * 5, 32)
    assert tiny_fp32.tokens_per_view(64, 80, 4) == 40


def test_views_are_encoded_separately_and_concatenated_in_order(tiny_fp32):
    generator = torch.Generator().manual_seed(3)
    top = torch.rand(2, 3, 1, 64, 80, generator=generator) * 2 - 1
    wrist = torch.rand(2, 3, 1, 32, 48, generator=generator) * 2 - 1
    joint = tiny_fp32([top, wrist])
    assert joint.shape == (2, 20 + 6, 32)
    assert torch.equal(joint[:, :20], tiny_fp32.encode_view(top))
    assert torch.equal(joint[:, 20:], tiny_fp32.encode_view(wrist))
    assert torch.equal(tiny_fp32([wrist, top])[:, :6], tiny_fp32.encode_view(wrist))


def test_two_frame_clip_orders_previous_then_current():
    current, previous = torch.full((2, 3, 32, 32), 0.5), torch.full((2, 3, 32, 32), -0.5)
    clip = two_frame_clip(current, previous)
    assert clip.shape == (2, 3, 2, 32, 32)
    assert torch.equal(clip[:, :, 0], previous) and torch.equal(clip[:, :, 1], current)
    assert torch.equal(two_frame_clip(current), torch.stack([current, current], dim=2))
    with pytest.raises(
        UserInputError,
        match=r"expected two frames \[B, 3, H, W\] of one shape, got \[2, 3, 32, 32\] and \[2, 3, 16, 32\]",
    ):
        two_frame_clip(current, previous[:, :, :16])


def test_released_view_sizes_give_the_reference_token_counts(tiny_fp32):
    # 196 per LIBERO view, 320 + 80 + 80 for RoboTwin (REFERENCE.md section 4).
    assert tiny_fp32.tokens_per_view(224, 224, 2) == 196
    assert [tiny_fp32.tokens_per_view(h, w) for h, w in [(256, 320), (128, 160), (128, 160)]] == [320, 80, 80]


def test_vit_large_structure_on_meta_device():
    with torch.device("meta"):
        model = VJEPA21ViT(VIT_LARGE)
    state = model.state_dict()
    assert state["patch_embed.proj.weight"].shape == (1024, 3, 2, 16, 16)
    assert state["patch_embed_img.proj.weight"].shape == (1024, 3, 1, 16, 16)
    assert state["blocks.23.attn.qkv.weight"].shape == (3072, 1024)
    assert state["blocks.23.mlp.fc1.weight"].shape == (4096, 1024)
    assert state["norms_block.3.weight"].shape == (1024,)
    assert state["img_mod_embed"].shape == (1, 1, 1024)
    assert "blocks.24.norm1.weight" not in state and "norms_block.4.weight" not in state
    assert VIT_LARGE.rope_axis_dim == 20  # 3 x 20 rotated channels + 4 passed through per 64-wide head
    per_block = 4 * 1024 + (3 * 1024 * 1024 + 3 * 1024) + (1024 * 1024 + 1024) + 2 * (4096 * 1024) + 4096 + 1024
    embeds = 1024 * 3 * 2 * 256 + 1024 + 1024 * 3 * 256 + 1024 + 2 * 1024
    assert sum(v.numel() for v in state.values()) == 24 * per_block + embeds + 4 * 2 * 1024


def test_encoder_is_frozen(tiny_fp32):
    assert not any(p.requires_grad for p in tiny_fp32.parameters())
    tiny_fp32.train()
    assert not tiny_fp32.training and not tiny_fp32.backbone.training


# ---------------------------------------------------------------- key mapping


@pytest.mark.parametrize("prefix", ["module.backbone.", "backbone.", "module.", ""])
def test_prefixes_are_removed(tmp_path, tiny_fp32, prefix):
    state = {prefix + k.removeprefix("module.backbone."): v for k, v in _tiny_state().items()}
    path = tmp_path / "ckpt.pt"
    torch.save({"ema_encoder": state, "epoch": 3}, path)
    assert _same_weights(_tiny(weights=path), tiny_fp32)


def test_float32_checkpoint_and_numpy_bookkeeping_load(tmp_path, tiny_fp32):
    np = pytest.importorskip("numpy")
    state = {k: v.float() for k, v in _tiny_state().items()}
    path = tmp_path / "fp32.pt"
    torch.save({"ema_encoder": state, "loss": np.float64(0.25), "lr": np.float32(1e-4)}, path)
    assert _same_weights(_tiny(weights=path), tiny_fp32)


def test_legacy_torch_format_loads_without_mmap(tmp_path, tiny_fp32):
    path = tmp_path / "legacy.pt"
    torch.save({"ema_encoder": _tiny_state()}, path, _use_new_zipfile_serialization=False)
    assert _same_weights(_tiny(weights=path), tiny_fp32)


def test_reads_ema_encoder_not_encoder(tmp_path, tiny_fp32):
    state = _tiny_state()
    other = {k: torch.zeros_like(v) for k, v in state.items()}
    path = tmp_path / "both.pt"
    torch.save({"encoder": other, "target_encoder": other, "ema_encoder": state}, path)
    assert _same_weights(_tiny(weights=path), tiny_fp32)


def _save_variant(tmp_path: Path, state: dict) -> Path:
    path = tmp_path / "variant.pt"
    torch.save({"ema_encoder": state}, path)
    return path


def test_missing_key_is_a_one_line_diff(tmp_path):
    state = _tiny_state()
    del state["module.backbone.blocks.11.mlp.fc2.bias"]
    with pytest.raises(UserInputError, match=r"missing 1 \(blocks\.11\.mlp\.fc2\.bias\)") as info:
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)
    assert "\n" not in str(info.value)


def test_unexpected_key_is_reported(tmp_path):
    state = _tiny_state()
    state["module.backbone.pos_embed"] = torch.zeros(1, 4, 32)
    with pytest.raises(UserInputError, match=r"unexpected 1 \(pos_embed\)"):
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)


def test_shape_mismatch_is_reported(tmp_path):
    state = _tiny_state()
    state["module.backbone.blocks.0.attn.qkv.weight"] = torch.zeros(48, 32)
    with pytest.raises(
        UserInputError, match=r"shape mismatch 1 \(blocks\.0\.attn\.qkv\.weight file \[48, 32\] vs model \[96, 32\]\)"
    ):
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)


def test_wrong_architecture_lists_counts_and_stays_one_line():
    # The tiny file has 12 of ViT-L's 24 blocks (12 tensors each); the rest is too narrow.
    with pytest.raises(
        UserInputError,
        match=r"\(embed_dim=1024, depth=24, heads=16\): missing 144 \(blocks\.12\.attn\.proj\.bias, .*\+140 more\); "
        r"shape mismatch 158 ",
    ) as info:
        load_vjepa2_1(TINY_CKPT, VIT_LARGE)
    assert "\n" not in str(info.value)


def test_missing_checkpoint_entry(tmp_path):
    path = tmp_path / "noema.pt"
    torch.save({"encoder": _tiny_state()}, path)
    with pytest.raises(UserInputError, match=r"has no 'ema_encoder' entry \(found \['encoder'\]\)"):
        load_vjepa2_1(path, TINY)


def test_entry_must_be_a_state_dict(tmp_path):
    path = tmp_path / "list.pt"
    torch.save({"ema_encoder": [1, 2]}, path)
    with pytest.raises(UserInputError, match=r"entry 'ema_encoder' is a list, expected a state dict"):
        load_vjepa2_1(path, TINY)


def test_non_tensor_entry_is_refused(tmp_path):
    state = _tiny_state()
    state["module.backbone.note"] = "hello"
    with pytest.raises(UserInputError, match=r"entry 'module\.backbone\.note' is a str"):
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)


def test_duplicate_after_prefix_removal_is_refused(tmp_path):
    state = _tiny_state()
    state["img_mod_embed"] = state["module.backbone.img_mod_embed"]
    with pytest.raises(UserInputError, match=r"hold 'img_mod_embed' twice"):
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)


def test_integer_weights_are_refused(tmp_path):
    state = _tiny_state()
    state["module.backbone.img_mod_embed"] = torch.zeros(1, 1, 32, dtype=torch.int64)
    with pytest.raises(UserInputError, match=r"img_mod_embed has dtype torch.int64, expected floating point"):
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)


def test_nan_weights_are_refused(tmp_path):
    state = _tiny_state()
    state["module.backbone.blocks.3.norm1.weight"] = torch.full((32,), float("nan"))
    with pytest.raises(UserInputError, match=r"blocks\.3\.norm1\.weight holds NaN or inf"):
        load_vjepa2_1(_save_variant(tmp_path, state), TINY)


class _Marker:
    """Pickles to a call that would create a file if unpickling ran code."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def test_pickle_with_arbitrary_globals_is_refused_without_running(tmp_path):
    marker = tmp_path / "executed"
    path = tmp_path / "evil.pt"
    torch.save({"ema_encoder": {"x": torch.zeros(1)}, "hook": _Marker(marker)}, path)
    with pytest.raises(
        UserInputError,
        match=r"is not plain tensor data: it needs the Python global getattr, which safe loading refuses",
    ):
        load_vjepa2_1(path, TINY)
    assert not marker.exists()


def test_legacy_pickle_with_globals_is_refused(tmp_path):
    marker = tmp_path / "executed"
    path = tmp_path / "legacy.pt"
    path.write_bytes(pickle.dumps({"ema_encoder": _Marker(marker)}))
    with pytest.raises(UserInputError, match=r"(safe loading refuses|could not be read as a torch checkpoint)"):
        load_vjepa2_1(path, TINY)
    assert not marker.exists()


def test_truncated_checkpoint(tmp_path):
    path = tmp_path / "truncated.pt"
    path.write_bytes(TINY_CKPT.read_bytes()[: TINY_CKPT.stat().st_size // 2])
    with pytest.raises(UserInputError, match=r"could not be read as a torch checkpoint.*truncated"):
        load_vjepa2_1(path, TINY)


def test_missing_checkpoint_file(tmp_path):
    with pytest.raises(UserInputError, match=r"V-JEPA 2\.1 checkpoint not found: expected a file at"):
        load_vjepa2_1(tmp_path / "nope.pt", TINY)


# ---------------------------------------------------------------- input checks


@pytest.mark.parametrize(
    "x,pattern",
    [
        (torch.zeros(1, 3, 32, 48), r"expected shape \[B, 3, T, H, W\], got \[1, 3, 32, 48\]; add the frame axis"),
        (torch.zeros(1, 4, 1, 32, 48), r"expected shape \[B, 3, T, H, W\]"),
        (torch.zeros(1, 3, 1, 32, 48, dtype=torch.uint8), r"convert uint8 with x.float\(\) \* 2 / 255 - 1"),
        (torch.zeros(1, 3, 1, 40, 48), r"multiples of 16, got 40x48"),
        (torch.zeros(1, 3, 1, 16, 48), r"at least 2 patches per side \(32 px\), got 16x48"),
        (torch.zeros(1, 3, 3, 32, 48), r"T=1 or a multiple of 2 frames, got T=3"),
        (torch.full((1, 3, 1, 32, 48), 255.0), r"expected pixels in \[-1, 1\], got range \[255, 255\]"),
        (torch.full((1, 3, 1, 32, 48), float("nan")), r"pixels hold NaN or inf"),
        ("image.png", r"expected a tensor \[B, 3, T, H, W\], got str"),
    ],
)
def test_bad_views(tiny_fp32, x, pattern):
    with pytest.raises(UserInputError, match=pattern):
        tiny_fp32(x)


def test_views_must_share_the_batch(tiny_fp32):
    with pytest.raises(UserInputError, match=r"same batch size, got \[1, 2\]"):
        tiny_fp32([torch.zeros(1, 3, 1, 32, 32), torch.zeros(2, 3, 1, 32, 32)])


def test_no_views(tiny_fp32):
    with pytest.raises(UserInputError, match=r"at least one camera view"):
        tiny_fp32([])


# ---------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        ({"kind": "dino"}, r"kind must be one of \('vjepa2_1', 'pixels', 'module'\), got 'dino'"),
        ({"precision": "fp16"}, r"precision must be one of"),
        ({"module": "a.b:c"}, r"module is only read by kind='module'"),
        ({"pixel_projection": "orthogonal"}, r"pixel_projection is only read by kind='pixels'"),
        ({"out_dim": 512}, r"out_dim is fixed by the V-JEPA architecture"),
        ({"patch_size": 14}, r"patch_size=14 differs from vjepa.patch_size=16"),
        ({"checkpoint_key": ""}, r"checkpoint_key must name the payload key"),
        ({"kind": "pixels", "pixel_projection": "orthogonal"}, r"'orthogonal' needs out_dim"),
        ({"kind": "pixels", "out_dim": 1024}, r"cannot hold raw 16x16 patches \(768 values\)"),
        ({"kind": "pixels", "weights": "w.pt"}, r"weights is unused by kind='pixels'"),
        ({"kind": "pixels", "pixel_projection": "pca", "out_dim": 8}, r"pixel_projection must be one of"),
        ({"kind": "module", "out_dim": 8}, r"module must be 'package.module:factory', got None"),
        ({"kind": "module", "module": "pkg.mod:make"}, r"out_dim must declare the width"),
        ({"kind": "pixels", "seed": -1}, r"seed must be a non-negative int"),
        ({"kind": "pixels", "patch_size": 0}, r"patch_size must be a positive int"),
        ({"vjepa": {"embed_dim": 8}}, r"vjepa must be a VJEPA21Architecture, got dict"),
    ],
)
def test_config_errors(kwargs, pattern):
    with pytest.raises(UserInputError, match=pattern):
        WorldEncoderConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        ({"embed_dim": 30, "num_heads": 4}, r"embed_dim=30 is not divisible by num_heads=4"),
        ({"embed_dim": 6, "num_heads": 2}, r"head width 3 must be even"),
        ({"depth": 0}, r"depth must be a positive int"),
        ({"mlp_ratio": float("nan")}, r"mlp_ratio must be a positive number"),
        ({"rope_grid": 1}, r"rope_grid must be >= 2"),
        ({"layer_norm_eps": 0.0}, r"layer_norm_eps must be in \(0, 1\)"),
    ],
)
def test_architecture_errors(kwargs, pattern):
    with pytest.raises(UserInputError, match=pattern):
        VJEPA21Architecture(**kwargs)


def test_vjepa_without_weights_says_where_to_look():
    with pytest.raises(
        UserInputError, match=r"needs weights=PATH to vjepa2_1_vitl_dist_vitG_384\.pt.*find_world_encoder"
    ):
        build_world_encoder(WorldEncoderConfig())


# ---------------------------------------------------------------- pixel patches


def test_raw_pixel_patches_are_the_normalised_current_frame():
    encoder = build_world_encoder(WorldEncoderConfig(kind="pixels"))
    generator = torch.Generator().manual_seed(0)
    clip = torch.rand(2, 3, 2, 32, 48, generator=generator) * 2 - 1
    tokens = encoder(clip)
    assert tokens.shape == (2, 6, 768) and encoder.token_dim == 768
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    # Token for grid row 1, column 2 of sample 1 = that patch of the last frame.
    expected = ((clip[1, :, -1, 16:32, 32:48] * 0.5 + 0.5 - mean) / std).reshape(-1)
    assert torch.allclose(tokens[1, 1 * 3 + 2], expected, atol=1e-6, rtol=0)
    # Earlier frames of a clip do not matter.
    changed = clip.clone()
    changed[:, :, 0] = -1
    assert torch.equal(encoder(changed), tokens)


def test_orthogonal_pixel_projection_is_an_isometry_when_widening():
    encoder = build_world_encoder(
        WorldEncoderConfig(kind="pixels", pixel_projection="orthogonal", out_dim=1024, seed=5)
    )
    raw = build_world_encoder(WorldEncoderConfig(kind="pixels"))
    generator = torch.Generator().manual_seed(1)
    x = torch.rand(1, 3, 1, 32, 32, generator=generator) * 2 - 1
    projected, plain = encoder(x)[0], raw(x)[0]  # (4, 1024), (4, 768)
    assert projected.shape == (4, 1024)
    assert torch.allclose(
        torch.cdist(projected.double(), projected.double()), torch.cdist(plain.double(), plain.double()), atol=1e-3
    )
    assert torch.allclose(projected.norm(dim=1), plain.norm(dim=1), rtol=1e-5)


def test_orthogonal_projection_is_seeded():
    a = PixelPatchEncoder(16, "orthogonal", 64, seed=1).projection
    b = PixelPatchEncoder(16, "orthogonal", 64, seed=1).projection
    c = PixelPatchEncoder(16, "orthogonal", 64, seed=2).projection
    assert torch.equal(a, b) and not torch.equal(a, c)
    # Narrowing: orthonormal rows.
    assert a.shape == (64, 768)
    assert torch.allclose(a @ a.T, torch.eye(64), atol=1e-5)


# ---------------------------------------------------------------- user modules


USER_MODULE = """
import torch
from torch import nn


class TinyPatchNet(nn.Module):
    def __init__(self, width=8):
        super().__init__()
        self.proj = nn.Conv2d(3, width, kernel_size=16, stride=16)

    def forward(self, x):
        return self.proj(x[:, :, -1]).flatten(2).transpose(1, 2)


def make():
    return TinyPatchNet()


def make_wide():
    return TinyPatchNet(width=12)


def make_not_a_module():
    return "nope"
"""


@pytest.fixture()
def user_module(tmp_path, monkeypatch):
    (tmp_path / "copper_user_encoder.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_user_module_with_its_weights(user_module):
    import copper_user_encoder

    reference = copper_user_encoder.make()
    with torch.no_grad():
        for p in reference.parameters():
            p.copy_(torch.arange(p.numel(), dtype=torch.float32).reshape(p.shape) / p.numel())
    weights = user_module / "weights.safetensors"
    save_file(reference.state_dict(), str(weights))
    config = WorldEncoderConfig(kind="module", module="copper_user_encoder:make", out_dim=8, weights=str(weights))
    encoder = build_world_encoder(config)
    x = torch.rand(2, 3, 1, 32, 48) * 2 - 1
    normalized = ((x * 0.5 + 0.5) - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1, 1)) / torch.tensor(
        [0.229, 0.224, 0.225]
    ).view(1, 3, 1, 1, 1)
    assert torch.allclose(encoder(x), reference(normalized), atol=1e-6, rtol=0)
    assert not any(p.requires_grad for p in encoder.parameters())


def test_user_module_width_must_match_its_declaration(user_module):
    encoder = build_world_encoder(WorldEncoderConfig(kind="module", module="copper_user_encoder:make_wide", out_dim=8))
    with pytest.raises(
        UserInputError, match=r"returned \[1, 6, 12\] for input \[1, 3, 1, 32, 48\], expected \[1, 6, 8\]"
    ):
        encoder(torch.zeros(1, 3, 1, 32, 48))


def test_user_module_weights_must_fit(user_module):
    weights = user_module / "wrong.safetensors"
    save_file({"proj.weight": torch.zeros(4, 3, 16, 16), "proj.bias": torch.zeros(4)}, str(weights))
    config = WorldEncoderConfig(kind="module", module="copper_user_encoder:make", out_dim=8, weights=str(weights))
    with pytest.raises(UserInputError, match=r"do not fit module 'copper_user_encoder:make': shape mismatch 2"):
        build_world_encoder(config)


def test_user_module_weights_must_be_safetensors(user_module):
    config = WorldEncoderConfig(kind="module", module="copper_user_encoder:make", out_dim=8, weights="w.pt")
    with pytest.raises(UserInputError, match=r"must be an existing \.safetensors file"):
        build_world_encoder(config)


def test_user_module_weights_must_be_readable(user_module):
    weights = user_module / "junk.safetensors"
    weights.write_bytes(b"\x01" * 16)
    config = WorldEncoderConfig(kind="module", module="copper_user_encoder:make", out_dim=8, weights=str(weights))
    with pytest.raises(UserInputError, match=r"are not a readable safetensors file"):
        build_world_encoder(config)


def test_user_module_import_errors(user_module):
    with pytest.raises(UserInputError, match=r"'no_such_pkg_xyz:make' could not be imported"):
        build_world_encoder(WorldEncoderConfig(kind="module", module="no_such_pkg_xyz:make", out_dim=8))
    with pytest.raises(UserInputError, match=r"could not be imported"):
        build_world_encoder(WorldEncoderConfig(kind="module", module="copper_user_encoder:absent", out_dim=8))
    with pytest.raises(UserInputError, match=r"returned a str, expected a torch\.nn\.Module"):
        build_world_encoder(
            WorldEncoderConfig(kind="module", module="copper_user_encoder:make_not_a_module", out_dim=8)
        )


def test_architecture_head_split_constants():
    assert TINY.head_dim == 16 and TINY.rope_axis_dim == 4
    assert math.isclose(VIT_LARGE.mlp_ratio * VIT_LARGE.embed_dim, 4096)
