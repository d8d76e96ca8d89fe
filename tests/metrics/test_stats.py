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


def test_mean_ci_is_the_student_t_interval_of_summarize():
    from copper_probe.metrics.stats import ATTENTION_KEYS, mean_ci

    values = [0.2, 0.4, 0.9]
    s = mean_ci(values)
    assert list(s) == ["mean", "sd", "n", "ci95"]
    assert s["mean"] == pytest.approx(0.5) and s["n"] == 3
    assert s["sd"] == summarize(values)["sd"] and s["ci95"] == ci95_halfwidth(values)
    # t_{0.975, 2} = 4.302653 (published tables); sd = sqrt(0.13).
    assert s["ci95"] == pytest.approx(4.302653 * math.sqrt(0.13) / math.sqrt(3), rel=1e-6)
    assert mean_ci([0.7], keys=ATTENTION_KEYS) == {"mean": 0.7, "sd": None, "ci95": None, "n": 1}
    assert list(mean_ci([0.7], keys=ATTENTION_KEYS)) == ["mean", "sd", "ci95", "n"]
    assert mean_ci([], allow_empty=True) == {"mean": None, "sd": None, "n": 0, "ci95": None}
    with pytest.raises(ValueError, match="cannot summarise zero values"):
        mean_ci([])
    with pytest.raises(ValueError, match="non-finite"):
        mean_ci([1.0, float("nan")])


def test_mean_ci_of_differences_gives_the_interval_and_whether_it_excludes_zero():
    from copper_probe.metrics.stats import mean_ci

    d = mean_ci([1.0, 2.0, 3.0], difference=True, unit="episodes")
    assert list(d) == ["mean", "sd", "n", "ci95", "low", "high", "excludes_zero", "unit"]
    assert d["mean"] == 2.0 and d["sd"] == 1.0 and d["n"] == 3 and d["unit"] == "episodes"
    assert d["ci95"] == pytest.approx(4.302652729749464 / math.sqrt(3), rel=1e-9)
    assert d["low"] == pytest.approx(2.0 - d["ci95"]) and d["high"] == pytest.approx(2.0 + d["ci95"])
    assert d["excludes_zero"] is False  # 2 ± 2.48
    assert mean_ci([1.0, 1.1, 1.2], difference=True)["excludes_zero"] is True
    assert mean_ci([-1.0, 1.0], difference=True)["excludes_zero"] is False
    one = mean_ci([0.5], difference=True)
    assert one["ci95"] is None and one["low"] is None and one["excludes_zero"] is None
    assert mean_ci([], difference=True, allow_empty=True)["n"] == 0
