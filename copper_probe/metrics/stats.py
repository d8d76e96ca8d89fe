"""Summary statistics across units (episodes, splits, draws), without scipy.

The Student-t quantile is computed from the regularised incomplete beta function
(continued fraction, evaluated in float64 with the modified Lentz method) and
inverted by bisection; it matches published tables to better than 1e-9.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction for the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) for a, b > 0 and x in [0, 1]."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must lie in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    # The continued fraction converges fast only below the mean; use symmetry above it.
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def student_t_cdf(t: float, dof: float) -> float:
    """P(T <= t) for Student's t with ``dof`` degrees of freedom."""
    tail = 0.5 * regularized_incomplete_beta(dof / 2.0, 0.5, dof / (dof + t * t))
    return 1.0 - tail if t >= 0 else tail


def student_t_ppf(q: float, dof: float) -> float:
    """The q-quantile of Student's t (q in (0, 1), dof > 0), by bisection to 1e-12."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile must lie in (0, 1), got {q}")
    if dof <= 0:
        raise ValueError(f"degrees of freedom must be > 0, got {dof}")
    if q < 0.5:
        return -student_t_ppf(1.0 - q, dof)
    lo, hi = 0.0, 1.0
    while student_t_cdf(hi, dof) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if student_t_cdf(mid, dof) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def summarize(values: Sequence[float] | torch.Tensor) -> dict[str, float | int | None]:
    """``{"mean", "sd", "n"}`` of a list of values (sd with ddof = 1; None when n < 2).

    Raises:
        ValueError: on an empty list or a non-finite value (a metric bug, not user input).
    """
    x = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    n = int(x.numel())
    if n == 0:
        raise ValueError("cannot summarise zero values")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"non-finite value among {x.tolist()}")
    mean = float(x.mean())
    sd = float(x.std(correction=1)) if n > 1 else None
    return {"mean": mean, "sd": sd, "n": n}


def ci95_halfwidth(values: Sequence[float] | torch.Tensor) -> float | None:
    """Half-width t_{0.975, n-1} * sd / sqrt(n) of the 95% CI of the mean; None for n = 1."""
    s = summarize(values)
    n = int(s["n"])  # type: ignore[arg-type]
    if n < 2:
        return None
    return student_t_ppf(0.975, n - 1) * float(s["sd"]) / math.sqrt(n)  # type: ignore[arg-type]


# Key orders of the summaries that the documents write (JSON keeps insertion order, so
# this order is part of every document's bytes).
SUMMARY_KEYS = ("mean", "sd", "n", "ci95")
ATTENTION_KEYS = ("mean", "sd", "ci95", "n")  # the focus and patch-masking documents


def mean_ci(
    values: Sequence[float] | torch.Tensor,
    *,
    difference: bool = False,
    unit: str | None = None,
    allow_empty: bool = False,
    keys: Sequence[str] = SUMMARY_KEYS,
) -> dict[str, float | int | bool | str | None]:
    """Mean, sd, n and the half-width of the 95% Student-t interval of the mean, across units.

    The interval is mean ± t_{0.975, n−1} · sd / √n; with n = 1 there is none (None).

    Args:
        values: one value per unit (episode, split, scene).
        difference: the values are paired differences: add ``low``, ``high`` and
            ``excludes_zero`` (None for n < 2).
        unit: what a unit is, recorded as ``unit``.
        allow_empty: no values give ``n = 0`` and Nones instead of an error.
        keys: the order of mean, sd, n and ci95 in the result.

    Raises:
        ValueError: on no values (unless ``allow_empty``) or a non-finite value (a metric bug).
    """
    x = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    if x.numel() == 0 and allow_empty:
        core: dict[str, float | int | None] = {"mean": None, "sd": None, "n": 0, "ci95": None}
    else:
        s = summarize(x)
        core = {**s, "ci95": ci95_halfwidth(x)}
    out: dict[str, float | int | bool | str | None] = {k: core[k] for k in keys}
    if difference:
        ci, mean = core["ci95"], core["mean"]
        if ci is None or mean is None:
            out.update(low=None, high=None, excludes_zero=None)
        else:
            low, high = float(mean) - float(ci), float(mean) + float(ci)
            out.update(low=low, high=high, excludes_zero=bool(low > 0 or high < 0))
    if unit is not None:
        out["unit"] = unit
    return out
