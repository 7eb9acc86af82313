"""The in-process backend of `GymVectorTaskEnv`: a SyncVectorEnv's envs, stepped one by one.

`make_sync_vector_env` builds the SyncVectorEnv (closing what it built when building fails) and
keeps the env constructors as ``env_fns``; `SyncBackend` steps ``vector_env.envs[t]`` itself,
with the SAME_STEP autoreset of ``SyncVectorEnv.step``, because ``SyncVectorEnv.step`` loses
every env's result when one env raises; `VectorEnv.call` / ``set_attr`` serve as they are.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from camrl_jax.envs.gym_backend import EnvFailure, VectorBackend, same_spaces


def make_sync_vector_env(
    env_fns: Sequence[Callable[[], gym.Env]], *, copy: bool = True
) -> SyncVectorEnv:
    """A SAME_STEP-autoreset SyncVectorEnv of the envs of ``env_fns``, whose ``env_fns`` are
    the given constructors (`SyncBackend.rebuild` uses them); if building fails, the envs built
    so far are closed before the error propagates."""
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


class SyncBackend(VectorBackend):
    """A `VectorBackend` over a SyncVectorEnv: every command runs in this process, env by env;
    an exception from an env is that task's `EnvFailure`."""

    vector_env: SyncVectorEnv

    def run(self, tasks: Sequence[int], command: str, data: Sequence[Any]) -> list[Any]:
        """`VectorBackend.run`, env after env."""
        replies = []
        for t, item in zip(tasks, data, strict=True):
            try:
                replies.append(self._command(t, command, item))
            except EnvFailure as failure:
                replies.append(failure)
        return replies

    def _command(self, t: int, command: str, data: Any) -> Any:
        """``command`` on env ``t``, replying as gymnasium's ``_async_worker`` does."""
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
            raise EnvFailure(f"{type(e).__name__}: {e}", traceback.format_exc()) from e

    def call(self, name: str, *args: Any) -> list[Any]:
        """`VectorBackend.call` through ``SyncVectorEnv.call``; an env's exception propagates."""
        self.check_alive(range(self.vector_env.num_envs))
        return list(self.vector_env.call(name, *args))

    def set_attr(self, name: str, values: list[Any]) -> None:
        """``env.<name> = values[t]`` on every env (``SyncVectorEnv.set_attr``)."""
        self.check_alive(range(self.vector_env.num_envs))
        self.vector_env.set_attr(name, values)

    def rebuild(self, t: int, reset_kwargs: dict[str, Any]) -> Any:
        """`VectorBackend.rebuild`: the old env closed, ``env_fns[t]()`` put in its place."""
        vec = self.vector_env
        old = vec.envs[t]
        with contextlib.suppress(Exception):
            old.close()
        try:
            env = vec.env_fns[t]()
        except Exception as e:
            cause = f"rebuilding it failed: {type(e).__name__}: {e}"
            raise EnvFailure(cause, traceback.format_exc()) from e
        if env is old:
            raise RuntimeError(
                f"vector_env.env_fns[{t}] returns the env it built before: cannot rebuild the env "
                f"of task {t} ({self.task_names[t]}); build the vector env with make_vector_env"
            )
        vec.envs[t] = env
        self.check_same(t, *same_spaces(vec, env.observation_space, env.action_space))
        return self._command(t, "reset", reset_kwargs)

    def _take_out(self, t: int) -> None:
        with contextlib.suppress(Exception):
            self.vector_env.envs[t].close()

    def close(self) -> None:
        self.vector_env.close()
