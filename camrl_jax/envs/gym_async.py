"""The worker-process backend of `GymVectorTaskEnv`: an AsyncVectorEnv, one worker per env.

`make_async_vector_env` builds the AsyncVectorEnv (terminating its workers when building fails)
with gymnasium's own worker, ``_async_worker``, run in a process group of its own. Snapshots go
through gymnasium's public ``AsyncVectorEnv.call`` / ``set_attr``. Two things have no public API
and talk to the workers' pipes in the worker's own commands ('reset', 'step', '_check_spaces'):

- running a command on some workers only, or on all while keeping the replies of the others when
  one worker dies or raises: ``AsyncVectorEnv.step`` drives every worker, and on a failure it
  discards every result (an exception) or leaves unread replies in the other pipes (a killed
  worker), so `AsyncBackend.run` sends and receives itself, pipe by pipe;
- replacing one crashed worker by a new process: `AsyncBackend.rebuild` plumbs it as the
  AsyncVectorEnv constructor does (a new pipe, the same shared observation memory and error
  queue) and puts it in ``vector_env.processes[t]`` / ``parent_pipes[t]``.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import multiprocessing.sharedctypes
import os
import signal
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode
from gymnasium.vector.async_vector_env import AsyncState, _async_worker
from gymnasium.vector.utils import CloudpickleWrapper, clear_mpi_env_vars

from camrl_jax.envs.gym_backend import EnvFailure, VectorBackend, WorkerInterrupted

_WORKER_ERROR_TIMEOUT_S = 10.0  # wait for a failed worker's error report
_WORKER_EXIT_TIMEOUT_S = 5.0  # wait for a failed worker's process to exit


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


def make_async_vector_env(
    env_fns: Sequence[Callable[[], gym.Env]], *, shared_memory: bool = False, copy: bool = True
) -> AsyncVectorEnv:
    """A SAME_STEP-autoreset AsyncVectorEnv over ``env_fns`` (observations through shared
    memory if ``shared_memory``). If building fails, the workers are terminated before the
    error propagates; a worker that dies while building raises RuntimeError."""
    return _CleanAsyncVectorEnv(
        list(env_fns),
        shared_memory=shared_memory,
        copy=copy,
        autoreset_mode=AutoresetMode.SAME_STEP,
        worker=_worker_of_its_own_group,
    )


class AsyncBackend(VectorBackend):
    """A `VectorBackend` over an AsyncVectorEnv (see the module docstring): a worker that dies
    or raises is that task's `EnvFailure` (`WorkerInterrupted` for a KeyboardInterrupt)."""

    vector_env: AsyncVectorEnv

    def __init__(self, vec: AsyncVectorEnv, task_names: tuple[str, ...]):
        super().__init__(vec, task_names)
        self._error_reports: dict[int, tuple[type, Any, str]] = {}  # worker index -> report
        self._shared_buffer: Any = None  # the workers' shared observation memory

    def is_retired(self, t: int) -> bool:
        """Given up here, or retired by gymnasium (``parent_pipes[t]`` None)."""
        return super().is_retired(t) or self.vector_env.parent_pipes[t] is None

    def run(self, tasks: Sequence[int], command: str, data: Sequence[Any]) -> list[Any]:
        """`VectorBackend.run`: the command sent to every worker first, then each reply read
        (observations read back from shared memory)."""
        replies: dict[int, Any] = {}
        for t, item in zip(tasks, data, strict=True):
            try:
                self._send(t, command, item)
            except EnvFailure as failure:
                replies[t] = failure
        for t in tasks:
            if t not in replies:
                try:
                    replies[t] = self._receive(t, command)
                except EnvFailure as failure:
                    replies[t] = failure
        return [replies[t] for t in tasks]

    # ------------------------------------------------------------- gymnasium's public calls

    def call(self, name: str, *args: Any) -> list[Any]:
        """`VectorBackend.call` through ``AsyncVectorEnv.call``."""
        return list(self._public(name, lambda vec: vec.call(name, *args)))

    def set_attr(self, name: str, values: list[Any]) -> None:
        """``AsyncVectorEnv.set_attr``: ``env.<name> = values[t]`` in worker ``t``."""
        self._public(name, lambda vec: vec.set_attr(name, values))

    def _public(self, name: str, do: Callable[[AsyncVectorEnv], Any]) -> Any:
        """``do(vector_env)`` (a public call to every worker); RuntimeError naming the task if
        a worker is dead (before the call) or raises (gymnasium then retires it). A worker that
        dies during the call leaves the other pipes out of step: every task is given up."""
        tasks = range(self.vector_env.num_envs)
        self.check_alive(tasks)
        for t in tasks:
            if not self.vector_env.processes[t].is_alive():
                self._fail(t, name, EnvFailure(self._death_cause(t)))
        try:
            return do(self.vector_env)
        except (EOFError, OSError) as e:
            for t in tasks:
                self.give_up(t)
            raise RuntimeError(
                f"an env worker died during {name!r}: every worker is stopped; rebuild the env"
            ) from e
        except Exception as e:
            for t in tasks:
                if self.vector_env.parent_pipes[t] is None and not self._given_up[t]:
                    self._fail(t, name, EnvFailure(f"{type(e).__name__}: {e}"))
            raise

    def _fail(self, t: int, name: str, failure: EnvFailure) -> None:
        self.give_up(t)
        raise RuntimeError(
            f"worker of task {t} ({self.task_names[t]}) failed on {name!r}: "
            f"{failure.cause}\n{failure.trace}"
        )

    def close(self) -> None:
        """Close the workers (restarted ones too); workers that died are only reaped."""
        vec = self.vector_env
        for t, process in enumerate(vec.processes):
            if vec.parent_pipes[t] is not None and not process.is_alive():
                self._take_out(t)
        try:
            vec.close()
        except Exception:  # a worker died meanwhile (or mid-call): stop the rest
            vec.close(terminate=True)

    # -------------------------------------------------------------------------------- restarts

    def rebuild(self, t: int, reset_kwargs: dict[str, Any]) -> Any:
        """`VectorBackend.rebuild`: worker ``t`` retired and a new one started."""
        vec = self.vector_env
        self._take_out(t)
        self._start_worker(t)
        spaces = (vec.observation_mode, vec.single_observation_space, vec.single_action_space)
        self._send(t, "_check_spaces", spaces)  # what the AsyncVectorEnv constructor sends
        self.check_same(t, *self._receive(t, "_check_spaces"))
        self._send(t, "reset", reset_kwargs)
        return self._receive(t, "reset")

    def _start_worker(self, t: int) -> None:
        """Start a new worker process for task ``t``, plumbed as the AsyncVectorEnv
        constructor plumbs one (its pipe, the shared observation memory, the error queue);
        without a concurrency semaphore (``max_concurrency`` does not limit it)."""
        vec = self.vector_env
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
        vec = self.vector_env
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

    def _take_out(self, t: int) -> None:
        """Close worker ``t``'s pipe (``parent_pipes[t] = None``, as gymnasium retires a failed
        worker) and reap its process, terminating (then killing) it if it does not exit."""
        vec = self.vector_env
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

    # --------------------------------------------------------------------------- worker pipes

    def _send(self, t: int, command: str, data: Any) -> None:
        """Send one ``_async_worker`` command to worker ``t`` (no public call may be pending);
        `EnvFailure` if its pipe is broken (the worker died)."""
        vec = self.vector_env
        if vec._state != AsyncState.DEFAULT:
            raise RuntimeError(f"vector env has a pending '{vec._state.value}' call")
        pipe = vec.parent_pipes[t]
        if pipe is None:
            raise RuntimeError(f"worker of task {t} ({self.task_names[t]}) failed earlier")
        try:
            pipe.send((command, data))
        except OSError as e:  # BrokenPipeError, ConnectionResetError
            raise EnvFailure(self._death_cause(t)) from e

    def _receive(self, t: int, command: str) -> Any:
        """Worker ``t``'s reply payload to ``command``; `EnvFailure` if the worker died or
        raised (its report taken from the error queue; `WorkerInterrupted` for a
        KeyboardInterrupt). A 'reset' / 'step' observation sent as None (shared memory) is read
        back from ``vector_env.observations[t]``."""
        vec = self.vector_env
        try:
            payload, ok = vec.parent_pipes[t].recv()
        except (EOFError, OSError) as e:
            raise EnvFailure(self._death_cause(t)) from e
        if not ok:
            report = self._error_report(t)
            if report is None:
                raise EnvFailure("it failed without an error report")
            exc_type, exc_value, trace = report
            if isinstance(exc_type, type) and issubclass(exc_type, KeyboardInterrupt):
                raise WorkerInterrupted(f"worker of task {t} ({self.task_names[t]}) interrupted")
            raise EnvFailure(f"{exc_type.__name__}: {exc_value}", trace)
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
