"""The Ravens tasks whose scene moves beyond one pick-and-place: palletizing-boxes (1.6: a box
spawned after every reward), manipulating-rope (1.9: a chain dragged) and sweeping-piles (1.10:
a pile pushed with a spatula)."""

from __future__ import annotations

import math

import numpy as np

from camrl_jax.envs.ravens.goals import GoalStep, Progress
from camrl_jax.envs.ravens.scene import Scene, free_pose
from camrl_jax.envs.ravens.world import World, yaw_quaternion

# palletizing-boxes: 18 boxes, spawned one at a time, stacked onto a fixed pallet
PALLET = ((0.5, 0.25, 0.02), (0.0, 0.0, 0.0, 1.0))
PALLET_ZONE = (0.3, 0.25)  # the zone's footprint (Ravens' zone_size (0.3, 0.25, 0.25))
STACK, STACK_DIM, STACK_MARGIN = 0.19, (2, 3, 3), 0.01
SPAWN = (0.5, -0.25, 0.1)  # where the next box appears


def palletizing_boxes(world: World, rng, test: bool = False) -> Scene:
    """1.6: the full stack of 18 boxes (0.09 x 0.0567 x 0.0567, layers transposed) is built on
    the pallet and taken down from the top in a random order (each box's pose saved, the box
    put 10 m away), and that order reversed is the spawning order; one zone step (every box's
    points inside the pallet's footprint). `spawn_box` puts the next box in the workspace."""
    p = world.p
    world.box((0.3, 0.25, 0.0375), PALLET, mass=0.0)
    dims = list(STACK_DIM)
    size = [(STACK - (d - 1) * STACK_MARGIN) / d for d in dims]
    boxes, layers = [], []
    for z in range(dims[2]):
        dims[0], dims[1] = dims[1], dims[0]  # every layer transposed
        size[0], size[1] = size[1], size[0]
        layer = []
        for y in range(dims[1]):
            for x in range(dims[0]):
                position = [(k + 0.5) * s for k, s in zip((x, y, z), size)]
                position[0] += x * STACK_MARGIN - STACK / 2
                position[1] += y * STACK_MARGIN - STACK / 2
                position[2] += z * STACK_MARGIN + 0.03
                pose = p.multiplyTransforms(*PALLET, position, (0, 0, 0, 1))
                layer.append(world.box(tuple(size), pose, 0.1, 1.0))
        boxes += layer
        layers.append(layer)
    targets, order = {}, []
    for layer in reversed(layers):  # the top layer first, each in a random order
        for k in rng.permutation(len(layer)):
            body = layer[k]
            targets[body] = world.pose(body)
            position, orientation = targets[body]
            world.p.resetBasePositionAndOrientation(
                body, (position[0], position[1] - 10, position[2]), orientation,
                physicsClientId=world.client,
            )  # fmt: skip
            order.append(body)
    zone = (PALLET, PALLET_ZONE)
    objs = [(b, 0.0) for b in boxes]
    n = len(boxes)
    goal = GoalStep(objs, np.eye(n), [targets[b] for b in boxes], False, True, "zone", [zone], 1.0)
    scene = Scene(Progress([goal]), boxes, [], [zone], [], pending=order[::-1])
    spawn_box(world, scene, rng)
    return scene


def spawn_box(world: World, scene: Scene, rng) -> None:
    """Ravens' `spawn_box` (after the reset and every `reward()`): with the goal open and no
    goal box in the workspace's near half (y in [-0.5, 0]), the next box appears at `SPAWN`
    with a random yaw and settles; with none left to spawn the goal is dropped ("palletized
    boxes toppled"), which ends the episode. (Ravens always runs 480 simulation steps here; the
    world is already at rest unless a box appeared.)"""
    if not scene.progress.goals:
        return
    if not scene.pending:
        scene.progress.goals.clear()
        return
    boxes = [body for body, _ in scene.progress.goals[0].objs]
    if all(not -0.5 <= world.pose(body)[0][1] <= 0 for body in boxes):
        body = scene.pending.pop(0)
        turn = yaw_quaternion(rng.uniform(0, 2 * math.pi))
        world.p.resetBasePositionAndOrientation(body, SPAWN, turn, physicsClientId=world.client)
        world.settle()


# manipulating-rope: a chain of 20 beads laid along the open side of a 3-sided square
ROPE_BEADS, BEAD = 20, 0.005  # beads, half a bead's side
ROPE_SIDE = 2 * BEAD * ROPE_BEADS * math.sqrt(2)  # the square's side, 0.2828 m


def manipulating_rope(world: World, rng, test: bool = False) -> Scene:
    """1.9: a square marker (visual) at a random pose, open on its +y side; a rope of 20 beads
    (1 cm cubes, 0.1 kg) joined by point-to-point constraints 0.01414 m apart (maxForce 100),
    built standing and dropped (480 steps); bead i within 2 cm of target i or 19 - i along the
    open side, 1/20 each (yaw ignored)."""
    p = world.p
    square = free_pose(world, rng, (ROPE_SIDE, ROPE_SIDE, 0.0))
    world.marker((ROPE_SIDE, ROPE_SIDE, 0.001), square)
    half = ROPE_SIDE / 2
    ends = [np.asarray(p.multiplyTransforms(*square, c, (0, 0, 0, 1))[0]) for c in
            ((half, half, 0.001), (-half, half, 0.001))]  # fmt: skip
    step = (ends[1] - ends[0]) / ROPE_BEADS
    spacing = float(np.linalg.norm(step))
    position = np.asarray(free_pose(world, rng, (0.1, 0.1, 0.1))[0])
    shape = world._call("createCollisionShape", p.GEOM_BOX, halfExtents=[BEAD] * 3)
    beads, targets = [], []
    for i in range(ROPE_BEADS):
        position[2] += spacing
        beads.append(world.add(shape, (tuple(position), (0, 0, 0, 1)), 0.1, 0.5, (2 * BEAD,) * 3))
        if i:
            joint = world._call(
                "createConstraint", beads[-2], -1, beads[-1], -1, p.JOINT_POINT2POINT, (0, 0, 0),
                parentFramePosition=(0, 0, spacing), childFramePosition=(0, 0, 0),
            )  # fmt: skip
            world._call("changeConstraint", joint, maxForce=100)
        targets.append((tuple(ends[0] + (i + 0.5) * step), (0.0, 0.0, 0.0, 1.0)))
    world.step(480)
    matches = np.clip(np.eye(ROPE_BEADS) + np.eye(ROPE_BEADS)[::-1], 0, 1)
    objs = [(b, 0.0) for b in beads]
    goal = GoalStep(objs, matches, targets, False, False, "pose", [], 1.0, 0.02)
    groups = tuple(min(i, ROPE_BEADS - 1 - i) for i in range(ROPE_BEADS))  # bead i or 19 - i
    return Scene(Progress([goal]), beads, targets, [], [], groups, groups)


# sweeping-piles: 50 small cubes swept into a zone with a spatula
def sweeping_piles(world: World, rng, test: bool = False) -> Scene:
    """1.10: a 0.12 x 0.12 zone marker (visual) at a random pose, then a pile of 50 cubes of
    1 cm (1 g, friction 0.5) at x in [0.4, 0.6], y in [-0.1, 0.1]; one zone step: each cube's
    one point inside the zone."""
    zone_pose = free_pose(world, rng, (0.12, 0.12, 0.0))
    world.marker((0.12, 0.12, 0.001), zone_pose)
    cubes = []
    for _ in range(50):
        xy = (0.4 + 0.2 * rng.uniform(), -0.1 + 0.2 * rng.uniform())
        pose = ((*xy, 0.01), yaw_quaternion(rng.uniform(0, 2 * math.pi)))
        cubes.append(world.box((0.01, 0.01, 0.01), pose, mass=0.001, friction=0.5))
    zone = (zone_pose, (0.12, 0.12))
    objs = [(c, 0.0) for c in cubes]
    goal = GoalStep(objs, np.ones((50, 1)), [zone_pose], True, False, "zone", [zone], 1.0)
    return Scene(Progress([goal]), cubes, [], [zone], [])
