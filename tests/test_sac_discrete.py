"""Discrete SAC (MiniGrid, Atari): masks, the exact-expectation losses, vmap == loop, conv torso."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import task
from test_shared_sac import random_params, random_state

from camrl_jax import replay as rb
from camrl_jax.config import SACConfig
from camrl_jax.conv_layout import first_conv_pixels
from camrl_jax.nets import ConvTorso, make_networks, masked_log_softmax
from camrl_jax.sac import make_multitask_step, make_sac

pytestmark = pytest.mark.pure
T, OBS, ACT, B = 3, 5, 4, 8
CFG = SACConfig(hidden=(16, 16), batch_size=B, init_log_alpha=0.3)
# task 0: all 4 actions valid; task 1: the first 3; task 2: the first 2
MASKS = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0]], bool)


def discrete_batch(seed, lead=(T,)) -> rb.Transition:
    """Transitions from numpy's generator (an eager `jax.random` call compiles)."""
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return rb.Transition(
        obs=f32(rng.normal(size=(*lead, B, OBS))),
        action=jnp.asarray(rng.integers(0, 2, (*lead, B)), jnp.int32),  # valid for every task
        reward=f32(rng.normal(size=(*lead, B))),
        next_obs=f32(rng.normal(size=(*lead, B, OBS))),
        terminal=f32(rng.uniform(size=(*lead, B)) < 0.2),
    )


SAC = make_sac(CFG, OBS, ACT, discrete=True, independent_init=True)
UPDATE = jax.jit(SAC.update)  # one compile for every single-task update of the file


@functools.cache
def initial_state():
    """A state of `init_stacked(key, T, MASKS)`'s shapes (`eval_shape`: traced, not run) with
    numpy-drawn parameters, distinct per task (as `CFG`'s independent initialisation), Adam's
    moments zero (their initial value), `log_alpha = CFG.init_log_alpha` and `MASKS` (a real
    `init` runs its random initialisers op by op; `test_sac.py` checks it)."""
    shapes = jax.eval_shape(lambda key: SAC.init_stacked(key, T, MASKS), jax.random.key(0))
    return random_state(shapes).replace(
        log_alpha=jnp.full((T,), CFG.init_log_alpha, jnp.float32), action_mask=jnp.asarray(MASKS)
    )


def test_masked_actions_get_zero_probability_and_are_never_chosen():
    logits = jnp.array([[5.0, 0.0, 9.0, -1.0]])
    mask = jnp.array([True, True, False, True])
    log_pi = masked_log_softmax(logits, mask)
    pi = jnp.exp(log_pi)
    assert float(pi[0, 2]) == 0.0
    np.testing.assert_allclose(pi.sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(pi[0, [0, 1, 3]], jax.nn.softmax(logits[0, [0, 1, 3]]), rtol=1e-6)
    assert np.isfinite(float(jnp.sum(pi * log_pi)))

    sac, state = SAC, initial_state()
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(T, 64, OBS)), jnp.float32)
    keys = jax.random.split(jax.random.key(2), T)
    actions = jax.vmap(sac.act)(state.actor_params, obs, keys, state.action_mask)
    greedy = jax.vmap(sac.act_deterministic)(state.actor_params, obs, state.action_mask)
    assert actions.dtype == jnp.int32 and actions.shape == (T, 64)
    for t in range(T):
        assert MASKS[t][np.asarray(actions[t])].all()
        assert MASKS[t][np.asarray(greedy[t])].all()


def test_losses_match_the_discrete_sac_formulas():
    """Critic target `y = r + gamma (1-d) sum_a' pi(a'|s') [min Qbar(s',a') - alpha log pi]`,
    actor loss `mean_s sum_a pi(a|s) [alpha log pi(a|s) - min Q(s,a)]`, temperature loss
    `-log_alpha (E[log pi] + 0.98 log |A_valid|)`, written here from the networks directly."""
    nets = make_networks(ACT, CFG.hidden, discrete=True)
    state = task(initial_state(), 1)  # 3 valid actions
    batch = discrete_batch(1, lead=())
    new, metrics = UPDATE(state, batch, jax.random.key(2))

    alpha, mask = np.exp(CFG.init_log_alpha), MASKS[1]
    log_pi_next = masked_log_softmax(nets.actor.apply(state.actor_params, batch.next_obs), mask)
    q_next = nets.critic.apply(state.target_critic_params, batch.next_obs).min(axis=0)
    value = jnp.sum(jnp.exp(log_pi_next) * (q_next - alpha * log_pi_next), axis=-1)
    y = batch.reward + CFG.gamma * (1 - batch.terminal) * value
    q = nets.critic.apply(state.critic_params, batch.obs)[:, jnp.arange(B), batch.action]
    np.testing.assert_allclose(metrics["critic_loss"], jnp.sum(jnp.mean((q - y) ** 2, -1)), 1e-5)

    # the actor loss uses the critic after this step's critic update
    log_pi = masked_log_softmax(nets.actor.apply(state.actor_params, batch.obs), mask)
    q_new = nets.critic.apply(new.critic_params, batch.obs).min(axis=0)
    pi = jnp.exp(log_pi)
    actor_loss = jnp.mean(jnp.sum(pi * (alpha * log_pi - q_new), axis=-1))
    np.testing.assert_allclose(metrics["actor_loss"], actor_loss, rtol=1e-5)
    expected_log_pi = jnp.sum(pi * log_pi, axis=-1)
    alpha_loss = -CFG.init_log_alpha * jnp.mean(expected_log_pi + 0.98 * np.log(3))
    np.testing.assert_allclose(metrics["alpha_loss"], alpha_loss, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(metrics["entropy"], -jnp.mean(expected_log_pi), rtol=1e-5)


def test_vmapped_discrete_update_equals_loop_over_tasks():
    state = initial_state()
    batch = discrete_batch(1)
    keys = jax.random.split(jax.random.key(2), T)
    stacked, metrics = jax.jit(jax.vmap(SAC.update))(state, batch, keys)
    for t in range(T):
        single, single_metrics = UPDATE(task(state, t), task(batch, t), keys[t])
        chex.assert_trees_all_close(task(stacked, t), single, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(task(metrics, t), single_metrics, rtol=1e-5, atol=1e-6)
    assert all(np.isfinite(v).all() for v in jax.tree.leaves(metrics))


def test_discrete_multitask_step_equals_a_loop_of_sample_then_update():
    """The T-task step on discrete replay (int32 actions, per-task masks) is, task by task,
    `sample_one` then the single-task `update` with the same keys (one round: the scan over
    rounds is checked on the continuous case)."""
    state = initial_state()
    replay = rb.init_replay(T, 16, OBS, ACT, discrete=True)
    assert replay.data.action.dtype == jnp.int32 and replay.data.action.shape == (T, 16)
    replay = rb.insert(replay, discrete_batch(1))
    keys, before = jax.random.split(jax.random.key(3), (1, T))[0], jax.device_get(state)

    @jax.jit  # one compile for the T single-task steps
    def sample_then_update(state, data, size, key):
        k_sample, k_update = jax.random.split(key)
        return SAC.update(state, rb.sample_one(data, size, k_sample, B), k_update)[0]

    expected = [
        sample_then_update(task(state, t), task(replay.data, t), replay.size[t], keys[t])
        for t in range(T)
    ]
    expected = jax.tree.map(lambda *xs: jnp.stack(xs), *expected)
    fresh = jax.tree.map(jnp.asarray, before)  # the step donates its state (the cached one)
    result, metrics = make_multitask_step(SAC, B, 1)(fresh, replay, jax.random.key(3))
    chex.assert_trees_all_close(result, expected, rtol=1e-5, atol=1e-6)
    leaves = zip(jax.tree.leaves(before.actor_params), jax.tree.leaves(result.actor_params))
    assert any(not np.allclose(a, b) for a, b in leaves)
    assert all(np.isfinite(v).all() for v in jax.tree.leaves(metrics))
    assert rb.bytes_per_transition(OBS, ACT, discrete=True) == 4 * (2 * OBS + 1 + 2)


def test_conv_torso_on_atari_frames():
    """The paper's two convolutions map a 210x160x3 frame to 6x2 = 12 features, and on the
    pixels its first conv reads (54x40, stride = kernel) they compute exactly the same."""
    shape = (210, 160, 3)
    frames = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, *shape)), jnp.uint8)
    torso = ConvTorso(shape)
    params = random_params(torso, frames.reshape(2, -1))
    features = jax.jit(torso.apply)(params, frames.reshape(2, -1))
    assert features.shape == (2, 12)
    kernels = [leaf.shape for leaf in jax.tree.leaves(params) if leaf.ndim == 4]
    assert kernels == [(3, 4, 3, 1), (3, 4, 1, 1)]

    # the reference: XLA's convolutions with the paper's strides, on the full frame
    def conv(x, layer, stride):
        p = params["params"][layer]
        dims = ("NHWC", "HWIO", "NHWC")
        y = jax.lax.conv_general_dilated(x, p["kernel"], stride, "VALID", dimension_numbers=dims)
        return y + p["bias"]

    x = frames.astype(jnp.float32) / 255.0
    reference = jax.jit(
        lambda x: conv(jax.nn.relu(conv(x, "BlockConv_0", (12, 16))), "BlockConv_1", (3, 4))
    )(x)
    np.testing.assert_allclose(features, reference.reshape(2, -1), rtol=1e-5, atol=1e-6)

    rows, cols = first_conv_pixels(shape)
    assert len(rows) == 54 and len(cols) == 40 and list(rows[:4]) == [0, 1, 2, 12]
    compact = frames[:, rows][:, :, cols]
    same = jax.jit(ConvTorso((54, 40, 3), prestrided=True).apply)(params, compact.reshape(2, -1))
    np.testing.assert_allclose(same, features, rtol=1e-5, atol=1e-6)


@pytest.mark.jitted
def test_a_discrete_update_trains_the_conv_torso():
    """A full update through the torso, on the smallest frame both convolutions accept (27x52);
    jitted as one computation (op by op, its few hundred primitives compile one at a time)."""
    small = (27, 52, 3)
    frames = np.random.default_rng(2).integers(0, 256, (2, 27 * 52 * 3))
    frames = jnp.asarray(frames, jnp.uint8)
    sac = make_sac(
        SACConfig(hidden=(8,), batch_size=2), frames.shape[1], 18, discrete=True, image_shape=small
    )
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    batch = rb.Transition(frames, jnp.asarray([0, 17], jnp.int32), f32([1, 1]), frames, f32([0, 0]))
    # random parameters, Adam's moments zero (their initial value), every action valid
    state = random_state(jax.eval_shape(sac.init, jax.random.key(3)), seed=3)
    state = state.replace(action_mask=jnp.asarray(np.ones(18, bool)))
    with jax.disable_jit(False):
        new, metrics = jax.jit(sac.update)(state, batch, jax.random.key(4))
    assert all(np.isfinite(v) for v in jax.tree.leaves(metrics))
    conv = lambda s: s.critic_params["params"]["VmapQNetwork_0"]["ConvTorso_0"]["BlockConv_0"]
    pairs = zip(jax.tree.leaves(conv(state)), jax.tree.leaves(conv(new)))
    assert any(not np.allclose(a, b) for a, b in pairs)
    assert rb.bytes_per_transition(100800, 18, discrete=True, obs_dtype=jnp.uint8) == (
        2 * 100800 + 4 * 3
    )
