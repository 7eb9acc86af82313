"""Single AC (`ALGO=ac`): n-step targets vs a Python loop, the loss vs its formula written from
the networks, vmap == loop, masks, clipping of continuous actions and of gradients."""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import task
from test_shared_sac import np_mlp

from camrl_jax.baselines.ac import Rollout, ValueNetwork, make_ac, n_step_targets
from camrl_jax.config import ACConfig, SACConfig
from camrl_jax.nets import make_networks

T, OBS, N = 3, 5, 8
CONT_ACT, DISC_ACT = 2, 4  # the shapes of test_sac.py / test_sac_discrete.py
SAC_CFG = SACConfig(hidden=(16, 16))
CFG = ACConfig(entropy_coef=0.05, max_grad_norm=0.5)
# task 0: all 4 actions valid; task 1: the first 3; task 2: the first 2
MASKS = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0]], bool)


# jitted (op by op in a pure test's `[eager]` variant), the discount static
targets_of = jax.jit(n_step_targets, static_argnums=4)


def build(discrete, cfg=CFG, sac_cfg=SAC_CFG, independent_init=True):
    act_dim = DISC_ACT if discrete else CONT_ACT
    return make_ac(cfg, sac_cfg, OBS, act_dim, discrete=discrete, independent_init=independent_init)


@functools.cache
def initial_state(discrete):
    """`build(discrete).init(key 0, T, MASKS | None)` (independent per task) jitted (op by op in
    an `[eager]` variant), once for the file."""
    init = jax.jit(build(discrete).init, static_argnums=1)
    return init(jax.random.key(0), T, MASKS if discrete else None)


def reference_targets(reward, terminal, done, next_value, gamma):
    """The recursion of `n_step_targets`, written as a plain loop."""
    n = len(reward)
    targets = np.zeros(n)
    for k in reversed(range(n)):
        future = next_value[k] if done[k] or k == n - 1 else targets[k + 1]
        targets[k] = reward[k] + gamma * (1.0 - terminal[k]) * future
    return targets


def random_rollout(seed, discrete, lead=(T,)) -> Rollout:
    """Random steps (numpy, cheap without jit); episodes end (done) w.p. 0.3, half of them true
    terminals."""
    rng = np.random.default_rng(seed)
    done = rng.uniform(size=(*lead, N)) < 0.3
    terminal = done & (rng.uniform(size=(*lead, N)) < 0.5)
    if discrete:
        action = rng.integers(0, 2, (*lead, N)).astype(np.int32)  # valid for every task
    else:
        action = 1.5 * rng.normal(size=(*lead, N, CONT_ACT))  # raw: beyond [-1, 1] too
    rollout = Rollout(
        obs=rng.normal(size=(*lead, N, OBS)),
        action=action,
        reward=rng.normal(size=(*lead, N)),
        next_obs=rng.normal(size=(*lead, N, OBS)),
        terminal=terminal,
        done=done,
    )
    return jax.tree.map(
        lambda x: jnp.asarray(x, jnp.int32 if x.dtype == np.int32 else jnp.float32), rollout
    )


def with_output_bias(params, bias):
    """Zero every weight of a stacked actor and set its output bias `[out]` (all tasks)."""
    params = jax.tree.map(jnp.zeros_like, params)
    layers = params["params"]["MLP_0"]
    last = f"Dense_{len(layers) - 1}"
    layers[last]["bias"] = jnp.broadcast_to(jnp.asarray(bias, jnp.float32), (T, len(bias)))
    return params


# --- n-step targets --------------------------------------------------------------------------
ROLLOUT_CASES = {
    # step 1 is a terminal, step 4 a truncation, the end bootstraps
    "terminal_and_truncation": ([0, 1, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0, 0], 0.99),
    "gamma_zero": ([0, 1, 0, 0, 1, 0, 0], [0, 1, 0, 0, 0, 0, 0], 0.0),
    "no_episode_end": ([0] * 7, [0] * 7, 0.9),
    "terminal_at_the_end": ([0, 0, 1, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0, 1], 0.95),
    "every_step_truncated": ([1] * 7, [0] * 7, 0.8),
}


@pytest.mark.pure
@pytest.mark.parametrize("case", ROLLOUT_CASES)
def test_n_step_targets_match_a_python_loop(case):
    done, terminal, gamma = (np.asarray(x, np.float32) for x in ROLLOUT_CASES[case])
    rng = np.random.default_rng(len(case))
    reward, next_value = rng.normal(size=(2, len(done))).astype(np.float32)
    got = targets_of(reward, terminal, done, next_value, float(gamma))
    expected = reference_targets(reward, terminal, done, next_value, float(gamma))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    if case == "gamma_zero":
        np.testing.assert_allclose(got, reward, rtol=1e-6)
    if case == "no_episode_end":  # R_0 = sum_k gamma^k r_k + gamma^n V(s'_{n-1})
        discounts = gamma ** np.arange(len(done))
        closed = np.sum(discounts * reward) + gamma ** len(done) * next_value[-1]
        np.testing.assert_allclose(got[0], closed, rtol=1e-5)


@pytest.mark.pure
def test_n_step_targets_on_random_rollouts_and_by_hand():
    for seed in range(4):
        r = random_rollout(seed, discrete=True, lead=())
        next_value = np.random.default_rng(100 + seed).normal(size=N).astype(np.float32)
        got = targets_of(r.reward, r.terminal, r.done, next_value, 0.97)
        args = (np.asarray(x) for x in (r.reward, r.terminal, r.done, next_value))
        np.testing.assert_allclose(got, reference_targets(*args, 0.97), rtol=1e-5, atol=1e-6)
    # r = 1 each step, V(s'_2) = 10, gamma 0.5: R_2 = 6, R_1 = 1 + 3, R_0 = 1 + 2
    zeros = jnp.zeros(3)
    got = targets_of(jnp.ones(3), zeros, zeros, jnp.array([7.0, 7.0, 10.0]), 0.5)
    np.testing.assert_allclose(got, [3.0, 4.0, 6.0], rtol=1e-6)


# --- the loss ----------------------------------------------------------------------------------
@pytest.mark.pure
@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_loss_and_advantages_match_the_formula_from_the_networks(discrete):
    """`-mean(log pi(a|s) A) - c_H mean(H) + c_V mean((R - V(s))^2)`, `A = R - V(s)`."""
    ac = build(discrete)
    t = 1  # 3 valid actions in the discrete case
    state = task(initial_state(discrete), t)
    r = task(random_rollout(1, discrete), t)
    # the networks written out (float64): V(s), and the actor's logits or mean and log-std
    critic = lambda obs: np_mlp(state.critic_params["params"]["MLP_0"], obs)[:, 0]
    actor_out = np_mlp(state.actor_params["params"]["MLP_0"], r.obs)

    values = critic(r.obs)
    args = (np.asarray(x) for x in (r.reward, r.terminal, r.done, critic(r.next_obs)))
    targets = reference_targets(*args, SAC_CFG.gamma)
    advantage = targets - values
    if discrete:
        logits = actor_out
        valid = logits[:, MASKS[t]]  # actions 0..2
        log_pi = valid - np.log(np.exp(valid).sum(-1, keepdims=True))
        log_prob = log_pi[np.arange(N), np.asarray(r.action)]
        entropy = -np.sum(np.exp(log_pi) * log_pi, axis=-1)
    else:
        mean, log_std = actor_out[:, :CONT_ACT], np.clip(actor_out[:, CONT_ACT:], -20.0, 2.0)
        std = np.exp(log_std)
        density = np.exp(-0.5 * ((r.action - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi))
        log_prob = np.log(density).sum(-1)
        entropy = np.sum(0.5 * np.log(2 * math.pi * math.e * std**2), axis=-1)
    policy_loss = -np.mean(log_prob * advantage)
    value_loss = np.mean(advantage**2)
    expected = policy_loss - CFG.entropy_coef * entropy.mean() + CFG.value_coef * value_loss

    got_targets, got_advantage = jax.jit(ac.targets_and_advantages)(state.critic_params, r)
    np.testing.assert_allclose(got_targets, targets, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got_advantage, advantage, rtol=1e-5, atol=1e-6)
    total, metrics = jax.jit(ac.loss)(state.actor_params, state.critic_params, state.action_mask, r)
    np.testing.assert_allclose(total, expected, rtol=1e-5, atol=1e-6)
    reference = {
        "actor_loss": policy_loss,
        "critic_loss": value_loss,
        "entropy": entropy.mean(),
        "value_mean": values.mean(),
        "advantage_mean": advantage.mean(),
    }
    chex.assert_trees_all_close(metrics, reference, rtol=1e-5, atol=1e-6)
    # update_task reports the loss's metrics at the parameters before its step
    _, update_metrics = jax.jit(ac.update_task)(state, r, jax.random.key(2))
    chex.assert_trees_all_close(update_metrics, reference, rtol=1e-5, atol=1e-6)


@pytest.mark.pure
def test_gradients_stop_at_the_targets_and_at_the_advantage_in_the_policy_term():
    """Critic gradient = that of `c_V mean((R - V(s))^2)` with `R` constant; actor gradient =
    that of `-mean(log pi(a|s) A) - c_H mean(H)` with `A` constant (continuous case)."""
    ac = build(False)
    actor = make_networks(CONT_ACT, SAC_CFG.hidden).actor
    critic = ValueNetwork(SAC_CFG.hidden)
    state = task(initial_state(False), 0)
    r = task(random_rollout(3, False), 0)
    targets, advantage = jax.jit(ac.targets_and_advantages)(state.critic_params, r)

    def value_loss(critic_params):
        return CFG.value_coef * jnp.mean((targets - critic.apply(critic_params, r.obs)) ** 2)

    def policy_loss(actor_params):
        mean, log_std = actor.apply(actor_params, r.obs)
        z = (r.action - mean) / jnp.exp(log_std)
        log_prob = jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
        entropy = jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)
        return -jnp.mean(log_prob * advantage) - CFG.entropy_coef * jnp.mean(entropy)

    loss = lambda a, c: ac.loss(a, c, state.action_mask, r)[0]
    grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(state.actor_params, state.critic_params)
    expected = jax.jit(lambda a, c: (jax.grad(policy_loss)(a), jax.grad(value_loss)(c)))(
        state.actor_params, state.critic_params
    )
    chex.assert_trees_all_close(grads, expected, rtol=1e-4, atol=1e-6)


# --- the update --------------------------------------------------------------------------------
@pytest.mark.pure
@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_update_changes_every_task_and_stays_finite(discrete):
    ac = build(discrete)
    state = initial_state(discrete)
    update, new = jax.jit(ac.update), state
    for i in range(2):
        rollout = random_rollout(i, discrete)
        new, metrics = update(new, rollout, jax.random.key(10 + i))
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(new))
    assert set(metrics) == {"actor_loss", "critic_loss", "entropy", "value_mean", "advantage_mean"}
    assert all(m.shape == (T,) and np.isfinite(m).all() for m in metrics.values())
    np.testing.assert_array_equal(new.steps, [2] * T)
    np.testing.assert_array_equal(new.action_mask, MASKS if discrete else np.ones((T, CONT_ACT)))
    for params in ("actor_params", "critic_params"):
        before = jax.tree.leaves(getattr(state, params))
        after = jax.tree.leaves(getattr(new, params))
        for t in range(T):
            assert any(not np.allclose(a[t], b[t]) for a, b in zip(after, before)), (params, t)


@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_vmapped_update_equals_loop_over_tasks(discrete):
    ac = build(discrete)
    state = initial_state(discrete)
    rollout = random_rollout(1, discrete)
    stacked, metrics = jax.jit(ac.update)(state, rollout, jax.random.key(2))
    update_task = jax.jit(ac.update_task)
    for t in range(T):
        single, single_metrics = update_task(task(state, t), task(rollout, t))
        chex.assert_trees_all_close(task(stacked, t), single, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(task(metrics, t), single_metrics, rtol=1e-5, atol=1e-6)


def test_gradient_clipping_bounds_the_first_adam_step():
    """Adam's first step is `lr g / (|g| + eps)`: about `lr` per parameter unclipped, far less
    once the global norm is clipped below eps; a bound above the norm changes nothing."""
    rollout = random_rollout(1, discrete=False)

    def largest_step(max_grad_norm):
        ac = build(False, ACConfig(max_grad_norm=max_grad_norm))
        state = ac.init(jax.random.key(0), T)
        new, _ = jax.jit(ac.update)(state, rollout, jax.random.key(2))
        steps = jax.tree.map(
            lambda a, b: jnp.max(jnp.abs(a - b)), new.actor_params, state.actor_params
        )
        return float(max(jax.tree.leaves(steps))), new

    lr = ACConfig().lr
    unclipped, plain = largest_step(0.0)
    clipped, _ = largest_step(1e-9)
    loose, same = largest_step(1e6)
    assert unclipped > 0.9 * lr and clipped < 0.1 * lr
    chex.assert_trees_all_close(same.actor_params, plain.actor_params, rtol=1e-6)
    assert loose == pytest.approx(unclipped, rel=1e-6)


def test_common_and_independent_initialisation():
    common = build(False, independent_init=False).init(jax.random.key(0), T)
    indep = initial_state(False)
    for leaf in jax.tree.leaves((common.actor_params, common.critic_params)):
        assert leaf.shape[0] == T
        np.testing.assert_array_equal(leaf[0], leaf[2])
    kernel = indep.critic_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])


# --- acting ------------------------------------------------------------------------------------
def test_masked_actions_are_never_chosen():
    ac, state = build(True), initial_state(True)
    # the last action (invalid for tasks 1 and 2) has by far the largest logit
    state = state.replace(actor_params=with_output_bias(state.actor_params, [0, 0, 0, 50.0]))
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(T, OBS)), jnp.float32)
    keys = jax.random.split(jax.random.key(2), (20, T))
    actions = np.stack([ac.act(state, obs, k) for k in keys])  # [20, T]
    assert actions.dtype == np.int32
    assert (actions[:, 0] == 3).all()  # valid for task 0, and 50 nats more likely
    for t in (1, 2):
        assert MASKS[t][actions[:, t]].all()
    assert set(actions[:, 2]) == {0, 1}  # uniform over the two valid actions of task 2
    greedy = np.asarray(ac.act_deterministic(state, obs))
    assert greedy[0] == 3 and MASKS[1][greedy[1]] and MASKS[2][greedy[2]]
    np.testing.assert_array_equal(ac.env_action(jnp.asarray(greedy)), greedy)


def test_continuous_actions_are_raw_gaussian_and_the_env_action_is_clipped():
    ac, state = build(False), initial_state(False)
    mean, std = np.array([0.5, -3.0]), np.e  # zero weights: the output bias is (mean, log std)
    bias = np.concatenate([mean, np.log(std) * np.ones(CONT_ACT)])
    state = state.replace(actor_params=with_output_bias(state.actor_params, bias))
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(T, OBS)), jnp.float32)
    draw = jax.vmap(lambda key: jax.random.normal(key, (CONT_ACT,)))
    for keys in jax.random.split(jax.random.key(2), (4, T)):
        raw = np.asarray(ac.act(state, obs, keys))  # [T, A]: mean + std eps, no tanh
        np.testing.assert_allclose(raw, mean + std * np.asarray(draw(keys)), rtol=1e-5)
        env = np.asarray(ac.env_action(jnp.asarray(raw)))
        assert np.abs(env).max() <= 1.0
        np.testing.assert_array_equal(env, np.clip(raw, -1.0, 1.0))
    assert np.abs(raw).max() > 1.0  # the stored action is not clipped
    greedy = np.asarray(ac.act_deterministic(state, obs))
    np.testing.assert_allclose(greedy, np.broadcast_to(np.clip(mean, -1, 1), (T, CONT_ACT)))
