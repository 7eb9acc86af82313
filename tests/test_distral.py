"""Distral (SAC form): the losses by hand and from the networks, vmap == loop, pi_0's update,
every parameter group trained, masks, sharding."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import TINY_SAC, task
from jax.sharding import PartitionSpec
from test_shared_sac import filled, np_mlp, random_state

from camrl_jax import replay as rb
from camrl_jax.baselines.distral import (
    actor_loss_of,
    critic_loss_of,
    discrete_terms,
    distillation_loss_of,
    kl_and_entropy,
    make_distral,
    make_distral_functions,
    regularised_value,
)
from camrl_jax.config import DistralConfig
from camrl_jax.nets import sample_tanh_gaussian, tanh_gaussian_log_prob
from camrl_jax.sharding import task_mesh

T, OBS, B = 3, 5, 8
# Networks: TINY_SAC; continuous, one common initialisation of all tasks (an independent one
# costs many eager random ops under JAX_DISABLE_JIT); discrete, random parameters distinct per
# task (`initial_state`).
# Large Distral coefficients, so the pi_0 and entropy terms are far from negligible:
DCFG = DistralConfig(alpha=0.5, inv_beta=0.2, lr=1e-3)
C_ENT, C_0 = 0.2, 0.1
# discrete, 4 actions: task 0 all valid, task 1 the first 3, task 2 the first 2
MASKS = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0]], bool)


def random_batch(seed, discrete) -> rb.Transition:
    """Transitions `[T, B, ...]` from numpy's generator (no eager JAX random ops to compile)."""
    rng = np.random.default_rng(seed)
    if discrete:
        action = rng.integers(0, 2, (T, B), dtype=np.int32)  # valid for every task
    else:
        action = rng.uniform(-1, 1, (T, B, ACT_DIM[False])).astype(np.float32)
    normal = lambda *shape: rng.normal(size=shape).astype(np.float32)
    return rb.Transition(
        obs=jnp.asarray(normal(T, B, OBS)),
        action=jnp.asarray(action),
        reward=jnp.asarray(normal(T, B)),
        next_obs=jnp.asarray(normal(T, B, OBS)),
        terminal=jnp.asarray((rng.uniform(size=(T, B)) < 0.3).astype(np.float32)),
    )


KEY = jax.random.key(3)
ACT_DIM = {False: 2, True: 4}
FUNCTIONS = {  # built once, so each jitted function compiles once for the whole module
    discrete: make_distral_functions(TINY_SAC, DCFG, OBS, ACT_DIM[discrete], discrete=discrete)
    for discrete in (False, True)
}
AGENTS = {
    discrete: make_distral(TINY_SAC, DCFG, OBS, ACT_DIM[discrete], discrete=discrete)
    for discrete in (False, True)
}
UPDATE = {discrete: jax.jit(f.update) for discrete, f in FUNCTIONS.items()}


@functools.cache
def initial_state(discrete):
    """Continuous: `init(key 0, T)` jitted (op by op in an `[eager]` variant; its common
    initialisation is checked below). Discrete: a state of `init`'s shapes (`eval_shape`: traced,
    not run) with numpy-drawn parameters, distinct per task, the optimisers' moments zero (their
    initial value) and `MASKS` (a real `init` runs its random initialisers op by op)."""
    if not discrete:
        return jax.jit(FUNCTIONS[False].init, static_argnums=1)(jax.random.key(0), T)
    init = functools.partial(FUNCTIONS[True].init, num_tasks=T, action_mask=MASKS)
    shapes = jax.eval_shape(init, jax.random.key(0))
    tasks = random_state(shapes.tasks).replace(action_mask=jnp.asarray(MASKS))
    distilled = filled(shapes.distilled, seed=3, scale=0.0)
    return shapes.replace(
        tasks=tasks, distilled=distilled.replace(params=filled(shapes.distilled.params, seed=4))
    )


def numpy_discrete_losses(logits, logits_0, q_next, q_now, q_taken, reward, terminal, mask):
    """The Distral formulas in numpy, exact over the valid actions: `logits, logits_0 [B, A]` at
    s (actor loss, distillation) and at s' (value) stacked as `[2, B, A]`; `q_next` target twin
    Q at s' `[2, B, A]`; `q_now` twin Q at s `[2, B, A]`; `q_taken [2, B]`."""
    gamma = TINY_SAC.gamma

    def log_softmax(x):  # over the valid actions; masked entries 0 (their probability is 0)
        shifted = np.where(mask, x, -np.inf) - x[..., mask].max(-1, keepdims=True)
        log_norm = np.log(np.exp(shifted).sum(-1, keepdims=True))
        return np.where(mask, shifted - log_norm, 0.0)

    def expect(p, f):
        return (np.where(mask, p, 0.0) * f).sum(-1)

    (lp_s, lp_next), (lp0_s, lp0_next) = log_softmax(logits), log_softmax(logits_0)
    p_s, p_next = np.exp(lp_s), np.exp(lp_next)
    value = expect(p_next, q_next.min(0) + C_0 * lp0_next - C_ENT * lp_next)
    y = reward + gamma * (1 - terminal) * value
    return {
        "critic_loss": ((q_taken - y) ** 2).mean(-1).sum(),
        "actor_loss": expect(p_s, C_ENT * lp_s - C_0 * lp0_s - q_now.min(0)).mean(),
        "distill_loss": -expect(p_s, lp0_s).mean(),
        "kl_to_pi0": expect(p_s, lp_s - lp0_s).mean(),
        "entropy": -expect(p_s, lp_s).mean(),
    }


def pure_discrete_losses(logits, logits_0, q_next, q_now, q_taken, reward, terminal, mask):
    """The same through the module's pure functions."""
    next_terms = discrete_terms(logits[1], logits_0[1], q_next.min(0), mask)
    terms = discrete_terms(logits[0], logits_0[0], q_now.min(0), mask)
    value = regularised_value(next_terms, C_0, C_ENT)
    kl, entropy = kl_and_entropy(terms)
    return {
        "critic_loss": critic_loss_of(q_taken, reward, terminal, value, TINY_SAC.gamma),
        "actor_loss": actor_loss_of(terms, C_0, C_ENT),
        "distill_loss": distillation_loss_of(terms.weight, terms.log_pi0),
        "kl_to_pi0": kl,
        "entropy": entropy,
    }


@pytest.mark.pure
def test_discrete_losses_on_a_hand_computed_example():
    """2 states, 3 actions of which the last is masked out (its huge logit must not count)."""
    mask = np.array([True, True, False])
    logits = np.array(
        [[[1.0, 0.0, 9.0], [0.5, 0.5, -3.0]], [[-1.0, 2.0, 9.0], [0.0, 1.0, 0.0]]], np.float32
    )  # [s / s', B, A]
    logits_0 = np.array(
        [[[0.0, 1.0, 9.0], [2.0, 0.0, 1.0]], [[0.0, 0.0, 9.0], [1.0, -1.0, 4.0]]], np.float32
    )
    q_next = np.array([[[1.0, 2.0, 50.0], [0.0, 3.0, 50.0]], [[2.0, 1.0, 50.0], [1.0, 4.0, 50.0]]])
    q_now = np.array([[[0.5, -1.0, 50.0], [2.0, 1.0, 50.0]], [[1.5, 0.0, 50.0], [1.0, 3.0, 50.0]]])
    q_taken = np.array([[0.3, 1.2], [0.1, 0.9]])
    reward, terminal = np.array([1.0, -0.5]), np.array([0.0, 1.0])
    args = (logits, logits_0, q_next, q_now, q_taken, reward, terminal, mask)
    expected = numpy_discrete_losses(*args)
    got = jax.jit(pure_discrete_losses)(*(jnp.asarray(x, jnp.float32) for x in args))
    for name, value in expected.items():
        np.testing.assert_allclose(got[name], value, rtol=1e-5, atol=1e-6, err_msg=name)
    # spot check by hand: state 1, s': pi = softmax(0, 1), pi_0 = softmax(1, -1), min Q = (0, 3)
    p, p0 = np.exp([0, 1]) / np.exp([0, 1]).sum(), np.exp([1, -1]) / np.exp([1, -1]).sum()
    v1 = np.sum(p * (np.array([0.0, 3.0]) + C_0 * np.log(p0) - C_ENT * np.log(p)))
    value_of = lambda *x: regularised_value(discrete_terms(*x), C_0, C_ENT)
    value = jax.jit(value_of)(logits[1], logits_0[1], jnp.min(q_next, 0), mask)
    np.testing.assert_allclose(value[1], v1, rtol=1e-5)


def np_actor(params, obs, discrete):
    """The actor written out (float64): logits, or the mean and clamped log-std."""
    out = np_mlp(params["params"]["MLP_0"], obs)
    if discrete:
        return out
    return out[..., : ACT_DIM[False]], np.clip(out[..., ACT_DIM[False] :], -20.0, 2.0)


def np_critic(params, obs, action=None):
    """The twin critic written out, each twin from its own slice: `[2, B]` or `[2, B, A]`."""
    x = obs if action is None else np.concatenate([obs, action], -1)
    twins = params["params"]["VmapQNetwork_0"]["MLP_0"]
    q = np.stack([np_mlp(task(twins, k), x) for k in range(2)])
    return q if action is None else q[..., 0]


def assert_trains_every_parameter_group(state, new, metrics):
    """One step changed every leaf of every task's actor, critic and target critic and of
    pi_0, kept them finite, and reported the `[T]` metrics."""
    assert set(metrics) == {
        "critic_loss",
        "actor_loss",
        "distill_loss",
        "kl_to_pi0",
        "entropy",
        "q_mean",
    }
    assert all(m.shape == (T,) and np.isfinite(m).all() for m in metrics.values())
    groups = {
        "actor": (state.tasks.actor_params, new.tasks.actor_params),
        "critic": (state.tasks.critic_params, new.tasks.critic_params),
        "target": (state.tasks.target_critic_params, new.tasks.target_critic_params),
        "pi0": (state.distilled.params, new.distilled.params),
    }
    for name, (before, after) in groups.items():
        for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
            assert np.isfinite(b).all(), name
            if name == "pi0":
                assert not np.array_equal(a, b), name
            else:  # every task's copy of the leaf moved
                assert all(not np.array_equal(a[t], b[t]) for t in range(T)), name
    np.testing.assert_array_equal(new.tasks.steps, 1)


@pytest.mark.pure
def test_discrete_update_matches_the_formulas_on_network_outputs():
    """`task_update`'s metrics and pi_0's distillation loss equal the numpy formulas applied to
    the networks written out (the actor loss after this step's critic update); the step
    trains every parameter group."""
    state = initial_state(True)
    batch = random_batch(1, True)
    keys = jax.random.split(jax.random.key(2), T)
    new, metrics = UPDATE[True](state, batch, keys)
    old_tasks, new_tasks, pi0 = jax.device_get((state.tasks, new.tasks, state.distilled.params))
    for t in (0, 1, 2):
        old, one, b = task(old_tasks, t), task(new_tasks, t), task(batch, t)
        obs, next_obs = np.asarray(b.obs, np.float64), np.asarray(b.next_obs, np.float64)
        both = np.stack([obs, next_obs])
        q_taken = np_critic(old.critic_params, obs)[:, np.arange(B), np.asarray(b.action)]
        expected = numpy_discrete_losses(
            np_actor(old.actor_params, both, True),
            np_actor(pi0, both, True),
            np_critic(old.target_critic_params, next_obs),
            np_critic(one.critic_params, obs),
            q_taken,
            np.asarray(b.reward, np.float64),
            np.asarray(b.terminal, np.float64),
            MASKS[t],
        )
        for name, value in expected.items():
            np.testing.assert_allclose(metrics[name][t], value, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(metrics["q_mean"][t], np.mean(q_taken), rtol=1e-5)
    assert_trains_every_parameter_group(state, new, metrics)


@pytest.mark.pure
def test_tanh_gaussian_log_prob_of_a_given_action():
    mean = jnp.array([[0.3, -0.5], [1.0, 0.0]])
    log_std = jnp.array([[-0.2, 0.1], [-1.0, 0.5]])
    action, log_prob = jax.jit(sample_tanh_gaussian)(mean, log_std, jax.random.key(0))
    log_prob_of = jax.jit(tanh_gaussian_log_prob)
    np.testing.assert_allclose(log_prob_of(mean, log_std, action), log_prob, rtol=1e-4, atol=1e-4)
    on_bounds = log_prob_of(mean, log_std, jnp.array([[1.0, -1.0], [1.0, 0.2]]))
    assert np.isfinite(on_bounds).all()


def continuous_log_density(mean, log_std, action):
    """`log tanh-N(a; mean, std)` written out: Gaussian at `atanh(a)` minus `log(1 - a^2)`."""
    u, std = np.arctanh(action), np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.sum(gauss - np.log(1 - action**2), axis=-1)


@pytest.mark.pure
def test_continuous_losses_match_a_formula_from_the_networks():
    """Tanh-Gaussian: one reparameterised sample per state, the density of a squashed action
    written out (Gaussian at `atanh(a)` minus `log(1 - a^2)`); the actor loss after this step's
    critic update; distillation on the actions the actor loss drew; the step trains every
    parameter group."""
    state = initial_state(False)
    batch = random_batch(1, False)
    keys = jax.random.split(jax.random.key(2), T)
    new, metrics = UPDATE[False](state, batch, keys)
    old_tasks, new_tasks, pi0 = jax.device_get((state.tasks, new.tasks, state.distilled.params))
    for t in (0, 2):
        old, one = task(old_tasks, t), task(new_tasks, t)
        b = jax.tree.map(lambda x: np.asarray(x, np.float64), task(batch, t))
        k_critic, k_actor = jax.random.split(keys[t])

        def sample(params, obs, key):
            mean, log_std = np_actor(params, obs, False)
            eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
            action = np.tanh(mean + np.exp(log_std) * eps)
            return action, continuous_log_density(mean, log_std, action)

        a_next, log_pi_next = sample(old.actor_params, b.next_obs, k_critic)
        log_pi0_next = continuous_log_density(*np_actor(pi0, b.next_obs, False), a_next)
        q_next = np_critic(old.target_critic_params, b.next_obs, a_next).min(0)
        value = q_next + C_0 * log_pi0_next - C_ENT * log_pi_next
        y = b.reward + TINY_SAC.gamma * (1 - b.terminal) * value
        q = np_critic(old.critic_params, b.obs, b.action)
        critic_loss = np.sum(np.mean((q - y) ** 2, -1))

        a, log_pi = sample(old.actor_params, b.obs, k_actor)
        log_pi0 = continuous_log_density(*np_actor(pi0, b.obs, False), a)
        q_min = np_critic(one.critic_params, b.obs, a).min(0)
        actor_loss = np.mean(C_ENT * log_pi - C_0 * log_pi0 - q_min)
        np.testing.assert_allclose(metrics["critic_loss"][t], critic_loss, rtol=1e-4)
        np.testing.assert_allclose(metrics["actor_loss"][t], actor_loss, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(metrics["distill_loss"][t], -np.mean(log_pi0), rtol=1e-4)
        np.testing.assert_allclose(metrics["kl_to_pi0"][t], np.mean(log_pi - log_pi0), rtol=1e-4)
        np.testing.assert_allclose(metrics["entropy"][t], -np.mean(log_pi), rtol=1e-4, atol=1e-5)
    assert_trains_every_parameter_group(state, new, metrics)


@pytest.mark.pure
def test_vmapped_task_update_equals_loop_and_pi0_learns_from_distillation_only():
    """The per-task part of `update` is each task's `task_update` alone (pi_0 given); pi_0's new
    parameters are one Adam step on the gradient of the distillation loss and nothing else.
    Discrete, so the masks differ per task; the parameters are distinct per task."""
    distral, state = FUNCTIONS[True], initial_state(True)
    batch = random_batch(1, True)
    keys = jax.random.split(jax.random.key(2), T)
    new, metrics = UPDATE[True](state, batch, keys)
    pi0 = state.distilled.params
    task_update, targets = jax.jit(distral.task_update), []
    for t in range(T):
        single, single_metrics, target = task_update(
            task(state.tasks, t), pi0, task(batch, t), keys[t]
        )
        chex.assert_trees_all_close(task(new.tasks, t), single, rtol=1e-5, atol=1e-6)
        for name, value in single_metrics.items():
            np.testing.assert_allclose(metrics[name][t], value, rtol=1e-5, atol=1e-6)
        targets.append(target)

    targets = jnp.stack(targets)
    loss = lambda p: distral.distillation_losses(p, batch.obs, targets, state.tasks.action_mask)
    (mean_loss, per_task), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(pi0)
    np.testing.assert_allclose(metrics["distill_loss"], per_task, rtol=1e-5)
    np.testing.assert_allclose(mean_loss, jnp.mean(per_task), rtol=1e-6)
    assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(grads))
    adam = lambda g, opt_state, p: optax.apply_updates(
        p, optax.adam(DCFG.lr).update(g, opt_state)[0]
    )
    adam_step = jax.jit(adam)(grads, state.distilled.opt_state, pi0)
    chex.assert_trees_all_close(new.distilled.params, adam_step, rtol=1e-5, atol=1e-7)


def test_agent_make_update_equals_a_loop_of_sample_then_update():
    """`make_update(B, 2)`: two steps, each `rb.sample` (keys `[T]`) then `update`; metrics are
    the means over the steps. Discrete (the scan and sampling do not depend on the kind)."""
    agent, state = AGENTS[True], initial_state(True)
    replay = rb.init_replay(T, 16, OBS, 4, discrete=True)
    replay = rb.insert(replay, random_batch(1, True))
    new, metrics = jax.jit(agent.make_update(B, 2))(state, replay, KEY)
    expected, history = state, []
    for key in jax.random.split(KEY, 2):
        k_sample, k_update = jax.random.split(key)
        batch = rb.sample(replay, jax.random.split(k_sample, T), B)
        expected, step_metrics = UPDATE[True](expected, batch, jax.random.split(k_update, T))
        history.append(step_metrics)
    # Adam divides by sqrt(v): float rounding in tiny gradients moves a step by up to ~1% of lr
    chex.assert_trees_all_close(new, expected, rtol=1e-5, atol=1e-5)
    for name, value in metrics.items():
        mean = np.mean([m[name] for m in history], axis=0)
        np.testing.assert_allclose(value, mean, rtol=1e-4, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(new.tasks.steps, 2)


def test_masked_actions_are_never_chosen():
    agent, state = AGENTS[True], initial_state(True)
    obs = random_batch(1, True).obs  # [T, B, OBS]
    greedy = agent.act_deterministic(state, obs)
    actions = jnp.concatenate(
        [
            agent.act(state, obs, jax.random.split(key, T))
            for key in jax.random.split(jax.random.key(2), 4)
        ],
        axis=1,
    )  # [T, 4 B]
    assert actions.dtype == jnp.int32 and actions.shape == (T, 4 * B)
    for t in range(T):
        assert MASKS[t][np.asarray(actions[t])].all()
        assert MASKS[t][np.asarray(greedy[t])].all()
    assert len(np.unique(np.asarray(actions[0]))) > 2  # task 0 does use its other actions


def test_continuous_actions_common_init_and_sharding():
    agent = AGENTS[False]
    state = agent.shard(initial_state(False), task_mesh(T))
    for leaf in jax.tree.leaves(state.tasks.actor_params):
        np.testing.assert_array_equal(leaf[0], leaf[2])  # one common initialisation
    obs = random_batch(1, False).obs
    actions = agent.act(state, obs, jax.random.split(jax.random.key(2), T))
    greedy = agent.act_deterministic(state, obs)
    assert actions.shape == greedy.shape == (T, B, 2)
    assert np.all(np.abs(actions) <= 1) and np.all(np.abs(greedy) <= 1)
    assert not np.allclose(actions, greedy)
    for leaf in jax.tree.leaves(state.tasks):
        assert leaf.sharding.spec == PartitionSpec("tasks")
    for leaf in jax.tree.leaves(state.distilled):
        assert leaf.sharding.spec == PartitionSpec()
