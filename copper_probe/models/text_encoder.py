"""The frozen umT5 text encoder, its prompt handling, an embedding cache and a file format.

Instructions become text embeddings [B, L, 4096] and a mask [B, L] (True on real
tokens) as the released evaluation makes them:

1. clean the task text: ``ftfy.fix_text`` when ftfy is installed, then HTML-unescape
   twice, collapse whitespace runs to one space and strip (``clean_prompt``);
2. put it in the template "A video recorded from a robot's point of view executing the
   following instruction: {task}" and clean the result once more;
3. tokenize with special tokens (umT5 appends ``</s>``), padded to ``max_length``
   (64 for LIBERO, 128 for RoboTwin). Too long: LIBERO truncates, RoboTwin refuses
   (``overflow``);
4. run ``transformers``' ``UMT5EncoderModel`` with the padding mask, one instruction at
   a time, and zero the embeddings past the real length.

The full encoder has 5.7 B parameters: it runs in bfloat16 (as released) and float32 is
refused above ``max_fp32_parameters``. Embeddings are computed once per distinct
instruction and kept in an on-disk cache (``TextEmbeddingCache``). A user without the
encoder may instead supply precomputed embeddings in the file format below.

Precomputed embeddings file (safetensors, written by ``save_text_embeddings``):

* tensor ``embeddings`` [n, L, D] (float32, bfloat16 or float16), zero past each mask;
* tensor ``mask`` [n, L] bool, True on real tokens, real tokens first;
* metadata entry ``copper_probe.text_embeddings``: JSON object with ``texts`` (the n
  task strings, before the template), ``template``, ``max_length`` (= L) and
  ``encoder`` (free text naming what produced them). Hand-written files may instead
  carry a metadata entry ``texts`` (JSON list) and optionally ``template`` and
  ``max_length`` entries.
"""

from __future__ import annotations

import hashlib
import html
import json
import logging
import math
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from copper_probe._atomic import atomic_path
from copper_probe.errors import UserInputError
from copper_probe.models.pretrained import TextEncoderFiles

logger = logging.getLogger(__name__)

INSTRUCTION_TEMPLATE = "A video recorded from a robot's point of view executing the following instruction: {task}"
OVERFLOW_MODES = ("truncate", "error")
TEXT_DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32}
EMBEDDINGS_METADATA_KEY = "copper_probe.text_embeddings"
# Precomputed embeddings a checkpoint folder may carry; extraction uses them when no text source is given.
_CACHE_FORMAT = "copper-probe/text-embedding-cache/1"
# Bytes read per weight file for the encoder identity: enough to tell fine-tuned
# weights apart without reading 11 GB.
_IDENTITY_CHUNKS = 16
_IDENTITY_CHUNK_BYTES = 1 << 16


def ftfy_available() -> bool:
    """Whether prompt cleaning uses ftfy (it is optional; the rest of the cleaning always runs)."""
    try:
        import ftfy  # noqa: F401
    except ImportError:
        return False
    return True


def clean_prompt(text: str) -> str:
    """Clean an instruction as the release does: ftfy if installed, 2x HTML unescape, whitespace collapse."""
    if not isinstance(text, str):
        raise UserInputError(f"instruction must be a str, got {type(text).__name__}")
    try:
        import ftfy
    except ImportError:
        pass
    else:
        text = ftfy.fix_text(text)
    text = html.unescape(html.unescape(text))
    return re.sub(r"\s+", " ", text).strip()


def build_prompt(task: str, template: str = INSTRUCTION_TEMPLATE) -> str:
    """The encoder input for a task: cleaned, templated, cleaned again (as released)."""
    cleaned = clean_prompt(task)
    return clean_prompt(template.format(task=cleaned)) if template else cleaned


@dataclass(frozen=True)
class TextEncoderConfig:
    """How instructions are turned into text embeddings."""

    max_length: int = 64  # tokens per instruction incl. </s>, padded to this (64 LIBERO, 128 RoboTwin)
    overflow: str = "truncate"  # longer instructions: "truncate" (LIBERO) or "error" (RoboTwin)
    template: str = INSTRUCTION_TEMPLATE  # must contain "{task}" once; "" feeds the cleaned task alone
    dtype: str = "bfloat16"  # encoder weights and compute: "bfloat16" (as released) or "float32"
    max_fp32_parameters: int = 1_000_000_000  # float32 is refused above this many parameters
    embed_dim: int = 4096  # expected embedding width (umT5-xxl: 4096)
    device: str = "cpu"  # where the encoder runs; embeddings are returned on the CPU

    def __post_init__(self) -> None:
        if not isinstance(self.max_length, int) or isinstance(self.max_length, bool) or self.max_length < 2:
            raise UserInputError(f"TextEncoderConfig.max_length must be an int >= 2, got {self.max_length!r}")
        if self.overflow not in OVERFLOW_MODES:
            raise UserInputError(f"TextEncoderConfig.overflow must be one of {OVERFLOW_MODES}, got {self.overflow!r}")
        if self.dtype not in TEXT_DTYPES:
            raise UserInputError(f"TextEncoderConfig.dtype must be one of {tuple(TEXT_DTYPES)}, got {self.dtype!r}")
        if not isinstance(self.embed_dim, int) or self.embed_dim < 1:
            raise UserInputError(f"TextEncoderConfig.embed_dim must be a positive int, got {self.embed_dim!r}")
        if not isinstance(self.max_fp32_parameters, int) or self.max_fp32_parameters < 0:
            raise UserInputError(
                f"TextEncoderConfig.max_fp32_parameters must be a non-negative int, got {self.max_fp32_parameters!r}"
            )
        if self.template:
            if self.template.count("{task}") != 1:
                raise UserInputError(
                    f"TextEncoderConfig.template must contain '{{task}}' exactly once, got {self.template!r}"
                )
            try:
                self.template.format(task="")
            except (KeyError, IndexError, ValueError) as err:
                raise UserInputError(
                    f"TextEncoderConfig.template {self.template!r} is not a format string with only {{task}} ({err}); "
                    "double other braces as {{ }}"
                ) from None

    @classmethod
    def libero(cls, **changes: Any) -> TextEncoderConfig:
        """LIBERO as released: 64 tokens, truncation."""
        return cls(**{"max_length": 64, "overflow": "truncate", **changes})

    @classmethod
    def robotwin(cls, **changes: Any) -> TextEncoderConfig:
        """RoboTwin and the real robot as released: 128 tokens, overflow is an error."""
        return cls(**{"max_length": 128, "overflow": "error", **changes})


@dataclass(frozen=True)
class TextEmbeddings:
    """Embeddings of a batch of instructions."""

    embeddings: torch.Tensor  # [B, L, D], zero past each instruction's real length
    mask: torch.Tensor  # [B, L] bool, True on real tokens
    prompts: tuple[str, ...]  # the encoder inputs (templated), one per row


def _check_embedding_pair(embeddings: torch.Tensor, mask: torch.Tensor, where: str) -> None:
    """Shapes [n, L, D] / [n, L], a bool prefix mask, zeros past it, finite values."""
    if embeddings.ndim != 3 or mask.ndim != 2 or tuple(embeddings.shape[:2]) != tuple(mask.shape):
        raise UserInputError(
            f"{where}: expected embeddings [n, L, D] and mask [n, L], got {list(embeddings.shape)} and {list(mask.shape)}"
        )
    if mask.dtype != torch.bool:
        raise UserInputError(f"{where}: mask must be bool, got {mask.dtype}")
    if not embeddings.is_floating_point():
        raise UserInputError(f"{where}: embeddings must be floating point, got {embeddings.dtype}")
    lengths = mask.sum(dim=1)
    prefix = torch.arange(mask.shape[1]).unsqueeze(0) < lengths.unsqueeze(1)  # (n, L)
    if not torch.equal(prefix, mask):
        raise UserInputError(f"{where}: mask must be True on the first tokens and False after them (right padding)")
    if bool((embeddings[~mask] != 0).any()):
        raise UserInputError(f"{where}: embeddings past the real length must be zero")
    if not torch.isfinite(embeddings).all():
        raise UserInputError(f"{where}: embeddings hold NaN or inf")


# --------------------------------------------------------------------------------------
# On-disk cache
# --------------------------------------------------------------------------------------


class TextEmbeddingCache:
    """One safetensors file per (encoder, template, max_length, instruction), in a folder.

    The file name is the SHA-256 of that tuple; the file stores ``embeddings`` [L, D],
    ``mask`` [L] and, as metadata, the tuple itself, which is checked on every read.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        if self.directory.exists() and not self.directory.is_dir():
            raise UserInputError(f"text embedding cache {self.directory} is a file; give a folder")

    @staticmethod
    def key(encoder: str, template: str, max_length: int, task: str) -> str:
        """Hex SHA-256 of the identifying tuple (task cleaned first)."""
        record = json.dumps(
            {"encoder": encoder, "template": template, "max_length": max_length, "text": clean_prompt(task)},
            sort_keys=True,
            ensure_ascii=False,
        )
        return hashlib.sha256(record.encode("utf-8")).hexdigest()

    def path(self, key: str) -> Path:
        """File of one cache entry."""
        return self.directory / f"{key}.safetensors"

    def get(self, key: str, expected: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The cached (embeddings [L, D], mask [L]) or None; a damaged entry is an error naming it."""
        from safetensors import SafetensorError, safe_open

        file = self.path(key)
        if not file.is_file():
            return None
        try:
            with safe_open(str(file), framework="pt") as handle:
                meta = json.loads((handle.metadata() or {}).get("copper_probe", "null"))
                embeddings = handle.get_tensor("embeddings")
                mask = handle.get_tensor("mask")
        except (SafetensorError, OSError, json.JSONDecodeError, KeyError) as err:
            raise UserInputError(
                f"text embedding cache entry {file} is damaged ({type(err).__name__}); delete it to recompute"
            ) from None
        if meta != {"format": _CACHE_FORMAT, **expected}:
            raise UserInputError(
                f"text embedding cache entry {file} does not match its key (made for {meta!r}); delete it to recompute"
            )
        _check_embedding_pair(embeddings.unsqueeze(0), mask.unsqueeze(0), f"text embedding cache entry {file}")
        return embeddings, mask

    def put(self, key: str, expected: dict[str, Any], embeddings: torch.Tensor, mask: torch.Tensor) -> Path:
        """Store one entry atomically; returns its path."""
        from safetensors.torch import save_file

        file = self.path(key)
        metadata = {"copper_probe": json.dumps({"format": _CACHE_FORMAT, **expected}, sort_keys=True)}
        with atomic_path(file) as tmp:
            save_file(
                {"embeddings": embeddings.contiguous().cpu(), "mask": mask.contiguous().cpu()},
                str(tmp),
                metadata=metadata,
            )
        return file


# --------------------------------------------------------------------------------------
# The encoder
# --------------------------------------------------------------------------------------


def count_safetensors_parameters(files: Sequence[Path]) -> int:
    """Number of tensor elements in safetensors files, read from their headers only."""
    from safetensors import SafetensorError, safe_open

    total = 0
    for file in files:
        try:
            with safe_open(str(file), framework="pt") as handle:
                for name in handle.keys():  # noqa: SIM118 (safe_open handles are not iterable)
                    total += math.prod(handle.get_slice(name).get_shape())
        except (SafetensorError, OSError) as err:
            raise UserInputError(
                f"text encoder weights {file} could not be read as safetensors ({err}); download them again"
            ) from None
    return total


def encoder_identity(files: TextEncoderFiles, dtype: str) -> str:
    """A fingerprint of a text encoder for cache keys: config, tokenizer, sampled weights, dtype.

    Hashes config.json, the tokenizer files, and for each weight file its name, size
    and 16 evenly spaced 64 KiB chunks, so a fine-tuned copy of the same shape gets a
    new identity without reading every byte.
    """
    digest = hashlib.sha256()
    digest.update(f"dtype={dtype}\n".encode())
    tracked = [files.model_dir / "config.json"] + sorted(
        p for p in files.tokenizer_dir.iterdir() if p.is_file() and p.suffix in (".json", ".model", ".txt")
    )
    for file in tracked:
        digest.update(f"{file.name}\n".encode())
        digest.update(file.read_bytes())
    for file in files.weight_files():
        size = file.stat().st_size
        digest.update(f"{file.name}:{size}\n".encode())
        with file.open("rb") as handle:
            for i in range(_IDENTITY_CHUNKS):
                handle.seek(size * i // _IDENTITY_CHUNKS)
                digest.update(handle.read(_IDENTITY_CHUNK_BYTES))
    return digest.hexdigest()


class UMT5TextEncoder:
    """Instruction -> (embeddings, mask) with the released prompt handling and an optional cache."""

    def __init__(
        self,
        model: torch.nn.Module,
        tokenizer: Any,
        config: TextEncoderConfig,
        identity: str,
        cache: TextEmbeddingCache | None = None,
    ) -> None:
        self.model = model.eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.config = config
        self.identity = identity
        self.cache = cache
        if getattr(tokenizer, "pad_token_id", None) is None:
            raise UserInputError("umT5 tokenizer has no pad token; use the release's tokenizer/ folder")
        # The zeroing below assumes real tokens come first.
        tokenizer.padding_side = "right"
        width = int(getattr(getattr(model, "config", None), "d_model", config.embed_dim))
        if width != config.embed_dim:
            raise UserInputError(
                f"text encoder width {width} differs from TextEncoderConfig.embed_dim={config.embed_dim}; "
                "set embed_dim to the model's d_model"
            )

    @classmethod
    def load(
        cls,
        files: TextEncoderFiles,
        config: TextEncoderConfig,
        cache_dir: str | os.PathLike[str] | None = None,
    ) -> UMT5TextEncoder:
        """Load tokenizer and ``UMT5EncoderModel`` from local folders (never downloads).

        Raises:
            UserInputError: float32 asked for a model above ``max_fp32_parameters``, or
                files transformers cannot read.
        """
        from transformers import AutoTokenizer, UMT5EncoderModel

        weights = files.weight_files()
        n_params = count_safetensors_parameters(weights)
        if config.dtype == "float32" and n_params > config.max_fp32_parameters:
            raise UserInputError(
                f"refusing float32 for a {n_params / 1e9:.2f} B-parameter text encoder ({n_params * 4 / 2**30:.1f} GiB); "
                f"the limit is max_fp32_parameters={config.max_fp32_parameters}: use dtype='bfloat16' (as released)"
            )
        try:
            tokenizer = AutoTokenizer.from_pretrained(str(files.tokenizer_dir), local_files_only=True)
            model = UMT5EncoderModel.from_pretrained(
                str(files.model_dir),
                dtype=TEXT_DTYPES[config.dtype],
                use_safetensors=True,
                local_files_only=True,
            )
        except (OSError, ValueError) as err:
            raise UserInputError(
                f"umT5 text encoder in {files.model_dir} could not be loaded ({type(err).__name__}: "
                f"{str(err).splitlines()[0][:160] if str(err) else 'no detail'}); check the folder"
            ) from None
        model = model.to(config.device)
        identity = encoder_identity(files, config.dtype)
        logger.info(
            "loaded umT5 (%d parameters, %s) from %s; prompt cleaning %s ftfy",
            n_params,
            config.dtype,
            files.model_dir,
            "with" if ftfy_available() else "without",
        )
        cache = TextEmbeddingCache(cache_dir) if cache_dir is not None else None
        return cls(model, tokenizer, config, identity, cache)

    def _tokenize(self, prompt: str) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.config
        if cfg.overflow == "error":
            n_tokens = len(self.tokenizer(prompt, add_special_tokens=True, truncation=False)["input_ids"])
            if n_tokens > cfg.max_length:
                raise UserInputError(
                    f"instruction has {n_tokens} tokens with special tokens, more than max_length={cfg.max_length} "
                    f"({prompt[:60]!r}...); shorten it or use overflow='truncate'"
                )
        batch = self.tokenizer(
            [prompt],
            padding="max_length",
            max_length=cfg.max_length,
            truncation=cfg.overflow == "truncate",
            add_special_tokens=True,
            return_attention_mask=True,
            return_tensors="pt",
        )
        return batch["input_ids"], batch["attention_mask"].to(torch.bool)

    @torch.no_grad()
    def _run(self, prompt: str) -> tuple[torch.Tensor, torch.Tensor]:
        ids, mask = self._tokenize(prompt)  # (1, L), (1, L)
        device = torch.device(self.config.device)
        hidden = self.model(input_ids=ids.to(device), attention_mask=mask.to(device)).last_hidden_state[0]  # (L, D)
        hidden = hidden.cpu()
        mask = mask[0]
        hidden = torch.where(mask.unsqueeze(-1), hidden, torch.zeros((), dtype=hidden.dtype))
        if not torch.isfinite(hidden).all():
            raise UserInputError(
                f"text encoder produced NaN or inf for {prompt[:60]!r}; the weights are damaged or the dtype overflows"
            )
        return hidden, mask

    def encode(self, tasks: Sequence[str]) -> TextEmbeddings:
        """Embed task instructions (templated here), each distinct one once.

        Args:
            tasks: B task strings, as in a dataset's tasks table.

        Returns:
            TextEmbeddings with embeddings [B, L, D] (encoder dtype), mask [B, L].

        Raises:
            UserInputError: an instruction longer than max_length with overflow='error'.
        """
        if isinstance(tasks, str) or not tasks:
            raise UserInputError("text encoder: expected a non-empty sequence of task strings")
        from tqdm import tqdm

        cfg = self.config
        prompts = [build_prompt(t, cfg.template) for t in tasks]
        distinct = list(dict.fromkeys(prompts))
        computed: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        task_of = dict(zip(prompts, tasks))
        for prompt in tqdm(distinct, desc="text embeddings", disable=not sys.stderr.isatty(), file=sys.stderr):
            computed[prompt] = self._embed_one(task_of[prompt], prompt)
        embeddings = torch.stack([computed[p][0] for p in prompts])
        mask = torch.stack([computed[p][1] for p in prompts])
        return TextEmbeddings(embeddings=embeddings, mask=mask, prompts=tuple(prompts))

    def _embed_one(self, task: str, prompt: str) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.config
        if self.cache is None:
            return self._run(prompt)
        if cfg.overflow == "error":
            # Checked before the cache so a truncated entry never answers for an error.
            self._tokenize(prompt)
        expected = {
            "encoder": self.identity,
            "template": cfg.template,
            "max_length": cfg.max_length,
            "text": clean_prompt(task),
        }
        key = TextEmbeddingCache.key(self.identity, cfg.template, cfg.max_length, task)
        hit = self.cache.get(key, expected)
        if hit is not None:
            return hit
        embeddings, mask = self._run(prompt)
        self.cache.put(key, expected, embeddings, mask)
        return embeddings, mask


# --------------------------------------------------------------------------------------
# Precomputed embeddings
# --------------------------------------------------------------------------------------


def save_text_embeddings(
    path: str | os.PathLike[str],
    texts: Sequence[str],
    embeddings: torch.Tensor,
    mask: torch.Tensor,
    *,
    template: str = INSTRUCTION_TEMPLATE,
    encoder: str = "",
) -> Path:
    """Write precomputed embeddings in the documented format, atomically.

    Args:
        texts: n task strings (before the template).
        embeddings: [n, L, D], zero past each mask.
        mask: [n, L] bool, real tokens first.
    """
    from safetensors.torch import save_file

    texts = list(texts)
    _check_embedding_pair(embeddings, mask, "precomputed text embeddings")
    if len(texts) != embeddings.shape[0]:
        raise UserInputError(f"precomputed text embeddings: {len(texts)} texts for {embeddings.shape[0]} rows")
    cleaned = [clean_prompt(t) for t in texts]
    if len(set(cleaned)) != len(cleaned):
        raise UserInputError("precomputed text embeddings: texts repeat once cleaned; store each instruction once")
    header = {"texts": texts, "template": template, "max_length": int(mask.shape[1]), "encoder": encoder}
    file = Path(path)
    # One metadata entry: safetensors orders several in hash order, which would change the bytes.
    metadata = {EMBEDDINGS_METADATA_KEY: json.dumps(header, sort_keys=True, ensure_ascii=False)}
    with atomic_path(file) as tmp:
        save_file({"embeddings": embeddings.contiguous(), "mask": mask.contiguous()}, str(tmp), metadata=metadata)
    return file


class PrecomputedTextEmbeddings:
    """Embeddings read from a user's file, used in place of the encoder (same ``encode``)."""

    def __init__(self, path: str | os.PathLike[str], config: TextEncoderConfig) -> None:
        from safetensors import SafetensorError, safe_open

        file = Path(path)
        self.path = file
        self.config = config
        if not file.is_file():
            raise UserInputError(f"precomputed text embeddings not found: expected a .safetensors file at {file}")
        try:
            with safe_open(str(file), framework="pt") as handle:
                meta = handle.metadata() or {}
                names = set(handle.keys())
                if not {"embeddings", "mask"} <= names:
                    raise UserInputError(
                        f"precomputed text embeddings {file} need tensors 'embeddings' and 'mask', found {sorted(names)}"
                    )
                embeddings = handle.get_tensor("embeddings")
                mask = handle.get_tensor("mask")
        except (SafetensorError, OSError) as err:
            raise UserInputError(
                f"precomputed text embeddings {file} are not a readable safetensors file ({err})"
            ) from None
        header = self._header(meta, file)
        texts = header["texts"]
        _check_embedding_pair(embeddings, mask, f"precomputed text embeddings {file}")
        if len(texts) != embeddings.shape[0]:
            raise UserInputError(
                f"precomputed text embeddings {file}: metadata lists {len(texts)} texts for {embeddings.shape[0]} rows"
            )
        length, width = int(mask.shape[1]), int(embeddings.shape[2])
        if header.get("max_length", length) != length:
            raise UserInputError(
                f"precomputed text embeddings {file}: metadata max_length={header['max_length']} but tensors have L={length}"
            )
        if length != config.max_length:
            raise UserInputError(
                f"precomputed text embeddings {file} have L={length} tokens, the config expects max_length="
                f"{config.max_length}; recompute them or set max_length"
            )
        if width != config.embed_dim:
            raise UserInputError(
                f"precomputed text embeddings {file} are {width} wide, the config expects embed_dim={config.embed_dim}"
            )
        if "template" in header and header["template"] != config.template:
            raise UserInputError(
                f"precomputed text embeddings {file} were made with template {header['template']!r}, the config uses "
                f"{config.template!r}; recompute them or set the template"
            )
        index: dict[str, int] = {}
        for row, text in enumerate(texts):
            cleaned = clean_prompt(text)
            if cleaned in index:
                raise UserInputError(f"precomputed text embeddings {file}: text {text!r} appears twice")
            index[cleaned] = row
        self._embeddings, self._mask, self._index = embeddings, mask, index
        self.texts = tuple(texts)
        self.encoder = str(header.get("encoder", ""))

    @staticmethod
    def _header(meta: dict[str, str], file: Path) -> dict[str, Any]:
        def parse(raw: str, name: str) -> Any:
            try:
                return json.loads(raw)
            except json.JSONDecodeError as err:
                raise UserInputError(
                    f"precomputed text embeddings {file}: metadata {name!r} is not valid JSON ({err})"
                ) from None

        if EMBEDDINGS_METADATA_KEY in meta:
            header = parse(meta[EMBEDDINGS_METADATA_KEY], EMBEDDINGS_METADATA_KEY)
        elif "texts" in meta:
            header = {"texts": parse(meta["texts"], "texts")}
            if "template" in meta:
                header["template"] = meta["template"]
            if "max_length" in meta:
                header["max_length"] = parse(meta["max_length"], "max_length")
        else:
            raise UserInputError(
                f"precomputed text embeddings {file} have no metadata {EMBEDDINGS_METADATA_KEY!r} or 'texts'; "
                "write them with copper_probe.models.text_encoder.save_text_embeddings"
            )
        texts = header.get("texts") if isinstance(header, dict) else None
        if not isinstance(texts, list) or not all(isinstance(t, str) for t in texts):
            raise UserInputError(f"precomputed text embeddings {file}: metadata 'texts' must be a JSON list of strings")
        return header

    def encode(self, tasks: Sequence[str]) -> TextEmbeddings:
        """Look the tasks up: embeddings [B, L, D] and mask [B, L], as ``UMT5TextEncoder.encode``.

        Raises:
            UserInputError: a task is not in the file.
        """
        if isinstance(tasks, str) or not tasks:
            raise UserInputError("precomputed text embeddings: expected a non-empty sequence of task strings")
        cleaned = [clean_prompt(t) for t in tasks]
        missing = sorted({c for c in cleaned if c not in self._index})
        if missing:
            shown = ", ".join(repr(m) for m in missing[:3])
            raise UserInputError(
                f"precomputed text embeddings {self.path} lack {len(missing)} instruction(s) ({shown}); "
                "add them to the file or load the text encoder"
            )
        rows = torch.tensor([self._index[c] for c in cleaned])
        prompts = tuple(build_prompt(t, self.config.template) for t in tasks)
        return TextEmbeddings(embeddings=self._embeddings[rows], mask=self._mask[rows], prompts=prompts)
