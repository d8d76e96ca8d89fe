"""How a policy's views sit in its patch sequence and on its sampler canvas.

An export's provenance records this layout (``layout``); the attention maps of
:mod:`copper_probe.metrics.maps` are split per camera with it, and the figures place
the views with it.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from copper_probe.errors import UserInputError

if TYPE_CHECKING:
    from copper_probe.models.config import PolicyConfig


@dataclasses.dataclass(frozen=True)
class ViewLayout:
    """How the patch sequence and the sampler's points map onto the cameras."""

    camera_keys: tuple[str, ...]  # dataset camera key of each view, model order
    grids: tuple[tuple[int, int], ...]  # patch grid (h_m, w_m) of each view
    view_origins: tuple[tuple[int, int], ...]  # top-left patch (row, col) of each view on the sampler canvas
    canvas: tuple[int, int]  # sampler canvas (rows, cols) in patches
    global_canvas: bool  # sampler points lie on one canvas [T, 2] (True) or per view [V, T, 2] (False)
    view_layout: str  # "horizontal" or "tshape": how the model places the views

    def __post_init__(self) -> None:
        n = len(self.camera_keys)
        if n == 0:
            raise UserInputError("ViewLayout.camera_keys: expected at least one camera, got none")
        for name in ("grids", "view_origins"):
            value = getattr(self, name)
            if len(value) != n:
                raise UserInputError(f"ViewLayout.{name}: expected {n} entries (one per camera), got {len(value)}")
        for h, w in self.grids:
            if h < 1 or w < 1:
                raise UserInputError(f"ViewLayout.grids: expected positive patch grids, got {h}x{w}")
        if self.view_layout not in ("horizontal", "tshape"):
            raise UserInputError(f"ViewLayout.view_layout: expected 'horizontal' or 'tshape', got {self.view_layout!r}")
        rows, cols = self.canvas
        for (h, w), (r0, c0) in zip(self.grids, self.view_origins, strict=True):
            if r0 < 0 or c0 < 0 or r0 + h > rows or c0 + w > cols:
                raise UserInputError(
                    f"ViewLayout: a {h}x{w} view at {(r0, c0)} does not fit the {rows}x{cols} canvas; fix view_origins"
                )

    @property
    def num_views(self) -> int:
        return len(self.camera_keys)

    @property
    def num_patches(self) -> int:
        """N: patches of all views."""
        return sum(h * w for h, w in self.grids)

    @property
    def offsets(self) -> tuple[int, ...]:
        """Index of each view's first patch in the sequence."""
        out, cursor = [], 0
        for h, w in self.grids:
            out.append(cursor)
            cursor += h * w
        return tuple(out)

    @property
    def view_names(self) -> tuple[str, ...]:
        """Short camera names (the last dotted part of each key), for entity paths and titles."""
        return tuple(k.rsplit(".", 1)[-1] for k in self.camera_keys)

    @classmethod
    def from_config(cls, cfg: PolicyConfig) -> ViewLayout:
        """The layout of a policy config (``copper_probe.models.config.PolicyConfig``)."""
        return cls(
            camera_keys=tuple(v.key for v in cfg.views),
            grids=tuple(cfg.grids),
            view_origins=tuple(cfg.view_origins),
            canvas=tuple(cfg.canvas),
            global_canvas=bool(cfg.sampler_global_canvas),
            view_layout="tshape" if cfg.view_layout != "horizontal" else "horizontal",
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready, for messages and summaries."""
        return {
            "camera_keys": list(self.camera_keys),
            "grids": [list(g) for g in self.grids],
            "view_origins": [list(o) for o in self.view_origins],
            "canvas": list(self.canvas),
            "global_canvas": self.global_canvas,
            "view_layout": self.view_layout,
        }


