"""YOLOR-SAC networks: at init every task is the plain shared MLP, implicit vectors follow the
hand formula, no one-hot input, shapes, two independent critics, and the shared agent's per-task
losses on them against a loop over tasks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import task as twin_slice
from test_shared_sac import assert_losses_match_a_loop_over_tasks, state_of

from camrl_jax.baselines.yolor import make_yolor_networks

T, OBS, ACT, N = 3, 5, 2, 8  # those of test_shared_sac.py, whose loss reference runs here too
HIDDEN = (16, 16)


def inputs(seed=0):
    """Observations `[N, OBS]`, actions `[N, ACT]`, tasks 0, 1, 2, 0, .. (numpy draws: an eager
    `jax.random` call compiles, seconds under JAX_DISABLE_JIT)."""
    rng = np.random.default_rng(seed)
    obs = jnp.asarray(rng.normal(size=(N, OBS)), jnp.float32)
    action = jnp.asarray(rng.uniform(-1, 1, size=(N, ACT)), jnp.float32)
    return obs, action, jnp.arange(N) % T


@pytest.fixture(scope="module")
def initialised():
    """The continuous networks with their real initialisation (each `init` compiles its
    initialisers eagerly under JAX_DISABLE_JIT, so the file runs it once)."""
    nets = make_yolor_networks(ACT, T, HIDDEN, log_std_range=(-5.0, 1.0))
    obs, action, task = inputs()
    actor = nets.actor.init(jax.random.key(1), obs, task)
    return nets, actor, nets.critic.init(jax.random.key(2), obs, action, task)


def reference(params, x, task, log_std_range=None, implicit=True):
    """`((relu-MLP(x) + z_add[task]) W + b) * z_mul[task]` from the parameters, in float64
    (without `implicit`: the plain MLP `relu-MLP(x) W + b`); split into a clamped Gaussian if
    `log_std_range`."""
    p = jax.tree.map(lambda v: np.asarray(v, np.float64), params["params"]["ImplicitMLP_0"])
    h = np.asarray(x, np.float64)
    for i in range(len(HIDDEN)):
        h = np.maximum(h @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"], 0.0)
    task = np.asarray(task)
    head = p["head"]
    if implicit:
        h = h + p["implicit_add"][task]
    out = h @ head["kernel"] + head["bias"]
    if implicit:
        out = out * p["implicit_mul"][task]
    if log_std_range is None:
        return out
    mean, log_std = np.split(out, 2, axis=-1)
    return mean, np.clip(log_std, *log_std_range)


def critic_reference(critic, obs, action, task, implicit=True):
    """Both critics from their own parameter slices: `[2, N]`."""
    x, critic = np.concatenate([obs, action], axis=-1), jax.device_get(critic)
    one = lambda k: {"params": twin_slice(critic, k)["params"]["VmapYOLORQ_0"]}
    return np.stack([reference(one(k), x, task, implicit=implicit)[:, 0] for k in range(2)])


def with_implicit(params, path, seed):
    """`params` with random implicit vectors at `params["params"][*path]` (a copy)."""
    params = jax.tree.map(jnp.array, params)
    node = params["params"]
    for name in path:
        node = node[name]
    rng = np.random.default_rng(seed)
    for name in ("implicit_add", "implicit_mul"):
        node[name] = jnp.asarray(rng.normal(size=node[name].shape), jnp.float32)
    return params


@pytest.mark.pure
def test_init_every_task_is_the_plain_shared_mlp(initialised):
    nets, actor, critic = initialised
    actor_apply, critic_apply = jax.jit(nets.actor.apply), jax.jit(nets.critic.apply)
    implicit = actor["params"]["ImplicitMLP_0"]
    np.testing.assert_array_equal(implicit["implicit_add"], np.zeros((T, HIDDEN[-1])))
    np.testing.assert_array_equal(implicit["implicit_mul"], np.ones((T, 2 * ACT)))
    # the task enters only through the implicit vectors: no one-hot input
    assert implicit["Dense_0"]["kernel"].shape == (OBS, HIDDEN[0])
    assert critic["params"]["VmapYOLORQ_0"]["ImplicitMLP_0"]["Dense_0"]["kernel"].shape == (
        2,
        OBS + ACT,
        HIDDEN[0],
    )

    obs, action, task = inputs()
    same_obs = jnp.broadcast_to(obs[:1], (N, OBS))
    same_action = jnp.broadcast_to(action[:1], (N, ACT))
    mean, log_std = actor_apply(actor, same_obs, task)
    np.testing.assert_allclose(mean, np.broadcast_to(mean[:1], mean.shape), rtol=1e-6)
    q = critic_apply(critic, same_obs, same_action, task)
    np.testing.assert_allclose(q, np.broadcast_to(q[:, :1], q.shape), rtol=1e-6)

    # equal to the plain MLP (the implicit vectors left out of the formula)
    expected_mean, expected_log_std = reference(actor, obs, task, (-5.0, 1.0), implicit=False)
    mean, log_std = actor_apply(actor, obs, task)
    np.testing.assert_allclose(mean, expected_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, expected_log_std, rtol=1e-5, atol=1e-6)
    q = critic_apply(critic, obs, action, task)
    expected = critic_reference(critic, obs, action, task, implicit=False)
    np.testing.assert_allclose(q, expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(q[0], q[1], atol=1e-4)  # two independently initialised critics


@pytest.mark.pure
def test_implicit_vectors_follow_the_hand_formula(initialised):
    nets, actor, critic = initialised
    actor_apply, critic_apply = jax.jit(nets.actor.apply), jax.jit(nets.critic.apply)
    obs, action, task = inputs()
    actor = with_implicit(actor, ["ImplicitMLP_0"], seed=1)
    mean, log_std = actor_apply(actor, obs, task)
    expected_mean, expected_log_std = reference(actor, obs, task, (-5.0, 1.0))
    np.testing.assert_allclose(mean, expected_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, expected_log_std, rtol=1e-5, atol=1e-6)
    same_obs = jnp.broadcast_to(obs[:1], (N, OBS))
    mean, _ = actor_apply(actor, same_obs, task)
    assert not np.allclose(mean[0], mean[1], atol=1e-4)
    np.testing.assert_allclose(mean[0], mean[3], rtol=1e-6)

    # critic 1's vectors changed, critic 0's left at init: each has its own
    changed = with_implicit(critic, ["VmapYOLORQ_0", "ImplicitMLP_0"], seed=2)
    for name in ("implicit_add", "implicit_mul"):
        implicit = changed["params"]["VmapYOLORQ_0"]["ImplicitMLP_0"]
        original = critic["params"]["VmapYOLORQ_0"]["ImplicitMLP_0"][name][0]
        implicit[name] = implicit[name].at[0].set(original)
    q_before = critic_apply(critic, obs, action, task)
    q = critic_apply(changed, obs, action, task)
    expected = critic_reference(changed, obs, action, task)
    np.testing.assert_allclose(q, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(q[0], q_before[0])
    assert not np.allclose(q[1], q_before[1], atol=1e-4)


def test_shapes_continuous_discrete_and_image(initialised):
    nets, actor, critic = initialised
    obs, action, task = inputs()
    mean, log_std = nets.actor.apply(actor, obs, task)
    assert mean.shape == log_std.shape == (N, ACT)
    assert nets.critic.apply(critic, obs, action, task).shape == (2, N)
    assert all(leaf.shape[0] == 2 for leaf in jax.tree.leaves(critic))

    shape = (27, 52, 3)  # the smallest frame both convolutions accept
    frames = jnp.asarray(np.random.default_rng(3).integers(0, 256, (N, 27 * 52 * 3)), jnp.uint8)
    nets = make_yolor_networks(6, T, HIDDEN, discrete=True, image_shape=shape)
    actor = jax.eval_shape(nets.actor.init, jax.random.key(0), frames, task)
    critic = jax.eval_shape(nets.critic.init, jax.random.key(0), frames, None, task)
    implicit = actor["params"]["ImplicitMLP_0"]
    assert "ConvTorso_0" in actor["params"]
    assert implicit["implicit_add"].shape == (T, HIDDEN[-1])
    assert implicit["implicit_mul"].shape == (T, 6)
    implicit = critic["params"]["VmapYOLORQ_0"]["ImplicitMLP_0"]
    assert implicit["implicit_mul"].shape == (2, T, 6)
    rng = np.random.default_rng(4)
    fill = lambda s: jnp.asarray(0.5 * rng.normal(size=s.shape), s.dtype)
    actor, critic = jax.tree.map(fill, actor), jax.tree.map(fill, critic)
    assert nets.actor.apply(actor, frames, task).shape == (N, 6)
    q = nets.critic.apply(critic, frames, None, task)
    assert q.shape == (2, N, 6) and np.all(np.isfinite(q))


@pytest.mark.pure
def test_per_task_losses_match_a_loop_over_tasks(initialised):
    """The shared agent's vmapped critic, actor and temperature losses on YOLOR networks equal
    single-task SAC's losses of each task on its rows, one task at a time
    (`test_shared_sac.reference_losses`): random implicit vectors (so the tasks differ), a
    target critic with other ones, distinct temperatures."""
    nets, actor, critic = initialised
    path = ["VmapYOLORQ_0", "ImplicitMLP_0"]
    actor = with_implicit(actor, ["ImplicitMLP_0"], seed=1)
    critic, target = with_implicit(critic, path, seed=2), with_implicit(critic, path, seed=3)
    state = state_of(actor, critic, target, discrete=False)
    np_actor = lambda params, obs, task: reference(params, obs, task, (-5.0, 1.0))
    assert_losses_match_a_loop_over_tasks(nets, state, False, np_actor, critic_reference)
