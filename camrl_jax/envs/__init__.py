"""Multi-task environments behind one interface: `make_env` builds a registered task set.

Simulator packages are imported lazily, so importing this package (e.g. for `TASK_SETS`) is cheap.
"""

from __future__ import annotations

from camrl_jax.envs.base import VECTOR_STRATEGIES, StepResult, TaskEnv, check_vector_strategy
from camrl_jax.envs.registry import TASK_SETS, TaskSet, UnknownTaskSetError, get_task_set

__all__ = [
    "TASK_SETS",
    "VECTOR_STRATEGIES",
    "StepResult",
    "TaskEnv",
    "TaskSet",
    "UnknownTaskSetError",
    "get_task_set",
    "make_env",
]


def make_env(suite_name: str, *, seed: int, vector_strategy: str = "async") -> TaskEnv:
    """Build the registered task set `suite_name` (case-insensitive, e.g. 'mt10') as a `TaskEnv`.

    ``seed`` seeds the environments at construction (same seed -> same goals and, in sync mode,
    identical trajectories for identical actions). ``vector_strategy`` is 'async' (one worker
    process per task) or 'sync' (in-process). Raises `UnknownTaskSetError` for an unknown name and
    ValueError for an unknown strategy.
    """
    check_vector_strategy(vector_strategy)
    task_set = get_task_set(suite_name)
    if task_set.suite == "metaworld":
        from camrl_jax.envs.metaworld import make_metaworld_env

        return make_metaworld_env(suite_name, seed=seed, vector_strategy=vector_strategy)
    raise NotImplementedError(f"suite {task_set.suite!r} has no adapter yet")
