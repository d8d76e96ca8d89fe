import math

import numpy as np
import pytest
import torch
from tablemakers import angle_table

from copper_probe.errors import UserInputError
from copper_probe.io.table import RepresentationTable
from copper_probe.metrics.geometry import (
    GeometryConfig,
    change_vectors,
    geometry,
    surgery_bases,
)
from copper_probe.metrics.subspace import project_out


@pytest.mark.parametrize("theta", [0.0, 0.4, 1.1, math.pi / 2])
def test_channel_space_overlap_and_energy_equal_cos_squared(theta):
    t = angle_table(theta, k=3)
    r = geometry(t, "z", GeometryConfig(rank=3, ranks=(1, 2, 3), n_splits=3))
    c2 = math.cos(theta) ** 2
    for key in ("overlap", "energy", "overlap_heldout", "energy_pooled"):
        assert r[key]["mean"] == pytest.approx(c2, abs=1e-8), key
        assert r[key]["n"] == 3
    for name in ("p0", "p1"):
        assert r["per_perturbation"][name]["overlap"]["mean"] == pytest.approx(c2, abs=1e-8)
        assert r["per_perturbation"][name]["energy"]["mean"] == pytest.approx(c2, abs=1e-8)
    assert r["dim"] == 12 and r["random_expectation"] == pytest.approx(3 / 12)
    assert r["random_overlap"]["n"] == 16 * 3
    assert r["sweep"][-1]["rank"] == 3


def test_flat_space_uses_one_vector_per_state():
    theta = 0.7
    t = angle_table(theta, k=2, tokens=3)
    r = geometry(t, "z", GeometryConfig(rank=6, ranks=(6,), space="flat", n_splits=2))
    assert r["dim"] == 3 * 12
    assert r["overlap"]["mean"] == pytest.approx(math.cos(theta) ** 2, abs=1e-8)
    cv = change_vectors(t, "z", GeometryConfig(space="flat"))
    assert cv.nuisance.shape[1] == 36 and cv.nuisance.shape[0] == t.perturbed.count


def test_random_baseline_approaches_k_over_d():
    t = angle_table(0.5, k=3, dim=24, episodes=12)
    r = geometry(t, "z", GeometryConfig(rank=3, ranks=(3,), n_splits=2, random_draws=64))
    assert r["random_overlap"]["mean"] == pytest.approx(3 / 24, abs=0.03)
    assert r["random_energy"]["mean"] == pytest.approx(3 / 24, abs=0.03)


def test_matches_a_numpy_svd_restatement_on_noisy_data():
    g = torch.Generator().manual_seed(5)
    t = angle_table(0.6, k=3)
    noisy_z = t.reps["z"] + 0.1 * torch.randn(t.reps["z"].shape, generator=g, dtype=torch.float64)
    noisy_p = t.perturbed.reps["z"] + 0.1 * torch.randn(t.perturbed.reps["z"].shape, generator=g, dtype=torch.float64)
    t2 = RepresentationTable(reps={"z": noisy_z}, episode=t.episode, frame=t.frame,
                             perturbed=type(t.perturbed)(reps={"z": noisy_p}, row=t.perturbed.row, kind=t.perturbed.kind, names=t.perturbed.names))
    cfg = GeometryConfig(rank=4, ranks=(4,), n_splits=2)
    r = geometry(t2, "z", cfg)
    cv = change_vectors(t2, "z", cfg)
    from copper_probe.metrics.splits import episode_splits, episode_tasks
    ov, en = [], []
    for s in episode_splits(episode_tasks(t2.episode, None), 2, 0.2, 0):
        tr_t = np.isin(cv.temporal_episode.numpy(), s.train)
        tr_n = np.isin(cv.nuisance_episode.numpy(), s.train)
        te_n = np.isin(cv.nuisance_episode.numpy(), s.test)
        ut = np.linalg.svd(cv.temporal.numpy()[tr_t].T, full_matrices=False)[0][:, :4]
        un = np.linalg.svd(cv.nuisance.numpy()[tr_n].T, full_matrices=False)[0][:, :4]
        ov.append(np.sum((un.T @ ut) ** 2) / 4)
        dn = cv.nuisance.numpy()[te_n]
        en.append(np.mean(np.sum((dn @ ut) ** 2, axis=1) / np.sum(dn**2, axis=1)))
    print("overlap torch vs numpy:", r["overlap"]["mean"], np.mean(ov))
    assert r["overlap"]["mean"] == pytest.approx(np.mean(ov), abs=1e-8)
    assert r["energy"]["mean"] == pytest.approx(np.mean(en), abs=1e-8)


def test_default_sweep_drops_infeasible_ranks_and_explicit_ones_error():
    t = angle_table(0.3, k=3, dim=12)
    r = geometry(t, "z", GeometryConfig(rank=4, n_splits=2))
    assert r["dropped_ranks"] == [16, 32, 64]
    assert [s["rank"] for s in r["sweep"]] == [1, 2, 4, 8]
    with pytest.raises(UserInputError, match=r"--ranks 16 larger than the data allows \(12, limited by dimension D = 12\)"):
        geometry(t, "z", GeometryConfig(rank=4, ranks=(4, 16), n_splits=2))
    with pytest.raises(UserInputError, match="--rank 13 is larger than the data allows"):
        geometry(t, "z", GeometryConfig(rank=13, n_splits=2))


def test_unit_normalisation_and_zero_vectors():
    t = angle_table(0.3, k=3)
    r = geometry(t, "z", GeometryConfig(rank=2, ranks=(2,), unit=True, n_splits=2))
    assert r["unit"] is True and 0 <= r["overlap"]["mean"] <= 1
    z = t.reps["z"].clone()
    z[4, 1] = 0
    bad = RepresentationTable(reps={"z": z}, episode=t.episode, frame=t.frame, perturbed=t.perturbed)
    with pytest.raises(UserInputError, match="--unit: episode 0 frame 4 has a zero 'z' vector"):
        geometry(bad, "z", GeometryConfig(rank=2, ranks=(2,), unit=True, temporal_pairs="all", n_splits=2))


def test_temporal_pairs_all_uses_every_adjacent_pair():
    t = angle_table(0.3, k=3, tokens=2, episodes=10, frames=12)
    sampled = change_vectors(t, "z", GeometryConfig())
    every = change_vectors(t, "z", GeometryConfig(temporal_pairs="all"))
    assert sampled.temporal.shape[0] == 10 * 4 * 2  # sampled frames 0,3,6,9 × tokens
    assert every.temporal.shape[0] == 10 * 11 * 2
    assert every.temporal_spacing == {"min": 1, "max": 1, "median": 1}


def test_zero_perturbation_changes_are_skipped_and_counted():
    t = angle_table(0.3, k=3)
    p = t.perturbed.reps["z"].clone()
    clean_rows = t.perturbed.row
    p[t.perturbed.kind == 1] = t.reps["z"][clean_rows[t.perturbed.kind == 1]]  # kind 1 changes nothing
    t2 = RepresentationTable(reps=t.reps, episode=t.episode, frame=t.frame,
                             perturbed=type(t.perturbed)(reps={"z": p}, row=clean_rows, kind=t.perturbed.kind, names=t.perturbed.names))
    r = geometry(t2, "z", GeometryConfig(rank=2, ranks=(2,), n_splits=1))
    held_out = r["splits"][0]["test_episodes"]
    n_zero = int(((t.perturbed.kind == 1) & torch.isin(t.episode[clean_rows], torch.tensor(held_out))).sum()) * 2  # 2 tokens
    assert r["energy_skipped"] == n_zero
    kind1 = r["per_perturbation"]["p1"]
    assert kind1["energy"]["mean"] == 0.0  # no perturbation energy at all
    assert kind1["overlap"] == {"mean": None, "sd": None, "n": 0}  # U_N undefined


def test_config_validation():
    with pytest.raises(UserInputError, match="GeometryConfig.rank: expected an integer >= 1, got 0"):
        GeometryConfig(rank=0)
    with pytest.raises(UserInputError, match="GeometryConfig.space: expected one of channel, flat"):
        GeometryConfig(space="tokens")
    with pytest.raises(UserInputError, match="GeometryConfig.temporal_pairs: expected one of sampled, all"):
        GeometryConfig(temporal_pairs="some")


def test_surgery_bases_remove_the_nuisance():
    theta = 0.9
    t = angle_table(theta, k=3)
    bases = surgery_bases(t, "z", GeometryConfig(rank=3, ranks=(3,)))
    assert set(bases) == {"mean", "nuisance_basis", "temporal_basis", "random_basis"}
    for k in ("nuisance_basis", "temporal_basis", "random_basis"):
        u = bases[k].double()
        assert u.shape == (12, 3)
        assert torch.allclose(u.T @ u, torch.eye(3, dtype=torch.float64), atol=1e-5)
    z_c = project_out(t.reps["z"][t.perturbed.row], bases["mean"].double(), bases["nuisance_basis"].double())
    z_p = project_out(t.perturbed.reps["z"], bases["mean"].double(), bases["nuisance_basis"].double())
    assert (z_p - z_c).abs().max().item() < 1e-5  # every perturbation change lay in the nuisance subspace
    with pytest.raises(UserInputError, match="channel space only"):
        surgery_bases(t, "z", GeometryConfig(space="flat"))
