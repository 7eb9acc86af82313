"""Differentiable and exact descending ranks over an index set (SPEC section 4).

The CAMRL objective (Eq. 15) compares target ranks (of mutual-evaluation scores, task losses,
similarities) with a smooth rank of the transfer row `b`. The smooth rank is the paper's
tanh ranking function `y'` of Sec. 3.3 ("Loss Modification", the unnumbered formula under
Expectation 1, reused as `y''` in Eq. 15), minus the constant 1/2 of its `s = j` term
(SPEC decision). Every function takes `[n]` vectors and an optional `[n]` boolean mask that
selects the index set `S`; entries outside `S` get rank 0. Everything is `jit`/`vmap`-safe.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def sigma_d(x: jax.Array, d: jax.Array | float) -> jax.Array:
    """The smooth step `sigma_d(x) = 0.5 * tanh(d * x) + 0.5` of the tanh ranking function.

    This is the summand of the paper's `y'` (Sec. 3.3, used in Eq. 15): it tends to the
    Heaviside step as `d -> inf` (with value 1/2 at 0) and is the constant 1/2 at `d = 0`.
    Shapes: `x` any shape, `d` a scalar (may be traced); returns the shape of `x`.
    """
    return 0.5 * jnp.tanh(d * x) + 0.5


def index_set(values: jax.Array, mask: jax.Array | None) -> jax.Array:
    """The boolean index set `[n]` of a 1-D `values`: `mask`, or every entry if None."""
    chex.assert_rank(values, 1)
    if mask is None:
        return jnp.ones(values.shape, bool)
    chex.assert_shape(mask, values.shape)
    return jnp.asarray(mask, bool)


def _pair_mask(in_set: jax.Array) -> jax.Array:
    # [j, s]: both in S and s != j.
    off_diagonal = ~jnp.eye(in_set.shape[0], dtype=bool)
    return in_set[:, None] & in_set[None, :] & off_diagonal


def soft_rank(values: jax.Array, d: jax.Array | float, mask: jax.Array | None = None) -> jax.Array:
    """Differentiable descending rank `y_j = 1 + sum_{s in S, s != j} sigma_d(v_s - v_j)`.

    The tanh ranking function of Sec. 3.3 (the paper's `y'`/`y''` in Eq. 15) without the
    paper's `s = j` term, so that for large `d` and distinct values it equals the exact
    descending rank (largest value -> 1); a tie contributes 1/2 to each side, and `d = 0`
    gives the constant `1 + (|S| - 1) / 2`. Entries outside `S` (mask False) get 0 and
    receive zero gradient, even when they hold NaN or inf. Shapes: `values: [n]`, `d`: scalar
    (may be traced), `mask: [n]` bool or None (all of `[n]`); returns `[n]`.
    """
    values = jnp.asarray(values)
    in_set = index_set(values, mask)
    # Clean excluded entries first so that NaN/inf there cannot reach the gradient.
    v = jnp.where(in_set, values, jnp.zeros_like(values))
    steps = sigma_d(v[None, :] - v[:, None], d)  # [j, s]
    y = 1.0 + jnp.sum(jnp.where(_pair_mask(in_set), steps, 0.0), axis=1)
    return jnp.where(in_set, y, 0.0)


def hard_rank(values: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Exact descending rank with ties and missing entries, the `d -> inf` limit of `soft_rank`.

    The index set `S` holds the entries with mask True (or all, if None) that are not NaN
    (NaN = not measured). For `j in S`: `1 + #{s in S: v_s > v_j} + 0.5 #{s in S, s != j:
    v_s == v_j}`, i.e. the target ranks `j`, `rank^(1)_j`, `rank^(2)_j` of Eq. 15 (1 = largest),
    with tied entries sharing the average rank. Entries outside `S` get 0. Not differentiable
    (piecewise constant). Shapes: `values: [n]`, `mask: [n]` bool or None; returns `[n]`
    (the float dtype of `values`, float32 for integer input).
    """
    values = jnp.asarray(values)
    dtype = values.dtype if jnp.issubdtype(values.dtype, jnp.floating) else jnp.float32
    values = values.astype(dtype)
    in_set = index_set(values, mask) & ~jnp.isnan(values)
    v = jnp.where(in_set, values, jnp.zeros_like(values))  # NaN never reaches a comparison
    pairs = _pair_mask(in_set)
    above = jnp.sum(pairs & (v[None, :] > v[:, None]), axis=1)
    tied = jnp.sum(pairs & (v[None, :] == v[:, None]), axis=1)
    rank = 1.0 + above.astype(dtype) + 0.5 * tied.astype(dtype)
    return jnp.where(in_set, rank, jnp.zeros_like(rank))
