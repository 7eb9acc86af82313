"""A gymnasium vector env (SAME_STEP autoreset) behind the `TaskEnv` interface, shared by suites.

`GymVectorTaskEnv` holds one env per task in a Sync/AsyncVectorEnv with SAME_STEP autoreset: on
an episode end the vector env returns the reset observation and puts the true final observation
and info into ``info['final_obs']`` / ``info['final_info']`` (masks ``_final_obs`` /
``_final_info``). `step_task` steps one env only: in-process (sync), or through worker ``t``'s
pipe (async), where the worker applies SAME_STEP autoreset itself. Suites subclass it to check
actions (`_batch_actions`, `_one_action`) and to name the info key of the success flag
(`success_key`). `make_vector_env` builds a vector env that leaves no envs or worker processes
behind when building fails.

`get_state` / `set_state` save and restore every env exactly (`camrl_jax.envs.snapshot`) where
each env is the `SnapshotWrapper` of an env constructor from `snapshot.wrap_env_fn`.

Crashed envs are restarted. When task ``t``'s env fails in `step`, `step_task`, `reset` or
`reset_task` (its async worker killed or raising, e.g. a MuJoCo error inside ``env.step``; an
exception from the in-process env in sync mode), that env alone is rebuilt from its constructor
``vector_env.env_fns[t]`` (async: a new worker process plumbed like the AsyncVectorEnv
constructor's: a new pipe, the same shared observation memory and error queue) and reset with
seed `restart_seed(seed, first_task_index + t, n)` at its n-th restart. For that task a step
returns ``obs`` = the fresh reset observation, ``next_obs`` = its last observation, reward 0,
terminated False, truncated True, success 0; the other tasks' results of the same call are kept
(they are not stepped again). After `GymVectorTaskEnv.max_worker_restarts` restarts of a task in
a row (no successful step of it between) its next failure raises RuntimeError naming the task.
Every restart is printed to stderr (with the traceback where there is one) and returned once by
`GymVectorTaskEnv.pop_worker_restarts`. `get_state` / `set_state` do not restart workers.
"""

from __future__ import annotations

import abc
import contextlib
import ctypes
import multiprocessing
import multiprocessing.sharedctypes
import os
import signal
import sys
import textwrap
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.spaces.utils import is_space_dtype_shape_equiv
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from gymnasium.vector.async_vector_env import AsyncState, _async_worker
from gymnasium.vector.utils import CloudpickleWrapper, clear_mpi_env_vars, iterate

from camrl_jax.envs import snapshot
from camrl_jax.envs.base import StepResult, TaskEnv, check_vector_strategy

_WORKER_ERROR_TIMEOUT_S = 10.0  # wait for a failed worker's error report
_WORKER_EXIT_TIMEOUT_S = 5.0  # wait for a failed worker's process to exit
STATE_FORMAT = "camrl_jax.gym_vector/1"  # the "format" entry of `GymVectorTaskEnv.get_state`


class _CleanAsyncVectorEnv(AsyncVectorEnv):
    """An AsyncVectorEnv that terminates the workers it started when its construction fails."""

    def __init__(self, *args: Any, **kwargs: Any):
        try:
            super().__init__(*args, **kwargs)
        except BaseException as e:
            for process in getattr(self, "processes", ()):
                if process.is_alive():
                    process.terminate()
                process.join()
            for pipe in getattr(self, "parent_pipes", ()):
                if pipe is not None:
                    pipe.close()
            self.closed = True  # nothing left for __del__ to close
            if isinstance(e, (EOFError, BrokenPipeError, ConnectionResetError)):
                raise RuntimeError(
                    "an env worker process died while building its environment "
                    "(its traceback is printed above)"
                ) from e
            raise


def _worker_of_its_own_group(*args: Any) -> None:
    """gymnasium's `_async_worker` in a process group of its own, ignoring SIGINT: a Ctrl-C, or
    a SIGTERM sent to the run's process group, reaches only the run's main process, which saves
    a checkpoint (the workers' env state included) and then closes the workers itself
    (`camrl_jax.interrupt`). A worker whose main process died exits on its pipe's EOF."""
    os.setpgrp()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _async_worker(*args)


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
        return _CleanAsyncVectorEnv(
            list(env_fns),
            shared_memory=shared_memory,
            copy=copy,
            autoreset_mode=AutoresetMode.SAME_STEP,
            worker=_worker_of_its_own_group,
        )
    envs: list[gym.Env] = []
    try:
        for env_fn in env_fns:
            envs.append(env_fn())
        vec = SyncVectorEnv(
            [lambda env=env: env for env in envs], copy=copy, autoreset_mode=AutoresetMode.SAME_STEP
        )
        vec.env_fns = list(env_fns)  # the constructors, to rebuild a crashed env
        return vec
    except BaseException:
        for env in envs:
            env.close()
        raise


class _EnvFailure(Exception):
    """One task's env failed on a command: ``cause`` (one line) and ``trace`` (a traceback, or
    '' where there is none, e.g. a killed worker)."""

    def __init__(self, cause: str, trace: str = ""):
        super().__init__(cause)
        self.cause = " ".join(cause.split())
        self.trace = trace


class _WorkerInterrupted(_EnvFailure):
    """A worker stopped by KeyboardInterrupt (Ctrl-C reaches the workers too): not restarted."""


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

    The envs are driven one by one (sync) or through each worker's pipe (async), as the vector
    env's own ``step`` / ``reset`` drive them, so that one crashed env can be restarted while the
    other tasks' results of the same call are kept (see the module docstring).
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
        self.num_tasks = vec.num_envs
        self.obs_dim = int(np.prod(vec.single_observation_space.shape))
        self.max_episode_steps = int(max_episode_steps)
        self.seed = None if seed is None else int(seed)
        self._async = isinstance(vec, AsyncVectorEnv)
        self._ready = np.zeros(self.num_tasks, dtype=bool)  # reset since construction?
        self._closed = False
        self._space_dtype = getattr(vec.single_observation_space, "dtype", None)
        self._last_obs = np.zeros((self.num_tasks, self.obs_dim), self.obs_dtype)  # [T, obs_dim]
        self._failures_in_row = np.zeros(self.num_tasks, dtype=np.int64)
        self._restart_counts = np.zeros(self.num_tasks, dtype=np.int64)
        self._given_up = np.zeros(self.num_tasks, dtype=bool)
        self._restart_events: list[str] = []
        self._error_reports: dict[int, tuple[type, Any, str]] = {}  # worker index -> report
        self._shared_buffer: Any = None  # the async workers' shared observation memory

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
        """Step only task ``t`` with ``action``, auto-resetting (and restarting) like `step`.

        Fields have no T axis: ``obs``/``next_obs`` [obs_dim], the rest 0-d arrays. Sync mode
        steps ``vector_env.envs[t]``; async mode talks to worker ``t`` over its pipe (the worker
        then applies SAME_STEP autoreset itself). Later full `step` calls are unaffected.
        """
        t = self._check_task(t)
        action = self._one_action(action)
        if not self._ready[t]:
            raise RuntimeError(f"call reset() or reset_task({t}) first")
        (reply,) = self._run([t], "step", [action])
        return self._step_result(t, reply)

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
        wrapper chain, RNGs and MuJoCo state), base64-encoded. Call it between steps (never
        while an async call is pending); the envs themselves do not move. A worker that died
        is not restarted here: RuntimeError.
        """
        self._check_open()
        if not snapshot.snapshots_supported(self.vector_env):
            return None
        blobs = self._call_each("get_snapshot", [()] * self.num_tasks)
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
        before any env changes; NotImplementedError if this env cannot snapshot."""
        self._check_open()
        if not snapshot.snapshots_supported(self.vector_env):
            raise NotImplementedError(
                f"{type(self).__name__}: its envs are not SnapshotWrappers, no state to restore"
            )
        blobs, ready = self._check_state(state)
        for check_only in (True, False):
            reasons = self._call_each("load_snapshot", [(blob, check_only) for blob in blobs])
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

    def _call_each(self, name: str, args: Sequence[tuple]) -> list[Any]:
        """``env.<name>(*args[t])`` of every env ``t``, in its own process (async: all workers
        at once); the wrapper chain is searched as `VectorEnv.call` does. A failed worker is
        retired (RuntimeError), not restarted."""
        if not self._async:
            return [
                env.get_wrapper_attr(name)(*a)
                for env, a in zip(self.vector_env.envs, args, strict=True)
            ]
        tasks = range(self.num_tasks)
        self._check_alive(tasks)
        replies: dict[int, Any] = {}
        for t in tasks:
            try:
                self._send(t, "_call", (name, tuple(args[t]), {}))
            except _EnvFailure as failure:
                replies[t] = failure
        for t in tasks:
            if t not in replies:
                try:
                    replies[t] = self._receive(t, "_call")
                except _EnvFailure as failure:
                    replies[t] = failure
        for t in tasks:
            if isinstance(failure := replies[t], _EnvFailure):
                self._give_up(t)
                raise RuntimeError(
                    f"worker of task {t} ({self.task_names[t]}) failed on {name!r}: "
                    f"{failure.cause}\n{failure.trace}"
                )
        return [replies[t] for t in tasks]

    def close(self) -> None:
        """Close the vector env and its worker processes (restarted ones too); safe to call
        twice. Workers that died since the last call are only reaped."""
        if not self._closed:
            self._closed = True
            if not self._async:
                self.vector_env.close()
                return
            for t, process in enumerate(self.vector_env.processes):
                if self.vector_env.parent_pipes[t] is not None and not process.is_alive():
                    self._retire(t)
            try:
                self.vector_env.close()
            except (EOFError, OSError):  # a worker died meanwhile: stop the rest
                self.vector_env.close(terminate=True)

    # --------------------------------------------------------------------- commands and results

    def _run(self, tasks: Sequence[int], command: str, data: Sequence[Any]) -> list[Any]:
        """Run `_async_worker` command ``command`` ('reset' with its keyword arguments, or
        'step' with an action; SAME_STEP autoreset) on the env of each of ``tasks``, async: all
        workers at once. Each task's reply (as the worker sends it, observations read back from
        shared memory), or the `_EnvFailure` of a task whose env crashed. KeyboardInterrupt,
        after every reply is in, if a worker was interrupted (it is not restarted)."""
        self._check_alive(tasks)
        replies: dict[int, Any] = {}
        for t, item in zip(tasks, data, strict=True):
            try:
                if self._async:
                    self._send(t, command, item)
                else:
                    replies[t] = self._sync_command(t, command, item)
            except _EnvFailure as failure:
                replies[t] = failure
        for t in tasks:
            if t not in replies:
                try:
                    replies[t] = self._receive(t, command)
                except _EnvFailure as failure:
                    replies[t] = failure
        interrupted = [t for t in tasks if isinstance(replies[t], _WorkerInterrupted)]
        for t in interrupted:
            self._give_up(t)
        if interrupted:
            raise KeyboardInterrupt(replies[interrupted[0]].cause)
        if command == "step":
            for t in tasks:
                if not isinstance(replies[t], _EnvFailure):
                    self._failures_in_row[t] = 0
        return [replies[t] for t in tasks]

    def _sync_command(self, t: int, command: str, data: Any) -> Any:
        """`_run`'s ``command`` on in-process env ``t``, replying as an `_async_worker` does."""
        env = self.vector_env.envs[t]
        try:
            if command == "reset":
                return env.reset(**data)
            obs, reward, terminated, truncated, info = env.step(data)
            if terminated or truncated:
                reset_obs, reset_info = env.reset()
                info = {"final_info": info, "final_obs": obs, **reset_info}
                obs = reset_obs
            return obs, reward, terminated, truncated, info
        except Exception as e:
            raise _EnvFailure(f"{type(e).__name__}: {e}", traceback.format_exc()) from e

    def _reset_obs(self, t: int, reply: Any) -> np.ndarray:
        """Task ``t``'s observation [obs_dim] from a 'reset' reply (restarting a crashed env)."""
        if isinstance(reply, _EnvFailure):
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
        if isinstance(reply, _EnvFailure):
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

    def _restart(self, t: int, command: str, failure: _EnvFailure) -> np.ndarray:
        """Rebuild task ``t``'s env after ``failure`` on ``command`` and reset it; return its
        observation [obs_dim]. RuntimeError after `max_worker_restarts` restarts in a row."""
        while True:
            self._failures_in_row[t] += 1
            if self._failures_in_row[t] > self.max_worker_restarts:
                self._give_up(t)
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
                return self._rebuild(t, seed)
            except _EnvFailure as next_failure:
                command, failure = "reset after a restart", next_failure

    def _record_restart(self, t: int, command: str, failure: _EnvFailure, seed: int | None):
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

    def _rebuild(self, t: int, seed: int | None) -> np.ndarray:
        """A new env for task ``t`` from ``vector_env.env_fns[t]`` (async: in a new worker),
        reset with ``seed``; its observation [obs_dim]. `_EnvFailure` if it crashes too."""
        vec = self.vector_env
        reset_kwargs = {"seed": seed, "options": None}
        if self._async:
            self._retire(t)
            self._start_worker(t)
            self._send(t, "_check_spaces", self._space_spec())
            same_obs_space, same_action_space = self._receive(t, "_check_spaces")
            self._check_rebuilt_spaces(t, same_obs_space, same_action_space)
            self._send(t, "reset", reset_kwargs)
            return self._single_obs(self._receive(t, "reset")[0])
        old = vec.envs[t]
        with contextlib.suppress(Exception):
            old.close()
        try:
            env = vec.env_fns[t]()
        except Exception as e:
            cause = f"rebuilding it failed: {type(e).__name__}: {e}"
            raise _EnvFailure(cause, traceback.format_exc()) from e
        if env is old:
            raise RuntimeError(
                f"vector_env.env_fns[{t}] returns the env it built before: cannot rebuild the env "
                f"of task {t} ({self.task_names[t]}); build the vector env with make_vector_env"
            )
        mode, obs_space, action_space = self._space_spec()
        same_obs_space = (
            env.observation_space == obs_space
            if mode == "same"
            else is_space_dtype_shape_equiv(env.observation_space, obs_space)
        )
        vec.envs[t] = env
        self._check_rebuilt_spaces(t, same_obs_space, env.action_space == action_space)
        return self._single_obs(self._sync_command(t, "reset", reset_kwargs)[0])

    def _space_spec(self) -> tuple[Any, gym.Space, gym.Space]:
        """(observation mode, single observation space, single action space): the worker's
        ``_check_spaces`` command data, as the AsyncVectorEnv constructor sends it."""
        vec = self.vector_env
        mode = getattr(vec, "observation_mode", "same")
        return mode, vec.single_observation_space, vec.single_action_space

    def _check_rebuilt_spaces(self, t: int, same_obs_space: bool, same_action_space: bool):
        if not (same_obs_space and same_action_space):
            self._give_up(t)
            raise RuntimeError(
                f"the rebuilt env of task {t} ({self.task_names[t]}) has other spaces "
                f"(observation space equal: {same_obs_space}, action space: {same_action_space})"
            )

    def _start_worker(self, t: int) -> None:
        """Start a new `_async_worker` process for task ``t``, plumbed as the AsyncVectorEnv
        constructor plumbs one (its pipe, the shared observation memory, the error queue);
        without a concurrency semaphore (``max_concurrency`` does not limit it)."""
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        ctx = multiprocessing.get_context(vec.context)
        parent_pipe, child_pipe = ctx.Pipe()
        process = ctx.Process(
            target=vec.worker or _worker_of_its_own_group,
            name=f"Worker<{type(vec).__name__}>-{t}",
            args=(
                t,
                CloudpickleWrapper(vec.env_fns[t]),
                child_pipe,
                parent_pipe,
                self._shared_observations(ctx),
                vec.error_queue,
                vec.autoreset_mode,
                None,
            ),
        )
        process.daemon = vec.daemon
        vec.parent_pipes[t], vec.processes[t] = parent_pipe, process
        with clear_mpi_env_vars():
            process.start()
        child_pipe.close()

    def _shared_observations(self, ctx: Any) -> Any:
        """The workers' shared observation memory (None without it): the multiprocessing array
        that ``vector_env.observations`` views, wrapped as `create_shared_memory` makes it."""
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        if not vec.shared_memory:
            return None
        if self._shared_buffer is None:
            root = vec.observations
            while isinstance(root, np.ndarray):
                root = root.base
            if not isinstance(root, ctypes.Array):
                raise RuntimeError(
                    f"cannot restart a worker: the shared observation memory is a "
                    f"{type(root).__name__}, not one multiprocessing array"
                )
            self._shared_buffer = multiprocessing.sharedctypes.synchronized(root, ctx=ctx)
        return self._shared_buffer

    def _retire(self, t: int) -> None:
        """Close worker ``t``'s pipe (``parent_pipes[t] = None``, as gymnasium retires a failed
        worker) and reap its process, terminating (then killing) it if it does not exit."""
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        pipe = vec.parent_pipes[t]
        if pipe is not None:
            pipe.close()
            vec.parent_pipes[t] = None
        process = vec.processes[t]
        process.join(_WORKER_EXIT_TIMEOUT_S)
        for stop in (process.terminate, process.kill):
            if process.is_alive():
                stop()
                process.join(_WORKER_EXIT_TIMEOUT_S)
        self._error_reports.pop(t, None)

    def _give_up(self, t: int) -> None:
        """Take task ``t`` out of service: its worker retired (async) or its env closed."""
        self._given_up[t] = True
        if self._async:
            self._retire(t)
        else:
            with contextlib.suppress(Exception):
                self.vector_env.envs[t].close()

    # -------------------------------------------------------------------------------- helpers

    def _check_alive(self, tasks: Sequence[int]) -> None:
        """RuntimeError if the env of any of ``tasks`` was given up (or retired by gymnasium)."""
        for t in tasks:
            if self._given_up[t] or (self._async and self.vector_env.parent_pipes[t] is None):
                raise RuntimeError(
                    f"worker of task {t} ({self.task_names[t]}) failed earlier; rebuild the env"
                )

    def _obs(self, x: Any, shape: tuple[int, ...]) -> np.ndarray:
        """An ``obs_dtype`` copy of ``x`` reshaped to ``shape``: never a view of a vector env's
        (shared-memory) buffer."""
        return np.array(x, dtype=self.obs_dtype).reshape(shape)

    def _single_obs(self, x: Any) -> np.ndarray:
        """One env's observation [obs_dim] as the vector env batches it: cast to the
        observation space's dtype first, then to ``obs_dtype``."""
        if self._space_dtype is not None:
            x = np.asarray(x, dtype=self._space_dtype)
        return self._obs(x, (self.obs_dim,))

    def _send(self, t: int, command: str, data: Any) -> None:
        """Send one `_async_worker` command to worker ``t`` (none may be pending);
        `_EnvFailure` if its pipe is broken (the worker died)."""
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        if vec._state != AsyncState.DEFAULT:
            raise RuntimeError(f"vector env has a pending '{vec._state.value}' call")
        pipe = vec.parent_pipes[t]
        if pipe is None:
            raise RuntimeError(f"worker of task {t} ({self.task_names[t]}) failed earlier")
        try:
            pipe.send((command, data))
        except OSError as e:  # BrokenPipeError, ConnectionResetError
            raise _EnvFailure(self._death_cause(t)) from e

    def _receive(self, t: int, command: str) -> Any:
        """Worker ``t``'s reply payload to ``command``; `_EnvFailure` if the worker died or
        raised (its report taken from the error queue; `_WorkerInterrupted` for a
        KeyboardInterrupt). A 'reset' / 'step' observation sent as
        None (shared memory) is read back from ``vector_env.observations[t]``."""
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        try:
            payload, ok = vec.parent_pipes[t].recv()
        except (EOFError, OSError) as e:
            raise _EnvFailure(self._death_cause(t)) from e
        if not ok:
            report = self._error_report(t)
            if report is None:
                raise _EnvFailure("it failed without an error report")
            exc_type, exc_value, trace = report
            if isinstance(exc_type, type) and issubclass(exc_type, KeyboardInterrupt):
                raise _WorkerInterrupted(f"worker of task {t} ({self.task_names[t]}) interrupted")
            raise _EnvFailure(f"{exc_type.__name__}: {exc_value}", trace)
        if command in ("reset", "step") and payload[0] is None and vec.shared_memory:
            payload = (np.array(vec.observations[t]), *payload[1:])
        return payload

    def _death_cause(self, t: int) -> str:
        """How worker ``t``'s process ended (after waiting briefly for it to exit)."""
        process = self.vector_env.processes[t]
        process.join(_WORKER_EXIT_TIMEOUT_S)
        code = process.exitcode
        if code is None:
            return "its pipe broke while its process still runs"
        if code < 0:
            with contextlib.suppress(ValueError):
                return f"its process was killed by {signal.Signals(-code).name}"
        return f"its process died (exit code {code})"

    def _error_report(self, t: int) -> tuple[type, Any, str] | None:
        """Worker ``t``'s (exception type, value, traceback) from the shared error queue,
        keeping other workers' reports for later; None if none comes within a timeout."""
        queue = self.vector_env.error_queue
        deadline = time.monotonic() + _WORKER_ERROR_TIMEOUT_S
        while t not in self._error_reports:
            try:
                index, exc_type, exc_value, trace = queue.get(
                    timeout=max(deadline - time.monotonic(), 0.0)
                )
            except Exception:  # queue.Empty, or a report that cannot be unpickled
                return None
            self._error_reports[index] = (exc_type, exc_value, trace)
        return self._error_reports.pop(t)


def _masked(info: dict[str, Any], key: str, i: int) -> Any:
    """Return ``info[key][i]`` of a vector info dict, checking its ``_key`` mask."""
    mask = info.get(f"_{key}")
    if mask is None or not mask[i]:
        raise KeyError(f"vector env info has no {key!r} for env {i}; info keys: {sorted(info)}")
    return info[key][i]


def _masked_dict(info: dict[str, Any], key: str) -> dict[str, Any]:
    """Return the nested vector info dict ``info[key]`` (e.g. 'final_info')."""
    value = info.get(key)
    if not isinstance(value, dict):
        raise KeyError(f"vector env info has no {key!r} dict; info keys: {sorted(info)}")
    return value
