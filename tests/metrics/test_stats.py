import math

import pytest
import torch

from copper_probe.metrics.stats import (
    ci95_halfwidth,
    regularized_incomplete_beta,
    student_t_cdf,
    student_t_ppf,
    summarize,
)

# t_{0.975, dof} from published tables (Abramowitz & Stegun 26.10; NIST handbook).
T_TABLE = {1: 12.7062047362, 2: 4.3026527297, 3: 3.1824463053, 5: 2.5705818366, 10: 2.2281388520,
           19: 2.0930240544, 30: 2.0422724563, 39: 2.0226909200, 120: 1.9799304050}


@pytest.mark.parametrize("dof,expected", sorted(T_TABLE.items()))
def test_t_quantile_matches_tables(dof, expected):
    assert student_t_ppf(0.975, dof) == pytest.approx(expected, abs=1e-8)


def test_t_quantile_is_symmetric_and_inverts_cdf():
    for dof in (1, 4, 17):
        for q in (0.6, 0.9, 0.995):
            t = student_t_ppf(q, dof)
            assert student_t_cdf(t, dof) == pytest.approx(q, abs=1e-10)
            assert student_t_ppf(1 - q, dof) == pytest.approx(-t, abs=1e-10)


def test_incomplete_beta_closed_forms():
    # I_x(1, 1) = x and I_x(a, 1) = x^a.
    for x in (0.1, 0.5, 0.93):
        assert regularized_incomplete_beta(1.0, 1.0, x) == pytest.approx(x, abs=1e-13)
        assert regularized_incomplete_beta(3.5, 1.0, x) == pytest.approx(x**3.5, abs=1e-13)
    with pytest.raises(ValueError, match="must lie in"):
        regularized_incomplete_beta(1.0, 1.0, 1.5)


def test_quantile_argument_errors():
    with pytest.raises(ValueError, match="quantile must lie"):
        student_t_ppf(1.0, 3)
    with pytest.raises(ValueError, match="degrees of freedom"):
        student_t_ppf(0.9, 0)


def test_summarize_and_ci():
    vals = [1.0, 2.0, 4.0, 7.0]
    s = summarize(vals)
    sd = torch.tensor(vals, dtype=torch.float64).std(correction=1).item()
    assert s == {"mean": 3.5, "sd": pytest.approx(sd), "n": 4}
    assert ci95_halfwidth(vals) == pytest.approx(T_TABLE[3] * sd / 2.0, rel=1e-10)
    assert summarize([0.5]) == {"mean": 0.5, "sd": None, "n": 1}
    assert ci95_halfwidth([0.5]) is None


def test_summarize_rejects_empty_and_nan():
    with pytest.raises(ValueError, match="zero values"):
        summarize([])
    with pytest.raises(ValueError, match="non-finite"):
        summarize([1.0, math.nan])
