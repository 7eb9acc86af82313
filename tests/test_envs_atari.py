"""Tests for the Atari `TaskEnv` (atari10): shapes, autoreset, seeding, step_task, close.

Everything but the missing-dependency test needs the optional ale-py (skipped without it).
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Iterator
from functools import partial

import numpy as np
import pytest

from camrl_jax.envs import TASK_SETS, MissingDependencyError, StepResult, TaskEnv, make_env
from camrl_jax.envs.registry import ATARI10_TASKS

T, OBS_DIM, NUM_ACTIONS = 10, 54 * 40 * 3, 18  # the first conv's pixels of each frame


def test_missing_ale_py_raises_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    import camrl_jax.envs.atari as atari  # importable without ale-py

    monkeypatch.setitem(sys.modules, "ale_py", None)  # `import ale_py` now fails
    with pytest.raises(MissingDependencyError) as info:
        make_env("atari10", seed=0, vector_strategy="sync")
    assert str(info.value) == (
        "TASKS=atari10 needs the optional Atari extra: pip install -e '.[atari]' (ale-py)"
    )
    assert isinstance(info.value, ImportError)
    with pytest.raises(MissingDependencyError):
        atari.make_game(ATARI10_TASKS[0], seed=0)


# ---------------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def ale() -> object:
    return pytest.importorskip("ale_py")


@pytest.fixture(scope="module")
def atari(ale: object) -> Iterator[TaskEnv]:
    with make_env("atari10", seed=0, vector_strategy="sync") as env:
        yield env


def _make(seed: int, strategy: str = "sync", max_episode_steps: int = 5) -> TaskEnv:
    from camrl_jax.envs.atari import make_atari_env

    return make_atari_env(
        "atari10", seed=seed, vector_strategy=strategy, max_episode_steps=max_episode_steps
    )


def _game(t: int, seed: int, max_episode_steps: int = 5):
    """Game ``t`` alone, seeded with ``seed`` (a TaskEnv's seed + t), reset once more as the
    TaskEnv's first `reset` does."""
    from camrl_jax.envs.atari import make_game

    env = make_game(ATARI10_TASKS[t], seed=seed, max_episode_steps=max_episode_steps)
    env.reset()
    return env


def _assert_batched(res: StepResult) -> None:
    assert isinstance(res, StepResult)
    assert res.obs.shape == res.next_obs.shape == (T, OBS_DIM)
    assert res.obs.dtype == res.next_obs.dtype == np.uint8
    for field, dtype in [("reward", np.float32), ("terminated", bool), ("truncated", bool)]:
        assert getattr(res, field).shape == (T,), field
        assert getattr(res, field).dtype == dtype, field
    assert res.success.dtype == np.float32
    np.testing.assert_array_equal(res.success, np.zeros(T, np.float32))


def _assert_single(res: StepResult) -> None:
    assert res.obs.shape == res.next_obs.shape == (OBS_DIM,)
    assert res.obs.dtype == res.next_obs.dtype == np.uint8
    for field, dtype in [("reward", np.float32), ("terminated", bool), ("truncated", bool)]:
        assert getattr(res, field).shape == (), field
        assert getattr(res, field).dtype == dtype, field
    assert res.success.dtype == np.float32 and res.success == 0.0


def _assert_equal_results(a: StepResult, b: StepResult) -> None:
    for field in StepResult._fields:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


# ---------------------------------------------------------------------------------- sync mode


def test_interface_shapes_and_preprocessing(atari: TaskEnv) -> None:
    assert TASK_SETS["atari10"].tasks == ATARI10_TASKS
    assert atari.task_names == ATARI10_TASKS and atari.num_tasks == T
    assert (atari.obs_dim, atari.act_dim, atari.max_episode_steps) == (OBS_DIM, 18, 27000)
    assert atari.discrete is True and atari.obs_dtype == np.uint8
    assert atari.image_shape == (54, 40, 3) and atari.image_prestrided
    assert atari.action_mask.shape == (T, NUM_ACTIONS) and atari.action_mask.all()
    for sub, name in zip(atari.vector_env.envs, ATARI10_TASKS, strict=True):
        kwargs = sub.spec.kwargs
        assert sub.spec.id == name and sub.spec.max_episode_steps == 27000
        assert kwargs["frameskip"] == 4 and kwargs["repeat_action_probability"] == 0.25
        assert kwargs["full_action_space"] is True and kwargs["obs_type"] == "rgb"
        assert sub.action_space.n == NUM_ACTIONS

    obs = atari.reset()
    assert obs.shape == (T, OBS_DIM) and obs.dtype == np.uint8
    rng = np.random.default_rng(0)
    acts = np.stack([atari.random_actions(rng) for _ in range(200)])
    assert acts.shape == (200, T) and acts.dtype == np.int32
    assert acts.min() == 0 and acts.max() == NUM_ACTIONS - 1
    res = atari.step(acts[0])
    _assert_batched(res)
    assert not res.terminated.any() and not res.truncated.any()
    np.testing.assert_array_equal(res.next_obs, res.obs)
    assert atari.path_lengths().tolist() == [1] * T
    assert not np.array_equal(atari.step(acts[1]).obs, obs)


def test_bad_actions_raise_before_any_game_moves(atari: TaskEnv) -> None:
    atari.reset()
    with pytest.raises(ValueError, match=r"action indices must be in \[0, 18\), got \[.*18"):
        atari.step(np.array([0] * 9 + [18]))
    with pytest.raises(ValueError, match=r"action indices must be in \[0, 18\)"):
        atari.step(np.full(T, -1))
    with pytest.raises(ValueError, match=r"actions must be \[10\] integers, got shape \(9,\)"):
        atari.step(np.zeros(9, np.int32))
    with pytest.raises(ValueError, match=r"dtype float32"):
        atari.step(np.zeros(T, np.float32))
    with pytest.raises(ValueError, match=r"action indices must be in \[0, 18\), got 18"):
        atari.step_task(0, 18)
    with pytest.raises(ValueError, match=r"action must be a 0-d integer, got shape \(1,\)"):
        atari.step_task(0, np.array([1]))
    with pytest.raises(IndexError, match=r"task index 10 out of range \[0, 10\)"):
        atari.step_task(10, 0)
    assert atari.path_lengths().tolist() == [0] * T


def test_step_task_advances_only_its_game(atari: TaskEnv) -> None:
    obs = atari.reset()
    for k in range(1, 4):
        res = atari.step_task(2, np.int32(k))
        _assert_single(res)
        assert atari.path_lengths().tolist() == [0, 0, k] + [0] * 7
    atari.step(np.zeros(T, np.int64))
    assert atari.path_lengths().tolist() == [1, 1, 4] + [1] * 7
    np.testing.assert_array_equal(atari.reset_task(2), obs[2])  # FishingDerby's start screen
    assert atari.path_lengths().tolist() == [1, 1, 0] + [1] * 7


def test_life_loss_is_not_terminal_and_rewards_are_raw(atari: TaskEnv) -> None:
    """Jamesbond (task 1) loses lives long before game over; Yars' Revenge (0) scores > 1."""
    atari.reset_task(1)
    ale_1 = atari.vector_env.envs[1].unwrapped.ale
    lives, rng = ale_1.lives(), np.random.default_rng(1)
    lost_life_at = None
    for k in range(1, 5001):
        res = atari.step_task(1, rng.integers(NUM_ACTIONS))
        if lost_life_at is None and ale_1.lives() < lives:
            lost_life_at = k
            assert not res.terminated
        if res.terminated:
            break
    assert lost_life_at is not None and res.terminated and not res.truncated
    assert k > lost_life_at and ale_1.lives() == lives  # game over, then auto-reset
    assert not np.array_equal(res.next_obs, res.obs)
    assert atari.path_lengths()[1] == 0

    atari.reset_task(0)
    rewards = [float(atari.step_task(0, rng.integers(NUM_ACTIONS)).reward) for _ in range(500)]
    assert max(rewards) > 1.0  # not clipped to [-1, 1]


def test_sync_seeded_reproducible_and_truncates(ale: object) -> None:
    """Same seed + actions -> identical results; game t is seeded with seed + t; a 5-step time
    limit truncates with the true final frame in next_obs and the reset frame in obs."""
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    with _make(seed=3) as a, _make(seed=3) as b:
        games = {t: _game(t, seed=3 + t) for t in (0, 4)}  # Yars' Revenge, DoubleDunk
        np.testing.assert_array_equal(a.reset(), b.reset())
        for k in range(1, 6):
            acts = a.random_actions(rng_a)
            np.testing.assert_array_equal(acts, b.random_actions(rng_b))
            res = a.step(acts)
            _assert_batched(res)
            _assert_equal_results(res, b.step(acts))
            assert not res.terminated.any()
            assert res.truncated.tolist() == [k == 5] * T
            for t, game in games.items():
                frame, reward, _, truncated, _ = game.step(int(acts[t]))
                np.testing.assert_array_equal(res.next_obs[t], frame.reshape(-1))
                assert res.reward[t] == np.float32(reward) and res.truncated[t] == truncated
        assert a.path_lengths().tolist() == [0] * T
        for t, game in games.items():
            np.testing.assert_array_equal(res.obs[t], game.reset()[0].reshape(-1))
            game.close()
        assert not np.array_equal(res.next_obs[0], res.obs[0])
        # step_task: truncation through one game, equal in both
        for k in range(1, 6):
            ra, rb = a.step_task(5, np.int32(k)), b.step_task(5, np.int32(k))
            _assert_equal_results(ra, rb)
            assert bool(ra.truncated) == (k == 5) and not ra.terminated
        assert not np.array_equal(ra.next_obs, ra.obs)
        np.testing.assert_array_equal(a.reset_task(5), b.reset_task(5))
    # another seed: another sticky-action stream, so the same actions give other frames
    frames = []
    for seed in (0, 1):
        game, acts = _game(0, seed, max_episode_steps=300), np.random.default_rng(0)
        frames.append([game.step(int(acts.integers(18)))[0] for _ in range(300)])
        game.close()
    assert not np.array_equal(frames[0], frames[1])


# --------------------------------------------------------------------------------- async mode


def test_async_matches_sync_and_builds_cleanly(ale: object) -> None:
    from gymnasium.vector import AsyncVectorEnv

    from camrl_jax.envs.atari import make_game
    from camrl_jax.envs.gym_vector import make_vector_env

    with _make(seed=0, strategy="async") as aenv, _make(seed=0) as senv:
        assert isinstance(aenv.vector_env, AsyncVectorEnv) and aenv.vector_env.shared_memory
        np.testing.assert_array_equal(aenv.reset(), senv.reset())
        for k in range(1, 6):  # task 7 alone through its time limit, via the worker pipe
            ares = aenv.step_task(7, np.int32(k))
            _assert_single(ares)
            _assert_equal_results(ares, senv.step_task(7, np.int32(k)))
            assert aenv.path_lengths()[7] == k % 5
        assert ares.truncated and not np.array_equal(ares.next_obs, ares.obs)
        _assert_equal_results(aenv.step_task(7, 0), senv.step_task(7, 0))  # task 7 one ahead
        rng = np.random.default_rng(3)
        for k in range(1, 6):
            acts = aenv.random_actions(rng)
            res = aenv.step(acts)
            _assert_batched(res)
            _assert_equal_results(res, senv.step(acts))
            assert res.truncated.tolist() == [k == 5] * 7 + [k == 4] + [k == 5] * 2
        assert aenv.path_lengths().tolist() == [0] * 7 + [1] + [0] * 2
        np.testing.assert_array_equal(aenv.reset_task(7), senv.reset_task(7))
        assert aenv.path_lengths().tolist() == senv.path_lengths().tolist() == [0] * T
    for env in (aenv, senv):
        env.close()  # a second time: a no-op
        with pytest.raises(RuntimeError, match="closed"):
            env.reset()
    assert not any(p.is_alive() for p in aenv.vector_env.processes)

    # A worker that fails while building its game leaves no worker processes behind, even while
    # the error (whose traceback holds the half-built vector env) is still referenced.
    before = {p.pid for p in multiprocessing.active_children()}
    bad = [partial(make_game, game_id, seed=0) for game_id in ATARI10_TASKS[:2]]
    bad.append(partial(make_game, "ALE/NoSuchGame-v5", seed=0))
    with pytest.raises(RuntimeError, match="worker process died while building") as info:
        make_vector_env(bad, "async", shared_memory=True)
    assert {p.pid for p in multiprocessing.active_children()} <= before
    assert info.value.__cause__ is not None


def test_observations_are_the_pixels_the_first_conv_reads(ale: object) -> None:
    """The compact observation is exactly `frame[rows][:, cols]` of the game's RGB frame."""
    from camrl_jax.conv_layout import first_conv_pixels
    from camrl_jax.envs.atari import FRAME_SHAPE, _make_raw_game, make_game

    raw = _make_raw_game("ALE/Kangaroo-v5", 5)
    compact = make_game("ALE/Kangaroo-v5", seed=7, max_episode_steps=5)
    try:
        frame, _ = raw.reset(seed=7)
        obs, _ = compact.reset(seed=7)
        rows, cols = first_conv_pixels(FRAME_SHAPE)
        assert frame.shape == FRAME_SHAPE and obs.shape == (54, 40, 3)
        np.testing.assert_array_equal(obs, frame[rows][:, cols])
    finally:
        raw.close()
        compact.close()
