"""The ground-truth observation of every Ravens task: one fixed-length vector (`RAVENS.md` 4.2,
the "rows" layout), `ROWS x FEATURES + 4 = 732` numbers.

Chosen over Ravens' own `info_to_gt_obs` layout (about 153 numbers, poses in body-id order)
because it says what each row is: which objects the goal moves, where their targets are, which
are zones or distractors and which objects and targets belong together, so identity does not
hang on the order bodies were created in, and every task's vector means the same per position.
The price is a wider first layer (732 inputs against about 153).

A row, in a fixed order (goal objects, targets, zones, distractors, then zero padding):
`valid, is_goal_object, is_distractor, is_target, is_zone, x, y, z, sin yaw, cos yaw, size x,
y, z, group` with `x = (x - 0.5) / 0.25`, `y / 0.5`, `z / 0.15` (the workspace in [-1, 1]),
sizes in decimetres and `group` the index that pairs objects with the targets they may take.
The 4 global numbers: Ravens' cumulative reward so far, `t / max_steps`, the goal step's index
over the number of steps, and the fraction of the palletizing boxes spawned so far (0
elsewhere); a box not yet spawned has an all-zero row.
"""

from __future__ import annotations

import math

import numpy as np

from camrl_jax.envs.ravens.world import World, quaternion_yaw

ROWS = 52  # the most rows a task needs (sweeping-piles: 50 blocks and a zone)
FEATURES = 14
GLOBALS = 4
OBS_DIM = ROWS * FEATURES + GLOBALS


def row(pose, size, kind: str, group: int) -> np.ndarray:
    """One row (module docstring); `kind` is 'object', 'target', 'zone' or 'distractor'."""
    (x, y, z), yaw = pose[0], quaternion_yaw(pose[1])
    flags = [kind == k for k in ("object", "distractor", "target", "zone")]
    position = [(x - 0.5) / 0.25, y / 0.5, z / 0.15]
    shape = np.asarray(size, float) * 10
    return np.array([1.0, *flags, *position, math.sin(yaw), math.cos(yaw), *shape, group])


def observe(world: World, scene, t: int, max_steps: int, steps_total: int) -> np.ndarray:
    """`[OBS_DIM]` float32 of `scene` (a `tasks.Scene`) at step `t`; `steps_total`: the number
    of goal steps the task started with."""
    rows, size_of, waiting = [], {}, set(scene.pending or ())
    for k, body in enumerate(scene.objects):
        size = world.bodies[body].size
        size_of.setdefault(scene.group(k), size)  # a target has its group's objects' size
        if body in waiting:  # not yet in the workspace (palletizing): an invalid row
            rows.append(np.zeros(FEATURES))
            continue
        rows.append(row(world.pose(body), size, "object", scene.group(k)))
    for k, target in enumerate(scene.targets):
        group = scene.target_group(k)
        rows.append(row(target, size_of.get(group, np.zeros(3)), "target", group))
    for pose, size in scene.zones:
        rows.append(row(pose, (*size, 0.0), "zone", 0))
    for body in scene.distractors:
        rows.append(row(world.pose(body), world.bodies[body].size, "distractor", 0))
    if len(rows) > ROWS:
        raise ValueError(f"{len(rows)} rows, more than the {ROWS} of the observation")
    table = np.zeros((ROWS, FEATURES))
    table[: len(rows)] = rows
    progress = scene.progress
    step = steps_total - len(progress.goals)
    spawned = 1 - len(waiting) / len(scene.objects) if scene.pending is not None else 0.0
    globals_ = [progress.rewards, t / max_steps, step / max(steps_total, 1), spawned]
    return np.concatenate([table.reshape(-1), globals_]).astype(np.float32)
