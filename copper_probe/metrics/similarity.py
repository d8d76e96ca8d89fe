"""Representation similarity between two exports of the same frames: linear CKA and Procrustes.

X [n, D_x] and Y [n, D_y] are two representations of the same n frames (row i of
both is one frame), for example z of the ``full`` and of the ``no_future``
checkpoint. With linear kernels K = X Xᵀ, L = Y Yᵀ, H = I − 11ᵀ/n and X_c = HX:

    CKA           = tr(KHLH) / sqrt(tr(KHKH) tr(LHLH))
                  = ||X_cᵀ Y_c||_F² / (||X_cᵀ X_c||_F ||Y_cᵀ Y_c||_F)
    debiased CKA  = HSIC_u(K, L) / sqrt(HSIC_u(K, K) HSIC_u(L, L))
    HSIC_u(K, L)  = [tr(K̃L̃) + (1ᵀK̃1)(1ᵀL̃1) / ((n−1)(n−2)) − 2/(n−2) · 1ᵀK̃L̃1] / (n(n−3))

with K̃, L̃ the kernels with zeroed diagonals: the unbiased HSIC estimator of Song et
al. (2012), used for CKA by Nguyen et al. (2021). Plain CKA of independent
representations is biased upwards when D is not small against n; the debiased CKA
has expectation 0 there.

    Procrustes    = min over orthogonal Q of ||X̂ − Ŷ Q||_F² = 2 − 2 ||X̂ᵀ Ŷ||_*
    X̂ = X_c / ||X_c||_F,  Ŷ = Y_c / ||Y_c||_F

(centred, then scaled to unit Frobenius norm over all n·D entries; with D_x ≠ D_y the
narrower side is padded with zero columns, which changes no singular value). It lies
in [0, 2]: 0 for a rotated, reflected, shifted or scaled copy.

All three are invariant to adding a constant vector to every row of X (or of Y):
the plain forms centre, and HSIC_u with a linear kernel is a U-statistic of the
translation-invariant products (x_i − x_r)·(x_j − x_q).

Streaming (the feature route). Every quantity above is a function of these float64
sums over rows, accumulated chunk by chunk in one pass (x̃ = x − a, ỹ = y − b, with
a, b the means of the first chunk, which keeps the sums nearly centred so nothing
large cancels; r_i = ||x̃_i||², ρ_i = ||ỹ_i||²)::

    n, s_x = Σ x̃_i, G_xx = Σ x̃_i x̃_iᵀ, Σ r_i, Σ r_i², u_x = Σ r_i x̃_i      (and the same for y)
    G_xy = Σ x̃_i ỹ_iᵀ, a_x = Σ ρ_i x̃_i, a_y = Σ r_i ỹ_i, Σ r_i ρ_i

    tr(K̃L̃)   = ||G_xy||_F² − Σ r_i ρ_i
    1ᵀK̃1     = ||s_x||² − Σ r_i
    1ᵀK̃L̃1   = s_xᵀ G_xy s_y − s_x·a_x − s_y·a_y + Σ r_i ρ_i      ((K̃1)_i = x̃_i·s_x − r_i)
    X_cᵀY_c  = G_xy − s_x s_yᵀ / n,   ||X_c||_F² = Σ r_i − ||s_x||² / n

so no second pass is needed, debiased terms included. Memory: 8·(D_x² + D_y² + D_x·D_y)
bytes of sums plus the float64 chunk (8·c·(D_x + D_y) bytes, c rows per chunk) while
streaming; then G_xx and G_yy are reduced to scalars and freed, and ``svdvals`` needs
G_xy and one copy of it. At D_x = D_y = 13,824 (K·d of the released RoboTwin z) that
is 4.6 GB + 0.27 GB while streaming and 3.1 GB in the SVD, independent of n. The two
inputs come on top as loaded: 10^5 frames × 13,824 float32 is 5.5 GB per table (and
loading an export briefly holds its shards beside the merged table), so a 10^5-frame
comparison peaks near 16.5 GB, within 24 GiB. The time is n·(D_x² + D_y² + D_x·D_y)
multiply-adds and one D_x × D_y singular-value decomposition.

The Gram route, for D large against n (say D = 10^5 with n = 8,000): K and L are
accumulated in float64 over column chunks (each chunk centred first, as all n rows of
it are at hand) and factored by ``eigh``: HKH = F Fᵀ with F = V Λ^{1/2} [n, r]
(eigenvalues at the rounding level dropped, r ≤ n − 1). F is X_c up to an orthogonal
map of its columns, which changes none of the three numbers, so the feature route
then runs on (F_x, F_y). Memory: about 8·4·n² bytes (2 GB at n = 8,000).
``route="auto"`` picks the route with the smaller estimate (:func:`route_bytes`).

A seeded permutation baseline (``permutations`` > 0) recomputes the cross terms with
the rows of Y permuted: the value each metric takes between unrelated frames. It
costs one more cross accumulation and SVD per draw.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from typing import Any

import torch
from tqdm import tqdm

from copper_probe.errors import UserInputError
from copper_probe.io.episode_ids import split_episode_id
from copper_probe.io.table import RepresentationTable, flatten_rep, rep_tokens
from copper_probe.metrics.stats import summarize

logger = logging.getLogger(__name__)

SPACES = ("flat", "channel")
ROUTES = ("auto", "features", "gram")
METRICS = ("cka", "cka_debiased", "procrustes")
# Rows per chunk when none is given: about this many bytes of float64 chunk.
CHUNK_BYTES = 1 << 28
# The unbiased HSIC divides by n(n − 3) and (n − 1)(n − 2).
MIN_FRAMES = 4
_EPS = torch.finfo(torch.float64).eps


def _sqnorm(t: torch.Tensor) -> torch.Tensor:
    """||t||_F² without a temporary the size of t (t contiguous)."""
    flat = t.reshape(-1)
    return flat @ flat


@dataclasses.dataclass(frozen=True)
class SimilarityConfig:
    """Settings of the similarity analysis."""

    space: str = "flat"  # "flat": one vector per frame (flatten_rep); "channel": each token a sample (rep_tokens)
    route: str = "auto"  # "features" (D×D sums), "gram" (n×n kernels) or "auto" (the smaller in memory)
    chunk_rows: int | None = None  # rows (or columns, Gram route) per chunk; None: about 256 MiB of float64
    permutations: int = 0  # seeded permutations of Y's rows for the baseline (0: none)
    seed: int = 0  # seed of the permutations
    device: str = "cpu"  # where the sums live and the chunks are multiplied

    def __post_init__(self) -> None:
        if self.space not in SPACES:
            raise UserInputError.setting("SimilarityConfig", "space", self.space, f"one of {', '.join(SPACES)}")
        if self.route not in ROUTES:
            raise UserInputError.setting("SimilarityConfig", "route", self.route, f"one of {', '.join(ROUTES)}")
        if self.chunk_rows is not None and self.chunk_rows < 1:
            raise UserInputError.setting("SimilarityConfig", "chunk_rows", self.chunk_rows, "an integer >= 1")
        if self.permutations < 0:
            raise UserInputError.setting("SimilarityConfig", "permutations", self.permutations, "an integer >= 0")
        try:
            dev = torch.device(self.device)
        except RuntimeError:
            raise UserInputError.setting("SimilarityConfig", "device", self.device, "a torch device: cpu, cuda or cuda:N") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise UserInputError.setting("SimilarityConfig", "device", self.device, "a device torch sees (it sees no CUDA device)", "pass cpu")


# ---- validation ---------------------------------------------------------------------
def check_pair(x: torch.Tensor, y: torch.Tensor) -> int:
    """Validate two representations of the same frames; returns n.

    Args:
        x: float [n, D_x].
        y: float [n, D_y].

    Raises:
        UserInputError: not 2-D, different row counts, fewer than 4 rows, not float,
            or non-finite values.
    """
    for name, t in (("X", x), ("Y", y)):
        if t.ndim != 2:
            raise UserInputError(f"{name} must be [n, D] (one row per frame), got shape {list(t.shape)}")
        if not t.is_floating_point():
            raise UserInputError(f"{name} must be a float tensor, got {t.dtype}")
    if x.shape[0] != y.shape[0]:
        raise UserInputError(
            f"X has {x.shape[0]} rows and Y {y.shape[0]}; similarity compares the same frames, row i of both"
        )
    n = int(x.shape[0])
    if n < MIN_FRAMES:
        raise _too_few(n)
    for name, t in (("X", x), ("Y", y)):
        if not bool(torch.isfinite(t).all()):
            raise UserInputError(f"{name} has NaN or inf values; fix them upstream")
    return n


def _too_few(n: int) -> UserInputError:
    return UserInputError(f"similarity needs at least {MIN_FRAMES} frames (the unbiased HSIC divides by n - 3), got {n}")


def _degenerate(name: str, n: int) -> UserInputError:
    return UserInputError(
        f"{name} is the same vector in all {n} frames: CKA and Procrustes distance are undefined for a "
        "constant representation; compare a representation that varies over the frames"
    )


# ---- one-shot reference forms ----------------------------------------------------------
def _gram(x: torch.Tensor) -> torch.Tensor:
    x = x.to(torch.float64)
    return x @ x.T  # (n, n)


def _centre(k: torch.Tensor) -> torch.Tensor:
    """HKH for a symmetric [n, n] kernel."""
    return k - k.mean(dim=0, keepdim=True) - k.mean(dim=1, keepdim=True) + k.mean()


def unbiased_hsic(k: torch.Tensor, l: torch.Tensor) -> float:  # noqa: E741 - the paper's L
    """HSIC_u(K, L) of Song et al. (2012) for two [n, n] kernels (n >= 4).

    The estimator (not the kernels) is unbiased; it can be negative.
    """
    n = int(k.shape[0])
    if n < MIN_FRAMES:
        raise _too_few(n)
    kt = k.to(torch.float64).clone()
    lt = l.to(torch.float64).clone()
    kt.fill_diagonal_(0.0)
    lt.fill_diagonal_(0.0)
    k1, l1 = kt.sum(dim=1), lt.sum(dim=1)  # K̃1, L̃1: (n,)
    value = (kt * lt).sum() + k1.sum() * l1.sum() / ((n - 1) * (n - 2)) - 2.0 / (n - 2) * (k1 @ l1)
    return float(value / (n * (n - 3)))


def linear_cka(x: torch.Tensor, y: torch.Tensor) -> float:
    """Plain linear CKA tr(KHLH) / sqrt(tr(KHKH) tr(LHLH)) in one shot (n×n kernels).

    Args:
        x: float [n, D_x]; y: float [n, D_y] (row i of both is one frame).
    """
    n = check_pair(x, y)
    kc = _gram(x.to(torch.float64) - x.to(torch.float64).mean(dim=0))  # HKH = X_c X_cᵀ
    lc = _gram(y.to(torch.float64) - y.to(torch.float64).mean(dim=0))
    kk, ll = float((kc * kc).sum()), float((lc * lc).sum())
    if kk == 0.0 or ll == 0.0:
        raise _degenerate("X" if kk == 0.0 else "Y", n)
    return float((kc * lc).sum()) / (kk * ll) ** 0.5


def debiased_linear_cka(x: torch.Tensor, y: torch.Tensor) -> float:
    """Debiased linear CKA HSIC_u(K, L) / sqrt(HSIC_u(K, K) HSIC_u(L, L)) in one shot.

    Args:
        x: float [n, D_x]; y: float [n, D_y], n >= 4.

    Raises:
        UserInputError: HSIC_u(K, K) or HSIC_u(L, L) is not positive (a nearly
            constant representation), so the ratio is undefined.
    """
    n = check_pair(x, y)
    # HSIC_u is translation invariant; centring first keeps large means from cancelling.
    k = _gram(x.to(torch.float64) - x.to(torch.float64).mean(dim=0))
    l = _gram(y.to(torch.float64) - y.to(torch.float64).mean(dim=0))  # noqa: E741
    kk, ll = unbiased_hsic(k, k), unbiased_hsic(l, l)
    if kk <= 0.0 or ll <= 0.0:
        raise UserInputError(
            f"the unbiased HSIC of {'X' if kk <= 0.0 else 'Y'} with itself is {min(kk, ll):.3g} over {n} frames, "
            "not positive: debiased CKA is undefined; use more frames or a representation that varies"
        )
    return unbiased_hsic(k, l) / (kk * ll) ** 0.5


def procrustes_distance(x: torch.Tensor, y: torch.Tensor) -> float:
    """2 − 2 ||X̂ᵀŶ||_* for centred, unit-Frobenius X̂, Ŷ, in one shot (D_x × D_y SVD).

    Args:
        x: float [n, D_x]; y: float [n, D_y].
    """
    n = check_pair(x, y)
    xc = x.to(torch.float64) - x.to(torch.float64).mean(dim=0)
    yc = y.to(torch.float64) - y.to(torch.float64).mean(dim=0)
    nx, ny = float(xc.norm()), float(yc.norm())
    if nx == 0.0 or ny == 0.0:
        raise _degenerate("X" if nx == 0.0 else "Y", n)
    nuclear = float(torch.linalg.svdvals((xc / nx).T @ (yc / ny)).sum())
    # ||X̂ᵀŶ||_* <= ||X̂||_F ||Ŷ||_F = 1; rounding can overshoot by an ulp.
    return max(0.0, 2.0 - 2.0 * nuclear)


# ---- streaming sums ---------------------------------------------------------------------
class _Moments:
    """One side's sums: n, s = Σ x̃, G = Σ x̃ x̃ᵀ, Σ r, Σ r², u = Σ r x̃ (x̃ = x − shift, r = ||x̃||²)."""

    def __init__(self, dim: int, shift: torch.Tensor) -> None:
        dev = shift.device
        self.shift = shift  # float64 [D]
        self.n = 0
        self.sum = torch.zeros(dim, dtype=torch.float64, device=dev)  # (D,)
        self.gram: torch.Tensor | None = torch.zeros(dim, dim, dtype=torch.float64, device=dev)  # (D, D)
        self.r1 = torch.zeros((), dtype=torch.float64, device=dev)
        self.r2 = torch.zeros((), dtype=torch.float64, device=dev)
        self.u = torch.zeros(dim, dtype=torch.float64, device=dev)  # (D,)

    def update(self, xs: torch.Tensor, r: torch.Tensor) -> None:
        """Add a shifted float64 chunk xs [c, D] with its squared row norms r [c]."""
        assert self.gram is not None, "the sums were already reduced"
        self.n += int(xs.shape[0])
        self.sum += xs.sum(dim=0)
        self.gram.addmm_(xs.T, xs)
        self.r1 += r.sum()
        self.r2 += r @ r
        self.u.addmv_(xs.T, r)

    def reduce(self, name: str) -> dict[str, float]:
        """The side's scalars; frees G. ``hsic_u`` = HSIC_u(K, K), ``frob`` = ||X_cᵀX_c||_F, ``norm2`` = ||X_c||_F²."""
        assert self.gram is not None, "the sums were already reduced"
        n, s, g = self.n, self.sum, self.gram
        t1 = _sqnorm(g) - self.r2
        t2 = s @ s - self.r1
        t3 = s @ (g @ s) - 2.0 * (s @ self.u) + self.r2
        hsic_u = (t1 + t2 * t2 / ((n - 1) * (n - 2)) - 2.0 / (n - 2) * t3) / (n * (n - 3))
        norm2 = self.r1 - (s @ s) / n
        g.addr_(s, s, alpha=-1.0 / n)  # in place: G becomes X_cᵀX_c
        frob = g.norm()
        self.gram = None
        scale = float(self.shift.abs().max()) if self.shift.numel() else 0.0
        # x − shift of a constant representation is zero up to the rounding of the shift.
        if float(norm2) <= 64.0 * n * self.shift.numel() * (_EPS * scale) ** 2:
            raise _degenerate(name, n)
        return {"hsic_u": float(hsic_u), "frob": float(frob), "norm2": float(norm2)}


class _Cross:
    """The cross sums: G_xy = Σ x̃ ỹᵀ, a_x = Σ ρ x̃, a_y = Σ r ỹ, Σ r ρ."""

    def __init__(self, dim_x: int, dim_y: int, device: torch.device) -> None:
        self.gram = torch.zeros(dim_x, dim_y, dtype=torch.float64, device=device)  # (D_x, D_y)
        self.a_x = torch.zeros(dim_x, dtype=torch.float64, device=device)
        self.a_y = torch.zeros(dim_y, dtype=torch.float64, device=device)
        self.rr = torch.zeros((), dtype=torch.float64, device=device)

    def update(self, xs: torch.Tensor, ys: torch.Tensor, r: torch.Tensor, rho: torch.Tensor) -> None:
        self.gram.addmm_(xs.T, ys)
        self.a_x.addmv_(xs.T, rho)
        self.a_y.addmv_(ys.T, r)
        self.rr += r @ rho


def _finish(mx: _Moments, my: _Moments, sx: dict[str, float], sy: dict[str, float], cross: _Cross) -> dict[str, float]:
    """The three metrics from reduced sides and one cross accumulation (consumes ``cross``)."""
    n = mx.n
    g, s_x, s_y = cross.gram, mx.sum, my.sum
    t1 = _sqnorm(g) - cross.rr
    t2x, t2y = s_x @ s_x - mx.r1, s_y @ s_y - my.r1
    t3 = s_x @ (g @ s_y) - s_x @ cross.a_x - s_y @ cross.a_y + cross.rr
    hsic_u = float((t1 + t2x * t2y / ((n - 1) * (n - 2)) - 2.0 / (n - 2) * t3) / (n * (n - 3)))
    g.addr_(s_x, s_y, alpha=-1.0 / n)  # in place: G_xy becomes X_cᵀY_c
    cka = float(_sqnorm(g)) / (sx["frob"] * sy["frob"])
    nuclear = float(torch.linalg.svdvals(g).sum()) / (sx["norm2"] * sy["norm2"]) ** 0.5
    if sx["hsic_u"] > 0.0 and sy["hsic_u"] > 0.0:
        debiased: float | None = hsic_u / (sx["hsic_u"] * sy["hsic_u"]) ** 0.5
    else:
        debiased = None
    # ||X̂ᵀŶ||_* <= 1; rounding can overshoot by an ulp.
    return {"cka": cka, "cka_debiased": debiased, "procrustes": max(0.0, 2.0 - 2.0 * nuclear)}


class SimilarityAccumulator:
    """One-pass sums of two streams of the same frames; ``result`` gives the three metrics.

    Feed chunks of matching rows with ``update(x, y)`` (x float [c, D_x], y float
    [c, D_y], any float dtype, converted to float64); the first chunk fixes the
    shifts. Memory: see the module docstring (feature route).

    Args:
        dim_x, dim_y: D_x and D_y.
        device: where the sums live.
    """

    def __init__(self, dim_x: int, dim_y: int, device: str | torch.device = "cpu") -> None:
        self.dims = (int(dim_x), int(dim_y))
        self.device = torch.device(device)
        self._mx: _Moments | None = None
        self._my: _Moments | None = None
        self._cross = _Cross(dim_x, dim_y, self.device)
        self._done = False

    def update(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """Add c matching rows: x float [c, D_x], y float [c, D_y]."""
        if self._done:
            raise RuntimeError("result() was already taken; make a new accumulator")
        if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or (x.shape[1], y.shape[1]) != self.dims:
            raise UserInputError(
                f"a chunk must be x [c, {self.dims[0]}] and y [c, {self.dims[1]}] with the same c, "
                f"got {list(x.shape)} and {list(y.shape)}"
            )
        if x.shape[0] == 0:
            return
        x = x.to(self.device, torch.float64)
        y = y.to(self.device, torch.float64)
        if self._mx is None or self._my is None:
            self._mx = _Moments(self.dims[0], x.mean(dim=0))
            self._my = _Moments(self.dims[1], y.mean(dim=0))
        xs, ys = x - self._mx.shift, y - self._my.shift  # (c, D_x), (c, D_y)
        r, rho = (xs * xs).sum(dim=1), (ys * ys).sum(dim=1)  # (c,)
        self._mx.update(xs, r)
        self._my.update(ys, rho)
        self._cross.update(xs, ys, r, rho)

    def result(self) -> dict[str, Any]:
        """``{"frames", "cka", "cka_debiased", "procrustes"}``; the accumulator is spent afterwards.

        ``cka_debiased`` is None when HSIC_u of a side with itself is not positive.

        Raises:
            UserInputError: fewer than 4 rows, or a side is constant.
        """
        if self._done:
            raise RuntimeError("result() was already taken; make a new accumulator")
        n = self._mx.n if self._mx is not None else 0
        if n < MIN_FRAMES or self._mx is None or self._my is None:
            raise _too_few(n)
        self._done = True
        sx, sy = self._mx.reduce("X"), self._my.reduce("Y")
        return {"frames": n, **_finish(self._mx, self._my, sx, sy, self._cross)}


# ---- the table-free driver --------------------------------------------------------------
def route_bytes(n: int, dim_x: int, dim_y: int) -> dict[str, int]:
    """Estimated peak float64 working memory of each route (bytes), inputs and chunks not counted.

    Features: the three sums while streaming, or G_xy and its SVD copy. Gram: a kernel,
    its eigenvectors and ``eigh``'s workspace beside the first factor, or the feature
    route on the factors (r_x, r_y <= n columns) beside them.
    """
    features = 8 * max(dim_x * dim_x + dim_y * dim_y + dim_x * dim_y, 2 * dim_x * dim_y)
    rx, ry = min(n, dim_x), min(n, dim_y)
    gram = 8 * max(3 * n * n + n * rx, rx * rx + ry * ry + rx * ry + n * (rx + ry))
    return {"features": features, "gram": gram}


def choose_route(n: int, dim_x: int, dim_y: int, route: str = "auto") -> str:
    """``route`` itself, or for "auto" the route with the smaller memory estimate."""
    if route != "auto":
        return route
    est = route_bytes(n, dim_x, dim_y)
    return "features" if est["features"] <= est["gram"] else "gram"


def _default_chunk(width: int) -> int:
    return max(1, CHUNK_BYTES // (8 * max(1, width)))


def _row_chunks(n: int, size: int) -> Iterator[slice]:
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def _gather(src: torch.Tensor, rows: torch.Tensor | None, part: slice, device: torch.device) -> torch.Tensor:
    idx = rows[part] if rows is not None else None
    chunk = src[part] if idx is None else src.index_select(0, idx)
    return chunk.to(device, torch.float64)


def _gram_factor(src: torch.Tensor, rows: torch.Tensor | None, chunk: int, device: torch.device, name: str) -> torch.Tensor:
    """F [n, r] with F Fᵀ = H X Xᵀ H (X = src[rows]), from a float64 kernel built over column chunks.

    Each column chunk is centred before it enters the kernel (all n rows of it are
    at hand), so the kernel holds no large cancelling mean.
    """
    n = int(src.shape[0]) if rows is None else int(rows.shape[0])
    k = torch.zeros(n, n, dtype=torch.float64, device=device)
    raw = torch.zeros(n, dtype=torch.float64, device=device)  # squared row norms before centring
    for cols in _row_chunks(int(src.shape[1]), chunk):
        part = src[:, cols] if rows is None else src[:, cols].index_select(0, rows)  # (n, c)
        part = part.to(device, torch.float64)
        raw += (part * part).sum(dim=1)
        part = part - part.mean(dim=0)
        k.addmm_(part, part.T)
    evals, evecs = torch.linalg.eigh(_centre(k))
    del k
    top = float(evals.max())
    # A constant representation centres to rounding residuals of about eps·|x| per entry.
    if top <= 64.0 * n * _EPS**2 * float(raw.max()):
        raise _degenerate(name, n)
    # Eigenvalues at the rounding level of the kernel are zero directions, not signal.
    keep = evals > top * n * _EPS
    return evecs[:, keep] * evals[keep].sqrt()  # (n, r)


def _stream(x: torch.Tensor, y: torch.Tensor, rows_x: torch.Tensor | None, rows_y: torch.Tensor | None,
            chunk: int, device: torch.device, shifts: tuple[torch.Tensor, torch.Tensor],
            moments: tuple[_Moments, _Moments] | None, desc: str) -> _Cross:  # fmt: skip
    """One pass over the matched rows: the cross sums (and the sides' sums when given)."""
    n = int(x.shape[0]) if rows_x is None else int(rows_x.shape[0])
    cross = _Cross(int(x.shape[1]), int(y.shape[1]), device)
    parts = list(_row_chunks(n, chunk))
    for part in tqdm(parts, desc=desc, unit="chunk", disable=None if len(parts) > 1 else True, leave=False):
        xs = _gather(x, rows_x, part, device) - shifts[0]
        ys = _gather(y, rows_y, part, device) - shifts[1]
        r, rho = (xs * xs).sum(dim=1), (ys * ys).sum(dim=1)
        if moments is not None:
            moments[0].update(xs, r)
            moments[1].update(ys, rho)
        cross.update(xs, ys, r, rho)
    return cross


def similarity(x: torch.Tensor, y: torch.Tensor, cfg: SimilarityConfig = SimilarityConfig(),
               rows_x: torch.Tensor | None = None, rows_y: torch.Tensor | None = None) -> dict[str, Any]:  # fmt: skip
    """CKA, debiased CKA and Procrustes distance of x[rows_x] against y[rows_y], streamed.

    Args:
        x: float [N_x, D_x] (any float dtype; read chunk by chunk, never copied whole).
        y: float [N_y, D_y].
        cfg: route, chunk size, permutation baseline, device.
        rows_x, rows_y: int64 [n], the rows that pair up (row rows_x[i] of x is the
            same frame as row rows_y[i] of y); None: all rows, in order.

    Returns:
        ``frames``, ``dims`` [D_x, D_y], ``route``, ``chunk`` (``rows`` per chunk of
        the feature sums, ``columns`` per chunk of the Gram kernels or None), ``cka``,
        ``cka_debiased`` (None when undefined), ``procrustes`` and ``baseline``
        (None, or per metric ``{"mean", "sd", "n"}`` over the permutations, with the
        ``seed``).
    """
    for name, t, rows in (("X", x, rows_x), ("Y", y, rows_y)):
        if t.ndim != 2 or not t.is_floating_point():
            raise UserInputError(f"{name} must be a float [N, D] tensor, got {t.dtype} {list(t.shape)}")
        if rows is not None and (rows.ndim != 1 or rows.dtype != torch.int64):
            raise UserInputError(f"rows of {name} must be an int64 [n] index, got {rows.dtype} {list(rows.shape)}")
    n_x = int(x.shape[0]) if rows_x is None else int(rows_x.shape[0])
    n_y = int(y.shape[0]) if rows_y is None else int(rows_y.shape[0])
    if n_x != n_y:
        raise UserInputError(f"X pairs {n_x} rows and Y {n_y}; similarity compares the same frames, row i of both")
    n = n_x
    if n < MIN_FRAMES:
        raise _too_few(n)
    device = torch.device(cfg.device)
    dims = [int(x.shape[1]), int(y.shape[1])]
    route = choose_route(n, dims[0], dims[1], cfg.route)
    if route == "gram":
        col_chunk = cfg.chunk_rows or _default_chunk(n)
        logger.info("similarity: Gram route, n = %d, D = %s, %d columns per chunk", n, dims, col_chunk)
        x = _gram_factor(x, rows_x, col_chunk, device, "X")
        y = _gram_factor(y, rows_y, col_chunk, device, "Y")
        rows_x = rows_y = None
        chunk = cfg.chunk_rows or _default_chunk(int(x.shape[1]) + int(y.shape[1]))
    else:
        chunk = cfg.chunk_rows or _default_chunk(dims[0] + dims[1])
        col_chunk = None
        logger.info("similarity: feature route, n = %d, D = %s, %d rows per chunk", n, dims, chunk)
    first = slice(0, min(n, chunk))
    shifts = (_gather(x, rows_x, first, device).mean(dim=0), _gather(y, rows_y, first, device).mean(dim=0))
    mx, my = _Moments(int(x.shape[1]), shifts[0]), _Moments(int(y.shape[1]), shifts[1])
    cross = _stream(x, y, rows_x, rows_y, chunk, device, shifts, (mx, my), "similarity")
    sx, sy = mx.reduce("X"), my.reduce("Y")
    main = _finish(mx, my, sx, sy, cross)
    baseline = None
    if cfg.permutations:
        gen = torch.Generator().manual_seed(cfg.seed)
        draws: dict[str, list[float]] = {m: [] for m in METRICS}
        base_y = rows_y if rows_y is not None else torch.arange(int(y.shape[0]))
        for _ in tqdm(range(cfg.permutations), desc="similarity baseline", unit="draw", disable=None, leave=False):
            perm = base_y[torch.randperm(n, generator=gen)]
            got = _finish(mx, my, sx, sy, _stream(x, y, rows_x, perm, chunk, device, shifts, None, "permuted"))
            for m in METRICS:
                if got[m] is not None:
                    draws[m].append(got[m])
        baseline = {m: summarize(v) if v else None for m, v in draws.items()}
        baseline["seed"] = cfg.seed
    return {
        "frames": n,
        "dims": dims,
        "route": route,
        "chunk": {"rows": chunk, "columns": col_chunk},
        **main,
        "baseline": baseline,
    }


# ---- tables: matching frames --------------------------------------------------------------
def _dataset_names(table: RepresentationTable) -> list[str] | None:
    """Per dataset index of an export, a name that identifies the dataset across exports."""
    records = (table.source.get("provenance") or {}).get("dataset")
    if not isinstance(records, list) or not records or not all(isinstance(r, dict) for r in records):
        return None
    names = [str(r.get("info_sha256") or r.get("path")) for r in records]
    if len(set(names)) != len(names):  # two datasets with equal info.json: tell them apart by path
        names = [f"{r.get('info_sha256')}@{r.get('path')}" for r in records]
    return names


def frame_keys(table: RepresentationTable, by_name: bool) -> list[tuple[Any, int, int]]:
    """(dataset, episode, frame) of each row.

    Episode ids are global (dataset index · 10^6 + the dataset's episode index, as
    extraction writes them). With ``by_name`` the dataset is named by its
    ``info.json`` hash from the export's provenance, so two exports that list their
    datasets in different orders still match; else by its index.
    """
    names = _dataset_names(table) if by_name else None
    out = []
    for ep, fr in zip(table.episode.tolist(), table.frame.tolist(), strict=True):
        d, e = split_episode_id(ep)
        out.append((names[d] if names is not None and d < len(names) else d, e, int(fr)))
    return out


def _describe(key: tuple[Any, int, int]) -> str:
    d, e, f = key
    ds = f"dataset {d[:12]}" if isinstance(d, str) else f"dataset {d}"
    return f"{ds} episode {e} frame {f}"


def match_frames(a: RepresentationTable, b: RepresentationTable) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of a and of b that hold the same (dataset, episode, frame), in a's row order.

    Returns:
        (rows_a int64 [n], rows_b int64 [n]).

    Raises:
        UserInputError: the two tables do not hold exactly the same frames.
    """
    by_name = _dataset_names(a) is not None and _dataset_names(b) is not None
    ka, kb = frame_keys(a, by_name), frame_keys(b, by_name)
    pa, pb = a.source.get("path", "the first input"), b.source.get("path", "the second input")
    where_b = {k: i for i, k in enumerate(kb)}
    if len(ka) == len(kb) and all(k in where_b for k in ka):
        return torch.arange(len(ka), dtype=torch.int64), torch.tensor([where_b[k] for k in ka], dtype=torch.int64)
    set_a, set_b = set(ka), set(kb)
    order = lambda k: (str(k[0]), k[1], k[2])  # noqa: E731
    only_a = sorted(set_a - set_b, key=order)
    only_b = sorted(set_b - set_a, key=order)
    ds_a, ds_b = sorted({k[0] for k in set_a}, key=str), sorted({k[0] for k in set_b}, key=str)
    datasets = ""
    if ds_a != ds_b:
        datasets = (f"they come from different datasets ({pa}: {', '.join(str(d)[:12] for d in ds_a)}; "
                    f"{pb}: {', '.join(str(d)[:12] for d in ds_b)}); ")  # fmt: skip
    parts = []
    if only_a:
        parts.append(f"{len(only_a)} of the {len(ka)} frames of {pa} are not in {pb} (first: {_describe(only_a[0])})")
    if only_b:
        parts.append(f"{len(only_b)} of the {len(kb)} frames of {pb} are not in {pa} (first: {_describe(only_b[0])})")
    raise UserInputError(
        f"{pa} and {pb} hold different frames: {datasets}{'; '.join(parts)}; similarity compares two "
        "representations of the same frames: extract both on the same datasets with the same sampling "
        "(--episodes-per-task, --sample-seed, --stride, --max-episodes)"
    )


def _samples(rep: str, x: torch.Tensor, rows: torch.Tensor, space: str) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(vectors [N·T, d] or [N, D], the sample rows of ``rows``, tokens per frame T)."""
    if space == "flat":
        return flatten_rep(rep, x), rows, 1
    tokens = rep_tokens(rep, x)  # (N, T, d)
    t = int(tokens.shape[1])
    flat = tokens.reshape(-1, tokens.shape[-1])  # (N·T, d), token-major within a frame
    return flat, (rows[:, None] * t + torch.arange(t)).reshape(-1), t


def table_similarity(a: RepresentationTable, b: RepresentationTable, rep: str = "z",
                     cfg: SimilarityConfig = SimilarityConfig()) -> dict[str, Any]:  # fmt: skip
    """``results.<rep>`` of the similarity command: a's ``rep`` against b's on their shared frames.

    Frames are matched by (dataset, episode, frame); the clean rows only (perturbed
    views are not compared). In the channel space each token of each frame is a
    sample (tokens paired by index), so both must have the same token count.

    Raises:
        UserInputError: a lacks ``rep`` or b does, the frames differ, token counts
            differ (channel space), or a representation is constant.
    """
    xa, xb = a.require_rep(rep), b.require_rep(rep)
    rows_a, rows_b = match_frames(a, b)
    fa, sa, ta = _samples(rep, xa, rows_a, cfg.space)
    fb, sb, tb = _samples(rep, xb, rows_b, cfg.space)
    if ta != tb:
        raise UserInputError(
            f"'{rep}' has {ta} tokens per frame in {a.source.get('path', 'the first input')} and {tb} in "
            f"{b.source.get('path', 'the second input')}; the channel space pairs tokens by index: use --space flat"
        )
    out = similarity(fa, fb, cfg, sa, sb)
    return {"space": cfg.space, "tokens": ta, "samples": out.pop("frames"), "frames": int(rows_a.shape[0]), **out}
