"""Meta-World (v3 tasks, 3.x gymnasium API) behind the `TaskEnv` interface.

One gymnasium vector env holds one Meta-World env per task, with SAME_STEP autoreset: on an
episode end the vector env returns the reset observation and puts the true final observation and
info into ``info['final_obs']`` / ``info['final_info']`` (masks ``_final_obs`` / ``_final_info``).
MT10/MT50 come from ``gym.make_vec('Meta-World/MT10' | 'Meta-World/MT50')``; subsets are built
like ``Meta-World/custom-mt-envs`` but with per-task seed ``seed + idx`` (upstream drops seed 0).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym
import metaworld
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from gymnasium.vector.async_vector_env import AsyncState

from camrl_jax.envs.base import StepResult, TaskEnv, check_vector_strategy
from camrl_jax.envs.registry import TASK_SETS, canonical_name

_BENCHMARK_IDS = {"mt10": "Meta-World/MT10", "mt50": "Meta-World/MT50"}
_WORKER_ERROR_TIMEOUT_S = 10.0


def _build_vector_env(name: str, seed: int, vector_strategy: str) -> gym.vector.VectorEnv:
    """Build the gymnasium vector env (SAME_STEP autoreset) for registered task set `name`."""
    if name in _BENCHMARK_IDS:
        return gym.make_vec(
            _BENCHMARK_IDS[name],
            vector_strategy=vector_strategy,
            seed=seed,
            autoreset_mode=AutoresetMode.SAME_STEP,
        )
    tasks = TASK_SETS[name].tasks
    env_fns = [
        partial(metaworld.make_mt_envs, task, num_tasks=len(tasks), env_id=idx, seed=seed + idx)
        for idx, task in enumerate(tasks)
    ]
    if vector_strategy == "sync":
        return SyncVectorEnv(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)
    return AsyncVectorEnv(env_fns, shared_memory=False, autoreset_mode=AutoresetMode.SAME_STEP)


def make_metaworld_env(name: str, *, seed: int, vector_strategy: str = "async") -> MetaWorldTaskEnv:
    """Build registered Meta-World task set `name` (e.g. 'mt10'), seeded at construction.

    Meta-World ignores ``reset(seed=)``: goals and env RNGs are seeded here, so a sync-mode run
    with the same seed and actions is exactly reproducible. ``vector_strategy`` is 'async'
    (one subprocess per task) or 'sync' (in-process).
    """
    check_vector_strategy(vector_strategy)
    key = canonical_name(name)
    task_set = TASK_SETS[key]
    if task_set.suite != "metaworld":
        raise ValueError(f"task set {name!r} belongs to suite {task_set.suite!r}, not metaworld")
    vec = _build_vector_env(key, int(seed), vector_strategy)
    try:
        horizons = set(vec.get_attr("max_path_length"))
        if len(horizons) != 1:
            raise RuntimeError(f"tasks of {name!r} have different horizons {sorted(horizons)}")
        return MetaWorldTaskEnv(vec, task_set.tasks, max_episode_steps=horizons.pop())
    except BaseException:
        vec.close()
        raise


def _float32(x: Any) -> np.ndarray:
    """A float32 copy: never a view of a vector env's (shared-memory) buffer."""
    return np.array(x, dtype=np.float32)


def _masked(info: dict[str, Any], key: str, i: int) -> Any:
    """Return ``info[key][i]`` of a vector info dict, checking its ``_key`` mask."""
    mask = info.get(f"_{key}")
    if mask is None or not mask[i]:
        raise KeyError(f"vector env info has no {key!r} for env {i}; info keys: {sorted(info)}")
    return info[key][i]


class MetaWorldTaskEnv(TaskEnv):
    """A `TaskEnv` over a gymnasium Sync/AsyncVectorEnv in SAME_STEP autoreset mode.

    Built by `make_metaworld_env`; any vector env of Box spaces whose step info carries
    ``'success'`` works (tests use small fakes). An AsyncVectorEnv may use shared memory or not.
    The vector env is exposed as ``vector_env`` for inspection.
    """

    discrete = False

    def __init__(
        self, vec: gym.vector.VectorEnv, task_names: tuple[str, ...], *, max_episode_steps: int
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
        self.act_dim = int(np.prod(vec.single_action_space.shape))
        self.action_low = _float32(vec.single_action_space.low).copy()
        self.action_high = _float32(vec.single_action_space.high).copy()
        self.max_episode_steps = int(max_episode_steps)
        self._async = isinstance(vec, AsyncVectorEnv)
        self._ready = np.zeros(self.num_tasks, dtype=bool)  # reset since construction?
        self._closed = False

    # ----------------------------------------------------------------------------- batched API

    def reset(self) -> np.ndarray:
        """Reset every task; return the first observations, [T, obs_dim] float32."""
        self._check_open()
        obs, _ = self.vector_env.reset()
        self._ready[:] = True
        return _float32(obs).reshape(self.num_tasks, self.obs_dim)

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every task with ``actions`` [T, act_dim]; auto-reset finished episodes.

        Returns a `StepResult` of [T, ...] arrays; ``next_obs`` and ``success`` of a finished
        episode come from ``info['final_obs']`` / ``info['final_info']['success']``.
        """
        self._check_open()
        actions = _float32(actions)
        if actions.shape != (self.num_tasks, self.act_dim):
            raise ValueError(f"actions must be [{self.num_tasks}, {self.act_dim}]: {actions.shape}")
        if not self._ready.all():
            never = np.flatnonzero(~self._ready).tolist()
            raise RuntimeError(f"call reset() first (tasks never reset: {never})")
        if self._async and any(p is None for p in self.vector_env.parent_pipes):
            raise RuntimeError("an env worker failed earlier; rebuild the env")
        obs, reward, terminated, truncated, info = self.vector_env.step(actions)
        obs = _float32(obs).reshape(self.num_tasks, self.obs_dim)
        next_obs = obs.copy()
        success = np.empty(self.num_tasks, dtype=np.float32)
        for i in range(self.num_tasks):
            if terminated[i] or truncated[i]:
                next_obs[i] = _float32(_masked(info, "final_obs", i)).reshape(self.obs_dim)
                success[i] = _masked(_masked_dict(info, "final_info"), "success", i)
            else:
                success[i] = _masked(info, "success", i)
        return StepResult(
            obs=obs,
            next_obs=next_obs,
            reward=_float32(reward),
            terminated=np.asarray(terminated, dtype=bool),
            truncated=np.asarray(truncated, dtype=bool),
            success=success,
        )

    # ---------------------------------------------------------------------------- per-task API

    def reset_task(self, t: int) -> np.ndarray:
        """Reset only task ``t`` (no other env moves); return its observation, [obs_dim] float32."""
        t = self._check_task(t)
        if self._async:
            obs, _ = self._worker_call(t, "reset", {})
        else:
            obs, _ = self.vector_env.envs[t].reset()
        self._ready[t] = True
        return _float32(obs).reshape(self.obs_dim)

    def step_task(self, t: int, action: np.ndarray) -> StepResult:
        """Step only task ``t`` with ``action`` [act_dim], auto-resetting like `step`.

        Fields have no T axis: ``obs``/``next_obs`` [obs_dim], the rest 0-d arrays. Sync mode
        steps ``vector_env.envs[t]``; async mode talks to worker ``t`` over its pipe (the worker
        then applies SAME_STEP autoreset itself). Later full `step` calls are unaffected.
        """
        t = self._check_task(t)
        action = _float32(action)
        if action.shape != (self.act_dim,):
            raise ValueError(f"action must be [{self.act_dim}], got shape {action.shape}")
        if not self._ready[t]:
            raise RuntimeError(f"call reset() or reset_task({t}) first")
        final_obs = final_info = None
        if self._async:
            obs, reward, terminated, truncated, info = self._worker_call(t, "step", action)
            if terminated or truncated:
                final_obs, final_info = info["final_obs"], info["final_info"]
        else:
            env = self.vector_env.envs[t]
            obs, reward, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                final_obs, final_info = obs, info
                obs, info = env.reset()
        done = bool(terminated or truncated)
        obs = _float32(obs).reshape(self.obs_dim)
        succ_info = final_info if done else info
        if "success" not in succ_info:
            raise KeyError(f"env info of task {t} has no 'success'; keys: {sorted(succ_info)}")
        return StepResult(
            obs=obs,
            next_obs=_float32(final_obs).reshape(self.obs_dim) if done else obs.copy(),
            reward=np.asarray(reward, dtype=np.float32),
            terminated=np.asarray(bool(terminated)),
            truncated=np.asarray(bool(truncated)),
            success=np.asarray(succ_info["success"], dtype=np.float32),
        )

    def path_lengths(self) -> np.ndarray:
        """Steps taken in each task's current episode, as the envs report it, [T] int."""
        self._check_open()
        return np.asarray(self.vector_env.get_attr("curr_path_length"), dtype=np.int64)

    def close(self) -> None:
        """Close the vector env and its worker processes; safe to call twice."""
        if not self._closed:
            self._closed = True
            self.vector_env.close()

    # -------------------------------------------------------------------------------- helpers

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("environment is closed")

    def _check_task(self, t: int) -> int:
        self._check_open()
        if not 0 <= int(t) < self.num_tasks:
            raise IndexError(f"task index {t} out of range [0, {self.num_tasks})")
        return int(t)

    def _worker_call(self, t: int, command: str, data: Any) -> Any:
        """Run one `_async_worker` command on worker ``t`` only; return its payload.

        With shared memory the worker writes the observation there and sends ``None`` in its
        place; it is read back from ``vector_env.observations[t]``.
        """
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        if vec._state != AsyncState.DEFAULT:
            raise RuntimeError(f"vector env has a pending '{vec._state.value}' call")
        pipe = vec.parent_pipes[t]
        if pipe is None:
            raise RuntimeError(f"worker of task {t} ({self.task_names[t]}) failed earlier")
        pipe.send((command, data))
        try:
            payload, ok = pipe.recv()
        except EOFError as e:
            raise RuntimeError(f"worker of task {t} ({self.task_names[t]}) died") from e
        if not ok:
            self._raise_worker_error(t, command)
        if payload[0] is None and vec.shared_memory:
            payload = (np.array(vec.observations[t]), *payload[1:])
        return payload

    def _raise_worker_error(self, t: int, command: str) -> None:
        """Collect worker ``t``'s queued exception, retire its pipe (as gymnasium does), raise."""
        vec: AsyncVectorEnv = self.vector_env  # type: ignore[assignment]
        try:
            _, exc_type, exc_value, trace = vec.error_queue.get(timeout=_WORKER_ERROR_TIMEOUT_S)
            detail = f"{exc_type.__name__}: {exc_value}\n{trace}"
        except Exception:
            detail = "(no error report from the worker)"
        vec.parent_pipes[t].close()
        vec.parent_pipes[t] = None
        raise RuntimeError(
            f"worker of task {t} ({self.task_names[t]}) failed on {command!r}: {detail}"
        )


def _masked_dict(info: dict[str, Any], key: str) -> dict[str, Any]:
    value = info.get(key)
    if not isinstance(value, dict):
        raise KeyError(f"vector env info has no {key!r} dict; info keys: {sorted(info)}")
    return value
