"""Tests for the Brax families (cheetah-vel, ant-dir): pure device functions and the host adapter.

Every test here runs with jit on, also under JAX_DISABLE_JIT=1 (`_jit_on`): brax's `lax.scan`
over physics substeps is unrolled in Python when jit is disabled, even while tracing, so there
one `jax.eval_shape` of a halfcheetah step takes ~15 s, one eager step ~10 s and a reset ~8 s.
Jitted, the cost is compilation (~5-15 s per function on 2 CPU cores), so the stepping tests
share compiled functions: one `episode_length=3` env per family (`make_device_env` is cached,
and jits of the same function share their compilation). The shape tests only trace (marked
`jitted`: their `[eager]` variants took ~50 s).
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.ant import Ant
from brax.envs.half_cheetah import Halfcheetah
from conftest import tiny_train_config
from jax.sharding import NamedSharding, PartitionSpec

from camrl_jax.envs import StepResult, UnknownTaskSetError
from camrl_jax.envs.brax import (
    ANT_CTRL_COST,
    ANT_GOAL_ANGLES,
    ANT_HEALTHY_REWARD,
    CHEETAH_CTRL_COST,
    CHEETAH_TARGET_VELOCITIES,
    BraxTaskEnv,
    DeviceStep,
    EnvState,
    make_brax_env,
    make_device_env,
)
from camrl_jax.envs.registry import ANT_DIR_TASKS, CHEETAH_VEL_TASKS
from camrl_jax.train import build_parts

DIMS = {"cheetah-vel": (10, 17, 6), "ant-dir": (8, 27, 8)}  # T, obs_dim, act_dim
SHORT = 3  # episode length of the stepping tests: the time limit comes after 3 steps


def _plain(tree):
    """`tree` with PRNG key leaves as their uint32 data (comparable with numpy)."""
    return jax.tree.map(
        lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x,
        tree,
    )


def _assert_trees(a, b, exact: bool = True) -> None:
    leaves_a, tree_a = jax.tree.flatten(_plain(a))
    leaves_b, tree_b = jax.tree.flatten(_plain(b))
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b):
        x, y = np.asarray(x), np.asarray(y)
        if exact or not np.issubdtype(x.dtype, np.floating):
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)


def _slice(tree, t: int):
    return jax.tree.map(lambda x: x[t], _plain(tree))


@pytest.fixture(scope="module", autouse=True)
def _jit_on() -> Iterator[None]:
    with jax.disable_jit(False):  # eager brax: ~10 s a step (see the module docstring)
        yield


@pytest.fixture(scope="module")
def cheetah() -> Iterator[BraxTaskEnv]:
    with make_brax_env("cheetah-vel", seed=0, episode_length=SHORT) as env:
        yield env


def _actions(env: BraxTaskEnv, seed: int = 0) -> np.ndarray:
    return env.random_actions(np.random.default_rng(seed))


# --------------------------------------------------------------------------- shapes (trace only)


@pytest.mark.pure
@pytest.mark.jitted  # runs once, jit on (see the module docstring)
@pytest.mark.parametrize("name", ["cheetah-vel", "ant-dir"])
def test_device_env_shapes_and_dtypes(name: str) -> None:
    num_tasks, obs_dim, act_dim = DIMS[name]
    dev = make_device_env(name)
    assert (dev.num_tasks, dev.obs_dim, dev.act_dim) == (num_tasks, obs_dim, act_dim)
    assert dev.task_names == (CHEETAH_VEL_TASKS if name == "cheetah-vel" else ANT_DIR_TASKS)
    assert dev.max_episode_steps == 200
    key = jax.random.key(0)
    state = jax.eval_shape(dev.reset, key)
    assert isinstance(state, EnvState)
    assert state.obs.shape == (num_tasks, obs_dim) and state.obs.dtype == jnp.float32
    assert state.steps.shape == (num_tasks,) and state.steps.dtype == jnp.int32
    assert state.key.shape == (num_tasks,)
    assert all(x.shape[0] == num_tasks for x in jax.tree.leaves(state.pipeline_state))
    # Both steps as `lax.scan` bodies, as the on-device loop runs them (a carry that changed
    # shape or dtype would fail to trace); 2 steps of the scan.
    actions = jax.ShapeDtypeStruct((2, num_tasks, act_dim), jnp.float32)
    scan = lambda state, actions: jax.lax.scan(dev.step, state, actions)
    new_state, out = jax.eval_shape(scan, state, actions)
    _assert_same_types(new_state, state)
    assert isinstance(out, DeviceStep)
    assert out.obs.shape == out.next_obs.shape == (2, num_tasks, obs_dim)
    for field, dtype in [("reward", jnp.float32), ("terminated", bool), ("truncated", bool)]:
        assert getattr(out, field).shape == (2, num_tasks), field
        assert getattr(out, field).dtype == dtype, field
    assert out.success.shape == (2, num_tasks) and out.success.dtype == jnp.float32
    t = jax.ShapeDtypeStruct((), jnp.int32)  # traced task index
    state_t = jax.eval_shape(dev.reset_one, key, t)
    assert state_t.obs.shape == (obs_dim,) and state_t.steps.shape == ()
    actions_t = jax.ShapeDtypeStruct((2, act_dim), jnp.float32)
    scan_one = lambda state, t, actions: jax.lax.scan(
        lambda s, a: dev.step_one(s, t, a), state, actions
    )
    new_t, out_t = jax.eval_shape(scan_one, state_t, t, actions_t)
    _assert_same_types(new_t, state_t)
    assert out_t.obs.shape == (2, obs_dim) and out_t.reward.shape == out_t.terminated.shape == (2,)


def _assert_same_types(a, b) -> None:
    """Same tree, and every leaf of the same shape and dtype."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert (x.shape, x.dtype) == (y.shape, y.dtype)


@pytest.mark.pure
def test_task_parameters_match_the_registry() -> None:
    assert [f"cheetah-vel-{v:.3f}" for v in CHEETAH_TARGET_VELOCITIES] == list(CHEETAH_VEL_TASKS)
    assert CHEETAH_TARGET_VELOCITIES[0] == 0.5 and CHEETAH_TARGET_VELOCITIES[-1] == 3.0
    degrees = [round(math.degrees(a)) for a in ANT_GOAL_ANGLES]
    assert [f"ant-dir-{d}deg" for d in degrees] == list(ANT_DIR_TASKS)


@pytest.mark.parametrize("bad", ["mt10", "minigrid9", "nope", ""])
def test_non_brax_task_set_is_a_value_error(bad: str) -> None:
    with pytest.raises(ValueError):
        make_brax_env(bad, seed=0)
    with pytest.raises(ValueError):
        make_device_env(bad)
    if bad == "nope":
        with pytest.raises(UnknownTaskSetError):
            make_brax_env(bad, seed=0)


@pytest.mark.parametrize(
    "kwargs", [{"backend": "physx"}, {"episode_length": 0}, {"episode_length": 2.5}]
)
def test_bad_backend_or_episode_length_is_a_value_error(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        make_device_env("ant-dir", **kwargs)


def test_importing_the_module_does_not_start_jax() -> None:
    code = (
        "import camrl_jax.envs.brax; from jax._src import xla_bridge; "
        "assert not xla_bridge._backends, 'backend initialised at import'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# ------------------------------------------------------------------ cheetah-vel (host adapter)


def test_adapter_attributes(cheetah: BraxTaskEnv) -> None:
    assert cheetah.task_names == CHEETAH_VEL_TASKS and cheetah.num_tasks == 10
    assert (cheetah.obs_dim, cheetah.act_dim, cheetah.max_episode_steps) == (17, 6, SHORT)
    assert not cheetah.discrete
    np.testing.assert_array_equal(cheetah.action_low, -np.ones(6, np.float32))
    np.testing.assert_array_equal(cheetah.action_high, np.ones(6, np.float32))
    assert cheetah.action_mask.shape == (10, 6) and cheetah.action_mask.all()
    assert make_brax_env(" Cheetah-VEL ", seed=0, episode_length=SHORT).device_env is (
        cheetah.device_env
    )


def test_cheetah_reward_is_velocity_tracking_from_brax_state(cheetah) -> None:
    obs0 = cheetah.reset()
    state0, actions = cheetah.env_state, _actions(cheetah)
    res = cheetah.step(actions)
    state1 = cheetah.env_state
    assert isinstance(res, StepResult) and isinstance(res.reward, np.ndarray)
    assert res.obs.shape == (10, 17) and res.obs.dtype == np.float32
    assert res.reward.dtype == np.float32 and res.terminated.dtype == bool
    assert res.success.dtype == np.float32 and not res.success.any()
    assert not res.terminated.any() and not res.truncated.any()
    np.testing.assert_array_equal(res.obs, res.next_obs)  # no episode ended
    np.testing.assert_array_equal(res.obs, np.asarray(state1.obs))
    assert not np.array_equal(res.obs, obs0)
    np.testing.assert_array_equal(np.asarray(state1.steps), 1)
    # torso (link 0) x displacement over one env step of brax's dt
    dt = float(Halfcheetah(backend="spring").dt)
    x0 = np.asarray(state0.pipeline_state.x.pos[:, 0, 0])
    x1 = np.asarray(state1.pipeline_state.x.pos[:, 0, 0])
    x_vel = (x1 - x0) / dt
    target = np.asarray(CHEETAH_TARGET_VELOCITIES, np.float32)
    expected = -np.abs(x_vel - target) - CHEETAH_CTRL_COST * np.square(actions).sum(-1)
    np.testing.assert_allclose(res.reward, expected, rtol=1e-5, atol=1e-5)


def test_time_limit_truncates_and_draws_a_fresh_start(cheetah) -> None:
    first_obs = cheetah.reset()
    for i in range(SHORT):
        res = cheetah.step(_actions(cheetah, seed=i))
        assert not res.terminated.any()
        assert res.truncated.all() == (i == SHORT - 1) and res.truncated.any() == (i == SHORT - 1)
    state = cheetah.env_state
    np.testing.assert_array_equal(np.asarray(state.steps), 0)
    np.testing.assert_array_equal(res.obs, np.asarray(state.obs))
    assert (np.abs(res.next_obs - res.obs).max(-1) > 0).all()
    # a new draw from the carried key, not the first start again
    assert (np.abs(res.obs - first_obs).max(-1) > 0).all()
    res = cheetah.step(_actions(cheetah))
    assert not res.truncated.any()
    np.testing.assert_array_equal(np.asarray(cheetah.env_state.steps), 1)


def test_step_is_the_loop_of_step_one_and_step_task_changes_one_slice(cheetah) -> None:
    """`step_task` is `step_one` on slice t, so this also checks `step` against `step_one`."""
    cheetah.reset()
    state0, actions = cheetah.env_state, _actions(cheetah)
    batched = cheetah.step(actions)
    batched_state = cheetah.env_state
    for t in range(cheetah.num_tasks):
        cheetah.env_state = state0
        res_t = cheetah.step_task(t, actions[t])
        assert isinstance(res_t, StepResult) and res_t.reward.shape == ()
        _assert_trees(tuple(res_t), tuple(x[t] for x in batched), exact=False)
        _assert_trees(_slice(cheetah.env_state, t), _slice(batched_state, t), exact=False)
        for other in (0, cheetah.num_tasks - 1):
            if other != t:
                _assert_trees(_slice(cheetah.env_state, other), _slice(state0, other))


def test_adapter_step_wraps_the_device_step_in_host_arrays_of_its_dtypes(cheetah) -> None:
    """The host adapter's `step` is the device step (the same jitted function) with every
    output a host numpy array of the device output's dtype and value: wrapping and dtypes."""
    cheetah.reset()
    state0, actions = cheetah.env_state, _actions(cheetah, seed=3)
    res = cheetah.step(actions)
    dev_state, dev_out = jax.jit(cheetah.device_env.step)(state0, jnp.asarray(actions))
    for field in StepResult._fields:
        host, device = getattr(res, field), np.asarray(getattr(dev_out, field))
        assert isinstance(host, np.ndarray) and host.dtype == device.dtype, field
        np.testing.assert_array_equal(host, device, err_msg=field)
    _assert_trees(cheetah.env_state, dev_state)


def test_reset_task_changes_only_its_slice(cheetah) -> None:
    cheetah.reset()
    cheetah.step(_actions(cheetah))
    before = cheetah.env_state
    obs = cheetah.reset_task(4)
    assert obs.shape == (17,) and obs.dtype == np.float32
    after = cheetah.env_state
    np.testing.assert_array_equal(np.asarray(after.steps), [1] * 4 + [0] + [1] * 5)
    np.testing.assert_array_equal(obs, np.asarray(after.obs[4]))
    assert not np.array_equal(obs, np.asarray(before.obs[4]))
    for other in (0, 3, 5, 9):
        _assert_trees(_slice(after, other), _slice(before, other))
    with pytest.raises(IndexError):
        cheetah.reset_task(10)
    with pytest.raises(IndexError):
        cheetah.step_task(-1, np.zeros(6, np.float32))
    with pytest.raises(ValueError):
        cheetah.step_task(0, np.zeros(5, np.float32))
    with pytest.raises(ValueError):
        cheetah.step(np.zeros((9, 6), np.float32))


def test_same_seed_same_trajectory(cheetah) -> None:
    envs = [make_brax_env("cheetah-vel", seed=s, episode_length=SHORT) for s in (0, 0, 1)]
    obs = [env.reset() for env in envs]
    np.testing.assert_array_equal(obs[0], obs[1])
    assert not np.array_equal(obs[0], obs[2])
    actions = _actions(cheetah)
    a, b = envs[0].step(actions), envs[1].step(actions)
    for field in StepResult._fields:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    _assert_trees(envs[0].env_state, envs[1].env_state)
    assert not np.array_equal(envs[0].reset(), obs[0])  # the adapter's key moves on
    for env in envs:
        env.close()
        env.close()


# ----------------------------------------------------------------------- ant-dir (pure, jitted)


def _lift(state: EnvState, dz: float) -> EnvState:
    """`state` with the whole ant translated up by `dz` metres (world-frame positions and q)."""
    ps = state.pipeline_state
    up = lambda tr: tr.replace(pos=tr.pos.at[:, 2].add(dz))
    ps = ps.replace(x=up(ps.x), x_i=up(ps.x_i), a_p=up(ps.a_p), a_c=up(ps.a_c))
    return state._replace(pipeline_state=ps.replace(q=ps.q.at[2].add(dz)))


def test_ant_dir_reward_termination_and_fresh_reset() -> None:
    dev = make_device_env("ant-dir", episode_length=SHORT)
    reset_one, step_one = jax.jit(dev.reset_one), jax.jit(dev.step_one)
    t = jnp.int32(3)  # 135 degrees: both velocity components count
    state0 = reset_one(jax.random.key(0), t)
    action = jnp.linspace(-0.9, 0.9, 8, dtype=jnp.float32)
    state1, out = step_one(state0, t, action)
    dt = float(Ant(backend="spring").dt)
    velocity = (state1.pipeline_state.x.pos[0, :2] - state0.pipeline_state.x.pos[0, :2]) / dt
    angle = ANT_GOAL_ANGLES[3]
    expected = (
        velocity[0] * math.cos(angle)
        + velocity[1] * math.sin(angle)
        - ANT_CTRL_COST * jnp.sum(action**2)
        + ANT_HEALTHY_REWARD
    )
    np.testing.assert_allclose(out.reward, expected, rtol=1e-5, atol=1e-5)
    assert not out.terminated and not out.truncated and float(out.success) == 0.0
    assert int(state1.steps) == 1
    np.testing.assert_array_equal(out.obs, out.next_obs)
    # torso 1 m higher: above brax's healthy z range (0.2, 1.0) -> terminal, fresh start
    lifted = _lift(state1, 1.0)
    state2, out2 = step_one(lifted, t, action)
    assert out2.terminated and not out2.truncated
    assert float(out2.next_obs[0]) > 1.0  # obs[0] is the torso z
    fresh = reset_one(lifted.key, t)
    _assert_trees(state2, fresh, exact=False)  # the same reset, compiled inside step_one
    np.testing.assert_allclose(out2.obs, fresh.obs, rtol=1e-5, atol=1e-5)  # (another program)
    assert not np.array_equal(out2.obs, state0.obs)


@pytest.mark.slow
def test_brax_suites_train_on_device_by_default():
    """The one real-Brax check of the on-device loop (`tests/test_loop_device.py` tests it on a
    fake pure-JAX env): the trainer choice, and brax's env state (its physics state too) split
    over the task mesh. That brax's step runs as the loop's `lax.scan` body is checked by the
    shape test above."""
    env = make_brax_env("cheetah-vel", seed=0, episode_length=3)
    parts = build_parts(tiny_train_config(algo="sac"), env)
    assert (parts.loop.kind, parts.schedule.kind) == ("device", "parallel")
    split = NamedSharding(parts.ctx.mesh, PartitionSpec("tasks"))
    leaves = jax.tree.leaves(parts.ctx.env.env_state)
    assert len(leaves) > 4 and all(x.sharding == split for x in leaves)
    assert build_parts(tiny_train_config(algo="sac", on_device=False), env).loop.kind == "host"
