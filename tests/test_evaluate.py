"""Evaluation (SPEC section 12): `camrl_jax.evaluate.evaluate` against hand-counted episodes,
and the run's evaluations, which never touch the training episodes or the replay buffer;
the `eval_every` schedule; a NaN or inf in an evaluation or in CAMRL's mutual evaluation stops
the run (`NonFiniteError`, exit 1 from `experiments/run.py`); and an episode cut short by a
crashed env worker is discarded, not averaged in."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np
import pytest
from conftest import FakeTaskEnv, tiny_train_config

from camrl_jax.checkpoint import Checkpointer
from camrl_jax.config import CAMRLConfig
from camrl_jax.envs.base import StepResult, TaskEnv
from camrl_jax.envs.gym_vector import GymVectorTaskEnv, make_vector_env
from camrl_jax.evaluate import MAX_DISCARDED_EPISODES, evaluate
from camrl_jax.train import WALL_CLOCK_FIELDS, NonFiniteError, RunParts, build_parts, train

ZERO_POLICY = lambda obs: np.zeros((len(obs), 1), np.float32)


class CountingEnv(TaskEnv):
    """Task t's episodes last `horizons[t]` steps; every step of episode k (from 0) pays k + 1,
    and odd episodes set the success flag on their last step. Actions are ignored."""

    def __init__(self, horizons=(2, 3)):
        self.horizons = np.array(horizons)
        self.num_tasks, self.obs_dim, self.act_dim = len(horizons), 1, 1
        self.task_names = tuple(f"count-{t}" for t in range(self.num_tasks))
        self.action_low, self.action_high = -np.ones(1, np.float32), np.ones(1, np.float32)
        self.max_episode_steps, self.discrete = int(max(horizons)), False
        self.reset()

    def reset(self):
        self.t, self.episode = np.zeros(self.num_tasks, int), np.zeros(self.num_tasks, int)
        self.calls = 0
        return np.zeros((self.num_tasks, 1), np.float32)

    def step(self, actions):
        self.calls += 1
        reward = (self.episode + 1).astype(np.float32)
        self.t += 1
        done = self.t == self.horizons
        success = (done & (self.episode % 2 == 1)).astype(np.float32)
        self.episode, self.t = self.episode + done, np.where(done, 0, self.t)
        obs = self.t[:, None].astype(np.float32)
        return StepResult(obs, obs, reward, np.zeros_like(done), done, success)

    def reset_task(self, t):
        raise NotImplementedError

    def step_task(self, t, action):
        raise NotImplementedError

    def close(self):
        pass


def test_evaluate_averages_the_first_episodes_of_every_task():
    env = CountingEnv(horizons=(2, 3))
    returns, success = evaluate(env, lambda obs: np.zeros((2, 1)), episodes=3)
    # episode k of task t returns horizon_t * (k + 1): task 0: 2, 4, 6; task 1: 3, 6, 9;
    # task 0 finishes first and keeps stepping, its 4th episode is not counted
    np.testing.assert_allclose(returns, [4.0, 6.0])
    np.testing.assert_allclose(success, [1 / 3, 1 / 3])  # episode 1 of 0, 1, 2
    returns, success = evaluate(env, lambda obs: np.zeros((2, 1)), episodes=2)
    np.testing.assert_allclose(returns, [3.0, 4.5])
    np.testing.assert_allclose(success, [0.5, 0.5])


@pytest.mark.parametrize("episodes", [1, 2, 3])
def test_evaluate_stops_once_every_task_has_its_episodes(episodes):
    """Exactly `episodes` episodes per task: the evaluation steps until the slowest task has
    its last one (horizons 2, 3 and 5: 5 * episodes steps); the faster tasks' extra episodes,
    each paying more than the last, change nothing."""
    env = CountingEnv(horizons=(2, 3, 5))
    returns, success = evaluate(env, lambda obs: np.zeros((3, 1)), episodes=episodes)
    assert env.calls == 5 * episodes
    # episode k (from 0) of task t returns horizon_t * (k + 1): the mean of k = 0..n-1
    mean = (episodes + 1) / 2
    np.testing.assert_allclose(returns, [2 * mean, 3 * mean, 5 * mean])
    np.testing.assert_allclose(success, (episodes // 2) / episodes)  # the odd episodes
    assert env.episode.tolist() == [5 * episodes // 2, 5 * episodes // 3, episodes]


class ScriptedEnv(TaskEnv):
    """Task t replays the episodes `scripts[t]` in a cycle, each a list of `(reward, success)`
    steps that ends truncated on its last step. Its step number `n` (from 1, over the env's
    life) in `crashes[t]` is a crashed and restarted env worker instead, as
    `GymVectorTaskEnv` reports one: `worker_restart_counts()[t]` goes up and the step is
    truncated with reward 0 and success 0; the task goes on with its next scripted episode."""

    def __init__(self, scripts, crashes=None):
        self.scripts, self.crashes = scripts, crashes or {}
        self.num_tasks, self.obs_dim, self.act_dim = len(scripts), 1, 1
        self.task_names = tuple(f"scripted-{t}" for t in range(self.num_tasks))
        self.action_low, self.action_high = -np.ones(1, np.float32), np.ones(1, np.float32)
        self.max_episode_steps = max(len(e) for s in scripts for e in s)
        self.discrete = False
        self.restarts = np.zeros(self.num_tasks, np.int64)
        self.reset()

    def reset(self):
        self.episode, self.t = np.zeros(self.num_tasks, int), np.zeros(self.num_tasks, int)
        self.life_steps, self.calls = np.zeros(self.num_tasks, int), 0
        return np.zeros((self.num_tasks, 1), np.float32)

    def step(self, actions):
        self.calls += 1
        self.life_steps += 1
        reward, success = np.zeros(self.num_tasks, np.float32), np.zeros(self.num_tasks)
        done = np.zeros(self.num_tasks, bool)
        for t, script in enumerate(self.scripts):
            episode = script[self.episode[t] % len(script)]
            if self.life_steps[t] in self.crashes.get(t, ()):
                self.restarts[t] += 1
                done[t] = True
            else:
                reward[t], success[t] = episode[self.t[t]]
                done[t] = self.t[t] + 1 == len(episode)
            self.t[t] += 1
        self.episode, self.t = self.episode + done, np.where(done, 0, self.t)
        obs = self.t[:, None].astype(np.float32)
        return StepResult(obs, obs, reward, np.zeros_like(done), done, success.astype(np.float32))

    def worker_restart_counts(self):
        return self.restarts.copy()

    def reset_task(self, t):
        raise NotImplementedError

    def step_task(self, t, action):
        raise NotImplementedError

    def close(self):
        pass


def test_an_episode_succeeds_if_its_success_flag_was_set_at_any_step():
    env = ScriptedEnv(
        [
            [[(1, 0), (2, 1), (3, 0)], [(1, 0), (1, 0)]],  # success in the middle; none
            [[(5, 1)], [(5, 0)]],  # one-step episodes: the flag of one is not the next's
            [[(0, 0), (0, 0), (0, 1)], [(4, 1), (0, 0)]],  # on the last step; on the first
        ]
    )
    returns, success = evaluate(env, ZERO_POLICY, episodes=2)
    np.testing.assert_allclose(returns, [(6 + 2) / 2, 5, (0 + 4) / 2])
    np.testing.assert_allclose(success, [0.5, 0.5, 1.0])
    returns, success = evaluate(env, ZERO_POLICY, episodes=4)  # each script twice
    np.testing.assert_allclose(success, [0.5, 0.5, 1.0])


def test_an_episode_cut_short_by_a_crashed_worker_is_discarded():
    """The decision (`evaluate`'s docstring): a crashed worker's partial episode is neither
    a return nor a success; the task runs on until `episodes` whole episodes are in."""
    env = ScriptedEnv(
        [[[(1, 1), (1, 0)]], [[(10, 1), (10, 0), (10, 0)]]],
        crashes={1: (2,)},  # task 1's 2nd step: 10 and a success so far, then the crash
    )
    returns, success = evaluate(env, ZERO_POLICY, episodes=2)
    np.testing.assert_allclose(returns, [2, 30])  # (10 + 30) / 2 if the partial one counted
    np.testing.assert_allclose(success, [1, 1])
    assert env.calls == 2 + 2 * 3  # the crashed episode's 2 steps, then 2 whole episodes
    # a crash on the step that would have ended task 0's 2nd episode, a crash in task 1's
    # extra episode (ignored anyway), and a crash before a task's first episode's end
    env = ScriptedEnv([[[(1, 1), (1, 0)]], [[(10, 0), (20, 1)]]], crashes={0: (4,), 1: (1, 6)})
    returns, success = evaluate(env, ZERO_POLICY, episodes=2)
    np.testing.assert_allclose(returns, [2, 30])
    np.testing.assert_allclose(success, [1, 1])
    assert env.calls == 6 and env.restarts.tolist() == [1, 2]


def test_an_env_that_crashes_in_every_episode_stops_the_evaluation():
    crashes = {1: range(1, 100)}  # every step of task 1
    env = ScriptedEnv([[[(1, 0)]], [[(1, 0)]]], crashes=crashes)
    with pytest.raises(RuntimeError, match=r"worker of task 'scripted-1' crashed in more than"):
        evaluate(env, ZERO_POLICY, episodes=1)
    assert env.calls == MAX_DISCARDED_EPISODES + 1


class _Crasher(gym.Env):
    """obs = [steps this episode]; reward 1 per step, success on step 3 (of a 3-step time
    limit); raises on its 2nd step over the env's life while `crashes[0] > 0` (a list shared
    by every env built, in-process with `envs='sync'`), counting it down."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, crashes):
        self.crashes, self.steps, self.life_steps = crashes, 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return np.array([0.0]), {}

    def step(self, action):
        self.life_steps += 1
        if self.life_steps == 2 and self.crashes[0] > 0:
            self.crashes[0] -= 1
            raise RuntimeError("simulated MuJoCo instability")
        self.steps += 1
        return np.array([self.steps], float), 1.0, False, False, {"success": self.steps == 3}


class _CrasherTaskEnv(GymVectorTaskEnv):
    discrete, act_dim = False, 1
    action_low, action_high = -np.ones(1, np.float32), np.ones(1, np.float32)

    def _batch_actions(self, actions):
        return np.asarray(actions, np.float32).reshape(self.num_tasks, 1)

    def _one_action(self, action):
        return np.asarray(action, np.float32).reshape(1)


def test_a_crashed_gym_worker_is_seen_by_the_evaluation_and_still_reported(capsys):
    """The real restart path (`GymVectorTaskEnv`, sync): task 1's env raises on its 2nd step;
    its partial episode (return 1, no success) is discarded, and the restart stays queued for
    the run's `events.log` (`worker_restart_counts` consumes nothing)."""
    crashes = [[0], [1]]
    fns = [lambda c=c: gym.wrappers.TimeLimit(_Crasher(c), 3) for c in crashes]
    env = _CrasherTaskEnv(make_vector_env(fns, "sync"), ("c0", "c1"), max_episode_steps=3)
    try:
        returns, success = evaluate(env, ZERO_POLICY, episodes=2)
        np.testing.assert_allclose(returns, [3, 3])  # [3, 2] with the partial episode in
        np.testing.assert_allclose(success, [1, 1])  # [1, 0.5] likewise
        assert env.worker_restart_counts().tolist() == [0, 1]
        (event,) = env.pop_worker_restarts()
        assert event.startswith("restarted the env worker of task 'c1' (index 1)")
    finally:
        env.close()


def state_of(parts: RunParts) -> dict:
    """Everything of the training episodes and the replay buffer, as host arrays."""
    ctx = parts.ctx
    return {
        "env": ctx.env.get_state(),
        "obs": np.array(ctx.obs),
        "running": ctx.stats.running.copy(),
        "succeeded": ctx.stats.succeeded.copy(),
        "finished": [list(r) for r in ctx.stats.returns],
        "replay": [np.array(x) for x in jax.tree.leaves(parts.learner.replay)],
        "counters": (ctx.env_steps, ctx.act_calls, ctx.update_calls),
    }


def test_an_evaluation_leaves_the_training_episodes_and_the_replay_buffer_alone():
    parts = build_parts(tiny_train_config(), env=FakeTaskEnv(horizon=5))
    parts.loop.prefill()  # 16 steps: every task is 1 step into its 4th episode
    before = state_of(parts)
    assert before["env"]["t"] == [1, 1, 1] and before["running"].any()
    returns, success = parts.loop.evaluate(2)
    assert returns.shape == success.shape == (3,) and np.isfinite(returns).all()
    after = state_of(parts)
    assert after.keys() == before.keys()
    for key in before:
        if key == "replay":
            for x, y in zip(before[key], after[key]):
                np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_equal(after[key], before[key])


def records(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_a_run_trains_alike_with_and_without_its_evaluations(tmp_path):
    """3-step episodes: epoch 0 (steps 9, 10 after 8 of prefill) ends mid-episode, so its
    evaluation must leave the training episode where it was."""
    often = dict(eval_every=1, eval_episodes=2, final_eval_episodes=3, epochs=2)
    often |= dict(steps_per_epoch=2, update_every=2, prefill=8)  # one update call per epoch
    run = lambda out, changes: records(
        train(tiny_train_config(out=str(tmp_path / out), **changes), FakeTaskEnv(horizon=3))
    )
    evaluated = run("a", often)
    final_only = run("b", dict(often, eval_every=100))
    assert [r.get("eval_episodes") for r in evaluated] == [2, 3]
    assert [r.get("eval_episodes") for r in final_only] == [None, 3]
    assert all(r["eval_time"] > 0 for r in evaluated)
    evaluation = ("eval_return", "eval_success", "eval_episodes", *WALL_CLOCK_FIELDS)
    training = lambda r: {k: v for k, v in r.items() if k not in evaluation}
    assert [training(r) for r in evaluated] == [training(r) for r in final_only]
    assert evaluated[-1]["eval_return"] == final_only[-1]["eval_return"]


def test_the_evaluation_schedule_is_every_eval_every_epochs_and_after_the_last(tmp_path):
    """`eval_every=2` over 5 epochs: after epochs 1 and 3 with `eval_episodes`, and after the
    last (4) with `final_eval_episodes`; the others carry no evaluation."""
    cfg = tiny_train_config(
        out=str(tmp_path / "run"), epochs=5, eval_every=2, eval_episodes=2, final_eval_episodes=3
    )
    cfg = cfg.replace(steps_per_epoch=1, update_every=1, prefill=8)  # one update per epoch
    got = records(train(cfg, FakeTaskEnv(horizon=2)))
    assert [r["epoch"] for r in got] == [0, 1, 2, 3, 4]
    assert [r.get("eval_episodes") for r in got] == [None, 2, None, 2, 3]
    assert [("eval_return" in r, "eval_success" in r) for r in got] == [
        (e in (1, 3, 4),) * 2 for e in range(5)
    ]


class EvalNaNEnv(FakeTaskEnv):
    """`FakeTaskEnv` whose rewards are NaN only inside `evaluation()`: of task 1 in `step`
    (the run's evaluation) if `in_step`, of every task in `step_task` (mutual evaluation)
    if `in_step_task`. Training never sees one."""

    def __init__(self, in_step=False, in_step_task=False, **kw):
        super().__init__(**kw)
        self.in_step, self.in_step_task = in_step, in_step_task

    def step(self, actions):
        result = super().step(actions)
        if self.evaluating and self.in_step:
            result.reward[1] = np.nan
        return result

    def step_task(self, t, action):
        result = super().step_task(t, action)
        if self.evaluating and self.in_step_task:
            result = result._replace(reward=np.float32(np.nan))
        return result


def test_a_nan_reward_in_an_evaluation_stops_the_run_naming_the_task(tmp_path):
    """Before: the NaN went into `eval_return` (null in metrics.jsonl, n/a in the results)."""
    cfg = tiny_train_config(out=str(tmp_path / "run"), epochs=3, eval_every=2, ckpt_every=1)
    cfg = cfg.replace(steps_per_epoch=1, update_every=1)  # one update per epoch
    with pytest.raises(NonFiniteError, match=r"non-finite reward in task 'fake-1' during evalua"):
        train(cfg, env=EvalNaNEnv(in_step=True))
    assert [r["epoch"] for r in records(tmp_path / "run")] == [0]  # epoch 1's evaluation failed
    assert not (tmp_path / "run" / "results.csv").exists()
    with Checkpointer(tmp_path / "run") as checkpointer:  # the last checkpoint is intact
        assert checkpointer.restore_host()[0] == 1


def test_non_finite_actions_and_rewards_in_evaluate_name_task_and_episode():
    env = ScriptedEnv([[[(1, 0)]], [[(1, 0), (np.inf, 0)]]])
    with pytest.raises(NonFiniteError, match=r"reward in task 'scripted-1' during evaluation \("):
        evaluate(env, ZERO_POLICY, episodes=1)
    # one in an extra episode, whose return would be ignored, stops the run too
    env = ScriptedEnv([[[(1, 0)], [(np.nan, 0)]], [[(1, 0), (1, 0), (1, 0)]]])
    with pytest.raises(NonFiniteError, match=r"reward in task 'scripted-0' .* episode 2; 1 "):
        evaluate(env, ZERO_POLICY, episodes=1)
    env = ScriptedEnv([[[(1, 0)]], [[(1, 0)]]])
    nan_policy = lambda obs: np.array([[0.0], [np.nan]], np.float32)
    with pytest.raises(NonFiniteError, match=r"non-finite action in task 'scripted-1' during "):
        evaluate(env, nan_policy, episodes=1)
    assert env.calls == 0  # checked before the env steps with it


def camrl_config(tmp_path, **changes):
    camrl = CAMRLConfig(warmup_epochs=1, fw_iters=3, **changes)
    return tiny_train_config(
        out=str(tmp_path / "run"), algo="camrl", camrl=camrl, steps_per_epoch=2, update_every=2
    )


def test_a_nan_reward_in_mutual_evaluation_stops_the_run_naming_both_tasks(tmp_path):
    """Before: p_ij became NaN, which `performance` reads as "not measured"."""
    with pytest.raises(NonFiniteError) as error:
        train(camrl_config(tmp_path), env=EvalNaNEnv(in_step_task=True))
    found = re.fullmatch(
        r"non-finite reward in task 'fake-(\d)' during mutual evaluation \(task 'fake-(\d)''s "
        r"policy on it\); stopping \(everything written so far is kept\)",
        str(error.value),
    )
    assert found and found[1] != found[2], str(error.value)
    assert records(tmp_path / "run") == []  # epoch 0 ended with the mutual evaluation


class CrashingFakeEnv(FakeTaskEnv):
    """`FakeTaskEnv` whose `step_task` crashes (as `GymVectorTaskEnv` reports a restarted
    worker: the restart count goes up, the step is truncated with reward 0 and the task is
    reset) on the `crash_in`-th call from now, if set."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.restarts, self.crash_in = np.zeros(self.num_tasks, np.int64), None

    def worker_restart_counts(self):
        return self.restarts.copy()

    def step_task(self, t, action):
        if self.crash_in is not None:
            self.crash_in -= 1
            if self.crash_in == 0:
                self.crash_in, last = None, self._obs[t].copy()
                self.restarts[t] += 1
                obs = self.reset_task(t)
                zero = np.float32(0.0)
                return StepResult(obs, last, zero, np.bool_(False), np.bool_(True), zero)
        return super().step_task(t, action)


def test_a_mutual_evaluation_episode_cut_short_by_a_crash_is_run_again():
    env = CrashingFakeEnv(horizon=4)
    config = camrl_config(Path("unused"), mutual_episodes=2, mutual_horizon=10)
    schedule = build_parts(config, env=env).schedule
    act, positions = schedule._act_deterministic, schedule.positions
    p, steps = positions.policies_on_tasks([(0, 2)], act)[0]  # deterministic: all episodes alike
    assert steps == 2 * 4
    env.crash_in = 2  # the 2nd step of the first episode
    p_crashed, steps_crashed = positions.policies_on_tasks([(0, 2)], act)[0]
    assert env.restarts.tolist() == [0, 0, 1]
    assert p_crashed == p  # not (its 1st step's reward + 0 + a whole episode's) / 2
    assert steps_crashed == 2 + 2 * 4


class TogetherFakeEnv(CrashingFakeEnv):
    """`CrashingFakeEnv` whose tasks step together (as async workers do): records which tasks
    each `step_tasks` call stepped."""

    steps_tasks_together = True

    def __init__(self, **kw):
        super().__init__(**kw)
        self.calls = []

    def step_tasks(self, tasks, actions):
        self.calls.append(list(tasks))
        return super().step_tasks(tasks, actions)


def test_mutual_evaluation_steps_the_tasks_together_and_measures_what_one_by_one_does():
    """Directions on different tasks in one `step_tasks` call, those on one task in their
    order: the same returns and steps as running them one by one, also with a crash."""
    directions = [(0, 2), (2, 0), (1, 2), (2, 1), (0, 1)]
    config = camrl_config(Path("unused"), mutual_episodes=2, mutual_horizon=5)
    results = {}
    for together in (False, True):
        env = TogetherFakeEnv(horizon=4) if together else CrashingFakeEnv(horizon=4)
        parts = build_parts(config, env=env)
        act, positions = parts.schedule._act_deterministic, parts.schedule.positions
        with parts.loop.keep_training():
            results[together] = positions.policies_on_tasks(directions, act)
            env.crash_in = 3
            results[together, "crash"] = positions.policies_on_tasks(directions, act)
        assert env.restarts.sum() == 1
    assert results[True] == results[False]
    assert [n for _, n in results[True]] == [2 * 4] * 5  # the env's horizon of 4 ends each
    for together in (False, True):  # the crashed episode is run again: only its steps differ
        crashed = results[together, "crash"]
        assert [p for p, _ in crashed] == [p for p, _ in results[True]]
        steps = sorted(n for _, n in crashed)
        assert steps[:-1] == [2 * 4] * 4 and steps[-1] > 2 * 4
    assert sorted(map(len, env.calls))[-1] == 3  # tasks 2, 0 and 1 stepped together
    assert len(env.calls) < 2 * 5 * 2 * 4  # fewer calls than steps


def test_the_cli_exits_1_on_a_non_finite_evaluation(tmp_path, monkeypatch, capsys):
    """`experiments/run.py` maps `NonFiniteError` (raised by an evaluation too) to one line on
    stderr and exit code 1 (the run itself is faked)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import run

    import camrl_jax.train

    message = "non-finite reward in task 'reach-v3' during evaluation (its episode 1; 1 counted)"

    def fake_train(cfg, env=None):
        raise NonFiniteError(message)

    monkeypatch.setattr(camrl_jax.train, "train", fake_train)
    argv = ["--tasks", "mt3", "--epochs", "1", "--out", str(tmp_path / "r")]
    assert run.main(argv) == 1
    assert capsys.readouterr().err.strip().splitlines() == [f"error: {message}"]


def test_a_nan_reward_in_the_on_device_evaluation_stops_the_run():
    """The on-device evaluation (a pure-JAX env, tests/fake_device_env.py; jitted, as in
    tests/test_loop_device.py, whose compilations it shares) checks the same quantities:
    task 1's rewards made NaN inside the evaluation's scan only."""
    import jax.numpy as jnp
    from fake_device_env import fake_device_task_env

    with jax.disable_jit(False):
        loop = build_parts(tiny_train_config(), fake_device_task_env()).loop
        assert loop.kind == "device"
        step = loop.device_env.step

        def nan_step(state, action):
            state, out = step(state, action)
            return state, out._replace(reward=out.reward.at[1].set(jnp.nan))

        loop.device_env = loop.device_env._replace(step=nan_step)
        with pytest.raises(NonFiniteError, match=r"reward in task 'fake-1' during evaluation \("):
            loop.evaluate(1)
