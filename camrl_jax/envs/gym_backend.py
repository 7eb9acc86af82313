"""The interface between `GymVectorTaskEnv` and the gymnasium vector env that holds its envs.

A `VectorBackend` drives the T envs of one Sync/AsyncVectorEnv (SAME_STEP autoreset) task by
task, so that one env's crash never costs the other tasks' results of the same call:
`camrl_jax.envs.gym_sync.SyncBackend` steps the envs in-process,
`camrl_jax.envs.gym_async.AsyncBackend` talks to each env's worker process. A backend answers a
'reset' or 'step' command with each env's reply, as gymnasium's ``_async_worker`` replies
(``(obs, info)`` or ``(obs, reward, terminated, truncated, info)``), or with the `EnvFailure` of
an env that crashed; it rebuilds one env from its constructor (``vector_env.env_fns[t]``) and
takes a task out of service for good. What to do about a failure (restart seeds, counts, the
give-up rule) is `GymVectorTaskEnv`'s.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.spaces.utils import is_space_dtype_shape_equiv


class EnvFailure(Exception):
    """One task's env failed on a command: ``cause`` (one line) and ``trace`` (a traceback, or
    '' where there is none, e.g. a killed worker)."""

    def __init__(self, cause: str, trace: str = ""):
        super().__init__(cause)
        self.cause = " ".join(cause.split())
        self.trace = trace


class WorkerInterrupted(EnvFailure):
    """A worker stopped by KeyboardInterrupt (Ctrl-C reaches the workers too): not restarted."""


def same_spaces(vec: gym.vector.VectorEnv, obs_space: gym.Space, action_space: gym.Space):
    """(observation space fits, action space equal) of a rebuilt env against ``vec``'s single
    spaces, as the AsyncVectorEnv constructor checks its workers' envs."""
    mode = getattr(vec, "observation_mode", "same")
    if mode == "same":
        same_obs = obs_space == vec.single_observation_space
    else:
        same_obs = is_space_dtype_shape_equiv(obs_space, vec.single_observation_space)
    return same_obs, action_space == vec.single_action_space


class VectorBackend(abc.ABC):
    """Drives the envs of ``vector_env`` one by one for `GymVectorTaskEnv` (see the module
    docstring); ``task_names`` name the tasks in errors."""

    def __init__(self, vec: gym.vector.VectorEnv, task_names: tuple[str, ...]):
        self.vector_env = vec
        self.task_names = task_names
        self._given_up = np.zeros(vec.num_envs, dtype=bool)

    @abc.abstractmethod
    def run(self, tasks: Sequence[int], command: str, data: Sequence[Any]) -> list[Any]:
        """Run ``command`` ('reset' with its keyword arguments, or 'step' with an action;
        SAME_STEP autoreset) on the env of each of ``tasks``, all at once where they run in
        parallel. Each task's reply, or the `EnvFailure` of a task whose env crashed."""

    @abc.abstractmethod
    def call(self, name: str, *args: Any) -> list[Any]:
        """``env.<name>(*args)`` of every env, in its own process (`VectorEnv.call`); a failed
        env is taken out of service (RuntimeError), not restarted."""

    @abc.abstractmethod
    def set_attr(self, name: str, values: list[Any]) -> None:
        """``env.<name> = values[t]`` on every env ``t`` (`VectorEnv.set_attr`)."""

    @abc.abstractmethod
    def rebuild(self, t: int, reset_kwargs: dict[str, Any]) -> Any:
        """Replace task ``t``'s env by a new one from ``vector_env.env_fns[t]`` and reset it
        with ``reset_kwargs``; its 'reset' reply. `EnvFailure` if the new env crashes too;
        RuntimeError (the task given up) if its spaces differ."""

    @abc.abstractmethod
    def _take_out(self, t: int) -> None:
        """Close task ``t``'s env (and its worker)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the vector env and every env in it."""

    def give_up(self, t: int) -> None:
        """Take task ``t`` out of service for good; `check_alive` then raises for it."""
        self._given_up[t] = True
        self._take_out(t)

    def is_retired(self, t: int) -> bool:
        """Whether task ``t``'s env is out of service (given up here, or by gymnasium)."""
        return bool(self._given_up[t])

    def check_alive(self, tasks: Sequence[int]) -> None:
        """RuntimeError if the env of any of ``tasks`` is out of service."""
        for t in tasks:
            if self.is_retired(t):
                raise RuntimeError(
                    f"worker of task {t} ({self.task_names[t]}) failed earlier; rebuild the env"
                )

    def check_same(self, t: int, same_obs: bool, same_action: bool) -> None:
        """RuntimeError (task ``t`` given up) unless both spaces of its rebuilt env fit."""
        if not (same_obs and same_action):
            self.give_up(t)
            raise RuntimeError(
                f"the rebuilt env of task {t} ({self.task_names[t]}) has other spaces "
                f"(observation space equal: {same_obs}, action space: {same_action})"
            )
