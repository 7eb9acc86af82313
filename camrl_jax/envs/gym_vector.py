"""A gymnasium vector env (SAME_STEP autoreset) behind the `TaskEnv` interface, shared by suites.

`GymVectorTaskEnv` holds one env per task in a Sync/AsyncVectorEnv with SAME_STEP autoreset: on
an episode end the vector env returns the reset observation and puts the true final observation
and info into ``info['final_obs']`` / ``info['final_info']``. It drives the envs through a
`camrl_jax.envs.gym_backend.VectorBackend`: in-process (`camrl_jax.envs.gym_sync`) or through
each env's worker process (`camrl_jax.envs.gym_async`); `step_task` steps one env, `step_tasks`
several (async: together). Suites subclass it to check actions (`_batch_actions`,
`_one_action`) and name the info key of the success flag (`success_key`). `make_vector_env`
builds a vector env that leaves no envs or workers behind when building fails.

`get_state` / `set_state` save and restore every env exactly (`camrl_jax.envs.snapshot`) where
each env is the `SnapshotWrapper` of an env constructor from `snapshot.wrap_env_fn`.

Crashed envs are restarted. When task ``t``'s env fails in `step`, `step_task`, `reset` or
`reset_task` (its async worker killed or raising, e.g. a MuJoCo error inside ``env.step``; an
exception from the in-process env in sync mode), that env alone is rebuilt from its constructor
``vector_env.env_fns[t]`` (async: in a new worker process) and reset with seed
`restart_seed(seed, first_task_index + t, n)` at its n-th restart. For that task a step
returns ``obs`` = the fresh reset observation, ``next_obs`` = its last observation, reward 0,
terminated False, truncated True, success 0; the other tasks' results of the same call are kept
(they are not stepped again). After `GymVectorTaskEnv.max_worker_restarts` restarts of a task in
a row (no successful step of it between) its next failure raises RuntimeError naming the task.
Every restart is printed to stderr (with the traceback where there is one) and returned once by
`GymVectorTaskEnv.pop_worker_restarts`. `get_state` / `set_state` do not restart workers.
"""

from __future__ import annotations

import abc
import sys
import textwrap
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import iterate

from camrl_jax.envs import snapshot
from camrl_jax.envs.base import StepResult, TaskEnv, check_vector_strategy
from camrl_jax.envs.gym_async import AsyncBackend, make_async_vector_env
from camrl_jax.envs.gym_backend import EnvFailure, VectorBackend, WorkerInterrupted
from camrl_jax.envs.gym_sync import SyncBackend, make_sync_vector_env

STATE_FORMAT = "camrl_jax.gym_vector/1"  # the "format" entry of `GymVectorTaskEnv.get_state`


def make_vector_env(
    env_fns: Sequence[Callable[[], gym.Env]],
    vector_strategy: str,
    *,
    shared_memory: bool = False,
    copy: bool = True,
) -> SyncVectorEnv | AsyncVectorEnv:
    """A SAME_STEP-autoreset vector env over ``env_fns``: 'sync' (in-process) or 'async' (one
    worker process per env, observations through shared memory if ``shared_memory``).

    If building fails, the envs built so far are closed (sync) or the workers terminated (async)
    before the error propagates; a worker that dies while building raises RuntimeError. Either
    way ``env_fns`` of the result are the given constructors (`GymVectorTaskEnv` rebuilds a
    crashed env with them).
    """
    check_vector_strategy(vector_strategy)
    if vector_strategy == "async":
        return make_async_vector_env(env_fns, shared_memory=shared_memory, copy=copy)
    return make_sync_vector_env(env_fns, copy=copy)


def restart_seed(seed: int | None, task: int, restart: int) -> int | None:
    """Reset seed of task ``task``'s env at its ``restart``-th restart (1, 2, ...): the first
    32-bit word of ``np.random.SeedSequence((seed mod 2**64, task, restart))``; None where the
    builder seed is unknown (the rebuilt env then seeds itself)."""
    if seed is None:
        return None
    entropy = (int(seed) % 2**64, int(task), int(restart))
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


class GymVectorTaskEnv(TaskEnv):
    """A `TaskEnv` over a gymnasium Sync/AsyncVectorEnv in SAME_STEP autoreset mode.

    Observations come back as ``obs_dtype`` copies, flattened to ``[obs_dim]`` (never views of a
    vector env's shared-memory buffer); an AsyncVectorEnv may use shared memory or not. The vector
    env is exposed as ``vector_env`` for inspection. Subclasses set ``act_dim``, ``action_low``,
    ``action_high``, ``discrete`` and implement `_batch_actions` / `_one_action`. ``seed`` (the
    builder's seed, None if unknown) is saved with `get_state`, checked by `set_state` and seeds
    restarted envs (`restart_seed`).

    The envs are driven one by one by a `VectorBackend` (``backend``: a `SyncBackend` or an
    `AsyncBackend`), so that one crashed env can be restarted while the other tasks' results of
    the same call are kept (see the module docstring).
    """

    success_key: str | None = "success"
    """Info key of the per-step success flag; None: the suite has none (success is 0)."""

    max_worker_restarts: int = 3
    """A task's env is restarted at most this many times in a row (with no successful step of
    that task between); its next failure raises RuntimeError. 0: the first failure raises."""

    first_task_index: int = 0
    """The task set index of task 0 (`make_env(..., tasks=)` builds a block of a set)."""

    def __init__(
        self,
        vec: gym.vector.VectorEnv,
        task_names: tuple[str, ...],
        *,
        max_episode_steps: int,
        seed: int | None = None,
    ):
        if len(task_names) != vec.num_envs:
            raise ValueError(f"{len(task_names)} task names for {vec.num_envs} envs")
        if vec.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError(f"need SAME_STEP autoreset, got {vec.metadata.get('autoreset_mode')}")
        if not isinstance(vec, (SyncVectorEnv, AsyncVectorEnv)):
            raise TypeError(f"need a SyncVectorEnv or AsyncVectorEnv, got {type(vec).__name__}")
        self.vector_env = vec
        self.task_names = tuple(task_names)
        backend = AsyncBackend if isinstance(vec, AsyncVectorEnv) else SyncBackend
        self.backend: VectorBackend = backend(vec, self.task_names)
        self.steps_tasks_together = backend is AsyncBackend  # each worker seeded for its task
        self.num_tasks = vec.num_envs
        self.obs_dim = int(np.prod(vec.single_observation_space.shape))
        self.max_episode_steps = int(max_episode_steps)
        self.seed = None if seed is None else int(seed)
        self._ready = np.zeros(self.num_tasks, dtype=bool)  # reset since construction?
        self._closed = False
        self._space_dtype = getattr(vec.single_observation_space, "dtype", None)
        self._last_obs = np.zeros((self.num_tasks, self.obs_dim), self.obs_dtype)  # [T, obs_dim]
        self._failures_in_row = np.zeros(self.num_tasks, dtype=np.int64)
        self._restart_counts = np.zeros(self.num_tasks, dtype=np.int64)
        self._restart_events: list[str] = []

    @abc.abstractmethod
    def _batch_actions(self, actions: Any) -> np.ndarray:
        """Check ``actions`` for all T tasks; return them as `vector_env.step` takes them."""

    @abc.abstractmethod
    def _one_action(self, action: Any) -> Any:
        """Check one task's ``action``; return it as a single env's `step` takes it."""

    # ----------------------------------------------------------------------------- batched API

    def reset(self) -> np.ndarray:
        """Reset every task; return the first observations, [T, obs_dim] of ``obs_dtype``."""
        self._check_open()
        tasks = range(self.num_tasks)
        replies = self._run(tasks, "reset", [{"seed": None, "options": None}] * self.num_tasks)
        return np.stack([self._reset_obs(t, reply) for t, reply in zip(tasks, replies)])

    def step(self, actions: Any) -> StepResult:
        """Step every task with ``actions`` (``[T, act_dim]`` or ``[T]`` indices); auto-reset.

        Returns a `StepResult` of [T, ...] arrays; ``next_obs`` and ``success`` of a finished
        episode come from the worker's ``info['final_obs']`` / ``info['final_info']``. A task
        whose env crashed is restarted: its ``obs`` is the fresh reset observation, ``next_obs``
        its last observation, reward 0, truncated, success 0.
        """
        self._check_open()
        actions = self._batch_actions(actions)
        if not self._ready.all():
            never = np.flatnonzero(~self._ready).tolist()
            raise RuntimeError(f"call reset() first (tasks never reset: {never})")
        tasks = range(self.num_tasks)
        replies = self._run(tasks, "step", list(iterate(self.vector_env.action_space, actions)))
        results = [self._step_result(t, reply) for t, reply in zip(tasks, replies)]
        return StepResult(*(np.stack(field) for field in zip(*results)))

    # ---------------------------------------------------------------------------- per-task API

    def reset_task(self, t: int) -> np.ndarray:
        """Reset only task ``t`` (no other env moves); return its observation, [obs_dim]."""
        t = self._check_task(t)
        (reply,) = self._run([t], "reset", [{}])
        return self._reset_obs(t, reply)

    def step_task(self, t: int, action: Any) -> StepResult:
        """Step only task ``t`` with ``action``, auto-resetting (and restarting) like `step`;
        fields without the T axis (``obs``/``next_obs`` [obs_dim], the rest 0-d)."""
        return self.step_tasks([t], [action])[0]

    def step_tasks(self, tasks: Sequence[int], actions: Sequence[Any]) -> list[StepResult]:
        """`step_task` of each of the distinct ``tasks``, async workers stepping together."""
        tasks = [self._check_task(t) for t in tasks]
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"each task may step once per call, got tasks {tasks}")
        data = [self._one_action(a) for a in actions]
        for t in (t for t in tasks if not self._ready[t]):
            raise RuntimeError(f"call reset() or reset_task({t}) first")
        replies = self._run(tasks, "step", data)
        return [self._step_result(t, reply) for t, reply in zip(tasks, replies)]

    def pop_worker_restarts(self) -> list[str]:
        """The restarts since the last call, one line each (`TaskEnv.pop_worker_restarts`):
        "restarted the env worker of task '<name>' (index <t>): <cause> (on '<command>');
        reset with seed <seed>, restart <n> of this task, <k> in a row"."""
        events, self._restart_events = self._restart_events, []
        return events

    def worker_restart_counts(self) -> np.ndarray:
        """``[T]``: the restarts of each task's env so far (`TaskEnv.worker_restart_counts`)."""
        return self._restart_counts.copy()

    # ------------------------------------------------------------------------------ checkpoints

    def get_state(self) -> dict | None:
        """Every env's exact state, JSON-serialisable; None unless each env is a
        `snapshot.SnapshotWrapper` (e.g. fakes in tests).

        ``{"format": STATE_FORMAT, "task_names": [T], "seed": int | None, "ready": [T] bool,
        "envs": [T] str}``: ``envs[t]`` is task ``t``'s `snapshot.snapshot` blob (its whole
        wrapper chain, RNGs and MuJoCo state), base64-encoded, from ``vector_env.call``. Call it
        between steps; the envs themselves do not move. A worker that died is not restarted
        here: RuntimeError.
        """
        self._check_open()
        if not snapshot.snapshots_supported(self.vector_env):
            return None
        blobs = self.backend.call("get_snapshot")
        return {
            "format": STATE_FORMAT,
            "task_names": list(self.task_names),
            "seed": self.seed,
            "ready": self._ready.tolist(),
            "envs": [snapshot.encode(blob) for blob in blobs],
        }

    def set_state(self, state: dict) -> None:
        """Restore `get_state` output of an env of the same tasks and seed (either vector
        strategy). Every env's snapshot is checked first: ValueError, naming what does not fit,
        before any env changes; NotImplementedError if this env cannot snapshot. The blobs
        reach the envs by ``vector_env.set_attr`` and are loaded by ``vector_env.call``."""
        self._check_open()
        if not snapshot.snapshots_supported(self.vector_env):
            raise NotImplementedError(
                f"{type(self).__name__}: its envs are not SnapshotWrappers, no state to restore"
            )
        blobs, ready = self._check_state(state)
        self.backend.set_attr(snapshot.STAGED, blobs)  # each env its own blob
        for check_only in (True, False):
            reasons = self.backend.call("load_staged_snapshot", check_only)
            bad = [(t, r) for t, r in enumerate(reasons) if r is not None]
            if bad:
                t, reason = bad[0]
                where = "" if check_only else " (envs before it are restored: rebuild the env)"
                raise ValueError(f"env state of task {t} ({self.task_names[t]}){where}: {reason}")
        self._ready[:] = ready

    def _check_state(self, state: Any) -> tuple[list[bytes], np.ndarray]:
        """The decoded env blobs and ready flags of ``state``; ValueError if it does not fit."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            got = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"env state format {got!r}, expected {STATE_FORMAT!r}")
        missing = [k for k in ("task_names", "seed", "ready", "envs") if k not in state]
        if missing:
            raise ValueError(f"env state lacks {missing}")
        if list(state["task_names"]) != list(self.task_names):
            raise ValueError(
                f"env state is of tasks {list(state['task_names'])}, "
                f"this env has {list(self.task_names)}"
            )
        if state["seed"] is not None and self.seed is not None and state["seed"] != self.seed:
            raise ValueError(f"env state is of seed {state['seed']}, this env has {self.seed}")
        ready, envs = state["ready"], state["envs"]
        if not isinstance(ready, list) or len(ready) != self.num_tasks:
            raise ValueError(f"env state needs {self.num_tasks} ready flags, got {ready!r}")
        if not isinstance(envs, list) or len(envs) != self.num_tasks:
            raise ValueError(f"env state needs {self.num_tasks} env snapshots")
        try:
            blobs = [snapshot.decode(text) for text in envs]
        except snapshot.SnapshotMismatch as e:
            raise ValueError(str(e)) from e
        return blobs, np.array(ready, dtype=bool)

    def close(self) -> None:
        """Close the vector env and its worker processes (restarted ones too); safe to call
        twice. Workers that died since the last call are only reaped."""
        if not self._closed:
            self._closed = True
            self.backend.close()

    # --------------------------------------------------------------------- commands and results

    def _run(self, tasks: Sequence[int], command: str, data: Sequence[Any]) -> list[Any]:
        """`VectorBackend.run` of ``command`` on ``tasks``: each task's reply, or the
        `EnvFailure` of a task whose env crashed. KeyboardInterrupt, after every reply is in, if
        a worker was interrupted (it is not restarted). A successful step ends a task's run of
        failures."""
        self.backend.check_alive(tasks)
        replies = dict(zip(tasks, self.backend.run(tasks, command, data), strict=True))
        interrupted = [t for t in tasks if isinstance(replies[t], WorkerInterrupted)]
        for t in interrupted:
            self.backend.give_up(t)
        if interrupted:
            raise KeyboardInterrupt(replies[interrupted[0]].cause)
        for t in tasks:
            if command == "step" and not isinstance(replies[t], EnvFailure):
                self._failures_in_row[t] = 0
        return [replies[t] for t in tasks]

    def _reset_obs(self, t: int, reply: Any) -> np.ndarray:
        """Task ``t``'s observation [obs_dim] from a 'reset' reply (restarting a crashed env)."""
        if isinstance(reply, EnvFailure):
            obs = self._restart(t, "reset", reply)
        else:
            obs = self._single_obs(reply[0])
        self._ready[t] = True
        self._last_obs[t] = obs
        return obs

    def _step_result(self, t: int, reply: Any) -> StepResult:
        """Task ``t``'s `StepResult` (0-d fields) from a 'step' reply; a crashed env is
        restarted and its step ends the episode as truncated (reward 0, success 0, ``next_obs``
        its last observation, ``obs`` the restarted env's first)."""
        if isinstance(reply, EnvFailure):
            result = StepResult(
                obs=self._restart(t, "step", reply),
                next_obs=self._last_obs[t].copy(),
                reward=np.asarray(0.0, dtype=np.float32),
                terminated=np.asarray(False),
                truncated=np.asarray(True),
                success=np.asarray(0.0, dtype=np.float32),
            )
        else:
            obs, reward, terminated, truncated, info = reply
            done = bool(terminated or truncated)
            obs = self._single_obs(obs)
            result = StepResult(
                obs=obs,
                next_obs=self._single_obs(info["final_obs"]) if done else obs.copy(),
                reward=np.asarray(reward, dtype=np.float32),
                terminated=np.asarray(bool(terminated)),
                truncated=np.asarray(bool(truncated)),
                success=self._success(t, info["final_info"] if done else info),
            )
        self._last_obs[t] = result.obs
        return result

    def _success(self, t: int, info: dict[str, Any]) -> np.ndarray:
        """Task ``t``'s 0-d float32 success flag from its step info (0 without a success key)."""
        if self.success_key is None:
            return np.asarray(0.0, dtype=np.float32)
        if self.success_key not in info:
            raise KeyError(
                f"env info of task {t} has no {self.success_key!r}; keys: {sorted(info)}"
            )
        return np.asarray(info[self.success_key], dtype=np.float32)

    # -------------------------------------------------------------------------------- restarts

    def _restart(self, t: int, command: str, failure: EnvFailure) -> np.ndarray:
        """Rebuild task ``t``'s env after ``failure`` on ``command`` and reset it; return its
        observation [obs_dim]. RuntimeError after `max_worker_restarts` restarts in a row."""
        while True:
            self._failures_in_row[t] += 1
            if self._failures_in_row[t] > self.max_worker_restarts:
                self.backend.give_up(t)
                again = (
                    f" again after {self.max_worker_restarts} restarts in a row"
                    if self.max_worker_restarts
                    else ""
                )
                raise RuntimeError(
                    f"worker of task {t} ({self.task_names[t]}) failed on {command!r}{again}: "
                    f"{failure.cause}\n{failure.trace}"
                )
            self._restart_counts[t] += 1
            task = self.first_task_index + t  # its index in the whole task set
            seed = restart_seed(self.seed, task, int(self._restart_counts[t]))
            self._record_restart(t, command, failure, seed)
            try:
                reply = self.backend.rebuild(t, {"seed": seed, "options": None})
                return self._single_obs(reply[0])
            except EnvFailure as next_failure:
                command, failure = "reset after a restart", next_failure

    def _record_restart(self, t: int, command: str, failure: EnvFailure, seed: int | None):
        """Queue the restart's event for `pop_worker_restarts`; print it (and the traceback)."""
        event = (
            f"restarted the env worker of task {self.task_names[t]!r} (index {t}): "
            f"{failure.cause} (on {command!r}); reset with seed {seed}, "
            f"restart {self._restart_counts[t]} of this task, {self._failures_in_row[t]} in a row"
        )
        self._restart_events.append(event)
        print(event, file=sys.stderr, flush=True)
        if failure.trace:
            print(textwrap.indent(failure.trace.rstrip(), "    "), file=sys.stderr, flush=True)

    # -------------------------------------------------------------------------------- helpers

    def _single_obs(self, x: Any) -> np.ndarray:
        """One env's observation [obs_dim] as the vector env batches it: cast to the
        observation space's dtype first, then copied as ``obs_dtype`` (never a view of a vector
        env's shared-memory buffer)."""
        if self._space_dtype is not None:
            x = np.asarray(x, dtype=self._space_dtype)
        return np.array(x, dtype=self.obs_dtype).reshape((self.obs_dim,))
