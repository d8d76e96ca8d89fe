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
