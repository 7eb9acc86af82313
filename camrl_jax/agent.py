"""The multi-task learner interface the training loop drives.

An `Agent` is a bundle of pure functions over one state pytree that holds all T tasks:

- `init(key, num_tasks, action_mask [T, A] | None) -> state`;
- `act(state, obs [T, o], keys [T]) -> actions [T, ...]` (stochastic, for exploration);
- `act_deterministic(state, obs [T, o]) -> actions [T, ...]` (evaluation);
- `make_update(batch_size, num_updates) -> update(state, replay, key) -> (state, metrics)`:
  `num_updates` (G) gradient steps, sampling `batch_size` transitions per task from the replay
  buffer; metrics are `{name: [T]}`, means over the G steps;
- `shard(state, mesh) -> state`: its placement on the task mesh (stacked `[T, ...]` states are
  split over it, shared networks are replicated);
- `acting_view(state) -> state`: the state with only what `act` and `act_deterministic` read
  (the other fields None): what the loop copies to the acting device after each update;
- `diagnostics(state, obs [T, M, o]) -> {name: [T]}` or None: per-task network health, recorded
  every epoch (`camrl_jax.sac.sac_agent`: `actor_sq_norm`, `actor_dead_units`).

`camrl_jax.sac.sac_agent` (T independent SAC agents) and the baselines of
`camrl_jax.baselines` implement it; `camrl_jax.algorithms` says which one each `ALGO` uses.
`ALGO=ac` is on-policy and has its own rollout interface (`camrl_jax.baselines.ac.AC`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from camrl_jax.sharding import shard_tasks


class Agent(NamedTuple):
    """A multi-task learner: pure functions over one state of all T tasks (module docstring)."""

    init: Callable
    act: Callable
    act_deterministic: Callable
    make_update: Callable
    shard: Callable = shard_tasks
    acting_view: Callable = lambda state: state
    diagnostics: Callable | None = None


def keep_fields(*names: str) -> Callable:
    """An `acting_view` for a flax-struct state: the fields `names` kept, every other one None."""

    def view(state):
        return state.replace(
            **{f.name: None for f in dataclasses.fields(state) if f.name not in names}
        )

    return view


POLICY_FIELDS = ("actor_params", "action_mask")  # what a SAC-style policy acts with


def actor_sq_norms(stacked_params) -> jax.Array:
    """`[T]`: the squared norm of each task's parameters, leaves `[T, ...]`."""
    leaves = jax.tree.leaves(stacked_params)
    return sum(jnp.sum(jnp.square(x).reshape(x.shape[0], -1), axis=1) for x in leaves)
