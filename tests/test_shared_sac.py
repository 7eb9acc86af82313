"""Shared-network SAC (MT-SAC, MH-SAC, PCGrad): the task-conditioned networks by hand, per-task
losses against a loop over tasks, one update of each variant, and action masks."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import TINY_SAC

from camrl_jax import replay as rb
from camrl_jax.baselines.networks import make_task_conditioned_networks
from camrl_jax.baselines.pcgrad import pcgrad
from camrl_jax.baselines.shared_sac import (
    SharedSACState,
    make_shared_sac,
    make_shared_sac_functions,
)
from camrl_jax.config import SACConfig
from camrl_jax.nets import sample_tanh_gaussian
from camrl_jax.sharding import replicate

LAST = f"Dense_{len(TINY_SAC.hidden)}"  # the output layer of the task-conditioned MLP
T, OBS, ACT, NUM_ACTIONS, B = 3, 5, 2, 4, 8
# Discrete: each task has its own valid actions (task 1 only 1 and 2).
MASKS = np.array([[1, 1, 1, 0], [0, 1, 1, 0], [1, 0, 1, 1]], bool)


def networks(num_tasks=T, heads=False, discrete=False):
    act_dim = NUM_ACTIONS if discrete else ACT
    return make_task_conditioned_networks(
        act_dim, num_tasks, TINY_SAC.hidden, heads=heads, discrete=discrete
    )


def random_batch(key, discrete=False, num_tasks=T) -> rb.Transition:
    k = jax.random.split(key, 5)
    if discrete:  # each task's stored actions are among its valid ones
        logits = jnp.where(MASKS[:num_tasks, None], 0.0, -jnp.inf)
        action = jax.random.categorical(k[1], logits, shape=(num_tasks, B)).astype(jnp.int32)
    else:
        action = jax.random.uniform(k[1], (num_tasks, B, ACT), minval=-1, maxval=1)
    return rb.Transition(
        obs=jax.random.normal(k[0], (num_tasks, B, OBS)),
        action=action,
        reward=jax.random.normal(k[2], (num_tasks, B)),
        next_obs=jax.random.normal(k[3], (num_tasks, B, OBS)),
        terminal=(jax.random.uniform(k[4], (num_tasks, B)) < 0.3).astype(jnp.float32),
    )


def mlp_by_hand(layers, x):
    """The flax MLP written out: ReLU Dense layers, then a linear one."""
    names = sorted(layers, key=lambda name: int(name.split("_")[1]))
    for name in names[:-1]:
        x = jax.nn.relu(x @ layers[name]["kernel"] + layers[name]["bias"])
    return x @ layers[names[-1]]["kernel"] + layers[names[-1]]["bias"]


@pytest.mark.pure
def test_one_hot_task_input_of_actor_and_critic():
    nets = networks()
    actor, critic = jax.jit(nets.actor.apply), jax.jit(nets.critic.apply)
    obs = jax.random.normal(jax.random.key(0), (6, OBS))
    action = jax.random.uniform(jax.random.key(1), (6, ACT), minval=-1, maxval=1)
    task = jnp.array([0, 1, 2, 0, 1, 2])
    one_hot = jax.nn.one_hot(task, T)
    actor_params = nets.actor.init(jax.random.key(2), obs, task)
    layers = actor_params["params"]["TaskConditionedMLP_0"]
    assert layers["Dense_0"]["kernel"].shape == (OBS + T, 16)
    out = mlp_by_hand(layers, jnp.concatenate([obs, one_hot], -1))
    mean, log_std = actor(actor_params, obs, task)
    np.testing.assert_allclose(mean, out[:, :ACT], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, jnp.clip(out[:, ACT:], -20.0, 2.0), rtol=1e-5, atol=1e-6)
    same_obs = actor(actor_params, jnp.repeat(obs[:1], T, 0), jnp.arange(T))[0]
    assert not np.allclose(same_obs[0], same_obs[1])  # the task index changes the output

    critic_params = nets.critic.init(jax.random.key(3), obs, action, task)
    twins = critic_params["params"]["VmapTaskConditionedQ_0"]["TaskConditionedMLP_0"]
    x = jnp.concatenate([obs, one_hot, action], -1)
    expected = jnp.stack([mlp_by_hand(task_slice(twins, i), x)[:, 0] for i in range(2)])
    np.testing.assert_allclose(
        critic(critic_params, obs, action, task), expected, rtol=1e-5, atol=1e-6
    )


def task_slice(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.mark.pure
def test_heads_select_the_tasks_output_layer():
    nets = networks(heads=True)
    obs = jax.random.normal(jax.random.key(0), (6, OBS))
    task = jnp.array([2, 0, 1, 1, 0, 2])
    params = nets.actor.init(jax.random.key(1), obs, task)
    layers = params["params"]["TaskConditionedMLP_0"]
    assert layers[LAST]["kernel"].shape == (16, T * 2 * ACT)
    mean, log_std = jax.jit(nets.actor.apply)(params, obs, task)
    x = jnp.concatenate([obs, jax.nn.one_hot(task, T)], -1)
    for n, t in enumerate(np.asarray(task)):
        head = dict(layers)  # the t-th output head: columns t*2A .. (t+1)*2A of the last layer
        cols = slice(t * 2 * ACT, (t + 1) * 2 * ACT)
        head[LAST] = {
            "kernel": layers[LAST]["kernel"][:, cols],
            "bias": layers[LAST]["bias"][cols],
        }
        out = mlp_by_hand(head, x[n])
        np.testing.assert_allclose(mean[n], out[:ACT], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(log_std[n], jnp.clip(out[ACT:], -20, 2), rtol=1e-5, atol=1e-6)


LOSS_CFG = SACConfig(hidden=(16, 16), batch_size=B, target_entropy_scale=0.7)
LOG_ALPHA = (-1.0, 0.0, 0.5)  # distinct per-task temperatures


def loss_functions(nets, discrete):
    """The shared agent's functions on `nets` (built for T tasks) with `LOSS_CFG`."""
    act_dim = NUM_ACTIONS if discrete else ACT
    return make_shared_sac_functions(LOSS_CFG, OBS, act_dim, T, nets, discrete=discrete)


def loss_state(shared, discrete):
    """An initial state with distinct per-task temperatures and a target critic unlike the
    online one, so that both enter the losses."""
    state = shared.init(jax.random.key(0), T, MASKS if discrete else None)
    noise = jax.random.normal(jax.random.key(9), (1,))
    target = jax.tree.map(lambda x: 0.5 * x + 0.1 * noise, state.critic_params)
    return state.replace(log_alpha=jnp.array(LOG_ALPHA), target_critic_params=target)


def state_of(actor_params, critic_params, target_params, discrete) -> SharedSACState:
    """The part of a `SharedSACState` the losses read (no optimiser states): `LOG_ALPHA` and,
    discrete, `MASKS`."""
    mask = MASKS if discrete else np.ones((T, ACT), bool)
    return SharedSACState(
        actor_params, critic_params, target_params, jnp.array(LOG_ALPHA), None, None, None,
        jnp.zeros((), jnp.int32), jnp.asarray(mask),
    )  # fmt: skip


def reference_losses(nets, cfg, state, batch, critic_keys, actor_keys, discrete):
    """Single-task SAC's losses written out for each task `t` on its rows, as a loop."""

    def log_policy(obs, task, mask):  # log pi(. | s, t) over the task's valid actions
        logits = nets.actor.apply(state.actor_params, obs, task)
        return jax.nn.log_softmax(jnp.where(mask, logits, -1e9))

    critic_loss, actor_loss, alpha_loss = [], [], []
    for t in range(T):
        task = jnp.full((B,), t)
        alpha, mask = jnp.exp(state.log_alpha[t]), jnp.asarray(MASKS[t])
        obs, next_obs = batch.obs[t], batch.next_obs[t]
        if discrete:
            log_pi_next = log_policy(next_obs, task, mask)
            q_next = nets.critic.apply(state.target_critic_params, next_obs, None, task).min(0)
            value = jnp.sum(jnp.exp(log_pi_next) * (q_next - alpha * log_pi_next), -1)
            q_all = nets.critic.apply(state.critic_params, obs, None, task)  # [2, B, A]
            q = q_all[:, jnp.arange(B), batch.action[t]]
            log_pi = log_policy(obs, task, mask)
            pi_loss = jnp.sum(jnp.exp(log_pi) * (alpha * log_pi - q_all.min(0)), -1)
            log_prob = jnp.sum(jnp.exp(log_pi) * log_pi, -1)
            entropy_target = cfg.target_entropy_scale * 0.98 * jnp.log(mask.sum())
        else:
            mean, log_std = nets.actor.apply(state.actor_params, next_obs, task)
            next_action, next_log_prob = sample_tanh_gaussian(mean, log_std, critic_keys[t])
            q_next = nets.critic.apply(state.target_critic_params, next_obs, next_action, task)
            value = q_next.min(0) - alpha * next_log_prob
            q = nets.critic.apply(state.critic_params, obs, batch.action[t], task)
            mean, log_std = nets.actor.apply(state.actor_params, obs, task)
            action, log_prob = sample_tanh_gaussian(mean, log_std, actor_keys[t])
            q_pi = nets.critic.apply(state.critic_params, obs, action, task).min(0)
            pi_loss = alpha * log_prob - q_pi
            entropy_target = -cfg.target_entropy_scale * ACT
        y = batch.reward[t] + cfg.gamma * (1 - batch.terminal[t]) * value
        critic_loss.append(jnp.sum(jnp.mean((q - y) ** 2, -1)))
        actor_loss.append(jnp.mean(pi_loss))
        alpha_loss.append(-jnp.mean(state.log_alpha[t] * (log_prob + entropy_target)))
    return jnp.stack(critic_loss), jnp.stack(actor_loss), jnp.stack(alpha_loss)


def assert_losses_match_a_loop_over_tasks(nets, state, discrete):
    """`critic_losses`, `actor_losses` and `alpha_losses` of `loss_functions(nets)`, jitted (op
    by op in a test's `[eager]` variant), equal `reference_losses`' loop over the tasks at
    `state`; returns the functions, the batch and the reference losses."""
    shared = loss_functions(nets, discrete)
    batch = random_batch(jax.random.key(1), discrete)
    critic_keys = jax.random.split(jax.random.key(2), T)
    actor_keys = jax.random.split(jax.random.key(3), T)
    expected = reference_losses(nets, LOSS_CFG, state, batch, critic_keys, actor_keys, discrete)

    critic_loss, _ = jax.jit(shared.critic_losses)(state.critic_params, state, batch, critic_keys)
    actor_loss, log_prob = jax.jit(shared.actor_losses)(
        state.actor_params,
        state.critic_params,
        state.log_alpha,
        batch.obs,
        actor_keys,
        state.action_mask,
    )
    alpha_loss = jax.jit(shared.alpha_losses)(state.log_alpha, log_prob, state.action_mask)
    got = (critic_loss, actor_loss, alpha_loss)
    for name, value, want in zip(("critic", "actor", "alpha"), got, expected):
        np.testing.assert_allclose(value, want, rtol=1e-5, atol=1e-5, err_msg=name)
    return shared, batch, expected


@pytest.mark.pure
@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_per_task_losses_match_a_loop_over_tasks(discrete):
    nets = networks(discrete=discrete)
    state = loss_state(loss_functions(nets, discrete), discrete)
    shared, batch, expected = assert_losses_match_a_loop_over_tasks(nets, state, discrete)
    if discrete:  # exact expectations, no sampling: the update's metrics are the same losses
        _, metrics = jax.jit(shared.update)(state, batch, jax.random.key(4))
        np.testing.assert_allclose(metrics["critic_loss"], expected[0], rtol=1e-5, atol=1e-5)


def build(variant, discrete, num_tasks=T, functions=False):
    """The `Agent` of `variant` (mtsac, mhsac, pcgrad), or its `SharedSAC` (`functions`)."""
    act_dim = NUM_ACTIONS if discrete else ACT
    nets = networks(num_tasks, heads=variant == "mhsac", discrete=discrete)
    transform = pcgrad(0) if variant == "pcgrad" else None
    factory = make_shared_sac_functions if functions else make_shared_sac
    return factory(
        TINY_SAC, OBS, act_dim, num_tasks, nets, discrete=discrete, gradient_transform=transform
    )


def filled_replay(discrete, num_tasks=T):
    act_dim = NUM_ACTIONS if discrete else ACT
    replay = rb.init_replay(num_tasks, 16, OBS, act_dim, discrete=discrete)
    return rb.insert(replay, random_batch(jax.random.key(1), discrete, num_tasks))


# The continuous mtsac and pcgrad updates also run in tests/test_algorithms.py's trainer runs.
@pytest.mark.pure
@pytest.mark.parametrize("variant, discrete", [("mtsac", True), ("mhsac", False), ("pcgrad", True)])
def test_one_update_changes_the_parameters_and_keeps_them_finite(variant, discrete):
    agent = build(variant, discrete)
    assert agent.shard is replicate
    state = agent.init(jax.random.key(0), T, MASKS if discrete else None)
    new, metrics = agent.make_update(B, 1)(state, filled_replay(discrete), jax.random.key(5))
    for name in ("actor_params", "critic_params", "target_critic_params"):
        pairs = zip(jax.tree.leaves(getattr(state, name)), jax.tree.leaves(getattr(new, name)))
        for old_leaf, new_leaf in pairs:
            assert np.all(np.isfinite(new_leaf))
            assert not np.allclose(old_leaf, new_leaf), name
    assert np.all(np.asarray(new.log_alpha) != np.asarray(state.log_alpha))
    assert int(new.steps) == 1
    assert set(metrics) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    for value in metrics.values():
        assert value.shape == (T,) and np.all(np.isfinite(value))
    np.testing.assert_array_equal(new.action_mask, state.action_mask)


def test_pcgrad_with_one_task_equals_mtsac():
    replay = filled_replay(False, num_tasks=1)
    results = []
    for variant in ("mtsac", "pcgrad"):
        agent = build(variant, False, num_tasks=1)
        state = agent.init(jax.random.key(0), 1)
        results.append(agent.make_update(B, 1)(state, replay, jax.random.key(5))[0])
    for name in ("actor_params", "critic_params", "target_critic_params", "log_alpha"):
        chex.assert_trees_all_close(
            getattr(results[0], name), getattr(results[1], name), rtol=1e-5, atol=1e-6
        )


def test_per_task_gradients_average_to_the_mtsac_gradient():
    """A transform that only averages the `[T, ...]` per-task gradients reproduces MT-SAC."""
    mean_over_tasks = optax.GradientTransformation(
        lambda params: optax.EmptyState(),
        lambda grads, state, params=None: (jax.tree.map(lambda g: g.mean(0), grads), state),
    )
    nets, replay = networks(), filled_replay(False)
    results = []
    for transform in (None, mean_over_tasks):
        agent = make_shared_sac(TINY_SAC, OBS, ACT, T, nets, gradient_transform=transform)
        state = agent.init(jax.random.key(0), T)
        results.append(agent.make_update(B, 1)(state, replay, jax.random.key(5))[0])
    for name in ("actor_params", "critic_params", "log_alpha"):
        chex.assert_trees_all_close(
            getattr(results[0], name), getattr(results[1], name), rtol=1e-5, atol=1e-6
        )


def test_masked_actions_are_never_chosen():
    agent = build("mhsac", discrete=True)
    state = agent.init(jax.random.key(0), T, MASKS)
    # make a masked action by far the most likely one of every task's own head
    favourite = np.array([3, 0, 1])
    assert not MASKS[np.arange(T), favourite].any()
    params = state.actor_params
    bias = params["params"]["TaskConditionedMLP_0"][LAST]["bias"]
    bias = bias.at[np.arange(T) * NUM_ACTIONS + favourite].add(100.0)
    params["params"]["TaskConditionedMLP_0"][LAST]["bias"] = bias
    state = state.replace(actor_params=params)
    obs = jax.random.normal(jax.random.key(1), (T, OBS))
    raw = networks(heads=True, discrete=True).actor.apply(params, obs, jnp.arange(T))
    np.testing.assert_array_equal(np.argmax(raw, -1), favourite)  # unmasked, they would win
    keys = jax.random.split(jax.random.key(2), (200, T))
    sampled = np.asarray(jax.vmap(agent.act, in_axes=(None, None, 0))(state, obs, keys))
    assert sampled.shape == (200, T) and sampled.dtype == np.int32
    assert MASKS[np.arange(T), sampled].all()
    greedy = np.asarray(agent.act_deterministic(state, obs))
    assert MASKS[np.arange(T), greedy].all()


def test_continuous_actions_act_as_their_row_task():
    agent = build("mhsac", discrete=False)
    state = agent.init(jax.random.key(0), T)
    obs = jnp.repeat(jax.random.normal(jax.random.key(1), (1, OBS)), T, 0)
    mean, _ = networks(heads=True).actor.apply(state.actor_params, obs, jnp.arange(T))
    greedy = agent.act_deterministic(state, obs)
    np.testing.assert_allclose(greedy, jnp.tanh(mean), rtol=1e-6)
    assert not np.allclose(greedy[0], greedy[1])  # the same observation, other task
    sampled = agent.act(state, obs, jax.random.split(jax.random.key(2), T))
    assert sampled.shape == (T, ACT) and np.all(np.abs(sampled) < 1)
