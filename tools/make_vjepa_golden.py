"""Regenerate tests/fixtures/vjepa_golden/ with the public V-JEPA 2.1 code.

The golden pins copper_probe's own V-JEPA 2.1 encoder to the reference implementation
(github.com/facebookresearch/vjepa2, ``app/vjepa_2_1/models/vision_transformer.py``).
That code never enters this repository: this script imports it from a checkout
given on the command line and runs it on seeded random weights of a tiny config of the
same architecture. It does not import copper_probe, so the two paths stay
independent.

Setup used for the committed fixture (outside the repository):

    # facebookresearch/vjepa2 at 204698b45b3712590f06245fbfba32d3be539812
    # ("Fix figure (#143)", after "V-JEPA 2.1 (#130)")
    git -C <mirror> archive 204698b45b3712590f06245fbfba32d3be539812 | tar -x -C $SCRATCH/vjepa2
    python -m venv --system-site-packages $SCRATCH/venv-vjepa
    $SCRATCH/venv-vjepa/bin/pip install --no-deps einops==0.8.2
    # modules.py imports timm's drop_path, which only runs for drop_path_rate > 0;
    # timm itself needs torchvision, so a one-function stand-in is put on the path:
    #   $SCRATCH/shims/timm/models/layers.py: def drop_path(...): raise NotImplementedError
    PYTHONPATH=$SCRATCH/vjepa2:$SCRATCH/shims \\
        $SCRATCH/venv-vjepa/bin/python tools/make_vjepa_golden.py \\
        --vjepa2 $SCRATCH/vjepa2 --out tests/fixtures/vjepa_golden

What it writes:

* ``vjepa2_1_tiny.pt``: ``{"ema_encoder": state_dict}`` with every key prefixed
  ``module.backbone.`` as in the released ``vjepa2_1_vitl_dist_vitG_384.pt``. The
  tensors are stored as bfloat16 to keep the fixture small; the weights were drawn,
  rounded to bfloat16 and loaded back into the float32 reference model, so the
  reference ran on exactly the stored values.
* ``golden.safetensors``: uint8 pixels (``*_pixels_u8`` [B, 3, T, H, W]) that both
  sides turn into [-1, 1] inputs as ``u8 * (2/255) - 1`` in float32, and the
  reference outputs [B, N, D]: ``*_fp32`` (float32 weights and compute) and
  ``*_bf16_autocast`` (float32 weights under ``torch.autocast("cpu", bfloat16)``,
  the precision of the released LIBERO evaluation) and ``*_bf16`` (the model cast
  to bfloat16, under the same autocast, as the released RoboTwin deployment runs
  it; plain bfloat16 without autocast fails inside the reference's RoPE). Cases: ``image`` (T = 1, through
  the tubelet-1 ``patch_embed_img``; 2 x 3 patches, batch 2) and ``video`` (T = 2,
  through the tubelet-2 ``patch_embed``; 3 x 2 patches, batch 1). The metadata entry
  ``provenance`` (JSON) holds the config, seed, commit and versions.

Preprocessing follows the released Copper-Policy evaluation: x * 0.5 + 0.5, then
ImageNet mean/std, then the encoder; frames are stacked on dim 2.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import sys
from functools import partial
from pathlib import Path

import torch
from safetensors.torch import save_file

VJEPA2_COMMIT = "204698b45b3712590f06245fbfba32d3be539812"
SEED = 20260314
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Same code paths as the hub's vjepa2_1_vit_large_384 (use_rope, interpolate_rope,
# img_temporal_dim_size=1, modality embeddings, 4 norms_block); only the widths shrink.
# depth must be one the public class knows (12, 24, 40, 48); head_dim 16 gives
# 4 RoPE channels per axis (two frequencies) plus 4 unrotated channels, like
# ViT-L's head_dim 64 (20 per axis plus 4).
TINY = {
    "img_size": 384,
    "patch_size": 16,
    "num_frames": 64,
    "tubelet_size": 2,
    "embed_dim": 32,
    "depth": 12,
    "num_heads": 2,
    "mlp_ratio": 1.0,
    "layer_norm_eps": 1e-6,
}


def build_reference(vjepa2_root: Path) -> torch.nn.Module:
    sys.path.insert(0, str(vjepa2_root))
    from app.vjepa_2_1.models.vision_transformer import VisionTransformer

    model = VisionTransformer(
        img_size=(TINY["img_size"], TINY["img_size"]),
        patch_size=TINY["patch_size"],
        num_frames=TINY["num_frames"],
        tubelet_size=TINY["tubelet_size"],
        embed_dim=TINY["embed_dim"],
        depth=TINY["depth"],
        num_heads=TINY["num_heads"],
        mlp_ratio=TINY["mlp_ratio"],
        qkv_bias=True,
        norm_layer=partial(torch.nn.LayerNorm, eps=TINY["layer_norm_eps"]),
        use_sdpa=True,
        use_SiLU=False,
        wide_SiLU=True,
        uniform_power=False,
        use_rope=True,
        img_temporal_dim_size=1,
        interpolate_rope=True,
        n_output_distillation=1,
    )
    return model.eval()


def randomize(model: torch.nn.Module, generator: torch.Generator) -> None:
    """Draw every parameter so that attention is far from uniform and RoPE matters."""
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name.endswith("mod_embed"):
                value = 0.5 * torch.randn(param.shape, generator=generator)
            elif "norm" in name and name.endswith("weight"):
                value = 1.0 + 0.2 * torch.randn(param.shape, generator=generator)
            elif name.endswith("bias"):
                value = 0.1 * torch.randn(param.shape, generator=generator)
            elif "attn.qkv" in name:
                value = 0.3 * torch.randn(param.shape, generator=generator)
            else:
                fan_in = param[0].numel()
                value = torch.randn(param.shape, generator=generator) / fan_in**0.5
            param.copy_(value.to(torch.bfloat16).float())


def to_unit_range(pixels_u8: torch.Tensor) -> torch.Tensor:
    return pixels_u8.float() * (2.0 / 255.0) - 1.0


def preprocess(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 3, 1, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 3, 1, 1, 1)
    return ((x * 0.5 + 0.5) - mean) / std


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vjepa2", type=Path, required=True, help="checkout of facebookresearch/vjepa2")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    args = parser.parse_args()

    torch.manual_seed(SEED)
    model = build_reference(args.vjepa2)
    generator = torch.Generator().manual_seed(SEED)
    randomize(model, generator)
    model_bf16 = copy.deepcopy(model).to(torch.bfloat16)

    cases = {"image": (2, 1, 32, 48), "video": (1, 2, 48, 32)}
    tensors: dict[str, torch.Tensor] = {}
    for name, (batch, frames, height, width) in cases.items():
        pixels = torch.randint(0, 256, (batch, 3, frames, height, width), generator=generator, dtype=torch.uint8)
        x = preprocess(to_unit_range(pixels))
        with torch.no_grad():
            out_fp32 = model(x)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out_autocast = model(x)
                out_bf16 = model_bf16(x)
        tensors[f"{name}_pixels_u8"] = pixels
        tensors[f"{name}_fp32"] = out_fp32.contiguous()
        tensors[f"{name}_bf16_autocast"] = out_autocast.contiguous()
        tensors[f"{name}_bf16"] = out_bf16.contiguous()
        print(name, tuple(x.shape), "->", tuple(out_fp32.shape), out_autocast.dtype, out_bf16.dtype)

    args.out.mkdir(parents=True, exist_ok=True)
    state = {f"module.backbone.{k}": v.to(torch.bfloat16).clone() for k, v in model.state_dict().items()}
    torch.save({"ema_encoder": state}, args.out / "vjepa2_1_tiny.pt")
    provenance = {
        "source": "github.com/facebookresearch/vjepa2 app/vjepa_2_1/models/vision_transformer.py",
        "commit": VJEPA2_COMMIT,
        "config": TINY,
        "seed": SEED,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "input": "u8 * (2/255) - 1 in float32; then x*0.5+0.5 and ImageNet mean/std",
    }
    # One metadata entry: safetensors writes several in hash order, which changes the bytes.
    metadata = {"provenance": json.dumps(provenance, sort_keys=True)}
    save_file(tensors, str(args.out / "golden.safetensors"), metadata=metadata)
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
