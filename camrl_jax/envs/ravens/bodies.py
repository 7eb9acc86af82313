"""The procedural bodies of Ravens' tasks that are not boxes: the bowl (place-red-in-green), the
ring disk (towers-of-hanoi) and the kit prisms (assembling-kits), `RAVENS.md` section 3."""

from __future__ import annotations

import math

import numpy as np

from camrl_jax.envs.ravens import kit_shapes
from camrl_jax.envs.ravens.world import World

BOWL = (0.12, 0.12, 0.0)  # the footprint Ravens spawns a bowl with
BOWL_SIZE = (0.115, 0.118, 0.035)  # the bowl's bounds (Ravens' cup.obj scaled)
BOWL_WALLS = 12  # slanted wall boxes in a ring around a round floor


def bowl(world: World, pose, mass: float) -> int:
    """A bowl 0.115 m across at the top, 0.08 m at the floor, 3.5 cm tall, as one rigid body:
    a round floor and `BOWL_WALLS` wall boxes tilted outwards. Its origin is its centre at the
    table (Ravens' is 2.7 cm off the centre; with the task's 5 cm tolerance, a deviation)."""
    p = world.p
    bottom, top, height, thick = 0.040, 0.0575, BOWL_SIZE[2], 0.004
    tilt = math.atan2(top - bottom, height)
    radius = (bottom + top) / 2 + thick / 2
    side = 2 * math.pi * radius / BOWL_WALLS * 1.15
    types, extents, radii, lengths = [p.GEOM_CYLINDER], [[0, 0, 0]], [bottom], [thick]
    frames, turns = [(0, 0, thick / 2)], [(0, 0, 0, 1)]  # the floor
    for k in range(BOWL_WALLS):
        phi = 2 * math.pi * k / BOWL_WALLS
        types.append(p.GEOM_BOX)
        extents.append([thick / 2, side / 2, height / math.cos(tilt) / 2])
        radii.append(0.0), lengths.append(0.0)
        frames.append((radius * math.cos(phi), radius * math.sin(phi), height / 2))
        turns.append(p.getQuaternionFromEuler((0.0, tilt, phi)))
    shape = world._call(
        "createCollisionShapeArray",
        shapeTypes=types,
        halfExtents=extents,
        radii=radii,
        lengths=lengths,
        collisionFramePositions=frames,
        collisionFrameOrientations=turns,
    )
    return world.add(shape, pose, mass, 1.0, BOWL_SIZE)


DISK_RADII = (0.030, 0.035, 0.040)  # outer radius of disks 0, 1, 2 (inner 0.015, 1 cm thick)
DISK_INNER, DISK_SECTORS = 0.015, 8


def disk(world: World, outer: float, pose) -> int:
    """A ring disk (inner radius 0.015, 1 cm thick, 0.1 kg) as `DISK_SECTORS` chord boxes around
    the hole, the 45 deg sectors of Ravens' mesh (its hole stays open to a 5 mm rod)."""
    p, half = world.p, math.pi / DISK_SECTORS
    width = outer - DISK_INNER
    chord = 2 * outer * math.tan(half)  # covers the sector out to the outer radius
    frames, turns = [], []
    for k in range(DISK_SECTORS):
        phi = 2 * half * k
        radius = DISK_INNER + width / 2
        frames.append((radius * math.cos(phi), radius * math.sin(phi), 0.0))
        turns.append(p.getQuaternionFromEuler((0.0, 0.0, phi)))
    shape = world._call(
        "createCollisionShapeArray",
        shapeTypes=[p.GEOM_BOX] * DISK_SECTORS,
        halfExtents=[[width / 2, chord / 2, 0.005]] * DISK_SECTORS,
        collisionFramePositions=frames,
        collisionFrameOrientations=turns,
    )
    return world.add(shape, pose, 0.1, 1.0, (2 * outer, 2 * outer, 0.01))


def kit_shape(world: World, shape: int, pose) -> int:
    """Kit shape `shape` (`kit_shapes.HULLS`) as a 2 cm tall convex prism of 0.1 kg, friction
    1.0, its origin on its bottom face."""
    hull = kit_shapes.HULLS[shape]
    vertices = [(x, y, z) for z in (0.0, 0.02) for x, y in hull]
    collision = world._call("createCollisionShape", world.p.GEOM_MESH, vertices=vertices)
    extent = np.ptp(np.asarray(hull), axis=0)
    return world.add(collision, pose, 0.1, 1.0, (*extent, 0.02))
