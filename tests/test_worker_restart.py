"""Tests for restarting crashed envs in `GymVectorTaskEnv` (killed async workers, exceptions
inside ``env.step`` / ``env.reset``, sync and async): the crashed task's step ends truncated with
a fresh env, the other tasks' results equal an env that never crashed, every restart is reported
once, a task that keeps crashing raises, and `close` leaves no live worker process; snapshots
through the vector env's calls, which restart no worker."""

from __future__ import annotations

import json
import os
import signal
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from camrl_jax.envs import snapshot
from camrl_jax.envs.base import StepResult
from camrl_jax.envs.gym_vector import GymVectorTaskEnv, make_vector_env, restart_seed

SEED = 11
HORIZON = 5
MODES = [("sync", False), ("async", False), ("async", True)]  # (strategy, shared memory)


class SimulatedMujocoError(RuntimeError):
    """Stands in for a MuJoCo error raised inside ``env.step``."""


class _StepCounter(gym.Env):
    """obs = [steps this episode, env id, seed of the last reset mod 2**20 (exact in float32;
    -1: none)]; reward = 10 *
    steps + id; success on step 3. Raises on its ``crash_on_step``-th step (counted over the
    env's life; 1: every step) or on every reset after the first ``resets_ok``."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, env_id: int, crash_on_step: int | None, resets_ok: int | None):
        self.env_id, self.crash_on_step, self.resets_ok = env_id, crash_on_step, resets_ok
        self.steps = self.life_steps = self.resets = 0
        self.seed_used = -1.0

    def _obs(self) -> np.ndarray:
        return np.array([self.steps, self.env_id, self.seed_used])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.resets += 1
        if self.resets_ok is not None and self.resets > self.resets_ok:
            raise SimulatedMujocoError(f"reset {self.resets} of env {self.env_id}")
        self.steps, self.seed_used = 0, -1.0 if seed is None else float(seed % 2**20)
        return self._obs(), {}

    def step(self, action):
        self.life_steps += 1
        if self.crash_on_step is not None and self.life_steps % self.crash_on_step == 0:
            raise SimulatedMujocoError(f"unstable simulation at step {self.life_steps}")
        self.steps += 1
        info = {"success": float(self.steps == 3)}
        return self._obs(), 10.0 * self.steps + self.env_id, False, False, info


def _make_counter(env_id: int, crash_on_step: int | None, resets_ok: int | None) -> gym.Env:
    return gym.wrappers.TimeLimit(_StepCounter(env_id, crash_on_step, resets_ok), HORIZON)


class _CounterTaskEnv(GymVectorTaskEnv):
    discrete = False
    act_dim = 2
    action_low = -np.ones(2, np.float32)
    action_high = np.ones(2, np.float32)

    def _batch_actions(self, actions: Any) -> np.ndarray:
        return np.asarray(actions, np.float32).reshape(self.num_tasks, 2)

    def _one_action(self, action: Any) -> np.ndarray:
        return np.asarray(action, np.float32).reshape(2)


def _make(
    strategy: str,
    shared_memory: bool = False,
    crash_on_step: dict[int, int] | None = None,
    resets_ok: dict[int, int] | None = None,
) -> _CounterTaskEnv:
    crash_on_step, resets_ok = crash_on_step or {}, resets_ok or {}
    fns = [partial(_make_counter, t, crash_on_step.get(t), resets_ok.get(t)) for t in range(3)]
    vec = make_vector_env(fns, strategy, shared_memory=shared_memory)
    names = ("c0", "c1", "c2")
    return _CounterTaskEnv(vec, names, max_episode_steps=HORIZON, seed=SEED)


ACTIONS = np.zeros((3, 2), np.float32)


def documented_restart_seed(seed: int, task: int, restart: int) -> int:
    """The module docstring's formula, written out: the first 32-bit word of
    `SeedSequence((seed mod 2**64, task, restart))` (not `restart_seed`, the code under test)."""
    return int(np.random.SeedSequence((seed % 2**64, task, restart)).generate_state(1)[0])


def _seed_obs(t: int, restart: int, first_task_index: int = 0) -> int:
    """The seed entry of task ``t``'s observations after its ``restart``-th restart."""
    return documented_restart_seed(SEED, first_task_index + t, restart) % 2**20


def _assert_task_equal(res: StepResult, want: StepResult, t: int) -> None:
    for field in StepResult._fields:
        got, ref = getattr(res, field)[t], getattr(want, field)[t]
        assert got.dtype == ref.dtype and got.tobytes() == ref.tobytes(), (field, t)


def _assert_restarted_step(res: Any, last_obs: np.ndarray, t: int, restart: int) -> None:
    """``res`` (task ``t``'s fields) is the truncated step of its ``restart``-th restart."""
    np.testing.assert_array_equal(res.obs, [0, t, _seed_obs(t, restart)])
    np.testing.assert_array_equal(res.next_obs, last_obs)
    assert res.reward == 0.0 and res.success == 0.0
    assert bool(res.truncated) and not bool(res.terminated)


def _assert_closed(env: _CounterTaskEnv, processes: list) -> None:
    env.close()
    processes = processes + list(getattr(env.vector_env, "processes", ()))
    assert not any(p.is_alive() for p in processes)


@pytest.mark.parametrize("shared_memory", [False, True])
def test_killed_worker_is_restarted(shared_memory: bool, capsys) -> None:
    env, ref = _make("async", shared_memory), _make("async", shared_memory)
    np.testing.assert_array_equal(env.reset(), ref.reset())
    for _ in range(2):
        res = env.step(ACTIONS)
        _assert_task_equal(res, ref.step(ACTIONS), 1)
    killed = env.vector_env.processes[1]
    os.kill(killed.pid, signal.SIGKILL)
    killed.join(5.0)

    res, want = env.step(ACTIONS), ref.step(ACTIONS)
    np.testing.assert_array_equal(res.truncated, [False, True, False])
    _assert_restarted_step(StepResult(*(x[1] for x in res)), [2, 1, -1], 1, restart=1)
    for t in (0, 2):
        _assert_task_equal(res, want, t)
    (event,) = env.pop_worker_restarts()
    assert event.startswith("restarted the env worker of task 'c1' (index 1): ")
    assert "SIGKILL" in event and "'step'" in event and "\n" not in event
    assert event in capsys.readouterr().err
    assert env.pop_worker_restarts() == []

    restarted = env.vector_env.processes[1]
    assert restarted.is_alive() and restarted.pid != killed.pid
    for steps in (1, 2):
        res, want = env.step(ACTIONS), ref.step(ACTIONS)
        np.testing.assert_array_equal(res.obs[1], [steps, 1, _seed_obs(1, 1)])
        assert res.reward[1] == 10.0 * steps + 1 and not res.truncated[1]
        for t in (0, 2):
            _assert_task_equal(res, want, t)
        if shared_memory:  # the new worker writes into the same shared memory
            np.testing.assert_array_equal(env.vector_env.observations, res.obs)
    assert env.pop_worker_restarts() == []
    assert list(env.vector_env.get_attr("steps")) == res.obs[:, 0].tolist()  # gymnasium's calls
    _assert_closed(env, [killed])
    ref.close()


@pytest.mark.parametrize(("strategy", "shared_memory"), MODES)
def test_env_raising_in_step_is_restarted(strategy: str, shared_memory: bool) -> None:
    env = _make(strategy, shared_memory, crash_on_step={2: 3})
    ref = _make(strategy, shared_memory)
    np.testing.assert_array_equal(env.reset(), ref.reset())
    env.step(ACTIONS)
    ref.step(ACTIONS)
    crashed = env.step_task(2, ACTIONS[2])  # the 2nd step of task 2
    np.testing.assert_array_equal(crashed.obs, [2, 2, -1])
    ref.step_task(2, ACTIONS[2])
    old_env = getattr(env.vector_env, "envs", [None] * 3)[2]  # sync mode: the env itself

    res, want = env.step(ACTIONS), ref.step(ACTIONS)  # task 2's 3rd step raises
    np.testing.assert_array_equal(res.truncated, [False, False, True])
    _assert_restarted_step(StepResult(*(x[2] for x in res)), [2, 2, -1], 2, restart=1)
    for t in (0, 1):
        _assert_task_equal(res, want, t)
    (event,) = env.pop_worker_restarts()
    assert event.startswith("restarted the env worker of task 'c2' (index 2): ")
    assert "SimulatedMujocoError: unstable simulation at step 3 (on 'step')" in event
    assert event.endswith("restart 1 of this task, 1 in a row")
    if old_env is not None:
        assert env.vector_env.envs[2] is not old_env

    res = env.step(ACTIONS)
    np.testing.assert_array_equal(res.obs[2], [1, 2, _seed_obs(2, 1)])
    assert res.success.tolist() == [1.0, 1.0, 0.0] and not res.truncated.any()
    assert env.pop_worker_restarts() == []
    env.close()
    ref.close()


@pytest.mark.parametrize(("strategy", "shared_memory"), MODES[:2])
def test_env_that_keeps_crashing_raises(strategy: str, shared_memory: bool) -> None:
    env = _make(strategy, shared_memory, crash_on_step={1: 1})  # every step of task 1 raises
    env.reset()
    processes = list(getattr(env.vector_env, "processes", ()))
    last = np.array([0, 1, -1])
    for restart in (1, 2, 3):
        res = env.step(ACTIONS)
        _assert_restarted_step(StepResult(*(x[1] for x in res)), last, 1, restart)
        np.testing.assert_array_equal(res.obs[[0, 2], 0], [restart, restart])
        last = res.obs[1]
        processes += list(getattr(env.vector_env, "processes", ()))
    events = env.pop_worker_restarts()
    assert [e.rsplit(", ", 1)[1] for e in events] == [f"{k} in a row" for k in (1, 2, 3)]
    with pytest.raises(
        RuntimeError,
        match=r"worker of task 1 \(c1\) failed on 'step' again after 3 restarts in a row: "
        r"SimulatedMujocoError",
    ):
        env.step(ACTIONS)
    assert env.pop_worker_restarts() == []
    with pytest.raises(RuntimeError, match=r"task 1 \(c1\) failed earlier"):
        env.step_task(1, ACTIONS[1])
    _assert_closed(env, processes)


@pytest.mark.parametrize("strategy", ["sync", "async"])
def test_env_that_cannot_reset_raises(strategy: str) -> None:
    env = _make(strategy, resets_ok={0: 0})  # every reset of task 0 raises
    env.reset_task(1)
    with pytest.raises(
        RuntimeError,
        match=r"worker of task 0 \(c0\) failed on 'reset after a restart' again after 3 "
        r"restarts in a row: SimulatedMujocoError: reset 1 of env 0",
    ):
        env.reset()
    events = env.pop_worker_restarts()
    assert len(events) == 3 and "(on 'reset')" in events[0]
    assert all("(on 'reset after a restart')" in e for e in events[1:])
    _assert_closed(env, [])


@pytest.mark.parametrize("strategy", ["sync", "async"])
def test_no_restarts_raises_at_once(strategy: str) -> None:
    env = _make(strategy, crash_on_step={1: 1})
    env.max_worker_restarts = 0
    env.reset()
    with pytest.raises(
        RuntimeError, match=r"worker of task 1 \(c1\) failed on 'step': SimulatedMujocoError"
    ):
        env.step_task(1, ACTIONS[1])
    with pytest.raises(RuntimeError, match="failed earlier"):
        env.step(ACTIONS)
    assert env.pop_worker_restarts() == []
    _assert_closed(env, [])


class _Interrupted(_StepCounter):
    def step(self, action):
        raise KeyboardInterrupt


def test_interrupted_worker_is_not_restarted() -> None:
    fns = [partial(_make_counter, 0, None, None), partial(_Interrupted, 1, None, None)]
    env = _CounterTaskEnv(make_vector_env(fns, "async"), ("c0", "c1"), max_episode_steps=HORIZON)
    env.reset()
    with pytest.raises(KeyboardInterrupt, match=r"worker of task 1 \(c1\) interrupted"):
        env.step(ACTIONS[:2])
    assert env.pop_worker_restarts() == []
    _assert_closed(env, [])


def test_step_task_and_resets_restart_killed_workers() -> None:
    env = _make("async")
    env.reset()
    env.step(ACTIONS)
    killed = list(env.vector_env.processes)
    os.kill(killed[0].pid, signal.SIGKILL)  # not joined: it may still be dying
    res = env.step_task(0, ACTIONS[0])
    _assert_restarted_step(res, [1, 0, -1], 0, restart=1)
    assert env.step_task(0, ACTIONS[0]).obs[0] == 1

    os.kill(env.vector_env.processes[2].pid, signal.SIGKILL)
    np.testing.assert_array_equal(env.reset_task(2), [0, 2, _seed_obs(2, 1)])
    os.kill(env.vector_env.processes[1].pid, signal.SIGKILL)
    obs = env.reset()
    np.testing.assert_array_equal(obs[1], [0, 1, _seed_obs(1, 1)])
    np.testing.assert_array_equal(obs[[0, 2], 0], [0, 0])
    events = env.pop_worker_restarts()
    assert [e.split(": ", 1)[0] for e in events] == [
        f"restarted the env worker of task 'c{t}' (index {t})" for t in (0, 2, 1)
    ]
    assert [e.split("(on ", 1)[1].split(")")[0] for e in events] == ["'step'", "'reset'", "'reset'"]
    np.testing.assert_array_equal(env.step(ACTIONS).obs[:, 0], [1, 1, 1])
    _assert_closed(env, killed)


def test_restart_seed_is_deterministic() -> None:
    assert restart_seed(SEED, 4, 2) == documented_restart_seed(SEED, 4, 2)
    assert restart_seed(-1, 0, 1) == documented_restart_seed(2**64 - 1, 0, 1)  # seed mod 2**64
    seeds = {restart_seed(SEED, t, k) for t in range(3) for k in (1, 2)}
    assert len(seeds) == 6 and all(0 <= s < 2**32 for s in seeds)
    assert restart_seed(SEED, 1, 2) == restart_seed(SEED, 1, 2) != restart_seed(SEED + 1, 1, 2)
    assert restart_seed(None, 1, 2) is None


def test_training_run_survives_a_killed_worker(tmp_path) -> None:
    """A SIGKILLed env worker mid-run: the run finishes, the restart is in `events.log` with
    its task's name and counted in that epoch's record; the other epochs have none."""
    import json

    import jax
    from conftest import tiny_train_config

    from camrl_jax.train import train

    env = _make("async")
    step, calls = env.step, [0]

    def step_and_kill(actions):
        calls[0] += 1
        if calls[0] == 20:  # after the 16 prefill steps, inside epoch 0
            worker = env.vector_env.processes[1]
            os.kill(worker.pid, signal.SIGKILL)
            worker.join(5.0)
        return step(actions)

    env.step = step_and_kill
    with jax.disable_jit(False):  # a real (tiny) run: jitted
        run_dir = train(tiny_train_config(algo="sac", out=str(tmp_path / "run")), env)
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [0, 1]
    assert [r.get("worker_restarts", 0) for r in records] == [1, 0]
    events = (run_dir / "events.log").read_text().splitlines()
    assert len(events) == 1 and events[0].startswith("epoch 0: restarted the env worker of task")
    assert "'c1'" in events[0] and "SIGKILL" in events[0]
    assert not any(p.is_alive() for p in env.vector_env.processes)  # `train` closed the env


def test_a_blocks_restart_seed_uses_the_whole_sets_task_index() -> None:
    """A process's block of tasks (first_task_index 5): its task 2 restarts with the seed of
    task 7 of the whole set, by the documented formula."""
    env = _make("sync", False, crash_on_step={2: 2})
    env.first_task_index = 5
    env.reset()
    env.step(ACTIONS)
    res = env.step(ACTIONS)  # task 2's 2nd step raises
    assert res.truncated.tolist() == [False, False, True]
    np.testing.assert_array_equal(res.obs[2], [0, 2, _seed_obs(2, 1, first_task_index=5)])
    assert _seed_obs(2, 1, first_task_index=5) != _seed_obs(2, 1)
    env.close()


class _Unpicklable(_StepCounter):
    """A `_StepCounter` that `snapshot.snapshot` cannot pickle (it holds a lambda)."""

    def __init__(self, *args: Any):
        super().__init__(*args)
        self.hook = lambda: None


def _make_snapshotting(strategy: str, env_cls: dict[int, type] | None = None) -> _CounterTaskEnv:
    """`_make`'s envs (task ``t`` of class ``env_cls[t]``) in `snapshot.SnapshotWrapper`s."""
    env_cls = env_cls or {}

    def make(t: int) -> gym.Env:
        return gym.wrappers.TimeLimit(env_cls.get(t, _StepCounter)(t, None, None), HORIZON)

    fns = [snapshot.wrap_env_fn(partial(make, t)) for t in range(3)]
    vec = make_vector_env(fns, strategy)
    return _CounterTaskEnv(vec, ("c0", "c1", "c2"), max_episode_steps=HORIZON, seed=SEED)


@pytest.mark.parametrize("strategy", ["sync", "async"])
def test_state_round_trips_through_the_vector_envs_calls(strategy: str) -> None:
    """`get_state` / `set_state` through `VectorEnv.call` / `set_attr`: the restored envs step
    as the saved ones did, and a load drops the blob staged for it."""
    env = _make_snapshotting(strategy)
    env.reset()
    env.step(ACTIONS)
    env.step_task(1, ACTIONS[1])
    state = json.loads(json.dumps(env.get_state()))
    want = [env.step(ACTIONS) for _ in range(4)]  # task 1's episode ends on the 3rd
    env.set_state(state)
    for res, ref in zip([env.step(ACTIONS) for _ in range(4)], want):
        for t in range(3):
            _assert_task_equal(res, ref, t)
    assert env.vector_env.get_attr(snapshot.STAGED) == (None, None, None)
    env.close()


def test_get_state_of_a_dead_worker_raises_and_restarts_nothing() -> None:
    env = _make_snapshotting("async")
    env.reset()
    killed = env.vector_env.processes[1]
    os.kill(killed.pid, signal.SIGKILL)
    killed.join(5.0)
    with pytest.raises(
        RuntimeError,
        match=r"task 1 \(c1\) failed on 'get_snapshot': its process was killed by SIGKILL",
    ):
        env.get_state()
    assert env.pop_worker_restarts() == []
    np.testing.assert_array_equal(env.step_task(0, ACTIONS[0]).obs, [1, 0, -1])  # still served
    with pytest.raises(RuntimeError, match=r"task 1 \(c1\) failed earlier"):
        env.step(ACTIONS)
    _assert_closed(env, [killed])


def test_get_state_of_a_worker_raising_in_the_call_raises() -> None:
    """A worker whose env raises inside ``vector_env.call`` (gymnasium then retires it): a
    RuntimeError names its task; the other workers keep their pipes in step."""
    env = _make_snapshotting("async", {2: _Unpicklable})
    env.reset()
    with pytest.raises(RuntimeError, match=r"worker of task 2 \(c2\) failed on 'get_snapshot': "):
        env.get_state()
    assert env.vector_env.parent_pipes[2] is None
    for steps in (1, 2):
        np.testing.assert_array_equal(env.step_task(1, ACTIONS[1]).obs, [steps, 1, -1])
    _assert_closed(env, [])
