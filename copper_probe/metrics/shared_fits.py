"""The geometry's fast route: sufficient statistics computed once, every fit read from them.

A geometry run (PROTOCOL.md section 5) fits, per split, U_T on the training δ_T,
U_N on the training and on the held-out δ_N, and the same per perturbation kind:
13 fits per split, 65 at the default 5 splits, each on a subset of the same change
vectors. The exact route (``GeometryConfig(solver="exact")``) forms every fit's
second-moment or Gram matrix from the vectors again and takes its full
eigendecomposition. Here the sums are taken once, in one pass over the vectors, in
float64:

* **moments** (D small, the channel space): per episode and kind the D × D matrix
  Σ δ δᵀ, added into each split's training or held-out sum of every group; a fit
  is the eigendecomposition of its group's sum (exact, D × D);
* **Gram** (D large, the flat space): the inner products of every pair of change
  vectors (δ_N and δ_T); a fit is the top of its rows' sub-block, found by block
  Krylov (:func:`~copper_probe.metrics.subspace.top_eigenpairs`), and its basis
  is never formed: U = Xᵀ V Σ⁻¹, so projections, overlaps and energies are products
  of Gram blocks with V Σ⁻¹.

The Haar-random baseline's projections of every δ_N are taken in the same pass,
so each split's random energies are a mean over its held-out rows. Each fit keeps
its certificate (residuals, the gap σ_k / σ_{k+1}, a Davis–Kahan angle bound).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from typing import Any

import torch

from copper_probe.metrics.subspace import (
    ANGLE_TOLERANCE,
    KRYLOV_TOLERANCE,
    EigenFit,
    dense_eigenpairs,
    top_eigenpairs,
    top_singular_subspace,
)

logger = logging.getLogger(__name__)

# The moments route holds (1 + 2·kinds) D × D float64 sums per split; the Gram route (nN + nT)² inner products.
MOMENTS_MAX_BYTES = 1 << 30
GRAM_MAX_BYTES = 3 << 30
# Rows per block when projecting onto the random bases.
_ROW_BLOCK = 8192
# Float64 elements per column block when accumulating the Gram (~256 MiB).
_BLOCK_ELEMENTS = 1 << 25


@dataclasses.dataclass(frozen=True)
class Group:
    """The change vectors one fit uses: ``space`` "T" (δ_T) or "N" (δ_N) of a split's ``part``, one kind or all."""

    space: str
    split: int
    part: str  # "train" or "test"
    kind: int | None = None


@dataclasses.dataclass
class Fit:
    """A rank-r basis of leading left singular vectors: explicit U [D, r], or implicit through the Gram."""

    group: Group
    eig: EigenFit | None  # the certificate (None for an explicit fallback fit)
    u: torch.Tensor | None = None  # explicit: float64 [D, r]
    rows: torch.Tensor | None = None  # implicit: the group's row indices in its space
    coef: torch.Tensor | None = None  # implicit: V Σ⁻¹, float64 [len(rows), r]


def fit_cost(m: int, k: int) -> float:
    """Rough float operations of the top-k eigenpairs of an m × m matrix, as :func:`top_eigenpairs` takes them."""
    b = min(m, k + max(8, k // 2) + 1)
    return 11.0 * m**3 if m <= 16 * b else 30.0 * m * m * b  # a full eigh, or ~15 products of A with b columns


def route_for(dim: int, n_nuisance: int, n_temporal: int, splits: int, kinds: int, rank: int,
              test_fraction: float = 0.2) -> str:  # fmt: skip
    """"moments", "gram" or "per fit": the cheaper of the shared sums that fits in memory (else each subset alone).

    Costs are float operations: forming the sums (D² or (nN + nT)² inner products of
    every vector) plus the fits (13 per split: D × D for moments, each group's
    Gram sub-block for the Gram).
    """
    groups = splits * (1 + 2 * (kinds + 1))
    fits = splits * (3 + 2 * kinds)
    n_all = n_nuisance + n_temporal
    costs: dict[str, float] = {}
    if groups * dim * dim * 8 <= MOMENTS_MAX_BYTES:
        costs["moments"] = 2.0 * n_all * dim * dim + fits * fit_cost(dim, rank)
    if n_all**2 * 8 <= GRAM_MAX_BYTES:
        train, test = 1 - test_fraction, test_fraction
        sizes = [train * n_temporal, train * n_nuisance, test * n_nuisance]
        sizes += [train * n_nuisance / max(kinds, 1), test * n_nuisance / max(kinds, 1)] * kinds
        costs["gram"] = 2.0 * n_all * n_all * dim + splits * sum(fit_cost(max(1, int(m)), rank) for m in sizes)
    return min(costs, key=lambda r: costs[r]) if costs else "per fit"


class SharedStatistics:
    """The sums every fit of one geometry run reads, and the fits' projections, overlaps and energies."""

    def __init__(self, cv: Any, splits: Sequence[Any], kinds: int, randoms: torch.Tensor, ranks: Sequence[int],
                 seed: int, route: str) -> None:  # fmt: skip
        self.cv, self.kinds, self.ranks, self.seed, self.route = cv, kinds, list(ranks), seed, route
        self.r_max = max(ranks)
        self.randoms = randoms  # float64 [draws, D, r_max]
        self._episode_part = self._parts(splits)
        self.fits: list[Fit] = []
        if route == "moments":
            self._moments(splits)
        else:
            self._gram()
        self._random_energy_sums()

    # ------------------------------------------------------------------ the one pass
    def _parts(self, splits: Sequence[Any]) -> dict[int, dict[int, str]]:
        """split index -> episode -> "train" / "test"."""
        out: dict[int, dict[int, str]] = {}
        for s in splits:
            part = {int(e): "train" for e in s.train}
            part.update({int(e): "test" for e in s.test})
            out[s.index] = part
        return out

    def _moments(self, splits: Sequence[Any]) -> None:
        cv, d = self.cv, self.cv.dim
        self.sums: dict[Group, torch.Tensor] = {}
        t_eps, n_eps = cv.temporal_episode, cv.nuisance_episode
        t_order, n_order = torch.argsort(t_eps, stable=True), torch.argsort(n_eps, stable=True)
        t_sorted, n_sorted = t_eps[t_order], n_eps[n_order]
        for e in torch.unique(torch.cat([t_eps, n_eps])).tolist():
            lo, hi = torch.searchsorted(t_sorted, e), torch.searchsorted(t_sorted, e, right=True)
            xt = cv.temporal[t_order[lo:hi]].to(torch.float64)
            m_t = xt.T @ xt if xt.shape[0] else None
            lo, hi = torch.searchsorted(n_sorted, e), torch.searchsorted(n_sorted, e, right=True)
            rows = n_order[lo:hi]
            kinds = cv.nuisance_kind[rows]
            m_n = {}
            for k in torch.unique(kinds).tolist():
                xn = cv.nuisance[rows[kinds == k]].to(torch.float64)
                m_n[int(k)] = xn.T @ xn
            for split, parts in self._episode_part.items():
                part = parts.get(int(e))
                if part is None:
                    continue
                if part == "train" and m_t is not None:
                    self._add(Group("T", split, "train"), m_t, d)
                for k, m in m_n.items():
                    self._add(Group("N", split, part, k), m, d)
                    self._add(Group("N", split, part), m, d)
        self.norms = (cv.nuisance.to(torch.float64) ** 2).sum(dim=1)

    def _add(self, g: Group, m: torch.Tensor, d: int) -> None:
        acc = self.sums.get(g)
        if acc is None:
            self.sums[g] = m.clone()
        else:
            acc += m

    def _gram(self) -> None:
        cv = self.cv
        n_n, n_t, d = cv.nuisance.shape[0], cv.temporal.shape[0], cv.dim
        self.g_nn = torch.zeros(n_n, n_n, dtype=torch.float64)
        self.g_nt = torch.zeros(n_n, n_t, dtype=torch.float64)
        self.g_tt = torch.zeros(n_t, n_t, dtype=torch.float64)
        flat_r = self.randoms.permute(1, 0, 2).reshape(d, -1)  # (D, draws·r_max)
        self._p_n = torch.zeros(n_n, flat_r.shape[1], dtype=torch.float64)
        step = max(1, _BLOCK_ELEMENTS // (n_n + n_t))
        for j in range(0, d, step):
            bn = cv.nuisance[:, j : j + step].to(torch.float64)
            bt = cv.temporal[:, j : j + step].to(torch.float64)
            self.g_nn += bn @ bn.T
            self.g_nt += bn @ bt.T
            self.g_tt += bt @ bt.T
            self._p_n += bn @ flat_r[j : j + step]
        self.norms = torch.diagonal(self.g_nn).clone()

    def _random_energy_sums(self) -> None:
        """Per δ_N row, per draw and swept rank: the squared norm of its projection onto U_R[:, :k]."""
        draws = self.randoms.shape[0]
        idx = torch.tensor([k - 1 for k in self.ranks])
        n_n = self.cv.nuisance.shape[0]
        self.random_cum = torch.empty(n_n, draws, len(self.ranks), dtype=torch.float64)
        if self.route == "gram":
            p = self._p_n.reshape(n_n, draws, self.r_max)
            self.random_cum[:] = (p**2).cumsum(dim=2)[:, :, idx]
            return
        flat_r = self.randoms.permute(1, 0, 2).reshape(self.cv.dim, -1)
        for i in range(0, n_n, _ROW_BLOCK):
            p = (self.cv.nuisance[i : i + _ROW_BLOCK].to(torch.float64) @ flat_r).reshape(-1, draws, self.r_max)
            self.random_cum[i : i + _ROW_BLOCK] = (p**2).cumsum(dim=2)[:, :, idx]

    # ------------------------------------------------------------------ fits
    def rows(self, g: Group) -> torch.Tensor:
        """The indices of the group's change vectors in its space."""
        cv = self.cv
        eps = torch.tensor([e for e, p in self._episode_part[g.split].items() if p == g.part], dtype=torch.int64)
        if g.space == "T":
            return torch.isin(cv.temporal_episode, eps).nonzero()[:, 0]
        mask = torch.isin(cv.nuisance_episode, eps)
        if g.kind is not None:
            mask &= cv.nuisance_kind == g.kind
        return mask.nonzero()[:, 0]

    def fit(self, g: Group, required: bool = False) -> Fit | None:
        """The rank-r_max fit of ``g``; None when all its vectors are zero (no leading directions), unless
        ``required``: then the exact route's basis of those vectors (U_T always exists)."""
        seed = self.seed + len(self.fits)
        if self.route == "moments":
            m = self.sums.get(g)
            if m is None or float(torch.trace(m)) <= 0:
                return self._explicit(g) if required else None
            eig = dense_eigenpairs(m, self.r_max)
            out = Fit(g, eig, u=eig.vectors)
        else:
            rows = self.rows(g)
            block = self.g_tt if g.space == "T" else self.g_nn
            sub = block[rows][:, rows]
            if float(torch.trace(sub)) <= 0:
                return self._explicit(g) if required else None
            # Past 3n products (~6 n³ operations) a full eigendecomposition (~11 n³) is the cheaper way on.
            eig = top_eigenpairs(lambda q: sub @ q, rows.numel(), self.r_max, seed, dense=lambda: sub,
                                 budget=3 * rows.numel())  # fmt: skip
            theta = eig.values[: self.r_max]
            if bool((theta <= theta[0] * 1e-20).any()):
                # Fewer independent vectors than the rank: complete the basis as the exact route does.
                return self._explicit(g)
            out = Fit(g, eig, rows=rows, coef=eig.vectors / theta.sqrt())
        self.fits.append(out)
        return out

    def _explicit(self, g: Group) -> Fit:
        rows = self.rows(g)
        x = (self.cv.temporal if g.space == "T" else self.cv.nuisance)[rows]
        out = Fit(g, None, u=top_singular_subspace(x, self.r_max)[0])
        self.fits.append(out)
        return out

    def _gram_block(self, a: str, b: str) -> torch.Tensor:
        if a == "N":
            return self.g_nn if b == "N" else self.g_nt
        return self.g_nt.T if b == "N" else self.g_tt

    def _vectors(self, space: str, rows: torch.Tensor) -> torch.Tensor:
        return (self.cv.temporal if space == "T" else self.cv.nuisance)[rows].to(torch.float64)

    def project(self, space: str, rows: torch.Tensor, f: Fit) -> torch.Tensor:
        """The coordinates of change vectors ``rows`` of ``space`` on U of ``f``: float64 [len(rows), r]."""
        if f.u is not None:
            return self._vectors(space, rows) @ f.u
        return self._gram_block(space, f.group.space)[rows][:, f.rows] @ f.coef

    def overlap_matrix(self, a: Fit, b: Fit) -> torch.Tensor:
        """U_aᵀ U_b [r, r]."""
        if a.u is not None and b.u is not None:
            return a.u.T @ b.u
        if a.u is None:
            return a.coef.T @ self.project(a.group.space, a.rows, b)
        return (b.coef.T @ self.project(b.group.space, b.rows, a)).T

    def random_overlap_matrices(self, f: Fit) -> torch.Tensor:
        """U_fᵀ U_R for every draw: [draws, r, r] (f a δ_N fit)."""
        draws = self.randoms.shape[0]
        if f.u is not None:
            return torch.einsum("dr,kds->krs", f.u, self.randoms)
        p = self._p_n[f.rows].reshape(-1, draws, self.r_max)
        return torch.einsum("nr,nks->krs", f.coef, p)

    # ------------------------------------------------------------------ the certificate
    def certificate(self) -> dict[str, Any]:
        """What the fits' accuracy rests on, for the result's ``certificate``."""
        out = certificate_of([f.eig for f in self.fits if f.eig is not None], self.ranks)
        routes: dict[str, int] = {}
        for f in self.fits:
            name = "explicit (rank-deficient)" if f.eig is None else f.eig.route
            routes[name] = routes.get(name, 0) + 1
        out.update({"statistics": self.route, "fits": len(self.fits), "routes": dict(sorted(routes.items()))})
        return out


def certificate_of(fits: Sequence[EigenFit], ranks: Sequence[int]) -> dict[str, Any]:
    """Residuals, gaps and angle bounds of ``fits``, per swept rank the worst over the fits."""
    rows = []
    for k in ranks:
        gaps = [g for g in (e.gap(k) for e in fits) if g is not None]
        bounds = [b for b in (e.angle_bound(k) for e in fits) if b is not None]
        finite = [g for g in gaps if g != float("inf")]
        rows.append({"rank": k, "gap": min(finite) if finite else None, "angle_bound": max(bounds) if bounds else None})
    routes: dict[str, int] = {}
    for e in fits:
        routes[e.route] = routes.get(e.route, 0) + 1
    return {
        "solver": "fast",
        "statistics": "per fit",
        "tolerance": KRYLOV_TOLERANCE,
        "angle_tolerance": ANGLE_TOLERANCE,
        "fits": len(fits),
        "routes": dict(sorted(routes.items())),
        "products": sum(e.products for e in fits),
        "max_relative_residual": max((e.relative_residual() for e in fits), default=None),
        "ranks": rows,
        "ill_determined_ranks": [r["rank"] for r in rows if r["angle_bound"] is not None
                                 and r["angle_bound"] > ANGLE_TOLERANCE],  # fmt: skip
    }
