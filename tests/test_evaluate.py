"""Evaluation (SPEC section 12): `camrl_jax.evaluate.evaluate` against hand-counted episodes,
and the trainer's evaluations, which never touch the training episodes or the replay buffer."""

from __future__ import annotations

import json

import jax
import numpy as np
from conftest import FakeTaskEnv, tiny_train_config

from camrl_jax.envs.base import StepResult, TaskEnv
from camrl_jax.evaluate import evaluate
from camrl_jax.train import WALL_CLOCK_FIELDS, Trainer, train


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
        return np.zeros((self.num_tasks, 1), np.float32)

    def step(self, actions):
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


def state_of(trainer: Trainer) -> dict:
    """Everything of the training episodes and the replay buffer, as host arrays."""
    return {
        "env": trainer.env.get_state(),
        "obs": np.array(trainer.obs),
        "running": trainer.stats.running.copy(),
        "succeeded": trainer.stats.succeeded.copy(),
        "finished": [list(r) for r in trainer.stats.returns],
        "replay": [np.array(x) for x in jax.tree.leaves(trainer.replay)],
        "counters": (trainer.env_steps, trainer.act_calls, trainer.update_calls),
    }


def test_an_evaluation_leaves_the_training_episodes_and_the_replay_buffer_alone():
    trainer = Trainer(tiny_train_config(), env=FakeTaskEnv(horizon=5))
    trainer.prefill()  # 16 steps: every task is 1 step into its 4th episode
    before = state_of(trainer)
    assert before["env"]["t"] == [1, 1, 1] and before["running"].any()
    returns, success = trainer.evaluate(2)
    assert returns.shape == success.shape == (3,) and np.isfinite(returns).all()
    after = state_of(trainer)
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
    often = dict(eval_every=1, eval_episodes=2, final_eval_episodes=3, epochs=2)
    often |= dict(steps_per_epoch=4, prefill=8)  # one update call per epoch
    evaluated = records(train(tiny_train_config(out=str(tmp_path / "a"), **often), FakeTaskEnv()))
    rarely = dict(often, eval_every=100)
    final_only = records(train(tiny_train_config(out=str(tmp_path / "b"), **rarely), FakeTaskEnv()))
    assert [r.get("eval_episodes") for r in evaluated] == [2, 3]
    assert [r.get("eval_episodes") for r in final_only] == [None, 3]
    assert all(r["eval_time"] > 0 for r in evaluated)
    evaluation = ("eval_return", "eval_success", "eval_episodes", *WALL_CLOCK_FIELDS)
    training = lambda r: {k: v for k, v in r.items() if k not in evaluation}
    assert [training(r) for r in evaluated] == [training(r) for r in final_only]
    assert evaluated[-1]["eval_return"] == final_only[-1]["eval_return"]
