"""Perturbation–temporal geometry at rank k (PROTOCOL.md section 5).

    δ_T(t)    = z_{t+1} − z_t            adjacent-frame temporal change
    δ_N(t, p) = z(p(o_t)) − z(o_t)        perturbation-induced change

U_T and U_N are the leading k left singular vectors (uncentred) of the stacked δ_T
and δ_N of a split's training episodes;

    overlap = ||U_Nᵀ U_T||_F² / k
    energy  = mean over held-out δ_N of ||U_T U_Tᵀ δ_N||² / ||δ_N||²

beside ``overlap_heldout`` (U_N fitted on held-out episodes), ``energy_pooled``,
the same per perturbation kind, and a Haar-random rank-k baseline U_R in place of
U_T (expectation k/D).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Sequence
from typing import Any

import torch
from tqdm import tqdm

from copper_probe._device import busy_note
from copper_probe.errors import UserInputError
from copper_probe.io.table import RepresentationTable, flatten_rep, rep_tokens
from copper_probe.metrics.shared_fits import (
    Fit,
    Group,
    SharedStatistics,
    Workspace,
    certificate_of,
    route_for,
)
from copper_probe.metrics.splits import Split, episode_splits, episode_tasks
from copper_probe.metrics.stats import summarize
from copper_probe.metrics.subspace import (
    energy_sweep,
    fast_singular_subspace,
    haar_subspaces,
    overlap_sweep,
    top_singular_subspace,
)

logger = logging.getLogger(__name__)

DEFAULT_RANKS: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64)
SPACES = ("channel", "flat")
TEMPORAL_PAIRS = ("sampled", "all")
SOLVERS = ("fast", "exact")
STAT_KEYS = ("overlap", "energy", "overlap_heldout", "energy_pooled", "random_overlap", "random_energy")


@dataclasses.dataclass(frozen=True)
class GeometryConfig:
    """Settings of the geometry analysis; defaults are PROTOCOL.md's."""

    rank: int = 8  # the main rank reported at the top level
    ranks: tuple[int, ...] | None = None  # explicit sweep; None = DEFAULT_RANKS, infeasible ones dropped
    space: str = "channel"  # "channel": each token's d-vector; "flat": one K·d vector per state
    unit: bool = False  # normalise each vector (token or state) before differencing
    n_splits: int = 5  # episode-level splits
    test_fraction: float = 0.2  # share of each task's episodes held out
    seed: int = 0  # split j uses seed + j; the random baseline uses seed too
    random_draws: int = 16  # Haar-random subspaces, shared by all splits
    temporal_pairs: str = "sampled"  # "sampled": δ_T at the sampled frames; "all": every adjacent pair
    solver: str = "fast"  # "fast": shared statistics and block Krylov fits; "exact": every fit from scratch

    def __post_init__(self) -> None:
        if self.rank < 1:
            raise UserInputError.setting("GeometryConfig", "rank", self.rank, "an integer >= 1")
        if self.ranks is not None and (not self.ranks or any(k < 1 for k in self.ranks)):
            raise UserInputError.setting("GeometryConfig", "ranks", list(self.ranks), "positive integers")
        if self.space not in SPACES:
            raise UserInputError.setting("GeometryConfig", "space", self.space, f"one of {', '.join(SPACES)}")
        if self.temporal_pairs not in TEMPORAL_PAIRS:
            raise UserInputError.setting("GeometryConfig", "temporal_pairs", self.temporal_pairs, f"one of {', '.join(TEMPORAL_PAIRS)}")
        if self.solver not in SOLVERS:
            raise UserInputError.setting("GeometryConfig", "solver", self.solver, f"one of {', '.join(SOLVERS)}")
        if self.random_draws < 1:
            raise UserInputError.setting("GeometryConfig", "random_draws", self.random_draws, "an integer >= 1")


_CHUNK_ROWS = 8192  # rows of change vectors formed at a time when all of them are wanted at once


@dataclasses.dataclass(frozen=True, eq=False)
class ChangeVectors:
    """Change vectors with the episode (and kind) each came from, formed from their ends on demand.

    Row i of δ_T is ``clean[temporal_to[i]] − clean[temporal_from[i]]`` and row i of δ_N is
    ``perturbed[i] − clean[nuisance_from[i]]``, in the vectors' own precision. The shared-statistics
    route forms them a segment at a time (``temporal_rows``/``nuisance_rows``), so the stacked changes
    (hundreds of MB at the paper's scale) are never written out; ``temporal`` and ``nuisance`` form
    all of them once, for the routes that index them freely.
    """

    clean: torch.Tensor  # float [rows, D]: the clean vectors the changes start (and δ_T ends) at
    perturbed: torch.Tensor  # float [nN, D]: the perturbed vectors, one per δ_N
    temporal_from: torch.Tensor  # int64 [nT] rows of ``clean``
    temporal_to: torch.Tensor  # int64 [nT] rows of ``clean``
    nuisance_from: torch.Tensor  # int64 [nN] rows of ``clean``
    temporal_episode: torch.Tensor  # int64 [nT]
    nuisance_episode: torch.Tensor  # int64 [nN]
    nuisance_kind: torch.Tensor  # int64 [nN]
    dim: int
    temporal_spacing: dict[str, int]  # frame-id distance of the δ_T pairs

    @property
    def n_temporal(self) -> int:
        return int(self.temporal_from.shape[0])

    @property
    def n_nuisance(self) -> int:
        return int(self.nuisance_from.shape[0])

    def temporal_rows(self, rows: torch.Tensor | slice, out: Workspace | None = None) -> torch.Tensor:
        """δ_T at ``rows`` (indices, a mask or a slice): float [len, D], written into ``out`` when given."""
        if out is not None:
            return out.difference(self.clean, self.temporal_to[rows], self.clean, self.temporal_from[rows])
        return self.clean[self.temporal_to[rows]] - self.clean[self.temporal_from[rows]]

    def nuisance_rows(self, rows: torch.Tensor | slice, out: Workspace | None = None) -> torch.Tensor:
        """δ_N at ``rows`` (indices, a mask or a slice): float [len, D], written into ``out`` when given."""
        if out is not None:
            index = isinstance(rows, torch.Tensor) and rows.dtype != torch.bool
            to = rows if index else torch.arange(self.n_nuisance)[rows]  # the perturbed vectors' rows are the changes'
            return out.difference(self.perturbed, to, self.clean, self.nuisance_from[rows])
        return self.perturbed[rows] - self.clean[self.nuisance_from[rows]]

    @functools.cached_property
    def temporal(self) -> torch.Tensor:
        """Every δ_T: float [nT, D] (formed once, in chunks)."""
        return self._all(self.n_temporal, self.temporal_rows)

    @functools.cached_property
    def nuisance(self) -> torch.Tensor:
        """Every δ_N: float [nN, D] (formed once, in chunks)."""
        return self._all(self.n_nuisance, self.nuisance_rows)

    def _all(self, n: int, rows_of: Any) -> torch.Tensor:
        out = torch.empty(n, self.dim, dtype=self.clean.dtype)
        for i in range(0, n, _CHUNK_ROWS):
            out[i : i + _CHUNK_ROWS] = rows_of(slice(i, i + _CHUNK_ROWS))
        return out


def _next_rows(table: RepresentationTable) -> torch.Tensor:
    """For each row, the row of the next recorded frame of its episode (-1 at the end)."""
    nxt = torch.full((table.num_rows,), -1, dtype=torch.int64)
    for ep in table.episodes():
        idx = (table.episode == ep).nonzero()[:, 0]
        idx = idx[torch.argsort(table.frame[idx])]
        nxt[idx[:-1]] = idx[1:]
    return nxt


def _token_rows(rep: str, x: torch.Tensor, cfg: GeometryConfig) -> tuple[torch.Tensor, int]:
    """``x`` [n, ...] as vectors of the chosen space, [n·T, D] (channel: row r's token t at r·T + t) or [n, D]
    (flat), a view where the layout allows; and T."""
    v = rep_tokens(rep, x) if cfg.space == "channel" else flatten_rep(rep, x).unsqueeze(1)
    return v.reshape(-1, v.shape[-1]), int(v.shape[1])


def _check_unit(table: RepresentationTable, rep: str, norms: torch.Tensor, rows: torch.Tensor) -> None:
    """--unit needs every vector that a change starts or ends at to be non-zero: ``norms`` [len(rows), T]."""
    zero = (norms == 0).any(dim=1)
    if bool(zero.any()):
        r = int(rows[int(zero.nonzero()[0, 0])])
        raise UserInputError(
            f"--unit: episode {int(table.episode[r])} frame {int(table.frame[r])} has a zero "
            f"'{rep}' vector that cannot be normalised; drop --unit or fix the export"
        )


def change_vectors(table: RepresentationTable, rep: str, cfg: GeometryConfig) -> ChangeVectors:
    """δ_T and δ_N of representation ``rep`` in the configured space.

    The sampled frames are the clean rows with perturbed views; δ_T is taken there
    to the next recorded frame of the episode (``temporal_pairs="all"``: at every
    row with a next frame). Without ``unit`` the result reads the table's tensors
    in place; with it, the normalised vectors that the changes use are copied once.
    """
    clean = table.require_rep(rep)
    pert = table.require_perturbed(rep)
    nxt = _next_rows(table)
    base = torch.unique(pert.row) if cfg.temporal_pairs == "sampled" else torch.arange(table.num_rows)
    base = base[nxt[base] >= 0]
    if base.numel() == 0:
        raise UserInputError(f"no sampled frame of '{rep}' has a next recorded frame, so there is no temporal change")
    to_rows = nxt[base]
    src, tokens = _token_rows(rep, clean, cfg)
    dst, _ = _token_rows(rep, pert.reps[rep], cfg)
    from_t, to_t, from_n = base, to_rows, pert.row

    def token_index(rows: torch.Tensor) -> torch.Tensor:  # row r -> its tokens' rows r·T .. r·T + T - 1
        return (rows[:, None] * tokens + torch.arange(tokens)).reshape(-1)

    if cfg.unit:
        # Only the rows that the changes use are normalised (and checked, in the order the changes meet them).
        used = torch.unique(torch.cat([base, to_rows, pert.row]))
        norms = src.reshape(table.num_rows, tokens, -1).norm(dim=-1)  # [rows, T]
        for rows in (base, to_rows, pert.row):
            _check_unit(table, rep, norms[rows], rows)
        p_norms = dst.norm(dim=-1, keepdim=True)
        _check_unit(table, rep, p_norms.reshape(-1, tokens), pert.row)
        src = src[token_index(used)] / norms[used].reshape(-1, 1)
        dst = dst / p_norms
        from_t, to_t, from_n = (torch.searchsorted(used, r) for r in (base, to_rows, pert.row))
    spacing = table.frame[to_rows] - table.frame[base]
    return ChangeVectors(
        clean=src,
        perturbed=dst,
        temporal_from=token_index(from_t),
        temporal_to=token_index(to_t),
        nuisance_from=token_index(from_n),
        temporal_episode=table.episode[base].repeat_interleave(tokens),
        nuisance_episode=table.episode[pert.row].repeat_interleave(tokens),
        nuisance_kind=pert.kind.repeat_interleave(tokens),
        dim=int(src.shape[-1]),
        temporal_spacing={"min": int(spacing.min()), "max": int(spacing.max()), "median": int(spacing.median())},
    )


def _feasible_rank(cv: ChangeVectors, splits: Sequence[Split], kinds: int) -> tuple[int, str]:
    """Largest rank every fit allows, and what limits it."""
    bound, why = cv.dim, f"dimension D = {cv.dim}"
    for s in splits:
        tr_t = torch.isin(cv.temporal_episode, torch.tensor(s.train))
        tr_n = torch.isin(cv.nuisance_episode, torch.tensor(s.train))
        te_n = torch.isin(cv.nuisance_episode, torch.tensor(s.test))
        counts = {
            "training temporal changes": int(tr_t.sum()),
            "training perturbation changes": int(tr_n.sum()),
            "held-out perturbation changes": int(te_n.sum()),
        }
        for k in range(kinds):
            kind = cv.nuisance_kind == k
            if bool(kind.any()):
                counts[f"training changes of kind {k}"] = int((tr_n & kind).sum())
                counts[f"held-out changes of kind {k}"] = int((te_n & kind).sum())
        for what, c in counts.items():
            if c < bound:
                bound, why = c, f"{c} {what} in split {s.index}"
    return bound, why


def _resolve_ranks(cfg: GeometryConfig, feasible: int, why: str) -> tuple[list[int], list[int]]:
    explicit = cfg.ranks is not None
    wanted = sorted(set(cfg.ranks if explicit else DEFAULT_RANKS) | {cfg.rank})
    too_big = [k for k in wanted if k > feasible]
    if cfg.rank > feasible:
        raise UserInputError(
            f"--rank {cfg.rank} is larger than the data allows ({feasible}, limited by {why}); pass --rank <= {feasible}"
        )
    if explicit and too_big:
        raise UserInputError(
            f"--ranks {','.join(map(str, too_big))} larger than the data allows ({feasible}, limited by {why}); "
            "drop them or use more episodes"
        )
    return [k for k in wanted if k <= feasible], too_big


def _stats(values: dict[str, list[float]]) -> dict[str, dict]:
    # An overlap has no value where its U_N was fitted on all-zero changes.
    return {k: summarize(v) if v else {"mean": None, "sd": None, "n": 0} for k, v in values.items()}


def _fit(x: torch.Tensor, k: int, seen: list[Any] | None = None, fast: bool = False) -> torch.Tensor:
    """U of the rank-k fit of ``x``; ``seen`` collects its singular values (exact) or its certificate (fast)."""
    if fast:
        u, _, eig = fast_singular_subspace(x, k, seed=len(seen) if seen is not None else 0)
        if seen is not None:
            seen.append(eig)
        return u
    u, sv = top_singular_subspace(x, k)
    if seen is not None:
        seen.append(sv)
    return u


def _exact_certificate(values: Sequence[torch.Tensor], ranks: Sequence[int]) -> dict[str, Any]:
    """The exact route's certificate: the gaps σ_k / σ_{k+1} its fits show (k below the fitted rank)."""
    rows = []
    for k in ranks:
        gaps = [float(v[k - 1] / v[k]) for v in values if k < v.numel() and float(v[k]) > 0]
        rows.append({"rank": k, "gap": min(gaps) if gaps else None, "angle_bound": None})
    return {"solver": "exact", "statistics": "per fit", "fits": len(values), "ranks": rows,
            "ill_determined_ranks": []}  # fmt: skip


def _evaluate(
    u_t: torch.Tensor,
    d_n_train: torch.Tensor,
    d_n_test: torch.Tensor,
    randoms: torch.Tensor,
    ranks: list[int],
    seen: list[Any] | None = None,
    fast: bool = False,
) -> tuple[dict[str, dict[int, list[float]]], int]:
    """All statistics of one split (or one kind within it), per rank, given U_T (the exact route)."""
    r_max = max(ranks)
    energy, pooled, skipped = energy_sweep(d_n_test, u_t, ranks)
    out: dict[str, dict[int, list[float]]] = {key: {k: [] for k in ranks} for key in STAT_KEYS}
    # All-zero changes have no leading directions: the overlaps they would define are left out.
    u_n = _fit(d_n_train, r_max, seen, fast) if bool(d_n_train.any()) else None
    if u_n is not None:
        for k, v in overlap_sweep(u_n, u_t, ranks).items():
            out["overlap"][k].append(v)
    if bool(d_n_test.any()):
        for k, v in overlap_sweep(_fit(d_n_test, r_max, seen, fast), u_t, ranks).items():
            out["overlap_heldout"][k].append(v)
    for k in ranks:
        out["energy"][k].append(energy[k])
        out["energy_pooled"][k].append(pooled[k])
    for u_r in randoms:
        if u_n is not None:
            for k, v in overlap_sweep(u_n, u_r, ranks).items():
                out["random_overlap"][k].append(v)
        e_r, _, _ = energy_sweep(d_n_test, u_r, ranks)
        for k in ranks:
            out["random_energy"][k].append(e_r[k])
    return out, skipped


def _sweep_of(m: torch.Tensor, ranks: Sequence[int]) -> dict[int, float]:
    """||U_aᵀ U_b||_F² / k per rank from the full overlap matrix U_aᵀ U_b (as :func:`overlap_sweep`): the
    leading k × k block sums of the squares are the diagonal of their cumulative sums along both axes."""
    corner = torch.diagonal((m * m).cumsum(dim=0).cumsum(dim=1)).tolist()
    return {k: corner[k - 1] / k for k in ranks}


def _evaluate_fast(stats: SharedStatistics, u_t: Fit, train: Group, test: Group,
                   ranks: list[int]) -> tuple[dict[str, dict[int, list[float]]], int]:  # fmt: skip
    """:func:`_evaluate` from the shared statistics."""
    energy, pooled, skipped = stats.energies(u_t, test)
    out: dict[str, dict[int, list[float]]] = {key: {k: [] for k in ranks} for key in STAT_KEYS}
    u_n = stats.fit(train)
    if u_n is not None:
        for k, v in _sweep_of(stats.overlap_matrix(u_n, u_t), ranks).items():
            out["overlap"][k].append(v)
    u_h = stats.fit(test)
    if u_h is not None:
        for k, v in _sweep_of(stats.overlap_matrix(u_h, u_t), ranks).items():
            out["overlap_heldout"][k].append(v)
    for k in ranks:
        out["energy"][k].append(energy[k])
        out["energy_pooled"][k].append(pooled[k])
    random_m = stats.random_overlap_matrices(u_n) if u_n is not None else None
    for d, e_r in enumerate(stats.random_energies(test)):
        if random_m is not None:
            for k, v in _sweep_of(random_m[d], ranks).items():
                out["random_overlap"][k].append(v)
        for k in ranks:
            out["random_energy"][k].append(e_r[k])
    return out, skipped

def _merge(acc: dict[str, dict[int, list[float]]], new: dict[str, dict[int, list[float]]]) -> None:
    for key, per_rank in new.items():
        for k, vals in per_rank.items():
            acc.setdefault(key, {}).setdefault(k, []).extend(vals)


def _block(acc: dict[str, dict[int, list[float]]], k: int, dim: int) -> dict[str, Any]:
    out: dict[str, Any] = {"rank": k}
    out.update(_stats({key: acc[key][k] for key in STAT_KEYS}))
    out["random_expectation"] = k / dim
    return out


def geometry(table: RepresentationTable, rep: str = "z", cfg: GeometryConfig = GeometryConfig()) -> dict[str, Any]:
    """The geometry result of one representation (``results.<rep>`` of the JSON).

    Returns:
        A JSON-able dict: the main rank's statistics at the top level (each
        ``{"mean", "sd", "n"}``), ``per_perturbation``, ``sweep``, ``dropped_ranks``,
        ``energy_skipped``, vector counts and the frame spacing of δ_T.
    """
    cv = change_vectors(table, rep, cfg)
    pert = table.require_perturbed(rep)
    splits = episode_splits(
        episode_tasks(table.episode, table.task), cfg.n_splits, cfg.test_fraction, cfg.seed
    )
    feasible, why = _feasible_rank(cv, splits, len(pert.names))
    ranks, dropped = _resolve_ranks(cfg, feasible, why)
    r_max = max(ranks)
    randoms = haar_subspaces(cv.dim, r_max, cfg.random_draws, cfg.seed)
    logger.info("geometry of %s: %d temporal / %d perturbation vectors of D=%d, ranks %s",
                rep, cv.n_temporal, cv.n_nuisance, cv.dim, ranks)
    overall: dict[str, dict[int, list[float]]] = {}
    per_kind: dict[int, dict[str, dict[int, list[float]]]] = {}
    skipped_total = 0
    per_split = []
    kinds = [k for k in range(len(pert.names)) if bool((cv.nuisance_kind == k).any())]
    route = "per fit"
    if cfg.solver == "fast":
        route = route_for(cv.dim, cv.n_nuisance, cv.n_temporal, len(splits), len(kinds), r_max,
                          cfg.test_fraction)  # fmt: skip
        if route == "per fit":
            logger.info("geometry of %s: the shared sums would not fit in memory; each subset is fitted by block Krylov", rep)
    stats = SharedStatistics(cv, splits, len(pert.names), randoms, ranks, cfg.seed, route) if route != "per fit" else None
    per_fit_krylov = cfg.solver == "fast" and stats is None
    seen: list[Any] = []
    for s in tqdm(splits, desc=f"geometry {rep}{busy_note()}", unit="split", disable=None, leave=False):
        if stats is not None:
            u_t = stats.fit(Group("T", s.index, "train"), required=True)
            res, skipped = _evaluate_fast(stats, u_t, Group("N", s.index, "train"), Group("N", s.index, "test"), ranks)
        else:
            tr_t = torch.isin(cv.temporal_episode, torch.tensor(s.train))
            tr_n = torch.isin(cv.nuisance_episode, torch.tensor(s.train))
            te_n = torch.isin(cv.nuisance_episode, torch.tensor(s.test))
            u_t = _fit(cv.temporal_rows(tr_t), r_max, seen, per_fit_krylov)
            res, skipped = _evaluate(u_t, cv.nuisance_rows(tr_n), cv.nuisance_rows(te_n), randoms, ranks, seen,
                                     per_fit_krylov)  # fmt: skip
        skipped_total += skipped
        _merge(overall, res)
        main_overlap = res["overlap"][cfg.rank]
        per_split.append({"split": s.index, "seed": s.seed, "test_episodes": list(s.test),
                          "overlap": main_overlap[0] if main_overlap else None, "energy": res["energy"][cfg.rank][0]})
        for k in kinds:
            if stats is not None:
                kres, _ = _evaluate_fast(stats, u_t, Group("N", s.index, "train", k), Group("N", s.index, "test", k),
                                         ranks)  # fmt: skip
            else:
                kind = cv.nuisance_kind == k
                kres, _ = _evaluate(u_t, cv.nuisance_rows(tr_n & kind), cv.nuisance_rows(te_n & kind), randoms, ranks,
                                    seen, per_fit_krylov)  # fmt: skip
            _merge(per_kind.setdefault(k, {}), kres)
    result = _block(overall, cfg.rank, cv.dim)
    result.update(
        {
            "space": cfg.space,
            "unit": cfg.unit,
            "dim": cv.dim,
            "energy_skipped": skipped_total,
            "vectors": {"temporal": cv.n_temporal, "perturbation": cv.n_nuisance},
            "temporal_spacing": cv.temporal_spacing,
            "per_perturbation": {pert.names[k]: _block(acc, cfg.rank, cv.dim) for k, acc in sorted(per_kind.items())},
            "sweep": [_block(overall, k, cv.dim) for k in ranks],
            "dropped_ranks": dropped,
            "feasible_rank": feasible,
            "splits": per_split,
            "certificate": (stats.certificate() if stats is not None else
                            certificate_of(seen, ranks) if per_fit_krylov else _exact_certificate(seen, ranks)),
        }
    )
    return result


def surgery_bases(table: RepresentationTable, rep: str = "z", cfg: GeometryConfig = GeometryConfig()) -> dict[str, torch.Tensor]:
    """Bases for surgery, fitted on every episode of the input (channel space only).

    Returns:
        ``mean`` [d] (mean clean vector over tokens and sampled states) and
        ``nuisance_basis``, ``temporal_basis``, ``random_basis`` (the first seeded
        draw), each float32 [d, R] with orthonormal columns, R the largest swept rank.
    """
    if cfg.space != "channel":
        raise UserInputError.setting("GeometryConfig", "space", cfg.space, "channel (surgery bases exist in the channel space only: the token space that surgery projects)")
    cv = change_vectors(table, rep, cfg)
    ranks = sorted(set(cfg.ranks if cfg.ranks is not None else DEFAULT_RANKS) | {cfg.rank})
    feasible = min(cv.dim, cv.n_temporal, cv.n_nuisance)
    if cfg.rank > feasible or (cfg.ranks is not None and max(ranks) > feasible):
        raise UserInputError.setting("GeometryConfig", "ranks", max(ranks), f"at most {feasible}: bases of a higher rank need more data", "pass smaller ranks")
    r_max = max(k for k in ranks if k <= feasible)
    sampled = torch.unique(table.require_perturbed(rep).row)
    mean = rep_tokens(rep, table.reps[rep][sampled]).to(torch.float64).mean(dim=(0, 1))  # (d,)
    return {
        "mean": mean.to(torch.float32),
        "nuisance_basis": _fit(cv.nuisance, r_max).to(torch.float32),
        "temporal_basis": _fit(cv.temporal, r_max).to(torch.float32),
        "random_basis": haar_subspaces(cv.dim, r_max, 1, cfg.seed)[0].to(torch.float32),
    }
