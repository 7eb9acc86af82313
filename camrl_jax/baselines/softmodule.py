"""Soft Modularization (Yang et al. 2020, arXiv 2003.13661): shared networks whose modules are
mixed by task- and state-dependent soft routing, in the interface of
`camrl_jax.baselines.networks` (actor `(obs, task)`, twin critic `(obs, action | None, task)`).

Structure (that of the authors' `ModularGatedCascadeCondNet`, which differs from the paper's
equations in the ways noted):

- state embedding `f = MLP(x)` (linear last layer, width `D`; `x` is `encode(obs)`, with the
  action appended for a continuous critic) and task embedding `h = W_T one_hot(task)` (width
  `D`); the routing network reads `e = f * h`, the base network reads `relu(f)`;
- the routing trunk `g = Dense(G)(relu(Dense(G)(relu(e))))` (two layers, no last activation);
- layer-1 routing `p^1 = softmax(W^1 relu(g))`, each `p^l` reshaped `[M, M]` with the softmax
  over the last axis, so `p^l[j, i]` is the weight of layer `l`'s module `i` in layer `l+1`'s
  module `j` and every row sums to 1;
- layer `l > 1` routing is conditioned on ALL earlier routings (the code's cascade, the paper
  writes only `p^{l-1}`): `p^l = softmax(W^l relu((W_c^l [p^1 .. p^{l-1}]) * g))`;
- an extra output routing `p^L = softmax(W^L relu((W_c^L [p^1 .. p^{L-1}]) * g))`, `[M]`,
  mixes the last layer's modules;
- base network: layer 1's modules all read `relu(f)`; module `j` of layer `l+1` reads
  `relu(sum_i p^l[j, i] o^l_i)` (ReLU after the mixing, as in the code); the output is
  `Dense(out)(relu(sum_i p^L[i] o^L_i))`. Modules are linear (`add_bn=False`, as in the
  published MT10 configurations).

Sizes. The published MT10 "shallow" network is `f` 400-400, `h` 400, `G = 256`, 2 layers x 2
modules of width 256 (about 0.69M parameters per network on 39-dim observations). The CAMRL
paper gives every baseline its 128-64-32-16 MLP, so the published shape is scaled to that
budget from `hidden`:
`f = MLP(hidden[:-1])` (so `D = hidden[-2]`), `G = D`, module width `hidden[-1]` (or
`module_width`), two routing-trunk layers (a one-layer `hidden = (H,)` gives `f = Dense(H)`
and modules of width `H`). With the default `hidden = (128, 64, 32, 16)`,
2 x 2 modules, on Meta-World (39-dim observations, 4-dim actions, 10 tasks) that is `f`
128-64-32, `D = G = 32`, modules of width 16: 20,014 actor parameters (critic 20,407) against
16,120 (critic 16,513) for the paper's plain MLP and 17,400 for MT-SAC's one-hot MLP (the
routing, task embedding and modules add about 4.6k). Dense layers use flax's default
initialisation (not the code's fan-in / uniform(3e-3) schemes).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from camrl_jax.baselines.networks import SharedNetworks, split_gaussian, twin
from camrl_jax.nets import MLP, encode


class Routing(NamedTuple):
    """Soft routing weights of one forward pass (a leading 2 for the twin critic).

    `layers [N, L-1, M, M]`: `layers[n, l, j, i]` is the weight of layer `l+1`'s module `i` in
    layer `l+2`'s module `j` (rows sum to 1); `output [N, M]`: the weights of the last layer's
    modules in the output (sums to 1).
    """

    layers: jax.Array
    output: jax.Array


class ModuleLayer(nn.Module):
    """`num_modules` linear modules side by side: `[N, d]` (one input shared by every module) or
    `[N, M, d]` (module `j` reads row `j`) -> `[N, M, width]`. One batched kernel `[M, d, w]`,
    each module initialised as its own `nn.Dense`."""

    num_modules: int
    width: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        init = nn.initializers.lecun_normal(batch_axis=(0,))
        kernel = self.param("kernel", init, (self.num_modules, x.shape[-1], self.width))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.num_modules, self.width))
        spec = "nd,mdw->nmw" if x.ndim == 2 else "nmd,mdw->nmw"
        return jnp.einsum(spec, x, kernel) + bias


class SoftModularNet(nn.Module):
    """`(x [N, in], task [N]) -> (out [N, out_dim], Routing)` (see the module docstring)."""

    embed_hidden: Sequence[int]  # f: MLP(embed_hidden[:-1]) to D = embed_hidden[-1]
    module_width: int
    out_dim: int
    num_tasks: int
    num_layers: int = 2
    num_modules: int = 2
    num_routing_layers: int = 2

    @nn.compact
    def __call__(self, x: jax.Array, task: jax.Array) -> tuple[jax.Array, Routing]:
        num_layers, num_modules = self.num_layers, self.num_modules
        assert num_layers >= 2, "Soft Modularization routes between at least two layers"
        *embed_hidden, width = self.embed_hidden
        state = MLP(embed_hidden, width, name="state_embedding")(x)
        one_hot = jax.nn.one_hot(task, self.num_tasks, dtype=x.dtype)
        task_embedding = nn.Dense(width, name="task_embedding")(one_hot)
        trunk_hidden = (width,) * (self.num_routing_layers - 1)
        trunk = MLP(trunk_hidden, width, name="routing_trunk")
        routing = trunk(nn.relu(state * task_embedding))

        def route(cond: jax.Array, shape: tuple[int, ...], layer: int) -> jax.Array:
            """Routing logits `Dense(relu(cond))`, softmax over the last axis of `shape`."""
            logits = nn.Dense(int(np.prod(shape)), name=f"route_{layer}")(nn.relu(cond))
            return jax.nn.softmax(logits.reshape(-1, *shape), axis=-1)

        def condition(earlier: list[jax.Array]) -> jax.Array:
            """`W_c [p^1 .. p^l] * g`: the routing trunk conditioned on the earlier routings."""
            flat = jnp.concatenate([p.reshape(p.shape[0], -1) for p in earlier], axis=-1)
            return nn.Dense(width, name=f"condition_{len(earlier)}")(flat) * routing

        square = (num_modules, num_modules)
        weights = [route(routing, square, 0)]
        for layer in range(1, num_layers - 1):
            weights.append(route(condition(weights), square, layer))
        last = route(condition(weights), (num_modules,), num_layers - 1)
        layers = jnp.stack(weights, axis=1)

        modules = lambda layer: ModuleLayer(num_modules, self.module_width, name=f"modules_{layer}")
        outputs = modules(0)(nn.relu(state))
        for layer in range(1, num_layers):
            mixed = jnp.einsum("nji,niw->njw", layers[:, layer - 1], outputs)
            outputs = modules(layer)(nn.relu(mixed))
        out = nn.relu(jnp.einsum("ni,niw->nw", last, outputs))
        return nn.Dense(self.out_dim, name="head")(out), Routing(layers, last)


class SoftModuleActor(nn.Module):
    """Soft-Module actor: `(obs, task)` -> `(mean, log_std)` or logits, each `[N, A]`; with
    `return_routing` the pair `(output, Routing)`."""

    embed_hidden: Sequence[int]
    module_width: int
    act_dim: int
    num_tasks: int
    num_layers: int = 2
    num_modules: int = 2
    discrete: bool = False
    log_std_range: tuple[float, float] = (-20.0, 2.0)
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False
    return_routing: bool = False

    @nn.compact
    def __call__(self, obs, task):
        out_dim = self.act_dim if self.discrete else 2 * self.act_dim
        out, routing = SoftModularNet(
            self.embed_hidden,
            self.module_width,
            out_dim,
            self.num_tasks,
            self.num_layers,
            self.num_modules,
        )(encode(obs, self.image_shape, self.prestrided), task)
        out = out if self.discrete else split_gaussian(out, self.log_std_range)
        return (out, routing) if self.return_routing else out


class SoftModuleQ(nn.Module):
    """One Soft-Module critic: `(obs, action, task) -> [N]` or `(obs, None, task) -> [N, A]`
    (the action is appended to the encoded observation, as the code's `Flatten...` net does)."""

    embed_hidden: Sequence[int]
    module_width: int
    num_actions: int | None
    num_tasks: int
    num_layers: int = 2
    num_modules: int = 2
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False
    return_routing: bool = False

    @nn.compact
    def __call__(self, obs, action, task):
        x = encode(obs, self.image_shape, self.prestrided)
        if action is not None:
            x = jnp.concatenate([x, action], axis=-1)
        out_dim = 1 if self.num_actions is None else self.num_actions
        q, routing = SoftModularNet(
            self.embed_hidden,
            self.module_width,
            out_dim,
            self.num_tasks,
            self.num_layers,
            self.num_modules,
        )(x, task)
        q = q[..., 0] if self.num_actions is None else q
        return (q, routing) if self.return_routing else q


class SoftModuleTwinCritic(nn.Module):
    """Two independent `SoftModuleQ`: `[2, N]` or `[2, N, A]` (routing with a leading 2)."""

    embed_hidden: Sequence[int]
    module_width: int
    num_actions: int | None
    num_tasks: int
    num_layers: int = 2
    num_modules: int = 2
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False
    return_routing: bool = False

    @nn.compact
    def __call__(self, obs, action, task):
        critic = twin(SoftModuleQ)(
            self.embed_hidden,
            self.module_width,
            self.num_actions,
            self.num_tasks,
            self.num_layers,
            self.num_modules,
            self.image_shape,
            self.prestrided,
            self.return_routing,
        )
        return critic(obs, action, task)


def routing_weights(network: nn.Module, params, *inputs) -> Routing:
    """The routing weights of a Soft-Module actor (`inputs = (obs, task)`, `Routing` leaves
    `[N, ...]`) or twin critic (`(obs, action | None, task)`, leaves `[2, N, ...]`)."""
    _, routing = network.clone(return_routing=True).apply(params, *inputs)
    return routing


def make_softmodule_networks(
    act_dim: int,
    num_tasks: int,
    hidden: Sequence[int],
    log_std_range=(-20.0, 2.0),
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
    num_layers: int = 2,
    num_modules: int = 2,
    module_width: int | None = None,
) -> SharedNetworks:
    """Soft-Module actor and twin critic: `num_layers x num_modules` modules of width
    `module_width` (default `hidden[-1]`) after the state embedding `MLP(hidden[:-1])`."""
    hidden = tuple(hidden)
    embed_hidden, width = hidden[:-1] or hidden, module_width or hidden[-1]
    image = (None if image_shape is None else tuple(image_shape), prestrided)
    shape = (num_layers, num_modules)
    actor = SoftModuleActor(
        embed_hidden, width, act_dim, num_tasks, *shape, discrete, tuple(log_std_range), *image
    )
    critic = SoftModuleTwinCritic(
        embed_hidden, width, act_dim if discrete else None, num_tasks, *shape, *image
    )
    return SharedNetworks(actor, critic)
