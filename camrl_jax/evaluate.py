"""Evaluation with the deterministic policy: per-task mean return and success rate."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from camrl_jax.envs import TaskEnv


def evaluate(env: TaskEnv, policy: Callable[[np.ndarray], np.ndarray], episodes: int = 1):
    """Run `episodes` episodes of every task with `policy(obs [T, o]) -> actions [T, a]`.

    All tasks step together; a task that finishes early keeps stepping but its extra episodes
    are ignored. An episode counts as a success if the suite's success flag was set at any
    step. Returns `(mean_return [T], success_rate [T])`. Starts from `env.reset()` and leaves
    the tasks mid-episode: the caller restores (or resets) the training episodes.
    """
    num_tasks = env.num_tasks
    returns = np.zeros((num_tasks, episodes))
    successes = np.zeros((num_tasks, episodes))
    running = np.zeros(num_tasks)
    succeeded = np.zeros(num_tasks, bool)
    done_count = np.zeros(num_tasks, int)
    obs = env.reset()
    while (done_count < episodes).any():
        result = env.step(np.asarray(policy(obs)))
        running += result.reward
        succeeded |= result.success > 0
        finished = result.terminated | result.truncated
        for t in np.flatnonzero(finished & (done_count < episodes)):
            returns[t, done_count[t]] = running[t]
            successes[t, done_count[t]] = succeeded[t]
            done_count[t] += 1
        running[finished] = 0.0
        succeeded[finished] = False
        obs = result.obs
    return returns.mean(axis=1), successes.mean(axis=1)
