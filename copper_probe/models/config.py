"""Frozen configs of the bundled Copper-Policy model and its presets.

Every size that follows from another (patch grids, K, |v_t|, N_f, the canvas, the
view origins, the token budget) is a property computed from the fields, never a
field: a preset cannot contradict itself. REFERENCE.md sections 2 and 3 give the
released values.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from copper_probe.errors import UserInputError

# The variants of the paper (PROTOCOL.md section 8) and the modules each one keeps:
# (world input + compactor, joint-embedding prediction of future z, current-frame v).
VARIANT_FLAGS: dict[str, tuple[bool, bool, bool]] = {
    "full": (True, True, True),
    "no_future": (True, False, True),
    "no_vision": (True, True, False),
    "no_future_no_vision": (True, False, False),
    "no_world": (False, False, True),
}
VIEW_LAYOUTS = ("horizontal", "tshape")
# Limits on the sizes an (untrusted) config may ask for, checked before anything is built.
DEFAULT_SIZE_LIMIT = 65_536
SIZE_LIMITS: dict[str, int] = {"num_layers": 256, "compact_depth": 256, "num_heads": 1024, "compact_heads": 1024,
                               "text_max_tokens": 4096, "sampler_tokens": 4096, "future_blocks": 1024,
                               "action_per_frame": 1024, "future_pool_size": 1024, "world_frames": 64,
                               "flow_steps": 10_000, "compact_mlp_ratio": 64, "band_rows": 1024, "band_cols": 1024,
                               "action_dim": 4096, "proprio_dim": 4096, "image_patch_size": 1024}  # fmt: skip
MAX_VIEW_SIDE = 8192
MAX_VIEWS = 16
MAX_PATCHES = 65_536
WORLD_ENCODERS = ("vjepa2_1", "pixels", "module")
_RELEASED_LAYOUTS = {"horizontal": "horizontal", "robotwin_tshape": "tshape"}


def _shown(value: Any) -> str:
    return f"{type(value).__name__} {str(value)[:40]!r}"


_TYPE_CHECKS: dict[str, Any] = {
    "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= 1e300,
    "bool": lambda v: isinstance(v, bool),
    "str": lambda v: isinstance(v, str),
}


def check_field_types(cls: type, data: Any, where: str) -> None:
    """Each field of a config read from JSON has its declared type (int, float, bool, str, optional, nested object).

    JSON gives no types beyond these; a value of another type (a list where a width belongs,
    ``true`` for a count) is refused here by name, before anything is built from it.
    """
    if not isinstance(data, Mapping):
        raise UserInputError(f"{where}: expected an object, got {_shown(data)}")
    fields = {f.name: f.type for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise UserInputError(f"{where} has unknown fields {unknown}; expected only {', '.join(sorted(fields))}")
    for name, value in data.items():
        kinds = [k.strip() for k in str(fields[name]).split("|")]
        if value is None and "None" in kinds:
            continue
        checks = [_TYPE_CHECKS[k] for k in kinds if k in _TYPE_CHECKS]
        if not checks:
            continue  # nested objects (views, dino) are checked by their own class
        if not any(check(value) for check in checks):
            raise UserInputError(
                f"{where} field {name!r}: expected {' or '.join(kinds)}, got {_shown(value)}; fix the config"
            )


def _floats_as_floats(cls: type, data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with the integers JSON gives for float fields (``"eps": 0``) made floats."""
    floats = {f.name for f in dataclasses.fields(cls) if str(f.type).split("|")[0].strip() == "float"}
    return {k: float(v) if k in floats and isinstance(v, int) and not isinstance(v, bool) else v for k, v in data.items()}


@dataclass(frozen=True)
class ViewSpec:
    """One camera of the model, in the model's camera order."""

    key: str  # dataset camera key, e.g. "observation.images.cam_high"
    height: int  # model input height in pixels (multiple of the world patch size)
    width: int  # model input width in pixels (multiple of the world patch size)

    def __post_init__(self) -> None:
        if not self.key:
            raise UserInputError("ViewSpec.key is empty; give the dataset's camera key")
        if self.height <= 0 or self.width <= 0:
            raise UserInputError(f"ViewSpec {self.key!r}: size {self.height}x{self.width} must be positive")


@dataclass(frozen=True)
class DinoConfig:
    """The current-frame DINOv2-with-registers encoder (transformers' config fields)."""

    hidden_size: int = 1024  # token width
    num_layers: int = 24  # transformer layers
    num_heads: int = 16  # attention heads
    patch_size: int = 14  # pixels per patch side
    num_registers: int = 4  # register tokens dropped with CLS from the output
    image_size: int = 518  # pretraining size: fixes the position-embedding table (37^2 + 1)
    mlp_ratio: int = 4  # MLP width / hidden_size
    layer_norm_eps: float = 1e-6  # LayerNorm epsilon of the released encoder

    def __post_init__(self) -> None:
        limits = {"hidden_size": 65_536, "num_layers": 256, "num_heads": 1024, "patch_size": 1024, "image_size": 8192,
                  "mlp_ratio": 64}  # fmt: skip
        for name, limit in limits.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= limit:
                raise UserInputError(f"DinoConfig.{name}={value!r} must be an integer from 1 to {limit}")
        if not isinstance(self.num_registers, int) or not 0 <= self.num_registers <= 1024:
            raise UserInputError(f"DinoConfig.num_registers={self.num_registers!r} must be an integer from 0 to 1024")
        if self.hidden_size % self.num_heads:
            raise UserInputError(
                f"DinoConfig.hidden_size={self.hidden_size} is not divisible by num_heads={self.num_heads}"
            )
        if self.num_registers < 0:
            raise UserInputError(f"DinoConfig.num_registers={self.num_registers} must be >= 0")


@dataclass(frozen=True)
class PolicyConfig:
    """A Copper-Policy model: layout, widths, depths and variant."""

    preset: str  # preset this config was built from ("libero", "tiny-robotwin", ...)
    views: tuple[ViewSpec, ...]  # cameras in model order
    view_layout: str  # "horizontal" (views side by side) or "tshape" (view 0 above the rest)
    action_dim: int  # A: action channels
    proprio_dim: int  # P: proprio (state) channels
    action_per_frame: int  # actions per future block
    future_blocks: int  # future blocks; horizon = action_per_frame * future_blocks
    future_pool_size: int  # future blocks pooled into one predicted z step
    future_semantic_steps: int | None  # N_f when given explicitly (RoboTwin), else blocks / pool
    text_max_tokens: int  # L: padded prompt length
    sampler_tokens: int  # grid-sampler tokens per view (per-view layout) or in total (canvas)
    sampler_global_canvas: bool  # sample from one stitched canvas (RoboTwin) or per view (LIBERO)
    world_frames: int  # frames per world-encoder clip (2 for LIBERO, 1 for RoboTwin)
    variant: str = "full"  # one of VARIANT_FLAGS or a user's own name (then flags are used as given)
    use_world: bool = True  # world input + compactor present (False only for "no_world")
    use_future: bool = True  # joint-embedding prediction heads and the EMA compactor present
    use_vision: bool = True  # current-frame DINO + grid sampler present
    world_encoder: str = "vjepa2_1"  # source S: "vjepa2_1" (released), "pixels" or "module" (WorldEncoderConfig.kind)
    world_dim: int = 1024  # width of the world-encoder tokens (teacher_dim)
    image_patch_size: int = 16  # world-encoder patch size; fixes the compactor grid
    world_position_dims: int = 0  # pixels world source: channels of its fixed 2-D position code (0: none)
    world_pixel_pool: int = 0  # pixels world source: side of the pixel cells each patch is pooled to (0: orthogonal)
    text_dim: int = 4096  # width of the text embeddings (umT5-XXL)
    hidden_dim: int = 1280  # MoT width, also d_v
    num_layers: int = 30  # MoT depth
    num_heads: int = 10  # MoT heads
    head_dim: int = 128  # MoT head width
    video_ffn_dim: int = 5973  # video-expert FFN width (int(1280 * 14336 / 3072))
    action_ffn_dim: int = 5120  # action-expert FFN width
    eps: float = 1e-6  # epsilon of every LayerNorm / RMSNorm
    compact_dim: int = 384  # d: width of z_t
    compact_depth: int = 4  # read blocks (and legacy Perceiver layers)
    compact_heads: int = 6  # compactor heads
    compact_head_dim: int = 64  # compactor head width
    compact_mlp_ratio: int = 4  # compactor FFN width / compact_dim
    compact_comparator_dim: int | None = None  # key-MLP width; None: the release's max(4d, 1536)
    band_rows: int = 2  # patch rows one H query reads
    band_cols: int = 2  # patch columns one V query reads
    sampler_coord_hidden: int = 512  # coordinate-head hidden width
    sampler_coord_embed_hidden: int = 256  # coordinate-encoder hidden width
    dino: DinoConfig = field(default_factory=DinoConfig)  # current-frame encoder
    dino_batched_views: bool = False  # run all views as one DINO batch (LIBERO; equal sizes only)
    dino_spatial_mean_dim: int = 0  # length of the _dino_spatial_mean buffer (0: no normalisation)
    flow_steps: int = 10  # Euler steps of the action decoder
    untrained: bool = False  # True for random-init checkpoints written by `copper-probe init`
    init_seed: int | None = None  # seed of that random init (None for trained checkpoints)
    dataset_path: str | None = None  # the dataset this checkpoint was sized for (init --dataset) or trained on

    def __post_init__(self) -> None:
        if not self.views:
            raise UserInputError("PolicyConfig.views is empty; a policy needs at least one camera")
        if len({v.key for v in self.views}) != len(self.views):
            raise UserInputError(f"PolicyConfig.views has duplicate camera keys: {[v.key for v in self.views]}")
        if self.view_layout not in VIEW_LAYOUTS:
            raise UserInputError(f"PolicyConfig.view_layout={self.view_layout!r}; expected one of {VIEW_LAYOUTS}")
        if self.world_encoder not in WORLD_ENCODERS:
            raise UserInputError(f"PolicyConfig.world_encoder={self.world_encoder!r}; expected one of {WORLD_ENCODERS}")
        if self.variant in VARIANT_FLAGS and VARIANT_FLAGS[self.variant] != (
            self.use_world,
            self.use_future,
            self.use_vision,
        ):
            raise UserInputError(
                f"PolicyConfig.variant={self.variant!r} needs (use_world, use_future, use_vision)="
                f"{VARIANT_FLAGS[self.variant]}, got {(self.use_world, self.use_future, self.use_vision)}; "
                "build it with with_variant()"
            )
        if self.use_future and not self.use_world:
            raise UserInputError("PolicyConfig.use_future=True needs use_world=True: future z comes from the compactor")
        if not (self.use_world or self.use_vision):
            raise UserInputError("PolicyConfig: use_world and use_vision are both False; the policy would see nothing")
        positive = (
            "action_dim", "proprio_dim", "action_per_frame", "future_blocks", "future_pool_size",
            "text_max_tokens", "sampler_tokens", "world_frames", "world_dim", "image_patch_size", "text_dim",
            "hidden_dim", "num_layers", "num_heads", "head_dim", "video_ffn_dim", "action_ffn_dim",
            "compact_dim", "compact_depth", "compact_heads", "compact_head_dim", "compact_mlp_ratio",
            "band_rows", "band_cols", "sampler_coord_hidden", "sampler_coord_embed_hidden", "flow_steps",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise UserInputError(f"PolicyConfig.{name}={value!r} must be a positive integer")
            # An untrusted config must not make the toolkit build something absurd: sizes are
            # bounded far above the released models (widths 4096, 30 layers, 256 x 320 views).
            if value > SIZE_LIMITS.get(name, DEFAULT_SIZE_LIMIT):
                raise UserInputError(
                    f"PolicyConfig.{name}={value} exceeds the limit {SIZE_LIMITS.get(name, DEFAULT_SIZE_LIMIT)}; "
                    "this is not a model the toolkit can build (check the config)"
                )
        for v in self.views:
            if not all(isinstance(x, int) and not isinstance(x, bool) and 0 < x <= MAX_VIEW_SIDE for x in (v.height, v.width)):
                raise UserInputError(
                    f"PolicyConfig: view {v.key!r} is {v.height!r}x{v.width!r}; sides must be integers from 1 to "
                    f"{MAX_VIEW_SIDE} pixels"
                )
        patches = sum((v.height // self.image_patch_size) * (v.width // self.image_patch_size) for v in self.views)
        if patches > MAX_PATCHES or len(self.views) > MAX_VIEWS:
            raise UserInputError(
                f"PolicyConfig: {len(self.views)} views with {patches} patches in all exceed the limits "
                f"({MAX_VIEWS} views, {MAX_PATCHES} patches); check the config's image sizes"
            )
        if self.compact_heads * self.compact_head_dim != self.compact_dim:
            raise UserInputError(
                f"PolicyConfig: compact_heads*compact_head_dim={self.compact_heads * self.compact_head_dim} "
                f"must equal compact_dim={self.compact_dim}"
            )
        if self.compact_comparator_dim is not None and (
            isinstance(self.compact_comparator_dim, bool) or not isinstance(self.compact_comparator_dim, int)
            or self.compact_comparator_dim <= 0
        ):
            raise UserInputError(f"PolicyConfig.compact_comparator_dim={self.compact_comparator_dim!r} must be a positive int")
        for v in self.views:
            if v.height % self.image_patch_size or v.width % self.image_patch_size:
                raise UserInputError(
                    f"PolicyConfig: view {v.key!r} is {v.height}x{v.width}, not a multiple of "
                    f"image_patch_size={self.image_patch_size}; resize the view to a multiple"
                )
        if self.future_blocks % self.future_pool_size and self.future_semantic_steps is None:
            raise UserInputError(
                f"PolicyConfig: future_blocks={self.future_blocks} is not divisible by "
                f"future_pool_size={self.future_pool_size}; set future_semantic_steps"
            )
        if self.future_semantic_steps is not None and self.future_semantic_steps <= 0:
            raise UserInputError(f"PolicyConfig.future_semantic_steps={self.future_semantic_steps} must be positive")
        if self.view_layout == "tshape" and len(self.views) < 2:
            raise UserInputError("PolicyConfig: the tshape layout needs at least two views")
        if self.dino_batched_views and len({self.grids[i] for i in range(len(self.views))}) != 1:
            raise UserInputError("PolicyConfig.dino_batched_views=True needs every view to have the same grid")
        if self.init_seed is not None and not self.untrained:
            raise UserInputError("PolicyConfig.init_seed is set on a checkpoint not marked untrained; drop one of them")
        pool = self.world_pixel_pool
        if isinstance(pool, bool) or not isinstance(pool, int) or pool < 0:
            raise UserInputError(f"PolicyConfig.world_pixel_pool={pool!r} must be an integer >= 0")
        if pool:
            expected = 3 * (self.image_patch_size // pool) ** 2 + self.world_position_dims
            if self.world_encoder != "pixels" or self.image_patch_size % pool or self.world_dim != expected:
                raise UserInputError(
                    f"PolicyConfig.world_pixel_pool={pool} needs world_encoder='pixels', a pool dividing "
                    f"image_patch_size={self.image_patch_size} and world_dim = 3·(patch/pool)² + position dims "
                    f"= {expected}, got world_encoder={self.world_encoder!r}, world_dim={self.world_dim}"
                )
        if self.dino_spatial_mean_dim not in (0, self.world_dim):
            raise UserInputError(
                f"PolicyConfig.dino_spatial_mean_dim={self.dino_spatial_mean_dim} must be 0 or "
                f"world_dim={self.world_dim}"
            )

    # ---- derived sizes -------------------------------------------------------------
    @property
    def num_views(self) -> int:
        """V: number of cameras."""
        return len(self.views)

    @property
    def grids(self) -> tuple[tuple[int, int], ...]:
        """World patch grid (gh, gw) = (H / p, W / p) per view."""
        p = self.image_patch_size
        return tuple((v.height // p, v.width // p) for v in self.views)

    @property
    def view_patch_offsets(self) -> tuple[int, ...]:
        """Index of each view's first patch in the concatenated source sequence."""
        offsets, cursor = [], 0
        for gh, gw in self.grids:
            offsets.append(cursor)
            cursor += gh * gw
        return tuple(offsets)

    @property
    def num_patches(self) -> int:
        """N: world tokens over all views (equal to the DINO patches after resizing)."""
        return sum(gh * gw for gh, gw in self.grids)

    @property
    def band_slots(self) -> tuple[tuple[int, int], ...]:
        """(H slots, V slots) per view: ceil(gh / band_rows), ceil(gw / band_cols)."""
        return tuple((math.ceil(gh / self.band_rows), math.ceil(gw / self.band_cols)) for gh, gw in self.grids)

    @property
    def num_queries(self) -> int:
        """K: compact tokens in z_t (0 without world input)."""
        if not self.use_world:
            return 0
        return sum(h + v for h, v in self.band_slots)

    @property
    def num_current_tokens(self) -> int:
        """|v_t|: grid-sampler tokens (0 without current-frame vision)."""
        if not self.use_vision:
            return 0
        return self.sampler_tokens if self.sampler_global_canvas else self.sampler_tokens * self.num_views

    @property
    def action_horizon(self) -> int:
        """Actions predicted per request."""
        return self.action_per_frame * self.future_blocks

    @property
    def num_future_steps(self) -> int:
        """N_f: predicted future z steps (0 without joint-embedding prediction)."""
        if not self.use_future:
            return 0
        if self.future_semantic_steps is not None:
            return self.future_semantic_steps
        return self.future_blocks // self.future_pool_size

    @property
    def token_budget(self) -> int:
        """Tokens in the MoT: current (K + |v_t|) + N_f * K future + the action horizon."""
        current = self.num_queries + self.num_current_tokens
        return current + self.num_future_steps * self.num_queries + self.action_horizon

    @property
    def canvas(self) -> tuple[int, int]:
        """(rows, cols) of the virtual canvas on which views are placed, in patches."""
        grids = self.grids
        if self.view_layout == "horizontal":
            return max(h for h, _ in grids), sum(w for _, w in grids)
        top_h, top_w = grids[0]
        return top_h + max(h for h, _ in grids[1:]), max(top_w, sum(w for _, w in grids[1:]))

    @property
    def view_origins(self) -> tuple[tuple[int, int], ...]:
        """(row, col) of each view's top-left patch on the canvas."""
        grids = self.grids
        if self.view_layout == "horizontal":
            return tuple((0, sum(w for _, w in grids[:i])) for i in range(len(grids)))
        _, canvas_w = self.canvas
        top_h, top_w = grids[0]
        origins = [(0, (canvas_w - top_w) // 2)]
        origins += [(top_h, sum(w for _, w in grids[1:i])) for i in range(1, len(grids))]
        return tuple(origins)

    @property
    def dino_image_sizes(self) -> tuple[tuple[int, int], ...]:
        """(H, W) each view is resized to for DINO, so its patch grid equals the world grid."""
        p = self.dino.patch_size
        return tuple((gh * p, gw * p) for gh, gw in self.grids)

    @property
    def instruction_template(self) -> str:
        """The released prompt template."""
        return "A video recorded from a robot's point of view executing the following instruction: {task}"

    # ---- (de)serialisation --------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; ``PolicyConfig.from_dict`` inverts it exactly."""
        out = dataclasses.asdict(self)
        out["views"] = [dataclasses.asdict(v) for v in self.views]
        # Fields at their release default are left out, so configs written before they existed stay as they were.
        if out["compact_comparator_dim"] is None:
            del out["compact_comparator_dim"]
        if out["world_position_dims"] == 0:
            del out["world_position_dims"]
        if out["world_pixel_pool"] == 0:
            del out["world_pixel_pool"]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        """Build from ``to_dict`` output; unknown keys are an error (a typo must not pass)."""
        if not isinstance(data, Mapping):
            raise UserInputError(f"model config: expected an object of PolicyConfig fields, got {_shown(data)}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise UserInputError(
                f"model config has unknown fields {unknown}; expected only fields of PolicyConfig "
                f"({', '.join(sorted(names))}); remove or rename them"
            )
        check_field_types(cls, data, "model config")
        views = data.get("views", ())
        if not isinstance(views, (list, tuple)) or not all(isinstance(v, Mapping) for v in views):
            raise UserInputError(f"model config field 'views': expected a list of view objects, got {_shown(views)}")
        for i, view in enumerate(views):
            check_field_types(ViewSpec, view, f"model config views[{i}]")
        if "dino" in data:
            check_field_types(DinoConfig, data["dino"], "model config dino")
        kwargs = _floats_as_floats(cls, data)
        try:
            kwargs["views"] = tuple(ViewSpec(**v) for v in views)
            if isinstance(kwargs.get("dino"), Mapping):
                kwargs["dino"] = DinoConfig(**_floats_as_floats(DinoConfig, kwargs["dino"]))
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise UserInputError(f"model config is invalid: {exc}") from None

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with ``changes`` applied (and validated)."""
        return dataclasses.replace(self, **changes)

    def with_variant(self, variant: str) -> PolicyConfig:
        """The same model as one of the paper's ablation variants."""
        if variant not in VARIANT_FLAGS:
            raise UserInputError(
                f"unknown variant {variant!r}; expected one of {sorted(VARIANT_FLAGS)}"
            )
        use_world, use_future, use_vision = VARIANT_FLAGS[variant]
        return self.replace(variant=variant, use_world=use_world, use_future=use_future, use_vision=use_vision)


# ---- presets -------------------------------------------------------------------------
def _libero() -> PolicyConfig:
    return PolicyConfig(
        preset="libero",
        views=(ViewSpec("observation.images.image", 224, 224), ViewSpec("observation.images.wrist_image", 224, 224)),
        view_layout="horizontal",
        action_dim=7,
        proprio_dim=8,
        action_per_frame=2,
        future_blocks=16,
        future_pool_size=2,
        future_semantic_steps=None,
        text_max_tokens=64,
        sampler_tokens=16,
        sampler_global_canvas=False,
        world_frames=2,
        dino_batched_views=True,
    )


def _robotwin(preset: str = "robotwin", keys: Sequence[str] = ("cam_high", "cam_left_wrist", "cam_right_wrist"),
              flow_steps: int = 10) -> PolicyConfig:  # fmt: skip
    sizes = ((256, 320), (128, 160), (128, 160))
    return PolicyConfig(
        preset=preset,
        views=tuple(ViewSpec(f"observation.images.{k}", h, w) for k, (h, w) in zip(keys, sizes, strict=True)),
        view_layout="tshape",
        action_dim=14,
        proprio_dim=14,
        action_per_frame=8,
        future_blocks=4,
        future_pool_size=1,
        future_semantic_steps=4,
        text_max_tokens=128,
        sampler_tokens=32,
        sampler_global_canvas=True,
        world_frames=1,
        flow_steps=flow_steps,
    )


# Small widths and depths that run on a laptop CPU in well under a second per frame.
_TINY_WIDTHS: dict[str, Any] = {
    "world_dim": 32,
    "text_dim": 24,
    "hidden_dim": 32,
    "num_layers": 2,
    "num_heads": 2,
    "head_dim": 16,
    "video_ffn_dim": 48,
    "action_ffn_dim": 40,
    "compact_dim": 16,
    "compact_depth": 2,
    "compact_heads": 2,
    "compact_head_dim": 8,
    "compact_mlp_ratio": 2,
    "sampler_coord_hidden": 16,
    "sampler_coord_embed_hidden": 8,
    "dino": DinoConfig(hidden_size=16, num_layers=2, num_heads=2, patch_size=14, num_registers=4, image_size=56),
}


def tiny_preset(
    kind: str,
    cameras: Sequence[tuple[str, int, int]] | None = None,
    action_dim: int | None = None,
    proprio_dim: int | None = None,
) -> PolicyConfig:
    """A small model with the structure of ``kind`` ("libero" or "robotwin").

    Args:
        kind: which released structure to copy.
        cameras: (camera key, height, width) per view, e.g. from a dataset's metadata;
            sizes must be multiples of 16. Default: small built-in views.
        action_dim, proprio_dim: the dataset's action and state sizes.
    """
    if kind == "libero":
        base = _libero()
        default_cams = (("observation.images.image", 64, 64), ("observation.images.wrist_image", 64, 64))
        tokens = 4
    elif kind == "robotwin":
        base = _robotwin()
        default_cams = (
            ("observation.images.cam_high", 64, 64),
            ("observation.images.cam_left_wrist", 32, 32),
            ("observation.images.cam_right_wrist", 32, 32),
        )
        tokens = 8
    else:
        raise UserInputError(f"tiny preset kind {kind!r} is unknown; expected 'libero' or 'robotwin'")
    cams = tuple(cameras) if cameras is not None else default_cams
    if kind == "robotwin" and len(cams) < 2:
        raise UserInputError(f"a tiny-robotwin model needs at least 2 cameras (T layout), got {len(cams)}")
    for key, h, w in cams:
        if h % 16 or w % 16 or h <= 0 or w <= 0:
            raise UserInputError(
                f"camera {key!r} is {h}x{w}; tiny presets need sizes that are positive multiples of 16 "
                "(resize the frames, e.g. to the nearest multiple)"
            )
    views = tuple(ViewSpec(k, int(h), int(w)) for k, h, w in cams)
    batched = kind == "libero" and len({(v.height, v.width) for v in views}) == 1
    try:
        return base.replace(
            preset=f"tiny-{kind}",
            views=views,
            action_dim=int(action_dim if action_dim is not None else base.action_dim),
            proprio_dim=int(proprio_dim if proprio_dim is not None else base.proprio_dim),
            text_max_tokens=8,
            sampler_tokens=tokens,
            dino_batched_views=batched,
            **_TINY_WIDTHS,
        )
    except ValueError as exc:
        raise UserInputError(f"cannot build a tiny-{kind} model: {exc}") from None


PRESETS = ("libero", "robotwin", "realrobot", "tiny-libero", "tiny-robotwin")


def get_preset(name: str) -> PolicyConfig:
    """The released (or tiny) preset ``name``; see ``PRESETS``."""
    if name == "libero":
        return _libero()
    if name == "robotwin":
        return _robotwin()
    if name == "realrobot":
        return _robotwin("realrobot", ("front", "right", "left"), flow_steps=20)
    if name == "tiny-libero":
        return tiny_preset("libero")
    if name == "tiny-robotwin":
        return tiny_preset("robotwin")
    raise UserInputError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")


# ---- the released payload's config ------------------------------------------------
def _released_views(cfg: PolicyConfig, merged: Mapping[str, Any]) -> tuple[ViewSpec, ...]:
    keys = merged.get("obs_cam_keys")
    sizes = merged.get("per_view_image_sizes")
    keys = list(keys) if keys is not None else [v.key for v in cfg.views]
    sizes = [tuple(s) for s in sizes] if sizes is not None else [(v.height, v.width) for v in cfg.views]
    if len(keys) != len(sizes):
        raise UserInputError(
            f"checkpoint config lists {len(keys)} camera keys but {len(sizes)} image sizes; "
            "they must pair up (obs_cam_keys / per_view_image_sizes)"
        )
    return tuple(ViewSpec(str(k), int(h), int(w)) for k, (h, w) in zip(keys, sizes, strict=True))


# Released field name -> PolicyConfig field (same meaning, maybe another name).
_RELEASED_FIELDS = {
    "action_dim": "action_dim",
    "proprio_dim": "proprio_dim",
    "action_per_frame": "action_per_frame",
    "future_blocks": "future_blocks",
    "future_pool_size": "future_pool_size",
    "future_semantic_steps": "future_semantic_steps",
    "text_emb_max_tokens": "text_max_tokens",
    "text_dim": "text_dim",
    "teacher_dim": "world_dim",
    "image_patch_size": "image_patch_size",
    "grid_sampler_num_tokens": "sampler_tokens",
    "grid_sampler_global_canvas": "sampler_global_canvas",
    "compact_dim": "compact_dim",
    "compact_depth": "compact_depth",
    "compact_num_heads": "compact_heads",
    "compact_head_dim": "compact_head_dim",
    "compact_mlp_ratio": "compact_mlp_ratio",
    "compact_spatial_band_rows": "band_rows",
    "compact_spatial_band_cols": "band_cols",
    "hidden_dim": "hidden_dim",
    "num_layers": "num_layers",
    "num_heads": "num_heads",
    "head_dim": "head_dim",
    "eps": "eps",
}


# Released switches that change what the model computes, and the values the bundled code implements
# (aliases the released config accepts included). A payload setting another value would run
# differently here than in the release, so it is refused by name. None (unset) keeps the default.
_IMPLEMENTED_SWITCHES: dict[str, tuple[frozenset[Any], str]] = {
    "mot_structure_mode": (frozenset({"fastwam"}), "'fastwam'"),
    "video_context_uses_proprio": (frozenset({False}), "false (proprio on the action side only)"),
    "proprio_injection_mode": (frozenset({"context"}), "'context'"),
    "compact_attention_mode": (frozenset({"standard", ""}), "'standard'"),
    "compact_spatial_mode": (frozenset({"", "axis", "axis_spatial", "7v7h", "hv", "h_v"}), "'axis_spatial' (7v7h)"),
    "compact_token_layout": (frozenset({"spatial_global", "spatial+global", "hv_global", "axis_global"}),
                             "'spatial_global'"),
    "compact_token_scope": (frozenset({"", "hybrid"}), "'hybrid'"),
    "compact_conditioning_mode": (frozenset({"patch_motivation_key", "patch_motivation", "task_key"}),
                                  "'patch_motivation_key'"),
    "compact_conditioning_use_patch_logit_bias": (frozenset({False}), "false"),
    "compact_use_attn_spatial_writeback": (frozenset({False}), "false"),
    "future_video_attends_current_spatial": (frozenset({False}), "false"),
    "enable_fp32_modules": (frozenset({False}), "false (bf16 weights under autocast, as the released runs)"),
    "enable_custom_fp32_precision": (frozenset({False}), "false"),
}  # fmt: skip


def check_released_switches(merged: Mapping[str, Any]) -> None:
    """Refuse a released config whose computing switches take values the bundled model does not implement."""
    for name, (accepted, implemented) in _IMPLEMENTED_SWITCHES.items():
        value = merged.get(name)
        if value is None:
            continue
        key = value.strip().lower() if isinstance(value, str) else value
        # Same type and value: 0 is not false, and a list or object never matches.
        if not any(type(key) is type(a) and key == a for a in accepted):
            raise UserInputError(
                f"checkpoint config {name}={value!r} is not implemented by the bundled model (it implements "
                f"{implemented}); loading it would compute something else than the release does, so it is refused"
            )


def check_compact_layout(merged: Mapping[str, Any], view_layout: str) -> None:
    """The compactor's view layout, when a payload sets it, must be the model's own (the bundled code has one)."""
    compact_layout = merged.get("compact_view_rope_layout")
    if compact_layout is not None and (not isinstance(compact_layout, str)
                                       or _RELEASED_LAYOUTS.get(compact_layout) != view_layout):  # fmt: skip
        raise UserInputError(
            f"checkpoint config compact_view_rope_layout={compact_layout!r} differs from the model's view layout "
            f"({view_layout!r}); the bundled compactor reads the views in the model's layout, so it is refused"
        )


def merge_released_config(preset: PolicyConfig, model_config: Mapping[str, Any],
                          overrides: Mapping[str, Any]) -> PolicyConfig:  # fmt: skip
    """Merge a released payload's ``model_config`` then ``config_overrides`` over ``preset``.

    Only fields that shape the modules are read; the rest of the released config
    (training switches, paths) stays in the payload. ``null`` values keep the preset's
    value, as the released registry does.
    """
    merged = {**dict(model_config), **dict(overrides)}
    check_released_switches(merged)
    changes: dict[str, Any] = {}
    for released, ours in _RELEASED_FIELDS.items():
        value = merged.get(released)
        if value is None:
            continue
        kind = type(getattr(preset, ours))
        if kind is int and not (isinstance(value, (int, float)) and float(value).is_integer()):
            raise UserInputError(
                f"checkpoint config {released}={value!r} must be a whole number (it sizes {ours}); fix the config"
            )
        changes[ours] = kind(value) if kind in (int, float, bool) else value
    if "obs_cam_keys" in merged or "per_view_image_sizes" in merged:
        changes["views"] = _released_views(preset, merged)
    batched = merged.get("legacy_batched_view_dino_encoder")
    if batched is not None:
        if not isinstance(batched, bool):
            raise UserInputError(f"checkpoint config legacy_batched_view_dino_encoder={batched!r} must be true or false")
        changes["dino_batched_views"] = batched
    layout = merged.get("view_rope_layout")
    if layout is not None:
        if layout not in _RELEASED_LAYOUTS:
            raise UserInputError(
                f"checkpoint config view_rope_layout={layout!r} is not supported; expected one of "
                f"{sorted(_RELEASED_LAYOUTS)}"
            )
        changes["view_layout"] = _RELEASED_LAYOUTS[layout]
    check_compact_layout(merged, changes.get("view_layout", preset.view_layout))
    use_future = merged.get("enable_compact_future", preset.use_future) is not False
    use_vision = merged.get("current_spatial_mode", "sampled" if preset.use_vision else "off") != "off"
    use_world = merged.get("compact_latent_enabled", preset.use_world) is not False
    flags = (use_world, use_future and use_world, use_vision)
    variant = merged.get("variant")
    if variant is None:
        variant = next((name for name, f in VARIANT_FLAGS.items() if f == flags), "custom")
    changes.update(variant=str(variant), use_world=flags[0], use_future=flags[1], use_vision=flags[2])
    try:
        return preset.replace(**changes)
    except (TypeError, ValueError) as exc:
        raise UserInputError(f"checkpoint config does not fit preset {preset.preset!r}: {exc}") from None
