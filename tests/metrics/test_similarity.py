"""Linear CKA (plain, debiased) and Procrustes distance: closed forms, streaming, frame matching."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.io.table import RepresentationTable, validate_table
from copper_probe.metrics.similarity import (
    METRICS,
    SimilarityAccumulator,
    SimilarityConfig,
    choose_route,
    debiased_linear_cka,
    linear_cka,
    match_frames,
    procrustes_distance,
    similarity,
    table_similarity,
    unbiased_hsic,
)


def _gauss(n: int, d: int, seed: int, mean: float = 0.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g, dtype=torch.float64) + mean


def _orthogonal(d: int, seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(_gauss(d, d, seed))
    return q * torch.sign(torch.diagonal(r))  # Haar-distributed, includes reflections


def _one_shot(x: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    return {"cka": linear_cka(x, y), "cka_debiased": debiased_linear_cka(x, y), "procrustes": procrustes_distance(x, y)}


def _related(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Y a noisy linear map of X, both far from the origin (the shifts must absorb the means)."""
    x = 2.0 * _gauss(60, 9, seed, mean=50.0)
    y = (x - 50.0) @ _gauss(9, 6, seed + 1) + 0.5 * _gauss(60, 6, seed + 2) - 20.0
    return x, y


# ---- closed forms ---------------------------------------------------------------------
def test_rotated_reflected_shifted_copy_has_cka_one_and_procrustes_zero():
    x = _gauss(80, 12, 0, mean=3.0)
    y = x @ _orthogonal(12, 1) + 7.0
    for got in (_one_shot(x, y), similarity(x, y, SimilarityConfig(chunk_rows=13))):
        assert got["cka"] == pytest.approx(1.0, abs=1e-12)
        assert got["cka_debiased"] == pytest.approx(1.0, abs=1e-12)
        assert got["procrustes"] == pytest.approx(0.0, abs=1e-10)


def test_scaled_copy_has_cka_one_and_a_different_representation_does_not():
    x = _gauss(50, 6, 2)
    y = 3.7 * x
    got = similarity(x, y)
    assert got["cka"] == pytest.approx(1.0, abs=1e-12)
    assert got["cka_debiased"] == pytest.approx(1.0, abs=1e-12)
    assert got["procrustes"] == pytest.approx(0.0, abs=1e-10)
    # A non-orthogonal linear map keeps neither: the test above is not trivially 1.
    other = similarity(x, x @ torch.diag(torch.tensor([1.0, 1, 1, 1, 4, 9], dtype=torch.float64)))
    assert other["cka"] < 0.9 and other["procrustes"] > 0.05


def test_plain_cka_and_procrustes_on_a_hand_computed_example():
    # X_c = ±0.5 entries with X_cᵀX_c = I_2; y_c = (0, 1, -1, 0): X_cᵀy_c = (-1, 0), ||y_c||² = 2.
    # CKA = 1 / (||I_2||_F · 2) = 1 / (2√2).
    x = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    y = torch.tensor([[1.0], [2.0], [0.0], [1.0]], dtype=torch.float64)
    assert linear_cka(x, y) == pytest.approx(1.0 / (2.0 * math.sqrt(2.0)), abs=1e-15)
    assert similarity(x, y, SimilarityConfig(chunk_rows=1))["cka"] == pytest.approx(1.0 / (2.0 * math.sqrt(2.0)), abs=1e-14)
    # ||X̂ᵀŷ||_* = ||(-1, 0)|| / (||X_c||_F ||y_c||) = 1 / (√2 · √2) = 1/2, so d = 2 - 2/2 = 1.
    assert procrustes_distance(x, y) == pytest.approx(1.0, abs=1e-15)
    # One-dimensional: CKA is the squared Pearson correlation, Procrustes 2 - 2|r|.
    a = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)[:, None]
    b = torch.tensor([1.0, 3.0, 2.0, 5.0], dtype=torch.float64)[:, None]
    # a_c = (-1.5, -.5, .5, 1.5), b_c = (-1.75, .25, -.75, 2.25): a_c·b_c = 5.5, |a_c|² = 5, |b_c|² = 8.75.
    assert linear_cka(a, b) == pytest.approx(5.5**2 / (5.0 * 8.75), abs=1e-15)
    assert procrustes_distance(a, b) == pytest.approx(2.0 - 2.0 * 5.5 / math.sqrt(5.0 * 8.75), abs=1e-15)


def test_unbiased_hsic_equals_the_u_statistic_by_brute_force():
    # Song et al. (2012): HSIC_u is the U-statistic of h = k_ij l_ij + k_ij l_qr - 2 k_ij l_iq
    # over ordered 4-tuples of distinct indices.
    x, y = _gauss(7, 3, 5), _gauss(7, 2, 6)
    y = y + x[:, :2]
    k, l = x @ x.T, y @ y.T  # noqa: E741
    total, count = 0.0, 0
    for i, j, q, r in itertools.permutations(range(7), 4):
        total += float(k[i, j] * l[i, j] + k[i, j] * l[q, r] - 2.0 * k[i, j] * l[i, q])
        count += 1
    assert unbiased_hsic(k, l) == pytest.approx(total / count, rel=1e-12)
    kk = sum(float(k[i, j] * k[i, j] + k[i, j] * k[q, r] - 2 * k[i, j] * k[i, q])
             for i, j, q, r in itertools.permutations(range(7), 4)) / count  # fmt: skip
    ll = sum(float(l[i, j] * l[i, j] + l[i, j] * l[q, r] - 2 * l[i, j] * l[i, q])
             for i, j, q, r in itertools.permutations(range(7), 4)) / count  # fmt: skip
    expected = (total / count) / math.sqrt(kk * ll)
    assert debiased_linear_cka(x, y) == pytest.approx(expected, rel=1e-11)
    assert similarity(x, y, SimilarityConfig(chunk_rows=2))["cka_debiased"] == pytest.approx(expected, rel=1e-11)


def test_independent_noise_debiased_cka_near_zero_while_plain_cka_is_biased():
    # For independent isotropic Gaussians X [n, p], Y [n, p]: HSIC_u(K, L) has mean 0 and
    # sd ≈ √2 tr(Σ²) / n, so debiased CKA has sd ≈ √2 / n (0.0035 here); |.| < 8/n is
    # 5.7 sd. Plain CKA ≈ E||X_cᵀY_c||² / E||X_cᵀX_c||_F = p / (n + p) (Wishart moments).
    n, p = 400, 100
    for seed in (0, 1):
        got = similarity(_gauss(n, p, 10 + seed), _gauss(n, p, 20 + seed))
        assert abs(got["cka_debiased"]) < 8.0 / n
        assert got["cka"] == pytest.approx(p / (n + p), abs=0.015)


# ---- streaming equals one shot --------------------------------------------------------
@pytest.mark.parametrize("chunk", [1, 4, 7, 59, 60, 1000])
def test_streaming_equals_one_shot_for_every_chunk_size(chunk):
    x, y = _related()
    ref = _one_shot(x, y)
    got = similarity(x, y, SimilarityConfig(route="features", chunk_rows=chunk))
    for m in METRICS:
        assert got[m] == pytest.approx(ref[m], abs=1e-10), m
    acc = SimilarityAccumulator(9, 6)
    for start in range(0, 60, chunk):
        acc.update(x[start : start + chunk], y[start : start + chunk])
    direct = acc.result()
    for m in METRICS:
        assert direct[m] == pytest.approx(ref[m], abs=1e-10), m


@pytest.mark.parametrize("chunk", [3, 50, 400])
def test_gram_route_equals_feature_route_when_d_exceeds_n(chunk):
    # Ranks 10 and 6 < n - 1 = 39: the kernels have 29 and 33 zero eigenvalues, which the
    # Gram route must drop (their rounding noise would add √noise to the nuclear norm), and
    # a mean of 100 that it must centre away before the kernel is formed.
    x = _gauss(40, 10, 3) @ _gauss(10, 300, 4) + 100.0
    y = (x - 100.0)[:, :200] @ _gauss(200, 6, 5) @ _gauss(6, 250, 6) + _gauss(40, 6, 7) @ _gauss(6, 250, 8) - 100.0
    assert choose_route(40, 300, 250) == "gram"
    ref = _one_shot(x, y)
    gram = similarity(x, y, SimilarityConfig(route="gram", chunk_rows=chunk))
    feats = similarity(x, y, SimilarityConfig(route="features", chunk_rows=chunk))
    assert gram["route"] == "gram" and feats["route"] == "features"
    for m in METRICS:
        # Kept noise directions would move Procrustes by about 1e-10; the route is exact to ~1e-15.
        assert gram[m] == pytest.approx(ref[m], abs=1e-12), m
        assert feats[m] == pytest.approx(ref[m], abs=1e-10), m


def test_row_maps_pair_rows_and_permutation_baseline_is_seeded():
    x = _gauss(64, 5, 7)
    y = x @ _orthogonal(5, 8)
    order = torch.randperm(64, generator=torch.Generator().manual_seed(1))
    # y stored in another row order; the row maps pair them back up.
    got = similarity(x, y[order], SimilarityConfig(permutations=5, seed=3), torch.arange(64), torch.argsort(order))
    assert got["cka"] == pytest.approx(1.0, abs=1e-12) and got["procrustes"] == pytest.approx(0.0, abs=1e-10)
    base = got["baseline"]
    assert base["seed"] == 3 and base["cka_debiased"]["n"] == 5
    assert abs(base["cka_debiased"]["mean"]) < 0.1 and base["procrustes"]["mean"] > 0.5
    again = similarity(x, y[order], SimilarityConfig(permutations=5, seed=3), torch.arange(64), torch.argsort(order))
    assert again["baseline"] == base
    other = similarity(x, y[order], SimilarityConfig(permutations=5, seed=4), torch.arange(64), torch.argsort(order))
    assert other["baseline"] != base


# ---- tables ------------------------------------------------------------------------------
def _table(z: torch.Tensor, episode: list[int], frame: list[int], path: str, datasets=None) -> RepresentationTable:
    source = {"path": path}
    if datasets is not None:
        source["provenance"] = {"dataset": [{"path": f"/data/{d}", "info_sha256": d} for d in datasets]}
    return validate_table(RepresentationTable(reps={"z": z}, episode=torch.tensor(episode), frame=torch.tensor(frame),
                                              source=source))  # fmt: skip


def test_tables_match_frames_by_key_in_any_row_order_and_dataset_order():
    z = _gauss(12, 2 * 3, 9).reshape(12, 2, 3).float()
    ep = [0] * 6 + [1_000_000 + 4] * 6  # dataset 0 episode 0, dataset 1 episode 4
    fr = list(range(6)) * 2
    a = _table(z, ep, fr, "A", datasets=["sha_one", "sha_two"])
    # b lists its datasets the other way round and its rows reversed.
    ep_b = [(1 - e // 1_000_000) * 1_000_000 + e % 1_000_000 for e in ep][::-1]
    b = _table(z.flip(0) * 2.0, ep_b, fr[::-1], "B", datasets=["sha_two", "sha_one"])
    rows_a, rows_b = match_frames(a, b)
    assert torch.equal(b.reps["z"][rows_b], 2.0 * a.reps["z"][rows_a])
    res = table_similarity(a, b, "z", SimilarityConfig(chunk_rows=5))
    assert res["cka"] == pytest.approx(1.0, abs=1e-6) and res["frames"] == 12 and res["dims"] == [6, 6]
    chan = table_similarity(a, b, "z", SimilarityConfig(space="channel"))
    assert chan["samples"] == 24 and chan["tokens"] == 2 and chan["dims"] == [3, 3]
    assert chan["cka"] == pytest.approx(1.0, abs=1e-6)


def test_tables_of_different_frames_are_refused_with_what_differs():
    z = _gauss(8, 4, 11).float()
    a = _table(z, [0] * 8, list(range(8)), "A.npz")
    b = _table(z[:7], [0] * 7, list(range(7)), "B.npz")
    with pytest.raises(UserInputError, match=r"^A.npz and B.npz hold different frames: 1 of the 8 frames of A.npz "
                                             r"are not in B.npz \(first: dataset 0 episode 0 frame 7\); similarity"):
        table_similarity(a, b)
    c = _table(z, [0] * 8, [0, 1, 2, 3, 4, 5, 6, 9], "C.npz")
    with pytest.raises(UserInputError, match=r"1 of the 8 frames of C.npz are not in A.npz \(first: dataset 0 "
                                             r"episode 0 frame 9\)"):
        table_similarity(a, c)
    d = _table(z, [0] * 8, list(range(8)), "D", datasets=["sha_one"])
    e = _table(z, [0] * 8, list(range(8)), "E", datasets=["sha_other"])
    with pytest.raises(UserInputError, match=r"they come from different datasets \(D: sha_one; E: sha_other\)"):
        table_similarity(d, e)
    t3 = _table(z.reshape(8, 2, 2), [0] * 8, list(range(8)), "T")
    with pytest.raises(UserInputError, match=r"'z' has 2 tokens per frame in T and 1 in A.npz; .*use --space flat"):
        table_similarity(t3, a, "z", SimilarityConfig(space="channel"))
    with pytest.raises(UserInputError, match=r"representation 'v' is not in A.npz \(it holds: z\)"):
        table_similarity(a, a, "v")


# ---- bad input ------------------------------------------------------------------------------
def test_bad_input_is_one_clear_error():
    x = _gauss(10, 3, 0)
    with pytest.raises(UserInputError, match=r"X has 10 rows and Y 9; similarity compares the same frames"):
        linear_cka(x, x[:9])
    with pytest.raises(UserInputError, match=r"X pairs 10 rows and Y 9"):
        similarity(x, x[:9])
    with pytest.raises(UserInputError, match=r"at least 4 frames .* got 3"):
        similarity(x[:3], x[:3])
    with pytest.raises(UserInputError, match=r"at least 4 frames .* got 3"):
        debiased_linear_cka(x[:3], x[:3])
    with pytest.raises(UserInputError, match=r"X must be \[n, D\] \(one row per frame\), got shape \[10\]"):
        procrustes_distance(x[:, 0], x)
    with pytest.raises(UserInputError, match=r"Y has NaN or inf values"):
        linear_cka(x, torch.full_like(x, float("nan")))
    constant = torch.full((10, 3), 0.1, dtype=torch.float64)
    for route in ("features", "gram"):
        with pytest.raises(UserInputError, match=r"^Y is the same vector in all 10 frames: CKA and Procrustes"):
            similarity(x, constant, SimilarityConfig(route=route))
    with pytest.raises(UserInputError, match=r"^X is the same vector in all 10 frames"):
        linear_cka(constant, x)
    with pytest.raises(UserInputError, match=r"rows of Y must be an int64 \[n\] index"):
        similarity(x, x, rows_y=torch.arange(10).int())
    with pytest.raises(UserInputError, match=r"SimilarityConfig.space: expected one of flat, channel, got 'tokens'"):
        SimilarityConfig(space="tokens")
    with pytest.raises(UserInputError, match=r"SimilarityConfig.route: expected one of auto, features, gram, got 'svd'"):
        SimilarityConfig(route="svd")
    with pytest.raises(UserInputError, match=r"SimilarityConfig.chunk_rows: expected an integer >= 1, got 0"):
        SimilarityConfig(chunk_rows=0)
    with pytest.raises(UserInputError, match=r"SimilarityConfig.permutations: expected an integer >= 0, got -1"):
        SimilarityConfig(permutations=-1)
    with pytest.raises(UserInputError, match=r"SimilarityConfig.device: expected a torch device: cpu, cuda or cuda:N, got 'gpu0'"):
        SimilarityConfig(device="gpu0")
    acc = SimilarityAccumulator(3, 3)
    with pytest.raises(UserInputError, match=r"a chunk must be x \[c, 3\] and y \[c, 3\] with the same c, "
                                             r"got \[10, 3\] and \[9, 3\]"):
        acc.update(x, x[:9])
    acc.update(x[:3], x[:3])
    with pytest.raises(UserInputError, match=r"at least 4 frames .* got 3"):
        acc.result()
