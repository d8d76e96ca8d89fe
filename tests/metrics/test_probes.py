import numpy as np
import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.io.table import PerturbedViews, RepresentationTable, validate_table
from copper_probe.metrics.probes import (
    ProbeConfig,
    action_probe,
    balanced_accuracy,
    nuisance_probe,
    parse_rep,
    r2_scores,
    ridge_path,
)

FAST = ProbeConfig(n_splits=2, alphas=(1e-3, 1e-1, 10.0, 1e3), max_iter=50)


def test_ridge_path_equals_direct_solve_in_primal_and_dual_forms():
    g = torch.Generator().manual_seed(0)
    for n, d in ((40, 6), (8, 30)):  # D <= n and D > n (kernel form)
        x = torch.randn(n, d, generator=g, dtype=torch.float64)
        y = torch.randn(n, 2, generator=g, dtype=torch.float64)
        xt = torch.randn(5, d, generator=g, dtype=torch.float64)
        pred = ridge_path(x, y, xt, [0.5, 7.0])
        xn, yn, xtn = x.numpy(), y.numpy(), xt.numpy()
        mu, sd = xn.mean(0), xn.std(0)
        xs, xts = (xn - mu) / sd, (xtn - mu) / sd
        for i, a in enumerate((0.5, 7.0)):
            w = np.linalg.solve(xs.T @ xs + a * np.eye(d), xs.T @ (yn - yn.mean(0)))
            ref = xts @ w + yn.mean(0)
            assert np.abs(pred[i].numpy() - ref).max() < 1e-9


def test_r2_scores_closed_form():
    y = torch.tensor([[0.0, 1.0, 5.0], [2.0, 3.0, 5.0]])
    pred = torch.tensor([[0.0, 2.0, 5.0], [2.0, 2.0, 5.0]])
    u, w, excluded = r2_scores(y, pred)
    # dim 0 perfect (R² 1); dim 1: SS_res 2, SS_tot 2 (R² 0); dim 2 constant (excluded).
    assert (u, w, excluded) == (pytest.approx(0.5), pytest.approx(1 - 2 / 4), 1)
    with pytest.raises(UserInputError, match="every action dimension is constant"):
        r2_scores(torch.ones(3, 2), torch.ones(3, 2))


def _linear_table(noise: float, n_eps: int = 12, frames: int = 40, d: int = 5) -> RepresentationTable:
    g = torch.Generator().manual_seed(1)
    n = n_eps * frames
    z = torch.randn(n, 1, d, generator=g, dtype=torch.float64)
    b = torch.randn(d, 2 * 2, generator=g, dtype=torch.float64)
    signal = z.reshape(n, d) @ b
    y = signal + noise * torch.randn(n, 4, generator=g, dtype=torch.float64)
    return validate_table(RepresentationTable(
        reps={"z": z}, episode=torch.arange(n_eps).repeat_interleave(frames), frame=torch.arange(frames).repeat(n_eps),
        action=y.reshape(n, 2, 2),
    )), signal


def test_ridge_probe_recovers_known_r2_on_linear_data():
    noise = 1.0
    t, signal = _linear_table(noise)
    r = action_probe(t, "z", FAST)
    expected = 1 - noise**2 / (signal.var(dim=0) + noise**2)  # per-dimension R² of the true model
    assert r["rows"] == "all" and r["form"] == "primal"
    assert r["r2"]["mean"] == pytest.approx(expected.mean().item(), abs=0.05)
    clean, _ = _linear_table(0.0)
    assert action_probe(clean, "z", FAST)["r2"]["mean"] > 0.9999


def test_ridge_probe_dual_form_when_features_exceed_rows():
    t, _ = _linear_table(0.1, n_eps=6, frames=5, d=50)
    r = action_probe(t, "z", FAST)
    assert r["form"] == "dual"
    assert -1 < r["r2"]["mean"] <= 1


def test_balanced_accuracy_closed_form():
    y = torch.tensor([0, 0, 0, 0, 1, 1, 2])
    pred = torch.tensor([0, 0, 0, 1, 1, 1, 0])
    assert balanced_accuracy(y, pred) == pytest.approx((3 / 4 + 1 + 0) / 3)


def _nuisance_table(separable: bool, n_eps: int = 8) -> RepresentationTable:
    g = torch.Generator().manual_seed(2)
    rows, ep, fr = [], [], []
    for e in range(n_eps):
        for f in range(6):
            rows.append(torch.randn(1, 4, generator=g, dtype=torch.float64))
            ep.append(e)
            fr.append(f)
    z = torch.stack(rows)
    p_z, p_row, p_kind = [], [], []
    for r in range(len(rows)):
        for k in range(2):
            shift = torch.zeros(1, 4, dtype=torch.float64)
            if separable:
                shift[0, k] = 6.0
            p_z.append(z[r] + shift + (0 if separable else torch.randn(1, 4, generator=g, dtype=torch.float64)))
            p_row.append(r)
            p_kind.append(k)
    return validate_table(RepresentationTable(
        reps={"z": z}, episode=torch.tensor(ep), frame=torch.tensor(fr),
        perturbed=PerturbedViews(reps={"z": torch.stack(p_z)}, row=torch.tensor(p_row), kind=torch.tensor(p_kind), names=("a", "b")),
    ))


def test_nuisance_probe_separable_and_random():
    sep = nuisance_probe(_nuisance_table(True), "z", FAST)
    assert sep["balanced_accuracy"]["mean"] == 1.0
    assert sep["classes"] == ["clean", "a", "b"] and sep["chance"] == pytest.approx(1 / 3)
    rnd = nuisance_probe(_nuisance_table(False, n_eps=10), "z", FAST)
    # Labels independent of the features: accuracy near chance (1/3).
    assert abs(rnd["balanced_accuracy"]["mean"] - 1 / 3) < 0.15


def test_probe_errors():
    t, _ = _linear_table(0.1)
    no_action = RepresentationTable(reps=t.reps, episode=t.episode, frame=t.frame)
    with pytest.raises(UserInputError, match="has no 'action'"):
        action_probe(no_action, "z", FAST)
    with pytest.raises(UserInputError, match="has no perturbed rows"):
        nuisance_probe(t, "z", FAST)
    with pytest.raises(UserInputError, match="'v' is not in"):
        action_probe(t, "z+v", FAST)
    with pytest.raises(UserInputError, match="expected a representation or a"):
        parse_rep("z+")
    with pytest.raises(UserInputError, match="strengths must be positive"):
        ProbeConfig(alphas=(0.0,))
    with pytest.raises(UserInputError, match="needs >= 2 folds"):
        ProbeConfig(cv_folds=1)


def _logistic_problem(n: int = 300, d: int = 40, classes: int = 4, seed: int = 0):
    from copper_probe.metrics.probes import eigen_coordinates, standardize

    g = torch.Generator().manual_seed(seed)
    scales = torch.logspace(0, 2, d, dtype=torch.float64)  # an ill-conditioned design: λ spans 10^4
    x = torch.randn(n, d, generator=g, dtype=torch.float64) * scales
    w_true = torch.randn(d, classes, generator=g, dtype=torch.float64)
    y = torch.argmax(x / scales @ w_true + 0.5 * torch.randn(n, classes, generator=g, dtype=torch.float64), dim=1)
    lam, (z,) = eigen_coordinates(*standardize(x))
    return z, lam, y


def test_preconditioned_fit_reaches_the_optimum_of_the_plain_objective():
    from copper_probe.metrics.probes import _logistic_fit, logistic_fit_preconditioned

    z, lam, y = _logistic_problem()
    for alpha in (1e-1, 10.0, 1e3):
        w, b, ok, iters = logistic_fit_preconditioned(z, lam, y, 4, alpha, tol=1e-7, max_iter=5000)
        assert ok and iters > 0
        # The optimum's stationarity condition in the original coordinates: Zᵀ(P − Y) + α W = 0, Σ(P − Y) = 0.
        p = torch.softmax(z @ w + b, dim=1)
        resid = p - torch.nn.functional.one_hot(y, 4).to(torch.float64)
        assert float((z.T @ resid + alpha * w).abs().max()) < 1e-6 * z.shape[0]
        assert float(resid.sum(dim=0).abs().max()) < 1e-6 * z.shape[0]
        # The plain L-BFGS stops at its own tolerance near the same point, and no closer to it.
        w0, b0 = _logistic_fit(z, y, 4, alpha, max_iter=20000)
        centred = lambda w, b: (z @ w + b) - (z @ w + b).mean(1, keepdim=True)  # noqa: E731
        torch.testing.assert_close(centred(w, b), centred(w0, b0), rtol=0, atol=1e-2)
        p0 = torch.softmax(z @ w0 + b0, dim=1) - torch.nn.functional.one_hot(y, 4).to(torch.float64)
        assert float((z.T @ resid + alpha * w).abs().max()) <= float((z.T @ p0 + alpha * w0).abs().max())


def test_the_cv_path_stops_past_its_minimum_and_says_so():
    from copper_probe.metrics.probes import PATH_PATIENCE, _cv_path, _Fold

    z, lam, y = _logistic_problem(n=400)
    folds = [_Fold(lam, z[i::2][:100], z[i::2][100:], y[i::2][:100], y[i::2][100:]) for i in range(2)]
    alphas = tuple(float(a) for a in torch.logspace(-3, 6, 19, dtype=torch.float64))
    loss, path = _cv_path(folds, 4, alphas, 1e-6, 1000)
    fitted = torch.isfinite(loss)
    best = int(torch.argmin(loss))
    # Fitted: from the strongest down to PATH_PATIENCE strengths weaker than the minimum, and no others.
    assert fitted.tolist() == [i >= best - PATH_PATIENCE for i in range(19)]
    assert path["strengths_fitted"] == int(fitted.sum()) and path["weakest_fitted"] == alphas[best - PATH_PATIENCE]
    assert path["fits_short_of_tol"] == 0
    # The loss rises over those weaker strengths (the stop is a reading of the data, not a guess).
    assert all(loss[i] >= loss[best] for i in range(best - PATH_PATIENCE, best))


def test_the_paths_extrapolated_starts_reach_every_optimum_in_fewer_iterations():
    from copper_probe.metrics.probes import _Fold, logistic_fit_preconditioned

    z, lam, y = _logistic_problem(n=400)
    fold = _Fold(lam, z, z[:0], y, y[:0])
    assert fold.start() is None
    last, steps = None, {"extrapolated": 0, "last solution": 0}
    onehot = torch.nn.functional.one_hot(y, 4).to(torch.float64)
    for alpha in sorted((float(a) for a in torch.logspace(-3, 6, 19, dtype=torch.float64)), reverse=True):
        start = fold.start()
        if fold.prev is not None:  # 2 w(α_i) − w(α_(i−1)): linear in log α on the equally spaced grid
            torch.testing.assert_close(start[0], 2 * fold.init[0] - fold.prev[0], rtol=0, atol=0)
        w, b, ok, it = logistic_fit_preconditioned(z, lam, y, 4, alpha, tol=1e-6, max_iter=5000, init=start)
        fold.prev, fold.init = fold.init, (w, b)
        w0, b0, ok0, it0 = logistic_fit_preconditioned(z, lam, y, 4, alpha, tol=1e-6, max_iter=5000, init=last)
        last = (w0, b0)
        assert ok and ok0
        for w_, b_ in ((w, b), (w0, b0)):  # both at the optimum: Zᵀ(P − Y) + α W = 0
            resid = torch.softmax(z @ w_ + b_, dim=1) - onehot
            assert float((z.T @ resid + alpha * w_).abs().max()) < 1e-5 * z.shape[0]
        steps["extrapolated"] += it
        steps["last solution"] += it0
    assert steps["extrapolated"] < steps["last solution"], steps


def test_path_and_full_solvers_agree_on_separable_and_random_classes():
    cfg_full = ProbeConfig(n_splits=2, alphas=(1e-3, 1e-1, 10.0, 1e3), max_iter=50, solver="full")
    cfg_path = ProbeConfig(n_splits=2, alphas=(1e-3, 1e-1, 10.0, 1e3), solver="path")
    sep = nuisance_probe(_nuisance_table(True), "z", cfg_path)
    assert sep["balanced_accuracy"]["mean"] == 1.0
    assert sep["balanced_accuracy"] == nuisance_probe(_nuisance_table(True), "z", cfg_full)["balanced_accuracy"]
    rnd = nuisance_probe(_nuisance_table(False, n_eps=10), "z", cfg_path)
    assert abs(rnd["balanced_accuracy"]["mean"] - rnd["chance"]) < 0.15
    assert nuisance_probe(_nuisance_table(True), "z", cfg_path) == sep  # deterministic
    for d in sep["splits"]:
        assert {"strengths_fitted", "weakest_fitted", "fits_short_of_tol"} <= set(d)


def test_probe_solver_settings_are_checked():
    with pytest.raises(UserInputError, match="probe solver must be one of path, full, got 'newton'"):
        ProbeConfig(solver="newton")
    for bad in (0, -1e-4, float("nan"), float("inf")):
        with pytest.raises(UserInputError, match=r"ProbeConfig.tol: expected a finite number > 0 .*, got .*; e.g. 1e-4"):
            ProbeConfig(tol=bad)
    with pytest.raises(UserInputError, match=r"ProbeConfig.max_iter: expected an integer >= 1 .*, got 0; e.g. 100"):
        ProbeConfig(max_iter=0)


def test_one_split_eigenbasis_poses_each_folds_own_problem():
    """split_folds: a fold's fit in the split's eigen coordinates (centred on its fitting rows), with penalty
    (diag(s) Q)ᵀ (diag(s) Q), is the fit on the fold's own standardised features x̃: with W = diag(s) Q w the
    logits are the same, ||W||² = wᵀ P w, and W meets the fold's own optimality condition x̃ᵀ(P − Y) + α W = 0."""
    from copper_probe.metrics.probes import (
        logistic_fit_preconditioned,
        split_folds,
        standardize,
        training_sd,
    )

    g = torch.Generator().manual_seed(3)
    n, d, c = 240, 12, 3
    x = torch.randn(n, d, generator=g, dtype=torch.float64) * torch.logspace(0, 1.5, d, dtype=torch.float64) + 5.0
    x[:, 0] = 2.0  # constant everywhere: sd set to 1 in split and fold alike
    x[:120, 1] = -1.0  # constant on the first fold's fitting rows only: its sd there is set to 1, the split's is not
    y = torch.argmax(x[:, 2:5] + torch.randn(n, c, generator=g, dtype=torch.float64), dim=1)
    fit = torch.arange(n) < 120
    masks = [(fit, ~fit), (~fit, fit)]
    (xs,) = standardize(x)
    _, q = torch.linalg.eigh(xs.T @ xs)
    folds = split_folds(xs @ q, q, x, y, masks)
    for f, (fm, vm) in zip(folds, masks):
        xt_fit, xt_val = standardize(x[fm], x[vm])
        z_fit, y_fit = f.fitting()
        s = training_sd(x[fm]) / training_sd(x)
        torch.testing.assert_close(f.penalty.matrix(), (s[:, None] * q).T @ (s[:, None] * q), rtol=0, atol=1e-12)
        torch.testing.assert_close(f.penalty.diagonal(), torch.diagonal(f.penalty.matrix()), rtol=0, atol=1e-12)
        for alpha in (0.1, 10.0):
            w, b, ok, _ = logistic_fit_preconditioned(z_fit, f.lam, y_fit, c, alpha, tol=1e-7, max_iter=5000,
                                                      penalty=f.penalty)  # fmt: skip
            assert ok
            big_w = s[:, None] * (q @ w)  # the fold's own weights
            torch.testing.assert_close(xt_fit @ big_w, z_fit @ w, rtol=0, atol=1e-9)
            torch.testing.assert_close(xt_val @ big_w, f.z_val @ w, rtol=0, atol=1e-9)
            assert abs(float((w * (f.penalty.matrix() @ w)).sum() - (big_w * big_w).sum())) < 1e-9 * float((big_w**2).sum())
            resid = torch.softmax(xt_fit @ big_w + b, dim=1) - torch.nn.functional.one_hot(y_fit, c)
            assert float((xt_fit.T @ resid + alpha * big_w).abs().max()) < 1e-6 * n
            assert float(resid.sum(dim=0).abs().max()) < 1e-6 * n


def test_nuisance_probe_with_one_split_eigenbasis_chooses_as_with_each_folds_own():
    """The shared route against per-fold eigen coordinates (the dual route's way), fitted to a tight tolerance:
    the same strengths and balanced accuracies, and the shared route is the one nuisance_probe takes (D <= n)."""
    import copper_probe.metrics.probes as probes

    def per_fold(z, q, x_tr, y_tr, masks, z_t=None):
        out = []
        for fit, val in masks:
            lam, (z_fit, z_val) = probes.eigen_coordinates(*probes.standardize(x_tr[fit], x_tr[val]))
            out.append(probes._Fold(lam, z_fit, z_val, y_tr[fit], y_tr[val]))
        return out

    table = _nuisance_table(False, n_eps=10)
    cfg = ProbeConfig(n_splits=2, alphas=(1e-2, 1e-1, 1.0, 10.0, 1e2), tol=1e-7, max_iter=5000)
    shared = nuisance_probe(table, "z", cfg)
    real = probes.split_folds
    try:
        probes.split_folds = per_fold
        reference = nuisance_probe(table, "z", cfg)
    finally:
        probes.split_folds = real
    assert [(d["alpha"], d["balanced_accuracy"]) for d in shared["splits"]] == \
        [(d["alpha"], d["balanced_accuracy"]) for d in reference["splits"]]
    assert all(d["fits_short_of_tol"] == 0 for d in shared["splits"])


def test_fits_batched_on_shared_coordinates_equal_each_fit_alone():
    """_logistic_fits: problems on subsets of one z (rows, their mean, a penalty), fitted together, reach the
    same optima as each fitted alone on its own centred rows; each stops on its own (different iterations)."""
    from copper_probe.metrics.probes import (
        _logistic_fits,
        _Problem,
        logistic_fit_preconditioned,
    )

    g = torch.Generator().manual_seed(5)
    n, r, c = 300, 10, 4
    z = torch.randn(n, r, generator=g, dtype=torch.float64) * torch.logspace(0, 1, r, dtype=torch.float64) + 0.3
    y = torch.argmax(z[:, :c] + torch.randn(n, c, generator=g, dtype=torch.float64), dim=1)
    a = torch.randn(r, r, generator=g, dtype=torch.float64)
    problems = []
    for k in range(3):
        rows = torch.arange(n) % 3 != k
        mean = z[rows].mean(dim=0)
        zc = z[rows] - mean
        pen = None if k == 0 else torch.eye(r, dtype=torch.float64) + 0.1 * k * a.T @ a
        problems.append(_Problem((zc * zc).sum(dim=0), rows, mean, pen))
    problems.append(_Problem((z * z).sum(dim=0)))  # all rows, uncentred
    alpha = 3.0
    together = _logistic_fits(z, z.T.contiguous(), y, c, alpha, problems, tol=1e-9, max_iter=5000)
    iterations = set()
    for p, (w, b, ok, it) in zip(problems, together, strict=True):
        zc = z if p.rows is None else z[p.rows] - p.mean
        yc = y if p.rows is None else y[p.rows]
        w0, b0, ok0, it0 = logistic_fit_preconditioned(zc, p.lam, yc, c, alpha, tol=1e-9, max_iter=5000,
                                                        penalty=p.penalty)  # fmt: skip
        assert ok and ok0  # (their iterations differ by rounding: uncentred rows, masked, against centred copies)
        torch.testing.assert_close(w, w0, rtol=0, atol=1e-6)
        torch.testing.assert_close(b, b0, rtol=0, atol=1e-6)
        # and at the optimum of its own objective: zcᵀ(P − Y) + α P_pen W = 0, Σ(P − Y) = 0
        resid = torch.softmax(zc @ w + b, dim=1) - torch.nn.functional.one_hot(yc, c)
        pw = w if p.penalty is None else p.penalty @ w
        assert float((zc.T @ resid + alpha * pw).abs().max()) < 1e-6 * zc.shape[0]
        assert float(resid.sum(dim=0).abs().max()) < 1e-6 * zc.shape[0]
        iterations.add(it)
    assert len(iterations) > 1


def test_fits_report_a_fit_stopped_by_its_iteration_cap():
    from copper_probe.metrics.probes import logistic_fit_preconditioned

    z, lam, y = _logistic_problem()
    w, b, ok, iters = logistic_fit_preconditioned(z, lam, y, 4, 1e-3, tol=1e-12, max_iter=3)
    assert not ok and iters == 3
    w, b, ok, iters = logistic_fit_preconditioned(z, lam, y, 4, 1e-3, tol=1e-6, max_iter=5000)
    assert ok and 3 < iters < 5000


def test_lbfgs_compact_direction_is_the_two_loop_recursions():
    from copper_probe.metrics.probes import _LBFGS

    g = torch.Generator().manual_seed(11)
    dim, m = 40, 7
    a = torch.randn(dim, dim, generator=g, dtype=torch.float64)
    hess = a @ a.T + torch.eye(dim, dtype=torch.float64)  # pairs of a convex quadratic: y = H s, sᵀy > 0
    opt = _LBFGS(torch.zeros(dim, dtype=torch.float64), 1e-8, 100)
    opt.s = [torch.randn(dim, generator=g, dtype=torch.float64) for _ in range(m)]
    opt.y = [hess @ s for s in opt.s]
    opt.g = torch.randn(dim, generator=g, dtype=torch.float64)
    opt._direction()
    q, alphas = opt.g.clone(), []  # the textbook two-loop recursion (Nocedal & Wright, Algorithm 7.4)
    for s, y in zip(reversed(opt.s), reversed(opt.y)):
        alphas.append(float(s @ q) / float(y @ s))
        q -= alphas[-1] * y
    q *= float(opt.s[-1] @ opt.y[-1]) / float(opt.y[-1] @ opt.y[-1])
    for s, y, al in zip(opt.s, opt.y, reversed(alphas)):
        q += (al - float(y @ q) / float(y @ s)) * s
    torch.testing.assert_close(opt.d, -q, rtol=1e-10, atol=1e-12)
    assert opt.gtd < 0 and opt.t == 1.0


def test_lbfgs_reaches_a_gradient_below_the_objectives_rounding_by_the_approximate_wolfe_test():
    """Near the optimum the Armijo decrease (~|g|²) is below the objective's rounding: a quadratic whose value
    carries 1e-13 of rounding-like noise stalls at |g| ~ 1e-9 on Armijo alone; the approximate Wolfe test, which
    reads the accurately computed directional derivative, accepts the steps and reaches 1e-10 of the optimum."""
    import math

    from copper_probe.metrics.probes import _LBFGS

    a = torch.logspace(0, 1, 12, dtype=torch.float64)

    def solve(noise, wolfe=True):
        opt = _LBFGS(torch.ones(12, dtype=torch.float64), 1e-9, 500)
        if not wolfe:
            opt._approximately_wolfe = lambda f, g: False
        while not opt.done:
            x = opt.trial()
            opt.update(0.5 * float((a * x * x).sum()) + noise * (1 + math.sin(1e6 * float(x.sum()))), a * x)
        return opt

    for noise in (0.0, 1e-13):
        opt = solve(noise)
        assert opt.converged and float(opt.g.abs().max()) <= 1e-9 and float(opt.x.abs().max()) < 1e-9
    assert not solve(1e-13, wolfe=False).converged  # Armijo alone stops short, truthfully
    assert not solve(1e-11).converged  # a rise beyond 1e-12 |f| is not rounding: rejected, and said so


def test_factored_penalties_on_one_basis_equal_their_matrices():
    from copper_probe.metrics.probes import _Factored, _logistic_fits, _Problem

    g = torch.Generator().manual_seed(8)
    n, r, c = 200, 8, 3
    z = torch.randn(n, r, generator=g, dtype=torch.float64)
    y = torch.argmax(z[:, :c] + torch.randn(n, c, generator=g, dtype=torch.float64), dim=1)
    q, _ = torch.linalg.qr(torch.randn(r, r, generator=g, dtype=torch.float64))
    factors = [_Factored(q, q.T.contiguous(), torch.rand(r, generator=g, dtype=torch.float64) + 0.5) for _ in range(2)]
    lam = (z * z).sum(dim=0)
    factored = _logistic_fits(z, z.T.contiguous(), y, c, 2.0, [_Problem(lam, penalty=f) for f in factors],
                              tol=1e-9, max_iter=5000)  # fmt: skip
    dense = _logistic_fits(z, z.T.contiguous(), y, c, 2.0, [_Problem(lam, penalty=f.matrix()) for f in factors],
                           tol=1e-9, max_iter=5000)  # fmt: skip
    for (w, b, ok, _), (w0, b0, ok0, _) in zip(factored, dense):
        assert ok and ok0
        torch.testing.assert_close(w, w0, rtol=0, atol=1e-7)
        torch.testing.assert_close(b, b0, rtol=0, atol=1e-7)


def test_a_fold_without_coordinates_is_refused():
    from copper_probe.metrics.probes import _Fold, _Shared

    z = torch.zeros(4, 2, dtype=torch.float64)
    y = torch.zeros(4, dtype=torch.int64)
    with pytest.raises(ValueError, match="needs its fitting coordinates or shared ones"):
        _Fold(torch.ones(2, dtype=torch.float64), None, z, None, y)
    shared = _Shared(z, z.T.contiguous(), y)
    with pytest.raises(ValueError, match="needs its fitting rows and their mean"):
        _Fold(torch.ones(2, dtype=torch.float64), None, z, None, y, shared=shared, rows=torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="needs its fitting rows and their mean"):
        _Fold(torch.ones(2, dtype=torch.float64), None, z, None, y, shared=shared, mean=torch.zeros(2, dtype=torch.float64))
    own = _Fold(torch.ones(2, dtype=torch.float64), None, z, None, y, shared=shared)  # all of the shared rows
    assert own.fitting()[0] is z and own.problem().rows is None


@pytest.mark.parametrize("shape", [(60, 25), (40, 300)])  # primal and dual
def test_eigen_coordinates_preserve_the_inner_products_and_diagonalise_the_gram(shape):
    from copper_probe.metrics.probes import eigen_coordinates, standardize

    g = torch.Generator().manual_seed(7)
    n, d = shape
    x = torch.randn(n, d, generator=g, dtype=torch.float64)
    other = torch.randn(9, d, generator=g, dtype=torch.float64)
    xs, os_ = standardize(x, other)
    lam, (z, z_o) = eigen_coordinates(xs, os_)
    assert lam.numel() == min(d, n - 1)  # centring removes one direction where D >= n
    torch.testing.assert_close(z.T @ z, torch.diag(lam), rtol=0, atol=1e-9 * float(lam.max()))
    # The coordinates keep every inner product with the training rows: a model on them is a model on the features.
    torch.testing.assert_close(z @ z.T, xs @ xs.T, rtol=0, atol=1e-9 * float(lam.max()))
    torch.testing.assert_close(z_o @ z.T, os_ @ xs.T, rtol=0, atol=1e-9 * float(lam.max()))


@pytest.mark.parametrize("rows", [7, 50, 64])  # blocks that do not divide n, one block exactly, one larger block
def test_symmetric_gram_is_the_exactly_symmetric_kernel(rows):
    from copper_probe.metrics.probes import symmetric_gram

    x = torch.randn(50, 30, generator=torch.Generator().manual_seed(10), dtype=torch.float64)
    k = symmetric_gram(x, rows)
    assert torch.equal(k, k.T) and torch.isfinite(k).all()
    torch.testing.assert_close(k, x @ x.T, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rank", [0, 5, 200])  # no rotation, a partial one, more than the rows (clamped)
def test_kernel_coordinates_keep_every_inner_product(rank):
    from copper_probe.metrics.probes import _kernel_coordinates, kernel_coordinates, standardize

    g = torch.Generator().manual_seed(11)
    n, d = 50, 300
    x = torch.randn(n, d, generator=g, dtype=torch.float64) * torch.logspace(0, 1, d, dtype=torch.float64)
    other = torch.randn(9, d, generator=g, dtype=torch.float64)
    xs, os_ = standardize(x, other)
    lam, (z, z_o) = kernel_coordinates(xs, os_, rank=rank)
    scale = float((xs * xs).sum(dim=1).max())
    assert z.shape == (n, n) and z_o.shape == (9, n) and z.is_contiguous() and z_o.is_contiguous()
    # Z Zᵀ = X Xᵀ and Z_o Zᵀ = X_o Xᵀ: a model on the coordinates is a model on the features, for every row.
    torch.testing.assert_close(z @ z.T, xs @ xs.T, rtol=0, atol=1e-10 * scale)
    torch.testing.assert_close(z_o @ z.T, os_ @ xs.T, rtol=0, atol=1e-10 * scale)
    torch.testing.assert_close(z.sum(dim=0), torch.zeros(n, dtype=torch.float64), rtol=0, atol=1e-9 * scale**0.5)
    torch.testing.assert_close(lam, (z * z).sum(dim=0), rtol=1e-12, atol=0)
    _, z2, z_t, _ = _kernel_coordinates(xs, os_, rank=rank, power=3, products=torch.float64, record=None)
    assert torch.equal(z2, z) and torch.equal(z_t, z.T) and z_t.is_contiguous()  # both layouts the fits read


def test_kernel_coordinates_rotate_onto_the_leading_directions():
    """A planted kernel with five dominant directions: after the rotation the first five coordinates carry the
    five leading eigenvalues, uncoupled from the rest (ZᵀZ diagonal there), as the eigen coordinates would."""
    from copper_probe.metrics.probes import kernel_coordinates

    g = torch.Generator().manual_seed(12)
    n, d = 60, 400
    scales = torch.tensor([40.0, 30.0, 20.0, 12.0, 8.0], dtype=torch.float64)
    loadings = torch.randn(5, d, generator=g, dtype=torch.float64)
    x = (torch.randn(n, 5, generator=g, dtype=torch.float64) * scales) @ loadings
    x = x + 0.01 * torch.randn(n, d, generator=g, dtype=torch.float64)
    x = x - x.mean(dim=0)
    lam, (z,) = kernel_coordinates(x, rank=5)
    top = torch.linalg.eigvalsh(x @ x.T).flip(0)[:5]
    torch.testing.assert_close(lam[:5], top, rtol=1e-9, atol=0)
    gram = z.T @ z
    assert float(gram[:5, 5:].abs().max()) < 1e-7 * float(top[-1])
    off = gram[:5, :5] - torch.diag(torch.diagonal(gram[:5, :5]))
    assert float(off.abs().max()) < 1e-7 * float(top[-1])
    again = kernel_coordinates(x, rank=5)
    assert torch.equal(again[1][0], z)  # seeded: the same coordinates on every run


def test_kernel_coordinates_in_float32_products_keep_inner_products_to_float32_rounding():
    from copper_probe.metrics.probes import kernel_coordinates, standardize

    g = torch.Generator().manual_seed(15)
    x = (torch.randn(80, 600, generator=g) * torch.logspace(0, 1, 600)).to(torch.float32)
    other = torch.randn(9, 600, generator=g).to(torch.float32)
    xs, os_ = standardize(x, other, dtype=torch.float32)
    assert xs.dtype == os_.dtype == torch.float32
    ref, ref_o = standardize(x, other)  # float64: the float32 rows are the same values rounded
    torch.testing.assert_close(xs.double(), ref, rtol=0, atol=1e-6 * float(ref.abs().max()))
    record: dict[str, int] = {}
    lam, (z, z_o) = kernel_coordinates(xs, os_, products=torch.float32, record=record)
    assert record == {"float32": 1} and z.dtype == z_o.dtype == lam.dtype == torch.float64
    x64, o64 = xs.double(), os_.double()
    scale = float((x64 * x64).sum(dim=1).max())
    # Z Zᵀ = X Xᵀ to float32 rounding of the products (~1e-7 of the rows' squared norms), no worse.
    torch.testing.assert_close(z @ z.T, x64 @ x64.T, rtol=0, atol=1e-6 * scale)
    torch.testing.assert_close(z_o @ z.T, o64 @ x64.T, rtol=0, atol=1e-6 * scale)
    assert float((z @ z.T - x64 @ x64.T).abs().max()) > 1e-12 * scale  # the products really were float32
    again = kernel_coordinates(xs, os_, products=torch.float32)
    assert torch.equal(again[1][0], z) and torch.equal(again[1][1], z_o)


def test_a_float32_kernel_too_coarse_for_its_factor_is_multiplied_again_in_float64():
    """Two rows that differ by 1e-3 of their norm: the kernel's smallest pivot² is ~1e-6 of its diagonal, inside
    the float64 floor but below the float32 one, so the float32 kernel is dropped and the float64 one kept, giving
    exactly the coordinates of float64 products."""
    from copper_probe.metrics.probes import PIVOT_FLOOR, PIVOT_FLOOR_FLOAT32, kernel_coordinates, standardize

    g = torch.Generator().manual_seed(16)
    x = torch.randn(30, 200, generator=g)
    x[7] = x[3] + 1e-3 * torch.randn(200, generator=g)
    xs, os_ = standardize(x.to(torch.float32), torch.randn(4, 200, generator=g).to(torch.float32), dtype=torch.float32)
    k = xs.double() @ xs.double().T
    c = float(k.diagonal().mean())
    pivot2 = float(torch.linalg.cholesky(k + c).diagonal().min()) ** 2 / float(k.diagonal().max() + c)
    assert PIVOT_FLOOR < pivot2 < PIVOT_FLOOR_FLOAT32
    record: dict[str, int] = {}
    lam, (z, z_o) = kernel_coordinates(xs, os_, products=torch.float32, record=record)
    assert record == {"float64": 1}
    lam64, (z64, z_o64) = kernel_coordinates(xs.double(), os_.double())
    assert torch.equal(lam, lam64) and torch.equal(z, z64) and torch.equal(z_o, z_o64)


def test_nuisance_probe_multiplies_in_float64_once_a_float32_kernel_was_too_coarse(monkeypatch):
    """Perturbed rows of one kind that differ from their clean rows by 1e-3: every fold's kernel is too coarse in
    float32; the first is multiplied again in float64, and every later kernel in float64 at once."""
    import copper_probe.metrics.probes as probes

    table = _wide_nuisance_table(dtype=torch.float32)
    p = table.perturbed
    g = torch.Generator().manual_seed(17)
    near = p.kind == 1
    p.reps["z"][near] = table.reps["z"][p.row[near]] + 1e-3 * torch.randn(int(near.sum()), 1, 160, generator=g)
    calls = []
    real = probes._kernel_coordinates

    def counted(*a, **kw):
        calls.append(kw["products"])
        return real(*a, **kw)

    monkeypatch.setattr(probes, "_kernel_coordinates", counted)
    out = nuisance_probe(table, "z", ProbeConfig(n_splits=2, alphas=(1.0, 10.0)))
    assert calls == [torch.float32] + [torch.float64] * 11
    assert [d["kernels"] for d in out["splits"]] == [{"float64": 6}, {"float64": 6}]


@pytest.mark.parametrize("case", ["fewer features than rows", "repeated rows"])
def test_kernel_coordinates_fall_back_to_the_eigenbasis_on_a_singular_kernel(case):
    from copper_probe.metrics.probes import eigen_coordinates, kernel_coordinates, standardize

    g = torch.Generator().manual_seed(13)
    x = torch.randn(30, 5 if case == "fewer features than rows" else 200, generator=g, dtype=torch.float64)
    if case == "repeated rows":
        x[7] = x[3]
    other = torch.randn(4, x.shape[1], generator=g, dtype=torch.float64)
    xs, os_ = standardize(x, other)
    record: dict[str, int] = {}
    lam, (z, z_o) = kernel_coordinates(xs, os_, record=record)
    assert record == {"eigen": 1}
    lam_e, (z_e, z_oe) = eigen_coordinates(xs, os_)
    assert torch.equal(lam, lam_e) and torch.equal(z, z_e) and torch.equal(z_o, z_oe)
    assert lam.numel() == (5 if case == "fewer features than rows" else 28)  # centring and the repeat: two fewer


def _wide_nuisance_table(n_eps: int = 6, dim: int = 160, dtype: torch.dtype = torch.float64) -> RepresentationTable:
    """Clean rows and two perturbations of them, features (dim) outnumbering the rows: the dual route."""
    g = torch.Generator().manual_seed(14)
    z = torch.randn(n_eps * 5, 1, dim, generator=g, dtype=torch.float64)
    ep = torch.arange(n_eps).repeat_interleave(5)
    shift = torch.zeros(2, 1, dim, dtype=torch.float64)
    shift[0, 0, :8], shift[1, 0, 8:16] = 0.6, 0.6  # weakly separable: the strength matters
    p_row = torch.arange(n_eps * 5).repeat(2)
    p_kind = torch.arange(2).repeat_interleave(n_eps * 5)
    p_z = z[p_row] + shift[p_kind] + 0.5 * torch.randn(p_row.numel(), 1, dim, generator=g, dtype=torch.float64)
    return validate_table(RepresentationTable(
        reps={"z": z.to(dtype)}, episode=ep, frame=torch.arange(5).repeat(n_eps),
        perturbed=PerturbedViews(reps={"z": p_z.to(dtype)}, row=p_row, kind=p_kind, names=("a", "b")),
    ))  # fmt: skip


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_nuisance_probe_in_kernel_coordinates_chooses_as_in_eigen_coordinates(monkeypatch, dtype):
    """The dual route (features outnumber every fold's rows) in Cholesky coordinates against the eigen
    coordinates it replaced, both fitted to a tight tolerance: the same strengths and balanced accuracies;
    float32 features have their kernels multiplied in float32, float64 ones in float64."""
    import copper_probe.metrics.probes as probes

    table = _wide_nuisance_table(dtype=dtype)
    cfg = ProbeConfig(n_splits=2, alphas=(1e-1, 1.0, 10.0, 1e2, 1e3), tol=1e-7, max_iter=5000)
    calls = []
    real = probes._kernel_coordinates

    def counted(*a, **kw):
        calls.append((a[0].shape, kw["products"], a[0].dtype))
        return real(*a, **kw)

    def eigen(*a, **kw):
        lam, (z, *outs) = probes.eigen_coordinates(*(t.double() for t in a))
        return lam, z, z.T.contiguous(), outs

    monkeypatch.setattr(probes, "_kernel_coordinates", counted)
    new = nuisance_probe(table, "z", cfg)
    monkeypatch.setattr(probes, "_kernel_coordinates", eigen)
    reference = nuisance_probe(table, "z", cfg)
    assert len(calls) == 2 * 6 and all(n < 160 for (n, _), _, _ in calls)  # five folds and the final fit, per split
    assert all(p == dtype and d == dtype for _, p, d in calls)
    name = str(dtype).removeprefix("torch.")
    assert all(d["kernels"] == {name: 6} for d in new["splits"])  # every kernel kept in the features' precision
    assert [(d["alpha"], d["balanced_accuracy"]) for d in new["splits"]] == \
        [(d["alpha"], d["balanced_accuracy"]) for d in reference["splits"]]
    assert all(d["fits_short_of_tol"] == 0 for d in new["splits"])
    assert 0.5 < new["balanced_accuracy"]["mean"] < 1.0  # neither chance nor trivially separable