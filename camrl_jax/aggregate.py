"""Statistics over seeds, rliable's aggregates, and the results-table model.

`mean_se` reduces the seed axis (axis 0) of per-task values; `summarize_over_tasks` gives a
table's "mean" row (the mean over tasks of each seed, then its mean and standard error over
seeds). Across runs (SPEC section 12) every aggregate comes from rliable (Agarwal et al. 2021)
over the `runs x tasks` score matrix: `interval_estimates` (IQM, mean, median, optimality gap,
each with a 95% stratified-bootstrap CI), `probability_of_improvement` against a baseline and
`performance_profiles`; `paired_difference` compares two algorithms seed by seed;
`compare_columns` gathers all of them for a results table (`camrl_jax.table_format` renders it).
In `mean_se` NaN marks a missing value: a seed without a value is left out of that entry.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import rliable.library as rly
import rliable.metrics as rl_metrics


def _seed_axis(values) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    if x.ndim == 0 or x.shape[0] == 0:
        raise ValueError(f"expected values [S, ...] with at least one seed; got shape {x.shape}")
    return x


def mean_se(values) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over seeds: `values [S, ...] -> (mean [...], se [...])`.

    se = sample std (ddof=1) / sqrt(n), where n counts the seeds with a value: NaN entries are
    left out, so each entry uses the seeds that have it. se is 0 where n = 1, and mean and se
    are NaN where n = 0. Scalars come back for `values [S]`.
    """
    x = _seed_axis(values)
    have = ~np.isnan(x)
    n = have.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(have, x, 0.0).sum(axis=0) / n
        dev = np.where(have, x - mean, 0.0)
        se = np.sqrt(np.square(dev).sum(axis=0) / (n - 1) / n)
    se = np.where(n == 1, 0.0, np.where(n == 0, np.nan, se))
    return mean[()], se[()]


def summarize_over_tasks(values) -> tuple[float, float]:
    """`values [S, T] -> (mean, se)` over seeds of the per-seed mean over tasks `[S]`.

    A seed missing any task's value (NaN) has no mean over tasks and is left out, so every
    seed that counts averages the same tasks. Used for the tables' "mean" rows.
    """
    x = np.asarray(values, dtype=float)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"expected values [S, T] with at least one seed; got shape {x.shape}")
    mean, se = mean_se(x.mean(axis=1))
    return float(mean), float(se)


# --- rliable aggregates (SPEC section 12) ------------------------------------------------------
AGGREGATES = {
    "IQM": rl_metrics.aggregate_iqm,
    "mean": rl_metrics.aggregate_mean,
    "median": rl_metrics.aggregate_median,
    "optimality gap": rl_metrics.aggregate_optimality_gap,
}
"""rliable's aggregates of a `runs x tasks` score matrix, in table order. The optimality gap
(`1 - mean(min(score, 1))`, lower is better) needs scores normalised to [0, 1] (success rates)."""

BOOTSTRAP_REPS = 10_000  # stratified-bootstrap replications of every confidence interval


class Estimate(NamedTuple):
    """A point estimate and its 95% confidence interval `[low, high]`."""

    point: float
    low: float
    high: float


def _score_matrix(name: str, scores) -> np.ndarray:
    x = np.asarray(scores, dtype=float)
    if x.ndim != 2 or 0 in x.shape:
        raise ValueError(f"scores of {name!r} have shape {x.shape}; expected [runs, tasks]")
    if not np.isfinite(x).all():
        raise ValueError(f"scores of {name!r} hold NaN or inf: every run needs every task's score")
    return x


def _bootstrap(score_dict: dict, func, reps: int, seed: int) -> dict[str, list[Estimate]]:
    """`rliable.library.get_interval_estimates` (percentile, 95%) with a fixed seed: one
    `Estimate` per output of `func` for each key. Each key gets its own bootstrap from a
    generator freshly seeded with `seed`, so its interval depends on its own scores and the
    seed only (not on the other keys or their order; rliable alone draws every key from one
    stream). rliable's stratified resampling draws from numpy's global generator (not from
    `random_state`), so that is seeded here and given back its previous state afterwards."""
    saved = np.random.get_state()
    points, intervals = {}, {}
    try:
        for key, scores in score_dict.items():
            np.random.seed(seed)
            with warnings.catch_warnings():  # arch's notice that RandomState is deprecated
                warnings.simplefilter("ignore", FutureWarning)
                p, i = rly.get_interval_estimates(
                    {key: scores}, func, reps=reps, random_state=np.random.RandomState(seed)
                )
            points[key], intervals[key] = p[key], i[key]
    finally:
        np.random.set_state(saved)
    return {
        key: [
            Estimate(float(p), float(lo), float(hi))
            for p, lo, hi in zip(np.atleast_1d(points[key]), *np.atleast_2d(intervals[key]))
        ]
        for key in score_dict
    }


def interval_estimates(
    scores: dict, gap: bool = True, reps: int = BOOTSTRAP_REPS, seed: int = 0
) -> dict[str, dict[str, Estimate]]:
    """`scores[algo] = [R, T]` -> `{algo: {aggregate: Estimate}}` for the `AGGREGATES` (the
    optimality gap only with `gap`, i.e. for scores in [0, 1]), each with its 95%
    stratified-bootstrap CI (runs resampled within each task; rliable). R may differ between
    algorithms; each algorithm's CI is a function of its own scores and `seed` only."""
    names = [k for k in AGGREGATES if gap or k != "optimality gap"]
    func = lambda x: np.array([AGGREGATES[k](x) for k in names])
    matrices = {algo: _score_matrix(algo, x) for algo, x in scores.items()}
    return {
        algo: dict(zip(names, estimates))
        for algo, estimates in _bootstrap(matrices, func, reps, seed).items()
    }


def probability_of_improvement(
    scores: dict, baseline: str, reps: int = BOOTSTRAP_REPS, seed: int = 0
) -> dict[str, Estimate]:
    """`P(X > baseline)` for every other algorithm X (rliable: the Mann-Whitney probability
    that a run of X beats a run of the baseline on a task, averaged over tasks), with its 95%
    bootstrap CI (both algorithms' runs resampled independently within each task)."""
    if baseline not in scores:
        raise ValueError(f"baseline {baseline!r} is not among {', '.join(scores)}")
    y = _score_matrix(baseline, scores[baseline])
    pairs = {algo: (_score_matrix(algo, x), y) for algo, x in scores.items() if algo != baseline}
    for algo, (x, _) in pairs.items():
        if x.shape[1] != y.shape[1]:
            raise ValueError(f"{algo!r} has {x.shape[1]} tasks, {baseline!r} {y.shape[1]}")
    func = lambda x, y: np.array([rl_metrics.probability_of_improvement(x, y)])
    return {algo: e[0] for algo, e in _bootstrap(pairs, func, reps, seed).items()}


def paired_difference(x, y, reps: int = BOOTSTRAP_REPS, seed: int = 0) -> Estimate:
    """`x, y [S, T]` of two algorithms with paired seeds (row s of both used seed s) -> the
    mean over seeds of the difference of the per-seed task means, `mean_s(x_s. - y_s.)`, with
    a 95% percentile-bootstrap CI over the seeds (rliable's bootstrap of an `[S, 1]` matrix)."""
    x, y = _score_matrix("x", x), _score_matrix("y", y)
    if x.shape != y.shape:
        raise ValueError(f"paired scores must have the same [seeds, tasks]: {x.shape}, {y.shape}")
    diff = (x.mean(axis=1) - y.mean(axis=1))[:, None]
    return _bootstrap({"d": diff}, lambda d: np.array([d.mean()]), reps, seed)["d"][0]


def mean_curve(values, reps: int = 2000, seed: int = 0) -> tuple[np.ndarray, ...]:
    """`values [S, E]` (per seed, e.g. the mean over tasks at each of E evaluations) ->
    `(mean [E], low [E], high [E])`: the mean over seeds with a 95% percentile-bootstrap band
    over seeds (rliable's bootstrap of an `[S, 1, E]` matrix; zero width for one seed)."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 2 or 0 in x.shape or not np.isfinite(x).all():
        raise ValueError(f"expected finite values [seeds, points]; got shape {x.shape}")
    estimates = _bootstrap({"c": x[:, None, :]}, lambda v: v.mean(axis=(0, 1)), reps, seed)["c"]
    return tuple(np.array([getattr(e, f) for e in estimates]) for f in Estimate._fields)


def performance_profiles(
    scores: dict, taus, reps: int = 2000, seed: int = 0
) -> dict[str, list[Estimate]]:
    """`scores[algo] = [R, T]` -> `{algo: [K] Estimate}`: the fraction of the `runs x tasks`
    scores above each threshold `taus [K]` (rliable's score distributions, the performance
    profile), with 95% stratified-bootstrap bands."""
    taus = np.asarray(taus, float)
    matrices = {algo: _score_matrix(algo, x) for algo, x in scores.items()}
    return _bootstrap(matrices, lambda x: rly.score_distributions(x, taus), reps, seed)


class Comparison(NamedTuple):
    """What a results table reports across runs (SPEC section 12), per column (algorithm or
    preset): rliable's `estimates` of the `score` matrix and, against `baseline`, the
    probability of `improvement` and the `paired` differences on the seeds in `paired_seeds`."""

    score: str  # "success" or "return": the matrix of the aggregates
    estimates: dict  # {column: {aggregate: Estimate}}
    baseline: str  # "" = no baseline
    improvement: dict  # {column: Estimate} of P(column > baseline)
    paired: dict  # {column: {"success" | "return": Estimate}} of column - baseline
    paired_seeds: dict  # {column: [seed]}: the seeds both columns have
    reps: int


def compare_columns(
    values: dict, seeds: dict, score: str, baseline: str = "", reps: int = BOOTSTRAP_REPS
) -> Comparison:
    """`values[column] = {"success": [S, T], "return": [S, T]}` with row `i` from seed
    `seeds[column][i]` -> `Comparison`. `score` "success" gives the four `AGGREGATES` and paired
    differences of success and return; "return" gives no optimality gap and paired returns.
    Paired differences use the seeds the column shares with the baseline, in seed order."""
    if baseline and baseline not in values:
        raise ValueError(f"baseline {baseline!r} is not among the columns {', '.join(values)}")
    matrices = {column: v[score] for column, v in values.items()}
    estimates = interval_estimates(matrices, gap=score == "success", reps=reps)
    improvement, paired, paired_seeds = {}, {}, {}
    if baseline:
        improvement = probability_of_improvement(matrices, baseline, reps=reps)
        metrics = ("success", "return") if score == "success" else ("return",)
        for column in values:
            if column == baseline:
                continue
            common = sorted(set(seeds[column]) & set(seeds[baseline]))
            paired_seeds[column] = common
            paired[column] = {
                m: paired_difference(
                    _rows_of(values[column][m], seeds[column], common),
                    _rows_of(values[baseline][m], seeds[baseline], common),
                    reps=reps,
                )
                for m in (metrics if common else ())
            }
    return Comparison(score, estimates, baseline, improvement, paired, paired_seeds, reps)


def _rows_of(matrix, seeds: list, wanted: list) -> np.ndarray:
    """The rows of `matrix [S, T]` (row i from `seeds[i]`) of the `wanted` seeds, in order."""
    return np.asarray(matrix)[[list(seeds).index(s) for s in wanted]]
