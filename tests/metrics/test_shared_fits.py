"""The geometry's fast route: shared statistics and block Krylov fits against the exact route, and their certificate."""

import dataclasses
import json
import math

import pytest
import torch
from tablemakers import angle_table

import copper_probe.metrics.shared_fits as shared_fits
import copper_probe.metrics.subspace as subspace
from copper_probe.cli import main
from copper_probe.errors import UserInputError
from copper_probe.io import save_feature_file
from copper_probe.io.table import PerturbedViews, RepresentationTable, validate_table
from copper_probe.metrics.geometry import GeometryConfig, change_vectors, geometry
from copper_probe.metrics.splits import episode_splits, episode_tasks
from copper_probe.metrics.subspace import (
    ANGLE_TOLERANCE,
    KRYLOV_TOLERANCE,
    dense_eigenpairs,
    fast_singular_subspace,
    haar_subspaces,
    top_eigenpairs,
    top_singular_subspace,
)


def _noisy(table: RepresentationTable, sd: float, seed: int) -> RepresentationTable:
    g = torch.Generator().manual_seed(seed)
    z = table.reps["z"] + sd * torch.randn(table.reps["z"].shape, generator=g, dtype=torch.float64)
    p = table.perturbed
    pz = p.reps["z"] + sd * torch.randn(p.reps["z"].shape, generator=g, dtype=torch.float64)
    return validate_table(RepresentationTable(reps={"z": z}, episode=table.episode, frame=table.frame, task=table.task,
                                              perturbed=PerturbedViews(reps={"z": pz}, row=p.row, kind=p.kind,
                                                                       names=p.names)))  # fmt: skip


def _max_difference(a, b, path="") -> float:
    """Largest |Δ| over every float of two result objects whose other values must be equal (certificates aside)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        return max([_max_difference(a[k], b[k], f"{path}.{k}") for k in a if k != "certificate"] + [0.0])
    if isinstance(a, list):
        assert len(a) == len(b), path
        return max([_max_difference(x, y, path) for x, y in zip(a, b)] + [0.0])
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b)
    assert a == b, (path, a, b)
    return 0.0


@pytest.fixture(scope="module")
def planted():
    """Temporal changes in e_0..e_2, perturbation changes at 0.6 rad from them, small isotropic noise: a clear gap at 3."""
    return _noisy(angle_table(0.6, k=3, dim=16, tokens=3, episodes=20, frames=16, kinds=3, tasks=True), 0.01, 4)


@pytest.mark.parametrize("space", ["channel", "flat"])
@pytest.mark.parametrize("statistics", ["moments", "gram", "per fit"])
def test_the_fast_route_gives_the_exact_numbers_on_a_planted_subspace(planted, space, statistics, monkeypatch):
    if statistics != "moments":
        monkeypatch.setattr(shared_fits, "MOMENTS_MAX_BYTES", 0)
        monkeypatch.setattr(shared_fits, "GRAM_DENSE_MAX", 0)  # block Krylov on every sub-block large enough for it
    if statistics == "per fit":  # neither sum fits: every subset is fitted on its own, by block Krylov
        monkeypatch.setattr(shared_fits, "GRAM_MAX_BYTES", 0)
    cfg = dict(rank=3, ranks=(1, 2, 3, 4), n_splits=3, space=space)
    exact = geometry(planted, "z", GeometryConfig(**cfg, solver="exact"))
    fast = geometry(planted, "z", GeometryConfig(**cfg))
    worst = _max_difference(exact, fast)
    print(f"{space}/{statistics}: max |fast − exact| over every number = {worst:.2e}")
    assert worst < 1e-9
    if space == "channel":  # the planted answer, up to the noise
        assert fast["overlap"]["mean"] == pytest.approx(math.cos(0.6) ** 2, abs=5e-3)
    cert = fast["certificate"]
    assert cert["solver"] == "fast" and cert["statistics"] == statistics and cert["fits"] == 3 * (3 + 2 * 3)
    # The stopping rule bounds every eigen-residual by KRYLOV_TOLERANCE θ_1, so the singular triplets' relative
    # residuals (over σ_i σ_1) by KRYLOV_TOLERANCE σ_1 / σ_i: a warm-started fit stops just inside it (1.05e-8 here).
    assert cert["max_relative_residual"] < 10 * KRYLOV_TOLERANCE
    assert 3 not in cert["ill_determined_ranks"]  # the planted rank has a gap
    by_rank = {r["rank"]: r for r in cert["ranks"]}
    assert by_rank[3]["angle_bound"] < ANGLE_TOLERANCE
    if space == "channel":  # the planted rank-3 structure per token: a clear gap after σ_3
        assert by_rank[3]["gap"] > 10
    if statistics == "gram" and space == "flat":
        assert cert["routes"].get("krylov", 0) > 0  # the larger sub-blocks go through block Krylov
    assert exact["certificate"]["solver"] == "exact"


@pytest.mark.parametrize("segment_rows", [1, 5, 4096])
def test_moments_from_segments_of_any_length_give_the_exact_numbers(planted, segment_rows, monkeypatch):
    """The moments route groups the vectors of episodes that play the same part in every split into segments of at
    most _SEGMENT_ROWS rows: one row per segment, a few, or every row of a signature at once give the same sums."""
    monkeypatch.setattr(shared_fits, "_SEGMENT_ROWS", segment_rows)
    cfg = dict(rank=3, ranks=(1, 2, 3, 4), n_splits=4, space="channel")
    exact = geometry(planted, "z", GeometryConfig(**cfg, solver="exact"))
    fast = geometry(planted, "z", GeometryConfig(**cfg))
    assert fast["certificate"]["statistics"] == "moments"
    assert _max_difference(exact, fast) < 1e-9


def test_two_runs_of_the_gram_route_are_identical(planted, monkeypatch):
    monkeypatch.setattr(shared_fits, "MOMENTS_MAX_BYTES", 0)
    cfg = GeometryConfig(rank=3, ranks=(1, 2, 3, 4), n_splits=3, space="flat")
    a, b = geometry(planted, "z", cfg), geometry(planted, "z", cfg)
    assert json.dumps(a, allow_nan=False) == json.dumps(b, allow_nan=False)


def _degenerate_table() -> RepresentationTable:
    """Each sampled frame shifted by 1 along every coordinate (one kind per coordinate): the δ_N moments are
    multiples of I, so no leading subspace of them is determined."""
    g = torch.Generator().manual_seed(0)
    dim, z, ep, fr, pz, prow, pkind = 6, [], [], [], [], [], []
    for e in range(10):
        pos = torch.zeros(1, dim, dtype=torch.float64)
        for t in range(8):
            pos = pos.clone()
            pos[0, :2] += torch.randn(2, generator=g, dtype=torch.float64)
            row = len(z)
            z.append(pos)
            ep.append(e)
            fr.append(t)
            if t in (1, 3, 5):
                for j in range(dim):
                    shifted = pos.clone()
                    shifted[0, j] += 1.0
                    pz.append(shifted)
                    prow.append(row)
                    pkind.append(j)
    return validate_table(RepresentationTable(
        reps={"z": torch.stack(z)}, episode=torch.tensor(ep), frame=torch.tensor(fr),
        perturbed=PerturbedViews(reps={"z": torch.stack(pz)}, row=torch.tensor(prow), kind=torch.tensor(pkind),
                                 names=tuple(f"shift{j}" for j in range(dim)))))  # fmt: skip


def test_a_repeated_singular_value_is_reported_as_ill_determined():
    res = geometry(_degenerate_table(), "z", GeometryConfig(rank=2, ranks=(1, 2, 3), n_splits=2))
    cert = res["certificate"]
    # Every U_N is a rank-k slice of an isotropic spectrum: no subspace is determined, exact or not.
    assert cert["ill_determined_ranks"] == [1, 2, 3]
    assert all(r["angle_bound"] == 1.0 for r in cert["ranks"])
    from copper_probe.diagnostics.geometry import certificate_reading

    assert "ill-determined at ranks 1, 2, 3" in certificate_reading(cert)


def test_top_eigenpairs_known_spectrum_residuals_and_gaps():
    g = torch.Generator().manual_seed(1)
    n, k = 400, 10
    q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    lam = torch.cat([torch.linspace(100.0, 50.0, k, dtype=torch.float64), torch.linspace(5.0, 0.0, n - k, dtype=torch.float64)])
    a = (q * lam) @ q.T
    fit = top_eigenpairs(lambda x: a @ x, n, k, seed=0)
    assert fit.route == "krylov" and fit.products > 0
    torch.testing.assert_close(fit.values[:k], lam[:k], rtol=0, atol=1e-9)
    assert float(fit.residuals.max()) <= KRYLOV_TOLERANCE * 100 * 1.01
    # The gap at the fitted rank is stated conservatively (θ_{k+1} plus its residual, which the iteration brings
    # within a tenth of θ_k − θ_{k+1}): never above the true one.
    assert math.sqrt(50.0 / (5.0 + 0.1 * 45.0)) <= fit.gap(k) <= math.sqrt(50.0 / 5.0) * (1 + 1e-12)
    exact = q[:, :k]
    assert float(((exact.T @ fit.vectors) ** 2).sum() / k) == pytest.approx(1.0, abs=1e-12)
    # Davis–Kahan: the residuals' norm (<= sqrt(k) · tol · θ_1) over the gap θ_k − θ_{k+1} = 45.
    assert fit.angle_bound(k) <= math.sqrt(k) * KRYLOV_TOLERANCE * 100 * 1.01 / 45.0
    small = dense_eigenpairs(a[:20, :20], 3)
    assert small.route == "eigh" and small.values.numel() == 4
    with pytest.raises(UserInputError, match="rank 0 is not feasible"):
        top_eigenpairs(lambda x: a @ x, n, 0, seed=0)


@pytest.mark.parametrize("shape", [(300, 40), (200, 3000), (2000, 600), (600, 2000)])  # formed matrix; implicit products
def test_fast_singular_subspace_equals_the_exact_fit(shape):
    g = torch.Generator().manual_seed(2)
    n, d = shape
    k = 8
    signal = torch.randn(n, k, generator=g) * torch.logspace(1, 0, k) @ torch.linalg.qr(torch.randn(d, k, generator=g))[0].T
    x = signal + 0.01 * torch.randn(n, d, generator=g)
    u_f, s_f, fit = fast_singular_subspace(x, k)
    u_e, s_e = top_singular_subspace(x, k)
    torch.testing.assert_close(s_f, s_e, rtol=1e-10, atol=0)
    m = u_f.T @ u_e
    assert max(abs(1 - float((m[:j, :j] ** 2).sum()) / j) for j in range(1, k + 1)) < 1e-10
    # The iteration stops at eigen residuals <= tol · σ_1²; a triplet's relative residual is that over σ_i σ_1.
    assert fit.relative_residual() <= KRYLOV_TOLERANCE * float(s_f[0] / s_f[-1]) * 1.01


def test_solver_flag_and_config_errors(tmp_path, planted, capsys):
    with pytest.raises(UserInputError, match="solver"):
        GeometryConfig(solver="randomized")
    path = save_feature_file(planted, tmp_path / "planted.npz")
    out = tmp_path / "exact.json"
    assert main(["geometry", str(path), "--rank", "3", "--ranks", "1,2,3", "--splits", "2", "--solver", "exact",
                 "--json", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    assert doc["settings"]["solver"] == "exact" and doc["results"]["z"]["certificate"]["solver"] == "exact"
    assert "exact" in doc["readings"]["solver"] and "65" not in doc["readings"]["certificate"]["z"]
    assert main(["geometry", str(path), "--solver", "randomized"]) == 2
    assert "invalid choice: 'randomized'" in capsys.readouterr().err


def test_an_unconverged_iteration_returns_what_it_reached_or_falls_back():
    g = torch.Generator().manual_seed(3)
    n, k = 600, 8
    q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    lam = torch.linspace(1.0, 0.9, n, dtype=torch.float64)  # no gap anywhere: slow to converge
    a = (q * lam) @ q.T
    reached = top_eigenpairs(lambda x: a @ x, n, k, seed=0, budget=34, fallback=False)
    assert reached.route == "krylov" and reached.products >= 34 and reached.vectors.shape == (n, k)
    assert float(reached.residuals.max()) > 1e-11  # not converged, and it says so in its residuals
    fell_back = top_eigenpairs(lambda x: a @ x, n, k, seed=0, budget=34)
    assert fell_back.route == "eigh"
    torch.testing.assert_close(fell_back.values[:k], lam[:k], rtol=0, atol=1e-12)


def test_a_restarted_iteration_keeps_its_ritz_vectors_and_converges_to_the_exact_pairs():
    g = torch.Generator().manual_seed(4)
    n, k = 1500, 6
    b = k + 8 + 1
    q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    # A slowly decaying spectrum: more than 8 (or, for a slow spectrum, KRYLOV_BLOCKS) blocks are needed, so the
    # iteration restarts.
    lam = torch.cat([torch.linspace(10.0, 9.0, k + 1, dtype=torch.float64), torch.linspace(8.9, 0.0, n - k - 1, dtype=torch.float64)])
    a = (q * lam) @ q.T
    for slow, blocks in ((False, 8), (True, subspace.KRYLOV_BLOCKS)):
        fit = top_eigenpairs(lambda x: a @ x, n, k, seed=0, slow=slow)
        assert fit.route == "krylov" and fit.products > blocks * b  # restarted at least once
        torch.testing.assert_close(fit.values[:k], lam[:k], rtol=0, atol=1e-9)
        assert float(fit.residuals.max()) <= KRYLOV_TOLERANCE * 10 * 1.01
        assert float(((q[:, :k].T @ fit.vectors) ** 2).sum() / k) == pytest.approx(1.0, abs=1e-12)


def test_a_slow_fit_checks_after_half_the_blocks_its_residual_decay_predicts():
    from copper_probe.metrics.subspace import KRYLOV_CHECK_EVERY, _blocks_to_next_check

    assert _blocks_to_next_check([], 1e-8, 10) == KRYLOV_CHECK_EVERY  # nothing measured yet
    assert _blocks_to_next_check([(100, -2.0)], 1e-8, 10) == KRYLOV_CHECK_EVERY
    # 2 decades in 100 products: the 4 left to 1e-8 need 200 products, 20 blocks of 10; half of them
    assert _blocks_to_next_check([(100, -2.0), (200, -4.0)], 1e-8, 10) == 10
    assert _blocks_to_next_check([(100, -2.0), (200, -2.0)], 1e-8, 10) == KRYLOV_CHECK_EVERY  # stalled
    assert _blocks_to_next_check([(100, -6.0), (200, -7.9)], 1e-8, 10) == KRYLOV_CHECK_EVERY  # close: the minimum


def test_a_slow_fit_checks_less_often_and_still_converges_to_the_exact_pairs(monkeypatch):
    """A flat spectrum that needs several restarts: the slow fit's checks come at growing intervals, fewer than
    one per KRYLOV_CHECK_EVERY blocks, and its pairs are the exact ones to the tolerance."""
    g = torch.Generator().manual_seed(5)
    n, k = 2000, 6
    q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    lam = torch.cat([torch.linspace(10.0, 9.0, k + 1, dtype=torch.float64),
                     torch.linspace(8.95, 0.0, n - k - 1, dtype=torch.float64)])  # fmt: skip
    a = (q * lam) @ q.T
    checks = []
    real = subspace._blocks_to_next_check

    def spy(history, tol, b):
        checks.append(history[-1][0])
        return real(history, tol, b)

    monkeypatch.setattr(subspace, "_blocks_to_next_check", spy)
    fit = top_eigenpairs(lambda x: a @ x, n, k, seed=0, slow=True)
    b = k + 8 + 1
    assert fit.route == "krylov" and fit.products > subspace.KRYLOV_BLOCKS * b  # restarted at least once
    assert len(checks) < fit.products / (subspace.KRYLOV_CHECK_EVERY * b)
    assert max(p1 - p0 for p0, p1 in zip(checks, checks[1:])) > subspace.KRYLOV_CHECK_EVERY * b  # some skipped
    torch.testing.assert_close(fit.values[:k], lam[:k], rtol=0, atol=1e-9)
    assert float(fit.residuals.max()) <= KRYLOV_TOLERANCE * 10 * 1.01


def test_the_gram_fits_start_from_the_previous_split_and_give_the_same_numbers(planted, monkeypatch):
    monkeypatch.setattr(shared_fits, "MOMENTS_MAX_BYTES", 0)
    monkeypatch.setattr(shared_fits, "GRAM_DENSE_MAX", 0)
    cfg = GeometryConfig(rank=3, ranks=(1, 2, 3, 4), n_splits=3, space="flat")
    starts = []
    warm_start = shared_fits.SharedStatistics._warm_start

    def spy(self, g, rows):
        out = warm_start(self, g, rows)
        starts.append((g, out is not None))
        return out

    monkeypatch.setattr(shared_fits.SharedStatistics, "_warm_start", spy)
    warm = geometry(planted, "z", cfg)
    # A group's first split starts cold, every later split from the group's fit in the split before.
    first = {}
    for g, started in starts:
        key = (g.space, g.part, g.kind)
        assert started == (key in first), g
        first.setdefault(key, g.split)
    monkeypatch.setattr(shared_fits.SharedStatistics, "_warm_start", lambda self, g, rows: None)
    cold = geometry(planted, "z", cfg)
    assert _max_difference(warm, cold) < 1e-9
    assert warm["certificate"]["products"] < cold["certificate"]["products"]


@pytest.mark.parametrize("d", [5, 64, 130, 384])
def test_the_block_moment_is_the_exact_symmetric_second_moment(d):
    g = torch.Generator().manual_seed(d)
    x = torch.randn(300, d, generator=g, dtype=torch.float64)
    m = shared_fits._moment(x)
    assert torch.equal(m, m.T)  # exactly symmetric: the lower blocks are the upper ones transposed
    torch.testing.assert_close(m, x.T @ x, rtol=1e-13, atol=1e-12)


def test_energies_of_the_moments_route_are_taken_on_held_out_groups_only(planted):
    cfg = GeometryConfig(space="channel")
    cv = change_vectors(planted, "z", cfg)
    splits = episode_splits(episode_tasks(planted.episode, planted.task), 2, 0.2, 0)
    stats = shared_fits.SharedStatistics(cv, splits, len(planted.perturbed.names), haar_subspaces(cv.dim, 2, 2, 0),
                                         [1, 2], 0, "moments")  # fmt: skip
    fit = stats.fit(shared_fits.Group("T", 0, "train"), required=True)
    with pytest.raises(ValueError, match="held-out groups only"):
        stats.energies(fit, shared_fits.Group("N", 0, "train"))
    with pytest.raises(ValueError, match="held-out groups only"):
        stats.random_energies(shared_fits.Group("N", 0, "train", 0))
    # The training sums (the total less the held-out part) equal sums over the training episodes themselves.
    for kind in (None, 0):
        rows = stats.rows(shared_fits.Group("N", 0, "train", kind))
        x = cv.nuisance[rows].to(torch.float64)
        torch.testing.assert_close(stats.sums[shared_fits.Group("N", 0, "train", kind)], x.T @ x, rtol=1e-12, atol=1e-9)
    rows = stats.rows(shared_fits.Group("T", 0, "train"))
    x = cv.temporal[rows].to(torch.float64)
    torch.testing.assert_close(stats.sums[shared_fits.Group("T", 0, "train")], x.T @ x, rtol=1e-12, atol=1e-9)


def _wide_planted(n: int = 700, d: int = 3000, k: int = 8, seed: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    basis = torch.linalg.qr(torch.randn(d, k, generator=g))[0].T
    return torch.randn(n, k, generator=g) * torch.logspace(1, 0, k) @ basis + 0.01 * torch.randn(n, d, generator=g)


def test_the_float64_refinement_certifies_with_a_float64_product_of_its_own_vectors():
    from copper_probe.metrics.subspace import _refine

    x = _wide_planted()
    x64 = x.double()
    k = 8
    apply = lambda q: x64 @ (x64.T @ q)  # noqa: E731
    apply32 = lambda q: (x @ (x.T @ q.float())).double()  # noqa: E731
    rough = top_eigenpairs(apply32, x.shape[0], k, 0, 1e-5, ritz_block=True)
    assert rough.vectors.shape[1] == k + max(8, k // 2) + 1  # the whole block, not only k
    fit = _refine(apply, apply32, rough.vectors[:, : k + 1], k, KRYLOV_TOLERANCE)
    assert fit is not None and fit.route == "krylov"
    # The certificate is what float64 products of the returned vectors give, and it meets the tolerance.
    y = fit.vectors
    theta = (y * apply(y)).sum(dim=0)
    torch.testing.assert_close(fit.residuals, (apply(y) - y * theta).norm(dim=0), rtol=1e-6, atol=1e-9)
    assert float(fit.residuals.max()) <= KRYLOV_TOLERANCE * float(fit.values[0])
    u_e, s_e = top_singular_subspace(x, k)
    torch.testing.assert_close(fit.values[:k].sqrt(), s_e, rtol=1e-10, atol=0)
    # A wrong float32 product cannot make it claim convergence: it certifies truthfully or returns None.
    bad = _refine(apply, lambda q: torch.zeros_like(q), rough.vectors[:, : k + 1], k, 1e-14, rounds=3)
    if bad is not None:
        t = (bad.vectors * apply(bad.vectors)).sum(dim=0)
        assert float((apply(bad.vectors) - bad.vectors * t).norm(dim=0).max()) <= 1e-14 * float(bad.values[0]) * 1.01
    assert _refine(apply, apply32, rough.vectors[:, : k + 1], k, KRYLOV_TOLERANCE, rounds=0) is None


def test_a_refinement_that_is_not_certified_falls_back_to_the_float64_iteration(monkeypatch):
    import copper_probe.metrics.subspace as subspace

    x = _wide_planted(seed=5)
    monkeypatch.setattr(subspace, "_refine", lambda *a, **kw: None)
    u_f, s_f, fit = fast_singular_subspace(x, 8)
    u_e, s_e = top_singular_subspace(x, 8)
    torch.testing.assert_close(s_f, s_e, rtol=1e-10, atol=0)
    assert abs(1 - float(((u_f.T @ u_e) ** 2).sum()) / 8) < 1e-10


@pytest.mark.parametrize("shape", [(700, 1500), (1500, 700)], ids=["gram", "moment"])
def test_a_slow_float32_fit_forms_its_operator_and_gives_the_exact_singular_pairs(shape, monkeypatch):
    """A flat bulk below four planted directions: the float32 iteration on the vectors does not reach 1e-5 within
    FORM_AFTER · min(n, D) products, so the operator (X Xᵀ for D > n, XᵀX otherwise) is formed in float32 and the
    fit goes on with it; the singular values and the planted subspace are the exact route's, and the certificate
    is float64 products' of the returned basis."""
    n, d = shape
    k = 8
    g = torch.Generator().manual_seed(11)
    planted = torch.linalg.qr(torch.randn(d, 4, generator=g))[0].T
    x = torch.randn(n, d, generator=g) + (torch.randn(n, 4, generator=g) * 3) @ planted
    formed = []
    real = subspace._formed32
    monkeypatch.setattr(subspace, "_formed32", lambda *a, **kw: formed.append(kw["gram"]) or real(*a, **kw))
    u, sv, fit = fast_singular_subspace(x, k)
    assert formed == [d > n]
    u_e, s_e = top_singular_subspace(x, k)
    torch.testing.assert_close(sv, s_e, rtol=1e-8, atol=0)
    assert float(((u_e[:, :4].T @ u[:, :4]) ** 2).sum()) == pytest.approx(4.0, abs=1e-12)  # the planted rank
    assert fit.route == "krylov" and float(fit.residuals.max()) <= KRYLOV_TOLERANCE * float(fit.values[0])
    x64 = x.double()
    op = (lambda q: x64 @ (x64.T @ q)) if d > n else (lambda q: x64.T @ (x64 @ q))
    y = fit.vectors
    theta = (y * op(y)).sum(dim=0)
    torch.testing.assert_close(fit.residuals, (op(y) - y * theta).norm(dim=0), rtol=1e-5, atol=1e-9)
    a = real(x, gram=d > n)  # the formed operator: exactly symmetric, float32 products of the vectors
    assert a.dtype == torch.float32 and torch.equal(a, a.T)
    torch.testing.assert_close(a.double(), x64 @ x64.T if d > n else x64.T @ x64, rtol=0, atol=1e-5 * float(a.max()))


def test_a_gapped_float32_fit_is_not_formed(monkeypatch):
    """Four planted directions and little noise: the float32 iteration converges on the vectors themselves."""
    monkeypatch.setattr(subspace, "_formed32", lambda *a, **kw: pytest.fail("formed a gapped fit's operator"))
    x = _wide_planted(seed=6)
    u, sv, fit = fast_singular_subspace(x, 8)
    torch.testing.assert_close(sv, top_singular_subspace(x, 8)[1], rtol=1e-10, atol=0)


def test_a_fit_the_refinement_cannot_certify_from_the_vectors_iteration_forms_its_operator(monkeypatch):
    """The float32 iteration on the vectors reaches 1e-5 (a gapped fit, not formed), but the refinement from there
    fails (here forced, within the few rounds it is given): the operator is formed then, the formed iteration goes
    on from those Ritz vectors, and the refinement from it gives the exact singular pairs; the float64 block Krylov
    on the vectors is not needed."""
    x = _wide_planted(seed=6)
    formed, rounds = [], []
    real_form, real_refine = subspace._formed32, subspace._refine
    monkeypatch.setattr(subspace, "_formed32", lambda *a, **kw: formed.append(kw["gram"]) or real_form(*a, **kw))

    def refine(*a, **kw):
        rounds.append(kw.get("rounds", subspace.REFINE_ROUNDS))
        return None if len(rounds) == 1 else real_refine(*a, **kw)

    monkeypatch.setattr(subspace, "_refine", refine)
    real_top = subspace.top_eigenpairs

    def top(apply, n, k, seed, tol=KRYLOV_TOLERANCE, **kw):
        assert kw.get("ritz_block"), "the float64 block Krylov on the vectors took over"
        return real_top(apply, n, k, seed, tol, **kw)

    monkeypatch.setattr(subspace, "top_eigenpairs", top)
    u, sv, fit = fast_singular_subspace(x, 8)
    assert formed == [True] and rounds == [subspace.UNFORMED_REFINE_ROUNDS, subspace.REFINE_ROUNDS]
    u_e, s_e = top_singular_subspace(x, 8)
    torch.testing.assert_close(sv, s_e, rtol=1e-10, atol=0)
    assert abs(1 - float(((u.T @ u_e) ** 2).sum()) / 8) < 1e-10
    assert float(fit.residuals.max()) <= KRYLOV_TOLERANCE * float(fit.values[0])


def _flat_spectrum(n: int = 2000, k: int = 6, seed: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """A PSD matrix whose top k + 1 eigenvalues lie in 10..9 and the rest in 8.95..0 (a small gap at k)."""
    g = torch.Generator().manual_seed(seed)
    q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
    lam = torch.cat([torch.linspace(10.0, 9.0, k + 1, dtype=torch.float64),
                     torch.linspace(8.95, 0.0, n - k - 1, dtype=torch.float64)])  # fmt: skip
    return (q * lam) @ q.T, lam


def test_a_mixed_precision_fit_reaches_the_float64_pairs_through_the_refinement(monkeypatch):
    """Float32 block Krylov, then the float64 refinement with conjugate directions: the exact eigenvalues to the
    tolerance, a certificate that float64 products of the returned vectors give, the refinement certifying it."""
    a, lam = _flat_spectrum()
    k = 6
    refined = []
    real = subspace._refine

    def spy(*args, **kw):
        refined.append(real(*args, **kw))
        return refined[-1]

    monkeypatch.setattr(subspace, "_refine", spy)
    fit = subspace.mixed_top_eigenpairs(a, k, seed=0)
    assert len(refined) == 1 and refined[0] is not None  # certified by the refinement, no float64 iteration
    assert fit.route == "krylov" and fit.products > refined[0].products
    torch.testing.assert_close(fit.values[:k], lam[:k], rtol=0, atol=1e-9)
    y = fit.vectors
    theta = (y * (a @ y)).sum(dim=0)
    torch.testing.assert_close(fit.residuals, (a @ y - y * theta).norm(dim=0), rtol=1e-6, atol=1e-12)
    assert float(fit.residuals.max()) <= KRYLOV_TOLERANCE * float(fit.values[0])
    exact = torch.linalg.eigh(a)[1][:, -k:]
    assert float(((exact.T @ y) ** 2).sum() / k) == pytest.approx(1.0, abs=1e-12)
    # Where the refinement does not certify, the float64 iteration from the float32 Ritz vectors does.
    monkeypatch.setattr(subspace, "_refine", lambda *args, **kw: None)
    other = subspace.mixed_top_eigenpairs(a, k, seed=0)
    torch.testing.assert_close(other.values[:k], lam[:k], rtol=0, atol=1e-9)
    assert float(other.residuals.max()) <= KRYLOV_TOLERANCE * float(other.values[0])
    # A matrix small against the block: its full eigendecomposition.
    assert subspace.mixed_top_eigenpairs(a[:200, :200], k, seed=0).route == "eigh"
    with pytest.raises(UserInputError, match="rank 0 is not feasible"):
        subspace.mixed_top_eigenpairs(a, 0, seed=0)


@pytest.mark.parametrize("space", ["channel", "flat"])
def test_mixed_precision_gram_fits_give_the_exact_numbers_at_every_rank_they_certify(planted, space, monkeypatch):
    """Every Gram sub-block through the float32 route: the ranks the certificate calls determined come out as the
    exact route's (to 1e-10); a rank it calls ill-determined may differ, within the tolerance's reach."""
    monkeypatch.setattr(shared_fits, "MOMENTS_MAX_BYTES", 0)
    monkeypatch.setattr(shared_fits, "GRAM_DENSE_MAX", 0)
    monkeypatch.setattr(shared_fits, "GRAM_MIXED_MIN", 0)
    calls = []
    real = shared_fits.mixed_top_eigenpairs
    monkeypatch.setattr(shared_fits, "mixed_top_eigenpairs", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    cfg = dict(rank=3, ranks=(1, 2, 3, 4), n_splits=3, space=space)
    exact = geometry(planted, "z", GeometryConfig(**cfg, solver="exact"))
    fast = geometry(planted, "z", GeometryConfig(**cfg))
    cert = fast["certificate"]
    assert calls and cert["routes"].get("krylov", 0) > 0
    for a, b in zip(exact["sweep"], fast["sweep"]):
        if a["rank"] in cert["ill_determined_ranks"]:
            assert _max_difference(a, b) < 1e-4
        else:
            assert _max_difference(a, b) < 1e-10, a["rank"]
    assert 3 not in cert["ill_determined_ranks"]
    assert _max_difference({k: v for k, v in exact.items() if k != "sweep"},
                           {k: v for k, v in fast.items() if k != "sweep"}) < 1e-10  # fmt: skip


def test_conjugate_directions_certify_a_flat_spectrum_where_the_residuals_alone_do_not():
    from copper_probe.metrics.subspace import _refine

    a, lam = _flat_spectrum()
    n, k = a.shape[0], 6
    a32 = a.float()
    rough = top_eigenpairs(lambda q: a32 @ q, n, k, 0, 1e-4, ritz_block=True, slow=True, dtype=torch.float32)
    assert rough.vectors.dtype == torch.float64  # the float32 basis comes back as a float64 start
    start = rough.vectors[:, : k + 1]
    apply, apply32 = (lambda q: a @ q), (lambda q: (a32 @ q.float()).double())
    conj = _refine(apply, apply32, start, k, KRYLOV_TOLERANCE, rounds=40, conjugate=True)
    plain = _refine(apply, apply32, start, k, KRYLOV_TOLERANCE, rounds=40, conjugate=False)
    assert conj is not None and plain is None
    torch.testing.assert_close(conj.values[:k], lam[:k], rtol=0, atol=1e-9)


def test_a_float32_krylov_basis_is_a_rough_start_only():
    a, _ = _flat_spectrum(n=400)
    with pytest.raises(ValueError, match="rough start only: pass ritz_block=True"):
        top_eigenpairs(lambda q: a.float() @ q, 400, 4, 0, dtype=torch.float32)


def test_a_float32_iteration_stops_at_its_rounding_floor():
    """Products carrying 1e-5 of relative noise cannot reach 1e-9: the iteration stops where its residual stalls,
    long before its budget, and returns the Ritz pairs reached."""
    from copper_probe.metrics.subspace import _stalled

    assert _stalled([(100, -5.0), (200, -5.01), (300, -5.0)]) and not _stalled([(100, -5.0), (200, -5.5), (300, -5.6)])
    assert not _stalled([(100, -3.0), (200, -3.0), (300, -3.0)])  # above 1e-4: not a rounding floor
    assert not _stalled([(200, -5.0)])
    # One check without gain is not a floor: a warm-started iteration's first checks may gain nothing while its
    # space grows (a 25,600 × 13,824 fit's formed phase, from the vectors' 2.6e-5, checked -4.80 and -4.78 decades,
    # then -5.16).
    assert not _stalled([(291, -4.80), (485, -4.78)]) and not _stalled([(291, -4.80), (485, -4.78), (679, -5.16)])
    a, lam = _flat_spectrum(n=1500)
    n, k = a.shape[0], 6
    a32 = a.float()
    g = torch.Generator().manual_seed(0)

    def noisy(q):
        out = a32 @ q
        return out + 1e-5 * out.norm() / out.shape[0] ** 0.5 * torch.randn(out.shape, generator=g)

    fit = top_eigenpairs(noisy, n, k, 0, 1e-9, budget=3 * n, ritz_block=True, slow=True, dtype=torch.float32)
    assert fit.products < n
    assert float(fit.residuals[:k].max()) > 1e-9 * float(fit.values[0])  # not converged, and not claimed to be
    torch.testing.assert_close(fit.values[:k], lam[:k].to(fit.values.dtype), rtol=1e-4, atol=0)


def test_the_moments_routes_memory_estimate_covers_the_sums_it_holds(planted):
    """route_for admits the moments route by ``moments_bytes``: it must count every D × D sum the route keeps."""
    cfg = GeometryConfig(rank=3, ranks=(1, 2, 3), n_splits=4, space="channel")
    cv = change_vectors(planted, "z", cfg)
    splits = episode_splits(episode_tasks(planted.episode, planted.task), 4, cfg.test_fraction, seed=0)
    kinds = len(planted.perturbed.names)
    randoms = haar_subspaces(cv.dim, 3, 2, seed=0)
    stats = shared_fits.SharedStatistics(cv, splits, kinds, randoms, [1, 2, 3], 0, "moments")
    held = len(stats.sums) + len(stats.unit_sums)
    assert held * 8 * cv.dim**2 <= shared_fits.moments_bytes(cv.dim, len(splits), kinds)
    assert shared_fits.moments_bytes(1536, 5, 5) < shared_fits.MOMENTS_MAX_BYTES  # 4x the paper's token width
    assert shared_fits.route_for(1536, 1_152_000, 230_400, 5, 5, 64) == "moments"
    assert shared_fits.route_for(13_824, 8_000, 1_600, 5, 5, 64) == "gram"


@pytest.mark.parametrize("space", ["channel", "flat"])
@pytest.mark.parametrize("unit", [False, True])
def test_change_vectors_formed_on_demand_are_the_differences_of_their_ends(planted, space, unit):
    cfg = GeometryConfig(space=space, unit=unit)
    cv = change_vectors(planted, "z", cfg)
    z, p = planted.reps["z"], planted.perturbed
    nxt = {}  # the next recorded frame of each row of its episode
    for ep in planted.episode.unique():
        rows = (planted.episode == ep).nonzero()[:, 0]
        rows = rows[torch.argsort(planted.frame[rows])]
        nxt.update(zip(rows[:-1].tolist(), rows[1:].tolist()))
    base = [r for r in torch.unique(p.row).tolist() if r in nxt]

    def vec(x):  # [n, K, d] -> the space's vectors [n·T, D], normalised with --unit
        v = x if space == "channel" else x.reshape(x.shape[0], 1, -1)
        if unit:
            v = v / v.norm(dim=-1, keepdim=True)
        return v.reshape(-1, v.shape[-1])

    d_t = vec(z[[nxt[r] for r in base]]) - vec(z[base])
    d_n = vec(p.reps["z"]) - vec(z[p.row])
    assert (cv.n_temporal, cv.n_nuisance) == (d_t.shape[0], d_n.shape[0])
    torch.testing.assert_close(cv.temporal, d_t, rtol=0, atol=1e-14)
    torch.testing.assert_close(cv.nuisance, d_n, rtol=0, atol=1e-14)
    # Rows formed on demand, by indices, a mask or a slice, with or without a workspace, are the same numbers.
    work = shared_fits.Workspace(64, cv.dim, cv.clean.dtype)
    idx = torch.randperm(cv.n_nuisance, generator=torch.Generator().manual_seed(1))[:50]
    mask = torch.zeros(cv.n_nuisance, dtype=torch.bool)
    mask[idx] = True
    assert torch.equal(cv.nuisance_rows(idx), cv.nuisance[idx])
    assert torch.equal(cv.nuisance_rows(idx, out=work), cv.nuisance[idx])
    assert torch.equal(cv.nuisance_rows(mask), cv.nuisance[mask])
    assert torch.equal(cv.nuisance_rows(mask, out=work), cv.nuisance[mask])
    assert torch.equal(cv.nuisance_rows(slice(7, 40), out=work), cv.nuisance[7:40])
    t_idx = idx[idx < cv.n_temporal]
    assert torch.equal(cv.temporal_rows(t_idx, out=work), cv.temporal[t_idx])
    assert torch.equal(cv.temporal_rows(slice(3, 30)), cv.temporal[3:30])


@pytest.mark.parametrize("frozen", [False, True], ids=["planted", "no temporal change"])
def test_the_gram_route_takes_the_nuisance_coordinates_on_every_temporal_basis_in_its_pass(planted, frozen):
    """No δ_N–δ_T inner products: each split's U_T is fitted from the δ_T Gram before the δ_N pass and the δ_N's
    coordinates on it are taken there; they equal the δ_N times U_T formed explicitly (U = Xᵀ V Σ⁻¹), also where
    the δ_T are all zero and U_T is the exact route's completed basis."""
    table = planted
    if frozen:  # every clean state the same: all δ_T zero, the δ_N unchanged in kind
        z = planted.reps["z"]
        table = validate_table(dataclasses.replace(planted, reps={"z": torch.zeros_like(z) + z[0]}))
    cv = change_vectors(table, "z", GeometryConfig(space="flat"))
    splits = episode_splits(episode_tasks(table.episode, table.task), 2, 0.2, 0)
    stats = shared_fits.SharedStatistics(cv, splits, len(table.perturbed.names), haar_subspaces(cv.dim, 3, 2, 0),
                                         [1, 3], 0, "gram")  # fmt: skip
    assert not hasattr(stats, "g_nt") and stats.g_nn.shape[0] == cv.n_nuisance
    assert [f.group.space for f in stats.fits[:2]] == ["T", "T"]  # fitted in the pass, before any δ_N fit
    x_n = cv.nuisance.to(torch.float64)
    for s in splits:
        f = stats.fit(shared_fits.Group("T", s.index, "train"), required=True)
        assert f is stats.fits[s.index] and f.p_col == 3 * s.index  # the pass's fit, not a second one
        u = f.u if f.u is not None else cv.temporal.to(torch.float64)[f.rows].T @ f.coef
        assert float((u.T @ u - torch.eye(3, dtype=torch.float64)).abs().max()) < 1e-10
        rows = stats.rows(shared_fits.Group("N", s.index, "test"))
        torch.testing.assert_close(stats.project("N", rows, f), x_n[rows] @ u, rtol=0, atol=1e-10)
    assert (stats.fits[0].u is not None) == frozen  # all-zero δ_T: the explicit, completed basis
    n_fit = stats.fit(shared_fits.Group("N", 0, "train"))
    if n_fit.u is None:
        with pytest.raises(ValueError, match="cannot be projected through the Gram onto a δ_N fit"):
            stats.project("T", stats.rows(shared_fits.Group("T", 0, "train")), n_fit)


def test_the_moments_route_never_stacks_the_change_vectors(planted):
    cv = change_vectors(planted, "z", GeometryConfig(space="channel"))
    splits = episode_splits(episode_tasks(planted.episode, planted.task), 2, 0.2, 0)
    stats = shared_fits.SharedStatistics(cv, splits, len(planted.perturbed.names), haar_subspaces(cv.dim, 2, 2, 0),
                                         [1, 2], 0, "moments")  # fmt: skip
    stats.fit(shared_fits.Group("T", 0, "train"), required=True)
    assert "nuisance" not in vars(cv) and "temporal" not in vars(cv)  # the cached stacks were never formed
    assert cv.clean.data_ptr() == planted.reps["z"].data_ptr()  # and the table's vectors are read in place


def test_the_workspace_forms_differences_and_squared_norms_exactly():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(40, 6, generator=g), torch.randn(30, 6, generator=g)
    ia, ib = torch.randint(0, 40, (20,), generator=g), torch.randint(0, 30, (20,), generator=g)
    work = shared_fits.Workspace(20, 6, torch.float32)
    d = work.difference(a, ia, b, ib)
    assert torch.equal(d, a[ia] - b[ib]) and d.data_ptr() == work.ends.data_ptr()
    assert torch.equal(work.squared_norms(d), (d.to(torch.float64) ** 2).sum(dim=1))
    with pytest.raises(ValueError, match="21 rows do not fit a workspace of 20"):
        work.difference(a, torch.zeros(21, dtype=torch.int64), b, torch.zeros(21, dtype=torch.int64))
