"""Extraction from a Copper-Policy checkpoint (released ``policy.pt`` or a toolkit folder).

:func:`extract_checkpoint` loads only what extraction needs (compactor, DINO, grid
sampler: no MoT), the world encoder and the text embeddings (computed once per
distinct instruction, from the umT5 encoder with its on-disk cache, or read from a
precomputed file), then runs :func:`copper_probe.extractors.pipeline.run_extraction`.

World encoder (``world_encoder``): ``"auto"`` uses V-JEPA 2.1 when the checkpoint
was trained on it and its world width is ViT-L's (1024), found beside the checkpoint
or given as a path; a checkpoint whose world width no released encoder has (the
untrained tiny presets) gets the pixel-patch encoder with a fixed seeded orthogonal
projection to its width, and the export's provenance says so. ``"pixels"`` asks for
that encoder explicitly; a path names the V-JEPA 2.1 file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from copper_probe.data.cameras import map_cameras
from copper_probe.data.lerobot import open_dataset
from copper_probe.data.perturbations import PERTURBATION_NAMES, PerturbationStrengths
from copper_probe.errors import UserInputError
from copper_probe.extractors.cache import (
    cache_root,
    cached_checkpoint_hash,
    export_cache_dir,
)
from copper_probe.extractors.export_layout import EXTRA_KEYS
from copper_probe.extractors.pipeline import (
    EncodedBatch,
    ExtractionJob,
    FrameBatch,
    Ranks,
    fingerprint_hash,
    run_extraction,
)
from copper_probe.extractors.sampling import SamplingConfig, plan_datasets, shard_groups
from copper_probe.io.features import file_sha256
from copper_probe.metrics.surgery import apply_surgery, load_bases
from copper_probe.models.checkpoint import load_policy, read_checkpoint
from copper_probe.models.compactor import LOW_PRECISION, Compactor, band_layout
from copper_probe.models.flow import ActionDecoderParts, FlowActionDecoder, FlowConfig
from copper_probe.models.policy import decoder_layout
from copper_probe.models.pretrained import (
    beside_text_embeddings,
    find_encoders,
    plan_world_encoder,
)
from copper_probe.models.processor import preprocess_views, vjepa_clip
from copper_probe.models.shipped import portable_path
from copper_probe.models.text_encoder import (
    PrecomputedTextEmbeddings,
    TextEncoderConfig,
    UMT5TextEncoder,
    encoder_identity,
)
from copper_probe.models.world_encoder import (
    WorldEncoderConfig,
    build_world_encoder,
    pixel_world_encoder,
)

logger = logging.getLogger(__name__)

REPS = ("z", "v", "f", "f_k")
Z_SOURCES = ("online", "ema")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
RESIZE_MODES = ("direct", "center_crop")
# m^V temperature (PROTOCOL.md section 7).
MV_TAU = 0.10
# A dataset view whose aspect ratio differs from the model's by more than this share
# would be visibly squashed by a direct resize.
MAX_ASPECT_CHANGE = 0.25


@dataclass(frozen=True)
class ExtractOptions:
    """How a Copper-Policy checkpoint is extracted; the defaults are the paper's."""

    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)  # episodes and frames
    reps: tuple[str, ...] = ("z", "v")  # representations to export: z, v, f (dense world), f_k (token-matched)
    z_source: str = "online"  # "online" compactor z_t, "ema" the EMA compactor's z~ (the prediction target space)
    read_block: int | None = None  # export this read block's output (0-based, before norm_output) as z instead
    mot_layer: int | None = None  # export the MoT video stream's hidden state after this layer (z and v slots)
    perturbations: tuple[str, ...] | None = None  # perturbation names (None: all five of PROTOCOL.md section 3)
    noise_seed: int = 0  # base seed of sensor_noise
    batch_size: int = 16  # rows per model call
    episodes_per_shard: int = 1  # whole episodes per shard file (the unit of resume and of rank sharding)
    device: str = "cpu"  # torch device
    dtype: str | None = None  # float32 / bfloat16 / float16 / "checkpoint" (as stored); None: bf16 on GPU, fp32 on CPU
    resize: str = "direct"  # how dataset frames reach the model's size: "direct" or "center_crop"
    cameras: tuple[str, ...] | None = None  # dataset camera per model view, in view order (None: by key)
    world_encoder: str = "auto"  # "auto", "pixels", or a path to the V-JEPA 2.1 file
    text_embeddings: str | None = None  # precomputed text embeddings file (models.text_encoder format)
    text_encoder: str | None = None  # umT5 folder (None: searched beside the checkpoint)
    text_cache: str | None = None  # text embedding cache folder (None: <cache>/text)
    text_overflow: str | None = None  # too-long instruction: "truncate" or "error" (None: LIBERO truncates, else error)
    preset: str | None = None  # preset of a released checkpoint (None: from its config)
    variant: str | None = None  # variant name recorded in the export (None: the checkpoint's)
    surgery: str | None = None  # bases .npz to project out of z (PROTOCOL.md section 5)
    surgery_mode: str = "nuisance"  # which basis: nuisance, temporal or random
    surgery_rank: int = 8  # leading directions removed

    def __post_init__(self) -> None:
        bad = [r for r in self.reps if r not in REPS]
        if bad or not self.reps:
            raise UserInputError(f"--reps takes some of {', '.join(REPS)}, got {', '.join(self.reps) or 'nothing'}")
        if self.z_source not in Z_SOURCES:
            raise UserInputError(f"--z-source must be one of {', '.join(Z_SOURCES)}, got {self.z_source!r}")
        if self.read_block is not None and (self.read_block < 0 or self.z_source != "online"):
            raise UserInputError("--read-block must be >= 0 and reads the online compactor (drop --z-source ema)")
        if self.mot_layer is not None and (self.mot_layer < 0 or self.read_block is not None or self.z_source != "online"):
            raise UserInputError("--mot-layer must be >= 0 and cannot be combined with --read-block or --z-source ema")
        if self.batch_size < 1:
            raise UserInputError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.dtype is not None and self.dtype not in (*DTYPES, "checkpoint"):
            raise UserInputError(f"--dtype must be one of {', '.join(DTYPES)} or checkpoint, got {self.dtype!r}")
        if self.text_overflow not in (None, "truncate", "error"):
            raise UserInputError(f"--text-overflow must be truncate or error, got {self.text_overflow!r}")
        if self.resize not in RESIZE_MODES:
            raise UserInputError(f"--resize must be one of {', '.join(RESIZE_MODES)}, got {self.resize!r}")
        if self.surgery is not None and self.surgery_rank < 1:
            raise UserInputError(f"--surgery-rank must be >= 1, got {self.surgery_rank}")
        if self.perturbations is not None:
            unknown = [p for p in self.perturbations if p not in PERTURBATION_NAMES]
            if unknown:
                raise UserInputError(
                    f"unknown perturbation {unknown[0]!r}; expected some of {', '.join(PERTURBATION_NAMES)}"
                )

    @property
    def torch_dtype(self) -> torch.dtype | None:
        """The model dtype this run casts to (None: keep the checkpoint's)."""
        if self.dtype == "checkpoint":
            return None
        if self.dtype is not None:
            return DTYPES[self.dtype]
        return torch.bfloat16 if torch.device(self.device).type == "cuda" else torch.float32


# ---- inputs ---------------------------------------------------------------------------
def map_views(cfg: Any, ds: Any, cameras: Sequence[str] | None) -> list[str]:
    """The dataset camera for each of the checkpoint's views, in view order.

    Raises:
        UserInputError: a view has no camera, or the counts differ.
    """

    views = [v.key for v in cfg.views]
    available = list(ds.cameras)
    if cameras is not None:
        if len(cameras) != len(views):
            raise UserInputError(
                f"--cameras names {len(cameras)} cameras; the checkpoint has {len(views)} views ({', '.join(views)})"
            )
        return map_cameras(available, list(cameras))
    wanted = [v.split("observation.images.", 1)[-1] for v in views]
    try:
        return map_cameras(available, wanted)
    except UserInputError:
        raise UserInputError(
            f"{ds.root} has cameras {', '.join(available) or 'none'}; the checkpoint's views are "
            f"{', '.join(views)}; pass --cameras with one dataset camera per view, in that order"
        ) from None


def check_sizes(cfg: Any, ds: Any, keys: Sequence[str], resize: str) -> None:
    """Refuse dataset frames a direct resize would squash (aspect ratios too far from the model's)."""
    for spec, key in zip(cfg.views, keys, strict=True):
        cam = ds.cameras[key]
        if cam.channels != 3:
            raise UserInputError(f"{ds.root} camera {key} has {cam.channels} channels; the model takes RGB (3)")
        have, want = cam.width / cam.height, spec.width / spec.height
        if resize == "direct" and abs(math.log(have / want)) > math.log1p(MAX_ASPECT_CHANGE):
            raise UserInputError(
                f"{ds.root} camera {key} is {cam.height}x{cam.width}, the checkpoint's view {spec.key} takes "
                f"{spec.height}x{spec.width}: a direct resize would squash it; pass --resize center_crop or "
                "use a checkpoint made for this dataset"
            )


def _world_encoder(cfg: Any, opts: ExtractOptions, checkpoint: Path, dtype: torch.dtype) -> tuple[Any, dict[str, Any]]:
    precision = "bfloat16" if dtype == torch.bfloat16 else "float32"
    plan = plan_world_encoder(cfg.world_encoder, cfg.world_dim, opts.world_encoder)
    if plan.kind == "pixels":
        wcfg, record = pixel_world_encoder(cfg, int(cfg.init_seed or 0), plan.reason)
        logger.info("world encoder: pixel patches, orthogonal projection to %d (%s)", cfg.world_dim, plan.reason)
    else:
        found = find_encoders(checkpoint, world_encoder=plan.path, need_world=True, need_text=False).world_encoder
        wcfg = WorldEncoderConfig(kind="vjepa2_1", weights=str(found), precision=precision)
        record = {"kind": "vjepa2_1", "path": str(found), "sha256": file_sha256(found), "precision": precision}
    world = build_world_encoder(wcfg).to(opts.device)
    return world, record


def _text_source(cfg: Any, opts: ExtractOptions, checkpoint: Path, instructions: Sequence[str]
                 ) -> tuple[dict[str, Any], Any]:  # fmt: skip
    """(record, loader): the loader computes (or reads) each distinct instruction's embedding once.

    The record names the source without loading the encoder, so a matching export is
    found without the 11 GB umT5 ever being read.
    """

    distinct = sorted(set(instructions))
    overflow = opts.text_overflow or ("truncate" if cfg.preset.endswith("libero") else "error")
    tcfg = TextEncoderConfig(max_length=cfg.text_max_tokens, overflow=overflow, embed_dim=cfg.text_dim,
                             device=opts.device)  # fmt: skip
    # A checkpoint trained here ships its (frozen) instruction embeddings beside its weights.
    embeddings_file = beside_text_embeddings(checkpoint, opts.text_embeddings, opts.text_encoder)
    if embeddings_file is not None:
        precomputed = PrecomputedTextEmbeddings(embeddings_file, tcfg)
        precomputed.encode(distinct)  # a missing instruction is an error now, not after the model is loaded
        record = {"source": "precomputed", "path": portable_path(embeddings_file),
                  "sha256": file_sha256(embeddings_file), "encoder": precomputed.encoder}  # fmt: skip

        def make() -> Any:
            return precomputed
    else:
        try:
            files = find_encoders(checkpoint, text_encoder=opts.text_encoder, need_world=False).text_encoder
        except UserInputError as exc:
            raise UserInputError(
                f"no text embeddings: {exc}; or pass --text-embeddings FILE with the {len(distinct)} instructions "
                "precomputed (copper_probe.models.text_encoder.save_text_embeddings writes one)"
            ) from None
        cache = opts.text_cache or str(cache_root() / "text")
        record = {"source": "umt5", "path": str(files.model_dir), "identity": encoder_identity(files, tcfg.dtype),
                  "dtype": tcfg.dtype, "cache": cache}  # fmt: skip

        def make() -> Any:
            return UMT5TextEncoder.load(files, tcfg, cache_dir=cache)

    record.update(max_length=tcfg.max_length, template=tcfg.template, instructions=len(distinct))

    def load() -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        got = make().encode(distinct)
        return {t: (got.embeddings[i].float(), got.mask[i]) for i, t in enumerate(distinct)}

    return record, load


def _ema_compactor(checkpoint: Path, cfg: Any, preset: str | None, dtype: torch.dtype, device: str) -> torch.nn.Module:
    """The frozen EMA compactor (``compactor_ema.*``), loaded strictly on its own."""

    if not cfg.use_future:
        raise UserInputError(f"variant {cfg.variant!r} has no EMA compactor (no joint-embedding prediction); drop --z-source ema")
    raw = read_checkpoint(checkpoint)
    prefix = "compactor_ema."
    state = {k[len(prefix) :]: v for k, v in raw.tensors.items() if k.startswith(prefix)}
    if not state:
        raise UserInputError(f"{checkpoint} holds no compactor_ema.* tensors; drop --z-source ema")
    with torch.device("meta"):
        ema = Compactor(cfg)
    ema.load_state_dict(state, strict=True, assign=True)
    return ema.to(device=device, dtype=dtype).eval()


# ---- the encoder ------------------------------------------------------------------------
class CopperEncoder:
    """Copper-Policy as a :class:`~copper_probe.extractors.pipeline.BatchEncoder`."""

    needs_state = False

    def __init__(self, loaded: Any, world: Any, text: dict, cameras: list[str], opts: ExtractOptions,
                 bases: dict | None, ema: torch.nn.Module | None) -> None:  # fmt: skip

        self.policy = loaded.policy
        self.cfg = loaded.config
        self.world = world
        self._load_text = text
        self._text: dict | None = None
        self.cameras = cameras
        self.clip_frames = 2 if self.cfg.world_frames == 2 else 1
        self.opts = opts
        self.bases = bases
        self.ema = ema
        self.dtype = next(self.policy.parameters()).dtype
        self.band_mask = band_layout(self.cfg).visible_mask(opts.device).float() if self.cfg.use_world else None
        self._block_out: list[torch.Tensor] = []
        if opts.read_block is not None:
            blocks = self.policy.compactor.conditioning_read_blocks
            if opts.read_block >= len(blocks):
                raise UserInputError(f"--read-block {opts.read_block}: the compactor has read blocks 0..{len(blocks) - 1}")
            blocks[opts.read_block].register_forward_hook(lambda m, a, out: self._block_out.append(out[0]))
        self.decoder = self._mot_decoder(opts.mot_layer) if opts.mot_layer is not None else None

    def _mot_decoder(self, layer: int) -> Any:
        """The action decoder, with the chosen video block's output captured on every call.

        The video stream never attends to actions and its context is the text alone, so
        its hidden states do not depend on the state token or the start noise; one Euler
        step (seed 0) is enough to run it.
        """

        blocks = self.policy.mot.experts["video"].blocks
        if layer >= len(blocks):
            raise UserInputError(f"--mot-layer {layer}: the MoT has layers 0..{len(blocks) - 1}")
        block = blocks[layer]
        original = block.post_attention

        def capture(*args: Any, **kwargs: Any) -> torch.Tensor:
            out = original(*args, **kwargs)
            self._block_out.append(out)
            return out

        block.post_attention = capture
        return FlowActionDecoder(ActionDecoderParts.from_policy(self.policy), decoder_layout(self.cfg),
                                 FlowConfig(num_steps=1))  # fmt: skip

    def _mot_states(self, z: torch.Tensor | None, v: torch.Tensor | None, emb: torch.Tensor,
                    mask: torch.Tensor) -> torch.Tensor:  # fmt: skip
        """Hidden state [B, K + |v_t|, hidden] of the chosen MoT layer over the current tokens."""
        b = emb.shape[0]
        proprio = None
        if self.policy.context_proprio_in is not None:
            proprio = torch.zeros(b, self.cfg.proprio_dim, device=emb.device, dtype=emb.dtype)
        self._block_out.clear()
        self.decoder.sample(z, v, emb, mask, proprio, seed=0)
        return self._block_out[0]

    @property
    def text(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Instruction -> (embeddings [L, D], mask [L]); computed on first use."""
        if self._text is None:
            self._text = self._load_text()
        return self._text

    def _world_input(self, world: torch.Tensor | None) -> torch.Tensor | None:
        """World tokens as the compactor takes them: float32 under low-precision weights (as the release's
        autocast run feeds them), else in the model's dtype."""
        if world is None:
            return None
        return world.float() if self.dtype in LOW_PRECISION else world.to(self.dtype)

    def _views(self, images: dict[str, np.ndarray]) -> list[torch.Tensor]:
        sizes = [(v.height, v.width) for v in self.cfg.views]
        views = preprocess_views(images, self.cameras, sizes, self.opts.resize)  # [B, 3, h, w] each
        return [v.to(self.opts.device) for v in views]

    def encode(self, batch: FrameBatch) -> EncodedBatch:
        """z [B,K,d], v [B,L,d_v] (and f [B,N,C], f_k [B,K,C]); coords per row; attention maps per row."""

        cfg, opts = self.cfg, self.opts
        views = self._views(batch.images)
        world = None
        if cfg.use_world:
            if self.clip_frames == 2:
                prev = self._views(batch.previous or {})
                clips = [vjepa_clip(p, c) for p, c in zip(prev, views, strict=True)]  # (B, 3, 2, h, w)
            else:
                clips = [v.unsqueeze(2) for v in views]  # (B, 3, 1, h, w)
            world = self.world(clips)  # (B, N, C) float32
        emb = torch.stack([self.text[t][0] for t in batch.instructions]).to(opts.device, self.dtype)  # (B, L, D)
        mask = torch.stack([self.text[t][1] for t in batch.instructions]).to(opts.device)  # (B, L)
        want_attn = cfg.use_world and any(it.attention for it in batch.items)
        self._block_out.clear()
        enc = self.policy.encode(
            [v.to(self.dtype) for v in views] if cfg.use_vision else None,
            self._world_input(world), emb, mask, return_attn=want_attn,
        )  # fmt: skip
        reps: dict[str, torch.Tensor] = {}
        extras: dict[str, torch.Tensor] = {}
        attention: dict[str, torch.Tensor] = {}
        if cfg.use_world and "z" in opts.reps:
            z = enc.z
            if self.ema is not None:
                z, _ = self.ema(self.policy.normalize_world(self._world_input(world)), emb, mask)
            elif opts.read_block is not None:
                z = self._block_out[-1]
            z = z.float()
            if self.bases is not None:
                z = apply_surgery(z.double(), self.bases, opts.surgery_mode, opts.surgery_rank).float()
            reps["z"] = z
        if cfg.use_vision and "v" in opts.reps:
            reps["v"] = enc.v.float()
        if self.decoder is not None:
            k = cfg.num_queries
            states = self._mot_states(reps["z"].to(self.dtype) if "z" in reps else enc.z, enc.v, emb, mask).float()
            if cfg.use_world and "z" in opts.reps:
                reps["z"] = states[:, :k]
            if cfg.use_vision and "v" in opts.reps:
                reps["v"] = states[:, k:]
        if world is not None and "f" in opts.reps:
            reps["f"] = world
        if world is not None and "f_k" in opts.reps:
            weights = self.band_mask / self.band_mask.sum(dim=1, keepdim=True)  # (K, N): mean over each band
            reps["f_k"] = torch.einsum("kn,bnc->bkc", weights, world)
        if enc.coords is not None:
            extras["coords"] = enc.coords.float()
        if want_attn and enc.attn is not None:
            attention["attn_z"] = enc.attn.to(torch.float16)
        if cfg.use_vision and any(it.attention for it in batch.items):
            q = torch.nn.functional.normalize(enc.v.float(), dim=-1)  # (B, L, d_v)
            k = torch.nn.functional.normalize(enc.source_keys.float(), dim=-1)  # (B, N, d_v)
            attention["mv"] = torch.softmax(q @ k.transpose(1, 2) / MV_TAU, dim=-1).mean(dim=1)  # (B, N)
        return EncodedBatch(reps=reps, extras=extras, attention=attention)


# ---- the command's work ---------------------------------------------------------------------
def _dataset_record(ds: Any) -> dict[str, Any]:
    info = Path(ds.root) / "meta" / "info.json"
    return {"path": str(ds.root), "info_sha256": file_sha256(info), "files_sha256": dataset_files_sha256(ds.root),
            "fps": ds.fps, "episodes_total": len(ds.episodes)}  # fmt: skip


VIDEO_HASH_SPAN = 1 << 20  # bytes hashed at each end of a video file


def dataset_files_sha256(root: str | os.PathLike[str]) -> str:
    """What the exported numbers depend on, as one SHA-256 (the export cache and resume key on it).

    Over the sorted relative paths of every file under ``meta/``, ``data/`` and ``videos/``:
    the path and size of each, the full content of every file under ``meta/`` and ``data/``
    (the parquet tables hold states, actions, indices and PNG frames), and for videos the
    first and last MiB (container headers, the index and the first and last frames'
    packets). Not covered: a re-encoded video of exactly the same size whose first and
    last MiB are unchanged; modification times are left out so a copy of a dataset keeps
    its identity.
    """
    h = hashlib.sha256()
    base = Path(root)
    for top in ("meta", "data", "videos"):
        folder = base / top
        if not folder.is_dir():
            continue
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            size = path.stat().st_size
            h.update(f"{path.relative_to(base).as_posix()}\0{size}\0".encode())
            with open(path, "rb") as fh:
                if top != "videos" or size <= 2 * VIDEO_HASH_SPAN:
                    for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                        h.update(block)
                else:
                    h.update(fh.read(VIDEO_HASH_SPAN))
                    fh.seek(size - VIDEO_HASH_SPAN)
                    h.update(fh.read(VIDEO_HASH_SPAN))
    return h.hexdigest()


def _layout(cfg: Any, cameras: list[list[str]], opts: ExtractOptions) -> dict[str, Any]:
    return {
        "views": [{"key": v.key, "height": v.height, "width": v.width, "grid": list(g), "origin": list(o),
                   "patch_offset": off} for v, g, o, off in zip(cfg.views, cfg.grids, cfg.view_origins,
                                                               cfg.view_patch_offsets, strict=True)],  # fmt: skip
        "camera_keys": cameras,
        "world_patch_size": cfg.image_patch_size,
        "dino_patch_size": cfg.dino.patch_size,
        "dino_image_sizes": [list(s) for s in cfg.dino_image_sizes],
        "dino_grids": [list(g) for g in cfg.grids],
        "canvas": list(cfg.canvas),
        "view_layout": cfg.view_layout,
        "K": cfg.num_queries,
        "N": cfg.num_patches,
        "v_tokens": cfg.num_current_tokens,
        "resize": opts.resize,
        "extras": dict(EXTRA_KEYS),
    }


def check_output_outside(out: Path, inputs: Sequence[Path]) -> None:
    """Refuse an output folder that is, or lies inside, one of the inputs (a dataset, a checkpoint folder).

    Raises:
        UserInputError: naming the input and how to fix it.
    """
    target = out.resolve()
    for given in inputs:
        root = given.resolve()
        if root.is_dir() and (target == root or root in target.parents):
            raise UserInputError(
                f"--out {out} lies inside the input {given}; an export written there would change the input it "
                "reads: choose a folder outside it"
            )


def extract_checkpoint(checkpoint: str | os.PathLike[str], datasets: Sequence[str | os.PathLike[str]],
                       out: str | os.PathLike[str] | None, opts: ExtractOptions = ExtractOptions(), *,
                       overwrite: bool = False, ranks: Ranks | None = None, on_shard: Any = None,
                       content_hash: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Extract ``checkpoint`` on ``datasets`` into the export directory ``out``.

    Args:
        out: the export directory; None: the cache folder of this checkpoint and these
            settings (``copper_probe.extractors.cache.export_cache_dir``), reused when complete.

    Returns:
        The run summary of ``run_extraction`` plus ``out`` and ``fingerprint``.

    Raises:
        UserInputError: any bad input (cameras, sizes, encoders, output folder, ...).
    """

    if not datasets:
        raise UserInputError("extraction needs at least one --dataset DS (a LeRobot dataset root)")
    ckpt = Path(checkpoint)
    if out is not None:
        check_output_outside(Path(out), [Path(d) for d in datasets] + [ckpt])
    loaded = load_policy(ckpt, task="extract" if opts.mot_layer is None else "act", preset=opts.preset,
                         dtype=opts.torch_dtype)  # fmt: skip
    loaded.policy.to(opts.device)
    dtype = next(loaded.policy.parameters()).dtype
    cfg = loaded.config
    roots = [Path(d).resolve() for d in datasets]
    repeated = sorted({str(r) for r in roots if roots.count(r) > 1})
    if repeated:
        raise UserInputError(f"--dataset {repeated[0]} is given twice; name each dataset once")
    opened = [open_dataset(d) for d in datasets]
    cameras = []
    for ds in opened:
        keys = map_views(cfg, ds, opts.cameras)
        check_sizes(cfg, ds, keys, opts.resize)
        cameras.append(keys)
    if any(c != cameras[0] for c in cameras[1:]):
        raise UserInputError(f"the datasets name their cameras differently ({cameras}); extract them one at a time")
    reps = tuple(r for r in opts.reps if (r != "z" or cfg.use_world) and (r != "v" or cfg.use_vision)
                 and (r not in ("f", "f_k") or cfg.use_world))  # fmt: skip
    if not reps:
        raise UserInputError(f"variant {cfg.variant!r} has none of --reps {','.join(opts.reps)}")
    opts = dataclasses.replace(opts, reps=reps)
    plans, selections = plan_datasets(opened, cfg.action_horizon, opts.sampling)
    bases = None
    surgery_record = None
    if opts.surgery is not None:
        if not cfg.use_world:
            raise UserInputError(f"--surgery edits z, which variant {cfg.variant!r} does not have")
        bases = {k: v.to(opts.device) for k, v in load_bases(opts.surgery).items()}
        if bases["mean"].shape[0] != cfg.compact_dim:
            raise UserInputError(
                f"surgery bases {opts.surgery} are {bases['mean'].shape[0]} wide; z has {cfg.compact_dim} channels"
            )
        surgery_record = {"path": str(opts.surgery), "sha256": file_sha256(opts.surgery), "mode": opts.surgery_mode,
                          "rank": opts.surgery_rank, "applied_to": "z, channel axis, before every diagnostic"}  # fmt: skip
        if opts.surgery_rank > bases[f"{opts.surgery_mode}_basis"].shape[1]:
            raise UserInputError(
                f"--surgery-rank {opts.surgery_rank} exceeds the bases' rank {bases['nuisance_basis'].shape[1]}"
            )
    world, world_record = (_world_encoder(cfg, opts, ckpt, dtype) if cfg.use_world else (None, None))
    text_record, load_text = _text_source(cfg, opts, ckpt, [p.instruction for p in plans])
    ema = _ema_compactor(ckpt, cfg, opts.preset, dtype, opts.device) if opts.z_source == "ema" else None
    encoder = CopperEncoder(loaded, world, load_text, cameras[0], opts, bases, ema)
    names = tuple(opts.perturbations) if opts.perturbations is not None else PERTURBATION_NAMES
    strengths = PerturbationStrengths()
    content = content_hash or cached_checkpoint_hash(ckpt, opts.preset)
    variant = opts.variant or cfg.variant
    if opts.z_source == "ema":
        z_what = "EMA compactor output z~ (prediction target space)"
    elif opts.read_block is not None:
        z_what = f"output of read block {opts.read_block} (before norm_output)"
    elif opts.mot_layer is not None:
        z_what = f"MoT video-stream hidden state after layer {opts.mot_layer} at the z slots (v: at the v slots)"
    else:
        z_what = "online compactor output z_t after norm_output"
    fingerprint = {
        "checkpoint": {"content_hash": content, "preset": cfg.preset, "variant": cfg.variant},
        "datasets": [_dataset_record(ds) for ds in opened],
        "sampling": opts.sampling.record(),
        "horizon": cfg.action_horizon,
        "perturbations": {"names": list(names), "strengths": dataclasses.asdict(strengths), "noise_seed": opts.noise_seed},
        "reps": list(reps),
        "z": z_what,
        "world_encoder": world_record,
        "text": {k: v for k, v in text_record.items() if k != "cache"},
        "dtype": str(dtype).replace("torch.", ""),
        "device": torch.device(opts.device).type,
        "batch_size": opts.batch_size,
        "episodes_per_shard": opts.episodes_per_shard,
        "resize": opts.resize,
        "cameras": cameras,
        "surgery": surgery_record,
        "variant": variant,
    }
    fp = fingerprint_hash(fingerprint)
    provenance = {
        "checkpoint": {"path": portable_path(ckpt), "content_hash": content, "preset": cfg.preset, "variant": cfg.variant,
                       "untrained": cfg.untrained, "init_seed": cfg.init_seed,
                       "step": loaded.step if isinstance(loaded.step, (int, float, str, type(None))) else str(loaded.step),
                       "format": loaded.format},  # fmt: skip
        "dataset": [{**_dataset_record(ds), "selection": sel} for ds, sel in zip(opened, selections, strict=True)],
        "extraction": {**fingerprint, "fingerprint": fp},
        "layout": _layout(cfg, cameras[0], opts),
        "episodes": [p.record() for p in plans],
        "readings": {
            "episode_ids": "global id = dataset index * 1000000 + the dataset's episode index (task ids alike)",
            "sampled_frames": "frames_per_episode evenly spaced recorded frames with a next recorded frame and a full action chunk",
            "perturbations": "applied to every view of the frame as stored, before resizing; both frames of a clip alike",
            "action_padding": "rows whose chunk runs past the episode end repeat its last action (extra.action_is_pad)",
            "world_encoder": world_record["kind"] if world_record else None,
        },
    }
    job = ExtractionJob(
        datasets=opened, groups=shard_groups(plans, opts.episodes_per_shard), horizon=cfg.action_horizon,
        perturbations=names, strengths=strengths, noise_seed=opts.noise_seed, batch_size=opts.batch_size,
        variant=variant, provenance=provenance, fingerprint=fingerprint,
    )  # fmt: skip
    if out is None:
        out = export_cache_dir(content, fp)
    summary = run_extraction(out, job, encoder, overwrite=overwrite, ranks=ranks, on_shard=on_shard)
    return {**summary, "out": str(out), "fingerprint": fp, "rows_planned": sum(len(p.frames) for p in plans)}
