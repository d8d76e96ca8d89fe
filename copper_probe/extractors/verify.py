"""``copper-probe verify``: the bundled model against the released code on the same weights.

The release's compactor and grid sampler are imported from a reference checkout and
run beside the toolkit's on the same inputs (random tensors, or frames of a dataset
processed as extraction processes them); the result lists the largest absolute
differences of z, the read block's attention, v and the sampler's coordinates.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from copper_probe.data.lerobot import open_dataset
from copper_probe.errors import UserInputError
from copper_probe.extractors.copper import map_views
from copper_probe.models import pretrained
from copper_probe.models.checkpoint import LoadedPolicy, load_policy
from copper_probe.models.compactor import pure_low_precision
from copper_probe.models.config import PolicyConfig
from copper_probe.models.policy import CopperPolicy
from copper_probe.models.processor import (
    preprocess_views,
    vjepa_clip,
    vjepa_clip_frame_ids,
)
from copper_probe.models.text_encoder import (
    PrecomputedTextEmbeddings,
    TextEncoderConfig,
    UMT5TextEncoder,
)
from copper_probe.models.world_encoder import (
    VIT_LARGE,
    WorldEncoderConfig,
    build_world_encoder,
    pixel_world_encoder,
)


def _reference_modules(reference: Path) -> tuple[Any, Any]:
    """Import the released compactor and grid-sampler classes from a checkout at ``reference``."""
    import importlib
    import sys

    needed = ("wan_va/modules/compact_control_latent.py", "wan_va/modules/compact_semantic_mot_model.py")
    if not reference.is_dir() or not all((reference / n).is_file() for n in needed):
        raise UserInputError(
            f"{reference} is not the released Copper-Policy code: expected {' and '.join(needed)} under it; "
            "pass the root of a Copper-Policy checkout to --reference"
        )
    sys.path.insert(0, str(reference))
    try:
        ccl = importlib.import_module("wan_va.modules.compact_control_latent")
        csm = importlib.import_module("wan_va.modules.compact_semantic_mot_model")
    except Exception as exc:  # noqa: BLE001 - the user's code may fail to import for reasons of its own
        raise UserInputError(f"importing the released code from {reference} failed: {exc!r}") from None
    finally:
        sys.path.remove(str(reference))
    # A wan_va imported earlier in this process from elsewhere would be compared instead.
    for module in (ccl, csm):
        origin = Path(getattr(module, "__file__", "") or "").resolve()
        if not origin.is_relative_to(reference.resolve()):
            raise UserInputError(
                f"{module.__name__} is already imported from {origin}, not from {reference}; "
                "run verify in a fresh Python process"
            )
    return ccl.CompactControlLatent, csm.AbstractConditionedGridSampler


@dataclass
class VerifyInputs:
    """The inputs both implementations get, and how they were made."""

    world: torch.Tensor | None  # S [B, N, world_dim] as the compactor reads it (normalised when the checkpoint says so)
    text: torch.Tensor | None  # [B, L, text_dim], zero past the mask
    text_mask: torch.Tensor | None  # [B, L] bool, True on real tokens
    patches: torch.Tensor | None  # DINO patch tokens [B, N, dino width] the sampler reads
    record: dict[str, Any]  # JSON-ready account of where the inputs came from


def _random_inputs(cfg: PolicyConfig, seed: int, batch: int) -> VerifyInputs:
    """Seeded world tokens, text (every other sample half padding, so the mask counts) and DINO patches."""
    gen = torch.Generator().manual_seed(seed)
    world = text = mask = patches = None
    if cfg.use_world:
        world = torch.randn(batch, cfg.num_patches, cfg.world_dim, generator=gen)
        text = torch.randn(batch, cfg.text_max_tokens, cfg.text_dim, generator=gen)
        lengths = torch.tensor([cfg.text_max_tokens if i % 2 == 0 else 1 + cfg.text_max_tokens // 2
                                for i in range(batch)])  # fmt: skip
        mask = torch.arange(cfg.text_max_tokens)[None] < lengths[:, None]  # (B, L)
        text = text * mask[..., None]
    if cfg.use_vision:
        patches = torch.randn(batch, cfg.num_patches, cfg.dino.hidden_size, generator=gen)
    return VerifyInputs(world, text, mask, patches, {"inputs": "seeded-random", "seed": seed, "batch": batch})


def _frame_ids(length: int, frames: int, episode: int) -> list[int]:
    """``frames`` frame ids spread evenly over an episode of ``length``, first and last included."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise UserInputError(f"--frames must be a whole number >= 1, got {frames!r}")
    if frames > length:
        raise UserInputError(
            f"episode {episode} has {length} frames, fewer than --frames {frames}; lower --frames or pick a "
            "longer --episode"
        )
    if frames == 1:
        return [0]
    # A step of (length-1)/(frames-1) >= 1 keeps the rounded ids distinct.
    return [round(i * (length - 1) / (frames - 1)) for i in range(frames)]


def _verify_world_encoder(cfg: PolicyConfig, entry: Mapping[str, Any], seed: int,
                          dtype: torch.dtype) -> tuple[Any, dict[str, Any]]:  # fmt: skip
    """The frozen world encoder a resolved ``world`` entry names, and its record."""

    if entry["kind"] == "pixels":
        wcfg, record = pixel_world_encoder(cfg, seed)
        return build_world_encoder(wcfg), record
    if cfg.world_dim != VIT_LARGE.embed_dim:
        raise UserInputError(
            f"the checkpoint reads {cfg.world_dim}-wide world tokens but V-JEPA 2.1 ViT-L gives "
            f"{VIT_LARGE.embed_dim}; pass --world-encoder pixels for a model made with other widths"
        )
    precision = "float32" if dtype == torch.float32 else "bfloat16"
    wcfg = WorldEncoderConfig(kind="vjepa2_1", weights=str(entry["path"]), vjepa=VIT_LARGE, precision=precision)
    record = {"kind": "vjepa2_1", "path": str(entry["path"]), "precision": precision}
    return build_world_encoder(wcfg), record


def _verify_text(cfg: PolicyConfig, entry: Mapping[str, Any], tasks: Sequence[str]
                 ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:  # fmt: skip
    """Text embeddings [B, L, D] and mask [B, L] of ``tasks`` from the resolved ``text`` entry."""

    # LIBERO's evaluation truncates long prompts; RoboTwin's refuses them.
    overflow = "truncate" if cfg.preset.endswith("libero") else "error"
    tcfg = TextEncoderConfig(max_length=cfg.text_max_tokens, overflow=overflow, embed_dim=cfg.text_dim)
    if entry["kind"] == "precomputed":
        source: Any = PrecomputedTextEmbeddings(entry["path"], tcfg)
        record = {"source": "precomputed", "path": str(entry["path"]), "encoder": source.encoder}
    else:
        source = UMT5TextEncoder.load(entry["files"], tcfg)
        record = {"source": "umt5", "path": str(entry["path"]), "dtype": tcfg.dtype}
    got = source.encode(list(tasks))
    record.update(max_length=tcfg.max_length, overflow=overflow)
    return got.embeddings, got.mask, record


def _dataset_inputs(loaded: LoadedPolicy, dataset: str | Path, frames: int, episode: int | None,
                    cameras: Sequence[str] | None, resize: str, encoders: Mapping[str, Any], seed: int,
                    dtype: torch.dtype) -> VerifyInputs:  # fmt: skip
    """The inputs of ``frames`` frames of one dataset episode, preprocessed as REFERENCE.md section 4 says.

    Views are resized to the checkpoint's per-view sizes and scaled to [-1, 1]; the
    world encoder reads [previous, current] clips where the checkpoint was trained on
    them (LIBERO) and single frames otherwise; the DINO patches come from the
    checkpoint's own current-frame encoder (the transformers class the released code
    uses too), so the comparison covers the compactor and the sampler.
    """

    cfg, policy = loaded.config, loaded.policy
    ds = open_dataset(dataset)
    if episode is None:
        # An empty dataset gets the reader's "episode 0 does not exist" error.
        episode = ds.episodes[0].episode_index if ds.episodes else 0
    info = ds.episode(episode)
    ids = _frame_ids(info.length, frames, info.episode_index)
    keys = map_views(cfg, ds, cameras)
    sizes = [(v.height, v.width) for v in cfg.views]
    views = preprocess_views(ds.frames(info.episode_index, ids, keys), keys, sizes, resize)  # [n, 3, h, w] each
    source = {"root": str(ds.root), "episode": info.episode_index, "frames": ids, "cameras": keys,
              "task": info.task, "resize": resize}  # fmt: skip
    record: dict[str, Any] = {"inputs": "dataset", "batch": len(ids), "dataset": source}
    world = text = mask = patches = None
    if cfg.use_world:
        text, mask, record["text"] = _verify_text(cfg, encoders["text"], [info.task] * len(ids))
        encoder, record["world_encoder"] = _verify_world_encoder(cfg, encoders["world"], seed, dtype)
        if cfg.world_frames == 2:
            previous_ids = [p for p, _ in vjepa_clip_frame_ids(ids)]
            source["previous_frames"] = previous_ids
            previous = preprocess_views(ds.frames(info.episode_index, previous_ids, keys), keys, sizes, resize)
            clips = [vjepa_clip(p, c) for p, c in zip(previous, views, strict=True)]  # (n, 3, 2, h, w)
        else:
            clips = [v.unsqueeze(2) for v in views]  # (n, 3, 1, h, w)
        # The encoder is built for the checkpoint's widths and grid, so S fits the compactor.
        world = policy.normalize_world(encoder(clips).to(dtype))  # (n, N, world_dim)
        del encoder
    if cfg.use_vision:
        with torch.no_grad():
            patches = policy.current_spatial_dino_encoder([v.to(dtype) for v in views])  # (n, N, C_dino)
        record["dino"] = "the checkpoint's current-frame encoder (transformers Dinov2WithRegisters), shared"
    return VerifyInputs(world, text, mask, patches, record)


def _max_abs_diff(a: torch.Tensor, b: torch.Tensor, what: str) -> float:
    if tuple(a.shape) != tuple(b.shape):
        raise UserInputError(
            f"the released code returns {what} of shape {list(b.shape)}, this toolkit {list(a.shape)}; "
            "the checkout does not match the checkpoint's architecture"
        )
    return float((a.float() - b.float()).abs().max())


def _compare(compactor_cls: Any, sampler_cls: Any, cfg: PolicyConfig, ours: CopperPolicy, inputs: VerifyInputs,
             dtype: torch.dtype) -> dict[str, float]:  # fmt: skip
    """Largest |ours - released| of z, the final read attention, v and the sampler coordinates."""
    layout = {"horizontal": "horizontal", "tshape": "robotwin_tshape"}[cfg.view_layout]
    out: dict[str, float] = {}
    if cfg.use_world:
        ref_c = compactor_cls(
            input_dim=cfg.world_dim, output_dim=cfg.compact_dim, num_tokens=cfg.num_queries, depth=cfg.compact_depth,
            num_heads=cfg.compact_heads, head_dim=cfg.compact_head_dim, mlp_ratio=float(cfg.compact_mlp_ratio),
            eps=cfg.eps, norm_output=True, conditioning_mode="patch_motivation_key", conditioning_dim=cfg.text_dim,
            view_rope_layout=layout, num_views=cfg.num_views, grid_h=cfg.grids[0][0], grid_w=cfg.grids[0][1],
            per_view_grid_sizes=cfg.grids, token_layout="spatial_global", token_scope="hybrid",
            spatial_mode="axis_spatial", spatial_band_rows=cfg.band_rows, spatial_band_cols=cfg.band_cols,
        )  # fmt: skip
        ref_c.load_state_dict(ours.compactor.state_dict(), strict=True)
        ref_c.to(dtype).eval()
        # CompactControlLatent.forward has no attention flag: the last read block is asked directly.
        captured: list[torch.Tensor] = []
        last = ref_c.conditioning_read_blocks[-1]
        original = last.forward

        def capture(*args: Any, **kwargs: Any) -> Any:
            kwargs["return_attn"] = True
            result, attn = original(*args, **kwargs)
            captured.append(attn)
            return result

        last.forward = capture
        s, text = inputs.world.to(dtype), inputs.text.to(dtype)
        # Code against code: both sides run every op in the chosen dtype (extraction's bf16 mirrors the
        # release's autocast instead, which a CPU run of the released code cannot reproduce).
        with torch.no_grad(), pure_low_precision():
            z_ref = ref_c(s, conditioning_context=text, conditioning_mask=inputs.text_mask)
            z, attn = ours.compactor(s, text, inputs.text_mask, return_attn=True)
        out["z_max_abs_diff"] = _max_abs_diff(z, z_ref, "z_t")
        out["attn_max_abs_diff"] = _max_abs_diff(attn, captured[-1], "the read attention")
    if cfg.use_vision:
        ref_s = sampler_cls(
            source_dim=cfg.dino.hidden_size, hidden_dim=cfg.hidden_dim, num_views=cfg.num_views,
            num_tokens=cfg.sampler_tokens, per_view_grid_sizes=cfg.grids, view_rope_layout=layout,
            global_canvas=cfg.sampler_global_canvas, share_coord_head=not cfg.sampler_global_canvas,
            coord_embed=True,
        )  # fmt: skip
        ref_s.load_state_dict(ours.abstract_grid_sampler.state_dict(), strict=True)
        ref_s.to(dtype).eval()
        patches = inputs.patches.to(dtype)
        with torch.no_grad():
            v_ref, coords_ref = ref_s(patches)
            sampled = ours.abstract_grid_sampler(patches)
        out["v_max_abs_diff"] = _max_abs_diff(sampled.tokens, v_ref, "v_t")
        out["coords_max_abs_diff"] = _max_abs_diff(sampled.coords, coords_ref, "the sampler coordinates")
    return out


VERIFY_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def verify_against_reference(path: str | Path, reference: str | Path, preset: str | None = None,
                             seed: int = 0, batch: int = 2, *, dataset: str | Path | None = None,
                             frames: int | None = None, episode: int | None = None,
                             cameras: Sequence[str] | None = None, resize: str | None = None,
                             world_encoder: str | Path | None = None,
                             text_encoder: str | Path | None = None, text_tokenizer: str | Path | None = None,
                             text_embeddings: str | Path | None = None,
                             dtype: torch.dtype = torch.float32) -> dict[str, Any]:  # fmt: skip
    """Run this toolkit's and the released compactor and sampler on the same weights and inputs.

    Without ``dataset`` the inputs are seeded random world tokens, text embeddings
    (with padding) and DINO patches. With ``dataset`` they are ``frames`` frames of one
    episode (default: the first listed), spread evenly over it (default 4 frames,
    resized ``resize="direct"``): the world tokens come
    from the world encoder (``world_encoder``: a V-JEPA 2.1 file, ``"pixels"``, or
    None to find the release's copy), the text embeddings of the episode's task from
    umT5 (``text_encoder``/``text_tokenizer``, or found) or a precomputed file
    (``text_embeddings``), the DINO patches from the checkpoint's current-frame
    encoder. Both sides run in ``dtype`` (float32 or bfloat16).

    Returns:
        JSON-ready dict: ``inputs`` ("seeded-random" or "dataset") and their record,
        ``dtype``, and the largest absolute differences ``z_max_abs_diff`` (z_t
        [B, K, d]), ``attn_max_abs_diff`` (final read attention [B, H, K, N]),
        ``v_max_abs_diff`` (v_t [B, |v_t|, d_v]) and ``coords_max_abs_diff``, for
        the parts the checkpoint's variant has.

    Raises:
        UserInputError: ``reference`` is not the released code, encoder options come
            without ``dataset``, or an input (dataset, camera, encoder) is missing.
    """

    if dtype not in VERIFY_DTYPES.values():
        raise UserInputError(f"verify runs in float32 or bfloat16, got {dtype}; pick one of {sorted(VERIFY_DTYPES)}")
    if dataset is None:
        given = [flag for flag, value in (("--world-encoder", world_encoder), ("--text-encoder", text_encoder),
                                          ("--text-tokenizer", text_tokenizer), ("--text-embeddings", text_embeddings),
                                          ("--frames", frames), ("--episode", episode), ("--cameras", cameras),
                                          ("--resize", resize)) if value is not None]  # fmt: skip
        if given:
            raise UserInputError(
                f"{', '.join(given)} only shape dataset inputs, but no --dataset was given; add --dataset DS "
                "or drop them"
            )
    compactor_cls, sampler_cls = _reference_modules(Path(reference))
    loaded = load_policy(path, task="extract", preset=preset, dtype=dtype)
    cfg, ours = loaded.config, loaded.policy
    if dataset is None:
        inputs = _random_inputs(cfg, seed, batch)
    else:
        world = None
        if cfg.use_world:  # the world encoder extraction would use
            plan = pretrained.plan_world_encoder(cfg.world_encoder, cfg.world_dim,
                                                 None if world_encoder is None else str(world_encoder))  # fmt: skip
            world = pretrained.WORLD_PIXELS if plan.kind == "pixels" else plan.path
        encoders = pretrained.resolve_encoders(
            path, world, text_encoder, text_tokenizer,
            embeddings=text_embeddings, need_world=cfg.use_world, need_text=cfg.use_world,
        )  # fmt: skip
        inputs = _dataset_inputs(loaded, dataset, 4 if frames is None else frames, episode, cameras,
                                 resize or "direct", encoders, seed, dtype)  # fmt: skip
    result: dict[str, Any] = {"checkpoint": str(path), "reference": str(reference),
                              "dtype": str(dtype).replace("torch.", ""), **inputs.record}  # fmt: skip
    result.update(_compare(compactor_cls, sampler_cls, cfg, ours, inputs, dtype))
    return result
