import math

import numpy as np
import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.metrics.subspace import (
    energy_sweep,
    haar_subspaces,
    overlap_sweep,
    project_out,
    top_singular_subspace,
)


def _projector(u: torch.Tensor) -> torch.Tensor:
    return u @ u.T


@pytest.mark.parametrize("n,d", [(200, 12), (9, 40)])  # covariance path and Gram (dual) path
def test_top_subspace_matches_numpy_thin_svd(n, d):
    g = torch.Generator().manual_seed(0)
    scales = torch.linspace(3, 0.1, d)
    x = torch.randn(n, d, generator=g, dtype=torch.float64) * scales
    k = 5
    u, s = top_singular_subspace(x.float(), k)
    _, s_np, vt = np.linalg.svd(x.float().numpy().astype(np.float64), full_matrices=False)
    ref = torch.from_numpy(vt[:k].T.copy())
    assert torch.allclose(u.T @ u, torch.eye(k, dtype=torch.float64), atol=1e-10)
    diff = (_projector(u) - _projector(ref)).abs().max().item()
    print("max projector difference vs numpy SVD:", diff)
    assert diff < 1e-6
    assert torch.allclose(s, torch.from_numpy(s_np[:k].copy()), rtol=1e-6)


def test_rank_deficient_gram_path_completes_orthonormally():
    x = torch.zeros(4, 30, dtype=torch.float64)
    x[0, 0] = x[1, 1] = 1.0  # rank 2
    u, s = top_singular_subspace(x, 3)
    assert torch.allclose(u.T @ u, torch.eye(3, dtype=torch.float64), atol=1e-10)
    assert s[2] == 0
    assert torch.allclose(_projector(u[:, :2]), torch.diag(torch.tensor([1.0, 1.0] + [0.0] * 28, dtype=torch.float64)), atol=1e-10)


def test_infeasible_rank():
    with pytest.raises(UserInputError, match="rank 6 is not feasible for 5 change vectors"):
        top_singular_subspace(torch.randn(5, 10), 6)


@pytest.mark.parametrize("theta", [0.0, 0.3, 1.0, math.pi / 2])
def test_overlap_of_subspaces_at_known_principal_angles(theta):
    d, k = 10, 3
    u_t = torch.eye(d, dtype=torch.float64)[:, :k]
    u_n = torch.zeros(d, k, dtype=torch.float64)
    for i in range(k):
        u_n[i, i], u_n[k + i, i] = math.cos(theta), math.sin(theta)
    ov = overlap_sweep(u_n, u_t, [1, 2, 3])
    for r in (1, 2, 3):
        assert ov[r] == pytest.approx(math.cos(theta) ** 2, abs=1e-12)
    assert overlap_sweep(u_t, u_t, [3])[3] == pytest.approx(1.0)


def test_energy_of_vectors_with_known_projections():
    d = 6
    u = torch.eye(d, dtype=torch.float64)[:, :2]
    delta = torch.tensor([[3.0, 0, 4, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 2, 0, 0]])
    mean, pooled, skipped = energy_sweep(delta, u, [1, 2])
    assert skipped == 1
    assert mean[1] == pytest.approx((9 / 25 + 0 + 0) / 3)
    assert mean[2] == pytest.approx((9 / 25 + 1 + 0) / 3)
    assert pooled[2] == pytest.approx((9 + 1) / (25 + 1 + 4))
    assert energy_sweep(torch.zeros(3, d), u, [1]) == ({1: 0.0}, {1: 0.0}, 3)


def test_haar_baseline_expectation_is_k_over_d():
    d, k, draws = 20, 4, 2000
    frames = haar_subspaces(d, k, draws, seed=1)
    assert torch.allclose(frames[0].T @ frames[0], torch.eye(k, dtype=torch.float64), atol=1e-12)
    u_t = torch.eye(d, dtype=torch.float64)[:, :k]
    ov = torch.tensor([overlap_sweep(f, u_t, [k])[k] for f in frames])
    # E = k/D; the sd of one draw is below 0.15 here, so the mean of 2000 is within 0.01.
    assert ov.mean().item() == pytest.approx(k / d, abs=0.01)
    assert torch.equal(haar_subspaces(d, k, 3, seed=1), frames[:3])
    with pytest.raises(UserInputError, match="random baseline rank 21 must lie in 1..20"):
        haar_subspaces(d, 21, 1, seed=0)


def test_project_out_removes_the_subspace():
    g = torch.Generator().manual_seed(0)
    u, _ = torch.linalg.qr(torch.randn(8, 2, generator=g, dtype=torch.float64))
    mean = torch.randn(8, generator=g, dtype=torch.float64)
    z = torch.randn(5, 3, 8, generator=g, dtype=torch.float64)
    out = project_out(z, mean, u)
    assert torch.allclose((out - mean) @ u, torch.zeros(5, 3, 2, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(project_out(out, mean, u), out, atol=1e-12)  # idempotent
    with pytest.raises(UserInputError, match="surgery bases do not fit z of width 8"):
        project_out(z, mean[:4], u)
