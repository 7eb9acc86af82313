"""Soft Modularization networks: routing is row-stochastic and task-dependent, the forward pass
equals the published structure written out by hand, shapes, the log-std clamp, and the shared
agent's per-task losses on them against a loop over tasks."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import task as twin_slice
from test_shared_sac import assert_losses_match_a_loop_over_tasks, state_of

from camrl_jax.baselines.softmodule import make_softmodule_networks, routing_weights

T, OBS, ACT, N = 3, 5, 2, 8  # those of test_shared_sac.py, whose loss reference runs here too
HIDDEN = (16, 16, 8)  # state embedding 16-16, modules of width 8


def inputs(seed=0):
    """Observations `[N, OBS]`, actions `[N, ACT]`, tasks 0, 1, 2, 0, .. (numpy draws: an eager
    `jax.random` call compiles, seconds under JAX_DISABLE_JIT)."""
    rng = np.random.default_rng(seed)
    obs = jnp.asarray(rng.normal(size=(N, OBS)), jnp.float32)
    action = jnp.asarray(rng.uniform(-1, 1, size=(N, ACT)), jnp.float32)
    return obs, action, jnp.arange(N) % T


def random_params(nets, obs, action, task, seed=0):
    """Actor and critic parameters of the right shapes (`eval_shape` of `init`, which traces
    the whole initialisation), filled from numpy: a real `init` compiles every initialiser op
    eagerly, about 8 s under JAX_DISABLE_JIT."""
    rng = np.random.default_rng(seed)
    fill = lambda s: jnp.asarray(0.5 * rng.normal(size=s.shape), s.dtype)
    actor = jax.eval_shape(nets.actor.init, jax.random.key(0), obs, task)
    critic = jax.eval_shape(nets.critic.init, jax.random.key(0), obs, action, task)
    return jax.tree.map(fill, actor), jax.tree.map(fill, critic)


def dense(p, x):
    return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def reference(params, x, task, num_layers, num_modules):
    """`ModularGatedCascadeCondNet.forward` written out with loops over modules, in float64."""
    p = jax.device_get(params["params"]["SoftModularNet_0"])  # numpy: slicing runs no JAX op
    relu, m = lambda v: np.maximum(v, 0.0), num_modules
    x = np.asarray(x, np.float64)
    f, embed = x, p["state_embedding"]
    for i in range(len(embed) - 1):
        f = relu(dense(embed[f"Dense_{i}"], f))
    f = dense(embed[f"Dense_{len(embed) - 1}"], f)
    h = dense(p["task_embedding"], np.eye(T)[np.asarray(task)])
    trunk = p["routing_trunk"]
    g = dense(trunk["Dense_1"], relu(dense(trunk["Dense_0"], relu(f * h))))
    weights = [softmax(dense(p["route_0"], relu(g)).reshape(-1, m, m))]
    for layer in range(1, num_layers):
        flat = np.concatenate([w.reshape(len(x), -1) for w in weights], axis=-1)
        cond = relu(dense(p[f"condition_{layer}"], flat) * g)
        logits = dense(p[f"route_{layer}"], cond)
        weights.append(softmax(logits.reshape(-1, m, m) if layer < num_layers - 1 else logits))
    last = weights.pop()

    def module(layer, j, v):
        q = p[f"modules_{layer}"]
        return v @ np.asarray(q["kernel"][j], np.float64) + np.asarray(q["bias"][j], np.float64)

    outputs = [module(0, j, relu(f)) for j in range(m)]
    for layer in range(1, num_layers):
        mixed = [
            sum(weights[layer - 1][:, j, i, None] * outputs[i] for i in range(m)) for j in range(m)
        ]
        outputs = [module(layer, j, relu(mixed[j])) for j in range(m)]
    out = relu(sum(last[:, i, None] * outputs[i] for i in range(m)))
    return dense(p["head"], out), np.stack(weights, axis=1), last


def np_actor(params, obs, task, num_layers=2, num_modules=2):
    """The actor written out: `(mean, log_std)`, the log-std clamped."""
    out = reference(params, obs, task, num_layers, num_modules)[0]
    return out[:, :ACT], np.clip(out[:, ACT:], -20.0, 2.0)


def np_critic(params, obs, action, task, num_layers=2, num_modules=2):
    """The twin critic written out, each twin from its own parameter slice: `[2, N]`."""
    x = np.concatenate([obs, action], -1)
    params = jax.device_get(params)  # numpy: slicing runs no JAX op
    twins = [{"params": twin_slice(params, k)["params"]["VmapSoftModuleQ_0"]} for k in range(2)]
    return np.stack([reference(p, x, task, num_layers, num_modules)[0][:, 0] for p in twins])


@pytest.mark.pure
def test_forward_and_routing_equal_the_published_structure_by_hand():
    """3 layers of 3 modules (every branch of the structure: a middle routing, conditioned on
    the earlier ones, and the output routing; the default 2 x 2 networks are checked through
    the losses below): outputs and routing weights by hand, the routing row-stochastic and
    task-dependent, the outputs task-dependent."""
    L, M = 3, 3
    nets = make_softmodule_networks(ACT, T, HIDDEN, num_layers=L, num_modules=M)
    obs, action, task = inputs()  # tasks 0, 1, 2, 0, ..
    actor, critic = random_params(nets, obs, action, task)
    actor_apply, critic_apply = jax.jit(nets.actor.apply), jax.jit(nets.critic.apply)
    actor_routing_of = jax.jit(functools.partial(routing_weights, nets.actor))

    # the forward pass and the routing weights equal the structure written out
    out, layers, last = reference(actor, obs, task, L, M)
    mean, log_std = actor_apply(actor, obs, task)
    np.testing.assert_allclose(mean, out[:, :ACT], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(log_std, np.clip(out[:, ACT:], -20, 2), rtol=1e-4, atol=1e-5)
    actor_routing = actor_routing_of(actor, obs, task)
    np.testing.assert_allclose(actor_routing.layers, layers, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(actor_routing.output, last, rtol=1e-4, atol=1e-6)
    q = critic_apply(critic, obs, action, task)
    np.testing.assert_allclose(q, np_critic(critic, obs, action, task, L, M), rtol=1e-4, atol=1e-5)
    assert not np.allclose(q[0], q[1], atol=1e-4)  # two independent parameter sets

    # the routing weights: shapes, and every row a distribution
    critic_routing = jax.jit(functools.partial(routing_weights, nets.critic))(
        critic, obs, action, task
    )
    assert actor_routing.layers.shape == (N, L - 1, M, M)
    assert actor_routing.output.shape == (N, M)
    assert critic_routing.layers.shape == (2, N, L - 1, M, M)
    assert critic_routing.output.shape == (2, N, M)
    for routing in (actor_routing, critic_routing):
        for weights in routing:
            assert np.all(weights >= 0)
            np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-5)

    # the same observation in every row: routing and outputs depend on the task alone
    same_obs = jnp.broadcast_to(obs[:1], (N, OBS))
    same_action = jnp.broadcast_to(action[:1], (N, ACT))
    per_task = actor_routing_of(actor, same_obs, task)
    assert not np.allclose(per_task.layers[0], per_task.layers[1], atol=1e-4)
    assert not np.allclose(per_task.output[1], per_task.output[2], atol=1e-4)
    np.testing.assert_allclose(per_task.layers[0], per_task.layers[3], rtol=1e-6)
    mean, _ = actor_apply(actor, same_obs, task)
    q = critic_apply(critic, same_obs, same_action, task)
    assert not np.allclose(mean[0], mean[1], atol=1e-5)
    assert not np.allclose(q[:, 0], q[:, 2], atol=1e-5)
    np.testing.assert_allclose(mean[0], mean[3], rtol=1e-6)


def test_shapes_continuous_discrete_and_image():
    obs, action, task = inputs()
    nets = make_softmodule_networks(ACT, T, HIDDEN)
    actor, critic = random_params(nets, obs, action, task)
    assert all(leaf.shape[0] == 2 for leaf in jax.tree.leaves(critic))
    mean, log_std = nets.actor.apply(actor, obs, task)
    assert mean.shape == log_std.shape == (N, ACT)
    assert nets.critic.apply(critic, obs, action, task).shape == (2, N)

    shape = (27, 52, 3)  # the smallest frame both convolutions accept
    frames = jnp.asarray(np.random.default_rng(3).integers(0, 256, (N, 27 * 52 * 3)), jnp.uint8)
    image = dict(discrete=True, image_shape=shape, module_width=4)
    nets = make_softmodule_networks(6, T, HIDDEN, **image)
    actor, critic = random_params(nets, frames, None, task)
    assert "ConvTorso_0" in actor["params"]
    assert actor["params"]["SoftModularNet_0"]["modules_1"]["kernel"].shape == (2, 4, 4)
    assert nets.actor.apply(actor, frames, task).shape == (N, 6)
    q = nets.critic.apply(critic, frames, None, task)
    assert q.shape == (2, N, 6) and np.all(np.isfinite(q))


@pytest.mark.pure
def test_log_std_is_clamped():
    nets = make_softmodule_networks(ACT, T, HIDDEN, log_std_range=(-5.0, 1.0))
    obs, action, task = inputs()
    actor, _ = random_params(nets, obs, action, task)
    head = actor["params"]["SoftModularNet_0"]["head"]
    head["kernel"] = jnp.zeros_like(head["kernel"])
    head["bias"] = jnp.array([0.3, -0.2, 50.0, -50.0])
    mean, log_std = jax.jit(nets.actor.apply)(actor, obs, task)
    np.testing.assert_allclose(mean, np.broadcast_to([0.3, -0.2], (N, ACT)), rtol=1e-6)
    np.testing.assert_array_equal(log_std, np.broadcast_to([1.0, -5.0], (N, ACT)))


@pytest.mark.pure
def test_per_task_losses_match_a_loop_over_tasks():
    """The shared agent's vmapped critic, actor and temperature losses on Soft-Module networks
    equal single-task SAC's losses of each task on its rows, one task at a time
    (`test_shared_sac.reference_losses`): random parameters, a target critic unlike the online
    one, distinct temperatures."""
    nets = make_softmodule_networks(ACT, T, HIDDEN)
    obs, action, task = inputs()
    actor, critic = random_params(nets, obs, action, task)
    _, target = random_params(nets, obs, action, task, seed=1)
    state = state_of(actor, critic, target, discrete=False)
    assert_losses_match_a_loop_over_tasks(nets, state, False, np_actor, np_critic)
