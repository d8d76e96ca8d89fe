"""Paired clean/perturbed distances (PROTOCOL.md section 6).

Per clean/perturbed pair of flattened representations:
normalised L2 = ||r_p − r_c|| / ||r_c|| and cosine(r_p, r_c); mean over pairs
(``n`` = pairs), overall and per perturbation kind.
"""

from __future__ import annotations

from typing import Any

import torch

from copper_probe.errors import UserInputError
from copper_probe.io.table import RepresentationTable, flatten_rep
from copper_probe.metrics.stats import summarize


def pair_distances(clean: torch.Tensor, perturbed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised L2 and cosine of each pair.

    Args:
        clean: float [M, D], the clean vector of each pair.
        perturbed: float [M, D].

    Returns:
        (normalised L2 float64 [M], cosine float64 [M]).
    """
    if clean.shape != perturbed.shape or clean.ndim != 2:
        raise ValueError(f"clean and perturbed must both be [M, D], got {list(clean.shape)} and {list(perturbed.shape)}")
    c = clean.to(torch.float64)
    p = perturbed.to(torch.float64)
    cn = c.norm(dim=1)
    pn = p.norm(dim=1)
    if bool((cn == 0).any()) or bool((pn == 0).any()):
        raise ValueError("zero vector in a pair")
    return (p - c).norm(dim=1) / cn, (p * c).sum(dim=1) / (cn * pn)


def paired(table: RepresentationTable, rep: str = "z") -> dict[str, Any]:
    """``results.<rep>`` of the paired command: ``normalized_l2``, ``cosine``, ``per_perturbation``."""
    clean = flatten_rep(rep, table.require_rep(rep))
    pert = table.require_perturbed(rep)
    pc = clean[pert.row]
    pp = flatten_rep(rep, pert.reps[rep])
    for name, x, rows in (("clean", pc, pert.row), ("perturbed", pp, pert.row)):
        zero = (x.norm(dim=1) == 0).nonzero()
        if zero.numel():
            r = int(rows[zero[0, 0]])
            raise UserInputError(
                f"the {name} '{rep}' of episode {int(table.episode[r])} frame {int(table.frame[r])} "
                "is a zero vector; paired distances need non-zero vectors"
            )
    l2, cos = pair_distances(pc, pp)
    per = {}
    for k, name in enumerate(pert.names):
        m = pert.kind == k
        if bool(m.any()):
            per[name] = {"normalized_l2": summarize(l2[m]), "cosine": summarize(cos[m])}
    return {
        "normalized_l2": summarize(l2),
        "cosine": summarize(cos),
        "pairs": int(l2.numel()),
        "per_perturbation": per,
    }
