import math

import numpy as np
import pytest
import torch
from tablemakers import rotating_table

from copper_probe.errors import UserInputError
from copper_probe.metrics.stats import student_t_ppf
from copper_probe.metrics.temporal import episode_temporal, frame_spacing, temporal_rows


def test_rotation_gives_closed_form_cosine_and_displacement():
    thetas = [0.05, 0.1, 0.2]
    t = rotating_table(thetas, frames=40)
    per = episode_temporal(t.reps["z"], t.episode, t.frame, horizons=[1, 2, 4, 8, 16])
    for e, th in enumerate(thetas):
        for h in (1, 2, 4, 8, 16):
            assert per[e].cosine[h] == pytest.approx(math.cos(th * h), abs=1e-12)
            assert per[e].displacement[h] == pytest.approx(2 * math.sin(th * h / 2), abs=1e-12)


def test_rows_report_mean_sd_and_student_t_ci_across_episodes():
    thetas = [0.05, 0.1, 0.2, 0.3]
    t = rotating_table(thetas, frames=20)
    rows = temporal_rows(episode_temporal(t.reps["z"], t.episode, t.frame, [4]), [4])
    vals = np.cos(np.array(thetas) * 4)
    assert rows[0]["episodes"] == 4
    assert rows[0]["cosine_mean"] == pytest.approx(vals.mean(), abs=1e-12)
    assert rows[0]["cosine_sd"] == pytest.approx(vals.std(ddof=1), abs=1e-12)
    assert rows[0]["cosine_ci95"] == pytest.approx(student_t_ppf(0.975, 3) * vals.std(ddof=1) / 2, abs=1e-12)
    assert set(rows[0]) == {"horizon", "episodes", "cosine_mean", "cosine_sd", "cosine_ci95",
                            "displacement_mean", "displacement_sd", "displacement_ci95"}


def test_stride_and_short_episodes():
    t = rotating_table([0.1, 0.1], frames=9)
    per = episode_temporal(t.reps["z"], t.episode, t.frame, horizons=[1, 4, 8], stride=2)
    # Every 2nd frame: 5 frames kept, so Δ=1 spans 2 frames and Δ=8 has no value.
    assert per[0].frames == 5
    assert per[0].cosine[1] == pytest.approx(math.cos(0.2), abs=1e-12)
    assert 8 not in per[0].cosine
    rows = temporal_rows(per, [1, 4, 8])
    assert rows[2]["episodes"] == 0 and rows[2]["cosine_mean"] is None


def test_single_episode_has_no_interval():
    t = rotating_table([0.1], frames=10)
    rows = temporal_rows(episode_temporal(t.reps["z"], t.episode, t.frame, [1]), [1])
    assert rows[0]["episodes"] == 1 and rows[0]["cosine_sd"] is None and rows[0]["cosine_ci95"] is None


def test_gapped_frames_are_read_in_order_and_spacing_recorded():
    t = rotating_table([0.1], frames=6)
    frames = t.frame * 4  # an export taken every 4th frame
    shuffled = torch.tensor([3, 0, 5, 1, 4, 2])
    per = episode_temporal(t.reps["z"][shuffled], t.episode[shuffled], frames[shuffled], [1])
    assert per[0].cosine[1] == pytest.approx(math.cos(0.1), abs=1e-12)
    assert frame_spacing(t.episode, frames) == {"min": 4, "max": 4, "median": 4}


def test_matches_numpy_restatement():
    g = torch.Generator().manual_seed(3)
    rep = torch.randn(30, 7, generator=g, dtype=torch.float64)
    ep = torch.tensor([0] * 12 + [1] * 18)
    fr = torch.cat([torch.arange(12), torch.arange(18)])
    per = episode_temporal(rep, ep, fr, [1, 3])
    r = rep.numpy()
    for e, sl in ((0, slice(0, 12)), (1, slice(12, 30))):
        u = r[sl] / np.linalg.norm(r[sl], axis=1, keepdims=True)
        for h in (1, 3):
            assert per[e].cosine[h] == pytest.approx(np.mean(np.sum(u[:-h] * u[h:], axis=1)), abs=1e-12)
            assert per[e].displacement[h] == pytest.approx(np.mean(np.linalg.norm(u[h:] - u[:-h], axis=1)), abs=1e-12)


def test_zero_vector_is_an_error_naming_episode_and_frame():
    t = rotating_table([0.1, 0.2], frames=5)
    z = t.reps["z"].clone()
    z[7] = 0
    with pytest.raises(UserInputError, match="episode 1 frame 2 has a zero representation"):
        episode_temporal(z, t.episode, t.frame, [1])


def test_bad_horizons_and_stride():
    t = rotating_table([0.1], frames=5)
    with pytest.raises(UserInputError, match="positive integers"):
        episode_temporal(t.reps["z"], t.episode, t.frame, [0, 1])
    with pytest.raises(UserInputError, match="distinct"):
        episode_temporal(t.reps["z"], t.episode, t.frame, [1, 1])
    with pytest.raises(UserInputError, match="temporal.stride: expected an integer >= 1, got 0"):
        episode_temporal(t.reps["z"], t.episode, t.frame, [1], stride=0)


def test_every_episode_too_short_is_an_error():
    t = rotating_table([0.1, 0.2], frames=4)
    per = episode_temporal(t.reps["z"], t.episode, t.frame, [4, 8])
    with pytest.raises(UserInputError, match="every episode is too short for every horizon"):
        temporal_rows(per, [4, 8])
