"""Ravens' goals and reward, ported rule for rule from `ravens/tasks/task.py` (`RAVENS.md` 1.0).

A task's `goals` is a list of `GoalStep`s; `Progress.reward(world)` looks only at the first:

- metric `pose`: `max_reward / len(objs)` for each object whose pose matches any of its allowed
  targets (`is_match`: xy distance < `pos_eps`, yaw difference modulo the object's symmetry <
  15 degrees; symmetry 0 ignores yaw);
- metric `zone`: `max_reward` times the fraction of the objects' points (`object_points`, a 2 cm
  grid over each object's size) inside the zones, with `z < 0.3`.

It returns the increment `progress + step_reward - rewards` (negative when an object of the
current step leaves its target); when `|max_reward - step_reward| < 0.01` the step is done:
`progress += max_reward` and it is popped (one step per call, so finished stages stay locked
in). `done` is `not goals or rewards > 0.99`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from camrl_jax.envs.ravens.world import BOUNDS, World, quaternion_yaw

POS_EPS = 0.01  # m, Ravens' default position tolerance
ROT_EPS = math.radians(15)  # Ravens' yaw tolerance
NO_SYMMETRY = 2 * math.pi  # yaw checked in full; 0 ignores yaw


class GoalStep(NamedTuple):
    """Ravens' goal tuple: `objs` `[(body, symmetry)]`, `matches [n_objs, n_targs]` 0/1,
    `targs` `[pose]`, `replace` (targets reusable; the oracle's), `rotations` (the oracle
    turns the object), `metric` ('pose' or 'zone'), `zones` `[(pose, size (2,))]` (zone only),
    `max_reward` and `pos_eps`."""

    objs: list
    matches: np.ndarray
    targs: list
    replace: bool
    rotations: bool
    metric: str
    zones: list
    max_reward: float
    pos_eps: float = POS_EPS


def is_match(pose0, pose1, symmetry: float, pos_eps: float = POS_EPS) -> bool:
    """Ravens' `Task.is_match`: xy distance (z ignored) below `pos_eps` and, for `symmetry >
    0`, the yaw difference modulo `symmetry`, folded to `[0, symmetry / 2]`, below 15 deg."""
    dist = np.linalg.norm(np.float32(pose0[0][:2]) - np.float32(pose1[0][:2]))
    diff = 0.0
    if symmetry > 0:
        diff = abs(quaternion_yaw(pose0[1]) - quaternion_yaw(pose1[1])) % symmetry
        if diff > symmetry / 2:
            diff = symmetry - diff
    return bool(dist < pos_eps and diff < ROT_EPS)


def object_points(size) -> np.ndarray:
    """Ravens' `get_object_points`: a grid at 2 cm spacing, `arange(-d/2, d/2, 0.02)` per
    axis, over the object's size; `[3, n]` in the object's frame."""
    axes = [np.arange(-d / 2, d / 2, 0.02) for d in size]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.reshape(-1) for g in grid])


def points_in_zone(world: World, body: int, zone_pose, zone_size) -> tuple[int, int]:
    """How many of `body`'s points lie in the zone (`|x| < sx/2`, `|y| < sy/2`, `z < 0.3` in
    the zone's frame), and how many it has."""
    p = world.p
    points = object_points(world.bodies[body].size)
    position, orientation = world.pose(body)
    to_zone = p.invertTransform(*zone_pose)
    pose = p.multiplyTransforms(*to_zone, position, orientation)
    rotation = np.asarray(p.getMatrixFromQuaternion(pose[1])).reshape(3, 3)
    moved = rotation @ points + np.asarray(pose[0])[:, None]
    inside = (
        (np.abs(moved[0]) < zone_size[0] / 2)
        & (np.abs(moved[1]) < zone_size[1] / 2)
        & (moved[2] < BOUNDS[2, 1])
    )
    return int(inside.sum()), points.shape[1]


@dataclass
class Progress:
    """A task episode's goal steps and Ravens' reward bookkeeping (module docstring)."""

    goals: list = field(default_factory=list)
    progress: float = 0.0
    rewards: float = 0.0  # Ravens' `_rewards`: the total so far

    def step_reward(self, world: World) -> float:
        """What the current goal step is worth now (0 without one)."""
        if not self.goals:
            return 0.0
        goal = self.goals[0]
        if goal.metric == "pose":
            reward = 0.0
            for i, (body, symmetry) in enumerate(goal.objs):
                pose = world.pose(body)
                for j, target in enumerate(goal.targs):
                    if goal.matches[i, j] and is_match(pose, target, symmetry, goal.pos_eps):
                        reward += goal.max_reward / len(goal.objs)
                        break
            return reward
        inside = total = 0
        for zone_pose, zone_size in goal.zones:
            for body, _ in goal.objs:
                n_in, n = points_in_zone(world, body, zone_pose, zone_size)
                inside, total = inside + n_in, total + n
        return goal.max_reward * inside / total

    def reward(self, world: World) -> float:
        """Ravens' `Task.reward()`: the increment, and the step popped when it is done."""
        if not self.goals:
            return 0.0
        step_reward = self.step_reward(world)
        reward = self.progress + step_reward - self.rewards
        self.rewards = self.progress + step_reward
        if abs(self.goals[0].max_reward - step_reward) < 0.01:
            self.progress += self.goals[0].max_reward
            self.goals.pop(0)
        return reward

    def done(self) -> bool:
        return not self.goals or self.rewards > 0.99
