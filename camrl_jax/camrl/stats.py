"""Running statistics as fixed-shape pytrees: every CAMRL "history" is one of these.

A `RunningStats` holds Welford's `(count, mean, m2)` for an array of independent scalar
streams of any shape (`[T]` per task, `[K]` per objective term). Updating never grows memory
and never changes shapes, so a jitted step that updates a history compiles once. Standard
deviations are **population** (`ddof=0`, `sqrt(m2 / count)`): the histories are the whole
population CAMRL normalises against, not a sample, and `ddof=0` is what `np.std` gives by
default. Used by the mode indicator `I_mul` (SPEC section 3) and by the Kendall uncertainty
weights of Eq. 15 (SPEC section 4, paper section 3.4).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

ZSCORE_EPS = 1e-5  # SPEC section 3: z = (x - mean) / (std + 1e-5)


class RunningStats(NamedTuple):
    """Welford accumulators, one independent stream per entry; all fields share one shape `[...]`.

    `count` is float32 (exact up to 2**24 records) so that divisions need no casts.
    """

    count: jax.Array  # [...] float32: number of values recorded
    mean: jax.Array  # [...] float32: running mean (0 while count == 0)
    m2: jax.Array  # [...] float32: running sum of squared deviations from the mean


def init_stats(shape: int | tuple[int, ...]) -> RunningStats:
    """Empty statistics for streams of shape `shape` (e.g. `(T,)` or `(K,)`): all fields 0."""
    zeros = jnp.zeros(shape, jnp.float32)
    return RunningStats(count=zeros, mean=zeros, m2=zeros)


def update_stats(stats: RunningStats, x: jax.Array, where: jax.Array | None = None) -> RunningStats:
    """Record one new value per entry with Welford's update; `x`, `where`: `[...]` like `stats`.

    `where` (bool) selects the entries that record `x`; the others are returned unchanged
    (only some tasks produce a value in a given epoch). Unselected entries of `x` may be NaN:
    they never enter the arithmetic. NaNs in selected entries are recorded as given — callers
    that want "NaN = no value" fold `jnp.isfinite(x)` into `where`.
    """
    x = jnp.asarray(x, jnp.float32)
    chex.assert_equal_shape([stats.mean, x])
    where = jnp.ones(x.shape, bool) if where is None else jnp.asarray(where, bool)
    chex.assert_equal_shape([stats.mean, where])
    x = jnp.where(where, x, stats.mean)
    count = stats.count + 1.0
    delta = x - stats.mean
    mean = stats.mean + delta / count
    m2 = stats.m2 + delta * (x - mean)
    return RunningStats(
        count=jnp.where(where, count, stats.count),
        mean=jnp.where(where, mean, stats.mean),
        m2=jnp.where(where, m2, stats.m2),
    )


def stats_std(stats: RunningStats) -> jax.Array:
    """Population standard deviation `[...]`: `sqrt(m2 / count)` (ddof=0), 0 where count < 2."""
    var = jnp.maximum(stats.m2, 0.0) / jnp.maximum(stats.count, 1.0)
    return jnp.where(stats.count >= 2, jnp.sqrt(var), 0.0)


def zscore(stats: RunningStats, x: jax.Array) -> jax.Array:
    """`(x - mean) / (std + 1e-5)` `[...]` against a history that **already includes** `x`.

    Expanding window with the current value included (SPEC section 3); 0 where fewer than two
    values have been recorded. A history of identical values gives `0 / 1e-5 = 0`.
    """
    x = jnp.asarray(x, jnp.float32)
    chex.assert_equal_shape([stats.mean, x])
    z = (x - stats.mean) / (stats_std(stats) + ZSCORE_EPS)
    return jnp.where(stats.count >= 2, z, 0.0)


def kendall_weights(term_stats: RunningStats, eps: float = 0.01) -> jax.Array:
    """Uncertainty weights `lambdas [K]` for the `K` terms of Eq. 15 (Kendall et al.).

    Paper section 3.4 / SPEC section 4: `lambda0 = 1 / (2 sigma0^2 + eps)` and
    `lambda_k = 1 / (4 sigma_k^2 + eps)` for `k >= 1`, with `sigma_k` the population std
    (ddof=0) of term `k`'s recorded values, `term_stats` of shape `[K]`. Per term, with fewer
    than two records, or records without spread (`sigma_k = 0`: e.g. `term1` whenever no other
    task is untrained, always for `T = 1`), the fallback applies: `lambda0 = 1`, `lambda_k = 0.01`
    (`1 / eps` would make Omega's parameter terms a weight decay of strength `kappa / eps`).
    """
    chex.assert_rank(term_stats.mean, 1)
    num_terms = term_stats.mean.shape[0]
    first = jnp.arange(num_terms) == 0
    scale = jnp.where(first, 2.0, 4.0)
    fallback = jnp.where(first, 1.0, 0.01)
    sigma = stats_std(term_stats)
    lambdas = 1.0 / (scale * jnp.square(sigma) + eps)
    measured = (term_stats.count >= 2) & (sigma > 0.0)
    return jnp.where(measured, lambdas, fallback).astype(jnp.float32)
