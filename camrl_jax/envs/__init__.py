"""Multi-task environments behind one interface: `make_env` builds a registered task set.

Simulator packages are imported lazily, so importing this package (e.g. for `TASK_SETS`) is cheap.
"""

from __future__ import annotations

from camrl_jax.envs.base import (
    VECTOR_STRATEGIES,
    MissingDependencyError,
    StepResult,
    TaskEnv,
    check_vector_strategy,
)
from camrl_jax.envs.registry import TASK_SETS, TaskSet, UnknownTaskSetError, get_task_set

__all__ = [
    "TASK_SETS",
    "VECTOR_STRATEGIES",
    "MissingDependencyError",
    "StepResult",
    "TaskEnv",
    "TaskSet",
    "UnknownTaskSetError",
    "get_task_set",
    "make_env",
]


def make_env(
    suite_name: str,
    *,
    seed: int,
    vector_strategy: str = "async",
    curriculum: str = "",
    tasks: slice | None = None,
) -> TaskEnv:
    """Build the registered task set `suite_name` (case-insensitive, e.g. 'mt10') as a `TaskEnv`.

    ``seed`` seeds the environments at construction (same seed -> same goals and, in sync mode,
    identical trajectories for identical actions). ``vector_strategy`` is 'async' (one worker
    process per task) or 'sync' (in-process). ``curriculum`` is MiniGrid's training curriculum
    ('mrcl' or 'none'; '' = the suite default, 'mrcl'); other suites accept only '' or 'none'.
    ``tasks`` builds only that block of the set's tasks, each exactly as in the whole set (a
    process of a multi-process run; Meta-World and Atari); ``env.all_task_names`` names the
    whole set either way.
    Raises `UnknownTaskSetError` for an unknown name, ValueError for an unknown strategy or
    curriculum, and `MissingDependencyError` when an optional simulator is not installed.
    """
    check_vector_strategy(vector_strategy)
    task_set = get_task_set(suite_name)
    if task_set.suite != "minigrid" and curriculum not in ("", "none"):
        raise ValueError(
            f"curriculum {curriculum!r} is only for minigrid9; valid choices for "
            f"{suite_name}: 'none'"
        )
    if tasks is not None and task_set.suite not in ("metaworld", "atari"):
        raise ValueError(
            f"suite {task_set.suite!r} builds all its tasks together; only metaworld and atari "
            "build a block of them (multi-process runs)"
        )
    env = _build(suite_name, task_set.suite, seed, vector_strategy, curriculum, tasks)
    env.all_task_names = task_set.tasks if tasks is not None else tuple(env.task_names)
    env.first_task_index = range(len(task_set.tasks))[tasks or slice(None)].start
    return env


def _build(suite_name, suite, seed, vector_strategy, curriculum, tasks) -> TaskEnv:
    if suite == "metaworld":
        from camrl_jax.envs.metaworld import make_metaworld_env

        return make_metaworld_env(
            suite_name, seed=seed, vector_strategy=vector_strategy, tasks=tasks
        )
    if suite == "minigrid":
        from camrl_jax.envs.minigrid import make_minigrid_env

        return make_minigrid_env(
            suite_name, seed=seed, vector_strategy=vector_strategy, curriculum=curriculum or "mrcl"
        )
    if suite == "brax":
        from camrl_jax.envs.brax import make_brax_env

        return make_brax_env(suite_name, seed=seed)
    if suite == "ravens":
        from camrl_jax.envs.ravens.suite import make_ravens_env

        return make_ravens_env(suite_name, seed=seed, vector_strategy=vector_strategy)
    if suite == "atari":
        from camrl_jax.envs.atari import make_atari_env

        return make_atari_env(suite_name, seed=seed, vector_strategy=vector_strategy, tasks=tasks)
    raise NotImplementedError(f"suite {suite!r} has no adapter yet")
