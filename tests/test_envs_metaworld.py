"""Tests for the env adapter layer: registry, Meta-World `TaskEnv`, autoreset and seeding."""

from __future__ import annotations

import types
from collections.abc import Iterator

import gymnasium as gym
import metaworld
import numpy as np
import pytest
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from camrl_jax.envs import TASK_SETS, StepResult, TaskEnv, UnknownTaskSetError, make_env, snapshot
from camrl_jax.envs import metaworld as mw
from camrl_jax.envs.metaworld import MetaWorldTaskEnv
from camrl_jax.envs.registry import get_task_set

OBS_DIM, ACT_DIM, HORIZON = 39, 4, 500


def _assert_batched(res: StepResult, num_tasks: int, obs_dim: int = OBS_DIM) -> None:
    assert isinstance(res, StepResult)
    assert res.obs.shape == res.next_obs.shape == (num_tasks, obs_dim)
    assert res.obs.dtype == res.next_obs.dtype == np.float32
    for field, dtype in [("reward", np.float32), ("terminated", bool), ("truncated", bool)]:
        assert getattr(res, field).shape == (num_tasks,), field
        assert getattr(res, field).dtype == dtype, field
    assert res.success.shape == (num_tasks,)
    assert res.success.dtype == np.float32
    assert np.isin(res.success, [0.0, 1.0]).all()


def _assert_equal_results(a: StepResult, b: StepResult) -> None:
    for field in StepResult._fields:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def _reach_action(obs: np.ndarray) -> np.ndarray:
    """Scripted reach controller: move the hand (obs[:3]) to the goal (obs[36:39])."""
    action = np.zeros((obs.shape[0], ACT_DIM), dtype=np.float32)
    action[:, :3] = np.clip(10.0 * (obs[:, 36:39] - obs[:, :3]), -1.0, 1.0)
    return action


@pytest.fixture(scope="module")
def mt1() -> Iterator[MetaWorldTaskEnv]:
    with make_env("mt1", seed=0, vector_strategy="sync") as env:
        yield env


@pytest.fixture(scope="module")
def mt3() -> Iterator[MetaWorldTaskEnv]:
    with make_env("mt3", seed=0, vector_strategy="sync") as env:
        yield env


# ------------------------------------------------------------------------------------ registry


def test_registry_contents_and_order() -> None:
    metaworld_sets = [name for name, ts in TASK_SETS.items() if ts.suite == "metaworld"]
    assert metaworld_sets == ["mt1", "mt3", "mt10", "mt50"]
    assert set(TASK_SETS) == {
        *metaworld_sets,
        "minigrid9",
        "cheetah-vel",
        "ant-dir",
        "atari10",
        "ravens10",
    }
    assert TASK_SETS["mt1"].tasks == ("reach-v3",)
    assert TASK_SETS["mt3"].tasks == ("reach-v3", "drawer-close-v3", "button-press-topdown-v3")
    # Task order must be the benchmark's train_classes order (= vector env order).
    assert TASK_SETS["mt10"].tasks == tuple(metaworld.env_dict.MT10_V3)
    assert TASK_SETS["mt50"].tasks == tuple(metaworld.env_dict.MT50_V3)
    suite, tasks = get_task_set("Mt10")
    assert (suite, tasks) == ("metaworld", TASK_SETS["mt10"].tasks)
    assert get_task_set(" MT3 ") is TASK_SETS["mt3"]


@pytest.mark.parametrize(
    ("bad", "words"),
    [
        ("mt11", ["unknown task set 'mt11' (closest: mt1, mt10", "mt10, mt50, minigrid9"]),
        ("", ["unknown task set ''", "a comma-separated list of task names"]),
        ("reach-v2", ["'reach-v2'", "reach-v3"]),
        ("reach-v3,pull-v3", ["unknown task 'pull-v3' in 'reach-v3,pull-v3'"]),
        ("reach-v3,MiniGrid-Empty-16x16-v0", ["mix the suites metaworld, minigrid"]),
        ("reach-v3,Reach-V3", ["name a task twice"]),
    ],
)
def test_unknown_task_set_error(bad: str, words: list[str]) -> None:
    with pytest.raises(UnknownTaskSetError) as info:
        make_env(bad, seed=0, vector_strategy="sync")
    for word in words:
        assert word in str(info.value)
    assert isinstance(info.value, ValueError)


def test_a_task_list_is_a_task_set_in_its_order() -> None:
    ts = get_task_set(" Reach-Wall-v3, coffee-button-v3 ")
    assert ts == ("metaworld", ("reach-wall-v3", "coffee-button-v3"))
    assert get_task_set("push-v3").tasks == ("push-v3",)  # one task
    grid = "MiniGrid-Empty-16x16-v0,MiniGrid-DoorKey-16x16-v0"
    assert get_task_set(grid.lower()) == ("minigrid", tuple(grid.split(",")))


def test_a_task_list_draws_its_goals_from_mt50(monkeypatch) -> None:
    """A listed task's env is MT50's env of that task (its goals, seed, one-hot off), in the
    list's order; MT50 itself (30 s to draw) is stood in for by the two tasks' own goals."""
    import camrl_jax.envs.metaworld as mw

    tasks = ("coffee-button-v3", "reach-wall-v3")
    ones = [metaworld.MT1(t, seed=3) for t in tasks]

    stand_in = types.SimpleNamespace(
        train_classes={t: m.train_classes[t] for t, m in zip(tasks, ones, strict=True)},
        train_tasks=[task for m in ones for task in m.train_tasks],
    )
    monkeypatch.setattr(mw, "_benchmark", lambda name, seed: stand_in if name == "mt50" else None)
    fns = mw._env_fns(",".join(tasks), 3)
    for env_id, (fn, task) in enumerate(zip(fns, tasks, strict=True)):
        assert fn.keywords["env_cls"] is stand_in.train_classes[task]
        assert [t.env_name for t in fn.keywords["tasks"]] == [task] * 50
        assert (fn.keywords["env_id"], fn.keywords["num_tasks"], fn.keywords["seed"]) == (
            env_id, 2, 3,
        )  # fmt: skip
    with make_env(",".join(tasks), seed=3, vector_strategy="sync") as env:
        assert env.task_names == tasks and env.reset().shape == (2, OBS_DIM)
        _assert_batched(env.step(env.random_actions(np.random.default_rng(0))), 2)


def test_bad_vector_strategy() -> None:
    with pytest.raises(ValueError, match=r"'threads'; valid choices: async, sync"):
        make_env("mt1", seed=0, vector_strategy="threads")


# ------------------------------------------------------------------------ Meta-World, sync mode


def test_mt3_interface_and_env_order(mt3: MetaWorldTaskEnv) -> None:
    assert isinstance(mt3, TaskEnv)
    assert mt3.task_names == TASK_SETS["mt3"].tasks and mt3.num_tasks == 3
    assert (mt3.obs_dim, mt3.act_dim, mt3.max_episode_steps) == (OBS_DIM, ACT_DIM, HORIZON)
    assert mt3.discrete is False
    np.testing.assert_array_equal(mt3.action_low, -np.ones(ACT_DIM, np.float32))
    np.testing.assert_array_equal(mt3.action_high, np.ones(ACT_DIM, np.float32))
    for env, name in zip(mt3.vector_env.envs, mt3.task_names, strict=True):
        assert type(env.unwrapped) is metaworld.ALL_V3_ENVIRONMENTS[name]

    obs = mt3.reset()
    assert obs.shape == (3, OBS_DIM) and obs.dtype == np.float32
    acts = mt3.random_actions(np.random.default_rng(0))
    assert acts.shape == (3, ACT_DIM) and acts.dtype == np.float32
    assert (acts >= -1).all() and (acts <= 1).all() and acts.std() > 0.3
    np.testing.assert_array_equal(acts, mt3.random_actions(np.random.default_rng(0)))
    res = mt3.step(acts)
    _assert_batched(res, 3)
    assert not res.terminated.any() and not res.truncated.any()
    np.testing.assert_array_equal(res.next_obs, res.obs)
    assert not np.array_equal(res.obs, obs)
    with pytest.raises(ValueError, match=r"actions must be \[3, 4\]"):
        mt3.step(np.zeros((2, ACT_DIM)))


def test_truncation_at_500_steps(mt1: MetaWorldTaskEnv) -> None:
    first = mt1.reset()
    rng = np.random.default_rng(0)
    for k in range(1, HORIZON + 1):
        res = mt1.step(mt1.random_actions(rng))
        _assert_batched(res, 1)
        assert not res.terminated[0]
        assert res.truncated[0] == (k == HORIZON), k
        if k < HORIZON:
            np.testing.assert_array_equal(res.next_obs, res.obs)
    # Step 500: obs is the reset obs (hand back at its start), next_obs the true final obs.
    assert not np.allclose(res.next_obs, res.obs)
    np.testing.assert_allclose(res.obs[0, :3], first[0, :3], atol=1e-3)
    assert np.abs(res.next_obs[0, :3] - first[0, :3]).max() > 1e-2
    assert mt1.path_lengths().tolist() == [0]
    mt1.step(mt1.random_actions(rng))
    assert mt1.path_lengths().tolist() == [1]


def test_success_reported_including_final_step(mt1: MetaWorldTaskEnv) -> None:
    obs = mt1.reset()
    successes = []
    for _ in range(HORIZON):
        res = mt1.step(_reach_action(obs))
        _assert_batched(res, 1)
        successes.append(res.success[0])
        obs = res.obs
    assert res.truncated[0]
    assert successes[0] == 0.0 and np.mean(successes) > 0.5
    # Hand holds at the goal: the truncated step's success comes from info['final_info'].
    assert res.success[0] == 1.0
    dist = np.linalg.norm(res.next_obs[0, :3] - res.next_obs[0, 36:39])
    assert dist < 0.05


def test_step_task_sync_moves_only_one_env(mt3: MetaWorldTaskEnv) -> None:
    obs = mt3.reset()
    act = np.array([0.5, -0.5, 0.5, 0.0], np.float32)
    for k in range(1, 4):
        res = mt3.step_task(1, act)
        assert res.obs.shape == res.next_obs.shape == (OBS_DIM,)
        for field in ("reward", "terminated", "truncated", "success"):
            assert getattr(res, field).shape == (), field
        assert res.obs.dtype == res.reward.dtype == res.success.dtype == np.float32
        assert mt3.path_lengths().tolist() == [0, k, 0]
    assert not np.allclose(res.obs, obs[1])
    mt3.step(np.zeros((3, ACT_DIM), np.float32))
    assert mt3.path_lengths().tolist() == [1, 4, 1]
    np.testing.assert_allclose(mt3.reset_task(1)[:3], obs[1, :3], atol=1e-4)
    assert mt3.path_lengths().tolist() == [1, 0, 1]
    with pytest.raises(IndexError):
        mt3.step_task(3, act)
    with pytest.raises(ValueError, match=r"action must be \[4\]"):
        mt3.step_task(0, np.zeros(3))


def test_step_task_sync_truncation(mt1: MetaWorldTaskEnv) -> None:
    mt1.reset()
    act = np.array([0.3, 0.3, 0.3, 0.0], np.float32)
    for k in range(1, HORIZON + 1):
        res = mt1.step_task(0, act)
        assert bool(res.truncated) == (k == HORIZON) and not res.terminated
    assert not np.allclose(res.next_obs, res.obs)
    assert mt1.path_lengths().tolist() == [0]
    _assert_batched(mt1.step(np.zeros((1, ACT_DIM), np.float32)), 1)


class _RecordingVectorEnv:
    """Stands in for SyncVectorEnv: keeps the env constructors, builds nothing."""

    def __init__(self, env_fns, *, autoreset_mode) -> None:
        self.env_fns, self.unwrapped = env_fns, self
        self.metadata = {"autoreset_mode": autoreset_mode}


@pytest.mark.slow
def test_mt10_built_like_make_vec_and_its_shapes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Our MT10 constructors are those of ``gym.make_vec('Meta-World/MT10', seed=...)``
    (metaworld's ``make_mt_envs``), argument for argument; the benchmark (~6 s to draw its
    goals) is built once for both, and once more for our MT10 env (`_benchmark` keeps it)."""
    seed = 5
    benchmark = metaworld.MT10(seed=seed)
    monkeypatch.setattr(metaworld, "MT10", lambda seed=None: benchmark)
    monkeypatch.setattr(gym.vector, "SyncVectorEnv", _RecordingVectorEnv)
    upstream = gym.make_vec(
        "Meta-World/MT10", vector_strategy="sync", seed=seed, autoreset_mode=AutoresetMode.SAME_STEP
    ).env_fns
    mw._benchmark.cache_clear()
    ours = mw._env_fns("mt10", seed)  # draws from the same benchmark
    monkeypatch.undo()
    assert len(ours) == len(upstream) == 10
    for up, mine in zip(upstream, ours, strict=True):
        assert (mine.func, mine.args, mine.keywords) == (up.func, up.args, up.keywords)
    env_up, env_ours = upstream[1](), snapshot.wrap_env_fn(ours[1])()
    with env_up, env_ours:
        assert type(env_ours) is snapshot.SnapshotWrapper
        np.testing.assert_array_equal(env_ours.reset()[0], env_up.reset()[0])
        action = np.full(4, 0.5, np.float32)
        np.testing.assert_array_equal(env_ours.step(action)[0], env_up.step(action)[0])
    with make_env("MT10", seed=seed, vector_strategy="sync") as env:
        assert env.task_names == TASK_SETS["mt10"].tasks and env.num_tasks == 10
        for sub, name in zip(env.vector_env.envs, env.task_names, strict=True):
            assert type(sub.unwrapped) is metaworld.ALL_V3_ENVIRONMENTS[name]
        assert env.reset().shape == (10, OBS_DIM)
        rng = np.random.default_rng(0)
        for _ in range(3):
            _assert_batched(env.step(env.random_actions(rng)), 10)
        assert env.path_lengths().tolist() == [3] * 10


# ------------------------------------------------------------------------ Meta-World, async mode


def test_async_matches_sync_and_step_task_moves_one_env() -> None:
    """Two envs built with seed 0, one async and one sync, step alike: seeding reproduces; an
    env of another seed has other goals."""
    with (
        make_env("mt3", seed=0, vector_strategy="async") as aenv,
        make_env("mt3", seed=0, vector_strategy="sync") as senv,
    ):
        assert isinstance(aenv.vector_env, AsyncVectorEnv) and not aenv.vector_env.shared_memory
        goal_seed0 = aenv.reset()[0, 36:39]
        np.testing.assert_array_equal(goal_seed0, senv.reset()[0, 36:39])
        np.testing.assert_array_equal(aenv.reset(), senv.reset())
        rng_a, rng_s = np.random.default_rng(7), np.random.default_rng(7)
        for _ in range(20):
            acts = aenv.random_actions(rng_a)
            np.testing.assert_array_equal(acts, senv.random_actions(rng_s))
            _assert_equal_results(aenv.step(acts), senv.step(acts))
        np.testing.assert_array_equal(aenv.reset(), senv.reset())
        rng = np.random.default_rng(3)
        for k in range(1, 4):
            act = rng.uniform(-1, 1, ACT_DIM).astype(np.float32)
            _assert_equal_results(aenv.step_task(1, act), senv.step_task(1, act))
            assert aenv.path_lengths().tolist() == [0, k, 0]
        # step_tasks: the async workers of tasks 2 and 0 step together, task 1 stays
        assert aenv.steps_tasks_together and not senv.steps_tasks_together
        pair = [rng.uniform(-1, 1, ACT_DIM).astype(np.float32) for _ in range(2)]
        together = aenv.step_tasks([2, 0], pair)
        for got, t, act in zip(together, [2, 0], pair):
            _assert_equal_results(got, senv.step_task(t, act))
        assert aenv.path_lengths().tolist() == [1, 3, 1]
        with pytest.raises(ValueError, match="once per call"):
            aenv.step_tasks([0, 0], pair)
        acts = aenv.random_actions(rng)
        res = aenv.step(acts)
        _assert_batched(res, 3)
        _assert_equal_results(res, senv.step(acts))
        assert aenv.path_lengths().tolist() == [2, 4, 2]
        np.testing.assert_array_equal(aenv.reset_task(2), senv.reset_task(2))
        assert aenv.path_lengths().tolist() == [2, 4, 0]
        # Drive task 1 through its time limit via the worker pipe; SAME_STEP reset in the worker.
        act = np.array([0.2, 0.4, -0.2, 0.0], np.float32)
        for k in range(5, HORIZON + 1):
            ares = aenv.step_task(1, act)
            assert bool(ares.truncated) == (k == HORIZON)
        for _ in range(5, HORIZON + 1):
            sres = senv.step_task(1, act)
        _assert_equal_results(ares, sres)
        assert not np.allclose(ares.next_obs, ares.obs)
        assert aenv.path_lengths().tolist() == [2, 0, 0]
        acts = aenv.random_actions(rng)
        _assert_equal_results(aenv.step(acts), senv.step(acts))
        assert aenv.path_lengths().tolist() == [3, 1, 1]
    with make_env("mt1", seed=1, vector_strategy="sync") as other:
        assert not np.allclose(other.reset()[0, 36:39], goal_seed0)  # other seed, other goal


# ---------------------------------------------------------------- fake vector envs (fast, exact)


class _CounterEnv(gym.Env):
    """obs = [steps, env_id, 0]; success only on step 3; action[0] > 0.9 raises, action[1] > 0.9
    terminates."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, env_id: int):
        self.env_id, self.curr_path_length = env_id, 0

    def _obs(self) -> np.ndarray:
        return np.array([self.curr_path_length, self.env_id, 0.0])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.curr_path_length = 0
        return self._obs(), {}

    def step(self, action):
        if action[0] > 0.9:
            raise RuntimeError("boom")
        self.curr_path_length += 1
        reward = 10.0 * self.curr_path_length + self.env_id
        info = {"success": float(self.curr_path_length == 3)}
        return self._obs(), reward, bool(action[1] > 0.9), False, info


def _fake_env(strategy: str, shared_memory: bool = False, n: int = 2) -> MetaWorldTaskEnv:
    fns = [lambda i=i: gym.wrappers.TimeLimit(_CounterEnv(i), 3) for i in range(n)]
    if strategy == "sync":
        vec = SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    else:
        vec = AsyncVectorEnv(
            fns, shared_memory=shared_memory, autoreset_mode=AutoresetMode.SAME_STEP
        )
    return MetaWorldTaskEnv(vec, tuple(f"fake{i}" for i in range(n)), max_episode_steps=3)


@pytest.mark.parametrize(
    ("strategy", "shared_memory"), [("sync", False), ("async", False), ("async", True)]
)
def test_fake_autoreset_success_and_termination(strategy: str, shared_memory: bool) -> None:
    with _fake_env(strategy, shared_memory) as env:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros((2, 2)))
        np.testing.assert_array_equal(env.reset(), [[0, 0, 0], [0, 1, 0]])
        one = env.step_task(0, np.zeros(2))  # desynchronise: env 0 is one step ahead
        np.testing.assert_array_equal(one.obs, [1, 0, 0])
        assert one.success == 0.0 and one.reward == 10.0
        res = env.step(np.zeros((2, 2)))
        _assert_batched(res, 2, obs_dim=3)
        np.testing.assert_array_equal(res.success, [0.0, 0.0])
        res = env.step(np.zeros((2, 2)))  # env 0 hits its 3-step limit
        np.testing.assert_array_equal(res.truncated, [True, False])
        np.testing.assert_array_equal(res.next_obs, [[3, 0, 0], [2, 1, 0]])
        np.testing.assert_array_equal(res.obs, [[0, 0, 0], [2, 1, 0]])
        np.testing.assert_array_equal(res.success, [1.0, 0.0])  # env 0's from final_info
        np.testing.assert_array_equal(res.reward, [30.0, 21.0])
        end = env.step_task(1, np.zeros(2))  # env 1's final step, through step_task
        assert end.truncated and not end.terminated and end.success == 1.0
        np.testing.assert_array_equal(end.next_obs, [3, 1, 0])
        np.testing.assert_array_equal(end.obs, [0, 1, 0])
        res = env.step(np.array([[0.0, 1.0], [0.0, 0.0]]))  # env 0 terminates
        np.testing.assert_array_equal(res.terminated, [True, False])
        assert not res.truncated.any()
        np.testing.assert_array_equal(res.next_obs, [[1, 0, 0], [1, 1, 0]])
        np.testing.assert_array_equal(res.obs, [[0, 0, 0], [1, 1, 0]])
        term = env.step_task(1, np.array([0.0, 1.0]))
        assert term.terminated and not term.truncated
        np.testing.assert_array_equal(term.next_obs, [2, 1, 0])
        np.testing.assert_array_equal(term.obs, [0, 1, 0])
        assert env.path_lengths().tolist() == [0, 0]


def test_async_worker_failure_is_reported() -> None:
    env = _fake_env("async")
    env.max_worker_restarts = 0  # report the first failure (restarts: test_worker_restart.py)
    env.reset()
    with pytest.raises(RuntimeError, match=r"worker of task 1 \(fake1\) failed on 'step'.*boom"):
        env.step_task(1, np.array([1.0, 0.0]))
    with pytest.raises(RuntimeError, match="failed earlier"):
        env.step(np.zeros((2, 2)))
    env.close()
    env.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()
