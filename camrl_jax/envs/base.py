"""Suite-independent multi-task environment interface (`TaskEnv`, `StepResult`).

A `TaskEnv` holds one environment per task (T of them) and steps them together (`step`) or one at
a time (`step_task`). Finished episodes are auto-reset within the same call, so ``obs`` is always
the observation to act on next, while ``next_obs`` is the true successor that belongs in replay.
"""

from __future__ import annotations

import abc
import contextlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from typing_extensions import Self

VECTOR_STRATEGIES: tuple[str, ...] = ("async", "sync")


class MissingDependencyError(ImportError):
    """An optional simulator package is not installed; the message says how to install it."""


class StepResult(NamedTuple):
    """One transition for every task ([T, ...]), or for one task (no T axis) from `step_task`.

    ``obs`` [T, obs_dim] float32 is what to act on next (the reset observation where an episode
    ended); ``next_obs`` [T, obs_dim] float32 is the true successor (the final observation where an
    episode ended), the one to store in replay; ``reward`` [T] float32; ``terminated`` [T] bool
    (true terminal, no bootstrap); ``truncated`` [T] bool (time limit, bootstrap through it);
    ``success`` [T] float32 (the suite's success flag of this step, of the final step where an
    episode ended).
    """

    obs: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray


def check_vector_strategy(vector_strategy: str) -> str:
    """Return `vector_strategy` if it is one of `VECTOR_STRATEGIES`, else raise ValueError."""
    if vector_strategy not in VECTOR_STRATEGIES:
        raise ValueError(
            f"unknown vector_strategy {vector_strategy!r}; "
            f"valid choices: {', '.join(VECTOR_STRATEGIES)}"
        )
    return vector_strategy


class TaskEnv(abc.ABC):
    """T task environments behind one batched interface; every suite implements this.

    Attributes: ``task_names`` (T names, in env order), ``num_tasks`` (T), ``obs_dim``, ``act_dim``,
    ``action_low``/``action_high`` ([act_dim] float32), ``max_episode_steps`` (time limit),
    ``discrete`` (whether actions are integer indices). Use as a context manager to close it.

    Discrete suites (MiniGrid, Atari): ``act_dim`` is the number of actions, padded to the largest
    action set of the suite; actions are int32 indices, ``[T]`` for `step` and a 0-d int for
    `step_task`; ``action_mask`` ``[T, act_dim]`` bool marks each task's valid actions (a masked
    action never reaches an environment). Continuous suites: ``action_mask`` is all True.
    ``obs_dtype`` is the dtype observations come in (float32, or uint8 for Atari frames, which are
    flattened to ``[obs_dim]`` and stored as uint8 in replay; ``image_shape`` then gives their
    (H, W, C) layout, for the conv torso; ``image_prestrided``: the images were reduced to the
    pixels the torso's first convolution reads, `camrl_jax.conv_layout.first_conv_pixels`).
    """

    task_names: tuple[str, ...]
    num_tasks: int
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    max_episode_steps: int
    discrete: bool
    obs_dtype: np.dtype = np.dtype(np.float32)
    image_shape: tuple[int, int, int] | None = None  # (H, W, C) of flattened image observations
    image_prestrided: bool = False  # images hold only the pixels the first conv reads
    # A pure-JAX suite's jittable interface (`camrl_jax.envs.brax.DeviceEnv`), which the
    # on-device loop steps inside jitted scans; None: stepped from Python only
    device_env = None

    @property
    def action_mask(self) -> np.ndarray:
        """``[T, act_dim]`` bool: the valid actions of each task (all of them by default)."""
        return np.ones((self.num_tasks, self.act_dim), bool)

    @abc.abstractmethod
    def reset(self) -> np.ndarray:
        """Reset every task; return the first observations, [T, obs_dim] float32."""

    @abc.abstractmethod
    def step(self, actions: np.ndarray) -> StepResult:
        """Step every task with ``actions`` [T, act_dim]; auto-reset finished episodes."""

    @abc.abstractmethod
    def reset_task(self, t: int) -> np.ndarray:
        """Reset only task ``t``; return its first observation, [obs_dim] float32."""

    @abc.abstractmethod
    def step_task(self, t: int, action: np.ndarray) -> StepResult:
        """Step only task ``t`` with ``action`` [act_dim]; fields have no T axis (0-d scalars)."""

    steps_tasks_together: bool = False
    """Whether `step_tasks` steps its tasks at once (envs in worker processes), each task's env
    drawing its own randomness (so the order of other tasks' calls changes nothing of it)."""

    def step_tasks(self, tasks: Sequence[int], actions: Sequence[np.ndarray]) -> list[StepResult]:
        """Step the distinct tasks ``tasks`` (the others do not move), task ``tasks[k]`` with
        ``actions[k]``: each one's `step_task` result. Suites whose envs run in workers step
        them together (`steps_tasks_together`); this default steps them one after another."""
        return [self.step_task(t, a) for t, a in zip(tasks, actions, strict=True)]

    def random_actions(self, rng: np.random.Generator) -> np.ndarray:
        """Uniform random actions: in the action box, [T, act_dim] float32 (continuous), or
        uniform over each task's valid actions, [T] int32 (discrete)."""
        return self.actions_from_uniform(rng.uniform(size=(self.num_tasks, self.uniform_width)))

    @property
    def uniform_width(self) -> int:
        """Uniform draws per task that `actions_from_uniform` turns into one action."""
        return 1 if self.discrete else self.act_dim

    def actions_from_uniform(self, u: np.ndarray) -> np.ndarray:
        """The actions `random_actions` makes of draws `u` [T, uniform_width] in [0, 1)."""
        if self.discrete:
            mask = self.action_mask
            u = u * mask.sum(axis=1, keepdims=True)
            # index of the ceil(u)-th valid action
            return np.argmax(np.cumsum(mask, axis=1) > u, axis=1).astype(np.int32)
        return (self.action_low + u * (self.action_high - self.action_low)).astype(np.float32)

    def evaluation(self) -> contextlib.AbstractContextManager:
        """Context for evaluation episodes: suites with a training curriculum (MiniGrid's
        mastering-rate teacher) make every reset inside it use the hardest variant, and feed no
        episode to the teacher. It resets nothing itself: the caller resets the tasks it
        evaluates on inside, and restarts their training episodes after leaving it."""
        return contextlib.nullcontext()

    def epoch_metrics(self) -> dict:
        """Suite-specific values for the epoch's metrics record (e.g. the teacher's state);
        JSON-serialisable lists or numbers."""
        return {}

    def get_state(self) -> dict | None:
        """The environments' whole state for an exact resume from a checkpoint, as a
        JSON-serialisable dict: simulator states, episode counters, env RNGs, curriculum
        teachers. None: this suite cannot save it, so a resumed run restarts its episodes."""
        return None

    def set_state(self, state: dict) -> None:
        """Put the environments into `state`, from `get_state` of an env of the same task set
        and seed; raises ValueError naming what does not fit."""
        raise NotImplementedError(f"{type(self).__name__} cannot restore an environment state")

    def pop_worker_restarts(self) -> list[str]:
        """The env (worker) restarts since the last call, oldest first, one line each naming
        the task: "restarted the env worker of task '<name>' (index <t>): <reason>". Suites
        that never restart an env return []."""
        return []

    def worker_restart_counts(self) -> np.ndarray:
        """``[T]`` int: how many times each task's env (worker) has been restarted since the
        env was built. Unlike `pop_worker_restarts` it consumes nothing, so an evaluation can
        see which tasks crashed during a step (such a step ends the episode as truncated).
        Suites that never restart an env return zeros."""
        return np.zeros(self.num_tasks, np.int64)

    _closed: bool = False  # set by `close` in adapters that check it

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("environment is closed")

    def _check_task(self, t: int) -> int:
        """`t` as an int, checked against the open env's task range (IndexError otherwise)."""
        self._check_open()
        if not 0 <= int(t) < self.num_tasks:
            raise IndexError(f"task index {t} out of range [0, {self.num_tasks})")
        return int(t)

    @abc.abstractmethod
    def close(self) -> None:
        """Release the environments (and worker processes); safe to call twice."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
