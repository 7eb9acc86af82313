"""Shared-network SAC (MT-SAC, MH-SAC, PCGrad): the task-conditioned networks by hand, per-task
losses against a loop over tasks, one update of each variant, and action masks."""

from __future__ import annotations

import functools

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


def random_batch(seed, discrete=False, num_tasks=T) -> rb.Transition:
    """Transitions `[T, B, ...]` from numpy's generator (an eager `jax.random` call compiles);
    each task's discrete actions are among its valid ones."""
    rng = np.random.default_rng(seed)
    if discrete:
        action = np.stack([rng.choice(np.flatnonzero(m), B) for m in MASKS[:num_tasks]])
        action = jnp.asarray(action, jnp.int32)
    else:
        action = jnp.asarray(rng.uniform(-1, 1, (num_tasks, B, ACT)), jnp.float32)
    normal = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    return rb.Transition(
        obs=normal(num_tasks, B, OBS),
        action=action,
        reward=normal(num_tasks, B),
        next_obs=normal(num_tasks, B, OBS),
        terminal=jnp.asarray(rng.uniform(size=(num_tasks, B)) < 0.3, jnp.float32),
    )


def filled(shapes, seed, scale=0.3):
    """Arrays of the `ShapeDtypeStruct`s `shapes` from numpy: floats `scale * N(0, 1)`, PRNG keys
    key 0 (PCGrad's: `pcgrad(0)` starts from it), the rest zero (a real `init` compiles every
    initialiser op eagerly under JAX_DISABLE_JIT)."""
    rng = np.random.default_rng(seed)

    def fill(s):
        if jax.dtypes.issubdtype(s.dtype, jax.dtypes.prng_key):
            assert s.shape == ()
            return jax.random.key(0)
        if jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.asarray(scale * rng.normal(size=s.shape), s.dtype)
        return jnp.asarray(np.zeros(s.shape, s.dtype))

    return jax.tree.map(fill, shapes)


def random_state(shapes, seed=0):
    """A state of the `ShapeDtypeStruct`s `shapes` (`eval_shape` of an `init`): numpy-drawn
    actor, critic and target critic parameters (each its own draw), every other leaf zero, the
    optimisers' moments among them (their initial value)."""
    params = ("actor_params", "critic_params", "target_critic_params")
    new = {name: filled(getattr(shapes, name), seed + i) for i, name in enumerate(params)}
    return filled(shapes, seed, scale=0.0).replace(**new)


def random_params(module, *args, seed=0, scale=0.3):
    """Parameters of `module.init(key, *args)` (`eval_shape`: traced, not run), `filled`."""
    return filled(jax.eval_shape(module.init, jax.random.key(0), *args), seed, scale)


def np_mlp(layers, x):
    """The flax MLP written out in float64 numpy: ReLU Dense layers, then a linear one."""
    names = sorted(layers, key=lambda name: int(name.split("_")[1]))
    x = np.asarray(x, np.float64)
    for name in names:
        x = x @ np.asarray(layers[name]["kernel"], np.float64) + np.asarray(layers[name]["bias"])
        x = np.maximum(x, 0.0) if name != names[-1] else x
    return x


def task_slice(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def one_hot(task, num_tasks=T):
    return np.eye(num_tasks)[np.asarray(task)]


def np_actor(params, obs, task, discrete=False):
    """MT-SAC's actor by hand: logits, or `(mean, log_std)` with the log-std clamped."""
    out = np_mlp(params["params"]["TaskConditionedMLP_0"], np.hstack([obs, one_hot(task)]))
    return out if discrete else (out[:, :ACT], np.clip(out[:, ACT:], -20.0, 2.0))


def np_critic(params, obs, action, task):
    """MT-SAC's twin critic by hand, each twin from its own slice: `[2, N]` or `[2, N, A]`."""
    twins = jax.device_get(params["params"]["VmapTaskConditionedQ_0"]["TaskConditionedMLP_0"])
    x = np.hstack([obs, one_hot(task)] + ([] if action is None else [action]))
    q = np.stack([np_mlp(task_slice(twins, i), x) for i in range(2)])
    return q if action is None else q[..., 0]


@pytest.mark.pure
def test_one_hot_task_input_of_actor_and_critic():
    nets = networks()
    actor, critic = jax.jit(nets.actor.apply), jax.jit(nets.critic.apply)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(6, OBS)), jnp.float32)
    action = jnp.asarray(rng.uniform(-1, 1, (6, ACT)), jnp.float32)
    task = jnp.array([0, 1, 2, 0, 1, 2])
    actor_params = random_params(nets.actor, obs, task)
    layers = actor_params["params"]["TaskConditionedMLP_0"]
    assert layers["Dense_0"]["kernel"].shape == (OBS + T, 16)
    mean, log_std = actor(actor_params, obs, task)
    expected_mean, expected_log_std = np_actor(actor_params, obs, task)
    np.testing.assert_allclose(mean, expected_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, expected_log_std, rtol=1e-5, atol=1e-6)
    same_obs = actor(actor_params, jnp.repeat(obs[:1], T, 0), jnp.arange(T))[0]
    assert not np.allclose(same_obs[0], same_obs[1])  # the task index changes the output

    critic_params = random_params(nets.critic, obs, action, task, seed=1)
    np.testing.assert_allclose(
        critic(critic_params, obs, action, task),
        np_critic(critic_params, obs, action, task),
        rtol=1e-5,
        atol=1e-6,
    )


@pytest.mark.pure
def test_heads_select_the_tasks_output_layer():
    nets = networks(heads=True)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(6, OBS)), jnp.float32)
    task = jnp.array([2, 0, 1, 1, 0, 2])
    params = random_params(nets.actor, obs, task)
    layers = jax.device_get(params["params"]["TaskConditionedMLP_0"])  # numpy, for the slices
    assert layers[LAST]["kernel"].shape == (16, T * 2 * ACT)
    mean, log_std = jax.jit(nets.actor.apply)(params, obs, task)
    x = np.hstack([obs, one_hot(task)])
    for n, t in enumerate(np.asarray(task)):
        head = dict(layers)  # the t-th output head: columns t*2A .. (t+1)*2A of the last layer
        cols = slice(t * 2 * ACT, (t + 1) * 2 * ACT)
        head[LAST] = {
            "kernel": layers[LAST]["kernel"][:, cols],
            "bias": layers[LAST]["bias"][cols],
        }
        out = np_mlp(head, x[n])
        np.testing.assert_allclose(mean[n], out[:ACT], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(log_std[n], np.clip(out[ACT:], -20, 2), rtol=1e-5, atol=1e-6)


LOSS_CFG = SACConfig(hidden=(16, 16), batch_size=B, target_entropy_scale=0.7)
LOG_ALPHA = (-1.0, 0.0, 0.5)  # distinct per-task temperatures


def loss_functions(nets, discrete):
    """The shared agent's functions on `nets` (built for T tasks) with `LOSS_CFG`."""
    act_dim = NUM_ACTIONS if discrete else ACT
    return make_shared_sac_functions(LOSS_CFG, OBS, act_dim, T, nets, discrete=discrete)


def state_of(actor_params, critic_params, target_params, discrete) -> SharedSACState:
    """The part of a `SharedSACState` the losses read (no optimiser states): `LOG_ALPHA` and,
    discrete, `MASKS`."""
    mask = MASKS if discrete else np.ones((T, ACT), bool)
    return SharedSACState(
        actor_params, critic_params, target_params, jnp.array(LOG_ALPHA), None, None, None,
        jnp.zeros((), jnp.int32), jnp.asarray(mask),
    )  # fmt: skip


def np_log_softmax(logits, mask):
    """`log pi` over the valid actions (0 at the others, whose probability is 0)."""
    valid = np.where(mask, logits, -np.inf)
    shifted = valid - valid.max(-1, keepdims=True)
    return np.where(mask, shifted - np.log(np.exp(shifted).sum(-1, keepdims=True)), 0.0)


def np_tanh_gaussian(mean, log_std, eps):
    """`a = tanh(u)`, `u = mean + std eps`, and `log pi(a)`: the Gaussian density of `u` minus
    `log(1 - tanh(u)^2)` (as `2 (log 2 - u - softplus(-2u))`, finite where tanh saturates)."""
    std = np.exp(log_std)
    u = mean + std * eps
    gauss = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    log_det = 2.0 * (np.log(2.0) - u - np.logaddexp(0.0, -2.0 * u))
    return np.tanh(u), np.sum(gauss - log_det, -1)


def reference_losses(actor, critic, cfg, state, batch, critic_keys, actor_keys, discrete):
    """Single-task SAC's losses of each task `t` on its rows, as a loop, in float64 numpy;
    `actor(params, obs, task)` and `critic(params, obs, action | None, task)` are the networks
    written out; continuous actions use each task's key's `N(0, 1)` draw."""
    f64 = lambda x: np.asarray(x, np.float64)
    batch, log_alphas = jax.tree.map(f64, batch), f64(state.log_alpha)
    params = jax.device_get((state.actor_params, state.critic_params, state.target_critic_params))
    actor_params, critic_params, target_params = params
    critic_loss, actor_loss, alpha_loss = [], [], []
    for t in range(T):
        task = np.full(B, t)
        log_alpha, mask = log_alphas[t], MASKS[t]
        alpha = np.exp(log_alpha)
        obs, next_obs, action = batch.obs[t], batch.next_obs[t], batch.action[t]
        if discrete:
            log_pi_next = np_log_softmax(actor(actor_params, next_obs, task), mask)
            q_next = critic(target_params, next_obs, None, task).min(0)
            value = np.sum(np.exp(log_pi_next) * (q_next - alpha * log_pi_next) * mask, -1)
            q_all = critic(critic_params, obs, None, task)  # [2, B, A]
            q = q_all[:, np.arange(B), action.astype(int)]
            log_pi = np_log_softmax(actor(actor_params, obs, task), mask)
            pi = np.exp(log_pi) * mask
            pi_loss = np.sum(pi * (alpha * log_pi - q_all.min(0)), -1)
            log_prob = np.sum(pi * log_pi, -1)
            entropy_target = cfg.target_entropy_scale * 0.98 * np.log(mask.sum())
        else:
            eps_next = f64(jax.random.normal(critic_keys[t], (B, ACT)))
            next_action, next_log_prob = np_tanh_gaussian(
                *actor(actor_params, next_obs, task), eps_next
            )
            q_next = critic(target_params, next_obs, next_action, task)
            value = q_next.min(0) - alpha * next_log_prob
            q = critic(critic_params, obs, action, task)
            eps = f64(jax.random.normal(actor_keys[t], (B, ACT)))
            new_action, log_prob = np_tanh_gaussian(*actor(actor_params, obs, task), eps)
            q_pi = critic(critic_params, obs, new_action, task).min(0)
            pi_loss = alpha * log_prob - q_pi
            entropy_target = -cfg.target_entropy_scale * ACT
        y = batch.reward[t] + cfg.gamma * (1 - batch.terminal[t]) * value
        critic_loss.append(np.sum(np.mean((q - y) ** 2, -1)))
        actor_loss.append(np.mean(pi_loss))
        alpha_loss.append(-np.mean(log_alpha * (log_prob + entropy_target)))
    return np.array(critic_loss), np.array(actor_loss), np.array(alpha_loss)


def assert_losses_match_a_loop_over_tasks(nets, state, discrete, actor, critic):
    """`critic_losses`, `actor_losses` and `alpha_losses` of `loss_functions(nets)`, jitted (op
    by op in a test's `[eager]` variant), equal `reference_losses`' loop over the tasks at
    `state` (`actor`, `critic`: `nets` written out); returns the functions, the batch and the
    reference losses."""
    shared = loss_functions(nets, discrete)
    batch = random_batch(1, discrete)
    critic_keys = jax.random.split(jax.random.key(2), T)
    actor_keys = jax.random.split(jax.random.key(3), T)
    expected = reference_losses(
        actor, critic, LOSS_CFG, state, batch, critic_keys, actor_keys, discrete
    )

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


def assert_one_update(state, new, metrics):
    """One gradient step moved every leaf of the actor, critic and target critic and every
    temperature, kept them finite, and reported the `[T]` metrics."""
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


@pytest.mark.pure
@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_per_task_losses_match_a_loop_over_tasks(discrete):
    """Random parameters, a target critic unlike the online one, distinct temperatures.
    Discrete also takes MT-SAC's one update from that state (Adam's moments at zero, their
    initial value; the other variants' updates are in the test below): exact expectations,
    no sampling, so its metrics are the same losses."""
    nets = networks(discrete=discrete)
    shared = loss_functions(nets, discrete)
    init = functools.partial(shared.init, num_tasks=T, action_mask=MASKS if discrete else None)
    state = random_state(jax.eval_shape(init, jax.random.key(0))).replace(
        log_alpha=jnp.array(LOG_ALPHA),
        action_mask=jnp.asarray(MASKS if discrete else np.ones((T, ACT), bool)),
    )
    actor = functools.partial(np_actor, discrete=discrete)
    _, batch, expected = assert_losses_match_a_loop_over_tasks(
        nets, state, discrete, actor, np_critic
    )
    if discrete:
        new, metrics = jax.jit(shared.update)(state, batch, jax.random.key(4))
        np.testing.assert_allclose(metrics["critic_loss"], expected[0], rtol=1e-5, atol=1e-5)
        assert_one_update(state, new, metrics)


def build(variant, discrete, num_tasks=T):
    """The `Agent` of `variant` (mtsac, mhsac, pcgrad)."""
    act_dim = NUM_ACTIONS if discrete else ACT
    nets = networks(num_tasks, heads=variant == "mhsac", discrete=discrete)
    transform = pcgrad(0) if variant == "pcgrad" else None
    return make_shared_sac(
        TINY_SAC, OBS, act_dim, num_tasks, nets, discrete=discrete, gradient_transform=transform
    )


def filled_replay(discrete, num_tasks=T):
    act_dim = NUM_ACTIONS if discrete else ACT
    replay = rb.init_replay(num_tasks, 16, OBS, act_dim, discrete=discrete)
    return rb.insert(replay, random_batch(1, discrete, num_tasks))


@functools.cache
def initial_state(variant, discrete):
    """`build(variant, discrete).init` jitted (op by op in an `[eager]` variant), once."""
    init = functools.partial(build(variant, discrete).init, num_tasks=T)
    return jax.jit(init)(jax.random.key(0), action_mask=MASKS if discrete else None)


# MT-SAC's discrete update: test_per_task_losses_match_a_loop_over_tasks[discrete]. MH-SAC's
# runs the same update code on other networks (their forward pass: the tests above and below);
# the continuous mtsac, mhsac and pcgrad updates also run in tests/test_algorithms.py's trainer
# runs, and test_pcgrad_with_one_task_equals_mtsac compiles continuous ones.
@pytest.mark.pure
def test_one_update_changes_the_parameters_and_keeps_them_finite():
    """PCGrad (the per-task gradient path), discrete, through `make_update`."""
    agent = build("pcgrad", True)
    assert agent.shard is replicate
    state = initial_state("pcgrad", True)
    update = jax.jit(agent.make_update(B, 1))
    new, metrics = update(state, filled_replay(True), jax.random.key(5))
    assert_one_update(state, new, metrics)


@pytest.mark.jitted
def test_pcgrad_with_one_task_equals_mtsac():
    """Jitted, one computation per update (op by op, the one-task shapes compile afresh), both
    from the same random parameters (`random_state`)."""
    replay = filled_replay(False, num_tasks=1)
    results = []
    with jax.disable_jit(False):
        for variant in ("mtsac", "pcgrad"):
            agent = build(variant, False, num_tasks=1)
            init = functools.partial(agent.init, num_tasks=1)
            state = random_state(jax.eval_shape(init, jax.random.key(0)))
            state = state.replace(action_mask=jnp.asarray(np.ones((1, ACT), bool)))
            update = jax.jit(agent.make_update(B, 1))
            results.append(update(state, replay, jax.random.key(5))[0])
    for name in ("actor_params", "critic_params", "target_critic_params", "log_alpha"):
        chex.assert_trees_all_close(
            getattr(results[0], name), getattr(results[1], name), rtol=1e-5, atol=1e-6
        )


def test_per_task_gradients_average_to_the_mtsac_gradient():
    """A transform that only averages the `[T, ...]` per-task gradients reproduces MT-SAC
    (discrete: the networks and update of the tests above)."""
    mean_over_tasks = optax.GradientTransformation(
        lambda params: optax.EmptyState(),
        lambda grads, state, params=None: (jax.tree.map(lambda g: g.mean(0), grads), state),
    )
    replay, mtsac = filled_replay(True), build("mtsac", True)
    averaged = make_shared_sac(
        TINY_SAC, OBS, NUM_ACTIONS, T, networks(discrete=True), discrete=True,
        gradient_transform=mean_over_tasks,
    )  # fmt: skip
    results = [
        agent.make_update(B, 1)(state, replay, jax.random.key(5))[0]
        for agent, state in (
            (mtsac, initial_state("mtsac", True)),
            (averaged, averaged.init(jax.random.key(0), T, MASKS)),
        )
    ]
    for name in ("actor_params", "critic_params", "log_alpha"):
        chex.assert_trees_all_close(
            getattr(results[0], name), getattr(results[1], name), rtol=1e-5, atol=1e-6
        )


def test_masked_actions_are_never_chosen():
    """Random actor parameters (`act` reads only them and the masks)."""
    agent = build("mhsac", discrete=True)
    init = functools.partial(agent.init, num_tasks=T, action_mask=MASKS)
    state = random_state(jax.eval_shape(init, jax.random.key(0))).replace(
        action_mask=jnp.asarray(MASKS)
    )
    # make a masked action by far the most likely one of every task's own head
    favourite = np.array([3, 0, 1])
    assert not MASKS[np.arange(T), favourite].any()
    params = state.actor_params
    bias = params["params"]["TaskConditionedMLP_0"][LAST]["bias"]
    bias = bias.at[np.arange(T) * NUM_ACTIONS + favourite].add(100.0)
    params["params"]["TaskConditionedMLP_0"][LAST]["bias"] = bias
    state = state.replace(actor_params=params)
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(T, OBS)), jnp.float32)
    raw = networks(heads=True, discrete=True).actor.apply(params, obs, jnp.arange(T))
    np.testing.assert_array_equal(np.argmax(raw, -1), favourite)  # unmasked, they would win
    keys = jax.random.split(jax.random.key(2), (200, T))
    sampled = np.asarray(jax.vmap(agent.act, in_axes=(None, None, 0))(state, obs, keys))
    assert sampled.shape == (200, T) and sampled.dtype == np.int32
    assert MASKS[np.arange(T), sampled].all()
    greedy = np.asarray(agent.act_deterministic(state, obs))
    assert MASKS[np.arange(T), greedy].all()


def test_continuous_actions_act_as_their_row_task():
    """Random parameters (`act` reads only the actor's)."""
    agent = build("mhsac", discrete=False)
    init = functools.partial(agent.init, num_tasks=T)
    state = random_state(jax.eval_shape(init, jax.random.key(0)))
    obs = jnp.repeat(jnp.asarray(np.random.default_rng(1).normal(size=(1, OBS)), jnp.float32), T, 0)
    mean, _ = networks(heads=True).actor.apply(state.actor_params, obs, jnp.arange(T))
    greedy = agent.act_deterministic(state, obs)
    np.testing.assert_allclose(greedy, jnp.tanh(mean), rtol=1e-6)
    assert not np.allclose(greedy[0], greedy[1])  # the same observation, other task
    sampled = agent.act(state, obs, jax.random.split(jax.random.key(2), T))
    assert sampled.shape == (T, ACT) and np.all(np.abs(sampled) < 1)
