"""The mode indicator `I_mul` that switches CAMRL between parallel and curriculum epochs.

The paper defines `I_mul = ((i) + (ii) + (iii)) / 3` in prose (section 3.1, "Overview"; no
equation number) and uses it in Algorithm 1, lines 8-10; SPEC section 3 makes it precise.
Each task's per-epoch mean policy loss and mean episode return are kept as fixed-shape
running statistics `[T]` (expanding window), so the indicator is pure, jittable and never
recompiles as epochs pass. Tasks that produce no value in an epoch (masked out, or NaN) leave
their history unchanged and are left out of that epoch's terms (ii) and (iii).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from camrl_jax.camrl.stats import RunningStats, init_stats, update_stats, zscore


class IndicatorState(NamedTuple):
    """Histories behind `I_mul`: every field has shape `[T]`.

    `loss_fresh` / `return_fresh` mark the tasks that recorded a value at the latest
    `update_indicator` call, i.e. the tasks that take part in this epoch's terms.
    """

    loss: RunningStats  # [T] per-epoch mean policy loss of each task
    ret: RunningStats  # [T] per-epoch mean episode return of each task
    loss_fresh: jax.Array  # [T] bool
    return_fresh: jax.Array  # [T] bool


def init_indicator(num_tasks: int) -> IndicatorState:
    """Empty histories for `num_tasks` tasks."""
    none = jnp.zeros((num_tasks,), bool)
    return IndicatorState(init_stats((num_tasks,)), init_stats((num_tasks,)), none, none)


def update_indicator(
    state: IndicatorState,
    policy_loss: jax.Array,
    episode_return: jax.Array,
    where: jax.Array | None = None,
) -> IndicatorState:
    """Record one epoch: `policy_loss [T]`, `episode_return [T]`, optional `where [T]` (bool).

    A task records a value only where `where` holds and the value is finite; loss and return
    are masked independently (a task may have a finite loss but no finished episode).
    """
    policy_loss = jnp.asarray(policy_loss, jnp.float32)
    episode_return = jnp.asarray(episode_return, jnp.float32)
    chex.assert_equal_shape([state.loss.mean, policy_loss, episode_return])
    where = jnp.ones(policy_loss.shape, bool) if where is None else jnp.asarray(where, bool)
    loss_ok = where & jnp.isfinite(policy_loss)
    return_ok = where & jnp.isfinite(episode_return)
    return IndicatorState(
        loss=update_stats(state.loss, policy_loss, loss_ok),
        ret=update_stats(state.ret, episode_return, return_ok),
        loss_fresh=loss_ok,
        return_fresh=return_ok,
    )


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `x [T]` over `mask [T]`; 0 when the mask is empty."""
    total = jnp.sum(jnp.where(mask, x, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1)


def indicator_terms(
    state: IndicatorState,
    epoch: jax.Array | int,
    policy_loss: jax.Array,
    episode_return: jax.Array,
    a: float = 1000.0,
    b: float = 1.0 / 40.0,
    c: float = 2.0,
) -> tuple[jax.Array, tuple[jax.Array, jax.Array, jax.Array]]:
    """`I_mul` and its three terms (scalars) for epoch `epoch` (n, from 0); SPEC section 3.

    `state` must already include this epoch's `policy_loss [T]` and `episode_return [T]`
    (expanding window, current epoch included); only tasks fresh in `state` and finite here
    take part. `term_i = exp(-n / a)`; `term_ii = exp(-b * L_nor)` with `L_nor` the mean over
    tasks of the z-scored loss (z = 0 for a task with < 2 values); `term_iii` = fraction of
    tasks whose z-scored return is **strictly** outside `[R_nor - c std_nor, R_nor + c std_nor]`
    (mean and population std across tasks), so exactly equal z values (std_nor = 0) give 0. With
    population std no value lies more than `sqrt(T-1)` stds from the mean, so at `c = 2`
    term_iii is 0 for `T <= 5`. `I_mul = (term_i + term_ii + term_iii) / 3` may exceed 1.
    Switches (SPEC section 3): `a = inf -> term_i = 0`, `b = inf -> term_ii = 0`,
    `c = 0 -> term_iii = 0`; `a, b, c` may be Python floats or traced scalars. Pass `epoch`
    always as the same kind (e.g. `jnp.int32`): a Python int is weakly typed and compiles apart.
    """
    policy_loss = jnp.asarray(policy_loss, jnp.float32)
    episode_return = jnp.asarray(episode_return, jnp.float32)
    chex.assert_equal_shape([state.loss.mean, policy_loss, episode_return])
    n = jnp.asarray(epoch, jnp.float32)
    a, b, c = (jnp.asarray(v, jnp.float32) for v in (a, b, c))

    # exp(-n / inf) would be 1: the ablation convention switches the term off explicitly.
    term_i = jnp.where(jnp.isinf(a), 0.0, jnp.exp(-n / a))

    loss_ok = state.loss_fresh & jnp.isfinite(policy_loss)
    z_loss = zscore(state.loss, jnp.where(loss_ok, policy_loss, 0.0))
    l_nor = _masked_mean(z_loss, loss_ok)
    # inf * 0 = NaN: feed a finite b into the unused branch (keeps gradients NaN-free too).
    b_safe = jnp.where(jnp.isinf(b), 0.0, b)
    term_ii = jnp.where(jnp.isinf(b), 0.0, jnp.exp(-b_safe * l_nor))

    return_ok = state.return_fresh & jnp.isfinite(episode_return)
    z_ret = zscore(state.ret, jnp.where(return_ok, episode_return, 0.0))
    r_nor = _masked_mean(z_ret, return_ok)
    std_nor = jnp.sqrt(_masked_mean(jnp.square(z_ret - r_nor), return_ok))
    # Exactly equal z (std_nor = 0 up to rounding in r_nor) must give 0 for any c: test the
    # spread itself rather than trust `|z - r_nor| > c * std_nor` on rounding residue.
    spread = jnp.max(jnp.where(return_ok, z_ret, -jnp.inf)) - jnp.min(
        jnp.where(return_ok, z_ret, jnp.inf)
    )
    outside = return_ok & (jnp.abs(z_ret - r_nor) > c * std_nor) & (spread > 0)
    fraction = jnp.sum(outside) / jnp.maximum(jnp.sum(return_ok), 1)
    term_iii = jnp.where(c == 0, 0.0, fraction)

    i_mul = (term_i + term_ii + term_iii) / 3.0
    return i_mul, (term_i, term_ii, term_iii)


def choose_mode(i_mul: jax.Array, u: jax.Array) -> jax.Array:
    """True = curriculum (AMTL) epoch, False = parallel: `u < I_mul` with `u ~ U[0, 1]`.

    SPEC section 2 follows the paper's text ("If u is smaller than I_mul, then the
    curriculum-based AMTL training mode will be temporarily adopted") and its remark that
    `I_mul > 1` makes curriculum certain; the paper's Algorithm 1 (lines 8-10) has the two
    branches swapped. Broadcasts: `i_mul`, `u` scalars or arrays of one shape -> bool.
    """
    return jnp.asarray(u) < jnp.asarray(i_mul)
