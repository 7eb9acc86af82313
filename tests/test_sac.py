"""SAC: vmapped update == loop over tasks, hand-computed target, determinism, the hook."""

from __future__ import annotations

import functools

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


def random_batch(seed, lead=(T,)) -> rb.Transition:
    """Transitions from numpy's generator (an eager `jax.random` call compiles)."""
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return rb.Transition(
        obs=f32(rng.normal(size=(*lead, B, OBS))),
        action=f32(rng.uniform(-1, 1, (*lead, B, ACT))),
        reward=f32(rng.normal(size=(*lead, B))),
        next_obs=f32(rng.normal(size=(*lead, B, OBS))),
        terminal=f32(rng.uniform(size=(*lead, B)) < 0.2),
    )


# Every test's SAC: one closure per function, so that a `[jit]` variant compiles each function
# once for the file (op by op in an `[eager]` variant); `independent_init` only enters `init`.
SAC = make_sac(TINY_SAC, OBS, ACT)
INDEPENDENT = make_sac(TINY_SAC, OBS, ACT, independent_init=True)
UPDATE = jax.jit(SAC.update)
INIT_STACKED = {
    independent: jax.jit(sac.init_stacked, static_argnums=1)
    for independent, sac in ((False, SAC), (True, INDEPENDENT))
}
STEP = make_multitask_step(SAC, B, num_updates=2)  # jitted, the state donated


@functools.cache
def initial_state(num_tasks=None):
    """One task's `init(key 0)`, or `num_tasks` tasks' independent `init_stacked(key 0)`, jitted,
    once for the tests below that do not test `init` itself."""
    if num_tasks is None:
        return jax.jit(SAC.init)(jax.random.key(0))
    return INIT_STACKED[True](jax.random.key(0), num_tasks)


def filled_replay():
    return rb.insert(rb.init_replay(T, 16, OBS, ACT), random_batch(1))


def test_vmapped_update_equals_loop_over_tasks():
    state = initial_state(T)  # the tasks' parameters differ
    batch = random_batch(1)
    keys = jax.random.split(jax.random.key(2), T)
    stacked, metrics = jax.jit(jax.vmap(SAC.update))(state, batch, keys)
    for t in range(T):
        single, single_metrics = UPDATE(task(state, t), task(batch, t), keys[t])
        chex.assert_trees_all_close(task(stacked, t), single, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(task(metrics, t), single_metrics, rtol=1e-5, atol=1e-6)


def test_multitask_step_equals_loop_of_sample_then_update():
    state, replay = INIT_STACKED[False](jax.random.key(0), T), filled_replay()
    sample_one = jax.jit(rb.sample_one, static_argnums=3)
    expected = state
    keys = jax.random.split(jax.random.key(3), (2, T))
    for g in range(2):
        new = []
        for t in range(T):
            k_sample, k_update = jax.random.split(keys[g, t])
            batch = sample_one(task(replay.data, t), replay.size[t], k_sample, B)
            new.append(UPDATE(task(expected, t), batch, k_update)[0])
        expected = jax.tree.map(lambda *xs: jnp.stack(xs), *new)
    result, metrics = STEP(state, replay, jax.random.key(3))
    chex.assert_trees_all_close(result, expected, rtol=1e-5, atol=1e-6)
    assert metrics["critic_loss"].shape == (T,)
    assert int(result.steps[0]) == 2


def _constant_agent(q_online, q_target, log_std):
    """Zero weights: Q(s, a) = bias per twin, pi = tanh(N(0, exp(log_std)^2)); Adam's moments
    zero (their initial value), log_alpha = -50 (`eval_shape` of `init`: traced, not run)."""
    shapes = jax.eval_shape(SAC.init, jax.random.key(0))
    state = jax.tree.map(lambda s: jnp.asarray(np.zeros(s.shape, s.dtype)), shapes)
    state = state.replace(log_alpha=jnp.float32(-50.0), action_mask=jnp.asarray(np.ones(ACT, bool)))
    critic, target, actor = state.critic_params, state.target_critic_params, state.actor_params
    last = f"Dense_{len(jax.tree.leaves(actor)) // 2 - 1}"
    critic["params"]["VmapQNetwork_0"]["MLP_0"][last]["bias"] = jnp.asarray(
        np.full((2, 1), q_online), jnp.float32
    )
    target["params"]["VmapQNetwork_0"]["MLP_0"][last]["bias"] = jnp.asarray(
        np.reshape(q_target, (2, 1)), jnp.float32
    )
    actor["params"]["MLP_0"][last]["bias"] = jnp.asarray(
        np.concatenate([np.zeros(ACT), np.full(ACT, log_std)]), jnp.float32
    )
    return state.replace(critic_params=critic, target_critic_params=target, actor_params=actor)


def constant_batch(reward, terminal) -> rb.Transition:
    """B transitions, `reward` and `terminal` tiled over them; observations 1, actions 0."""
    tile = lambda x: jnp.asarray(np.resize(np.asarray(x, np.float32), B))
    ones = jnp.asarray(np.ones((B, OBS), np.float32))
    return rb.Transition(
        ones, jnp.asarray(np.zeros((B, ACT), np.float32)), tile(reward), ones, tile(terminal)
    )


def test_critic_loss_matches_hand_computed_target():
    state = _constant_agent(q_online=0.5, q_target=(1.0, 3.0), log_std=-20.0)
    batch = constant_batch(reward=[1.0, 2.0], terminal=[0.0, 1.0])  # the pair, B / 2 times
    _, metrics = UPDATE(state, batch, jax.random.key(0))
    # alpha = e^-50 makes the entropy bonus vanish (|log pi| ~ 80), so with gamma = 0.99:
    # y = r + 0.99 * (1 - terminal) * min(1, 3) = [1 + 0.99, 2 + 0] = [1.99, 2.0]
    # loss = sum over the twins of mean((0.5 - y)^2) = 2 * (1.49^2 + 1.5^2) / 2 = 4.4701
    np.testing.assert_allclose(metrics["critic_loss"], 4.4701, rtol=1e-5)
    np.testing.assert_allclose(metrics["q_mean"], 0.5, rtol=1e-6)


def test_truncation_is_not_terminal_in_the_target():
    state = _constant_agent(q_online=0.0, q_target=(2.0, 2.0), log_std=-20.0)
    # truncated (terminal 0): y = 0.99 * 2 -> loss 2 * 1.98^2; terminal: y = 0 -> loss 0
    np.testing.assert_allclose(
        UPDATE(state, constant_batch(0.0, 0.0), jax.random.key(0))[1]["critic_loss"],
        2 * 1.98**2,
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        UPDATE(state, constant_batch(0.0, 1.0), jax.random.key(0))[1]["critic_loss"],
        0.0,
        atol=1e-6,
    )


def test_same_seed_gives_identical_parameters():
    replay = filled_replay()

    def run(seed):
        state = INIT_STACKED[False](jax.random.key(seed), T)
        for i in range(2):
            state, _ = STEP(state, replay, jax.random.key(100 + i))
        return jax.device_get(state)

    a, b, c = run(0), run(0), run(1)
    chex.assert_trees_all_equal(a.actor_params, b.actor_params)
    chex.assert_trees_all_equal(a.critic_params, b.critic_params)
    assert not np.allclose(
        a.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"],
        c.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"],
    )


def test_common_and_independent_initialisation():
    common = INIT_STACKED[False](jax.random.key(0), T)
    indep = INIT_STACKED[True](jax.random.key(0), T)
    for leaf in jax.tree.leaves(common.actor_params):
        assert leaf.shape[0] == T
        np.testing.assert_array_equal(leaf[0], leaf[2])
    kernel = indep.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])
    chex.assert_trees_all_equal(common.critic_params, common.target_critic_params)


def l2_regulariser(decoupled: bool) -> ActorRegulariser:
    """`c` and penalty `s ||w||^2` from `reg_inputs = (c, s)` (`reg`)."""
    return ActorRegulariser(
        loss_scale=lambda inputs: inputs[0],
        penalty=lambda params, inputs, obs, policy: (
            inputs[1] * sum(jnp.sum(x**2) for x in jax.tree.leaves(params))
        ),
        decoupled=decoupled,
    )


def reg(s, c=0.0):
    """The `reg_inputs` of `l2_regulariser`: loss scale `c`, penalty scale `s`."""
    return jnp.float32(c), jnp.float32(s)


HOOKED = {d: make_sac(TINY_SAC, OBS, ACT, regulariser=l2_regulariser(d)) for d in (True, False)}
HOOKED_UPDATE = {d: jax.jit(sac.update) for d, sac in HOOKED.items()}
HELD_UPDATE = jax.jit(
    make_sac(TINY_SAC, OBS, ACT, regulariser=l2_regulariser(True)._replace(ratio=0.1)).update
)


def dead_input_batch(seed) -> rb.Transition:
    """Observation dimension 0 is always 0: the first layer's kernel row 0 gets no policy
    gradient (like Meta-World's constant observation dimensions)."""
    batch = random_batch(seed, lead=())
    dead = jnp.asarray(np.arange(OBS) > 0, jnp.float32)
    return batch._replace(obs=batch.obs * dead, next_obs=batch.next_obs * dead)


def kernel_row0(state):
    return np.asarray(state.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"][0])


def test_decoupled_penalty_moves_a_zero_gradient_coordinate_by_exactly_lr_times_its_gradient():
    """SPEC section 6: Adam never sees the penalty, so a coordinate without policy gradient
    moves by exactly `lr * d(penalty)/dw = lr * 2 s w` per step (hand-computed), and Adam's
    moments of it stay zero."""
    state, s, lr, update = initial_state(), 0.5, TINY_SAC.lr, HOOKED_UPDATE[True]
    expected = kernel_row0(state)
    for step in range(2):
        state, _ = update(state, dead_input_batch(step), jax.random.key(9), reg(s))
        expected = expected - lr * (2 * s * expected)
        np.testing.assert_allclose(kernel_row0(state), expected, rtol=1e-6)
    mu = state.actor_opt_state[0].mu["params"]["MLP_0"]["Dense_0"]["kernel"][0]
    np.testing.assert_array_equal(mu, 0.0)


def test_penalty_through_adam_moves_a_zero_gradient_coordinate_at_the_full_learning_rate():
    """The literal form (`omega_through_adam`): Adam's first step is `lr * g / (|g| + eps)`, so
    even a tiny penalty moves the coordinate by about `lr` (the damage SPEC section 6 names)."""
    state, s, lr = initial_state(), 1e-7, TINY_SAC.lr
    before = kernel_row0(state)
    state, _ = HOOKED_UPDATE[False](state, dead_input_batch(0), jax.random.key(9), reg(s))
    g = 2 * s * before
    np.testing.assert_allclose(kernel_row0(state), before - lr * g / (np.abs(g) + 1e-8), rtol=1e-5)
    assert np.abs(kernel_row0(state) - before).max() > 0.5 * lr


def test_regulariser_metrics_and_only_the_actor_moves():
    batch, key = random_batch(1, lead=()), jax.random.key(2)
    state = initial_state()
    s0, m0 = UPDATE(state, batch, key)
    for decoupled in (True, False):
        hooked = HOOKED_UPDATE[decoupled]
        s1, _ = hooked(state, batch, key, reg(0.0))
        chex.assert_trees_all_close(s0, s1)  # a zero regulariser is plain SAC
        s2, m2 = hooked(state, batch, key, reg(10.0))
        expected = 10.0 * sum(jnp.sum(x**2) for x in jax.tree.leaves(state.actor_params))
        np.testing.assert_allclose(m2["regulariser"], expected, rtol=1e-5)
        np.testing.assert_allclose(m2["actor_loss"], m0["actor_loss"], rtol=1e-6)  # plain L(w)
        chex.assert_trees_all_close(s2.critic_params, s0.critic_params)  # critic untouched
        assert not np.allclose(kernel_row0(s2), kernel_row0(s0))
    # a loss scale c alone: Omega's gradient is c grad L, the ratio is c; the penalty adds c L
    _, m3 = HOOKED_UPDATE[True](state, batch, key, reg(0.0, c=0.25))
    np.testing.assert_allclose(m3["omega_grad_ratio"], 0.25, rtol=1e-5)
    np.testing.assert_allclose(m3["omega_pull_ratio"], 0.0, atol=1e-7)
    np.testing.assert_allclose(m3["regulariser"], 0.25 * m0["actor_loss"], rtol=1e-5)
    assert "omega_grad_ratio" not in m0


def test_a_held_ratio_rescales_the_decoupled_step_to_that_multiple_of_the_policy_gradient():
    """`camrl.transfer_ratio` (`ActorRegulariser.ratio = 0.1`): the recorded parameter-space
    ratio is 0.1 whatever the penalty's own strength, and a coordinate without policy gradient
    moves by `lr * 2 s w` (the unheld step) times `0.1 / (unheld ratio)`; a zero penalty stays
    zero."""
    state, lr = initial_state(), TINY_SAC.lr
    batch, key = dead_input_batch(3), jax.random.key(4)
    before = kernel_row0(state)
    for s in (1e-4, 10.0):
        _, m_free = HOOKED_UPDATE[True](state, batch, key, reg(s))
        held, m_held = HELD_UPDATE(state, batch, key, reg(s))
        np.testing.assert_allclose(m_held["omega_pull_ratio"], 0.1, rtol=1e-5)
        factor = 0.1 / float(m_free["omega_pull_ratio"])
        expected = before - lr * factor * 2 * s * before  # the decoupled step, held
        np.testing.assert_allclose(kernel_row0(held), expected, rtol=1e-6)
        np.testing.assert_allclose(m_held["regulariser"], factor * m_free["regulariser"], rtol=1e-5)
    zero, m_zero = HELD_UPDATE(state, batch, key, reg(0.0))
    plain = UPDATE(state, batch, key)[0]
    chex.assert_trees_all_close(zero.actor_params, plain.actor_params, rtol=1e-5, atol=1e-8)
    assert float(m_zero["omega_pull_ratio"]) == 0.0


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
    sac = make_sac(SACConfig(hidden=TINY_SAC.hidden, batch_size=B, tau=tau), OBS, ACT)
    state = initial_state()  # tau does not enter `init`
    target = jax.tree.map(lambda x: x + 1.0, state.target_critic_params)  # apart from Q
    state = state.replace(target_critic_params=target)
    new, _ = jax.jit(sac.update)(state, random_batch(1, lead=()), jax.random.key(2))
    expected = jax.tree.map(lambda q, qbar: tau * q + (1 - tau) * qbar, new.critic_params, target)
    chex.assert_trees_all_close(new.target_critic_params, expected, rtol=1e-6, atol=1e-6)
