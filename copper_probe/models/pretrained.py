"""Find the separately shipped encoders: V-JEPA 2.1 (world) and umT5 (text).

The released checkpoints hold neither encoder. The release's downloader
(``tools/download_weights.py`` of Copper-Policy) puts them in a ``pretrained_weights/``
folder, usually the one that also holds ``copper_policy/{libero,robotwin}/policy.pt``::

    pretrained_weights/
      copper_policy/libero/policy.pt
      world_encoder/vjepa2_1_vit_large_384/vjepa2_1_vitl_dist_vitG_384.pt
      text_encoder/wan22_ti2v_5b/tokenizer/...        (umT5 tokenizer)
      text_encoder/wan22_ti2v_5b/text_encoder/...     (config.json + model*.safetensors)

Flatter trees are accepted too: ``world_encoder/vjepa2_1_vitl_dist_vitG_384.pt``, and a
``text_encoder/`` that is itself the Wan folder (``text_encoder/{tokenizer,text_encoder}``)
or the model folder with its ``tokenizer/`` inside. Explicit paths always win over the
search. ``resolve_encoders`` turns the commands' encoder flags (``--world-encoder``,
``--text-encoder``, ``--text-tokenizer``, ``--text-embeddings``) into files, the same
way for every command that takes them. The fine-tuned DINOv2 is not looked for
here: its weights are in the checkpoint.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from copper_probe.errors import UserInputError
from copper_probe.models.world_encoder import VIT_LARGE

logger = logging.getLogger(__name__)

PRETRAINED_DIRNAME = "pretrained_weights"
WORLD_ENCODER_FILE = "vjepa2_1_vitl_dist_vitG_384.pt"
WORLD_ENCODER_PRESET = "vjepa2_1_vit_large_384"
TEXT_ENCODER_PRESET = "wan22_ti2v_5b"
RELEASE_WORLD_PATH = f"{PRETRAINED_DIRNAME}/world_encoder/{WORLD_ENCODER_PRESET}/{WORLD_ENCODER_FILE}"
TEXT_EMBEDDINGS_FILE = "text_embeddings.safetensors"
RELEASE_TEXT_PATH = f"{PRETRAINED_DIRNAME}/text_encoder/{TEXT_ENCODER_PRESET}/{{tokenizer,text_encoder}}/"


@dataclass(frozen=True)
class TextEncoderFiles:
    """Where a umT5 text encoder lives on disk."""

    model_dir: Path  # config.json + model.safetensors (or an index with its shards)
    tokenizer_dir: Path  # tokenizer_config.json + tokenizer.json or spiece.model

    def weight_files(self) -> list[Path]:
        """The safetensors files that hold the weights, in a stable order."""
        return _weight_files(self.model_dir)


@dataclass(frozen=True)
class PretrainedEncoders:
    """The encoder files one run uses; None where a task does not need that encoder."""

    root: Path | None  # the pretrained_weights folder that was searched, if any
    world_encoder: Path | None  # the V-JEPA 2.1 .pt file
    text_encoder: TextEncoderFiles | None  # the umT5 folders


def _ancestors(start: Path) -> Iterator[Path]:
    here = start if start.is_dir() else start.parent
    yield here
    yield from here.parents


def find_pretrained_root(start: str | os.PathLike[str]) -> Path | None:
    """The ``pretrained_weights/`` folder for a checkpoint or folder, or None.

    Walks up from ``start``: a folder named ``pretrained_weights``, a folder holding
    one, or a folder holding ``world_encoder/`` or ``text_encoder/`` beside
    ``copper_policy/`` counts, nearest first.
    """
    for folder in _ancestors(Path(start).absolute()):
        if folder.name == PRETRAINED_DIRNAME:
            return folder
        if (folder / PRETRAINED_DIRNAME).is_dir():
            return folder / PRETRAINED_DIRNAME
        if (folder / "copper_policy").is_dir() and (
            (folder / "world_encoder").is_dir() or (folder / "text_encoder").is_dir()
        ):
            return folder
    return None


def _world_candidates(folder: Path) -> list[Path]:
    return [folder / WORLD_ENCODER_PRESET / WORLD_ENCODER_FILE, folder / WORLD_ENCODER_FILE]


def find_world_encoder(path: str | os.PathLike[str] | None = None, *, root: Path | None = None) -> Path:
    """Locate ``vjepa2_1_vitl_dist_vitG_384.pt``.

    Args:
        path: an explicit file, or a folder that holds it (directly or under
            ``vjepa2_1_vit_large_384/``).
        root: a ``pretrained_weights/`` folder to search when ``path`` is None.

    Raises:
        UserInputError: not found; the message names the file, the places searched and
            where the release keeps it.
    """
    if path is not None:
        given = Path(path)
        if given.is_file():
            return given
        if given.is_dir():
            for candidate in _world_candidates(given):
                if candidate.is_file():
                    return candidate
            searched = _world_candidates(given)
        else:
            searched = [given]
    elif root is not None:
        for candidate in _world_candidates(root / "world_encoder"):
            if candidate.is_file():
                return candidate
        searched = _world_candidates(root / "world_encoder")
    else:
        searched = []
    where = ", ".join(str(p) for p in searched) if searched else "no pretrained_weights/ folder was found"
    raise UserInputError(
        f"V-JEPA 2.1 world encoder {WORLD_ENCODER_FILE} not found (searched: {where}); the Copper-Policy release "
        f"keeps it at {RELEASE_WORLD_PATH} (its tools/download_weights.py world fetches it from "
        f"dl.fbaipublicfiles.com/vjepa2/); pass --world-encoder PATH"
    )


def _weight_files(model_dir: Path) -> list[Path]:
    """Safetensors weight files of a Hugging Face model folder; errors name what is missing."""
    index = model_dir / "model.safetensors.index.json"
    if index.is_file():
        try:
            weight_map = json.loads(index.read_text(encoding="utf-8"))["weight_map"]
            shards = sorted(set(weight_map.values()))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as err:
            raise UserInputError(
                f"text encoder index {index} is not a safetensors index ({type(err).__name__}); download it again"
            ) from None
        missing = [s for s in shards if not (model_dir / s).is_file()]
        if missing:
            raise UserInputError(
                f"text encoder in {model_dir} is incomplete: {len(missing)} of {len(shards)} shards missing "
                f"({', '.join(missing[:3])}); finish the download"
            )
        return [model_dir / s for s in shards]
    single = model_dir / "model.safetensors"
    if single.is_file():
        return [single]
    if any((model_dir / name).is_file() for name in ("pytorch_model.bin", "pytorch_model.bin.index.json")):
        raise UserInputError(
            f"text encoder in {model_dir} ships pickle weights (pytorch_model.bin), which are not loaded because "
            "unpickling can run code; use the safetensors release (Wan2.2-TI2V-5B-Diffusers text_encoder/)"
        )
    raise UserInputError(
        f"text encoder in {model_dir} has no model.safetensors or model.safetensors.index.json; finish the download"
    )


def _tokenizer_ready(folder: Path) -> bool:
    return (folder / "tokenizer_config.json").is_file() and (
        (folder / "tokenizer.json").is_file() or (folder / "spiece.model").is_file()
    )


def _text_layouts(folder: Path) -> list[tuple[Path, Path]]:
    """(model_dir, tokenizer_dir) pairs a folder may be, most specific first."""
    return [
        (folder / TEXT_ENCODER_PRESET / "text_encoder", folder / TEXT_ENCODER_PRESET / "tokenizer"),
        (folder / "text_encoder", folder / "tokenizer"),
        (folder, folder / "tokenizer"),
        (folder, folder.parent / "tokenizer"),
    ]


def _match_text_layout(folder: Path, tokenizer: Path | None) -> TextEncoderFiles | None:
    layouts = [
        (model_dir, tokenizer if tokenizer is not None else tokenizer_dir)
        for model_dir, tokenizer_dir in _text_layouts(folder)
        if (model_dir / "config.json").is_file()
    ]
    if not layouts:
        return None
    for model_dir, tokenizer_dir in layouts:
        if _tokenizer_ready(tokenizer_dir):
            _weight_files(model_dir)
            return TextEncoderFiles(model_dir=model_dir, tokenizer_dir=tokenizer_dir)
    model_dir, tokenizer_dir = layouts[0]
    raise UserInputError(
        f"umT5 tokenizer not found for text encoder {model_dir}: expected tokenizer_config.json and "
        f"tokenizer.json (or spiece.model) in {tokenizer_dir}; the release keeps it at {RELEASE_TEXT_PATH}; "
        "pass --text-tokenizer PATH"
    )


def find_text_encoder(
    path: str | os.PathLike[str] | None = None,
    *,
    tokenizer: str | os.PathLike[str] | None = None,
    root: Path | None = None,
) -> TextEncoderFiles:
    """Locate the umT5 encoder folder and its tokenizer.

    Args:
        path: an explicit folder: the Wan folder (``tokenizer/`` + ``text_encoder/``),
            the release cache folder above it, or the model folder itself.
        tokenizer: an explicit tokenizer folder (else ``tokenizer/`` beside or inside).
        root: a ``pretrained_weights/`` folder to search when ``path`` is None.

    Raises:
        UserInputError: not found or incomplete (missing shards, tokenizer, pickle-only
            weights); the message names what is missing and where the release keeps it.
    """
    tok = Path(tokenizer) if tokenizer is not None else None
    if path is not None:
        start = Path(path)
        searched = [start]
    elif root is not None:
        start = root / "text_encoder"
        searched = [start]
    else:
        start, searched = None, []
    if start is not None and start.is_dir():
        found = _match_text_layout(start, tok)
        if found is not None:
            return found
    where = ", ".join(str(p) for p in searched) if searched else "no pretrained_weights/ folder was found"
    raise UserInputError(
        f"umT5 text encoder not found (searched: {where}; expected config.json + model*.safetensors and a "
        f"tokenizer/ folder); the Copper-Policy release keeps it at {RELEASE_TEXT_PATH} (its "
        "tools/download_weights.py text fetches Wan-AI/Wan2.2-TI2V-5B-Diffusers); pass --text-encoder PATH"
    )


def find_encoders(
    checkpoint: str | os.PathLike[str] | None = None,
    *,
    pretrained_root: str | os.PathLike[str] | None = None,
    world_encoder: str | os.PathLike[str] | None = None,
    text_encoder: str | os.PathLike[str] | None = None,
    text_tokenizer: str | os.PathLike[str] | None = None,
    need_world: bool = True,
    need_text: bool = True,
) -> PretrainedEncoders:
    """Resolve the encoder files a run needs, from explicit paths or the release tree.

    Args:
        checkpoint: the policy checkpoint; ``pretrained_weights/`` is searched upwards
            from it when ``pretrained_root`` is not given.
        pretrained_root: an explicit ``pretrained_weights/`` folder.
        world_encoder, text_encoder, text_tokenizer: explicit paths (win over the search).
        need_world, need_text: which encoders the task needs; the others stay None.

    Raises:
        UserInputError: a needed encoder is missing (see ``find_world_encoder`` /
            ``find_text_encoder``), or ``pretrained_root`` is not a folder.
    """
    root: Path | None = None
    if pretrained_root is not None:
        root = Path(pretrained_root)
        if not root.is_dir():
            raise UserInputError(
                f"pretrained weights folder {root} does not exist; pass the pretrained_weights/ folder"
            )
    elif checkpoint is not None:
        root = find_pretrained_root(checkpoint)
    world = find_world_encoder(world_encoder, root=root) if need_world else None
    text = find_text_encoder(text_encoder, tokenizer=text_tokenizer, root=root) if need_text else None
    logger.info("encoders: world=%s text=%s (root %s)", world, text.model_dir if text else None, root)
    return PretrainedEncoders(root=root, world_encoder=world, text_encoder=text)


# The ``world`` value that selects the frozen pixel patches (no file) instead of V-JEPA.
WORLD_PIXELS = "pixels"
WORLD_WHAT = "world encoder (V-JEPA 2.1 ViT-L)"
PIXELS_WHAT = "world encoder (pixel patches)"
TEXT_WHAT = "text encoder (umT5 + tokenizer)"
EMBEDDINGS_WHAT = "text embeddings (precomputed)"


def resolve_encoders(
    checkpoint_path: str | os.PathLike[str] | None,
    world: str | os.PathLike[str] | None = None,
    text: str | os.PathLike[str] | None = None,
    tokenizer: str | os.PathLike[str] | None = None,
    *,
    embeddings: str | os.PathLike[str] | None = None,
    pretrained_root: str | os.PathLike[str] | None = None,
    need_world: bool = True,
    need_text: bool = True,
    strict: bool = True,
) -> dict[str, Any]:
    """The encoders a run uses, from explicit choices (``--world-encoder``, ...) or the release tree.

    ``inspect`` and ``verify`` turn their encoder flags into files here, and extraction
    can too, so every command reads a flag the same way.

    Args:
        checkpoint_path: the policy checkpoint; ``pretrained_weights/`` is searched
            upwards from it (unless ``pretrained_root`` is given). None: no search.
        world: the V-JEPA 2.1 ``.pt`` file or a folder holding it, or ``"pixels"`` for
            the frozen pixel patches (no file). None: search the release tree.
        text: the umT5 folder (see ``find_text_encoder``). None: search.
        tokenizer: the umT5 tokenizer folder (else ``tokenizer/`` beside the model).
        embeddings: a precomputed text-embeddings ``.safetensors`` file, used instead
            of the umT5 encoder (``copper_probe.models.text_encoder`` documents it).
        pretrained_root: an explicit ``pretrained_weights/`` folder to search.
        need_world, need_text: which encoders the task needs; an unneeded one is None.
        strict: raise when a searched-for encoder is missing. With ``strict=False``
            (for reports such as ``inspect``) a missing one gets ``path=None`` and its
            message in ``error``. An explicit path that does not exist always raises.

    Returns:
        ``{"root": Path | None, "world": entry | None, "text": entry | None}``; each
        entry is a dict with ``what`` (a readable name), ``kind`` ("vjepa2_1",
        "pixels", "umt5" or "precomputed"), ``path`` (the V-JEPA file, the umT5
        model folder or the embeddings file; None for pixels and for a missing
        encoder), ``source`` ("flag" or "search"), ``release_path`` (where the
        release keeps it; None when the release has no such file), ``files``
        (``TextEncoderFiles`` for umT5, else None) and ``error`` (None when found).

    Raises:
        UserInputError: an explicit path is missing or incomplete, ``text`` and
            ``embeddings`` are both given, ``tokenizer`` comes with ``embeddings``,
            or (strict) a searched-for encoder is not found.
    """
    if text is not None and embeddings is not None:
        raise UserInputError(
            f"got both a text encoder ({text}) and precomputed text embeddings ({embeddings}); "
            "pass --text-encoder or --text-embeddings, not both"
        )
    if tokenizer is not None and embeddings is not None:
        raise UserInputError(
            f"--text-tokenizer {tokenizer} is only read with the umT5 encoder, but precomputed embeddings "
            f"({embeddings}) replace it; drop --text-tokenizer"
        )
    root: Path | None = None
    if pretrained_root is not None:
        root = Path(pretrained_root)
        if not root.is_dir():
            raise UserInputError(
                f"pretrained weights folder {root} does not exist; pass the pretrained_weights/ folder"
            )
    elif checkpoint_path is not None:
        root = find_pretrained_root(checkpoint_path)
    out: dict[str, Any] = {"root": root, "world": None, "text": None}
    if need_world:
        out["world"] = _resolve_world(world, root, strict)
    if need_text:
        out["text"] = _resolve_text(text, tokenizer, embeddings, root, strict)
    logger.info(
        "encoders: world=%s text=%s (root %s)",
        out["world"] and (out["world"]["path"] or out["world"]["kind"]),
        out["text"] and out["text"]["path"],
        root,
    )
    return out


def _entry(what: str, kind: str, path: Path | None, source: str, release_path: str | None,
           files: TextEncoderFiles | None = None, error: str | None = None) -> dict[str, Any]:  # fmt: skip
    return {"what": what, "kind": kind, "path": path, "source": source, "release_path": release_path,
            "files": files, "error": error}  # fmt: skip


def _resolve_world(world: str | os.PathLike[str] | None, root: Path | None, strict: bool) -> dict[str, Any]:
    if world is not None and str(world) == WORLD_PIXELS:
        return _entry(PIXELS_WHAT, "pixels", None, "flag", None)
    if world is not None:
        return _entry(WORLD_WHAT, "vjepa2_1", find_world_encoder(world), "flag", RELEASE_WORLD_PATH)
    try:
        found = find_world_encoder(root=root)
    except UserInputError as exc:
        if strict:
            raise
        return _entry(WORLD_WHAT, "vjepa2_1", None, "search", RELEASE_WORLD_PATH, error=str(exc))
    return _entry(WORLD_WHAT, "vjepa2_1", found, "search", RELEASE_WORLD_PATH)


def _resolve_text(text: str | os.PathLike[str] | None, tokenizer: str | os.PathLike[str] | None,
                  embeddings: str | os.PathLike[str] | None, root: Path | None,
                  strict: bool) -> dict[str, Any]:  # fmt: skip
    if embeddings is not None:
        file = Path(embeddings)
        if not file.is_file():
            raise UserInputError(
                f"precomputed text embeddings not found: expected a .safetensors file at {file} "
                "(write one with copper_probe.models.text_encoder.save_text_embeddings)"
            )
        return _entry(EMBEDDINGS_WHAT, "precomputed", file, "flag", None)
    if tokenizer is not None and not _tokenizer_ready(Path(tokenizer)):
        raise UserInputError(
            f"umT5 tokenizer not found at {tokenizer}: expected tokenizer_config.json and tokenizer.json "
            f"(or spiece.model) in it; the release keeps it at {RELEASE_TEXT_PATH}"
        )
    source = "flag" if text is not None else "search"
    try:
        files = find_text_encoder(text, tokenizer=tokenizer, root=root)
    except UserInputError as exc:
        if strict or text is not None:
            raise
        return _entry(TEXT_WHAT, "umt5", None, source, RELEASE_TEXT_PATH, error=str(exc))
    return _entry(TEXT_WHAT, "umt5", files.model_dir, source, RELEASE_TEXT_PATH, files=files)


# ---------------------------------------------------------------------- the encoder plan
@dataclass(frozen=True)
class WorldEncoderPlan:
    """Which world encoder feeds a checkpoint: the one decision extraction, verify and doctor share."""

    kind: str  # "pixels" or "vjepa2_1"
    path: str | None  # the V-JEPA 2.1 file asked for (None: search beside the checkpoint, as the release does)
    reason: str  # why, for records and messages


def plan_world_encoder(world_encoder: str, world_dim: int, requested: str | None = "auto") -> WorldEncoderPlan:
    """The world encoder for a checkpoint whose config names ``world_encoder`` at width ``world_dim``.

    ``requested`` is what the user asked for: ``"auto"`` (or None), ``"pixels"``, or a
    V-JEPA 2.1 file. ``auto`` takes V-JEPA 2.1 ViT-L when the checkpoint was trained on it
    at its width (1024), else the pixel patches projected to the checkpoint's width.

    Raises:
        UserInputError: ``auto`` for a checkpoint whose world encoder is a user module.
    """
    choice = "auto" if requested is None else str(requested)
    if choice == WORLD_PIXELS:
        return WorldEncoderPlan("pixels", None, "requested")
    if choice != "auto":
        return WorldEncoderPlan("vjepa2_1", choice, "requested")
    if world_encoder == "vjepa2_1" and world_dim == VIT_LARGE.embed_dim:
        return WorldEncoderPlan("vjepa2_1", None, "the checkpoint was trained on V-JEPA 2.1 ViT-L")
    if world_encoder in ("vjepa2_1", "pixels"):
        return WorldEncoderPlan("pixels", None, f"world width {world_dim} is not V-JEPA 2.1 ViT-L's {VIT_LARGE.embed_dim}")
    raise UserInputError(
        f"the checkpoint's world encoder is {world_encoder!r}, which the toolkit cannot build; pass --world-encoder "
        "pixels or a V-JEPA 2.1 file, or extract with copper_probe.extractors.generic"
    )


def beside_text_embeddings(checkpoint: str | os.PathLike[str], text_embeddings: str | None,
                           text_encoder: str | None) -> str | None:  # fmt: skip
    """The text embeddings to use: the ones given, else a checkpoint folder's own (when no umT5 is asked for)."""
    if text_embeddings is not None or text_encoder is not None:
        return text_embeddings
    beside = Path(checkpoint) / TEXT_EMBEDDINGS_FILE
    return str(beside) if Path(checkpoint).is_dir() and beside.is_file() else None
