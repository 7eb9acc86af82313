"""Networks of one task's agent (flax.linen): MLP torso, tanh-Gaussian actor, twin critic.

The paper's appendix architecture is an MLP 128-64-32-16 with ReLU and a linear head, for the
actor (`2|A|` outputs: mean and log-std) and for each critic (`obs ++ action` -> 1). Modules
describe a single task; the task axis is added by stacking parameters and `jax.vmap`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class MLP(nn.Module):
    """ReLU MLP with a linear output layer: `[..., in] -> [..., out_dim]`."""

    hidden: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out_dim)(x)


class GaussianActor(nn.Module):
    """Tanh-Gaussian policy head: `obs [..., obs_dim] -> (mean, log_std)`, each `[..., act_dim]`.

    `log_std` is clamped to `[log_std_min, log_std_max]` (SPEC section 1: [-20, 2]).
    """

    hidden: Sequence[int]
    act_dim: int
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.act_dim)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class TwinCritic(nn.Module):
    """Two independent Q networks: `(obs [..., o], act [..., a]) -> q [2, ...]`.

    Implemented with `nn.vmap`, so every critic leaf has a leading axis of 2 and the two
    networks run as one batched matmul per layer.
    """

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, act], axis=-1)
        twin = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        return twin(self.hidden, 1)(x)[..., 0]


class Networks(NamedTuple):
    """The modules of one agent; captured by factories, never passed through jit."""

    actor: GaussianActor
    critic: TwinCritic


def make_networks(act_dim: int, hidden: Sequence[int], log_std_range=(-20.0, 2.0)) -> Networks:
    """Build the actor and twin critic of the paper's architecture (default 128-64-32-16)."""
    hidden = tuple(hidden)
    lo, hi = log_std_range
    return Networks(GaussianActor(hidden, act_dim, lo, hi), TwinCritic(hidden))


def sample_tanh_gaussian(
    mean: jax.Array, log_std: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised tanh-Gaussian sample and its log-density.

    Shapes: `mean, log_std [..., A] -> action [..., A], log_prob [...]`. The log-density
    includes the tanh change of variables, written in the numerically stable form
    `log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`.
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    pre_tanh = mean + jnp.exp(log_std) * eps
    log_prob = jnp.sum(-0.5 * eps**2 - log_std - LOG_SQRT_2PI, axis=-1)
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.tanh(pre_tanh), log_prob - jnp.sum(log_det, axis=-1)
