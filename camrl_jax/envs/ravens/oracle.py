"""Ravens' oracle (`_discrete_oracle`, `RAVENS.md` 1.0), on ground truth instead of a rendered
heightmap and mask:

1. the current goal step; without `replace`, the (object, target) pairs already matched are
   struck out;
2. each object's nearest allowed target (3-D distance); objects farthest from theirs first,
   those at distance 0 (matched, or without a target) left out;
3. the first of them with a visible top surface; the pick point uniform over it
   (`World.surface_point`: rays, as "uniform over its mask pixels");
4. the place that lands the object on the target: yaw `theta = target yaw - object yaw`
   (folded into `(-s/2, s/2]` for an object of symmetry `s > 0`, which `is_match` allows; 0
   without `rotations`) and `place = target - R(theta) (object - pick)`;
5. no visible object: None (Ravens then clears the goals and the episode ends).
"""

from __future__ import annotations

import math

import numpy as np

from camrl_jax.envs.ravens.env import primitive_to_action
from camrl_jax.envs.ravens.goals import is_match
from camrl_jax.envs.ravens.world import World, quaternion_yaw


def oracle_action(world: World, scene, rng: np.random.Generator) -> np.ndarray | None:
    """The oracle's 5-number action for `scene` now (module docstring), or None."""
    if not scene.progress.goals:
        return None
    step = scene.progress.goals[0]
    matches = np.array(step.matches, float)
    poses = [world.pose(body) for body, _ in step.objs]
    if not step.replace:
        for i, (_, symmetry) in enumerate(step.objs):
            for j in np.flatnonzero(matches[i]):
                if is_match(poses[i], step.targs[j], symmetry, step.pos_eps):
                    matches[i, :], matches[:, j] = 0, 0
    nearest = []  # (distance, object, target)
    for i, pose in enumerate(poses):
        allowed = np.flatnonzero(matches[i])
        if len(allowed):
            dists = [np.linalg.norm(np.subtract(step.targs[j][0], pose[0])) for j in allowed]
            k = int(np.argmin(dists))
            nearest.append((dists[k], i, int(allowed[k])))
    for _, i, j in sorted((n for n in nearest if n[0] > 0), key=lambda n: -n[0]):
        body, symmetry = step.objs[i]
        pick = world.surface_point(body, rng)
        if pick is None:
            continue
        target, (position, orientation) = step.targs[j], poses[i]
        theta = quaternion_yaw(target[1]) - quaternion_yaw(orientation) if step.rotations else 0.0
        if symmetry > 0:  # (0: the pose metric ignores yaw, a zone still needs the turn)
            theta = math.remainder(theta, symmetry)
        offset = np.subtract(position[:2], pick[:2])  # object - pick, in the world
        c, s = math.cos(theta), math.sin(theta)
        place = np.asarray(target[0][:2]) - (
            c * offset[0] - s * offset[1],
            s * offset[0] + c * offset[1],
        )
        return primitive_to_action(pick[:2], place, theta)
    return None
