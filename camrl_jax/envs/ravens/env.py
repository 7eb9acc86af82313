"""One Ravens task as a gymnasium env (`RAVENS.md` 4.3-4.4): one pick-and-place per step.

An action is 5 numbers in [-1, 1]: pick `(0.5 + 0.25 a0, 0.5 a1)`, place `(0.5 + 0.25 a2,
0.5 a3)` in Ravens' workspace (x in [0.25, 0.75] m, y in [-0.5, 0.5] m) and `theta = pi a4`,
the place yaw relative to the pick. The reward is Ravens' increment (`goals.Progress.reward`);
`terminated` is Ravens' `done()`, `truncated` the task's own `max_steps`; `info['success']` is
whether the episode's total reward is above 0.99 and `info['score']` that total, what Ravens
and the paper call "success (%)". The observation is `obs.observe`'s vector.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np

from camrl_jax.envs.ravens.obs import OBS_DIM, observe
from camrl_jax.envs.ravens.tasks import TASKS, draw_scene
from camrl_jax.envs.ravens.world import BOUNDS, World

ACT_DIM = 5


def action_to_primitive(action) -> tuple[tuple[float, float], tuple[float, float], float]:
    """`(pick xy, place xy, theta)` of a 5-number action in [-1, 1] (clipped)."""
    a = np.clip(np.asarray(action, float), -1.0, 1.0)
    centre, half = BOUNDS[:2].mean(axis=1), (BOUNDS[:2, 1] - BOUNDS[:2, 0]) / 2
    pick, place = centre + half * a[0:2], centre + half * a[2:4]
    return (float(pick[0]), float(pick[1])), (float(place[0]), float(place[1])), math.pi * a[4]


def primitive_to_action(pick, place, theta: float) -> np.ndarray:
    """The action of `action_to_primitive`'s inverse, theta wrapped to (-pi, pi]."""
    centre, half = BOUNDS[:2].mean(axis=1), (BOUNDS[:2, 1] - BOUNDS[:2, 0]) / 2
    theta = math.remainder(theta, 2 * math.pi)
    a = [*((np.asarray(pick) - centre) / half), *((np.asarray(place) - centre) / half)]
    return np.array([*a, theta / math.pi], np.float32)


class RavensEnv(gym.Env):
    """Task `task` of `tasks.TASKS` (module docstring); `reset(seed=)` draws the scene."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, task: str):
        if task not in TASKS:
            raise ValueError(f"unknown Ravens task {task!r}; valid choices: {', '.join(TASKS)}")
        self.task_name, self.task = task, TASKS[task]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self.world = World()
        self.scene, self.t, self.steps_total = None, 0, 0
        self.test_mode = False  # resets draw evaluation scenes (the suite's `evaluation()`)

    def reset(self, *, seed=None, options=None):
        """`options={'test': True}` (or `test_mode`): an evaluation episode (assembling-kits'
        unseen shapes)."""
        super().reset(seed=seed)
        test = bool((options or {}).get("test", self.test_mode))
        self.scene = draw_scene(self.world, self.task, self.np_random, test)
        self.t, self.steps_total = 0, len(self.scene.progress.goals)
        return self._observe(), {"success": False, "score": 0.0}

    def step(self, action):
        pick, place, theta = action_to_primitive(action)
        if self.task.primitive == "push":  # pick and place: where the push starts and ends
            self.world.push(pick, place)
        else:
            self.world.pick_place(pick, place, theta, drag=self.task.primitive == "drag")
        reward = self.scene.progress.reward(self.world)
        if self.task.after_reward is not None:
            self.task.after_reward(self.world, self.scene, self.np_random)
        self.t += 1
        terminated = self.scene.progress.done()
        truncated = not terminated and self.t >= self.task.max_steps
        total = self.scene.progress.rewards
        info = {"success": bool(total > 0.99), "score": float(total)}
        return self._observe(), float(reward), terminated, truncated, info

    def _observe(self) -> np.ndarray:
        return observe(self.world, self.scene, self.t, self.task.max_steps, self.steps_total)

    def close(self):
        self.world.close()
