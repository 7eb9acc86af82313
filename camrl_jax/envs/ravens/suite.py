"""The `ravens10` suite (`TASKS=ravens10`, or a comma list of its task names) behind the
`TaskEnv` interface: one `RavensEnv` per task (its own PyBullet DIRECT client) in a gymnasium
vector env, async (a worker process per task) by default.

Task `t` is seeded with `seed + t` at construction. Episode lengths differ per task (3 to 30
steps, each task's own `max_steps`); `max_episode_steps` is the longest, 30. Inside
`evaluation()` every reset draws an evaluation scene (assembling-kits: Ravens' unseen test
shapes). `get_state` is None: a resumed run restarts its episodes (PyBullet cannot save user
constraints, the suction's and the rope's), as mutual evaluation restarts the two tasks'.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from functools import partial

import gymnasium as gym

from camrl_jax.envs.base import check_vector_strategy
from camrl_jax.envs.gym_vector import make_vector_env
from camrl_jax.envs.metaworld import MetaWorldTaskEnv
from camrl_jax.envs.ravens.env import RavensEnv
from camrl_jax.envs.ravens.tasks import TASKS
from camrl_jax.envs.registry import canonical_name, get_task_set


def make_task_env(task: str, *, seed: int) -> gym.Env:
    """Task `task`'s `RavensEnv`, its scene generator seeded with `seed`."""
    env = RavensEnv(task)
    try:
        env.reset(seed=seed)
    except BaseException:
        env.close()
        raise
    return env


class RavensTaskEnv(MetaWorldTaskEnv):
    """Continuous 5-number actions, ground-truth observations, `info['success']`; resets inside
    `evaluation()` draw evaluation scenes (module docstring)."""

    def get_state(self) -> None:
        return None

    @contextlib.contextmanager
    def evaluation(self) -> Iterator[None]:
        self.backend.set_attr("test_mode", [True] * self.num_tasks)
        try:
            yield
        finally:
            self.backend.set_attr("test_mode", [False] * self.num_tasks)


def make_ravens_env(name: str, *, seed: int, vector_strategy: str = "async") -> RavensTaskEnv:
    """Build `name` ('ravens10' or a list of its tasks); see the module docstring."""
    check_vector_strategy(vector_strategy)
    task_set = get_task_set(canonical_name(name))
    if task_set.suite != "ravens":
        raise ValueError(f"task set {name!r} belongs to suite {task_set.suite!r}, not ravens")
    env_fns = [
        partial(make_task_env, task, seed=int(seed) + t) for t, task in enumerate(task_set.tasks)
    ]
    vec = make_vector_env(env_fns, vector_strategy)
    longest = max(TASKS[task].max_steps for task in task_set.tasks)
    try:
        return RavensTaskEnv(vec, task_set.tasks, max_episode_steps=longest, seed=int(seed))
    except BaseException:
        vec.close()
        raise
