"""Meta-World (v3 tasks, 3.x gymnasium API) behind the `TaskEnv` interface.

One gymnasium vector env holds one Meta-World env per task, with SAME_STEP autoreset: on an
episode end the vector env returns the reset observation and puts the true final observation and
info into ``info['final_obs']`` / ``info['final_info']`` (masks ``_final_obs`` / ``_final_info``);
the plumbing is `camrl_jax.envs.gym_vector.GymVectorTaskEnv`, shared with the Atari adapter.
MT10/MT50 are built env by env as ``gym.make_vec('Meta-World/MT10' | 'Meta-World/MT50')`` builds
them (metaworld's ``make_mt_envs``: same goals, same seeds); subsets like
``Meta-World/custom-mt-envs`` but with per-task seed ``seed + idx`` (upstream drops seed 0).
Each env is wrapped in a `camrl_jax.envs.snapshot.SnapshotWrapper`, so `get_state` /
`set_state` save and restore them exactly, in sync and async mode.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache, partial
from typing import Any

import gymnasium as gym
import metaworld
import numpy as np

from camrl_jax.envs import snapshot
from camrl_jax.envs.base import check_vector_strategy
from camrl_jax.envs.gym_vector import GymVectorTaskEnv, make_vector_env
from camrl_jax.envs.registry import TASK_SETS, canonical_name, get_task_set

_BENCHMARKS = {"mt10": "MT10", "mt50": "MT50"}  # metaworld's benchmark classes


@lru_cache(maxsize=4)
def _benchmark(name: str, seed: int):
    """metaworld's MT10 / MT50 benchmark of `seed`, built once per process (drawing its goals
    builds every environment: 21 s and 101 s measured on a loaded 2-core machine)."""
    return getattr(metaworld, _BENCHMARKS[name])(seed=seed)


def _env_fns(name: str, seed: int) -> list[Callable[[], gym.Env]]:
    """One constructor per task of registered task set `name`, unwrapped.

    MT10/MT50: as metaworld's ``make_mt_envs('MT10' | 'MT50', seed=seed)`` (what
    ``gym.make_vec('Meta-World/MT10', seed=seed)`` runs): the benchmark's goals drawn with
    ``seed``, every env seeded with ``seed``. The registered subsets (mt1, mt3):
    ``make_mt_envs(task, seed=seed + idx)``. A task list: every task with its MT50 goals (the
    benchmark drawn with ``seed``), seeded with ``seed``.
    """
    if name in _BENCHMARKS:
        benchmark = _benchmark(name, seed)
        classes = benchmark.train_classes
        return [
            partial(
                metaworld._init_each_env,
                env_cls=env_cls,
                tasks=[task for task in benchmark.train_tasks if task.env_name == env_name],
                seed=seed,
                env_id=env_id,
                num_tasks=len(classes),
                use_one_hot=False,
            )
            for env_id, (env_name, env_cls) in enumerate(classes.items())
        ]
    if name not in TASK_SETS:  # a task list: each task with its MT50 goals
        benchmark, tasks = _benchmark("mt50", seed), get_task_set(name).tasks
        return [
            partial(
                metaworld._init_each_env,
                env_cls=benchmark.train_classes[task],
                tasks=[t for t in benchmark.train_tasks if t.env_name == task],
                seed=seed,
                env_id=env_id,
                num_tasks=len(tasks),
                use_one_hot=False,
            )
            for env_id, task in enumerate(tasks)
        ]
    tasks = TASK_SETS[name].tasks
    return [
        partial(metaworld.make_mt_envs, task, num_tasks=len(tasks), env_id=idx, seed=seed + idx)
        for idx, task in enumerate(tasks)
    ]


def _build_vector_env(
    name: str, seed: int, vector_strategy: str, tasks: slice = slice(None)
) -> gym.vector.VectorEnv:
    """The vector env (SAME_STEP autoreset) of the block `tasks` of registered task set `name`,
    each env wrapped for snapshots; an async one sends observations through pipes (no shared
    memory)."""
    env_fns = [snapshot.wrap_env_fn(fn) for fn in _env_fns(name, seed)[tasks]]
    return make_vector_env(env_fns, vector_strategy, shared_memory=False)


def make_metaworld_env(
    name: str, *, seed: int, vector_strategy: str = "async", tasks: slice | None = None
) -> MetaWorldTaskEnv:
    """Build registered Meta-World task set `name` (e.g. 'mt10'), seeded at construction; only
    its block `tasks` if given (each env as in the whole set).

    Meta-World ignores ``reset(seed=)``: goals and env RNGs are seeded here, so a run with the
    same seed and actions is exactly reproducible. ``vector_strategy`` is 'async' (one
    subprocess per task) or 'sync' (in-process).
    """
    check_vector_strategy(vector_strategy)
    key = canonical_name(name)
    task_set = get_task_set(key)
    if task_set.suite != "metaworld":
        raise ValueError(f"task set {name!r} belongs to suite {task_set.suite!r}, not metaworld")
    tasks = slice(None) if tasks is None else tasks
    vec = _build_vector_env(key, int(seed), vector_strategy, tasks)
    try:
        horizons = set(vec.get_attr("max_path_length"))
        if len(horizons) != 1:
            raise RuntimeError(f"tasks of {name!r} have different horizons {sorted(horizons)}")
        return MetaWorldTaskEnv(
            vec, task_set.tasks[tasks], max_episode_steps=horizons.pop(), seed=int(seed)
        )
    except BaseException:
        vec.close()
        raise


def _float32(x: Any) -> np.ndarray:
    """A float32 copy: never a view of a vector env's (shared-memory) buffer."""
    return np.array(x, dtype=np.float32)


class MetaWorldTaskEnv(GymVectorTaskEnv):
    """A `GymVectorTaskEnv` of continuous Box-action envs whose step info carries ``'success'``.

    Built by `make_metaworld_env`; any Sync/AsyncVectorEnv (SAME_STEP autoreset) of Box spaces
    with that info key works (tests use small fakes). Observations are float32 ``[obs_dim]``,
    actions float32 ``[act_dim]``. `get_state` / `set_state` need the envs of
    `make_metaworld_env` (`GymVectorTaskEnv.get_state`; None for fakes).
    """

    discrete = False

    def __init__(
        self,
        vec: gym.vector.VectorEnv,
        task_names: tuple[str, ...],
        *,
        max_episode_steps: int,
        seed: int | None = None,
    ):
        super().__init__(vec, task_names, max_episode_steps=max_episode_steps, seed=seed)
        self.act_dim = int(np.prod(vec.single_action_space.shape))
        self.action_low = _float32(vec.single_action_space.low).reshape(self.act_dim)
        self.action_high = _float32(vec.single_action_space.high).reshape(self.act_dim)

    def _batch_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as float32 [T, act_dim]; ValueError on another shape."""
        actions = _float32(actions)
        if actions.shape != (self.num_tasks, self.act_dim):
            raise ValueError(f"actions must be [{self.num_tasks}, {self.act_dim}]: {actions.shape}")
        return actions

    def _one_action(self, action: Any) -> np.ndarray:
        """``action`` as float32 [act_dim]; ValueError on another shape."""
        action = _float32(action)
        if action.shape != (self.act_dim,):
            raise ValueError(f"action must be [{self.act_dim}], got shape {action.shape}")
        return action

    def path_lengths(self) -> np.ndarray:
        """Steps taken in each task's current episode, as the envs report it, [T] int."""
        self._check_open()
        return np.asarray(self.vector_env.get_attr("curr_path_length"), dtype=np.int64)
