"""PCGrad, "Gradient Surgery for Multi-Task Learning" (Yu et al. 2020), as an optax transform.

`pcgrad()` takes per-task gradients stacked `[T, ...]` (every leaf has a leading task axis) and
returns one combined gradient (leaves without the task axis). With all leaves flattened
together into `g_i [D]` (the paper's dot products are over the whole gradient), each task's
gradient is projected in turn (the paper's Algorithm 1):

    g_i' = g_i;  for j in a random order of the other tasks:
        if g_i' . g_j < 0:  g_i' -= (g_i' . g_j / ||g_j||^2) g_j

(always the ORIGINAL `g_j`), and the combined gradient is `mean_i g_i'` (or the sum). The
order is a fresh permutation per task and per step, drawn from a key carried in the state.
It chains in front of an optimiser initialised with the unstacked parameters:

    optax.chain(pcgrad(seed), optax.adam(lr)).init(params)

`task_orders` and `project_conflicting` are the two steps as pure functions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

REDUCTIONS = ("mean", "sum")


class PCGradState(NamedTuple):
    key: jax.Array  # typed PRNG key: the next step's task orders are drawn from it


def task_orders(key: jax.Array, num_tasks: int) -> jax.Array:
    """`[T, T-1]` int32: row `i` is a random permutation of the other tasks `{j != i}`, each
    row drawn with its own key (one split of `key` per task)."""
    others = jnp.arange(num_tasks - 1)[None, :]
    others = others + (others >= jnp.arange(num_tasks)[:, None])  # row i: 0..T-1 without i
    perms = jax.vmap(lambda k: jax.random.permutation(k, num_tasks - 1))(
        jax.random.split(key, num_tasks)
    )
    return jnp.take_along_axis(others, perms, axis=1).astype(jnp.int32)


def project_conflicting(flat_grads: jax.Array, orders: jax.Array) -> jax.Array:
    """The projected gradients `g_i'` `[T, D]` of `flat_grads [T, D]`, projecting task `i` onto
    the normal plane of each original `g_j` it conflicts with, `j` in the order `orders[i]`
    (`[T, T-1]`). A zero `g_j` never conflicts (its dot product is 0) and its squared norm is
    guarded, so no NaN appears. One task (`T - 1 = 0` others) is returned unchanged."""
    if orders.shape[1] == 0:
        return flat_grads
    sq_norms = jnp.sum(flat_grads**2, axis=-1)  # [T]
    safe_sq_norms = jnp.where(sq_norms > 0, sq_norms, 1.0)

    def project_one(g_i, order):
        def project_on(g, j):
            g_j = flat_grads[j]
            dot = jnp.dot(g, g_j)
            return g - jnp.where(dot < 0, dot / safe_sq_norms[j], 0.0) * g_j, None

        return jax.lax.scan(project_on, g_i, order)[0]

    return jax.vmap(project_one)(flat_grads, orders)


def pcgrad(seed: int = 0, reduction: str = "mean") -> optax.GradientTransformation:
    """PCGrad as an optax transform: `update(grads [T, ...], state) -> (combined grads, state)`
    (module docstring). `init` takes the unstacked parameters (it keeps only the key);
    `reduction` combines the projected gradients: `mean` (default) or `sum` over tasks."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"invalid reduction={reduction!r}; valid choices: {', '.join(REDUCTIONS)}")
    combine = jnp.mean if reduction == "mean" else jnp.sum

    def init(params):
        del params
        return PCGradState(key=jax.random.key(seed))

    def update(updates, state: PCGradState, params=None):
        del params
        num_tasks = jax.tree.leaves(updates)[0].shape[0]
        _, unravel = ravel_pytree(jax.tree.map(lambda g: g[0], updates))
        flat_grads = jax.vmap(lambda tree: ravel_pytree(tree)[0])(updates)  # [T, D]
        key, orders_key = jax.random.split(state.key)
        projected = project_conflicting(flat_grads, task_orders(orders_key, num_tasks))
        return unravel(combine(projected, axis=0)), PCGradState(key=key)

    return optax.GradientTransformation(init, update)
