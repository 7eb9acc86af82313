"""Shared (task-conditioned) networks of the one-network baselines, in the interface of
`camrl_jax.baselines` (see its docstring):

- actor `apply(params, obs [N, o], task [N] int32)` -> `(mean, log_std)`, each `[N, A]`
  (continuous, log-std clamped), or logits `[N, A]` (discrete);
- twin critic `apply(params, obs [N, o], action [N, A] | None, task [N])` -> `[2, N]`
  (continuous) or `[2, N, A]` (discrete, `action=None`).

`make_task_conditioned_networks` builds MT-SAC's (Yu et al. 2019, the Meta-World baseline):
the paper's MLP on `obs ++ one_hot(task)`, with one output layer shared by all tasks
(`ALGO=mtsac`, `pcgrad`) or one output head per task (`heads=True`, `ALGO=mhsac`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from camrl_jax.nets import encode


class SharedNetworks(NamedTuple):
    """A shared actor and twin critic (flax modules), captured by factories, never jitted."""

    actor: nn.Module
    critic: nn.Module


def twin(module_cls):
    """Two independent copies of a critic module as one: every parameter leaf gets a leading
    axis of 2, the output a leading axis of 2 (the same inputs go to both)."""
    return nn.vmap(
        module_cls,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=None,
        out_axes=0,
        axis_size=2,
    )


def select_head(out: jax.Array, task: jax.Array, num_tasks: int) -> jax.Array:
    """`out [N, T * D]` of all heads -> `[N, D]`, row `n` of head `task[n]`."""
    heads = out.reshape(*out.shape[:-1], num_tasks, -1)
    return jnp.take_along_axis(heads, task[..., None, None], axis=-2)[..., 0, :]


def split_gaussian(out: jax.Array, log_std_range: tuple[float, float]):
    """Actor output `[N, 2A]` -> `(mean, log_std)`, log-std clamped to `log_std_range`."""
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, *log_std_range)


class TaskConditionedMLP(nn.Module):
    """`(obs [N, o], task [N]) -> [N, out_dim]`: the MLP on `encode(obs) ++ one_hot(task)`
    (an `extra` input, a critic's action, is appended too), one output layer per task if
    `heads`."""

    hidden: Sequence[int]
    out_dim: int
    num_tasks: int
    heads: bool = False
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, task, extra=None):
        x = encode(obs, self.image_shape, self.prestrided)
        parts = [x, jax.nn.one_hot(task, self.num_tasks, dtype=x.dtype)]
        x = jnp.concatenate(parts + ([] if extra is None else [extra]), axis=-1)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        if not self.heads:
            return nn.Dense(self.out_dim)(x)
        return select_head(nn.Dense(self.out_dim * self.num_tasks)(x), task, self.num_tasks)


class TaskConditionedActor(nn.Module):
    """MT-SAC's actor (see the module docstring for the interface)."""

    hidden: Sequence[int]
    act_dim: int
    num_tasks: int
    discrete: bool = False
    heads: bool = False
    log_std_range: tuple[float, float] = (-20.0, 2.0)
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, task):
        out_dim = self.act_dim if self.discrete else 2 * self.act_dim
        image = (self.image_shape, self.prestrided)
        out = TaskConditionedMLP(self.hidden, out_dim, self.num_tasks, self.heads, *image)(
            obs, task
        )
        return out if self.discrete else split_gaussian(out, self.log_std_range)


class TaskConditionedQ(nn.Module):
    """One MT-SAC critic: `(obs, action, task) -> [N]`, or `(obs, None, task) -> [N, A]`."""

    hidden: Sequence[int]
    num_actions: int | None
    num_tasks: int
    heads: bool = False
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, action, task):
        out_dim = 1 if self.num_actions is None else self.num_actions
        image = (self.image_shape, self.prestrided)
        q = TaskConditionedMLP(self.hidden, out_dim, self.num_tasks, self.heads, *image)(
            obs, task, action
        )
        return q[..., 0] if self.num_actions is None else q


class TaskConditionedTwinCritic(nn.Module):
    """Two `TaskConditionedQ`: `[2, N]` or `[2, N, A]`."""

    hidden: Sequence[int]
    num_actions: int | None
    num_tasks: int
    heads: bool = False
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, action, task):
        image = (self.image_shape, self.prestrided)
        critic = twin(TaskConditionedQ)(
            self.hidden, self.num_actions, self.num_tasks, self.heads, *image
        )
        return critic(obs, action, task)


def make_task_conditioned_networks(
    act_dim: int,
    num_tasks: int,
    hidden: Sequence[int],
    log_std_range=(-20.0, 2.0),
    *,
    heads: bool = False,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
) -> SharedNetworks:
    """MT-SAC's networks (`heads`: MH-SAC's), the paper's hidden sizes, one-hot task input."""
    image = (None if image_shape is None else tuple(image_shape), prestrided)
    hidden = tuple(hidden)
    actor = TaskConditionedActor(
        hidden, act_dim, num_tasks, discrete, heads, tuple(log_std_range), *image
    )
    critic = TaskConditionedTwinCritic(
        hidden, act_dim if discrete else None, num_tasks, heads, *image
    )
    return SharedNetworks(actor, critic)
