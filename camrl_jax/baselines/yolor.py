"""YOLOR-SAC: one shared SAC network plus YOLOR's implicit knowledge (Wang et al. 2021, "You
Only Learn One Representation"), in the interface of `camrl_jax.baselines.networks` (actor
`(obs, task)`, twin critic `(obs, action | None, task)`).

The CAMRL paper names the baseline and gives no details; this is our reading. Every network is
the paper's MLP (default 128-64-32-16, ReLU) on `encode(obs)` (a continuous critic appends the
action), with no one-hot task input: the task enters only through two learned implicit
vectors per task, YOLOR's "addition" and "multiplication" implicit representations, selected
by the task id:

    h = relu-MLP(x)                          (last hidden layer, [N, H])
    out = (Dense(h + z_add[task])) * z_mul[task]

`z_add [T, H]` (initialised 0) is added to the last hidden features before the output layer
(YOLOR adds implicit vectors to the features its heads read), `z_mul [T, out]` (initialised 1)
scales the outputs (YOLOR multiplies its head outputs). At initialisation every task gets the
same network, the plain shared MLP. The Gaussian actor's outputs are the pre-activation mean
and log-std (`[N, 2A]`), so `z_mul` scales both, before the log-std clamp; the discrete actor
scales the logits, the critics the Q values (`[N]` or `[N, A]`). Each critic of the twin has
its own implicit vectors. Parameters: the MLP's plus `T (H + out)` (MT10, 10 tasks, 4-dim
actions: 16,120 + 10 (16 + 8) = 16,360 for the actor).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from camrl_jax.baselines.networks import SharedNetworks, split_gaussian, twin
from camrl_jax.nets import encode


class ImplicitMLP(nn.Module):
    """`(x [N, in], task [N]) -> [N, out_dim]`: `(Dense(h + z_add[task])) * z_mul[task]`, `h`
    the ReLU MLP's last hidden layer (parameters `Dense_i`, `head`, `implicit_add [T, H]`,
    `implicit_mul [T, out_dim]`)."""

    hidden: Sequence[int]
    out_dim: int
    num_tasks: int

    @nn.compact
    def __call__(self, x: jax.Array, task: jax.Array) -> jax.Array:
        assert len(self.hidden) >= 1, "the additive implicit vector needs a hidden layer"
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        shape = (self.num_tasks, self.hidden[-1])
        implicit_add = self.param("implicit_add", nn.initializers.zeros_init(), shape)
        shape = (self.num_tasks, self.out_dim)
        implicit_mul = self.param("implicit_mul", nn.initializers.ones_init(), shape)
        return nn.Dense(self.out_dim, name="head")(x + implicit_add[task]) * implicit_mul[task]


class YOLORActor(nn.Module):
    """YOLOR-SAC actor: `(obs, task)` -> `(mean, log_std)` (each `[N, A]`, log-std clamped
    after the multiplicative vector) or logits `[N, A]`."""

    hidden: Sequence[int]
    act_dim: int
    num_tasks: int
    discrete: bool = False
    log_std_range: tuple[float, float] = (-20.0, 2.0)
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, task):
        out_dim = self.act_dim if self.discrete else 2 * self.act_dim
        x = encode(obs, self.image_shape, self.prestrided)
        out = ImplicitMLP(self.hidden, out_dim, self.num_tasks)(x, task)
        return out if self.discrete else split_gaussian(out, self.log_std_range)


class YOLORQ(nn.Module):
    """One YOLOR-SAC critic: `(obs, action, task) -> [N]` or `(obs, None, task) -> [N, A]`."""

    hidden: Sequence[int]
    num_actions: int | None
    num_tasks: int
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, action, task):
        x = encode(obs, self.image_shape, self.prestrided)
        if action is not None:
            x = jnp.concatenate([x, action], axis=-1)
        out_dim = 1 if self.num_actions is None else self.num_actions
        q = ImplicitMLP(self.hidden, out_dim, self.num_tasks)(x, task)
        return q[..., 0] if self.num_actions is None else q


class YOLORTwinCritic(nn.Module):
    """Two independent `YOLORQ` (own MLPs and implicit vectors): `[2, N]` or `[2, N, A]`."""

    hidden: Sequence[int]
    num_actions: int | None
    num_tasks: int
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs, action, task):
        image = (self.image_shape, self.prestrided)
        critic = twin(YOLORQ)(self.hidden, self.num_actions, self.num_tasks, *image)
        return critic(obs, action, task)


def make_yolor_networks(
    act_dim: int,
    num_tasks: int,
    hidden: Sequence[int],
    log_std_range=(-20.0, 2.0),
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
) -> SharedNetworks:
    """YOLOR-SAC's actor and twin critic: the paper's MLP, task-specific implicit vectors."""
    hidden = tuple(hidden)
    image = (None if image_shape is None else tuple(image_shape), prestrided)
    actor = YOLORActor(hidden, act_dim, num_tasks, discrete, tuple(log_std_range), *image)
    critic = YOLORTwinCritic(hidden, act_dim if discrete else None, num_tasks, *image)
    return SharedNetworks(actor, critic)
