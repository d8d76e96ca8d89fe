"""Temporal stability of a representation (PROTOCOL.md section 2).

For each episode, with r̂_t = r_t / ||r_t|| over its recorded frames in frame order
(every ``stride``-th one):

    c_Δ(e) = mean_t r̂_t · r̂_{t+Δ}        d_Δ(e) = mean_t ||r̂_{t+Δ} − r̂_t||₂

for t = 0..T−1−Δ. Episodes are the statistical unit: the rows report mean, sd,
n_Δ and the Student-t 95% CI half-width across episodes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from copper_probe.errors import UserInputError
from copper_probe.metrics.stats import ci95_halfwidth, summarize

DEFAULT_HORIZONS: tuple[int, ...] = (1, 2, 4, 8, 16)


@dataclasses.dataclass(frozen=True)
class EpisodeTemporal:
    """Per-episode values: horizon -> value (absent when the episode is too short)."""

    episode: int
    frames: int  # frames used after the stride
    cosine: dict[int, float]
    displacement: dict[int, float]


def check_horizons(horizons: Sequence[int]) -> tuple[int, ...]:
    """Distinct positive integer horizons in increasing order."""
    hs = tuple(int(h) for h in horizons)
    if not hs or any(h < 1 for h in hs):
        raise UserInputError.setting("temporal", "horizons", list(horizons), "positive integers", "e.g. 1,2,4,8,16")
    if len(set(hs)) != len(hs):
        raise UserInputError.setting("temporal", "horizons", list(horizons), "distinct horizons")
    return tuple(sorted(hs))


def _unit(r: torch.Tensor, episode: int, frames: torch.Tensor) -> torch.Tensor:
    norms = r.norm(dim=1, keepdim=True)  # (T, 1)
    zero = (norms[:, 0] == 0).nonzero()
    if zero.numel():
        raise UserInputError(
            f"episode {episode} frame {int(frames[zero[0, 0]])} has a zero representation vector, "
            "which cannot be normalised; check the export for blank rows"
        )
    return r / norms


def episode_temporal(
    rep: torch.Tensor,
    episode: torch.Tensor,
    frame: torch.Tensor,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    stride: int = 1,
) -> list[EpisodeTemporal]:
    """Per-episode cosine and displacement at each horizon.

    Args:
        rep: float [N, D] flattened representation (one row per frame).
        episode: int [N] episode ids.
        frame: int [N] frame ids, distinct within an episode (gaps allowed).
        horizons: Δ values, counted in recorded frames after the stride.
        stride: keep every ``stride``-th recorded frame of each episode first.

    Returns:
        One :class:`EpisodeTemporal` per episode, in increasing episode id.
    """
    hs = check_horizons(horizons)
    if stride < 1:
        raise UserInputError.setting("temporal", "stride", stride, "an integer >= 1")
    if rep.ndim != 2 or rep.shape[0] != episode.shape[0] or frame.shape != episode.shape:
        raise ValueError(f"rep [N, D], episode [N], frame [N] expected, got {list(rep.shape)}, {list(episode.shape)}, {list(frame.shape)}")
    out: list[EpisodeTemporal] = []
    for ep in torch.unique(episode).tolist():
        idx = (episode == ep).nonzero()[:, 0]
        order = torch.argsort(frame[idx])
        idx = idx[order][::stride]
        frames = frame[idx]
        # float64: the mean of many near-1 cosines must not lose digits.
        r = _unit(rep[idx].to(torch.float64), ep, frames)  # (T, D)
        t_len = r.shape[0]
        cos: dict[int, float] = {}
        disp: dict[int, float] = {}
        for h in hs:
            if t_len <= h:
                continue
            a, b = r[:-h], r[h:]  # (T-h, D)
            cos[h] = float((a * b).sum(dim=1).mean())
            disp[h] = float((b - a).norm(dim=1).mean())
        out.append(EpisodeTemporal(episode=int(ep), frames=t_len, cosine=cos, displacement=disp))
    return out


def temporal_rows(per_episode: Sequence[EpisodeTemporal], horizons: Sequence[int] = DEFAULT_HORIZONS) -> list[dict]:
    """The paper's rows: one per horizon with mean, sd, 95% CI half-width, n_Δ.

    Raises:
        UserInputError: when every episode is shorter than every horizon.
    """
    hs = check_horizons(horizons)
    if not any(e.cosine for e in per_episode):
        longest = max((e.frames for e in per_episode), default=0)
        raise UserInputError(
            f"every episode is too short for every horizon (longest has {longest} frames after the stride, "
            f"horizons {list(hs)}); pass smaller --horizons or a smaller --stride"
        )
    rows = []
    for h in hs:
        cos = [e.cosine[h] for e in per_episode if h in e.cosine]
        disp = [e.displacement[h] for e in per_episode if h in e.displacement]
        row: dict = {"horizon": h, "episodes": len(cos)}
        for name, vals in (("cosine", cos), ("displacement", disp)):
            if vals:
                s = summarize(vals)
                row[f"{name}_mean"] = s["mean"]
                row[f"{name}_sd"] = s["sd"]
                row[f"{name}_ci95"] = ci95_halfwidth(vals)
            else:
                row[f"{name}_mean"] = row[f"{name}_sd"] = row[f"{name}_ci95"] = None
        rows.append(row)
    return rows


def frame_spacing(episode: torch.Tensor, frame: torch.Tensor, stride: int = 1) -> dict[str, int]:
    """Min / max / median frame-id difference between consecutive used frames."""
    diffs = []
    for ep in torch.unique(episode).tolist():
        f = torch.sort(frame[episode == ep]).values[::stride]
        if f.numel() > 1:
            diffs.append(f[1:] - f[:-1])
    if not diffs:
        return {"min": 0, "max": 0, "median": 0}
    d = torch.cat(diffs)
    return {"min": int(d.min()), "max": int(d.max()), "median": int(d.median())}
