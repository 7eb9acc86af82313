"""Tests for the MiniGrid `TaskEnv` (minigrid9): encoding, masks, autoreset, curriculum, seeding."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from camrl_jax.envs import StepResult, UnknownTaskSetError, make_env
from camrl_jax.envs.minigrid import MiniGridTaskEnv, make_minigrid_env
from camrl_jax.envs.minigrid_tasks import CURRICULA, OBS_DIM, encode_observation
from camrl_jax.envs.registry import MINIGRID9_TASKS

T, ACT_DIM = 9, 7
EMPTY, DYN_OBS = 3, 2  # task indices of Empty-16x16 and Dynamic-Obstacles-16x16


def _assert_batched(res: StepResult) -> None:
    assert isinstance(res, StepResult)
    assert res.obs.shape == res.next_obs.shape == (T, OBS_DIM)
    assert res.obs.dtype == res.next_obs.dtype == np.float32
    for field, dtype in [("reward", np.float32), ("terminated", bool), ("truncated", bool)]:
        assert getattr(res, field).shape == (T,), field
        assert getattr(res, field).dtype == dtype, field
    assert res.success.shape == (T,) and res.success.dtype == np.float32
    _assert_obs(res.obs)
    _assert_obs(res.next_obs)


def _assert_obs(obs: np.ndarray) -> None:
    assert obs.dtype == np.float32 and obs.shape[-1] == OBS_DIM == 151
    assert (obs >= 0).all() and (obs <= 1).all()
    np.testing.assert_array_equal(obs[..., 147:].sum(-1), 1.0)  # one-hot direction
    assert set(np.unique(obs[..., 147:])) <= {0.0, 1.0}


def _assert_equal_results(a: StepResult, b: StepResult) -> None:
    for field in StepResult._fields:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def _empty_plan(gym_id: str) -> list[int]:
    """Actions solving MiniGrid-Empty-NxN: start (1, 1) facing east, goal at (N-2, N-2)."""
    n = int(gym_id.split("-")[2].split("x")[0])
    return [2] * (n - 3) + [1] + [2] * (n - 3)  # forward..., turn right, forward...


@pytest.fixture
def env():
    with make_minigrid_env("minigrid9", seed=0, vector_strategy="sync") as e:
        yield e


# -------------------------------------------------------------------------- construction


def test_curricula_cover_minigrid9_with_existing_ids() -> None:
    assert tuple(CURRICULA) == MINIGRID9_TASKS
    for task, chain in CURRICULA.items():
        assert chain[-1] == task and len(set(chain)) == len(chain) >= 2
        for gym_id in chain:
            gym.spec(gym_id)  # raises if minigrid 3.2.0 lacks it


def test_make_env_and_spaces() -> None:
    with make_env("minigrid9", seed=0) as e:
        assert isinstance(e, MiniGridTaskEnv) and e.curriculum == "mrcl"
        assert e.task_names == MINIGRID9_TASKS and e.num_tasks == T
        assert e.discrete and e.obs_dim == OBS_DIM and e.act_dim == ACT_DIM
        assert e.obs_dtype == np.float32
        np.testing.assert_array_equal(e.action_low, np.zeros(ACT_DIM, np.float32))
        np.testing.assert_array_equal(e.action_high, np.full(ACT_DIM, 6, np.float32))
        steps = [gym.make(i).unwrapped.max_steps for c in CURRICULA.values() for i in c]
        assert e.max_episode_steps == max(steps) == 2560  # DoorKey-16x16
        assert [len(v) for v in e.variants] == [2, 4, 4, 4, 3, 6, 3, 3, 6]
    with make_env("MiniGrid9", seed=0, vector_strategy="sync", curriculum="none") as e:
        assert e.curriculum == "none" and e.variants == tuple((t,) for t in MINIGRID9_TASKS)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match=r"unknown curriculum 'lp'; valid choices: mrcl, none"):
        make_minigrid_env("minigrid9", seed=0, curriculum="lp")
    with pytest.raises(ValueError, match=r"unknown curriculum"):
        make_env("minigrid9", seed=0, curriculum="lp")
    with pytest.raises(ValueError, match=r"'mt10' belongs to suite 'metaworld', not minigrid"):
        make_minigrid_env("mt10", seed=0)
    with pytest.raises(UnknownTaskSetError, match="valid choices"):
        make_minigrid_env("minigrid10", seed=0)
    with pytest.raises(ValueError, match="unknown vector_strategy 'thread'"):
        make_minigrid_env("minigrid9", seed=0, vector_strategy="thread")
    with pytest.raises(ValueError, match="seed must be a non-negative int"):
        make_minigrid_env("minigrid9", seed=-1)
    with pytest.raises(ValueError, match="no MiniGrid curriculum for"):
        MiniGridTaskEnv(("MiniGrid-Empty-5x5-v0",), seed=0)


# -------------------------------------------------------------------- observations, actions


def test_reset_step_shapes_and_encoding(env: MiniGridTaskEnv) -> None:
    obs = env.reset()
    assert obs.shape == (T, OBS_DIM)
    _assert_obs(obs)
    for t in range(T):
        inner = env._envs[t][env.current_variants()[t]].unwrapped
        raw = inner.gen_obs()
        np.testing.assert_array_equal(obs[t], encode_observation(raw))
        assert obs[t, 147 + inner.agent_dir] == 1.0
        scale = np.array([10.0, 5.0, 2.0], np.float32)  # largest object, colour, state index
        np.testing.assert_allclose(obs[t, :147], (raw["image"] / scale).reshape(-1), rtol=1e-6)
    rng = np.random.default_rng(0)
    expected = np.zeros(T, np.int64)
    for _ in range(5):
        res = env.step(env.random_actions(rng))
        _assert_batched(res)
        expected = np.where(res.terminated | res.truncated, 0, expected + 1)
        np.testing.assert_array_equal(env.path_lengths(), expected)
    one = env.step_task(4, np.int32(2))  # Fetch: forward never ends an episode
    assert one.obs.shape == one.next_obs.shape == (OBS_DIM,)
    for field in ("reward", "terminated", "truncated", "success"):
        assert getattr(one, field).shape == (), field
    assert one.reward.dtype == one.success.dtype == np.float32 and one.terminated.dtype == bool
    _assert_obs(one.obs)
    expected[4] += 1
    np.testing.assert_array_equal(env.path_lengths(), expected)
    _assert_obs(env.reset_task(4))
    expected[4] = 0
    np.testing.assert_array_equal(env.path_lengths(), expected)


def test_action_masks_and_random_actions(env: MiniGridTaskEnv) -> None:
    mask = env.action_mask
    assert mask.shape == (T, ACT_DIM) and mask.dtype == bool
    assert mask.sum(1).tolist() == [7, 7, 3, 7, 7, 7, 7, 7, 7]
    np.testing.assert_array_equal(mask[DYN_OBS], [1, 1, 1, 0, 0, 0, 0])
    rng = np.random.default_rng(0)
    draws = np.stack([env.random_actions(rng) for _ in range(400)])
    assert draws.dtype == np.int32 and draws.shape == (400, T)
    assert mask[np.arange(T), draws].all()
    assert set(draws[:, DYN_OBS]) == {0, 1, 2} and set(draws[:, 0]) == set(range(7))


def test_invalid_actions_raise_before_any_env_moves(env: MiniGridTaskEnv) -> None:
    env.reset()
    acts = np.zeros(T, np.int64)
    acts[DYN_OBS] = 3
    with pytest.raises(ValueError, match=r"action 3 is not valid for task 2 \(MiniGrid-Dynamic"):
        env.step(acts)
    with pytest.raises(ValueError, match=r"valid: \[0, 1, 2\]"):
        env.step_task(DYN_OBS, 5)
    with pytest.raises(ValueError, match=r"action 7 is not valid for task 0 .*valid: \[0, 1,"):
        env.step_task(0, 7)
    with pytest.raises(ValueError, match="action -1 is not valid"):
        env.step(np.full(T, -1))
    with pytest.raises(ValueError, match=r"actions must be \[9\] integers"):
        env.step(np.zeros(T, np.float32))
    with pytest.raises(ValueError, match=r"actions must be \[9\] integers"):
        env.step(np.zeros((T, ACT_DIM), np.int32))
    with pytest.raises(ValueError, match="action must be a 0-d integer"):
        env.step_task(0, np.array([1]))
    with pytest.raises(IndexError, match="out of range"):
        env.step_task(T, 0)
    assert env.path_lengths().tolist() == [0] * T


# ----------------------------------------------------------------- episodes and curriculum


def test_solved_empty_episode_success_autoreset_and_teacher_feed(env: MiniGridTaskEnv) -> None:
    env.reset()
    variant = env.current_variants()[EMPTY]
    gym_id = env.variants[EMPTY][variant]
    teacher = env.teachers[EMPTY]
    plan = _empty_plan(gym_id)
    for k, a in enumerate(plan):
        acts = np.zeros(T, np.int64)  # turning left never ends an episode
        acts[EMPTY] = a
        res = env.step(acts)
        _assert_batched(res)
        last = k == len(plan) - 1
        assert res.terminated.tolist() == [last if t == EMPTY else False for t in range(T)]
        assert not res.truncated.any()
        assert res.success.tolist() == [float(last and t == EMPTY) for t in range(T)]
        if not last:
            np.testing.assert_array_equal(res.next_obs, res.obs)
            assert teacher.num_updates == 0
    max_steps = gym.make(gym_id).unwrapped.max_steps
    assert res.reward[EMPTY] == pytest.approx(1 - 0.9 * len(plan) / max_steps)
    np.testing.assert_array_equal(np.delete(res.reward, EMPTY), 0.0)
    # autoreset: obs is a fresh start (facing east), next_obs the final one (on the goal)
    assert not np.array_equal(res.next_obs[EMPTY], res.obs[EMPTY])
    assert res.obs[EMPTY, 147] == 1.0 and res.next_obs[EMPTY, 148] == 1.0
    assert env.path_lengths()[EMPTY] == 0 and env.path_lengths()[0] == len(plan)
    # the finished episode was fed to Empty's teacher only
    assert teacher.num_updates == 1
    assert teacher.state_dict()["returns"][variant] == [pytest.approx(float(res.reward[EMPTY]))]
    assert [tch.num_updates for tch in env.teachers] == [int(t == EMPTY) for t in range(T)]


def test_success_only_on_positive_terminal_reward(env: MiniGridTaskEnv) -> None:
    env.reset()
    rng = np.random.default_rng(1)
    ends = failures = 0
    for _ in range(400):
        res = env.step(env.random_actions(rng))
        np.testing.assert_array_equal(res.success, (res.terminated & (res.reward > 0)) * 1.0)
        done = res.terminated | res.truncated
        ends += done.sum()
        failures += (res.terminated & (res.reward <= 0)).sum()  # lava, collision, wrong object
    assert failures > 0
    assert sum(tch.num_updates for tch in env.teachers) == ends > 0


def test_training_starts_on_easiest_variants(env: MiniGridTaskEnv) -> None:
    for dist in env.epoch_metrics()["mrcl_distribution"]:
        assert dist[0] > 0.9
    counts = np.zeros((T, 6))
    for _ in range(100):  # resets feed nothing: the distributions stay put
        env.reset()
        counts[np.arange(T), env.current_variants()] += 1
    assert (counts[:, 0] >= 80).all()
    assert counts[:, 2:].sum() == 0
    assert sum(tch.num_updates for tch in env.teachers) == 0


def test_evaluation_uses_hardest_variant_and_feeds_nothing(env: MiniGridTaskEnv) -> None:
    env.reset()
    rng = np.random.default_rng(2)
    for _ in range(60):
        env.step(env.random_actions(rng))
    before = [tch.state_dict() for tch in env.teachers]
    hardest = [len(v) - 1 for v in env.variants]
    with env.evaluation():
        with pytest.raises(RuntimeError, match=r"running training episodes.*inside evaluation"):
            env.step(env.random_actions(rng))  # training episodes are not stepped inside
        with pytest.raises(RuntimeError, match="already inside"), env.evaluation():
            pass
        env.reset()
        assert env.current_variants().tolist() == hardest
        ends = 0
        for _ in range(300):
            res = env.step(env.random_actions(rng))
            ends += (res.terminated | res.truncated).sum()
            assert env.current_variants().tolist() == hardest  # autoresets too
        assert ends > 0
        env.reset_task(1)
        assert env.current_variants()[1] == hardest[1]
    assert [tch.state_dict() for tch in env.teachers] == before
    with pytest.raises(RuntimeError, match=r"tasks \[0, 1, .*evaluation episodes.*after leaving"):
        env.step(env.random_actions(rng))  # evaluation episodes are not stepped after
    env.reset()
    assert max(env.current_variants()) < max(hardest)
    _assert_batched(env.step(env.random_actions(rng)))


def test_evaluation_keeps_untouched_training_episodes(env: MiniGridTaskEnv) -> None:
    env.reset()
    for _ in range(3):
        env.step_task(EMPTY, 0)
    with env.evaluation():
        env.reset_task(0)
        env.step_task(0, 1)
        with pytest.raises(RuntimeError, match=r"tasks \[3\] are running training episodes"):
            env.step_task(EMPTY, 0)
    with pytest.raises(RuntimeError, match=r"tasks \[0\] are running evaluation episodes"):
        env.step_task(0, 0)
    # Empty's training episode goes on where it was; solving it feeds Empty's teacher
    assert env.path_lengths()[EMPTY] == 3
    plan = [0, *_empty_plan(env.variants[EMPTY][env.current_variants()[EMPTY]])]  # 4th left: east
    for a in plan:
        res = env.step_task(EMPTY, a)
    assert res.success == 1.0 and env.teachers[EMPTY].num_updates == 1
    assert env.teachers[0].num_updates == 0


def test_epoch_metrics_json(env: MiniGridTaskEnv) -> None:
    env.reset()
    rng = np.random.default_rng(3)
    for _ in range(200):
        env.step(env.random_actions(rng))
    metrics = json.loads(json.dumps(env.epoch_metrics()))
    assert set(metrics) == {"mrcl_distribution", "mrcl_mastering"}
    for dist, mast, chain in zip(
        metrics["mrcl_distribution"], metrics["mrcl_mastering"], CURRICULA.values()
    ):
        assert len(dist) == len(mast) == len(chain)
        assert sum(dist) == pytest.approx(1.0) and min(dist) >= 0
        assert all(0 <= m <= 1 for m in mast)


def test_curriculum_none_runs_hardest_variants() -> None:
    with make_minigrid_env("minigrid9", seed=0, curriculum="none") as e:
        assert e.teachers == (None,) * T and e.epoch_metrics() == {}
        assert e.max_episode_steps == 2560
        e.reset()
        assert e.current_variants().tolist() == [0] * T
        names = [type(envs[0].unwrapped).__name__ for envs in e._envs]
        assert names[EMPTY] == "EmptyEnv" and e._envs[EMPTY][0].unwrapped.width == 16
        rng = np.random.default_rng(4)
        for _ in range(50):
            _assert_batched(e.step(e.random_actions(rng)))
        with e.evaluation():
            e.reset()
    # any MiniGrid id works as a task without a curriculum: solve Empty-5x5 via step_task
    with MiniGridTaskEnv(("MiniGrid-Empty-5x5-v0",), seed=0, curriculum="none") as e:
        first = e.reset_task(0)
        for a in _empty_plan("MiniGrid-Empty-5x5-v0"):
            res = e.step_task(0, a)
        assert (
            res.terminated and res.success == 1.0 and res.reward == pytest.approx(1 - 0.9 * 5 / 100)
        )
        np.testing.assert_array_equal(res.obs, first)  # fixed start: the reset obs repeats
        assert not np.array_equal(res.next_obs, res.obs)


def test_determinism_same_seed_same_results() -> None:
    def run(seed: int) -> tuple[list[StepResult], dict]:
        with make_minigrid_env("minigrid9", seed=seed) as e:
            results, rng = [e.reset()], np.random.default_rng(5)
            for k in range(300):
                results.append(e.step(e.random_actions(rng)))
                if k == 150:
                    results.append(e.reset_task(6))
            return results, e.epoch_metrics()

    (a, ma), (b, mb), (c, _) = run(0), run(0), run(1)
    for x, y in zip(a, b):
        if isinstance(x, StepResult):
            _assert_equal_results(x, y)
        else:
            np.testing.assert_array_equal(x, y)
    assert ma == mb
    assert not all(np.array_equal(np.asarray(x[0]), np.asarray(z[0])) for x, z in zip(a, c))


def test_close_twice_and_use_after_close() -> None:
    e = make_minigrid_env("minigrid9", seed=0)
    e.reset()
    e.close()
    e.close()
    with pytest.raises(RuntimeError, match="closed"):
        e.reset()
    with pytest.raises(RuntimeError, match="closed"):
        e.step(np.zeros(T, np.int64))


def test_seeds_differ_per_task_and_later_resets_continue_the_rng() -> None:
    task = "MiniGrid-DoorKey-16x16-v0"  # random layout: wall, door, key and agent positions
    with MiniGridTaskEnv((task, task), seed=0, curriculum="none") as e:
        first = e.reset()
        assert not np.array_equal(first[0], first[1])  # seeded from (seed, 0, 0) vs (seed, 1, 0)
        layouts = {e.reset_task(0).tobytes() for _ in range(5)} | {first[0].tobytes()}
        assert len(layouts) > 1  # no re-seeding on later resets
    with MiniGridTaskEnv((task, task), seed=0, curriculum="none") as e:
        np.testing.assert_array_equal(e.reset(), first)
