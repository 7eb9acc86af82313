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


class EpisodeTally:
    """Episodes of `n` rows in progress (`names`: each row's task), counting up to `episodes`
    whole episodes per row: each row's running return, success and length, the returns and
    successes of its counted episodes, its steps, and the episodes cut short by a crashed env
    worker, which are discarded (over `MAX_DISCARDED_EPISODES` in one row: RuntimeError naming
    its task). `evaluate` runs the T tasks as rows, mutual evaluation one row per direction."""

    def __init__(self, names, episodes: int, horizon: int | None = None, during="evaluation"):
        """`horizon`: an episode also ends after that many steps; `during` names the
        evaluation in the error."""
        n = len(names)
        self.names, self.episodes, self.horizon, self.during = names, episodes, horizon, during
        self.returns = np.zeros((n, episodes))
        self.successes = np.zeros((n, episodes))
        self.running = np.zeros(n)
        self.succeeded = np.zeros(n, bool)
        self.length = np.zeros(n, int)  # steps of the running episode
        self.steps = np.zeros(n, int)  # every step, discarded episodes' too
        self.counted = np.zeros(n, int)  # whole episodes recorded (at most `episodes`)
        self.discarded = np.zeros(n, int)

    @property
    def complete(self) -> np.ndarray:
        """`[n]` bool: the rows with `episodes` episodes counted."""
        return self.counted >= self.episodes

    def add(self, reward, success, ended, crashed) -> np.ndarray:
        """One step of every row (`[n]` each; `ended`: terminated or truncated, `crashed`: its
        env worker was restarted in it): the rows whose episode finished (`[n]` bool). Past
        `episodes`, a row's finished episodes are not recorded."""
        self.running += reward
        self.succeeded |= success > 0
        self.length += 1
        self.steps += 1
        finished = ended | crashed
        if self.horizon is not None:
            finished = finished | (self.length >= self.horizon)
        wanted = finished & (self.counted < self.episodes)
        for t in np.flatnonzero(wanted & ~crashed):
            self.returns[t, self.counted[t]] = self.running[t]
            self.successes[t, self.counted[t]] = self.succeeded[t]
            self.counted[t] += 1
        self.discarded += wanted & crashed
        if (self.discarded > MAX_DISCARDED_EPISODES).any():
            raise too_many_crashes(self.names[int(np.argmax(self.discarded))], self.during)
        self.running[finished] = 0.0
        self.succeeded[finished] = False
        self.length[finished] = 0
        return finished

    def means(self) -> tuple[np.ndarray, np.ndarray]:
        """`(mean return [n], success rate [n])` over the counted episodes."""
        return self.returns.mean(axis=1), self.successes.mean(axis=1)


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
    names = tuple(env.task_names)
    tally = EpisodeTally(names, episodes)
    obs = env.reset()
    restarts = env.worker_restart_counts()  # a restart inside reset() cuts no episode
    counted = tally.counted  # (updated in place)
    when = lambda t: f"during evaluation (its episode {counted[t] + 1}; {episodes} counted)"
    while not tally.complete.all():
        actions = np.asarray(policy(obs))
        check_finite({"action": actions}, names, when)
        result = env.step(actions)
        check_finite({"reward": result.reward, "observation": result.next_obs}, names, when)
        now = env.worker_restart_counts()
        crashed, restarts = now > restarts, now
        tally.add(result.reward, result.success, result.terminated | result.truncated, crashed)
        obs = result.obs
    mean_return, success = tally.means()
    check_finite({"return": mean_return}, names, f"during evaluation ({episodes} episodes)")
    return mean_return, success
