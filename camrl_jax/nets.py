"""Networks of one task's agent (flax.linen): MLP and conv torsos, actor heads, twin critic.

The paper's appendix architecture is an MLP 128-64-32-16 with ReLU and a linear head, for the
actor (`2|A|` outputs: mean and log-std) and for each critic (`obs ++ action` -> 1). Discrete
suites (SPEC section 1) use a categorical actor (`|A|` logits) and critics that output
`Q(s, .)` over all actions. Visual observations (Atari) first pass the paper's two small
convolutions (`ConvTorso`). Modules describe a single task; the task axis is added by stacking
parameters and `jax.vmap`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from camrl_jax.conv_layout import CONV_LAYERS, first_conv_pixels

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


class BlockConv(nn.Module):
    """A convolution whose stride equals its kernel (no padding, one output channel): the
    image is cut into non-overlapping `kernel` blocks (a trailing remainder is dropped, as a
    VALID convolution drops it) and each block is one dot product. `[N, H, W, C] ->
    [N, H // kh, W // kw, 1]`; parameters as `nn.Conv(1, kernel)`'s (`kernel [kh, kw, C, 1]`,
    `bias [1]`). Written as a reshape and an einsum because XLA's CPU convolution of so tiny a
    filter, batched over stacked tasks, ran about 50 ms per update."""

    kernel_size: tuple[int, int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        (kh, kw), (n, h, w, c) = self.kernel_size, x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (kh, kw, c, 1))
        bias = self.param("bias", nn.initializers.zeros_init(), (1,))
        blocks = x[:, : h // kh * kh, : w // kw * kw].reshape(n, h // kh, kh, w // kw, kw, c)
        return jnp.einsum("nhiwjc,ijco->nhwo", blocks, kernel) + bias


class ConvTorso(nn.Module):
    """The paper's visual torso (SPEC section 1): flat uint8 frames `[..., H*W*C]` ->
    features `[..., h*w]`.

    Frames are reshaped to `image_shape` (H, W, C) and scaled to [0, 1]; then a conv 3->1
    channels, kernel (3, 4), stride (12, 16), ReLU, and a conv 1->1, kernel (3, 4), stride
    (3, 4), both without padding, then flattened. On 210x160x3 Atari frames that gives 18x10
    and then 6x2, so 12 features enter the MLP. The paper names no activations; there is none
    after the second conv, because the MLP's first layer follows and a ReLU on so few
    single-channel features could switch the whole torso off.

    The first conv reads only `first_conv_pixels`; it is computed by gathering them (or takes
    them already gathered, `prestrided`) and a `BlockConv`, the second conv is a `BlockConv`.
    """

    image_shape: tuple[int, int, int]
    prestrided: bool = False  # frames already reduced to `first_conv_pixels`

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        batch = obs.shape[:-1]
        x = obs.reshape(-1, *self.image_shape)
        if not self.prestrided:
            rows, cols = first_conv_pixels(self.image_shape)
            x = x[:, rows][:, :, cols]
        x = x.astype(jnp.float32) / 255.0
        (k1, _), (k2, s2) = CONV_LAYERS
        assert tuple(k2) == tuple(s2), "BlockConv needs stride == kernel"
        x = nn.relu(BlockConv(k1)(x))
        x = BlockConv(k2)(x)
        return x.reshape(*batch, -1)


def encode(obs: jax.Array, image_shape, prestrided: bool = False) -> jax.Array:
    """Inside a compact module: the conv torso for image observations, else `obs` as float."""
    if image_shape is None:
        return obs.astype(jnp.float32)
    return ConvTorso(image_shape, prestrided)(obs)


class QNetwork(nn.Module):
    """One critic: `(obs, act) -> [..., 1]` (continuous) or `obs -> [..., num_actions]`."""

    hidden: Sequence[int]
    out_dim: int
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array | None = None) -> jax.Array:
        x = encode(obs, self.image_shape, self.prestrided)
        if act is not None:
            x = jnp.concatenate([x, act], axis=-1)
        return MLP(self.hidden, self.out_dim)(x)


class GaussianActor(nn.Module):
    """Tanh-Gaussian policy head: `obs [..., obs_dim] -> (mean, log_std)`, each `[..., act_dim]`.

    `log_std` is clamped to `[log_std_min, log_std_max]` (SPEC section 1: [-20, 2]).
    """

    hidden: Sequence[int]
    act_dim: int
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = encode(obs, self.image_shape, self.prestrided)
        out = MLP(self.hidden, 2 * self.act_dim)(x)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class CategoricalActor(nn.Module):
    """Categorical policy head of discrete SAC: `obs [..., obs_dim] -> logits [..., act_dim]`
    (unmasked; `masked_log_softmax` applies a task's action mask)."""

    hidden: Sequence[int]
    act_dim: int
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, self.act_dim)(encode(obs, self.image_shape, self.prestrided))


class TwinCritic(nn.Module):
    """Two independent Q networks. Continuous: `(obs [..., o], act [..., a]) -> q [2, ...]`;
    discrete (`num_actions` set): `(obs [..., o], None) -> q [2, ..., num_actions]`.

    Implemented with `nn.vmap`, so every critic leaf has a leading axis of 2 and the two
    networks run as one batched matmul per layer.
    """

    hidden: Sequence[int]
    num_actions: int | None = None
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array | None = None) -> jax.Array:
        twin = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        image = (self.image_shape, self.prestrided)
        if self.num_actions is not None:
            return twin(self.hidden, self.num_actions, *image)(obs)
        return twin(self.hidden, 1, *image)(obs, act)[..., 0]


class Networks(NamedTuple):
    """The modules of one agent; captured by factories, never passed through jit."""

    actor: GaussianActor | CategoricalActor
    critic: TwinCritic


def make_networks(
    act_dim: int,
    hidden: Sequence[int],
    log_std_range=(-20.0, 2.0),
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
) -> Networks:
    """Build the actor and twin critic of the paper's architecture (default 128-64-32-16):
    tanh-Gaussian or categorical (`discrete`), with the conv torso if `image_shape` is set
    (`prestrided`: the frames hold only `first_conv_pixels`)."""
    hidden = tuple(hidden)
    image = (None if image_shape is None else tuple(image_shape), prestrided)
    if discrete:
        return Networks(
            CategoricalActor(hidden, act_dim, *image), TwinCritic(hidden, act_dim, *image)
        )
    lo, hi = log_std_range
    return Networks(
        GaussianActor(hidden, act_dim, lo, hi, *image), TwinCritic(hidden, None, *image)
    )


def masked_log_softmax(logits: jax.Array, mask: jax.Array) -> jax.Array:
    """`log pi(. | s)` over the valid actions: `logits [..., A], mask [A] bool -> [..., A]`.

    Masked actions get log-probability -1e9 (probability exactly 0 in float32), which keeps
    `pi * log pi` finite (0 * -1e9 = 0) where -inf would give NaN.
    """
    return jax.nn.log_softmax(jnp.where(mask, logits, -1e9), axis=-1)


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


def tanh_gaussian_log_prob(
    mean: jax.Array, log_std: jax.Array, action: jax.Array, bound: float = 1.0 - 1e-6
) -> jax.Array:
    """Log-density of a given squashed action under `tanh(N(mean, exp(log_std)^2))`.

    Shapes: `mean, log_std, action [..., A] -> log_prob [...]`. The pre-tanh value is
    `atanh(clip(action, -bound, bound))`, so actions on the bounds (float32 `tanh` saturates
    to exactly 1) stay finite; the change of variables as in `sample_tanh_gaussian`.
    """
    pre_tanh = jnp.arctanh(jnp.clip(action, -bound, bound))
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    log_prob = jnp.sum(-0.5 * z**2 - log_std - LOG_SQRT_2PI, axis=-1)
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return log_prob - jnp.sum(log_det, axis=-1)
