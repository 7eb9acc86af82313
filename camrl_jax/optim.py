"""The optimiser step and the scan of `G` updates, written once for every agent (a leaf module).

- `opt_step(tx, params, opt_state, grads) -> (params, opt_state)`: one optax step, `tx.update`
  then `optax.apply_updates`;
- `gradient_step(tx, loss, params, opt_state, *args) -> (params, opt_state, value)`: the
  gradient of `loss(params, *args)` (`jax.value_and_grad`) and that step; `value` is the loss,
  or `(loss, aux)` with `has_aux`;
- `sampled_update(sample, update) -> one_step(state, key, *args)`: one update on a fresh batch,
  `k_sample, k_update = split(key)`, `update(state, sample(k_sample, *args), k_update)`;
- `scan_updates(one_step, state, key, num_updates, key_shape) -> (state, metrics)`: `G` of them
  in one `lax.scan` over `split(key, (G, *key_shape))`, the metrics averaged over the G steps;
- `stepped_state(state, tau, actor, critic, alpha)`: the end of a SAC-style step (stacked SAC,
  the shared-network baselines, Distral's task learners): new parameters and optimiser states,
  the Polyak target update, the step count.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

Params = Any


def opt_step(
    tx: optax.GradientTransformation, params: Params, opt_state: Any, grads: Params
) -> tuple[Params, Any]:
    """One optimiser step: `u, s' = tx.update(grads, opt_state, params)`, `params + u`.

    `grads` has the structure of `params`, or the per-task leaves `[T, ...]` a leading
    transform of `tx` combines (PCGrad). Returns `(new params, new opt_state)`."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def gradient_step(
    tx: optax.GradientTransformation,
    loss: Callable,
    params: Params,
    opt_state: Any,
    *args,
    has_aux: bool = False,
) -> tuple[Params, Any, Any]:
    """Minimise `loss(params, *args)` by one step: `(new params, new opt_state, value)`, `value`
    the scalar loss at `params` or, with `has_aux`, `(loss, aux)` as `loss` returns them."""
    value, grads = jax.value_and_grad(loss, has_aux=has_aux)(params, *args)
    return (*opt_step(tx, params, opt_state, grads), value)


def sampled_update(sample: Callable, update: Callable) -> Callable:
    """`one_step(state, key, *args) -> update(state, sample(k_sample, *args), k_update)` with
    `k_sample, k_update = jax.random.split(key)`: one update on a freshly sampled batch (`args`:
    what `sample` needs besides its key, e.g. one task's buffer under `jax.vmap`)."""

    def one_step(state, key: jax.Array, *args):
        k_sample, k_update = jax.random.split(key)
        return update(state, sample(k_sample, *args), k_update)

    return one_step


def scan_updates(
    one_step: Callable,
    state: Any,
    key: jax.Array,
    num_updates: int,
    key_shape: tuple[int, ...] = (),
) -> tuple[Any, Any]:
    """`num_updates` (G) steps `state, metrics = one_step(state, k)` in one `lax.scan`, `k` the
    rows of `jax.random.split(key, (G, *key_shape))` (`key_shape=(T,)`: one key per task).

    Returns the last state and the metrics' means over the G steps (leaves `[G, ...] -> [...]`),
    so a NaN or inf in any step shows in them."""
    keys = jax.random.split(key, (num_updates, *key_shape))
    state, metrics = jax.lax.scan(one_step, state, keys)
    return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)


def stepped_state(state: Any, tau: float, actor: tuple, critic: tuple, alpha: tuple | None = None):
    """`state` after one SAC-style gradient step: `actor`, `critic` and, with entropy tuning,
    `alpha` are `(new parameters, new optimiser state)` (of the actor, the twin critics and
    `log_alpha`); the target critics move by Polyak averaging, `tau Q + (1 - tau) Qbar`
    (`optax.incremental_update`), and `steps` by one."""
    (actor_params, actor_opt_state), (critic_params, critic_opt_state) = actor, critic
    changes = dict(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=optax.incremental_update(
            critic_params, state.target_critic_params, tau
        ),
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        steps=state.steps + 1,
    )
    if alpha is not None:
        changes.update(log_alpha=alpha[0], alpha_opt_state=alpha[1])
    return state.replace(**changes)
