"""Synthetic representations with planted geometry, for the demo and the tests.

Each episode's z is K tokens of d channels: a static per-token content (channels
``d/2..d``), plus a smooth task-driven trajectory in the first ``temporal_rank``
channels. Perturbation kind p adds a fixed per-kind change of the clean tokens:

* ``variant="shaped"``: the change lies in channels the trajectory never uses
  (orthogonal to the temporal subspace): overlap and energy near 0;
* ``variant="unshaped"``: the change lies inside the temporal channels: overlap
  and energy near 1, and its trajectory moves faster (lower temporal cosine).

v is mean-pooled current-frame-like tokens that change faster; the action chunk
is a fixed linear map of the trajectory plus noise, so it is linearly decodable.
Every draw comes from one seeded generator; the seed is recorded in the source.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from copper_probe.errors import UserInputError
from copper_probe.io.table import PerturbedViews, RepresentationTable, validate_table

SYNTHETIC_VARIANTS = ("shaped", "unshaped")
PERTURBATION_NAMES = ("camera_shift", "illumination", "color_cast", "sensor_noise", "blur")


@dataclasses.dataclass(frozen=True)
class SyntheticSpec:
    """Sizes and strengths of a synthetic table."""

    variant: str = "shaped"  # "shaped" (perturbations orthogonal to time) or "unshaped"
    tasks: int = 4  # task ids 0..tasks-1
    episodes_per_task: int = 5
    frames: int = 48  # frames per episode
    tokens: int = 4  # K
    dim: int = 32  # d
    v_tokens: int = 4  # L
    v_dim: int = 16  # d_v
    temporal_rank: int = 8  # channels the trajectory moves in
    frames_per_episode: int = 8  # sampled frames with perturbed views
    horizon: int = 4  # action chunk length H
    action_dim: int = 3  # A
    noise: float = 0.01  # isotropic noise on every vector
    perturbation_scale: float = 0.3  # size of the perturbation change
    seed: int = 0

    def __post_init__(self) -> None:
        if self.variant not in SYNTHETIC_VARIANTS:
            raise UserInputError(f"synthetic variant must be one of {', '.join(SYNTHETIC_VARIANTS)}, got '{self.variant}'")
        if 2 * self.temporal_rank + len(PERTURBATION_NAMES) > self.dim:
            raise UserInputError(f"dim {self.dim} too small for temporal rank {self.temporal_rank} and 5 perturbations")
        if self.frames < self.frames_per_episode + self.horizon + 1:
            raise UserInputError(f"frames {self.frames} too few for {self.frames_per_episode} sampled frames and horizon {self.horizon}")
        if self.tasks < 1 or self.episodes_per_task < 1:
            raise UserInputError("tasks and episodes_per_task must be >= 1")


def synthetic_table(spec: SyntheticSpec = SyntheticSpec()) -> RepresentationTable:
    """A validated table with z [N, K, d], v [N, L, d_v], actions and perturbed views."""
    g = torch.Generator().manual_seed(spec.seed)
    k, d, r = spec.tokens, spec.dim, spec.temporal_rank
    content = torch.randn(k, d - d // 2, generator=g) * 2.0  # static per-token content
    # Task-driven dynamics; the unshaped variant also drifts faster (lower temporal cosine).
    speed = 1.0 if spec.variant == "shaped" else 2.0
    task_freq = speed * (0.2 + 0.4 * torch.rand(spec.tasks, r, generator=g))  # cycles per episode
    mix = torch.randn(r, spec.horizon * spec.action_dim, generator=g) / math.sqrt(r)
    v_mix = torch.randn(spec.v_tokens, r, spec.v_dim, generator=g)
    # Per-kind change directions, one per token: inside or outside the temporal channels.
    if spec.variant == "shaped":
        dirs = torch.zeros(len(PERTURBATION_NAMES), k, d)
        for p in range(len(PERTURBATION_NAMES)):
            dirs[p, :, r + p] = 1.0
    else:
        dirs = torch.zeros(len(PERTURBATION_NAMES), k, d)
        dirs[:, :, :r] = torch.randn(len(PERTURBATION_NAMES), k, r, generator=g)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    z, v, act, ep, fr, task = [], [], [], [], [], []
    p_z, p_v, p_row, p_kind = [], [], [], []
    n_total = spec.frames + spec.horizon
    for t_id in range(spec.tasks):
        for e in range(spec.episodes_per_task):
            eid = t_id * spec.episodes_per_task + e
            phase = torch.rand(k, r, generator=g) * 2 * math.pi
            t = torch.arange(n_total, dtype=torch.float32) / n_total  # (T',)
            traj = torch.sin(2 * math.pi * task_freq[t_id] * t[:, None, None] + phase)  # (T', K, r)
            zt = torch.zeros(n_total, k, d)
            zt[:, :, :r] = traj
            zt[:, :, d // 2 :] = content
            zt += spec.noise * torch.randn(zt.shape, generator=g)
            vt = torch.einsum("tkr,lrc->tlc", traj[:, :1].expand(-1, spec.v_tokens, -1) * 3.0, v_mix)
            vt = vt + torch.sin(20.0 * t)[:, None, None] + spec.noise * torch.randn(vt.shape, generator=g)
            drive = traj.mean(dim=1)  # (T', r)
            base = len(z)
            for f in range(spec.frames):
                chunk = (drive[f] @ mix).reshape(spec.horizon, spec.action_dim)
                act.append(chunk + 0.05 * torch.randn(chunk.shape, generator=g))
                z.append(zt[f])
                v.append(vt[f])
                ep.append(eid)
                fr.append(f)
                task.append(t_id)
            sampled = torch.linspace(0, spec.frames - spec.horizon - 2, spec.frames_per_episode).round().long()
            for f in sampled.tolist():
                for p in range(len(PERTURBATION_NAMES)):
                    size = spec.perturbation_scale * (1 + 0.2 * torch.rand(k, 1, generator=g))
                    change = size * dirs[p] + spec.noise * torch.randn(k, d, generator=g)
                    p_z.append(zt[f] + change)
                    p_v.append(vt[f] + 0.1 * spec.perturbation_scale * torch.randn(vt[f].shape, generator=g))
                    p_row.append(base + f)
                    p_kind.append(p)
    table = RepresentationTable(
        reps={"z": torch.stack(z), "v": torch.stack(v)},
        episode=torch.tensor(ep),
        frame=torch.tensor(fr),
        task=torch.tensor(task),
        action=torch.stack(act),
        variant=spec.variant,
        perturbed=PerturbedViews(
            reps={"z": torch.stack(p_z), "v": torch.stack(p_v)},
            row=torch.tensor(p_row),
            kind=torch.tensor(p_kind),
            names=PERTURBATION_NAMES,
        ),
        source={"path": f"synthetic:{spec.variant}", "format": "synthetic", "synthetic": dataclasses.asdict(spec)},
    )
    return validate_table(table)
