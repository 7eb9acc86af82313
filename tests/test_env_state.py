"""Tests for exact env snapshots (`TaskEnv.get_state` / `set_state`, `camrl_jax.envs.snapshot`):
a fresh env given another's state steps bitwise like it (Meta-World sync and async, MiniGrid with
and without curriculum), across episode ends; states that do not fit raise ValueError."""

from __future__ import annotations

import json

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from camrl_jax.envs import StepResult, TaskEnv, make_env, snapshot, snapshot_mujoco
from camrl_jax.envs.metaworld import MetaWorldTaskEnv
from camrl_jax.envs.minigrid import MiniGridTaskEnv

MINIGRID_TASKS = ("MiniGrid-Dynamic-Obstacles-16x16-v0", "MiniGrid-LavaGapS7-v0")


def _assert_equal_results(a: StepResult, b: StepResult) -> None:
    for field in StepResult._fields:
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and x.shape == y.shape, field
        assert x.tobytes() == y.tobytes(), field  # bitwise


def _json_roundtrip(state: dict) -> dict:
    return json.loads(json.dumps(state))


def _lockstep(a: TaskEnv, b: TaskEnv, rng: np.random.Generator, steps: int) -> int:
    """Apply the same actions to ``a`` and ``b`` (every 4th call a `step_task` of task
    ``k % T``), asserting bitwise-equal results; return the number of episode ends."""
    ends = 0
    for k in range(steps):
        actions = a.random_actions(rng)
        if k % 4 == 3:
            t = k % a.num_tasks
            res_a, res_b = a.step_task(t, actions[t]), b.step_task(t, actions[t])
        else:
            res_a, res_b = a.step(actions), b.step(actions)
        _assert_equal_results(res_a, res_b)
        assert a.epoch_metrics() == b.epoch_metrics()
        ends += int(np.sum(res_a.terminated | res_a.truncated))
    np.testing.assert_array_equal(a.path_lengths(), b.path_lengths())
    return ends


# --------------------------------------------------------------------------------- Meta-World


def _run_past_time_limit(env: MetaWorldTaskEnv, rng: np.random.Generator) -> None:
    """990 calls, every 4th a `step_task` of task 0: every task through its time limit once,
    task 0 left 10 steps before the next."""
    env.reset()
    ends = np.zeros(env.num_tasks, int)
    for k in range(990):
        actions = env.random_actions(rng)
        if k % 4 == 3:
            ends[0] += bool(env.step_task(0, actions[0]).truncated)
        else:
            ends += env.step(actions).truncated
    assert ends.tolist() == [1] * env.num_tasks
    assert env.path_lengths().tolist() == [490] + [243] * (env.num_tasks - 1)


@pytest.mark.slow
def test_metaworld_sync_resume_is_exact() -> None:
    """mt3 through its time limits, restored into a fresh env; then on mt1 the states that do
    not fit: another task set, another task's snapshot, seed, format, garbled data."""
    rng = np.random.default_rng(0)
    with (
        make_env("mt3", seed=0, vector_strategy="sync") as a,
        make_env("mt3", seed=0, vector_strategy="sync") as b,
    ):
        _run_past_time_limit(a, rng)
        state = a.get_state()
        text = json.dumps(state)
        assert len(state["envs"]) == 3 and all(isinstance(e, str) for e in state["envs"])
        assert max(len(e) for e in state["envs"]) < 200_000, "one env's state should be small"
        assert len(text) < 3 * 200_000
        b.reset()
        b.set_state(json.loads(text))
        np.testing.assert_array_equal(b.path_lengths(), a.path_lengths())
        for env_a, env_b in zip(a.vector_env.envs, b.vector_env.envs, strict=True):
            _assert_same_simulation(env_a.unwrapped, env_b.unwrapped)
        assert _lockstep(a, b, rng, 20) >= 1  # task 0 reaches its time limit again
        np.testing.assert_array_equal(a.reset_task(2), b.reset_task(2))
        _lockstep(a, b, rng, 8)
    with (
        make_env("mt1", seed=0, vector_strategy="sync") as mt1,
        make_env("mt1", seed=1, vector_strategy="sync") as other_seed,
    ):
        with pytest.raises(ValueError, match=r"tasks \['reach-v3', 'drawer-close-v3'.*has \["):
            mt1.set_state(state)
        # another task's snapshot under this task's name: the env class does not fit
        state = mt1.get_state()
        state["envs"] = [json.loads(text)["envs"][1]]
        with pytest.raises(ValueError, match=r"task 0 \(reach-v3\).*SawyerDrawerClose"):
            mt1.set_state(state)
        _assert_state_mismatches(mt1, other_seed)


def _assert_same_simulation(env_a: gym.Env, env_b: gym.Env) -> None:
    """Every MjModel array equal (so `snapshot_mujoco.MODEL_FIELDS` covers what Meta-World moved),
    the MjData's integration state and derived fields equal, live views kept live."""
    model_a, model_b = env_a.model, env_b.model
    assert model_a is not model_b
    for name in dir(model_a):
        value = getattr(model_a, name)
        if isinstance(value, np.ndarray):
            assert value.tobytes() == getattr(model_b, name).tobytes(), f"model.{name}"
    integration = mujoco.mjtState.mjSTATE_INTEGRATION
    states = []
    for model, data in ((model_a, env_a.data), (model_b, env_b.data)):
        states.append(np.empty(mujoco.mj_stateSize(model, integration)))
        mujoco.mj_getState(model, data, states[-1], integration)
    assert states[0].tobytes() == states[1].tobytes()
    for name in ("xpos", "xquat", "site_xpos", "xipos", "sensordata", *snapshot_mujoco.DATA_FIELDS):
        assert getattr(env_a.data, name).tobytes() == getattr(env_b.data, name).tobytes(), name
    # Meta-World's init_left_pad is a live view of data.xpos (get_body_com): it must stay one
    for env in (env_a, env_b):
        assert np.shares_memory(env.init_left_pad, env.data.xpos)


@pytest.mark.slow
def test_metaworld_async_resume_is_exact_and_portable() -> None:
    rng = np.random.default_rng(1)
    with (
        make_env("mt1", seed=2, vector_strategy="async") as a,
        make_env("mt1", seed=2, vector_strategy="async") as b,
        make_env("mt1", seed=2, vector_strategy="sync") as c,
    ):
        _run_past_time_limit(a, rng)
        state = _json_roundtrip(a.get_state())
        for env in (b, c):  # an async state restores into an async or a sync env
            env.reset()
            env.set_state(state)
        assert _lockstep(a, b, np.random.default_rng(2), 20) >= 1
        a.set_state(state)  # and back: a restores its own earlier state
        assert _lockstep(a, c, np.random.default_rng(2), 20) >= 1


def _assert_state_mismatches(mt1: MetaWorldTaskEnv, other_seed: MetaWorldTaskEnv) -> None:
    """States of another seed, format or garbled ones raise ValueError and change nothing."""
    mt1.reset()
    state = mt1.get_state()
    with pytest.raises(ValueError, match="seed 0, this env has 1"):
        other_seed.set_state(state)
    with pytest.raises(ValueError, match="format"):
        mt1.set_state({"format": "other"})
    bad = _json_roundtrip(state)
    bad["envs"] = ["bm90IGEgc25hcHNob3Q="]
    with pytest.raises(ValueError, match=r"task 0 \(reach-v3\): .*zlib"):
        mt1.set_state(bad)
    bad["envs"] = ["not base64!"]
    with pytest.raises(ValueError, match="base64"):
        mt1.set_state(bad)
    mt1.step(np.zeros((1, 4), np.float32))  # nothing changed: still usable


def test_metaworld_fake_envs_have_no_state() -> None:
    class Box(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
        action_space = gym.spaces.Box(-1.0, 1.0, (2,))

    vec = SyncVectorEnv([Box], autoreset_mode=AutoresetMode.SAME_STEP)
    with MetaWorldTaskEnv(vec, ("box",), max_episode_steps=3) as env:
        assert env.get_state() is None
        with pytest.raises(NotImplementedError):
            env.set_state({})


def test_atari_has_no_exact_state() -> None:
    pytest.importorskip("ale_py")
    from camrl_jax.envs.atari import make_atari_env

    with make_atari_env("atari10", seed=0, vector_strategy="sync", max_episode_steps=5) as env:
        env.reset()
        assert env.get_state() is None
        with pytest.raises(NotImplementedError):
            env.set_state({})


# ----------------------------------------------------------------------------------- MiniGrid


@pytest.mark.parametrize("curriculum", ["mrcl", "none"])
def test_minigrid_resume_is_exact(curriculum: str) -> None:
    rng = np.random.default_rng(0)
    a = MiniGridTaskEnv(MINIGRID_TASKS, seed=3, curriculum=curriculum)
    b = MiniGridTaskEnv(MINIGRID_TASKS, seed=3, curriculum=curriculum)
    with a, b:
        a.reset()
        ends = 0
        for k in range(300):
            res = a.step(a.random_actions(rng))
            ends += int(np.sum(res.terminated | res.truncated))
            res = a.step_task(k % 2, a.random_actions(rng)[k % 2])
            ends += bool(res.terminated or res.truncated)
        with a.evaluation():  # task 1 left on an evaluation episode
            a.reset_task(1)
            a.step_task(1, np.int64(0))
        assert ends > 0
        state = _json_roundtrip(a.get_state())
        b.reset()
        b.set_state(state)
        np.testing.assert_array_equal(b.current_variants(), a.current_variants())
        for env in (a, b):
            with pytest.raises(RuntimeError, match="evaluation episodes"):
                env.step_task(1, np.int64(0))
        np.testing.assert_array_equal(a.reset_task(1), b.reset_task(1))
        variants, ends = [a.current_variants()], 0
        for _ in range(40):
            ends += _lockstep(a, b, rng, 10)
            variants.append(a.current_variants())
        assert ends > 0
        if curriculum == "mrcl":  # the teachers drew new variants after the restore
            assert len({tuple(v) for v in variants}) > 1


def test_minigrid_state_mismatch_and_evaluation() -> None:
    with (
        MiniGridTaskEnv(MINIGRID_TASKS, seed=0) as env,
        MiniGridTaskEnv(MINIGRID_TASKS[:1], seed=0) as fewer,
        MiniGridTaskEnv(MINIGRID_TASKS, seed=0, curriculum="none") as flat,
        MiniGridTaskEnv(MINIGRID_TASKS, seed=1) as other_seed,
    ):
        env.reset()
        state = env.get_state()
        assert len(json.dumps(state)) < 50_000
        with pytest.raises(ValueError, match="task_names"):
            fewer.set_state(state)
        with pytest.raises(ValueError, match="curriculum 'mrcl', this env 'none'"):
            flat.set_state(state)
        with pytest.raises(ValueError, match="seed 0, this env 1"):
            other_seed.set_state(state)
        bad = _json_roundtrip(state)
        bad["envs"][0][0], bad["envs"][0][1] = bad["envs"][0][1], bad["envs"][0][0]
        with pytest.raises(ValueError, match=r"task 0 variant 0.*Dynamic-Obstacles-6x6"):
            env.set_state(bad)
        with env.evaluation(), pytest.raises(RuntimeError, match="evaluation"):
            env.get_state()


# ----------------------------------------------------------------------------------- snapshot


class _Views(gym.Env):
    """An env whose attributes alias: ``tail`` is a view of ``whole``."""

    observation_space = action_space = gym.spaces.Discrete(2)

    def __init__(self) -> None:
        self.whole = np.arange(6.0)
        self.tail = self.whole[3:]
        super().reset(seed=0)

    def __reduce__(self):  # bypassed by the snapshot
        raise TypeError("not picklable this way")


def test_snapshot_keeps_views_and_bypasses_reduce() -> None:
    env = _Views()
    env.np_random.random()
    restored = snapshot.restore(snapshot.snapshot(env), env)
    assert restored is not env and type(restored) is _Views
    assert np.shares_memory(restored.tail, restored.whole)
    restored.whole[4] = -1.0
    assert restored.tail[1] == -1.0 and env.tail[1] == 4.0
    assert restored.np_random.random() == env.np_random.random()
    with gym.make("MiniGrid-Empty-5x5-v0") as other, pytest.raises(ValueError, match="class"):
        snapshot.restore(snapshot.snapshot(env), other)
