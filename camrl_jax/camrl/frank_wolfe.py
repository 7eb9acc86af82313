"""Vanilla Frank–Wolfe on the nonnegative part of the l1-ball (SPEC section 5).

Solves the paper's Eq. 6, `min f(b) s.t. b >= 0, ||b||_1 <= radius`, for the transfer row
`b = b_t^o` of the candidate task, with `f` the composite objective of Eq. 15. The feasible set
`C = {b >= 0, sum(b) <= radius}` is the convex hull of `{0} ∪ {radius * e_j}`, so the linear
minimisation oracle picks a vertex and every iterate stays in `C` as a convex combination of
feasible points. The Frank–Wolfe gap `<grad f(b_k), b_k - s_k>` recorded at each iteration is
the convergence certificate of Eqs. 11–12 (it upper-bounds `f(b_k) - min_C f` for convex `f`).
The whole solve is one `lax.scan` inside one `jax.jit` (static `f` and `iters`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp

from camrl_jax.camrl.ranking import index_set
from camrl_jax.config import FW_STEPS

Objective = Callable[[jax.Array], jax.Array]


def l1_ball_lmo(
    grad: jax.Array, radius: jax.Array | float, mask: jax.Array | None = None
) -> jax.Array:
    """Linear minimisation oracle `argmin_{s in C} <grad, s>` over `C = {s >= 0, sum(s) <= r}`.

    The minimiser is a vertex of `C` (SPEC section 5, the inner max of Eq. 11): with
    `j* = argmin_{j in mask} grad_j` (ties -> lowest index), `s = radius * e_{j*}` if
    `grad_{j*} < 0`, else `s = 0`. Coordinates outside `mask` are never chosen and stay 0; an
    all-False mask gives `s = 0`. Shapes: `grad: [n]`, `radius`: scalar (may be traced),
    `mask: [n]` bool or None (all coordinates); returns `s: [n]` with the dtype of `grad`.
    """
    grad = jnp.asarray(grad)
    return _lmo(grad, jnp.asarray(radius, grad.dtype), index_set(grad, mask))


def _lmo(grad: jax.Array, radius: jax.Array, allowed: jax.Array) -> jax.Array:
    # Few primitives on purpose: with jit disabled every one is dispatched at each FW step.
    masked = jnp.where(allowed, grad, jnp.inf)
    j_star = jnp.argmin(masked)  # first occurrence: ties go to the lowest index
    pick = (jnp.arange(grad.shape[0]) == j_star) & (jnp.min(masked) < 0)
    return jnp.where(pick, radius, jnp.zeros_like(grad))


def _solve(
    f: Objective,
    b0: jax.Array,
    radius: jax.Array | float,
    iters: int,
    mask: jax.Array | None,
    step_rule: str = "classic",
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The shared Frank–Wolfe loop: returns `(b_iters, gaps [iters], values [iters])`.
    `step_rule`: `classic`, `gamma_k = 2 / (k + 2)` (SPEC section 5: `gamma_0 = 1`, the first
    step jumps to a vertex), or `warm`, `gamma_k = 2 / (k + 3)` (the warm start counted as the
    first iterate, so it keeps a third of the weight after the first step)."""
    if step_rule not in FW_STEPS:
        valid = ", ".join(FW_STEPS)
        raise ValueError(f"unknown Frank-Wolfe step rule {step_rule!r}; valid choices: {valid}")
    first = 2.0 if step_rule == "classic" else 3.0
    b0 = jnp.asarray(b0)
    chex.assert_type(b0, float)
    allowed = index_set(b0, mask)
    b0 = jnp.where(allowed, b0, jnp.zeros_like(b0))
    radius = jnp.asarray(radius, b0.dtype)
    value_and_grad = jax.value_and_grad(f)

    def step(carry, _):
        b, k = carry
        value, g = value_and_grad(b)
        s = _lmo(g, radius, allowed)
        gap = jnp.sum(g * (b - s))  # b - s is 0 outside the mask
        gamma = 2.0 / (k + first)
        return (b + gamma * (s - b), k + 1.0), (gap, value)

    # k lives in the carry, not in `xs`: with jit disabled, slicing `xs` compiles once per step.
    (b, _), (gaps, values) = jax.lax.scan(step, (b0, jnp.zeros((), b0.dtype)), None, iters)
    return b, gaps, values


@functools.partial(jax.jit, static_argnames=("f", "iters", "step_rule"))
def frank_wolfe_trace(
    f: Objective,
    b0: jax.Array,
    radius: jax.Array | float = 0.05,
    iters: int = 10,
    mask: jax.Array | None = None,
    step_rule: str = "classic",
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Frank–Wolfe on Eq. 6 that also records the objective: `(b, gaps, values)`.

    Same iteration as `frank_wolfe`; additionally `values[k] = f(b_k)` for `k = 0..iters-1`
    (the iterate before step `k`, as in the paper's appendix convergence figure), computed in
    the same `value_and_grad` call as the gradient; `step_rule` as `_solve` (the option
    `camrl.fw_step`). Shapes: `b0: [n]`, `mask: [n]` or None; returns `b: [n]`, `gaps:
    [iters]`, `values: [iters]`.
    """
    return _solve(f, b0, radius, iters, mask, step_rule)


@functools.partial(jax.jit, static_argnames=("f", "iters"))
def frank_wolfe(
    f: Objective,
    b0: jax.Array,
    radius: jax.Array | float = 0.05,
    iters: int = 10,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Minimise a scalar `f(b)` over `C = {b >= 0, sum(b) <= radius}` (Eq. 6) by vanilla FW.

    Warm-started from a feasible `b0`; coordinates outside `mask` are set to 0 and stay 0.
    For `k = 0..iters-1`: `g = grad f(b_k)`, `s = l1_ball_lmo(g)`, `gaps[k] = <g, b_k - s>`,
    `b_{k+1} = b_k + gamma_k (s - b_k)` with the classical `gamma_k = 2 / (k + 2)`. Since
    `gamma_0 = 1`, the first step jumps to the vertex `s_0`: the warm start only matters through
    the gradient at `b0` (the SPEC's schedule, kept on purpose). `f` must be hashable (it is a
    static argument: pass a stable function, or call this inside your own `jit`, where closures
    over traced data do not retrace); `radius` may be traced. Shapes: `b0: [n]` float,
    `mask: [n]` bool or None; returns `b_iters: [n]` and `gaps: [iters]`.
    """
    b, gaps, _ = _solve(f, b0, radius, iters, mask)
    return b, gaps
