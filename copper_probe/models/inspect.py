"""``copper-probe inspect``: what a checkpoint (or a preset on the meta device) holds.

Parameter counts per part, the token budget, the views and their patch grids, the
strict key check against the preset, and which external encoders extraction will
need and where they were found.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch

from copper_probe.errors import UserInputError
from copper_probe.models import pretrained
from copper_probe.models.checkpoint import (
    key_diff,
    read_checkpoint,
    resolve_config,
    tensor_shapes,
)
from copper_probe.models.config import PolicyConfig, get_preset
from copper_probe.models.policy import (
    TASK_PARTS,
    CopperPolicy,
    build_on_meta,
    part_of,
    variant_parts,
)


def iter_parts(tensors: Mapping[str, torch.Tensor]) -> Iterator[tuple[str, int]]:
    """(top-level part, element count) for the keys of a state dict, in first-seen order."""
    counts: dict[str, int] = {}
    for k, v in tensors.items():
        counts[part_of(k)] = counts.get(part_of(k), 0) + v.numel()
    yield from counts.items()


# ---- inspect, init, verify ------------------------------------------------------------
def _buffer_keys(model: CopperPolicy) -> set[str]:
    return {name for name, _ in model.named_buffers()}


def _external_encoders(cfg: PolicyConfig, path: str | Path | None, world: str | Path | None = None,
                       text: str | Path | None = None, tokenizer: str | Path | None = None,
                       embeddings: str | Path | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The separately shipped encoders extraction needs: where the release keeps them, and if found.

    Explicit choices (``world`` ... ``embeddings``, as ``pretrained.resolve_encoders``
    takes them) win over the search; an explicit path that does not exist is an error.
    """

    if world is None and cfg.use_world and cfg.world_encoder != "module":
        # The world encoder extraction would use (pretrained.plan_world_encoder): pixels for a model of another width.
        if pretrained.plan_world_encoder(cfg.world_encoder, cfg.world_dim).kind == "pixels":
            world = pretrained.WORLD_PIXELS
    need_world = cfg.use_world and (cfg.world_encoder != "module" or world is not None)
    found = pretrained.resolve_encoders(path, world, text, tokenizer, embeddings=embeddings,
                                        need_world=need_world, need_text=cfg.use_world, strict=False)  # fmt: skip
    out = []
    for entry in (found["world"], found["text"]):
        if entry is None:
            continue
        located = entry["path"] if entry["path"] is not None else (entry["kind"] if entry["error"] is None else None)
        out.append({"what": entry["what"], "kind": entry["kind"], "release_path": entry["release_path"],
                    "found": str(located) if located is not None else None, "source": entry["source"]})  # fmt: skip
    return out


def inspect_checkpoint(path: str | Path | None = None, preset: str | None = None,
                       variant: str | None = None, *, world_encoder: str | Path | None = None,
                       text_encoder: str | Path | None = None, text_tokenizer: str | Path | None = None,
                       text_embeddings: str | Path | None = None) -> dict[str, Any]:  # fmt: skip
    """What a checkpoint (or a preset, built on the meta device) holds; JSON-ready.

    Nothing is materialised: shapes come from the mmap'ed / safetensors headers.
    ``extraction.external`` lists the separately shipped encoders extraction needs,
    found from the explicit choices (``world_encoder``: a V-JEPA file or "pixels";
    ``text_encoder``, ``text_tokenizer``; ``text_embeddings``: a precomputed file)
    or beside the checkpoint in the release's ``pretrained_weights/`` tree.
    """
    if path is None and preset is None:
        raise UserInputError("inspect needs a checkpoint path or --preset NAME")
    if path is not None:
        raw = read_checkpoint(path)
        cfg = resolve_config(raw, preset, variant)
        tensors: Mapping[str, torch.Tensor] = raw.tensors
        source, fmt, step, norm = str(path), raw.format, raw.step, raw.normalization
    else:
        cfg = get_preset(str(preset))
        if variant is not None:
            cfg = cfg.with_variant(variant)
        tensors = build_on_meta(cfg).state_dict()
        source, fmt, step, norm = None, "preset", None, None
    model = build_on_meta(cfg)
    buffers = _buffer_keys(model)
    diff = key_diff(tensor_shapes(model.state_dict()), tensor_shapes(tensors))
    per_part: dict[str, int] = {}
    for key, t in tensors.items():
        if key not in buffers:
            per_part[part_of(key)] = per_part.get(part_of(key), 0) + t.numel()
    dtypes: dict[str, int] = {}
    for t in tensors.values():
        dtypes[str(t.dtype).replace("torch.", "")] = dtypes.get(str(t.dtype).replace("torch.", ""), 0) + 1
    extract_parts = [p for p in TASK_PARTS["extract"] if p in variant_parts(cfg)]
    missing_parts = sorted({part_of(k) for k in diff.missing} & set(extract_parts))
    if path is not None and text_embeddings is None:  # a trained folder's own embeddings, as extraction uses them
        text_embeddings = pretrained.beside_text_embeddings(path, None, None if text_encoder is None else str(text_encoder))
    external = _external_encoders(cfg, path, world_encoder, text_encoder, text_tokenizer, text_embeddings)
    return {
        "source": source,
        "format": fmt,
        "preset": cfg.preset,
        "variant": cfg.variant,
        "untrained": cfg.untrained,
        "step": step if isinstance(step, (int, float, str, type(None))) else str(step),
        "dtype": max(dtypes, key=lambda k: dtypes[k]) if dtypes else None,
        "dtypes": dict(sorted(dtypes.items())),
        "parameters": {"total": sum(per_part.values()), "per_part": per_part},
        "buffers": sum(t.numel() for k, t in tensors.items() if k in buffers),
        "tensors": len(tensors),
        "K": cfg.num_queries,
        "v_tokens": cfg.num_current_tokens,
        "N_f": cfg.num_future_steps,
        "action_horizon": cfg.action_horizon,
        "token_budget": cfg.token_budget,
        "canvas": list(cfg.canvas),
        "views": [
            {"key": v.key, "height": v.height, "width": v.width, "grid": list(g), "origin": list(o)}
            for v, g, o in zip(cfg.views, cfg.grids, cfg.view_origins, strict=True)
        ],
        "normalization": {k: v.get("mode") for k, v in norm.items()} if norm else None,
        "key_check": "ok" if diff.ok else diff.summary(),
        "extraction": {"missing_parts": missing_parts, "external": external},
    }
