"""The geometry's fast route: sufficient statistics computed once, every fit read from them.

A geometry run (PROTOCOL.md section 5) fits, per split, U_T on the training δ_T,
U_N on the training and on the held-out δ_N, and the same per perturbation kind:
13 fits per split, 65 at the default 5 splits, each on a subset of the same change
vectors. The exact route (``GeometryConfig(solver="exact")``) forms every fit's
second-moment or Gram matrix from the vectors again and takes its full
eigendecomposition. Here the sums are taken once, in one pass over the vectors, and
kept in float64:

* **moments** (D small, the channel space): per episode and kind the D × D matrix
  Σ δ δᵀ (its blocks on and above the diagonal only), added into the run's total
  (its products in the vectors' precision, at least float32, over one segment at a
  time, the segments added in float64) and into the held-out sums of the splits
  that hold the episode out; a training sum
  is the total less the held-out one, and the unit sums Σ δδᵀ/||δ||² that energies
  read are formed for held-out groups only; a fit is the eigendecomposition of its
  group's sum (exact, D × D);
* **Gram** (D large, the flat space): the inner products of every pair of δ_T and of
  every pair of δ_N; a fit is the top of its rows' sub-block (fully eigendecomposed,
  or by block Krylov, mostly in float32: :func:`~copper_probe.metrics.subspace.mixed_top_eigenpairs`),
  and a δ_N basis is never formed: U = Xᵀ V Σ⁻¹, so projections, overlaps and energies
  are products of Gram blocks with V Σ⁻¹. The U_T are fitted first and made explicit,
  and every δ_N's coordinates on them taken in the δ_N pass, so no δ_N–δ_T inner
  product is needed.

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
    krylov_block,
    mixed_top_eigenpairs,
    top_eigenpairs,
    top_singular_subspace,
)

logger = logging.getLogger(__name__)

# The largest shared sums either route may hold: the moments route's D × D float64 sums (``moments_bytes``), the Gram
# route's (nN + nT)² inner products. Past both, every subset is fitted on its own. At 3 GiB the moments route takes
# D up to ~1,900 at 5 splits and 5 kinds (at D = 1,536, 4x the paper's token width, it holds 2.5 GB and took 4 minutes
# where fitting each subset alone would take an estimated 10–25).
MOMENTS_MAX_BYTES = 3 << 30
GRAM_MAX_BYTES = 3 << 30
# The Gram route's block Krylov fits stop at max ||A y − θ y|| <= GRAM_TOLERANCE θ_1 (KRYLOV_TOLERANCE). On the
# paper-scale benchmark's flat spectrum (σ_k / σ_(k+1) ≈ 1.0001 past the planted directions) 1e-8 takes 40% fewer
# products than 1e-11 and changes no overlap or energy by more than 4e-9 (bench/bench_geometry.py); where the gap is
# too small for it, the certificate names the rank ill-determined.
GRAM_TOLERANCE = KRYLOV_TOLERANCE
# Sub-blocks up to this size are fully eigendecomposed (at 1,600 rows, ~1 s against ~3 s of block Krylov on a flat
# spectrum, measured on the paper-scale benchmark), in float64: a float32 eigendecomposition refined in float64 to the
# tolerance took 0.37 s and 0.57 s against 0.51 s and 1.33 s at 1,280 and 1,600 rows, but its residuals, 1e-8 θ_1
# where float64's are ~1e-15, left the certificate's angle bounds at ranks 2 and 4 at 6e-3 instead of ~1e-6 on the
# paper-scale benchmark (its θ_1 is ~40 times the bulk), for ~5% of the run's time.
GRAM_DENSE_MAX = 2048
# Sub-blocks from this size are fitted mostly in float32 (``mixed_top_eigenpairs``): on the paper-scale benchmark's
# 6,400-row fits ~3 s each against ~6.4 s in float64 alone. Below it the products are a small part of the work, and
# the float64 iteration, which checks after whole blocks, usually overshoots the tolerance (small eigenvalues, whose
# residuals the tolerance bounds only against θ_1, come out exact); the mixed one stops at it.
GRAM_MIXED_MIN = 4096
# Rows per block when projecting onto the random bases.
_ROW_BLOCK = 8192
# Rows per segment of the moments route: one product per segment in the vectors' precision (float32), segments added
# in float64. At 4,096 rows the paper-scale benchmark's overlaps and energies stay within 5e-8 of the exact
# route's, and the whole geometry run took ~30% less time than with per-episode segments of ~576 rows.
_SEGMENT_ROWS = 4096
# Columns per block of a moment: blocks on and above the diagonal only (``_moment``).
_MOMENT_BLOCK = 64
# Float64 elements per column block when accumulating the Gram (~256 MiB).
_BLOCK_ELEMENTS = 1 << 25
# Rows per block of the Gram's products (blocks on and above the diagonal only): smaller blocks multiply fewer
# entries twice (the diagonal blocks whole); at D = 13,824 float32 GEMMs of 1,024-row blocks run as fast as of
# 2,427-row ones, and the paper-scale benchmark's Gram takes ~12% fewer operations.
_GRAM_ROWS = 1024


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
    # A U_T of the Gram route: its first column in the δ_N's coordinates on every U_T (``SharedStatistics._p_t``).
    p_col: int | None = None


def _float64_fit(sub: torch.Tensor, k: int, seed: int, tol: float, start: torch.Tensor | None) -> EigenFit:
    """Block Krylov in float64 on a formed sub-block; past 3n products (~6 n³ operations) its full
    eigendecomposition (~11 n³) is the cheaper way on."""
    n = sub.shape[0]
    return top_eigenpairs(lambda q: sub @ q, n, k, seed, tol, dense=lambda: sub, budget=3 * n, start=start, slow=True)


def fit_cost(m: int, k: int) -> float:
    """Rough float operations of the top-k eigenpairs of an m × m matrix, as a float64 block Krylov takes them."""
    b = krylov_block(m, k)
    return 11.0 * m**3 if m <= 16 * b else 30.0 * m * m * b  # a full eigh, or ~15 products of A with b columns


def moments_bytes(dim: int, splits: int, kinds: int) -> int:
    """The D × D float64 sums the moments route holds at once: per split the training δ_T sum, the training and
    held-out δ_N sums and the held-out unit sums (per kind and all kinds), and the sums outside its training part;
    the per-kind totals."""
    per_split = 1 + 3 * (kinds + 1) + (1 + kinds)
    return 8 * dim * dim * (splits * per_split + kinds + 1)


def route_for(dim: int, n_nuisance: int, n_temporal: int, splits: int, kinds: int, rank: int,
              test_fraction: float = 0.2) -> str:  # fmt: skip
    """"moments", "gram" or "per fit": the cheaper of the shared sums that fits in memory (else each subset alone).

    Costs are float operations: forming the sums (D² per vector, or the nN² + nT²
    inner products of the δ_N and of the δ_T pairs) plus the fits (13 per split: D × D
    for moments, each group's Gram sub-block for the Gram).
    """
    fits = splits * (3 + 2 * kinds)
    n_all = n_nuisance + n_temporal
    costs: dict[str, float] = {}
    if moments_bytes(dim, splits, kinds) <= MOMENTS_MAX_BYTES:
        costs["moments"] = 2.0 * n_all * dim * dim + fits * fit_cost(dim, rank)
    if (n_nuisance**2 + n_temporal**2) * 8 <= GRAM_MAX_BYTES:
        train, test = 1 - test_fraction, test_fraction
        sizes = [train * n_temporal, train * n_nuisance, test * n_nuisance]
        sizes += [train * n_nuisance / max(kinds, 1), test * n_nuisance / max(kinds, 1)] * kinds
        costs["gram"] = (2.0 * (n_nuisance**2 + n_temporal**2) * dim
                         + splits * sum(fit_cost(max(1, int(m)), rank) for m in sizes))  # fmt: skip
    return min(costs, key=lambda r: costs[r]) if costs else "per fit"


class SharedStatistics:
    """The sums every fit of one geometry run reads, and the fits' projections, overlaps and energies."""

    def __init__(self, cv: Any, splits: Sequence[Any], kinds: int, randoms: torch.Tensor, ranks: Sequence[int],
                 seed: int, route: str) -> None:  # fmt: skip
        self.cv, self.kinds, self.ranks, self.seed, self.route = cv, kinds, list(ranks), seed, route
        self.r_max = max(ranks)
        self.randoms = randoms  # float64 [draws, D, r_max]
        self._flat_randoms: torch.Tensor | None = None
        self._episode_part = self._parts(splits)
        self.fits: list[Fit] = []
        self._traces: dict[Group, torch.Tensor] = {}  # random_energies' traces per held-out group
        self._t_fits: dict[Group, Fit] = {}  # the Gram route's U_T, fitted in its pass
        if route == "moments":
            self._moments(splits)
        else:
            self._gram(splits)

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
        """One pass over the change vectors, in segments of at most _SEGMENT_ROWS rows of one kind whose episodes
        play the same part in every split (so a segment's moment goes to the same sums whole): each segment's
        D × D moment, added into the run's total and into the held-out sums of the splits that hold its episodes
        out (a training sum is the total less the held-out one), with, for the held-out sums only, δδᵀ/||δ||² and
        the count of non-zero δ."""
        cv, d = self.cv, self.cv.dim
        self.sums: dict[Group, torch.Tensor] = {}
        outside: dict[Group, torch.Tensor] = {}  # per split: the sums of the episodes not in its training part
        # An episode's signature: its part ("train", "test" or absent) in every split, in split order.
        split_ids = sorted(self._episode_part)
        episodes = sorted({int(e) for parts in self._episode_part.values() for e in parts}
                          | set(cv.temporal_episode.unique().tolist()) | set(cv.nuisance_episode.unique().tolist()))
        signatures: dict[tuple[str | None, ...], int] = {}
        of_episode = {e: signatures.setdefault(tuple(self._episode_part[s].get(e) for s in split_ids),
                                               len(signatures)) for e in episodes}  # fmt: skip
        by_signature = list(signatures)
        sorted_eps = torch.tensor(episodes, dtype=torch.int64)
        sig_of = torch.tensor([of_episode[e] for e in episodes], dtype=torch.int64)

        def lookup(ep: torch.Tensor) -> torch.Tensor:  # episode ids -> signature ids
            return sig_of[torch.searchsorted(sorted_eps, ep.to(torch.int64))]

        def segments(key: torch.Tensor):  # (key, row indices) in key order, at most _SEGMENT_ROWS rows each
            order = torch.argsort(key, stable=True)
            keys = key[order]
            lo = 0
            for k, count in zip(*(x.tolist() for x in torch.unique_consecutive(keys, return_counts=True))):
                for start in range(lo, lo + count, _SEGMENT_ROWS):
                    yield int(k), order[start : min(start + _SEGMENT_ROWS, lo + count)]
                lo += count

        work = Workspace(_SEGMENT_ROWS, d, cv.clean.dtype)  # every segment's change vectors are formed in it
        t_total = torch.zeros(d, d, dtype=torch.float64)
        for sig, rows in segments(lookup(cv.temporal_episode)):
            m_t = _moment(cv.temporal_rows(rows, out=work))
            t_total += m_t
            for split, part in zip(split_ids, by_signature[sig]):
                if part != "train":
                    self._add(Group("T", split, "train"), m_t, d, outside)
        for split in self._episode_part:
            g = Group("T", split, "train")
            self.sums[g] = t_total - outside[g] if g in outside else t_total.clone()
        kinds = max(1, self.kinds)
        # Besides Σ δδᵀ, the held-out sums of δδᵀ/||δ||² over the non-zero δ and their counts: the mean energy
        # fraction of any basis U over a held-out group is then trace(Uᵀ M̂ U) / n, with no projection of a vector.
        self.unit_sums: dict[Group, torch.Tensor] = {}
        self.counts: dict[Group, list[int]] = {}  # held-out groups: [non-zero, zero]
        totals: dict[int, torch.Tensor] = {}
        for k, rows in segments(lookup(cv.nuisance_episode) * kinds + cv.nuisance_kind):
            sig, kind = divmod(k, kinds)
            held_in = [split for split, part in zip(split_ids, by_signature[sig]) if part == "test"]
            away = [split for split, part in zip(split_ids, by_signature[sig]) if part != "train"]
            xn = _product_precision(cv.nuisance_rows(rows, out=work))
            m = _moment(xn)
            self._add(kind, m, d, totals)
            for split in away:
                self._add(Group("N", split, "train", kind), m, d, outside)
            if not held_in:
                continue
            norms = work.squared_norms(xn)
            keep = norms > 0
            if bool(keep.all()) and xn.dtype == work.starts.dtype:  # the usual case: no new tensor
                unit = torch.div(xn, norms.sqrt().to(xn.dtype)[:, None], out=work.starts[: xn.shape[0]])
            else:
                unit = xn[keep] / norms[keep].sqrt().to(xn.dtype)[:, None]
            mu = _moment(unit)
            counts = [int(keep.sum()), int((~keep).sum())]
            for split in held_in:
                g = Group("N", split, "test", kind)
                self._add(g, m, d)
                self._add(g, mu, d, self.unit_sums)
                c = self.counts.setdefault(g, [0, 0])
                c[0] += counts[0]
                c[1] += counts[1]
        for split in self._episode_part:
            for kind, total in totals.items():
                g = Group("N", split, "train", kind)
                self.sums[g] = total - outside[g] if g in outside else total.clone()
        # Every kind together: the sum of the kinds' sums.
        for g in [g for g in self.sums if g.space == "N" and g.kind is not None]:
            whole = Group("N", g.split, g.part)
            self._add(whole, self.sums[g], d)
            if g.part == "test":
                self._add(whole, self.unit_sums[g], d, self.unit_sums)
                c = self.counts.setdefault(whole, [0, 0])
                c[0] += self.counts[g][0]
                c[1] += self.counts[g][1]

    def _cumulative(self, p: torch.Tensor) -> torch.Tensor:
        """[m, draws·r_max] projections onto the random bases -> [m, draws, len(ranks)] energies at each swept rank."""
        draws = self.randoms.shape[0]
        p = p.reshape(-1, self.r_max)
        p.mul_(p)
        upto = (torch.arange(self.r_max)[:, None] < torch.tensor(self.ranks)[None, :]).to(torch.float64)  # (r_max, R)
        return (p @ upto).reshape(-1, draws, len(self.ranks))

    def _add(self, g: Any, m: torch.Tensor, d: int, into: dict[Any, torch.Tensor] | None = None) -> None:
        sums = self.sums if into is None else into
        acc = sums.get(g)
        if acc is None:
            sums[g] = m.clone()
        else:
            acc += m

    def _gram(self, splits: Sequence[Any]) -> None:
        """The inner products of every pair of δ_T; from them each split's U_T, made explicit (U = Xᵀ V Σ⁻¹, one
        pass over the δ_T); then the inner products of every pair of δ_N, and each δ_N's coordinates on the random
        bases and on every U_T. Symmetric: row blocks I <= J only. The δ_N–δ_T inner products are not formed: the
        overlaps and energies against U_T read those coordinates (at the paper's scale 8,000 × 320 products in
        place of 8,000 × 1,600)."""
        cv = self.cv
        n_n, n_t, d = cv.n_nuisance, cv.n_temporal, cv.dim
        rows = max(1, min(_BLOCK_ELEMENTS // d, _GRAM_ROWS))
        # Two workspaces, for the row block and the column block: forming a block allocates nothing (fresh 57 MB
        # tensors for each of the 55 blocks of the paper-scale benchmark cost a page fault per 4 KiB).
        work_i, work_j = Workspace(rows, d, cv.clean.dtype), Workspace(rows, d, cv.clean.dtype)
        precision = _product_precision(cv.clean[:1]).dtype

        def temporal(lo: int, hi: int, work: Workspace) -> torch.Tensor:
            return _product_precision(cv.temporal_rows(slice(lo, hi), out=work))

        def nuisance(lo: int, hi: int, work: Workspace) -> torch.Tensor:
            return _product_precision(cv.nuisance_rows(slice(lo, hi), out=work))

        def gram_of(n: int, form: Any, each: Any = None) -> torch.Tensor:
            """The [n, n] inner products of the rows ``form`` makes; ``each(lo, hi, block)`` sees every row block."""
            out = torch.empty(n, n, dtype=torch.float64)
            spans = [(i, min(i + rows, n)) for i in range(0, n, rows)]
            for a, (i, i_hi) in enumerate(spans):
                bi = form(i, i_hi, work_i)
                if each is not None:
                    each(i, i_hi, bi)
                for j, j_hi in spans[a:]:
                    bj = bi if j == i else form(j, j_hi, work_j)
                    g = bi @ bj.T
                    out[i:i_hi, j:j_hi] = g
                    if j != i:
                        out[j:j_hi, i:i_hi] = g.T
            return out

        self.g_tt = gram_of(n_t, temporal)
        t_fits = [self.fit(Group("T", s.index, "train"), required=True) for s in splits]
        r = self.r_max
        u_t = torch.zeros(d, r * len(t_fits), dtype=torch.float64)
        coef = torch.zeros(n_t, r * len(t_fits), dtype=torch.float64)
        for c, f in enumerate(t_fits):
            f.p_col = c * r
            if f.u is not None:
                u_t[:, c * r : (c + 1) * r] = f.u
            else:
                coef[f.rows, c * r : (c + 1) * r] = f.coef
        if any(f.u is None for f in t_fits):
            for i in range(0, n_t, rows):
                blk = temporal(i, min(i + rows, n_t), work_i).to(torch.float64)
                u_t.addmm_(blk.T, coef[i : i + blk.shape[0]])
        self._t_fits = {f.group: f for f in t_fits}
        # The random bases and every U_T side by side, in the products' precision: one product per δ_N block.
        flat_r = self.randoms.permute(1, 0, 2).reshape(d, -1)  # (D, draws·r_max)
        bases = torch.cat([flat_r, u_t], dim=1).to(precision)
        n_r = flat_r.shape[1]
        self._p_n = torch.empty(n_n, n_r, dtype=torch.float64)
        self._p_t = torch.empty(n_n, u_t.shape[1], dtype=torch.float64)

        def coordinates(lo: int, hi: int, block: torch.Tensor) -> None:
            p = block @ bases
            self._p_n[lo:hi] = p[:, :n_r]
            self._p_t[lo:hi] = p[:, n_r:]

        self.g_nn = gram_of(n_n, nuisance, coordinates)
        self.random_cum = torch.empty(n_n, self.randoms.shape[0], len(self.ranks), dtype=torch.float64)
        for i in range(0, n_n, _ROW_BLOCK):
            self.random_cum[i : i + _ROW_BLOCK] = self._cumulative(self._p_n[i : i + _ROW_BLOCK].clone())
        self.norms = torch.diagonal(self.g_nn).clone()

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
        done = self._t_fits.get(g)
        if done is not None:
            return done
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
            sub = block[rows[:, None], rows]  # one gather (two chained ones copy the rows' whole width first)
            if float(torch.trace(sub)) <= 0:
                return self._explicit(g) if required else None
            n = rows.numel()
            if n <= GRAM_DENSE_MAX:
                eig = dense_eigenpairs(sub, self.r_max)
            else:
                solve = mixed_top_eigenpairs if n >= GRAM_MIXED_MIN else _float64_fit
                eig = solve(sub, self.r_max, seed, GRAM_TOLERANCE, start=self._warm_start(g, rows))
            theta = eig.values[: self.r_max]
            if bool((theta <= theta[0] * 1e-20).any()):
                # Fewer independent vectors than the rank: complete the basis as the exact route does.
                return self._explicit(g)
            out = Fit(g, eig, rows=rows, coef=eig.vectors / theta.sqrt())
        self.fits.append(out)
        return out

    def _warm_start(self, g: Group, rows: torch.Tensor) -> torch.Tensor | None:
        """A start for the block Krylov fit of ``g``: its rows' coordinates on the basis of the latest implicit fit
        of the same group in another split (the splits' training parts share most of their episodes, so those
        coordinates lie close to the leading eigenvectors of ``g``'s sub-block; 2,328 products against 2,619 from a
        Gaussian start on the paper-scale benchmark's second split). None where there is no such fit."""
        for f in reversed(self.fits):
            h = f.group
            if f.coef is not None and (h.space, h.part, h.kind) == (g.space, g.part, g.kind) and h.split != g.split:
                return self.project(g.space, rows, f)
        return None

    def _explicit(self, g: Group) -> Fit:
        rows = self.rows(g)
        x = (self.cv.temporal_rows if g.space == "T" else self.cv.nuisance_rows)(rows)
        out = Fit(g, None, u=top_singular_subspace(x, self.r_max)[0])
        self.fits.append(out)
        return out

    def _vectors(self, space: str, rows: torch.Tensor) -> torch.Tensor:
        return (self.cv.temporal_rows if space == "T" else self.cv.nuisance_rows)(rows).to(torch.float64)

    def project(self, space: str, rows: torch.Tensor, f: Fit) -> torch.Tensor:
        """The coordinates of change vectors ``rows`` of ``space`` on U of ``f``: float64 [len(rows), r]."""
        if space == "N" and f.p_col is not None:  # a U_T: the δ_N's coordinates on it were taken in the pass
            return self._p_t[rows, f.p_col : f.p_col + self.r_max]
        if f.u is not None:
            return self._vectors(space, rows) @ f.u
        if space != f.group.space:  # the Gram route holds no δ_N–δ_T inner products
            raise ValueError(f"δ_{space} rows cannot be projected through the Gram onto a δ_{f.group.space} fit")
        gram = self.g_tt if space == "T" else self.g_nn
        # G[rows, f.rows] V Σ⁻¹ as G [rows, :] C, C the coefficients scattered to f's rows (zeros elsewhere): no
        # copy of the [rows, f.rows] block; where ``rows`` are most of G's rows, all of G C and then its rows.
        coef = torch.zeros(gram.shape[1], f.coef.shape[1], dtype=f.coef.dtype)
        coef[f.rows] = f.coef
        if 2 * rows.numel() >= gram.shape[0]:
            return (gram @ coef)[rows]
        return gram[rows] @ coef

    def energies(self, f: Fit, g: Group) -> tuple[dict[int, float], dict[int, float], int]:
        """Energy fractions of the δ_N of ``g`` in span(U_f[:, :k]) per swept rank (as ``energy_sweep``)."""
        if self.route == "moments":
            _held_out_only(g)
            n, skipped = self.counts.get(g, [0, 0])
            if n == 0:
                zero = {k: 0.0 for k in self.ranks}
                return zero, dict(zero), skipped
            m, mu, u = self.sums[g], self.unit_sums[g], f.u
            assert u is not None  # the moments route holds every basis explicitly
            mean = (((u * (mu @ u)).sum(dim=0).cumsum(dim=0)) / n).tolist()
            pooled = (((u * (m @ u)).sum(dim=0).cumsum(dim=0)) / torch.trace(m)).tolist()
            return ({k: mean[k - 1] for k in self.ranks}, {k: pooled[k - 1] for k in self.ranks}, skipped)
        rows = self.rows(g)
        cum = (self.project("N", rows, f) ** 2).cumsum(dim=1)[:, [k - 1 for k in self.ranks]]
        return _energies(cum, self.norms[rows], self.ranks)

    def random_energies(self, g: Group) -> list[dict[int, float]]:
        """Per random draw, the mean energy fraction of the δ_N of ``g`` in span(U_R[:, :k]) per swept rank."""
        draws = self.randoms.shape[0]
        if self.route == "moments":
            _held_out_only(g)
            n, _ = self.counts.get(g, [0, 0])
            if n == 0:
                return [{k: 0.0 for k in self.ranks} for _ in range(draws)]
            means = (self._random_traces(g) / n).tolist()  # [draws][r_max]
            return [{k: mean[k - 1] for k in self.ranks} for mean in means]
        rows = self.rows(g)
        norms = self.norms[rows]
        return [_energies(self.random_cum[rows, d], norms, self.ranks)[0] for d in range(draws)]

    def _random_traces(self, g: Group) -> torch.Tensor:
        """Σ over the group's non-zero δ_N of ||U_R[:, :k]ᵀ δ||² / ||δ||², per draw and k: float64 [draws, r_max].
        The traces are linear in the unit sums, so every kind's are kept and the all-kinds group's is their sum
        (one product with the random bases per kind instead of one more per split)."""
        cache = self._traces
        if g in cache:
            return cache[g]
        kinds = [k for k in range(max(1, self.kinds)) if Group(g.space, g.split, g.part, k) in self.unit_sums]
        if g.kind is None and kinds:
            out = sum(self._random_traces(Group(g.space, g.split, g.part, k)) for k in kinds)
        else:
            mu = self.unit_sums[g]
            if self._flat_randoms is None:  # (D, draws·r_max): one product per group instead of one per draw
                self._flat_randoms = self.randoms.permute(1, 0, 2).reshape(self.randoms.shape[1], -1).contiguous()
            r = self._flat_randoms
            out = (r * (mu @ r)).sum(dim=0).reshape(self.randoms.shape[0], -1).cumsum(dim=1)
        cache[g] = out
        return out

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
        if self.route == "gram":
            out["tolerance"] = GRAM_TOLERANCE
            out["dense_up_to"] = GRAM_DENSE_MAX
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


class Workspace:
    """Two reusable [rows, D] buffers that change vectors are formed in, a segment at a time: a loop over
    segments then allocates nothing (fresh multi-MB tensors per segment cost a page fault per 4 KiB)."""

    def __init__(self, rows: int, dim: int, dtype: torch.dtype) -> None:
        self.ends = torch.empty(rows, dim, dtype=dtype)
        self.starts = torch.empty(rows, dim, dtype=dtype)
        self._wide: torch.Tensor | None = None

    def squared_norms(self, x: torch.Tensor) -> torch.Tensor:
        """||x_i||² in float64 [n]: the same numbers as ``(x.to(torch.float64) ** 2).sum(dim=1)``, squared in a
        float64 buffer of the workspace's instead of two new [n, D] tensors."""
        n = x.shape[0]
        if self._wide is None:
            self._wide = torch.empty(self.ends.shape, dtype=torch.float64)
        wide = self._wide[:n]
        wide.copy_(x)
        return wide.mul_(wide).sum(dim=1)

    def difference(self, a: torch.Tensor, a_rows: torch.Tensor, b: torch.Tensor, b_rows: torch.Tensor) -> torch.Tensor:
        """a[a_rows] − b[b_rows], the same numbers as the indexed difference, in the first buffer's leading rows."""
        n = int(a_rows.shape[0])
        if n > self.ends.shape[0]:
            raise ValueError(f"{n} rows do not fit a workspace of {self.ends.shape[0]}")
        ends, starts = self.ends[:n], self.starts[:n]
        torch.index_select(a, 0, a_rows, out=ends)
        torch.index_select(b, 0, b_rows, out=starts)
        return ends.sub_(starts)


def _held_out_only(g: Group) -> None:
    if g.part != "test":
        raise ValueError(f"energies are taken on held-out groups only (the moments route keeps no unit sums of {g})")


def _product_precision(x: torch.Tensor) -> torch.Tensor:
    """``x`` in the precision its products are taken in: its own, at least float32."""
    return x if x.dtype in (torch.float32, torch.float64) else x.to(torch.float32)


def _moment(x: torch.Tensor, block: int = _MOMENT_BLOCK) -> torch.Tensor:
    """xᵀx of x [n, D] as float64: only the column blocks on and above the diagonal are multiplied, the rest is
    their transpose, so the result is exactly symmetric (at D = 384 the smaller products make it ~15% faster, not
    2×). The products are taken in x's precision (at least float32; float32 GEMMs run ~2.3× faster than float64
    here) over at most one segment's rows (<= _SEGMENT_ROWS of one kind), and the segments are added in
    float64, so the rounding of a sum grows with a segment's length, not with the run's."""
    x = _product_precision(x)
    d = x.shape[1]
    out = torch.empty(d, d, dtype=torch.float64)
    for i in range(0, d, block):
        r = (x[:, i : i + block].T @ x[:, i:]).to(torch.float64)  # [b, D - i]
        j = min(block, d - i)
        out[i : i + block, i:] = r
        out[i:, i : i + block] = r.T
        out[i : i + j, i : i + j] = (r[:, :j] + r[:, :j].T) / 2  # the diagonal block, symmetric too
    return out


def _energies(cum: torch.Tensor, norms: torch.Tensor, ranks: Sequence[int]) -> tuple[dict[int, float], dict[int, float], int]:
    """Energy fractions (as ``energy_sweep``) from the squared projections ``cum`` [m, len(ranks)] and norms [m]."""
    keep = norms > 0
    skipped = int((~keep).sum())
    if not bool(keep.any()):
        zero = {k: 0.0 for k in ranks}
        return zero, dict(zero), skipped
    nk = norms[keep]
    c = cum[keep]
    mean = {k: float((c[:, i] / nk).mean()) for i, k in enumerate(ranks)}
    pooled = {k: float(c[:, i].sum() / nk.sum()) for i, k in enumerate(ranks)}
    return mean, pooled, skipped
