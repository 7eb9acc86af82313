"""SAC: vmapped update == loop over tasks, hand-computed target, determinism, the hook."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_SAC, task

from camrl_jax import replay as rb
from camrl_jax.config import SACConfig
from camrl_jax.nets import sample_tanh_gaussian
from camrl_jax.sac import ActorRegulariser, make_multitask_step, make_sac

pytestmark = pytest.mark.pure
T, OBS, ACT, B = 3, 5, 2, 8


def random_batch(key, lead=(T,)) -> rb.Transition:
    k = jax.random.split(key, 4)
    return rb.Transition(
        obs=jax.random.normal(k[0], (*lead, B, OBS)),
        action=jax.random.uniform(k[1], (*lead, B, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (*lead, B)),
        next_obs=jax.random.normal(k[3], (*lead, B, OBS)),
        terminal=(jax.random.uniform(k[2], (*lead, B)) < 0.2).astype(jnp.float32),
    )


def test_vmapped_update_equals_loop_over_tasks():
    sac = make_sac(SACConfig(hidden=(16, 16), batch_size=B, independent_init=True), OBS, ACT)
    state = sac.init_stacked(jax.random.key(0), T)
    batch = random_batch(jax.random.key(1))
    keys = jax.random.split(jax.random.key(2), T)
    stacked, metrics = jax.vmap(sac.update)(state, batch, keys)
    for t in range(T):
        single, single_metrics = sac.update(task(state, t), task(batch, t), keys[t])
        chex.assert_trees_all_close(task(stacked, t), single, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(task(metrics, t), single_metrics, rtol=1e-5, atol=1e-6)


def test_multitask_step_equals_loop_of_sample_then_update():
    sac = make_sac(TINY_SAC, OBS, ACT)
    state = sac.init_stacked(jax.random.key(0), T)
    replay = rb.insert(rb.init_replay(T, 32, OBS, ACT), random_batch(jax.random.key(1)))
    expected = state
    keys = jax.random.split(jax.random.key(3), (2, T))
    for g in range(2):
        new = []
        for t in range(T):
            k_sample, k_update = jax.random.split(keys[g, t])
            batch = rb.sample_one(task(replay.data, t), replay.size[t], k_sample, B)
            new.append(sac.update(task(expected, t), batch, k_update)[0])
        expected = jax.tree.map(lambda *xs: jnp.stack(xs), *new)
    step = make_multitask_step(sac, B, num_updates=2)
    result, metrics = step(state, replay, jax.random.key(3))
    chex.assert_trees_all_close(result, expected, rtol=1e-5, atol=1e-6)
    assert metrics["critic_loss"].shape == (T,)
    assert int(result.steps[0]) == 2


def _constant_agent(sac, q_online, q_target, log_std):
    """Zero weights: Q(s, a) = bias per twin, pi = tanh(N(0, exp(log_std)^2))."""
    state = sac.init(jax.random.key(0))
    zero = lambda tree: jax.tree.map(jnp.zeros_like, tree)
    critic, target, actor = (
        zero(state.critic_params),
        zero(state.critic_params),
        zero(state.actor_params),
    )
    last = f"Dense_{len(jax.tree.leaves(actor)) // 2 - 1}"
    critic["params"]["VmapQNetwork_0"]["MLP_0"][last]["bias"] = jnp.full((2, 1), q_online)
    target["params"]["VmapQNetwork_0"]["MLP_0"][last]["bias"] = jnp.asarray(q_target).reshape(2, 1)
    actor["params"]["MLP_0"][last]["bias"] = jnp.concatenate(
        [jnp.zeros(ACT), jnp.full(ACT, log_std)]
    )
    return state.replace(critic_params=critic, target_critic_params=target, actor_params=actor)


def test_critic_loss_matches_hand_computed_target():
    sac = make_sac(SACConfig(hidden=(4,), batch_size=2, init_log_alpha=-50.0), OBS, ACT)
    state = _constant_agent(sac, q_online=0.5, q_target=(1.0, 3.0), log_std=-20.0)
    batch = rb.Transition(
        obs=jnp.ones((2, OBS)),
        action=jnp.zeros((2, ACT)),
        reward=jnp.array([1.0, 2.0]),
        next_obs=jnp.ones((2, OBS)),
        terminal=jnp.array([0.0, 1.0]),
    )
    _, metrics = sac.update(state, batch, jax.random.key(0))
    # alpha = e^-50 makes the entropy bonus vanish (|log pi| ~ 80), so with gamma = 0.99:
    # y = r + 0.99 * (1 - terminal) * min(1, 3) = [1 + 0.99, 2 + 0] = [1.99, 2.0]
    # loss = sum over the twins of mean((0.5 - y)^2) = 2 * (1.49^2 + 1.5^2) / 2 = 4.4701
    np.testing.assert_allclose(metrics["critic_loss"], 4.4701, rtol=1e-5)
    np.testing.assert_allclose(metrics["q_mean"], 0.5, rtol=1e-6)


def test_truncation_is_not_terminal_in_the_target():
    sac = make_sac(SACConfig(hidden=(4,), batch_size=1, init_log_alpha=-50.0), OBS, ACT)
    state = _constant_agent(sac, q_online=0.0, q_target=(2.0, 2.0), log_std=-20.0)
    one = lambda terminal: rb.Transition(
        jnp.ones((1, OBS)),
        jnp.zeros((1, ACT)),
        jnp.zeros(1),
        jnp.ones((1, OBS)),
        jnp.array([terminal]),
    )
    # truncated (terminal 0): y = 0.99 * 2 -> loss 2 * 1.98^2; terminal: y = 0 -> loss 0
    np.testing.assert_allclose(
        sac.update(state, one(0.0), jax.random.key(0))[1]["critic_loss"], 2 * 1.98**2, rtol=1e-5
    )
    np.testing.assert_allclose(
        sac.update(state, one(1.0), jax.random.key(0))[1]["critic_loss"], 0.0, atol=1e-6
    )


def test_same_seed_gives_identical_parameters():
    def run(seed):
        sac = make_sac(TINY_SAC, OBS, ACT)
        state = sac.init_stacked(jax.random.key(seed), T)
        replay = rb.insert(rb.init_replay(T, 16, OBS, ACT), random_batch(jax.random.key(1)))
        step = make_multitask_step(sac, B, num_updates=3)
        for i in range(2):
            state, _ = step(state, replay, jax.random.key(100 + i))
        return jax.device_get(state)

    a, b, c = run(0), run(0), run(1)
    chex.assert_trees_all_equal(a.actor_params, b.actor_params)
    chex.assert_trees_all_equal(a.critic_params, b.critic_params)
    assert not np.allclose(
        a.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"],
        c.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"],
    )


def test_common_and_independent_initialisation():
    common = make_sac(TINY_SAC, OBS, ACT).init_stacked(jax.random.key(0), T)
    indep = make_sac(SACConfig(hidden=(16, 16), independent_init=True), OBS, ACT).init_stacked(
        jax.random.key(0), T
    )
    for leaf in jax.tree.leaves(common.actor_params):
        assert leaf.shape[0] == T
        np.testing.assert_array_equal(leaf[0], leaf[2])
    kernel = indep.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])
    chex.assert_trees_all_equal(common.critic_params, common.target_critic_params)


def l2_regulariser(decoupled: bool, loss_scale: float = 0.0) -> ActorRegulariser:
    """`c = loss_scale`, penalty `s ||w||^2` with `s = reg_inputs`."""
    return ActorRegulariser(
        loss_scale=lambda s: jnp.float32(loss_scale),
        penalty=lambda params, s: s * sum(jnp.sum(x**2) for x in jax.tree.leaves(params)),
        decoupled=decoupled,
    )


def dead_input_batch(key) -> rb.Transition:
    """Observation dimension 0 is always 0: the first layer's kernel row 0 gets no policy
    gradient (like Meta-World's constant observation dimensions)."""
    batch = random_batch(key, lead=())
    return batch._replace(
        obs=batch.obs.at[:, 0].set(0.0), next_obs=batch.next_obs.at[:, 0].set(0.0)
    )


def kernel_row0(state):
    return np.asarray(state.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"][0])


def test_decoupled_penalty_moves_a_zero_gradient_coordinate_by_exactly_lr_times_its_gradient():
    """SPEC section 6: Adam never sees the penalty, so a coordinate without policy gradient
    moves by exactly `lr * d(penalty)/dw = lr * 2 s w` per step (hand-computed), and Adam's
    moments of it stay zero."""
    sac = make_sac(TINY_SAC, OBS, ACT, regulariser=l2_regulariser(decoupled=True))
    state, s, lr = sac.init(jax.random.key(0)), 0.5, TINY_SAC.lr
    expected = kernel_row0(state)
    for step in range(3):
        state, _ = sac.update(state, dead_input_batch(jax.random.key(step)), jax.random.key(9), s)
        expected = expected - lr * (2 * s * expected)
        np.testing.assert_allclose(kernel_row0(state), expected, rtol=1e-6)
    mu = state.actor_opt_state[0].mu["params"]["MLP_0"]["Dense_0"]["kernel"][0]
    np.testing.assert_array_equal(mu, 0.0)


def test_penalty_through_adam_moves_a_zero_gradient_coordinate_at_the_full_learning_rate():
    """The literal form (`omega_through_adam`): Adam's first step is `lr * g / (|g| + eps)`, so
    even a tiny penalty moves the coordinate by about `lr` (the damage SPEC section 6 names)."""
    sac = make_sac(TINY_SAC, OBS, ACT, regulariser=l2_regulariser(decoupled=False))
    state, s, lr = sac.init(jax.random.key(0)), 1e-7, TINY_SAC.lr
    before = kernel_row0(state)
    state, _ = sac.update(state, dead_input_batch(jax.random.key(0)), jax.random.key(9), s)
    g = 2 * s * before
    np.testing.assert_allclose(kernel_row0(state), before - lr * g / (np.abs(g) + 1e-8), rtol=1e-5)
    assert np.abs(kernel_row0(state) - before).max() > 0.5 * lr


def test_regulariser_metrics_and_only_the_actor_moves():
    batch, key = random_batch(jax.random.key(1), lead=()), jax.random.key(2)
    plain = make_sac(TINY_SAC, OBS, ACT)
    state = plain.init(jax.random.key(0))
    s0, m0 = plain.update(state, batch, key)
    for decoupled in (True, False):
        hooked = make_sac(TINY_SAC, OBS, ACT, regulariser=l2_regulariser(decoupled))
        s1, _ = hooked.update(state, batch, key, jnp.float32(0.0))
        chex.assert_trees_all_close(s0, s1)  # a zero regulariser is plain SAC
        s2, m2 = hooked.update(state, batch, key, jnp.float32(10.0))
        expected = 10.0 * sum(jnp.sum(x**2) for x in jax.tree.leaves(state.actor_params))
        np.testing.assert_allclose(m2["regulariser"], expected, rtol=1e-5)
        np.testing.assert_allclose(m2["actor_loss"], m0["actor_loss"], rtol=1e-6)  # plain L(w)
        chex.assert_trees_all_close(s2.critic_params, s0.critic_params)  # critic untouched
        assert not np.allclose(kernel_row0(s2), kernel_row0(s0))
    # a loss scale c alone: Omega's gradient is c grad L, the ratio is c; the penalty adds c L
    scaled = make_sac(TINY_SAC, OBS, ACT, regulariser=l2_regulariser(True, loss_scale=0.25))
    _, m3 = scaled.update(state, batch, key, jnp.float32(0.0))
    np.testing.assert_allclose(m3["omega_grad_ratio"], 0.25, rtol=1e-5)
    np.testing.assert_allclose(m3["omega_pull_ratio"], 0.0, atol=1e-7)
    np.testing.assert_allclose(m3["regulariser"], 0.25 * m0["actor_loss"], rtol=1e-5)
    assert "omega_grad_ratio" not in m0


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean = jnp.array([[0.3, -0.5], [1.0, 0.0]])
    log_std = jnp.array([[-0.2, 0.1], [-1.0, 0.5]])
    action, log_prob = sample_tanh_gaussian(mean, log_std, jax.random.key(0))
    u = jnp.arctanh(action)
    std = jnp.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    expected = jnp.sum(gauss - jnp.log(1 - action**2), axis=-1)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-4)
    assert action.shape == (2, 2) and jnp.all(jnp.abs(action) < 1)


def test_polyak_moves_the_target_a_fraction_tau_toward_the_new_critic():
    """`Qbar <- tau Q' + (1 - tau) Qbar` (SPEC section 1), with `Q'` the critic after this
    update: the argument order of `optax.incremental_update` swapped gives another value."""
    tau = 0.25
    sac = make_sac(SACConfig(hidden=(16,), batch_size=B, tau=tau), OBS, ACT)
    state = sac.init(jax.random.key(0))
    target = jax.tree.map(lambda x: x + 1.0, state.target_critic_params)  # apart from Q
    state = state.replace(target_critic_params=target)
    new, _ = sac.update(state, task(random_batch(jax.random.key(1)), 0), jax.random.key(2))
    expected = jax.tree.map(lambda q, qbar: tau * q + (1 - tau) * qbar, new.critic_params, target)
    chex.assert_trees_all_close(new.target_critic_params, expected, rtol=1e-6, atol=1e-6)
