"""Representation tables with closed-form answers, shared by the metric and CLI tests."""

from __future__ import annotations

import math

import torch

from copper_probe.io.table import PerturbedViews, RepresentationTable, validate_table


def rotating_table(thetas: list[float], frames: int, dim: int = 4) -> RepresentationTable:
    """Episode e's r_t is a unit vector rotating by thetas[e] per frame in the (0, 1) plane.

    Then c_Δ = cos(θΔ) and d_Δ = 2 sin(θΔ/2) exactly.
    """
    reps, ep, fr = [], [], []
    for e, th in enumerate(thetas):
        for t in range(frames):
            v = torch.zeros(dim, dtype=torch.float64)
            v[0], v[1] = math.cos(th * t), math.sin(th * t)
            reps.append(3.0 * v)  # the scale must not matter
            ep.append(e)
            fr.append(t)
    return validate_table(
        RepresentationTable(reps={"z": torch.stack(reps)}, episode=torch.tensor(ep), frame=torch.tensor(fr))
    )


def angle_table(
    theta: float,
    k: int = 3,
    dim: int = 12,
    tokens: int = 2,
    episodes: int = 10,
    frames: int = 12,
    kinds: int = 2,
    seed: int = 0,
    tasks: bool = False,
) -> RepresentationTable:
    """z whose temporal changes span e_0..e_{k-1} and whose perturbation changes span
    cos θ e_i + sin θ e_{k+i}: at rank k the overlap and every energy equal cos²θ.

    z_t = c + Σ_i a_i(t) e_i per token (a random walk in the first k channels, static
    content in the last channels); perturbed views add Σ_i b_i (cos θ e_i + sin θ e_{k+i}).
    """
    assert 2 * k + 2 <= dim
    g = torch.Generator().manual_seed(seed)
    basis_n = torch.zeros(k, dim, dtype=torch.float64)
    for i in range(k):
        basis_n[i, i] = math.cos(theta)
        basis_n[i, k + i] = math.sin(theta)
    z, ep, fr, task, p_z, p_row, p_kind = [], [], [], [], [], [], []
    content = torch.zeros(tokens, dim, dtype=torch.float64)
    content[:, -2:] = 5.0
    for e in range(episodes):
        pos = torch.zeros(tokens, dim, dtype=torch.float64)
        for t in range(frames):
            step = torch.zeros(tokens, dim, dtype=torch.float64)
            step[:, :k] = torch.randn(tokens, k, generator=g, dtype=torch.float64)
            pos = pos + step
            row = len(z)
            z.append(content + pos)
            ep.append(e)
            fr.append(t)
            task.append(e % 2)
            if t % 3 == 0 and t < frames - 1:
                for kind in range(kinds):
                    b = torch.randn(tokens, k, generator=g, dtype=torch.float64)
                    p_z.append(content + pos + b @ basis_n)
                    p_row.append(row)
                    p_kind.append(kind)
    return validate_table(
        RepresentationTable(
            reps={"z": torch.stack(z)},
            episode=torch.tensor(ep),
            frame=torch.tensor(fr),
            task=torch.tensor(task) if tasks else None,
            perturbed=PerturbedViews(
                reps={"z": torch.stack(p_z)},
                row=torch.tensor(p_row),
                kind=torch.tensor(p_kind),
                names=tuple(f"p{i}" for i in range(kinds)),
            ),
        )
    )
