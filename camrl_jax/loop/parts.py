"""The interfaces of a run's parts, which `camrl_jax.train.build_parts` composes (README of this
package: what each part owns and the order in which the counters advance).

A learner (`camrl_jax.loop.learner`) holds the state of all T tasks and updates it; an env loop
(`camrl_jax.loop.host`, `camrl_jax.loop.device`) steps the environments for it; a schedule
(`camrl_jax.loop.schedule`, `camrl_jax.camrl.schedule`) says what an epoch is. They are
`typing.Protocol`s: the classes satisfy them by their methods, none inherits from them.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Any, Protocol

import numpy as np


class Learner(Protocol):
    """The agents' state on the task mesh and how it learns (`ReplayLearner`, `RolloutLearner`)."""

    kind: str  # "replay" (an `Agent` fed from a replay buffer) or "rollout" (`ALGO=ac`)
    state: Any  # the agents' pytree of all T tasks, with their optimiser states
    replay: Any  # the replay buffer (None: rollout)
    capacity: int  # transitions per task of the buffer (0: rollout)
    replay_bytes: int  # the buffer's size

    def start_epoch(self) -> None:
        """Act with the current policies from here on (each epoch's first chunk does)."""

    def train_chunk(self, loop: EnvLoop) -> dict | None:
        """`update_every` env steps per task through `loop` and their updates: metrics `[T]`."""

    def fetch_updates(self) -> dict | None:
        """Wait for the updates still running; their metrics `[T]` (None if none is pending)."""

    def diagnostics(self, epoch: int) -> dict:
        """The agents' network diagnostics of this epoch, `{name: [T]}` ({} if none)."""

    def checkpoint_arrays(self) -> dict:
        """The arrays a resume needs (agents, replay buffer)."""

    def free(self) -> None:
        """Drop the arrays before a restore reads the saved ones."""

    def load(self, arrays: dict) -> None:
        """Take `checkpoint_arrays`' restored arrays."""


class EnvLoop(Protocol):
    """Steps the run's environments for the learner (`HostEnvLoop`, `DeviceEnvLoop`); owns the
    observations to act on next and the training episodes' statistics (in `RunContext`)."""

    kind: str  # "host" (every env step a Python iteration) or "device" (jitted scans)

    def prefill(self) -> None:
        """The random-action steps of every task into the replay buffer (SPEC section 2)."""

    def parallel_epoch(self) -> dict:
        """One epoch of every task together: its record (mode, train_return, metrics)."""

    def keep_training(self) -> AbstractContextManager[set[int]]:
        """Inside, evaluation episodes; after it the training episodes go on where they were."""

    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`(mean return [T], success rate [T])` of deterministic episodes of every task."""

    def load_env_state(self, env_state: Any) -> None:
        """A resume: the environments' saved state (None: restart every episode)."""


class Schedule(Protocol):
    """What an epoch is (`ParallelSchedule`, CAMRL's `CAMRLSchedule`)."""

    kind: str  # "parallel" or "camrl"

    def epoch(self, epoch: int) -> dict:
        """Train epoch `epoch` (0-based): its record, without counters, evaluation or timing."""

    def checkpoint_arrays(self) -> dict:
        """The schedule's own arrays a resume needs ({} if none)."""

    def checkpoint_host(self) -> dict:
        """The schedule's own JSON state a resume needs ({} if none)."""

    def load(self, arrays: dict, host: dict) -> None:
        """Take the restored `checkpoint_arrays` and `checkpoint_host`."""

    def describe(self) -> dict:
        """What `config.json` records of the schedule ({} if nothing)."""
