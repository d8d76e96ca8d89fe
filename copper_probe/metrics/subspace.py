"""Subspace primitives for the perturbation–temporal geometry (PROTOCOL.md section 5).

Change vectors are rows of a matrix X [n, D]. The "leading k left singular vectors
of the stacked changes" (the changes as columns of a D × n matrix) are the leading
eigenvectors of Xᵀ X, uncentred. Two exact routes, chosen by the smaller side:

* D <= n (the channel space, D = 384): accumulate the D × D second-moment matrix
  Xᵀ X in float64 over row blocks and take its eigendecomposition;
* D > n (the flat space, D = K·d up to 10^5): accumulate the n × n Gram matrix
  X Xᵀ in float64 over column blocks, take its eigendecomposition, and map the
  leading eigenvectors back, U = Xᵀ V Λ^{-1/2}.

Both are exact up to float rounding (no randomized approximation), never form a
dense SVD of X, and hold at most one float64 block of X beside it; ``bench/
bench_geometry.py`` compares them with a thin SVD.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence

import torch

from copper_probe.errors import UserInputError

# Float64 block size (elements) when accumulating X^T X or X X^T: ~256 MiB.
_BLOCK_ELEMENTS = 1 << 25


def top_singular_subspace(x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Leading ``k`` left singular vectors of the changes stacked as columns.

    Args:
        x: float [n, D], one change vector per row.
        k: rank, 1 <= k <= min(n, D).

    Returns:
        (U float64 [D, k] with orthonormal columns, singular values float64 [k]),
        in decreasing order of singular value. Column signs are fixed so that the
        entry of largest magnitude is positive (deterministic output).
    """
    n, d = x.shape
    if not 1 <= k <= min(n, d):
        raise UserInputError(f"rank {k} is not feasible for {n} change vectors of dimension {d} (max {min(n, d)})")
    if d <= n:
        cov = torch.zeros(d, d, dtype=torch.float64)
        step = max(1, _BLOCK_ELEMENTS // d)
        for i in range(0, n, step):
            b = x[i : i + step].to(torch.float64)  # (step, D)
            cov += b.T @ b
        evals, evecs = torch.linalg.eigh(cov)  # ascending
        u = evecs[:, -k:].flip(1)  # (D, k)
        s = evals[-k:].flip(0).clamp_min(0).sqrt()
    else:
        gram = torch.zeros(n, n, dtype=torch.float64)
        step = max(1, _BLOCK_ELEMENTS // n)
        for j in range(0, d, step):
            b = x[:, j : j + step].to(torch.float64)  # (n, step)
            gram += b @ b.T
        evals, evecs = torch.linalg.eigh(gram)
        v = evecs[:, -k:].flip(1)  # (n, k)
        s = evals[-k:].flip(0).clamp_min(0).sqrt()
        u = torch.empty(d, k, dtype=torch.float64)
        for j in range(0, d, step):
            u[j : j + step] = x[:, j : j + step].to(torch.float64).T @ v  # (step, k)
        # Directions with (numerically) zero singular value carry no data; complete
        # them to an orthonormal set instead of dividing by zero.
        ok = s > s[0] * 1e-10 if s[0] > 0 else torch.zeros_like(s, dtype=torch.bool)
        u[:, ok] = u[:, ok] / s[ok]
        if not bool(ok.all()):
            u = _complete_orthonormal(u[:, ok], k)
        u, _ = torch.linalg.qr(u)  # re-orthonormalise against rounding
    return _fix_signs(u), s


def _complete_orthonormal(u: torch.Tensor, k: int) -> torch.Tensor:
    """Extend orthonormal columns u [D, r] to k columns with coordinate directions."""
    d = u.shape[0]
    q, _ = torch.linalg.qr(torch.cat([u, torch.eye(d, k, dtype=u.dtype)], dim=1))
    return q[:, :k]


def _fix_signs(u: torch.Tensor) -> torch.Tensor:
    idx = u.abs().argmax(dim=0)
    signs = torch.sign(u[idx, torch.arange(u.shape[1])])
    signs[signs == 0] = 1
    return u * signs


def haar_subspaces(dim: int, rank: int, draws: int, seed: int) -> torch.Tensor:
    """``draws`` Haar-random orthonormal frames of R^dim: float64 [draws, dim, rank].

    QR of a Gaussian matrix with the R-diagonal sign correction gives the Haar
    measure; the first k columns of a Haar frame are a Haar rank-k subspace, so one
    draw at the largest rank serves every rank of a sweep.
    """
    if not 1 <= rank <= dim:
        raise UserInputError(f"random baseline rank {rank} must lie in 1..{dim}")
    gen = torch.Generator().manual_seed(seed)
    out = torch.empty(draws, dim, rank, dtype=torch.float64)
    for i in range(draws):
        g = torch.randn(dim, rank, generator=gen, dtype=torch.float64)
        q, r = torch.linalg.qr(g)
        signs = torch.sign(torch.diagonal(r))
        signs[signs == 0] = 1
        out[i] = q * signs
    return out


def overlap_sweep(u_a: torch.Tensor, u_b: torch.Tensor, ranks: list[int]) -> dict[int, float]:
    """||U_aᵀ U_b||_F² / k for each k, using the first k columns of both bases."""
    m = u_a.T @ u_b  # (R, R)
    return {k: float((m[:k, :k] ** 2).sum() / k) for k in ranks}


def energy_sweep(
    delta: torch.Tensor, u: torch.Tensor, ranks: list[int]
) -> tuple[dict[int, float], dict[int, float], int]:
    """Energy fractions of ``delta`` [m, D] in span(U[:, :k]).

    Returns:
        (mean over vectors of ||Uᵀδ||²/||δ||², pooled Σ||Uᵀδ||²/Σ||δ||², number of
        zero-norm vectors skipped). When every vector is zero both fractions are 0.
    """
    d64 = delta.to(torch.float64)
    norms = (d64**2).sum(dim=1)  # (m,)
    keep = norms > 0
    skipped = int((~keep).sum())
    if not bool(keep.any()):
        # No perturbation energy at all, so none of it lies in the subspace: 0 by
        # convention (a perturbation-invariant representation), every vector counted skipped.
        zero = {k: 0.0 for k in ranks}
        return zero, dict(zero), skipped
    proj = (d64[keep] @ u) ** 2  # (m', R)
    cum = proj.cumsum(dim=1)
    nk = norms[keep]
    mean = {k: float((cum[:, k - 1] / nk).mean()) for k in ranks}
    pooled = {k: float(cum[:, k - 1].sum() / nk.sum()) for k in ranks}
    return mean, pooled, skipped


def project_out(z: torch.Tensor, mean: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """Remove a subspace on the channel axis: z − ((z − mean) U) Uᵀ.

    Args:
        z: float [..., d].
        mean: float [d].
        basis: float [d, R] with orthonormal columns.

    Returns:
        float [..., d] in the dtype of ``z``.
    """
    if mean.shape != (z.shape[-1],) or basis.ndim != 2 or basis.shape[0] != z.shape[-1]:
        raise UserInputError(
            f"surgery bases do not fit z of width {z.shape[-1]}: mean {list(mean.shape)}, basis "
            f"{list(basis.shape)}; fit them with geometry --export-bases on this checkpoint's z"
        )
    u = basis.to(torch.float64)
    z64 = z.to(torch.float64)
    return (z64 - ((z64 - mean.to(torch.float64)) @ u) @ u.T).to(z.dtype)


# ---------------------------------------------------------------------- the fast route: top eigenpairs
# Relative eigen-residual at which the block Krylov iteration stops: max_i ||A y_i − θ_i y_i|| / θ_1. The overlaps and
# energies are quadratic in the fitted basis: at a gap the Davis–Kahan angle is below residual / gap, their error below
# its square, so 1e-8 leaves them exact to far below the 1e-6 they are checked to against the exact route; where the
# gap is too small for it, the certificate names the rank ill-determined.
KRYLOV_TOLERANCE = 1e-8
# A subspace whose Davis–Kahan angle bound exceeds this is reported as ill-determined.
ANGLE_TOLERANCE = 1e-6
# The Krylov space for spectra without a gap near k (``top_eigenpairs(..., slow=True)``): blocks before a thick
# restart, while its basis and image (16 n · blocks · b bytes) stay within KRYLOV_MAX_BYTES, Ritz vectors a restart
# keeps (2b), and blocks added between Rayleigh–Ritz checks (each an eigendecomposition of the projected matrix, up to
# 1,164 × 1,164 at k = 64). On the paper-scale benchmark's 6,400-row flat-space fits (σ_k / σ_(k+1) ≈ 1.0001) this
# took 2,587 products and 15.3 s per fit against 3,363 and 21.6 s with the default (8 blocks, b kept, a check after
# every block); on the wide fit's gapped spectrum (σ_64/σ_65 ≈ 4.4) it took 679 products against the default's 582.
KRYLOV_BLOCKS = 12
KRYLOV_CHECK_EVERY = 2
KRYLOV_MAX_BYTES = 1 << 30
# ``mixed_top_eigenpairs``: the float32 phase's target (its rounding floor lies near 5e-7 on the paper-scale
# benchmark's 6,400-row flat-space fits; at 3e-7 it ran to its budget). ``_refine``: the float64 refinement's rounds.
# From 1e-6, 8 rounds without conjugate directions certified none of those fits; 40 with them certified each in
# 350–380 products against 2,393–2,587 of the float64 iteration alone.
MIXED_ROUGH_TOLERANCE = 1e-6
REFINE_ROUNDS = 40
# ``fast_singular_subspace``: products (per row of the operator) of the float32 iteration on the vectors before the
# operator is formed instead (``_two_precisions``). Forming the min(n, D)² matrix costs about min(n, D) / 4 products
# with the vectors, so a fit goes on past it only where it would have been formed cheaper; at 1/8 a gapped
# spectrum's fit (582 products at 8,000 × 10^5) never forms it, and a flat one pays at most 1.5× the cheaper way.
FORM_AFTER = 1 / 8
# ``_two_precisions``: rounds of the refinement from the float32 iteration on the vectors (1e-5) before the operator is
# formed after all. A gapped spectrum's fit certifies in a few (3 at 4,000 × 30,000, σ_64/σ_65 ≈ 5.4); on the flat
# spectra of the 4x-episodes benchmark's 25,600 × 13,824 fits 40 did not, and the float64 block Krylov on the vectors
# that took over cost minutes per fit.
UNFORMED_REFINE_ROUNDS = 10


def krylov_block(n: int, k: int) -> int:
    """Columns per block of the block Krylov fits of k pairs on R^n: k + max(8, k/2) + 1 (at most n)."""
    return min(n, k + max(8, k // 2) + 1)


@dataclasses.dataclass(frozen=True)
class EigenFit:
    """The leading eigenpairs of a symmetric PSD matrix, with what certifies them."""

    values: torch.Tensor  # float64 [m]: θ_1 >= ... >= θ_m, m = k + 1 where the matrix allows, else k
    vectors: torch.Tensor  # float64 [n, k], orthonormal columns
    residuals: torch.Tensor  # float64 [k]: ||A y_i − θ_i y_i||
    route: str  # "eigh" (a full eigendecomposition) or "krylov"
    products: int  # columns multiplied by A (0 for eigh)
    # ||A y_{k+1} − θ_{k+1} y_{k+1}|| of the (k+1)-th Ritz pair: λ_{k+1} lies below θ_{k+1} + this, so the gap
    # at the fitted rank is stated with it (conservatively); 0 for a full eigendecomposition.
    next_residual: float = 0.0

    def _below(self, k: int) -> float:
        """An upper bound on λ_{k+1} (θ_{k+1}, plus the residual at the fitted rank)."""
        extra = self.next_residual if k == self.vectors.shape[1] else 0.0
        return float(self.values[k].clamp_min(0)) + extra

    def gap(self, k: int) -> float | None:
        """σ_k / σ_{k+1} (singular values σ = sqrt(θ)); None where θ_{k+1} is not known."""
        if k >= self.values.numel():
            return None
        lo = self._below(k)
        hi = float(self.values[k - 1].clamp_min(0))
        return math.inf if lo == 0 and hi > 0 else (math.sqrt(max(hi, lo) / lo) if lo > 0 else 1.0)

    def angle_bound(self, k: int) -> float | None:
        """Davis–Kahan bound on sin of the largest angle between span(y_1..y_k) and the exact subspace."""
        if k >= self.values.numel():
            return None
        gap = float(self.values[k - 1]) - self._below(k)
        res = float(self.residuals[:k].norm())
        if gap <= 0:  # a repeated eigenvalue at k: no bound below the trivial one
            return 1.0 if res > 0 or float(self.values[k - 1]) > 0 else 0.0
        return min(1.0, res / gap)

    def relative_residual(self) -> float:
        """max_i ||M v_i − σ_i u_i|| / σ_1 for the singular triplets (M Mᵀ = A): the eigen residual over σ_i σ_1."""
        top = float(self.values[0].clamp_min(0))
        if top == 0:
            return 0.0
        k = self.residuals.numel()
        sig = self.values[:k].clamp_min(0).sqrt()
        ok = sig > 0
        if not bool(ok.any()):
            return 0.0
        return float((self.residuals[ok] / sig[ok]).max() / math.sqrt(top))


def dense_eigenpairs(a: torch.Tensor, k: int) -> EigenFit:
    """The leading ``k`` eigenpairs (and θ_{k+1}) of the symmetric PSD float64 matrix ``a`` by a full eigendecomposition."""
    n = a.shape[0]
    if not 1 <= k <= n:
        raise UserInputError(f"rank {k} is not feasible for a {n} × {n} matrix")
    sym = (a + a.T) / 2
    vals, vecs = torch.linalg.eigh(sym)
    vals, vecs = vals.flip(0), vecs.flip(1)
    y = vecs[:, :k].contiguous()
    res = (sym @ y - y * vals[:k]).norm(dim=0)
    return EigenFit(vals[: min(n, k + 1)].clone(), y, res, "eigh", 0)


def top_eigenpairs(
    apply: Callable[[torch.Tensor], torch.Tensor],
    n: int,
    k: int,
    seed: int,
    tol: float = KRYLOV_TOLERANCE,
    dense: Callable[[], torch.Tensor] | None = None,
    budget: int | None = None,
    start: torch.Tensor | None = None,
    fallback: bool = True,
    ritz_block: bool = False,
    slow: bool = False,
    dtype: torch.dtype = torch.float64,
) -> EigenFit:
    """Leading ``k`` eigenpairs (and θ_{k+1}) of a symmetric PSD operator ``A`` on R^n.

    Restarted block Krylov with full reorthogonalisation, all in float64: the
    Krylov space [Q, AQ, A²Q, ...] of a seeded Gaussian block of b = k + max(8, k/2) + 1
    columns grows until the Rayleigh–Ritz pairs satisfy max_i ||A y_i − θ_i y_i|| <=
    ``tol`` · θ_1 (i <= k + 1), restarting from its leading b Ritz vectors when it reaches 8 blocks
    (with ``slow``, for a spectrum without a gap near k: checked first after ``KRYLOV_CHECK_EVERY`` blocks, then
    after half the blocks the residual's decay predicts it still needs (:func:`_blocks_to_next_check`), and
    before a restart, restarting from its leading 2b Ritz vectors at ``KRYLOV_BLOCKS`` blocks, or 8 where
    that space would exceed ``KRYLOV_MAX_BYTES``).
    Where n is small against the block (n <= 16 b), or the iteration has not
    converged after 60 restarts or within ``budget`` products (a spectrum without a
    gap near k converges slowly, and a full eigendecomposition is then cheaper), the
    full eigendecomposition of ``dense()`` (A as a matrix) is taken instead.

    Args:
        apply: Q [n, b] float64 -> A Q [n, b] float64.
        dense: A as a float64 [n, n] matrix (the fallback); None builds it with ``apply``.
        budget: the most columns to multiply by A before falling back (default: no limit but the restarts).
        start: float64 [n, j] columns to start from (a good guess, e.g. a lower-precision fit), completed to
            the block with seeded Gaussian columns.
        fallback: False returns the Ritz pairs reached (unconverged) where the budget or the restarts run out,
            instead of the full eigendecomposition.
        ritz_block: a start for a more precise iteration, not a result: return, converged or not, the leading b
            Ritz pairs reached (``vectors`` [n, b], ``values`` and ``residuals`` [b]) without the final
            certificate pass; implies ``fallback=False``.
        slow: the larger Krylov space, kept at restarts and checked less often, for a flat spectrum.
        dtype: the precision of the Krylov basis, its image and ``apply`` (which then takes and returns it); the
            projected matrix and its eigendecomposition stay float64. float32 is for a rough start only (its
            residuals stop near 5e-7 θ_1): it requires ``ritz_block``, whose vectors it returns in float64.
    """
    if not 1 <= k <= n:
        raise UserInputError(f"rank {k} is not feasible for an operator of size {n}")
    if dtype != torch.float64 and not ritz_block:
        raise ValueError("a Krylov basis below float64 is a rough start only: pass ritz_block=True")
    b = krylov_block(n, k)
    m = min(n, k + 1)

    def _eigh() -> EigenFit:
        return dense_eigenpairs(dense() if dense is not None else apply(torch.eye(n, dtype=torch.float64)), k)

    def _reached(theta: torch.Tensor, y: torch.Tensor, res: torch.Tensor, products: int) -> EigenFit:
        """The Ritz pairs an unconverged iteration reached (``fallback=False``)."""
        if ritz_block:  # the leading b Ritz pairs of the current Krylov space (basis[:, :c], its image, its s)
            nb = min(b, c)
            sb = s[:, :nb].to(dtype)
            yb, ayb = basis[:, :c] @ sb, image[:, :c] @ sb
            rb = (ayb - yb * theta[:nb].to(dtype)).norm(dim=0).to(torch.float64)
            return EigenFit(theta[:nb].clone(), yb.to(torch.float64), rb, "krylov", products)
        return EigenFit(theta[:m].clone(), y[:, :k].contiguous(), res[:k].clone(), "krylov", products,
                        float(res[k]) if m > k else 0.0)  # fmt: skip

    if n <= 16 * b:  # the Krylov space (up to 12 blocks) would be a large part of R^n: a full eigh is cheaper
        return _eigh()
    gen = torch.Generator().manual_seed(seed)
    blocks = KRYLOV_BLOCKS if slow and 16 * n * KRYLOV_BLOCKS * b <= KRYLOV_MAX_BYTES else 8
    cap = blocks * b  # columns of the Krylov space before a restart
    keep = min(2 * b, cap - b) if slow else b  # Ritz vectors a restart keeps
    every = KRYLOV_CHECK_EVERY if slow else 1  # blocks added before the next Rayleigh–Ritz check
    history: list[tuple[int, float]] = []  # slow: (products, log10 max relative residual) at each check
    basis = torch.empty(n, cap, dtype=dtype)
    image = torch.empty(n, cap, dtype=dtype)
    t = torch.empty(cap, cap, dtype=torch.float64)
    q = torch.randn(n, b, generator=gen, dtype=torch.float64)
    if start is not None:
        j = min(b, start.shape[1])
        q[:, :j] = start[:, :j]
    q = _orthonormal(q).to(dtype)
    basis[:, :b], image[:, :b] = q, apply(q)
    t[:b, :b] = q.T @ image[:, :b]
    c, products = b, b
    for _ in range(60):
        grown = 0  # blocks added since the last Rayleigh–Ritz check
        while True:
            full = c + b > cap or c + b > n
            if not full and grown < every:
                w = image[:, c - b : c]
                for _ in range(2):  # block Gram–Schmidt twice ("twice is enough"), then within the block
                    w = w - basis[:, :c] @ (basis[:, :c].T @ w)
                    w = _orthonormal(w)
                basis[:, c : c + b], image[:, c : c + b] = w, apply(w)
                t[: c + b, c : c + b] = basis[:, : c + b].T @ image[:, c : c + b]
                t[c : c + b, :c] = t[:c, c : c + b].T
                c += b
                products += b
                grown += 1
                continue
            grown = 0
            tc = t[:c, :c]
            theta, s = torch.linalg.eigh((tc + tc.T) / 2)
            theta, s = theta.flip(0), s.flip(1)
            # θ_{k+1} only bounds the gap the certificate states (it may sit at the top of a dense bulk, where
            # it converges slowly): its residual need only be small against that gap.
            sm = s[:, :m].to(dtype)
            y, ay = basis[:, :c] @ sm, image[:, :c] @ sm
            res = (ay - y * theta[:m].to(dtype)).norm(dim=0).to(torch.float64)
            top = float(theta[0].clamp_min(0))
            nxt = float(res[k]) if m > k else 0.0
            # Enough for the gap: within a tenth of θ_k − θ_{k+1}, or 1e-3 of θ_{k+1} where that gap is tiny.
            enough = max(0.1 * float(theta[k - 1] - theta[k]), 1e-3 * float(theta[k].clamp_min(0)), tol * top) if m > k else 0
            if top == 0 or (float(res[:k].max()) <= tol * top and (m == k or nxt <= enough)):
                if ritz_block:
                    return _reached(theta, y, res, products)
                # The certificate from A itself, not from the products the restarts carried along.
                y = y.contiguous()
                res = (apply(y) - y * theta[:m]).norm(dim=0)
                nxt = float(res[k]) if m > k else 0.0
                return EigenFit(theta[:m].clone(), y[:, :k].contiguous(), res[:k].clone(), "krylov", products + m, nxt)
            if budget is not None and products >= budget:
                return _eigh() if fallback and not ritz_block else _reached(theta, y, res, products)
            if slow:
                history.append((products, math.log10(max(float(res[:k].max()) / top, 1e-300))))
                if dtype != torch.float64 and _stalled(history):
                    return _reached(theta, y, res, products)
                every = _blocks_to_next_check(history, tol, b)
            if full:
                break
        # Thick restart from the leading Ritz vectors (2b where c allows); A of them is known: A (K s) = (A K) s.
        kept = min(keep, c)
        sk = s[:, :kept].to(dtype)
        q, aq = basis[:, :c] @ sk, image[:, :c] @ sk
        r = _orthonormalizer(q)
        q, aq = q @ r, aq @ r
        basis[:, :kept], image[:, :kept] = q, aq
        t[:kept, :kept] = q.T @ aq
        c = kept
    if ritz_block:  # the loop ended on a thick restart: basis[:, :b] holds the leading b Ritz vectors
        q, aq = basis[:, :b].to(torch.float64), image[:, :b].to(torch.float64)
        theta_b = (q * aq).sum(dim=0)
        return EigenFit(theta_b, q, (aq - q * theta_b).norm(dim=0), "krylov", products)
    return _eigh() if fallback else _reached(theta, y, res, products)


def _blocks_to_next_check(history: Sequence[tuple[int, float]], tol: float, b: int) -> int:
    """Blocks to add before the next Rayleigh–Ritz check of a slow fit: half of those the residual's decay over the
    last two checks (decades per product, log-linear) predicts it needs to reach ``tol``, at least
    KRYLOV_CHECK_EVERY, so that the checks close in on convergence geometrically instead of coming at a fixed
    interval. A check (an eigendecomposition of the projected matrix, up to 1,164 × 1,164, and two products with
    the basis) took 0.06–0.45 s against 0.32 s for one block of products on a 6,400-row fit (one thread); a
    restart checks regardless."""
    if len(history) < 2:
        return KRYLOV_CHECK_EVERY
    (p0, r0), (p1, r1) = history[-2], history[-1]
    rate = (r0 - r1) / max(p1 - p0, 1)
    if not rate > 0:
        return KRYLOV_CHECK_EVERY
    need = (r1 - math.log10(tol)) / rate  # products, at the last rate
    return max(KRYLOV_CHECK_EVERY, int(0.5 * need / b))


def _stalled(history: Sequence[tuple[int, float]]) -> bool:
    """A lower-precision iteration at its rounding floor: below 1e-4 the last two checks each gained under 0.02
    decades (a flat spectrum's fits gain ~0.5 decades between checks there; float32 stops near 5e-7 on the
    paper-scale benchmark's 6,400-row fits). One check without gain is not enough: from a warm start the first
    checks may gain nothing while the space grows. A 25,600 × 13,824 fit's formed phase, started from the vectors'
    2.6e-5, checked 1.57e-5 and then 1.66e-5; stopped there, its refinement did not certify it in 40 rounds and the
    float64 block Krylov on the vectors that took over cost ~190 s of the fit's 368 s. Going on, it reached 5.4e-7
    after 1,358 products (17.7 s)."""
    return (len(history) >= 3 and history[-1][1] < -4
            and all(history[i][1] > history[i - 1][1] - 0.02 for i in (-1, -2)))  # fmt: skip


def _orthonormalizer(w: torch.Tensor) -> torch.Tensor:
    """R⁻¹ with w R⁻¹ orthonormal (Cholesky of wᵀw; Householder where that fails)."""
    chol, info = torch.linalg.cholesky_ex(w.T @ w)
    if int(info) != 0:
        q, r = torch.linalg.qr(w)
        return torch.linalg.solve_triangular(r, torch.eye(r.shape[0], dtype=w.dtype), upper=True)
    return torch.linalg.solve_triangular(chol.T, torch.eye(chol.shape[0], dtype=w.dtype), upper=True)


def _orthonormal(w: torch.Tensor) -> torch.Tensor:
    """An orthonormal basis of w's columns: Cholesky QR, Householder QR where the Gram matrix is not definite."""
    chol, info = torch.linalg.cholesky_ex(w.T @ w)
    if int(info) != 0:
        return torch.linalg.qr(w)[0]
    return torch.linalg.solve_triangular(chol.T, w, upper=True, left=False)


def fast_singular_subspace(x: torch.Tensor, k: int, seed: int = 0,
                           tol: float = KRYLOV_TOLERANCE) -> tuple[torch.Tensor, torch.Tensor, EigenFit]:  # fmt: skip
    """:func:`top_singular_subspace` by block Krylov: (U float64 [D, k], σ float64 [k], its certificate).

    The operator is the smaller of XᵀX (D <= n) and X Xᵀ (D > n), applied in row blocks
    of ``x`` without forming it (where forming it costs less, it is formed); a float32
    ``x`` is iterated first with float32 products (no conversion of the data) to 1e-5,
    then in float64 from those Ritz vectors to ``tol``; where the float32 iteration is
    slow (a flat spectrum: ``FORM_AFTER``), the operator is formed in float32 and the
    iteration goes on with it; for D > n the basis is mapped back, U = Xᵀ V Σ⁻¹, in one
    more pass. Memory beyond ``x``: one float64 block, the Krylov space (k + max(8, k/2)
    + 1 columns per block, at most 12 blocks) and, where formed, the float32 operator
    (min(n, D)², at most the size of ``x``).
    """
    n, d = x.shape
    if not 1 <= k <= min(n, d):
        raise UserInputError(f"rank {k} is not feasible for {n} change vectors of dimension {d} (max {min(n, d)})")
    b = krylov_block(min(n, d), k)
    if 2 * min(n, d) <= 60 * b:
        # Forming XᵀX or X Xᵀ once (2 m·n·D operations, m = min(n, D)) costs less than ~15 implicit products
        # (4 n·D·b each): the exact route's matrix, its top eigenpairs taken as top_eigenpairs takes them.
        return _dense_fast(x, k, seed, tol)
    if d <= n:
        step = max(1, _BLOCK_ELEMENTS // d)

        def apply(q: torch.Tensor) -> torch.Tensor:  # XᵀX q, q [D, b]
            out = torch.zeros_like(q)
            for _, b in _float64_rows(x, step):
                out.addmm_(b.T, b @ q)
            return out

        def apply32_t(q: torch.Tensor) -> torch.Tensor:  # the same in float32 products: no conversion of x
            return (x.T @ (x @ q.to(torch.float32))).to(torch.float64)

        fit = _two_precisions(apply, apply32_t if x.dtype == torch.float32 else None, d, k, seed, tol,
                              form=lambda: _formed32(x, gram=False))  # fmt: skip
        u = fit.vectors
    else:
        rows = max(1, _BLOCK_ELEMENTS // d)

        last: dict[str, torch.Tensor] = {}

        def apply(q: torch.Tensor) -> torch.Tensor:  # X (Xᵀ q), q [n, b], in contiguous row blocks
            xtq = torch.zeros(d, q.shape[1], dtype=torch.float64)
            for i, blk in _float64_rows(x, rows):
                xtq.addmm_(blk.T, q[i : i + blk.shape[0]])
            last.update(q=q, xtq=xtq)  # the certificate's last product holds Xᵀ V: U = Xᵀ V Σ⁻¹ comes free
            out = torch.empty_like(q)
            for i, blk in _float64_rows(x, rows):
                torch.mm(blk, xtq, out=out[i : i + blk.shape[0]])
            return out

        def apply32(q: torch.Tensor) -> torch.Tensor:  # the same in float32 products: no conversion of x
            return (x @ (x.T @ q.to(torch.float32))).to(torch.float64)

        fit = _two_precisions(apply, apply32 if x.dtype == torch.float32 else None, n, k, seed, tol,
                              form=lambda: _formed32(x, gram=True))  # fmt: skip
        theta = fit.values[:k].clamp_min(0)
        if bool((theta <= theta[0] * 1e-20).any()):
            u, s = top_singular_subspace(x, k)  # rank-deficient: complete the basis as the exact route does
            return u, s, fit
        q = last.get("q")
        if q is not None and q.shape[1] >= k and torch.equal(q[:, :k], fit.vectors):
            u = last["xtq"][:, :k] / theta.sqrt()
        else:
            coef = fit.vectors / theta.sqrt()
            u = torch.zeros(d, k, dtype=torch.float64)
            for i, blk in _float64_rows(x, rows):
                u.addmm_(blk.T, coef[i : i + blk.shape[0]])
    return _fix_signs(u), fit.values[:k].clamp_min(0).sqrt(), fit


def _float64_rows(x: torch.Tensor, rows: int) -> Iterator[tuple[int, torch.Tensor]]:
    """(start, float64 copy of x[start : start + rows]) for consecutive row blocks, all copied into one buffer
    (a fresh allocation per block costs page faults comparable to the products themselves at large D)."""
    if x.dtype == torch.float64:
        for i in range(0, x.shape[0], rows):
            yield i, x[i : i + rows]
        return
    buf = torch.empty(min(rows, x.shape[0]), x.shape[1], dtype=torch.float64)
    for i in range(0, x.shape[0], rows):
        m = min(rows, x.shape[0] - i)
        yield i, buf[:m].copy_(x[i : i + m])


def _dense_fast(x: torch.Tensor, k: int, seed: int, tol: float) -> tuple[torch.Tensor, torch.Tensor, EigenFit]:
    """:func:`fast_singular_subspace` through the formed second-moment (D <= n) or Gram (D > n) matrix."""
    n, d = x.shape
    if d <= n:
        a = torch.zeros(d, d, dtype=torch.float64)
        step = max(1, _BLOCK_ELEMENTS // d)
        for i in range(0, n, step):
            blk = x[i : i + step].to(torch.float64)
            a += blk.T @ blk
        fit = top_eigenpairs(lambda q: a @ q, d, k, seed, tol, dense=lambda: a, budget=3 * d)
        return _fix_signs(fit.vectors), fit.values[:k].clamp_min(0).sqrt(), fit
    g = torch.zeros(n, n, dtype=torch.float64)
    step = max(1, _BLOCK_ELEMENTS // n)
    for j in range(0, d, step):
        blk = x[:, j : j + step].to(torch.float64)
        g += blk @ blk.T
    fit = top_eigenpairs(lambda q: g @ q, n, k, seed, tol, dense=lambda: g, budget=3 * n)
    theta = fit.values[:k].clamp_min(0)
    if bool((theta <= theta[0] * 1e-20).any()):
        u, sv = top_singular_subspace(x, k)
        return u, sv, fit
    coef = fit.vectors / theta.sqrt()
    u = torch.empty(d, k, dtype=torch.float64)
    for j in range(0, d, step):
        u[j : j + step] = x[:, j : j + step].to(torch.float64).T @ coef
    return _fix_signs(u), theta.sqrt(), fit


def mixed_top_eigenpairs(a: torch.Tensor, k: int, seed: int, tol: float = KRYLOV_TOLERANCE,
                         start: torch.Tensor | None = None) -> EigenFit:  # fmt: skip
    """:func:`top_eigenpairs` of a formed float64 PSD matrix ``a`` (a flat spectrum: ``slow``), most of it in float32.

    A block Krylov whose basis, image and products are float32 (half the memory traffic of every step) runs to
    ``MIXED_ROUGH_TOLERANCE`` or its rounding floor (:func:`_stalled`); from its leading k + 1 Ritz vectors
    :func:`_refine` with conjugate directions reaches ``tol`` with two float64 products of them, and a float64
    block Krylov from the same vectors takes over where it does not. The certificate is float64's. Where the
    matrix is small against the block a full eigendecomposition is taken, as :func:`top_eigenpairs` does.
    """
    n = a.shape[0]
    if not 1 <= k <= n:
        raise UserInputError(f"rank {k} is not feasible for an operator of size {n}")
    if n <= 16 * krylov_block(n, k):  # as top_eigenpairs decides, before a float32 basis is made
        return dense_eigenpairs(a, k)
    a32 = a.to(torch.float32)
    rough = top_eigenpairs(lambda q: a32 @ q, n, k, seed, MIXED_ROUGH_TOLERANCE, budget=3 * n, start=start,
                           ritz_block=True, slow=True, dtype=torch.float32)  # fmt: skip
    fine = _refine(lambda q: a @ q, lambda q: (a32 @ q.to(torch.float32)).to(torch.float64),
                   rough.vectors[:, : min(n, k + 1)], k, tol)  # fmt: skip
    if fine is None:
        fine = top_eigenpairs(lambda q: a @ q, n, k, seed, tol, dense=lambda: a, budget=3 * n, start=rough.vectors,
                              slow=True)  # fmt: skip
    return dataclasses.replace(fine, products=fine.products + rough.products)


def _two_precisions(apply: Callable[[torch.Tensor], torch.Tensor], apply32: Callable[[torch.Tensor], torch.Tensor] | None,
                    n: int, k: int, seed: int, tol: float,
                    form: Callable[[], torch.Tensor] | None = None) -> EigenFit:  # fmt: skip
    """Block Krylov first with float32 products (to 1e-5, about where their rounding stops it), then in float64 from
    those Ritz vectors to ``tol`` (:func:`_refine` with conjugate directions; on a 6,400 × 13,824 flat-space fit of
    the paper-scale benchmark 2,479 products and 26.6 s against 3,460 and 48.1 s without them, where the refinement
    gave up after 8 rounds and a float64 block Krylov took over): most products avoid converting the data, and the
    certificate is float64's.

    ``form`` returns the operator as a float32 [n, n] matrix. Where the float32 iteration on the vectors has not
    converged after ``FORM_AFTER`` · n products (about what forming the matrix costs: a spectrum without a gap near
    k, which needs thousands), the matrix is formed and the iteration goes on with it from the Ritz vectors reached,
    as :func:`mixed_top_eigenpairs` does, and the refinement's float32 products are the matrix's too: on a flat
    spectrum a product with the formed matrix costs min(n, D) / (2 max(n, D)) of one with the vectors. Where the
    iteration on the vectors did reach 1e-5 but the refinement does not certify the fit from there within
    ``UNFORMED_REFINE_ROUNDS`` (a spectrum converging on the vectors, but too flat below k for the refinement), the
    matrix is formed then, and the refinement starts again from the formed iteration.
    """
    if apply32 is None:
        return top_eigenpairs(apply, n, k, seed, tol)
    b = krylov_block(n, k)
    # k pairs only: the (k+1)-th sits at the top of the bulk below the gap and converges slowly; the float64 phase
    # needs it only to bound the gap (to a tenth of it), and asking it of the float32 phase doubled that phase
    # (948 products against 453 at D = 10^5, bench/bench_geometry.py --only wide).
    budget = 40 * b if form is None else min(40 * b, max(4 * b, int(FORM_AFTER * n)))
    rough = top_eigenpairs(apply32, n, k, seed, 1e-5, budget=budget, ritz_block=True)
    products = rough.products

    def formed(start: torch.Tensor) -> tuple[EigenFit, Callable[[torch.Tensor], torch.Tensor]]:
        """The float32 iteration with the formed operator from ``start``, and that operator's product."""
        assert form is not None
        a32 = form()
        fit = top_eigenpairs(lambda q: a32 @ q, n, k, seed, MIXED_ROUGH_TOLERANCE, budget=3 * n, start=start,
                             ritz_block=True, slow=True, dtype=torch.float32)  # fmt: skip
        return fit, lambda q: (a32 @ q.to(torch.float32)).to(torch.float64)

    top = float(rough.values[0].clamp_min(0))
    unformed = form is not None and float(rough.residuals[:k].max()) <= 1e-5 * top
    if form is not None and not unformed:
        rough, apply32 = formed(rough.vectors)
        products += rough.products
    fine = _refine(apply, apply32, rough.vectors[:, : min(n, k + 1)], k, tol,
                   rounds=UNFORMED_REFINE_ROUNDS if unformed else REFINE_ROUNDS)  # fmt: skip
    if fine is None and unformed:
        # The iteration on the vectors reached 1e-5, but the spectrum is too flat for the refinement from there: the
        # operator is formed after all, and the refinement starts again from the formed iteration's Ritz vectors.
        rough, apply32 = formed(rough.vectors)
        products += rough.products
        fine = _refine(apply, apply32, rough.vectors[:, : min(n, k + 1)], k, tol)
    if fine is None:  # not certified within its iterations: the float64 block Krylov from the same start
        fine = top_eigenpairs(apply, n, k, seed, tol, start=rough.vectors)
    return dataclasses.replace(fine, products=fine.products + products)


def _formed32(x: torch.Tensor, gram: bool, block: int = 1024) -> torch.Tensor:
    """x xᵀ (``gram``) or xᵀ x of a float32 ``x`` as an exactly symmetric float32 matrix: the row blocks on and above
    the diagonal are multiplied (each entry one float32 product over all of x's other axis), the rest is their
    transpose. It is at most the size of ``x`` (min(n, D)² <= n · D)."""
    y = x if gram else x.T  # the inner products of y's rows (a view: no copy of x)
    m = y.shape[0]
    out = torch.empty(m, m, dtype=x.dtype)
    for i in range(0, m, block):
        r = y[i : i + block] @ y[i:].T
        j = min(block, m - i)
        out[i : i + j, i:] = r
        out[i:, i : i + j] = r.T
        out[i : i + j, i : i + j] = (r[:, :j] + r[:, :j].T) / 2
    return out


def _refine(apply: Callable[[torch.Tensor], torch.Tensor], apply32: Callable[[torch.Tensor], torch.Tensor],
            start: torch.Tensor, k: int, tol: float, rounds: int = REFINE_ROUNDS,
            conjugate: bool = True) -> EigenFit | None:  # fmt: skip
    """Refine the m = k + 1 Ritz pairs of a float32 iteration to ``tol`` with two float64 products in all.

    Rayleigh–Ritz on [Y, W], W the residuals' directions orthogonal to Y. A Y is taken once in float64; A W in
    float32: the Ritz vectors' weights on W are of the size of the residuals, so the rounding of those products
    enters the images only times that size (about 1e-7 of 1e-6 after the float32 phase), far below ``tol``, while
    the images of Y's part stay the float64 products' combinations. Once the residuals so computed meet ``tol``,
    A is applied in float64 to the Ritz vectors themselves: the certificate is that product's, and a refinement it
    does not certify goes on from it. Returns None where ``rounds`` do not certify it (the caller then iterates
    in float64 alone). With ``conjugate`` (the default) each round's basis also holds the previous round's step outside the Ritz
    vectors (its image a combination of known ones, no product), as in LOBPCG: on a flat spectrum this converges in
    a few rounds where the residuals alone take dozens.
    """
    m = start.shape[1]
    y = _orthonormal(start)
    ay = apply(y)
    products = m
    p = ap = None
    for _ in range(rounds):
        t = y.T @ ay
        theta, s = torch.linalg.eigh((t + t.T) / 2)
        theta, s = theta.flip(0), s.flip(1)
        y, ay = y @ s, ay @ s
        r = ay - y * theta
        res = r.norm(dim=0)
        top = float(theta[0].clamp_min(0))
        nxt = float(res[k]) if m > k else 0.0
        enough = max(0.1 * float(theta[k - 1] - theta[k]), 1e-3 * float(theta[k].clamp_min(0)), tol * top) if m > k else 0
        if top == 0 or (float(res[:k].max()) <= tol * top and nxt <= enough):
            y = y.contiguous()
            ay = apply(y)  # the certificate: A of the Ritz vectors themselves, in float64
            products += m
            theta = (y * ay).sum(dim=0)
            res = (ay - y * theta).norm(dim=0)
            nxt = float(res[k]) if m > k else 0.0
            if top == 0 or (float(res[:k].max()) <= tol * top and nxt <= enough):
                return EigenFit(theta.clone(), y[:, :k].contiguous(), res[:k].clone(), "krylov", products, nxt)
            continue
        # Expand by the residuals of the pairs not yet converged (the (k+1)-th only while it is above its bound).
        open_ = res > tol * top
        if m > k and nxt <= enough:
            open_[k] = False
        w = r[:, open_]
        for _ in range(2):  # orthogonal to Y twice ("twice is enough"), then within the block
            w = w - y @ (y.T @ w)
        w = _orthonormal(w)
        aw = apply32(w)
        products += w.shape[1]
        if conjugate and p is not None:
            p, ap = p[:, open_], ap[:, open_]
            for _ in range(2):
                cy, cw = y.T @ p, w.T @ p
                p, ap = p - y @ cy - w @ cw, ap - ay @ cy - aw @ cw
            # Not _orthonormalizer: a step nearly in span [Y, W] adds nothing, and is dropped rather than rebuilt by QR.
            chol, info = torch.linalg.cholesky_ex(p.T @ p)
            if int(info) == 0 and float(chol.diagonal().min()) > 1e-6 * float(chol.diagonal().max()):
                r_inv = torch.linalg.solve_triangular(chol.T, torch.eye(chol.shape[0], dtype=p.dtype), upper=True)
                w, aw = torch.cat([w, p @ r_inv], dim=1), torch.cat([aw, ap @ r_inv], dim=1)
        big, abig = torch.cat([y, w], dim=1), torch.cat([ay, aw], dim=1)
        t = big.T @ abig
        # The cross block from the float64 side (Wᵀ A Y); A W's float32 rounding stays in the W × W block.
        t[m:, :m] = w.T @ ay
        t[:m, m:] = t[m:, :m].T
        theta2, s2 = torch.linalg.eigh((t + t.T) / 2)
        s2 = s2.flip(1)[:, :m]
        y, ay = big @ s2, abig @ s2
        p, ap = w @ s2[m:], aw @ s2[m:]  # the step just taken, outside the previous Ritz vectors
    return None
