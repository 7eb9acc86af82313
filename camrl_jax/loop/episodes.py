"""Episode bookkeeping: the running return and success of each task's training episode."""

from __future__ import annotations

import numpy as np


class EpisodeStats:
    """Per-task running return and success of the current episodes, and the finished ones."""

    def __init__(self, num_tasks: int):
        self.running = np.zeros(num_tasks)
        self.succeeded = np.zeros(num_tasks, bool)
        self.clear()

    def clear(self) -> None:
        self.returns = [[] for _ in self.running]
        self.successes = [[] for _ in self.running]

    def discard_running(self) -> None:
        self.running[:] = 0.0
        self.succeeded[:] = False

    def add_task(self, t: int, reward, success, done) -> None:
        """Record one step of task `t` alone (curriculum mode)."""
        self.running[t] += reward
        self.succeeded[t] |= bool(success > 0)
        if done:
            self.returns[t].append(self.running[t])
            self.successes[t].append(float(self.succeeded[t]))
            self.running[t], self.succeeded[t] = 0.0, False

    def discard_task(self, t: int) -> None:
        self.running[t], self.succeeded[t] = 0.0, False

    def add(self, reward, success, done) -> None:
        """Record one step of every task (`[T]` each)."""
        self.running += reward
        self.succeeded |= success > 0
        for t in np.flatnonzero(done):
            self.returns[t].append(self.running[t])
            self.successes[t].append(float(self.succeeded[t]))
        self.running[done] = 0.0
        self.succeeded[done] = False

    def means(self):
        """`(mean return [T], success rate [T])` of episodes finished since `clear`; NaN if none."""
        mean = [float(np.mean(r)) if r else float("nan") for r in self.returns]
        rate = [float(np.mean(s)) if s else float("nan") for s in self.successes]
        return np.array(mean), np.array(rate)
