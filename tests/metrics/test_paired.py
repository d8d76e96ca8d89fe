import math

import pytest
import torch

from copper_probe.errors import UserInputError
from copper_probe.io.table import PerturbedViews, RepresentationTable, validate_table
from copper_probe.metrics.paired import pair_distances, paired


def _table(clean: torch.Tensor, pert: torch.Tensor, kinds: list[int]) -> RepresentationTable:
    n = clean.shape[0]
    return validate_table(RepresentationTable(
        reps={"z": clean}, episode=torch.zeros(n, dtype=torch.int64), frame=torch.arange(n),
        perturbed=PerturbedViews(reps={"z": pert}, row=torch.arange(n), kind=torch.tensor(kinds), names=("rot", "scale")),
    ))


def test_rotation_and_scaling_give_closed_form_distances():
    phi = 0.3
    clean = torch.tensor([[[2.0, 0.0]], [[0.0, 1.0]]], dtype=torch.float64)  # [N, K=1, d=2]
    rot = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=torch.float64)
    pert = torch.stack([clean[0] @ rot.T, 1.5 * clean[1]])
    r = paired(_table(clean, pert, [0, 1]), "z")
    rot_res, scale_res = r["per_perturbation"]["rot"], r["per_perturbation"]["scale"]
    assert rot_res["cosine"]["mean"] == pytest.approx(math.cos(phi), abs=1e-12)
    assert rot_res["normalized_l2"]["mean"] == pytest.approx(2 * math.sin(phi / 2), abs=1e-12)
    assert scale_res["cosine"]["mean"] == pytest.approx(1.0, abs=1e-12)
    assert scale_res["normalized_l2"]["mean"] == pytest.approx(0.5, abs=1e-12)
    assert r["cosine"]["n"] == 2 and r["pairs"] == 2
    assert r["cosine"]["mean"] == pytest.approx((math.cos(phi) + 1) / 2, abs=1e-12)


def test_identical_views_give_cosine_one():
    clean = torch.randn(4, 3, 5, generator=torch.Generator().manual_seed(0))
    r = paired(_table(clean, clean.clone(), [0, 1, 0, 1]), "z")
    assert r["cosine"]["mean"] == pytest.approx(1.0, abs=1e-7)
    assert r["normalized_l2"]["mean"] == 0.0


def test_v_is_mean_pooled_before_pairing():
    clean = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    pert = torch.tensor([[[1.0, 1.0], [1.0, -1.0]]])  # token-wise different, same mean
    t = validate_table(RepresentationTable(
        reps={"v": clean}, episode=torch.zeros(1, dtype=torch.int64), frame=torch.zeros(1, dtype=torch.int64),
        perturbed=PerturbedViews(reps={"v": pert}, row=torch.tensor([0]), kind=torch.tensor([0]), names=("a",)),
    ))
    assert paired(t, "v")["cosine"]["mean"] == pytest.approx(1.0)


def test_zero_vectors_are_errors():
    clean = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]]])
    with pytest.raises(UserInputError, match="the clean 'z' of episode 0 frame 0 is a zero vector"):
        paired(_table(clean, clean + 1, [0, 1]), "z")
    with pytest.raises(ValueError, match="both be"):
        pair_distances(torch.ones(2, 3), torch.ones(3, 3))
