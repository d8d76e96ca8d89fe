"""Linear probes on episode-level splits (PROTOCOL.md sections 6 and 8).

* Action probe: ridge regression from a representation at the sampled clean
  frames to the flattened action chunk. Features are standardised with training
  statistics; the strength comes from ``logspace(-3, 6, 19)`` by 5-fold
  cross-validation grouped by episode inside the training episodes (total
  squared error); R² on held-out episodes per output dimension (uniform mean)
  and variance-weighted.
* Nuisance probe: multinomial logistic regression (L2) from the representation of
  a clean or perturbed view to its perturbation identity (clean + each kind); the
  strength is chosen the same way on log-loss; balanced accuracy on held-out
  episodes.

Both work in the eigenbasis of the standardised training features: with
D <= n that is the primal eigenbasis of XᵀX, with D > n the dual (kernel) form,
whose n-dimensional coordinates span the training rows. An L2-regularised linear
model's solution lies in that row span, so the reduction is exact, and in it the
ridge path for all strengths costs one eigendecomposition. The logistic path's dual
form needs coordinates Z with Z Zᵀ = X Xᵀ, not eigenvectors, and takes them from a
Cholesky factor of the kernel, rotated onto its leading directions
(:func:`kernel_coordinates`): about a fifth of an eigendecomposition's work. Its kernels
are multiplied in the features' precision (:func:`kernel_precision`), float64 where a
float32 kernel is too coarse for its factor.

The logistic fits have two solvers (``ProbeConfig.solver``). ``"path"`` (the default)
rescales the eigen coordinates by the objective's starting curvature, stops each fit at
a stated gradient tolerance (or ``max_iter``), warm-starts each fold along the
strengths from the strongest down (from its path extrapolated in log α) and stops
the path PATH_PATIENCE strengths past the cross-validation minimum; it holds every
fold's coordinates at once (the folds advance together along the path). ``"full"``
fits every strength of each fold in turn with plain L-BFGS for ``max_iter`` iterations.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from typing import Any

import torch
from tqdm import tqdm

from copper_probe._device import busy_note
from copper_probe.errors import UserInputError
from copper_probe.io.table import RepresentationTable, flatten_rep
from copper_probe.metrics.splits import episode_splits, episode_tasks, grouped_folds
from copper_probe.metrics.stats import summarize

logger = logging.getLogger(__name__)

DEFAULT_ALPHAS: tuple[float, ...] = tuple(float(a) for a in torch.logspace(-3, 6, 19, dtype=torch.float64))
LOGISTIC_SOLVERS = ("path", "full")
PATH_PATIENCE = 3  # "path": strengths fitted past the CV minimum before the path stops


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Probe settings; defaults are PROTOCOL.md's."""

    n_splits: int = 5  # episode-level splits (shared with geometry)
    test_fraction: float = 0.2  # share of each task's episodes held out
    seed: int = 0  # split j uses seed + j; its CV folds use the same seed
    alphas: tuple[float, ...] = DEFAULT_ALPHAS  # L2 strengths searched
    cv_folds: int = 5  # grouped folds inside the training episodes
    max_iter: int = 100  # L-BFGS iterations at most per logistic fit (both solvers: "path" is never slower per fit)
    solver: str = "path"  # logistic fits: "path" (preconditioned, to ``tol``, path stopped past the CV minimum)
    #                       or "full" (every strength, plain L-BFGS for max_iter iterations)
    tol: float = 1e-4  # "path": largest preconditioned gradient component at which a fit stops

    def __post_init__(self) -> None:
        if self.solver not in LOGISTIC_SOLVERS:
            raise UserInputError(f"probe solver must be one of {', '.join(LOGISTIC_SOLVERS)}, got {self.solver!r}")
        if not 0 < self.tol < math.inf:
            raise UserInputError.setting("ProbeConfig", "tol", self.tol, "a finite number > 0 (the largest preconditioned "
                                         "gradient component at which a logistic fit stops)", "e.g. 1e-4")  # fmt: skip
        if not self.alphas or any(not a > 0 for a in self.alphas):
            raise UserInputError(f"probe strengths must be positive, got {list(self.alphas)}")
        if self.cv_folds < 2:
            raise UserInputError(f"cross-validation needs >= 2 folds, got {self.cv_folds}")
        if self.max_iter < 1:
            raise UserInputError.setting("ProbeConfig", "max_iter", self.max_iter, "an integer >= 1 (L-BFGS iterations "
                                         "at most per logistic fit)", "e.g. 100")  # fmt: skip


def parse_rep(rep: str) -> list[str]:
    """``"z+v"`` -> ``["z", "v"]``."""
    parts = [p.strip() for p in rep.split("+")]
    if not all(parts) or len(set(parts)) != len(parts):
        raise UserInputError.setting("probe", "rep", rep, "a representation or a '+'-joined list of distinct ones (e.g. z+v)")
    return parts


def probe_features(table: RepresentationTable, rep: str, perturbed: bool) -> torch.Tensor:
    """Flattened (and, for ``a+b``, concatenated) features: clean [N, D] or perturbed [M, D]."""
    parts = parse_rep(rep)
    if perturbed:
        p = None
        for r in parts:
            p = table.require_perturbed(r)
        assert p is not None
        return torch.cat([flatten_rep(r, p.reps[r]) for r in parts], dim=1)
    return torch.cat([flatten_rep(r, table.require_rep(r)) for r in parts], dim=1)


def training_sd(x_train: torch.Tensor) -> torch.Tensor:
    """The per-feature sd that :func:`standardize` divides by: float64, ddof 0, 1 where it is 0."""
    sd = x_train.to(torch.float64).std(dim=0, correction=0)
    return torch.where(sd > 0, sd, torch.ones_like(sd))


def standardize(x_train: torch.Tensor, *others: torch.Tensor, dtype: torch.dtype = torch.float64) -> list[torch.Tensor]:
    """(x − mean) / sd with training statistics (sd with ddof 0), in ``dtype`` (float64 by default).

    The statistics are float64 whatever ``dtype``; in float32 (for features that arrived in float32 or lower,
    :func:`kernel_precision`) the centred values are rounded to about the features' own precision.
    A feature constant on the training rows has sd 0; it is centred only (its sd set
    to 1), since it carries nothing a linear model could use.
    """
    mu = x_train.to(torch.float64).mean(dim=0)
    sd = training_sd(x_train)
    if dtype != torch.float64:
        mu, inv = mu.to(dtype), (1.0 / sd).to(dtype)
        return [(x.to(dtype) - mu).mul_(inv) for x in (x_train, *others)]
    return [(x.to(torch.float64) - mu) / sd for x in (x_train, *others)]


def kernel_precision(x: torch.Tensor) -> torch.dtype:
    """The precision of the dual route's kernel products for features ``x``: float64 for float64 features, else
    float32, the features' own precision or more (as the geometry's products: an export's float32 rows carry a
    rounding of ~6e-8 of each value; a float32 kernel of 6,144 standardised rows of 13,824 features is off by ~5e-7
    of its diagonal in norm, measured, and float32 products run ~1.7x faster than float64 here)."""
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def eigen_coordinates(x_train: torch.Tensor, *others: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Coordinates in the eigenbasis of XᵀX restricted to its non-null part.

    Args:
        x_train: float64 [n, D] standardised training features.
        others: float64 [m, D] features to map the same way.

    Returns:
        (eigenvalues λ [r], [x_train coords [n, r], *other coords]); the training
        coordinates satisfy Zᵀ Z = diag(λ).
    """
    n, d = x_train.shape
    if d <= n:
        lam, q = torch.linalg.eigh(x_train.T @ x_train)  # (D,), (D, D)
        keep = lam > lam.max().clamp_min(0) * 1e-12
        q, lam = q[:, keep], lam[keep]
        return lam, [x @ q for x in (x_train, *others)]
    lam, v = torch.linalg.eigh(x_train @ x_train.T)  # dual: (n,), (n, n)
    keep = lam > lam.max().clamp_min(0) * 1e-12
    v, lam = v[:, keep], lam[keep]
    scale = v / lam.sqrt()  # (n, r)
    # Z = X Xᵀ V / sqrt(λ): the kernel against the training rows, never a D × r basis. For the training rows
    # themselves X Xᵀ V = V Λ, so Z = V sqrt(λ) without forming the Gram a second time (at D = 13,824 and 6,144
    # rows that product is ~1e12 operations per fold).
    return lam, [v * lam.sqrt(), *((x @ x_train.T) @ scale for x in others)]


KERNEL_ROWS = 1024  # row blocks of the kernel X Xᵀ: only the blocks on and below the diagonal are multiplied
ROTATION_RANK = 256  # leading directions the dual coordinates are rotated onto (their exact curvature scale)
ROTATION_POWER = 3  # subspace-iteration products with the kernel that estimate those directions
ROTATION_SEED = 0  # the subspace iteration's Gaussian start (fixed: the coordinates are deterministic)
PIVOT_FLOOR = 1e-10  # smallest squared Cholesky pivot, relative to the kernel's largest diagonal, that is kept
# The same for a kernel of float32 products: its rounding (~5e-7 of the diagonal in norm at 13,824 features) must stay
# below ~1e-3 of every pivot², so that no direction of the factor is mostly rounding; else the kernel is multiplied
# again in float64 (and PIVOT_FLOOR applies).
PIVOT_FLOOR_FLOAT32 = 1e-4


def symmetric_gram(x: torch.Tensor, rows: int = KERNEL_ROWS) -> torch.Tensor:
    """X Xᵀ [n, n] as float64 from the row blocks on and below the diagonal (about half the products of
    ``x @ x.T``), mirrored block by block; exactly symmetric. The products are taken in x's precision."""
    n = x.shape[0]
    out = torch.empty(n, n, dtype=torch.float64)
    for i in range(0, n, rows):
        j = min(i + rows, n)
        blk = x[i:j] @ x[:j].T  # [rows, j]: the blocks left of and on the diagonal
        out[i:j, :j] = blk
        out[:i, i:j] = out[i:j, :i].T  # their mirror above the diagonal
        d = out[i:j, i:j]
        d.copy_(torch.tril(d) + torch.tril(d, diagonal=-1).T)  # the diagonal block from its lower triangle
    return out


def kernel_coordinates(
    x_train: torch.Tensor, *others: torch.Tensor, rank: int = ROTATION_RANK, power: int = ROTATION_POWER,
    products: torch.dtype = torch.float64, record: dict[str, int] | None = None,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Dual coordinates Z [n, n] of centred training rows (Z Zᵀ = X Xᵀ) from a Cholesky factor, no eigendecomposition.

    The kernel of centred rows is singular (K 1 = 0), so the factor is that of K + c 11ᵀ (c its mean
    diagonal), the kernel of the rows with one constant feature √c appended: L Lᵀ = K + c 11ᵀ. Its rows
    L = X̃ B with B = X̃ᵀ L⁻ᵀ, whose columns are orthonormal (BᵀB = I), so a model z W on them is the model
    X̃ (B W) with the same penalty ||W||²; the constant feature's weight is the intercept's, which costs
    nothing, so at the optimum it is 0 and the fit is that of X itself. Centred on their mean (a shift the
    intercept takes), the coordinates satisfy Z Zᵀ = K exactly. Other rows x map to (x X̃ᵀ + c) L⁻ᵀ, shifted the
    same way.

    The coordinates are then rotated, by an orthogonal Q (``rank`` Householder reflections, orthogonal to
    rounding whatever they were built from), so that their first ``rank`` columns lie along the leading
    right singular directions of Z, estimated by ``power`` seeded subspace-iteration products with K: there
    ZᵀZ is close to diagonal, and diag(ZᵀZ) (returned as λ) is the curvature scale the logistic fit's
    preconditioner reads (:func:`logistic_fit_preconditioned`), as the eigenvalues are in
    :func:`eigen_coordinates`. Where the factor fails (K + c 11ᵀ not numerically positive definite: rows
    that repeat, or fewer features than rows; a squared pivot at most PIVOT_FLOOR of the largest diagonal)
    this falls back to :func:`eigen_coordinates`, which drops the null directions.

    The kernels (X Xᵀ and the other rows' X_o Xᵀ, the only products with D columns) are multiplied in
    ``products`` and kept in float64; everything after them is float64. A float32 kernel is kept only where
    its factor's squared pivots all exceed PIVOT_FLOOR_FLOAT32 of the largest diagonal, so that its rounding
    is small against every direction of the factor; else it is multiplied again in float64.

    Args:
        x_train: [n, D] training features, centred (standardised) on these rows (float64, or float32 with
            ``products`` float32).
        others: [m, D] features to map the same way.
        products: the precision of the products with the features (float32: :func:`kernel_precision`).
        record: where given, counts the route taken under "float32", "float64" or "eigen" (the fallback).

    Returns:
        (λ = diag(ZᵀZ) [n], [training coordinates [n, n], *other coordinates [m, n]]).
    """
    lam, z, _, outs = _kernel_coordinates(x_train, *others, rank=rank, power=power, products=products, record=record)
    return lam, [z, *outs]


def _kernel_coordinates(
    x_train: torch.Tensor, *others: torch.Tensor, rank: int = ROTATION_RANK, power: int = ROTATION_POWER,
    products: torch.dtype = torch.float64, record: dict[str, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """:func:`kernel_coordinates` as (λ, Z, Zᵀ, [other coordinates]): Z and Zᵀ both contiguous, as the fits read them
    (the factor and the rotation come column-major, so Zᵀ is theirs without a copy)."""
    n = x_train.shape[0]
    tries = [torch.float32, torch.float64] if products == torch.float32 else [torch.float64]
    for dtype in tries:
        xp = x_train.to(dtype)
        k = symmetric_gram(xp)
        c = float(k.diagonal().mean())
        chol, info = torch.linalg.cholesky_ex(k + c)
        # A pivot d_i² is at least the kernel's smallest eigenvalue; one far below the diagonal means a (numerically)
        # singular kernel, whose factor would amplify rounding in the other rows' solves.
        floor = PIVOT_FLOOR_FLOAT32 if dtype == torch.float32 else PIVOT_FLOOR
        if int(info) == 0 and c > 0 and float(chol.diagonal().min()) ** 2 > floor * float(k.diagonal().max() + c):
            break
        logger.debug("%s kernel factor unusable (minor %d)", dtype, int(info))
    else:
        logger.debug("kernel factor unusable; eigendecomposition instead")
        if record is not None:
            record["eigen"] = record.get("eigen", 0) + 1
        lam, (z, *outs) = eigen_coordinates(x_train.to(torch.float64), *(o.to(torch.float64) for o in others))
        return lam, z, z.T.contiguous(), outs
    if record is not None:
        name = str(dtype).removeprefix("torch.")
        record[name] = record.get(name, 0) + 1
    mu = chol.mean(dim=0)
    z = chol - mu  # column-major, as cholesky_ex returns the factor (and as ormqr takes it: no copy)
    outs = [(torch.linalg.solve_triangular(chol, (x.to(dtype) @ xp.T).to(torch.float64).add_(c).T,
                                           upper=False).T - mu).contiguous() for x in others]  # fmt: skip
    del chol, xp
    rank = min(rank, n - 1)
    if rank > 0:
        g = torch.Generator().manual_seed(ROTATION_SEED)
        basis = torch.randn(n, rank + min(16, n - rank), generator=g, dtype=torch.float64)
        for _ in range(max(1, power)):
            basis = torch.linalg.qr(k @ basis).Q
        # the leading Ritz vectors, largest first
        ritz = torch.linalg.eigh(basis.T @ (k @ basis)).eigenvectors[:, -rank:].flip(1)
        reflectors, tau = torch.geqrf(z.T @ (basis @ ritz))  # right singular directions of Z: Zᵀ V
        z = torch.ormqr(reflectors, tau, z, left=False)  # column-major, as LAPACK returns it
        outs = [torch.ormqr(reflectors, tau, o, left=False).contiguous() for o in outs]
    # The fits' products read rows of Z and of Zᵀ (~2.5x slower on a transposed layout): Zᵀ of the column-major
    # Z is contiguous as it is (no copy), Z takes one.
    return (z * z).sum(dim=0), z.contiguous(), z.T.contiguous(), outs


def ridge_path(x_train: torch.Tensor, y_train: torch.Tensor, x_test: torch.Tensor, alphas: Sequence[float]) -> torch.Tensor:
    """Ridge predictions for every strength.

    Args:
        x_train: float [n, D]; y_train: float [n, O]; x_test: float [m, D].
        alphas: strengths α of the penalty α·||W||² on standardised features.

    Returns:
        float64 [len(alphas), m, O] predictions (intercept = training mean of y).
    """
    xs_tr, xs_te = standardize(x_train, x_test)
    lam, (z_tr, z_te) = eigen_coordinates(xs_tr, xs_te)
    y64 = y_train.to(torch.float64)
    ym = y64.mean(dim=0)
    zy = z_tr.T @ (y64 - ym)  # (r, O)
    a = torch.tensor(list(alphas), dtype=torch.float64)
    coef = zy.unsqueeze(0) / (lam.unsqueeze(0) + a.unsqueeze(1)).unsqueeze(2)  # (A, r, O)
    return z_te.unsqueeze(0) @ coef + ym  # (A, m, O)


def r2_scores(y: torch.Tensor, pred: torch.Tensor) -> tuple[float, float, int]:
    """(uniform R², variance-weighted R², number of constant output dims excluded).

    R² per output dimension is 1 − SS_res/SS_tot against the held-out mean; a
    dimension that is constant on the held-out rows has no R² and is excluded.
    """
    y64 = y.to(torch.float64)
    ss_res = ((y64 - pred) ** 2).sum(dim=0)
    ss_tot = ((y64 - y64.mean(dim=0)) ** 2).sum(dim=0)
    ok = ss_tot > 0
    if not bool(ok.any()):
        raise UserInputError("every action dimension is constant on the held-out episodes; R² is undefined")
    uniform = float((1 - ss_res[ok] / ss_tot[ok]).mean())
    weighted = float(1 - ss_res[ok].sum() / ss_tot[ok].sum())
    return uniform, weighted, int((~ok).sum())


def _rows_of(episode: torch.Tensor, eps: Sequence[int]) -> torch.Tensor:
    return torch.isin(episode, torch.tensor(list(eps), dtype=torch.int64))


def _fold_rows(episode: torch.Tensor, train: torch.Tensor, split: Any,
               folds: int) -> list[tuple[torch.Tensor, torch.Tensor]]:  # fmt: skip
    """(fitting rows, validation rows) of each cross-validation fold grouped by episode inside ``split``'s
    training rows ``train``."""
    out = []
    for fold in grouped_folds(split.train, folds, split.seed):
        val = train & _rows_of(episode, fold)
        out.append((train & ~val, val))
    return out


def action_probe(table: RepresentationTable, rep: str = "z", cfg: ProbeConfig = ProbeConfig()) -> dict[str, Any]:
    """``results.<rep>`` of ``probe --target action``: ``r2``, ``r2_variance_weighted`` and per-split detail.

    Rows are the sampled clean frames (those with perturbed views) when the input
    has perturbed views, else every clean row.
    """
    if table.action is None:
        raise UserInputError(
            f"{table.source.get('path', 'the input')} has no 'action' [N, H, A]; the action probe needs the action chunk of each row"
        )
    x_all = probe_features(table, rep, perturbed=False)
    if table.perturbed is not None and table.perturbed.count:
        rows = torch.unique(table.perturbed.row)
        which = "sampled"
    else:
        rows = torch.arange(table.num_rows)
        which = "all"
    x = x_all[rows]
    y = table.action[rows].reshape(rows.numel(), -1)
    episode = table.episode[rows]
    tasks = episode_tasks(episode, None if table.task is None else table.task[rows])
    splits = episode_splits(tasks, cfg.n_splits, cfg.test_fraction, cfg.seed)
    r2u, r2w, detail = [], [], []
    for s in tqdm(splits, desc=f"action probe {rep}{busy_note()}", unit="split", disable=None, leave=False):
        tr = _rows_of(episode, s.train)
        te = _rows_of(episode, s.test)
        sse = torch.zeros(len(cfg.alphas), dtype=torch.float64)
        for fit, val in _fold_rows(episode, tr, s, cfg.cv_folds):
            pred = ridge_path(x[fit], y[fit], x[val], cfg.alphas)
            sse += ((pred - y[val].to(torch.float64)) ** 2).sum(dim=(1, 2))
        best = int(torch.argmin(sse))
        pred = ridge_path(x[tr], y[tr], x[te], [cfg.alphas[best]])[0]
        u, w, excluded = r2_scores(y[te], pred)
        r2u.append(u)
        r2w.append(w)
        detail.append({"split": s.index, "alpha": cfg.alphas[best], "r2": u, "r2_variance_weighted": w,
                       "train_rows": int(tr.sum()), "test_rows": int(te.sum()), "constant_dims_excluded": excluded})
    return {
        "r2": summarize(r2u),
        "r2_variance_weighted": summarize(r2w),
        "rows": which,
        "features": int(x.shape[1]),
        "outputs": int(y.shape[1]),
        "form": "dual" if x.shape[1] > int(min(d["train_rows"] for d in detail)) else "primal",
        "splits": detail,
    }


def _logistic_fit(
    z: torch.Tensor, y: torch.Tensor, n_classes: int, alpha: float, max_iter: int,
    init: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimise Σ_i CE(z_i W + b, y_i) + α/2 ||W||² (intercept unpenalised) by L-BFGS in float64.

    The gradient is written out (softmax minus one-hot) rather than taken by autograd,
    which costs several times more on these small problems.
    """
    n, r = z.shape
    w = torch.zeros(r, n_classes, dtype=torch.float64) if init is None else init[0].clone()
    b = torch.zeros(n_classes, dtype=torch.float64) if init is None else init[1].clone()
    onehot = torch.nn.functional.one_hot(y, n_classes).to(torch.float64)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=max_iter, history_size=20,
                            tolerance_grad=1e-6, tolerance_change=1e-9, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        logp = torch.log_softmax(z @ w + b, dim=1)  # (n, C)
        # Dividing by n keeps the scale of the objective independent of the row count.
        loss = (-(onehot * logp).sum() + 0.5 * alpha * (w * w).sum()) / n
        resid = (logp.exp() - onehot) / n  # (n, C)
        w.grad = z.T @ resid + (alpha / n) * w
        b.grad = resid.sum(dim=0)
        return loss

    opt.step(closure)
    return w, b


def _logistic_path(
    x_tr: torch.Tensor, y_tr: torch.Tensor, x_te: torch.Tensor, n_classes: int, alphas: Sequence[float], max_iter: int
) -> list[torch.Tensor]:
    """Log-probabilities [m, C] on x_te for each strength (fitted strongest first, warm-started)."""
    xs_tr, xs_te = standardize(x_tr, x_te)
    _, (z_tr, z_te) = eigen_coordinates(xs_tr, xs_te)
    out: dict[int, torch.Tensor] = {}
    init = None
    for i in sorted(range(len(alphas)), key=lambda i: -alphas[i]):
        init = _logistic_fit(z_tr, y_tr, n_classes, alphas[i], max_iter, init)
        out[i] = torch.log_softmax(z_te @ init[0] + init[1], dim=1)
    return [out[i] for i in range(len(alphas))]


@dataclasses.dataclass(frozen=True)
class _Factored:
    """A penalty matrix P = Qᵀ diag(s²) Q held as its factors; problems with one Q share its products."""

    q: torch.Tensor  # [D, r]
    q_t: torch.Tensor  # [r, D] Qᵀ, contiguous
    s2: torch.Tensor  # [D]

    def matrix(self) -> torch.Tensor:
        return self.q.T @ (self.s2[:, None] * self.q)

    def diagonal(self) -> torch.Tensor:
        return (self.q * self.q).T @ self.s2


@dataclasses.dataclass
class _Problem:
    """One L2 multinomial logistic fit on (some of) the rows of shared coordinates z [n, r].

    The model of row i is (z_i − mean) W + b; the objective
    [Σ_i m_i CE((z_i − mean) W + b, y_i) + α/2 tr(Wᵀ P W)] / Σ_i m_i, with m the 0/1 ``rows``
    mask (all rows where None), ``mean`` zero where None and P the identity where ``penalty`` is None
    (a matrix, or its factors).
    """

    lam: torch.Tensor  # [r] diag of the centred fitting rows' Gram: the weights' curvature scale
    rows: torch.Tensor | None = None  # [n] bool: the fitting rows
    mean: torch.Tensor | None = None  # [r]
    penalty: torch.Tensor | _Factored | None = None  # [r, r]
    init: tuple[torch.Tensor, torch.Tensor] | None = None


class _LBFGS:
    """L-BFGS state of one problem in curvature-scaled coordinates x = (v, b), v = W h (flattened).

    The direction is the two-loop recursion's, computed in the compact form of the inverse
    Hessian (Byrd, Nocedal and Schnabel 1994): with the m stored pairs as rows of S and Y,
    R = triu(S Yᵀ), D = diag(S Yᵀ) and γ = sᵀy / yᵀy of the newest pair,
    H g = γ g + uᵀS − γ pᵀY, p = R⁻¹ S g, u = R⁻ᵀ (D p + γ Y Yᵀ p − γ Y g),
    a few dense products instead of 4m vector operations. Steps are accepted on the Armijo
    condition (where the objective's rounding hides the decrease, on the approximate Wolfe conditions),
    backtracking by safeguarded quadratic interpolation; the objective is convex, so every accepted
    pair has sᵀy >= 0, and pairs with sᵀy at most 1e-10 sᵀs are skipped.
    """

    HISTORY = 20
    C1 = 1e-4

    def __init__(self, x: torch.Tensor, tol: float, max_iter: int) -> None:
        self.x, self.tol, self.max_iter = x, tol, max_iter
        self.max_evals = max_iter * 5 // 4 + 1  # objective evaluations, line-search trials included
        self.s: list[torch.Tensor] = []
        self.y: list[torch.Tensor] = []
        self.iters, self.evals, self.done, self.converged = 0, 0, False, False
        self.f = self.g = self.d = None
        self.t, self.gtd = 1.0, 0.0

    def trial(self) -> torch.Tensor:
        return self.x if self.f is None else self.x + self.t * self.d

    def _direction(self) -> None:
        g = self.g
        if self.s:
            s, y = torch.stack(self.s), torch.stack(self.y)  # (m, dim), oldest first
            sy = s @ y.T
            gamma = float(sy[-1, -1] / (y[-1] @ y[-1]))
            r = torch.triu(sy)
            p = torch.linalg.solve_triangular(r, (s @ g)[:, None], upper=True)
            rhs = torch.diagonal(sy)[:, None] * p + gamma * (y @ (y.T @ p)) - gamma * (y @ g)[:, None]
            u = torch.linalg.solve_triangular(r.T, rhs, upper=False)
            hg = gamma * g + (u.T @ s)[0] - gamma * (p.T @ y)[0]
            self.d = -hg
        else:
            self.d = -g
        self.gtd, self.t = float(g @ self.d), 1.0
        if not self.gtd < 0:  # not a descent direction (rounding): restart from the gradient
            self.s, self.y = [], []
            self.d, self.gtd = -g, -float(g @ g)

    def _stop_if_stationary(self) -> bool:
        if float(self.g.abs().max()) <= self.tol:
            self.done = self.converged = True
        elif self.iters >= self.max_iter or self.evals >= self.max_evals:
            self.done = True
        return self.done

    def _approximately_wolfe(self, f: float, g: torch.Tensor) -> bool:
        """Hager and Zhang's (2005) approximate Wolfe test, for steps whose decrease the objective's rounding hides.

        Near the optimum the Armijo decrease, about t·|gᵀd| ~ |g|², falls below the rounding of f (1e-16 |f|): a
        gradient at 1e-9 needs f to 1e-18, and Armijo then rejects every step. The directional derivative is
        computed to far better relative accuracy; the step is accepted where f has not risen beyond its rounding
        (1e-12 |f|) and σ φ'(0) <= φ'(t) <= (2δ − 1) φ'(0), δ = 0.1, σ = 0.9 (curvature, and a decrease bound).
        """
        if f > self.f + 1e-12 * max(1.0, abs(self.f)):  # the rounding of sums of ~10^4 float64 terms
            return False
        dphi = float(g @ self.d)
        return 0.9 * self.gtd <= dphi <= -0.8 * self.gtd

    def update(self, f: float, g: torch.Tensor) -> None:
        """Take the objective and gradient at :meth:`trial`'s point."""
        self.evals += 1
        if self.f is None:  # the starting point
            self.f, self.g = f, g
            if not self._stop_if_stationary():
                self._direction()
            return
        if math.isfinite(f) and (f <= self.f + self.C1 * self.t * self.gtd or self._approximately_wolfe(f, g)):
            s, yv = self.t * self.d, g - self.g
            if float(s @ yv) > 1e-10 * float(s @ s):
                if len(self.s) == self.HISTORY:
                    del self.s[0], self.y[0]
                self.s.append(s), self.y.append(yv)
            change = abs(self.f - f)
            self.x, self.f, self.g = self.x + s, f, g
            self.iters += 1
            if self._stop_if_stationary():
                return
            if change <= 1e-14 * max(1.0, abs(f)) and float(s.abs().max()) <= 1e-14:
                self.done = True  # no progress left at this precision
                return
            self._direction()
            return
        # Backtrack: the minimiser of the quadratic through f(0), f'(0) and f(t), kept in [0.1 t, 0.5 t].
        denom = 2.0 * (f - self.f - self.t * self.gtd) if math.isfinite(f) else math.inf
        t_q = -self.gtd * self.t * self.t / denom if denom > 0 else 0.5 * self.t
        self.t = min(max(t_q, 0.1 * self.t), 0.5 * self.t)
        if self.t * float(self.d.abs().max()) <= 1e-16 or self.evals >= self.max_evals:
            self.done = True


def _penalised(ws: list[torch.Tensor], penalties: list[torch.Tensor | _Factored | None]) -> list[torch.Tensor]:
    """P W for each problem; factored penalties on one Q take two products with Q for all of them together."""
    out: list[torch.Tensor | None] = [None] * len(ws)
    groups: dict[int, list[int]] = {}
    for i, (w, pen) in enumerate(zip(ws, penalties, strict=True)):
        if isinstance(pen, _Factored):
            groups.setdefault(id(pen.q), []).append(i)
        else:
            out[i] = w if pen is None else pen @ w
    for idx in groups.values():
        f0 = penalties[idx[0]]
        c = ws[idx[0]].shape[1]
        qw = f0.q @ torch.cat([ws[i] for i in idx], dim=1)  # (D, k C)
        qw = qw * torch.cat([penalties[i].s2[:, None].expand(-1, c) for i in idx], dim=1)
        pw = f0.q_t @ qw
        for j, i in enumerate(idx):
            out[i] = pw[:, j * c:(j + 1) * c]
    return out


def _logistic_fits(
    z: torch.Tensor, z_t: torch.Tensor, y: torch.Tensor, n_classes: int, alpha: float,
    problems: Sequence[_Problem], *, tol: float, max_iter: int,
) -> list[tuple[torch.Tensor, torch.Tensor, bool, int]]:
    """Fit several L2 logistic problems that share the coordinates z [n, r] (``z_t`` = zᵀ, contiguous) at once.

    Each problem is solved as :func:`logistic_fit_preconditioned` describes (curvature-scaled coordinates,
    stop when every gradient component is at most ``tol`` or after ``max_iter`` iterations), by its own
    L-BFGS; their objective evaluations are batched, so that one pass over z (one product with the
    problems' weights side by side, one with their residuals) serves them all. A problem drops out of the
    batch as it stops. Returns (W [r, C], b [C], converged, iterations) per problem, in the original coordinates.
    """
    n, r = z.shape
    c = n_classes
    onehot = torch.nn.functional.one_hot(y, c).to(torch.float64)  # (n, C)
    hs, masks, counts, solvers = [], [], [], []
    for p in problems:
        if p.penalty is None:
            p_diag = 1.0
        else:
            p_diag = p.penalty.diagonal() if isinstance(p.penalty, _Factored) else torch.diagonal(p.penalty)
        rows = float(n) if p.rows is None else float(p.rows.sum())
        h = torch.sqrt((p.lam.to(torch.float64) / c + alpha * p_diag) / rows)[:, None]  # (r, 1)
        hs.append(h)
        masks.append(None if p.rows is None else p.rows.to(torch.float64))
        counts.append(rows)
        v0 = torch.zeros(r, c, dtype=torch.float64) if p.init is None else p.init[0] * h
        b0 = torch.zeros(c, dtype=torch.float64) if p.init is None else p.init[1]
        solvers.append(_LBFGS(torch.cat([v0.flatten(), b0.flatten()]), tol, max_iter))

    def evaluate(active: list[int]) -> None:
        k = len(active)
        xs = [solvers[j].trial() for j in active]
        ws = [x[: r * c].view(r, c) / hs[j] for x, j in zip(xs, active, strict=True)]
        bs = [x[r * c:] for x in xs]
        means = [problems[j].mean for j in active]
        # Intercepts of the uncentred rows: (z − μ) W + b = z W + (b − μ W).
        b_eff = torch.stack([b if mu is None else b - mu @ w for b, w, mu in zip(bs, ws, means, strict=True)])
        logp = torch.log_softmax((z @ torch.cat(ws, dim=1)).view(n, k, c) + b_eff, dim=2)
        resid = logp.exp() - onehot[:, None, :]
        ce = -(logp * onehot[:, None, :]).sum(dim=2)  # (n, k)
        weight = torch.stack([torch.full((n,), 1.0 / counts[j], dtype=torch.float64) if masks[j] is None
                              else masks[j] / counts[j] for j in active], dim=1)  # (n, k)  # fmt: skip
        resid *= weight[:, :, None]
        ce_sum = (ce * weight).sum(dim=0)  # (k,) already divided by the row counts
        grads = (z_t @ resid.view(n, k * c)).view(r, k, c)
        rsum = resid.sum(dim=0)  # (k, C)
        pws = _penalised(ws, [problems[j].penalty for j in active])
        for i, j in enumerate(active):
            w, pw, mu = ws[i], pws[i], means[i]
            gw = grads[:, i] if mu is None else grads[:, i] - mu[:, None] * rsum[i][None, :]
            gw = gw + (alpha / counts[j]) * pw
            f = float(ce_sum[i]) + 0.5 * alpha * float((w * pw).sum()) / counts[j]
            solvers[j].update(f, torch.cat([(gw / hs[j]).flatten(), rsum[i]]))

    active = list(range(len(problems)))
    while active:
        evaluate(active)
        active = [j for j in active if not solvers[j].done]
    return [(s.x[: r * c].view(r, c) / h, s.x[r * c:].clone(), s.converged, s.iters)
            for s, h in zip(solvers, hs, strict=True)]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class _Shared:
    """Coordinates that several folds fit subsets of: z [n, r], zᵀ (contiguous, made once) and the classes."""

    z: torch.Tensor
    z_t: torch.Tensor
    y: torch.Tensor


@dataclasses.dataclass
class _Fold:
    """One cross-validation fold of the logistic path: its coordinates and the running warm start.

    Either its own fitting coordinates (``z_fit``, ``y_fit``), or ``shared`` ones with the fitting
    ``rows`` and their coordinate ``mean`` (the fold's model is then (z − mean) W + b on those rows).
    """

    lam: torch.Tensor  # [r] diag(Zᵀ Z) of the centred fitting rows (their eigenvalues where Zᵀ Z is diagonal)
    z_fit: torch.Tensor | None  # [n, r] fitting coordinates (None: taken from ``shared``)
    z_val: torch.Tensor  # [m, r] validation coordinates, centred as the fitting ones
    y_fit: torch.Tensor | None
    y_val: torch.Tensor
    penalty: torch.Tensor | _Factored | None = None  # [r, r] P of the penalty α/2 wᵀ P w; None: the identity
    init: tuple[torch.Tensor, torch.Tensor] | None = None
    prev: tuple[torch.Tensor, torch.Tensor] | None = None  # the solution one strength before ``init``
    shared: _Shared | None = dataclasses.field(default=None, repr=False)
    rows: torch.Tensor | None = None  # [n] bool over ``shared``'s rows
    mean: torch.Tensor | None = None  # [r]

    def __post_init__(self) -> None:
        if self.shared is None:
            if self.z_fit is None or self.y_fit is None:
                raise ValueError("a fold needs its fitting coordinates or shared ones")
            self.shared = _Shared(self.z_fit, self.z_fit.T.contiguous(), self.y_fit)
        elif (self.rows is None) != (self.mean is None):  # shared rows of its own (all fitted), or a subset of them
            raise ValueError("a fold on a subset of shared coordinates needs its fitting rows and their mean")

    def fitting(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(centred fitting coordinates, their classes), made on demand where they are shared."""
        if self.rows is None:
            return self.shared.z, self.shared.y
        return self.shared.z[self.rows] - self.mean, self.shared.y[self.rows]

    def problem(self) -> _Problem:
        return _Problem(self.lam, self.rows, self.mean, self.penalty, self.start())

    def start(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The next strength's starting point: the path extrapolated linearly in log α from its last two solutions
        (the strengths are equally spaced in log α), else the last solution (on the demo's representations this
        takes a third fewer L-BFGS iterations than restarting from the last solution, with the same choices)."""
        if self.init is None or self.prev is None:
            return self.init
        return 2 * self.init[0] - self.prev[0], 2 * self.init[1] - self.prev[1]


def logistic_fit_preconditioned(
    z: torch.Tensor, lam: torch.Tensor, y: torch.Tensor, n_classes: int, alpha: float, *, tol: float = 1e-4,
    max_iter: int = 100, init: tuple[torch.Tensor, torch.Tensor] | None = None,
    penalty: torch.Tensor | None = None, z_t: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, bool, int]:
    """The L2 multinomial logistic fit of :func:`_logistic_fit`, solved in curvature-scaled coordinates.

    Minimises Σ_i CE(z_i W + b, y_i) + α/2 tr(Wᵀ P W), with P the identity unless ``penalty``
    is given. ``lam`` is diag(Zᵀ Z) (in the eigen coordinates, Zᵀ Z = diag(λ)); the
    objective's Hessian at the start is about diag(λ / C + α P_ii) / n per class, and with
    w_i = v_i / h_i, h_i = sqrt((λ_i / C + α P_ii) / n), L-BFGS starts on a problem of
    condition about 1 instead of λ_max / α. The optimum is the same (a change of variables);
    the fit stops when every component of the gradient in v is at most ``tol`` (a stated
    distance to the optimum in curvature units) or after ``max_iter`` iterations, by :class:`_LBFGS`. ``z_t``
    is zᵀ as a contiguous copy, when the caller holds one across fits.

    Returns:
        (W [r, C], b [C], converged, iterations) in the original coordinates.
    """
    zt = z.T.contiguous() if z_t is None else z_t
    return _logistic_fits(z, zt, y, n_classes, alpha, [_Problem(lam, penalty=penalty, init=init)], tol=tol,
                          max_iter=max_iter)[0]  # fmt: skip


def split_folds(
    z: torch.Tensor, q: torch.Tensor, x_tr: torch.Tensor, y_tr: torch.Tensor,
    fold_masks: Sequence[tuple[torch.Tensor, torch.Tensor]], z_t: torch.Tensor | None = None,
) -> list[_Fold]:
    """The logistic path's folds in ONE eigenbasis of the split's standardised training features (D <= n).

    A fold standardises with its own fitting rows (mean μ_k, sd σ_k), the split with all its
    training rows (μ_s, σ_s). With s = σ_k / σ_s, x̃ = (x − μ_k)/σ_k = xs · diag(1/s) + c for the
    split's standardised xs and a constant row c, so the fold's model x̃ W + b equals
    xs W' + b' with W' = diag(1/s) W, b' = b + c W, and ||W||² = ||diag(s) W'||². In the
    split's eigen coordinates z = xs Q (Q orthogonal, all D columns), centred on the fold's
    fitting rows (a shift the intercept takes), the fold's problem is therefore exactly the
    logistic fit on z's fitting rows with penalty P = (diag(s) Q)ᵀ (diag(s) Q),
    which is the identity where the fold's sd equal the split's; it is held as its factors Q and s²
    (:class:`_Factored`), so that the folds' penalty products P W share their products with Q.
    One Gram, one eigendecomposition
    and one coordinate product serve every fold, instead of one of each per fold, and the folds
    keep no copies of their rows: their fits read the split's z together (:func:`_logistic_fits`).

    Args:
        z: [n, D] the split's training coordinates xs Q.
        q: [D, D] the eigenvectors of xsᵀ xs, all of them.
        x_tr: [n, D] the split's training features (raw).
        y_tr: [n] their classes.
        fold_masks: (fitting, validation) boolean masks over x_tr's rows, per fold.
        z_t: zᵀ, contiguous, where the caller holds it (else made here).
    """
    sd = training_sd(x_tr)
    shared = _Shared(z, z.T.contiguous() if z_t is None else z_t, y_tr)
    q_t = q.T.contiguous()
    folds = []
    for fit, val in fold_masks:
        s2 = (training_sd(x_tr[fit]) / sd) ** 2
        mean = z[fit].mean(dim=0)  # centred on the fitting rows, as the fold's own features are: the intercept
        # takes the shift, and diag(Zᵀ Z) of the centred rows is the weights' curvature, not the mean's.
        lam = (z[fit] * z[fit]).sum(dim=0) - fit.sum() * mean * mean
        folds.append(_Fold(lam, None, z[val] - mean, None, y_tr[val], penalty=_Factored(q, q_t, s2), shared=shared,
                           rows=fit, mean=mean))  # fmt: skip
    return folds


def _cv_path(folds: list[_Fold], n_classes: int, alphas: Sequence[float], tol: float,
             max_iter: int) -> tuple[torch.Tensor, dict[str, Any]]:  # fmt: skip
    """Validation log-loss summed over folds for each strength, strongest first, each fold warm-started
    from its path so far (:meth:`_Fold.start`); stops once the sum has not improved for PATH_PATIENCE strengths.

    Returns:
        (loss [len(alphas)], inf where not fitted; what was done: fitted strengths, fits short of ``tol``).
    """
    loss = torch.full((len(alphas),), float("inf"), dtype=torch.float64)
    best, since, fitted, short = float("inf"), 0, [], 0
    for i in sorted(range(len(alphas)), key=lambda i: -alphas[i]):
        total = 0.0
        groups: dict[int, list[_Fold]] = {}
        for f in folds:  # folds on the same coordinates are fitted together, one pass over them per evaluation
            groups.setdefault(id(f.shared), []).append(f)
        solved = {}
        for group in groups.values():
            sh = group[0].shared
            fits = _logistic_fits(sh.z, sh.z_t, sh.y, n_classes, alphas[i], [f.problem() for f in group], tol=tol,
                                  max_iter=max_iter)  # fmt: skip
            solved.update({id(f): fit for f, fit in zip(group, fits, strict=True)})
        for f in folds:
            w, b, ok, _ = solved[id(f)]
            f.prev, f.init = f.init, (w, b)
            short += not ok
            logp = torch.log_softmax(f.z_val @ w + b, dim=1)
            total += float(-logp[torch.arange(f.y_val.numel()), f.y_val].sum())
        loss[i] = total
        fitted.append(alphas[i])
        if total < best:
            best, since = total, 0
        else:
            since += 1
            if since >= PATH_PATIENCE:
                break
    return loss, {"strengths_fitted": len(fitted), "weakest_fitted": min(fitted), "fits_short_of_tol": short}


def balanced_accuracy(y: torch.Tensor, pred: torch.Tensor) -> float:
    """Mean per-class recall over the classes present in ``y``."""
    recalls = [float((pred[y == c] == c).to(torch.float64).mean()) for c in torch.unique(y).tolist()]
    return sum(recalls) / len(recalls)


def nuisance_probe(table: RepresentationTable, rep: str = "z", cfg: ProbeConfig = ProbeConfig()) -> dict[str, Any]:
    """``results.<rep>`` of ``probe --target perturbation``: ``balanced_accuracy`` and per-split detail.

    Classes: 0 = clean (the sampled clean rows), 1 + k = perturbation kind k.
    """
    pert = None
    for r in parse_rep(rep):
        pert = table.require_perturbed(r)
    assert pert is not None
    clean_rows = torch.unique(pert.row)
    x = torch.cat([probe_features(table, rep, perturbed=False)[clean_rows], probe_features(table, rep, perturbed=True)])
    y = torch.cat([torch.zeros(clean_rows.numel(), dtype=torch.int64), pert.kind + 1])
    episode = torch.cat([table.episode[clean_rows], table.episode[pert.row]])
    n_classes = len(pert.names) + 1
    task = None if table.task is None else torch.cat([table.task[clean_rows], table.task[pert.row]])
    splits = episode_splits(episode_tasks(episode, task), cfg.n_splits, cfg.test_fraction, cfg.seed)
    accs, detail = [], []
    prec = kernel_precision(x)  # the dual route's kernel products
    for s in tqdm(splits, desc=f"nuisance probe {rep}{busy_note()}", unit="split", disable=None, leave=False):
        tr = _rows_of(episode, s.train)
        te = _rows_of(episode, s.test)
        path: dict[str, Any] = {}
        if cfg.solver == "full":
            loss = torch.zeros(len(cfg.alphas), dtype=torch.float64)
            for fit, val in _fold_rows(episode, tr, s, cfg.cv_folds):
                for i, logp in enumerate(_logistic_path(x[fit], y[fit], x[val], n_classes, cfg.alphas, cfg.max_iter)):
                    loss[i] += -logp[torch.arange(int(val.sum())), y[val]].sum()
            best = int(torch.argmin(loss))
            logp = _logistic_path(x[tr], y[tr], x[te], n_classes, [cfg.alphas[best]], cfg.max_iter)[0]
        else:
            masks = _fold_rows(episode, tr, s, cfg.cv_folds)
            kernels: dict[str, int] = {}
            if x.shape[1] <= min(int(fit.sum()) for fit, _ in masks):  # primal: the split's eigenbasis serves all
                xs_tr, xs_te = standardize(x[tr], x[te])
                lam, q = torch.linalg.eigh(xs_tr.T @ xs_tr)
                z_tr, z_te = xs_tr @ q, xs_te @ q
                final_t = z_tr.T.contiguous()
                folds = split_folds(z_tr, q, x[tr], y[tr], [(fit[tr], val[tr]) for fit, val in masks], z_t=final_t)
                keep = lam > lam.max().clamp_min(0) * 1e-12  # the final fit drops the null directions
                if not bool(keep.all()):
                    lam, z_tr, z_te = lam[keep], z_tr[:, keep], z_te[:, keep]
                    final_t = None
            else:  # dual: each fold's L2 solution lies in the span of its own fitting rows
                # Kernels in the features' precision (kernel_precision); once a float32 kernel was too coarse for its
                # factor, the rest are multiplied in float64 at once (one wasted product per probe at most).
                coords = []
                for fit, val in [*masks, (tr, te)]:  # the folds, then the final fit
                    coords.append(_kernel_coordinates(*standardize(x[fit], x[val], dtype=prec), products=prec,
                                                      record=kernels))  # fmt: skip
                    prec = torch.float64 if set(kernels) - {"float32"} else prec
                *fold_coords, (lam, z_tr, final_t, (z_te,)) = coords
                folds = [_Fold(lam_f, None, z_val, None, y[val], shared=_Shared(z_fit, z_fit_t, y[fit]))
                         for (lam_f, z_fit, z_fit_t, (z_val,)), (fit, val) in zip(fold_coords, masks, strict=True)]
            loss, path = _cv_path(folds, n_classes, cfg.alphas, cfg.tol, cfg.max_iter)
            if kernels:
                path["kernels"] = dict(sorted(kernels.items()))
            best = int(torch.argmin(loss))
            w, b, ok, _ = logistic_fit_preconditioned(z_tr, lam, y[tr], n_classes, cfg.alphas[best], tol=cfg.tol,
                                                      max_iter=cfg.max_iter, z_t=final_t)  # fmt: skip
            path["fits_short_of_tol"] += not ok
            logp = torch.log_softmax(z_te @ w + b, dim=1)
        acc = balanced_accuracy(y[te], logp.argmax(dim=1))
        accs.append(acc)
        detail.append({"split": s.index, "alpha": cfg.alphas[best], "balanced_accuracy": acc,
                       "train_rows": int(tr.sum()), "test_rows": int(te.sum()), **path})
    return {
        "balanced_accuracy": summarize(accs),
        "classes": ["clean", *pert.names],
        "chance": 1.0 / n_classes,
        "features": int(x.shape[1]),
        "splits": detail,
    }
