"""Evaluation with the deterministic policy: per-task mean return and success rate."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from camrl_jax.envs import TaskEnv
from camrl_jax.errors import check_finite

MAX_DISCARDED_EPISODES = 10
"""An evaluation gives up (RuntimeError naming the task) when more than this many episodes of
one task were cut short by a crashed env worker: a worker that crashes in every episode, with
successful steps between (so the env never gives up itself), would otherwise never finish."""


def too_many_crashes(task_name: str, during: str) -> RuntimeError:
    """The error of an evaluation whose task crashed in over `MAX_DISCARDED_EPISODES` episodes."""
    return RuntimeError(
        f"the env worker of task '{task_name}' crashed in more than {MAX_DISCARDED_EPISODES} "
        f"episodes of one {during}; giving up (see the restarts printed above)"
    )


def evaluate(env: TaskEnv, policy: Callable[[np.ndarray], np.ndarray], episodes: int = 1):
    """Run `episodes` episodes of every task with `policy(obs [T, o]) -> actions [T, a]`.

    All tasks step together; a task that finishes early keeps stepping but its extra episodes
    are ignored. An episode counts as a success if the suite's success flag was set at any
    step. Returns `(mean_return [T], success_rate [T])`. Starts from `env.reset()` and leaves
    the tasks mid-episode: the caller restores (or resets) the training episodes.

    Every step's actions, rewards and observations (and the mean returns at the end) are
    checked: a NaN or inf raises `NonFiniteError` naming the task, the quantity and the
    evaluation episode (the run stops, as on a NaN in training).

    Crashed env workers: a step in which a task's env crashed and was restarted
    (`TaskEnv.worker_restart_counts` went up; `GymVectorTaskEnv` ends such a step as truncated
    with reward 0) cut that task's episode short. That partial episode is discarded: its
    return and success are not recorded, and the task keeps stepping until `episodes` complete
    episodes are collected, so the mean is over whole episodes only. After more than
    `MAX_DISCARDED_EPISODES` discarded episodes of one task: RuntimeError naming it.
    """
    num_tasks, names = env.num_tasks, tuple(env.task_names)
    returns = np.zeros((num_tasks, episodes))
    successes = np.zeros((num_tasks, episodes))
    running = np.zeros(num_tasks)
    succeeded = np.zeros(num_tasks, bool)
    done_count = np.zeros(num_tasks, int)  # complete episodes (past `episodes`: ignored)
    discarded = np.zeros(num_tasks, int)  # episodes cut short by a crashed worker
    obs = env.reset()
    restarts = env.worker_restart_counts()  # a restart inside reset() cuts no episode
    while (done_count < episodes).any():
        when = lambda t: f"during evaluation (its episode {done_count[t] + 1}; {episodes} counted)"
        actions = np.asarray(policy(obs))
        check_finite({"action": actions}, names, when)
        result = env.step(actions)
        check_finite({"reward": result.reward, "observation": result.next_obs}, names, when)
        now = env.worker_restart_counts()
        crashed, restarts = now > restarts, now
        running += result.reward
        succeeded |= result.success > 0
        finished = result.terminated | result.truncated | crashed
        wanted = finished & (done_count < episodes)
        for t in np.flatnonzero(wanted & ~crashed):
            returns[t, done_count[t]] = running[t]
            successes[t, done_count[t]] = succeeded[t]
            done_count[t] += 1
        discarded += wanted & crashed
        if (discarded > MAX_DISCARDED_EPISODES).any():
            raise too_many_crashes(names[int(np.argmax(discarded))], "evaluation")
        running[finished] = 0.0
        succeeded[finished] = False
        obs = result.obs
    mean_return = returns.mean(axis=1)
    check_finite({"return": mean_return}, names, f"during evaluation ({episodes} episodes)")
    return mean_return, successes.mean(axis=1)
