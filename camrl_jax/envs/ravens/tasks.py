"""Ravens' tasks, each a `reset(world, rng) -> Scene` with the numbers of `RAVENS.md` section 1
(objects, sizes, goals, tolerances) and its `max_steps`. Built so far: block-insertion (1.1),
place-red-in-green (1.2), towers-of-hanoi (1.3), align-box-corner (1.4), stack-block-pyramid
(1.5), palletizing-boxes (1.6), assembling-kits (1.7) and packing-boxes (1.8). A reset takes
`test` (evaluation episodes): only assembling-kits reads it (Ravens' `mode='test'`, the unseen
shapes).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from camrl_jax.envs.ravens import kit_shapes
from camrl_jax.envs.ravens.goals import NO_SYMMETRY, GoalStep, Progress
from camrl_jax.envs.ravens.world import World, quaternion_yaw, yaw_quaternion


class SceneError(RuntimeError):
    """`World.random_pose` found no room: the scene is drawn again."""


class Scene(NamedTuple):
    """What a reset built: the goal bookkeeping and, for the observation, the goal objects, the
    target poses, the zones `[(pose, size)]`, the distractors, and which objects and targets
    belong together (`groups [n_objects]`, `target_groups [n_targets]`; default: all one)."""

    progress: Progress
    objects: list
    targets: list
    zones: list
    distractors: list
    groups: tuple = ()
    target_groups: tuple = ()
    pending: list | None = None  # bodies not yet in the workspace, in spawning order

    def group(self, k: int) -> int:
        return self.groups[k] if self.groups else 0

    def target_group(self, k: int) -> int:
        return self.target_groups[k] if self.target_groups else 0


class Task(NamedTuple):
    """A task: its `reset`, Ravens' `max_steps` and what runs after every `reward()` (Ravens'
    palletizing spawns its next box there)."""

    reset: Callable[[World, np.random.Generator, bool], Scene]
    max_steps: int
    after_reward: Callable[[World, Scene, np.random.Generator], None] | None = None


SCENE_TRIES = 20  # draws of a scene before a reset gives up


def draw_scene(world: World, task: Task, rng, test: bool = False) -> Scene:
    """`task`'s scene in an emptied `world` (`test`: an evaluation episode's), drawn again (up
    to `SCENE_TRIES` times) when a body finds no free pose; then at rest."""
    for _ in range(SCENE_TRIES):
        world.reset()
        try:
            scene = task.reset(world, rng, test)
        except SceneError:
            continue
        world.settle()
        return scene
    raise RuntimeError(f"no scene fitted the workspace in {SCENE_TRIES} draws")


def _free_pose(world: World, rng, size):
    pose = world.random_pose(rng, size)
    if pose is None:
        raise SceneError(f"no free pose for a footprint of {tuple(size)}")
    return pose


# block-insertion: an L-block of two boxes, into a fixed L-shaped slot of 2 mm walls
ELL_BOXES = [((0.08, 0.03, 0.04), (0.025, 0.0, 0.0)), ((0.03, 0.08, 0.0399), (0.0, 0.025, 0.0))]
FIXTURE_WALLS = [  # (size, offset): 2 mm walls 4 cm tall outlining the slot, and its pad
    ((0.1, 0.002, 0.04), (0.025, -0.025, 0.0)),
    ((0.05, 0.002, 0.04), (0.0, 0.075, 0.0)),
    ((0.05, 0.002, 0.04), (0.05, 0.025, 0.0)),
    ((0.002, 0.105, 0.04), (-0.025, 0.025, 0.0)),
    ((0.002, 0.055, 0.04), (0.025, 0.05, 0.0)),
    ((0.002, 0.055, 0.04), (0.075, 0.0, 0.0)),
    ((0.02, 0.02, 0.001), (0.0, 0.0, -0.02)),
]


def block_insertion(world: World, rng, test: bool = False) -> Scene:
    """1.1: the L-block (0.1 kg, friction 0.3) onto the fixture's pose, yaw checked in full."""
    size = (0.1, 0.1, 0.04)
    sizes, offsets = zip(*ELL_BOXES)
    block = world.compound(sizes, offsets, _free_pose(world, rng, size), 0.1, 0.3)
    sizes, offsets = zip(*FIXTURE_WALLS)
    target = _free_pose(world, rng, size)
    world.compound(sizes, offsets, target, mass=0.0, bounds=size)
    goal = GoalStep([(block, NO_SYMMETRY)], np.ones((1, 1)), [target], False, True, "pose", [], 1.0)
    return Scene(Progress([goal]), [block], [target], [], [])


# towers-of-hanoi: three ring disks moved from rod 0 to rod 2 by the canonical 7 moves
HANOI_RODS = ((0.0, -0.12, 0.03), (0.0, 0.0, 0.03), (0.0, 0.12, 0.03))  # in the stand's frame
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


def hanoi_moves(n: int, start: int, goal: int, via: int) -> list[tuple[int, int, int]]:
    """Ravens' `solve_hanoi`: `(disk, from rod, to rod)` of the canonical solution moving
    disks `0..n` (0 the smallest) from `start` to `goal`."""
    if n == 0:
        return [(0, start, goal)]
    before, after = hanoi_moves(n - 1, start, via, goal), hanoi_moves(n - 1, via, goal, start)
    return [*before, (n, start, goal), *after]


def towers_of_hanoi(world: World, rng, test: bool = False) -> Scene:
    """1.3: a fixed stand (3 panels and 3 rods of radius 5 mm), 3 disks stacked on rod 0; 7
    goal steps, each a disk within 1 cm of its rod (yaw ignored), 1/7 each."""
    p = world.p
    stand = _free_pose(world, rng, (0.12, 0.36, 0.01))
    panels = [((0.12, 0.12, 0.01), (0.0, y, 0.0)) for _, y, _ in HANOI_RODS]
    world.compound(*zip(*panels), stand, mass=0.0)
    rod = world._call("createCollisionShape", p.GEOM_CYLINDER, radius=0.005, height=0.05)
    rods = [p.multiplyTransforms(*stand, position, (0, 0, 0, 1)) for position in HANOI_RODS]
    for pose in rods:
        world.add(rod, pose, 0.0, 0.5, (0.01, 0.01, 0.05))
    disks = [None] * len(DISK_RADII)
    for k in reversed(range(len(DISK_RADII))):  # the largest first, at the bottom
        offset = (0.0, HANOI_RODS[0][1], HANOI_RODS[0][2] + 0.015 * (1 - k))
        disks[k] = disk(world, DISK_RADII[k], p.multiplyTransforms(*stand, offset, stand[1]))
    targets = [(pose[0], (0.0, 0.0, 0.0, 1.0)) for pose in rods]
    steps = [
        GoalStep([(disks[d], 0.0)], np.ones((1, 1)), [targets[to]], False, True, "pose", [], 1 / 7)
        for d, _, to in hanoi_moves(len(disks) - 1, 0, 2, 1)
    ]
    return Scene(Progress(steps), disks, targets, [], [], (0, 0, 0), (0, 0, 0))


def align_box_corner(world: World, rng, test: bool = False) -> Scene:
    """1.4: a box of random size onto one of the 4 poses that put a corner on the marker."""
    size = (*rng.uniform(0.05, 0.15, 2), rng.uniform(0.01, 0.06))
    corner = _free_pose(world, rng, (size[0], size[1], 0.0))
    world.marker((size[0], size[1], 0.001), corner)
    box = world.box(size, _free_pose(world, rng, size), mass=0.1, friction=1.0)
    yaw = quaternion_yaw(corner[1])
    flipped = (corner[0], yaw_quaternion(yaw + math.pi))
    shift = ((size[0] - size[1]) / 2, (size[1] - size[0]) / 2, 0.0)
    p = world.p
    turned = [
        p.multiplyTransforms(*corner, shift, yaw_quaternion(turn))
        for turn in (math.pi / 2, 3 * math.pi / 2)
    ]
    targets = [corner, *turned, flipped]  # Ravens' order
    goal = GoalStep([(box, NO_SYMMETRY)], np.ones((1, 4)), targets, False, True, "pose", [], 1.0)
    return Scene(Progress([goal]), [box], targets, [], [])


# stack-block-pyramid: 6 cubes in three rows on a fixed base of three panels
PYRAMID_ROWS = (  # (targets in the base's frame, what the row is worth)
    (((0.0, -0.05, 0.03), (0.0, 0.0, 0.03), (0.0, 0.05, 0.03)), 1 / 2),
    (((0.0, -0.025, 0.08), (0.0, 0.025, 0.08)), 1 / 3),
    (((0.0, 0.0, 0.13),), 1 / 6),
)


def stack_block_pyramid(world: World, rng, test: bool = False) -> Scene:
    """1.5: the bottom row of 3 cubes, then the middle 2, then the top 1 (three goal steps of
    1/2, 1/3 and 1/6; any cube of a row on any target of that row), yaw modulo 90 deg."""
    panels = [((0.05, 0.05, 0.005), (0.0, y, 0.0)) for y in (-0.05, 0.0, 0.05)]
    base = _free_pose(world, rng, (0.05, 0.15, 0.005))
    world.compound(*zip(*panels), base, mass=0.0)
    cube = (0.04, 0.04, 0.04)
    blocks = [world.box(cube, _free_pose(world, rng, cube), 0.01, 1.0) for _ in range(6)]
    p, steps, targets, groups, target_groups = world.p, [], [], [], []
    first = 0
    for row, (offsets, worth) in enumerate(PYRAMID_ROWS):
        row_targets = [p.multiplyTransforms(*base, o, (0, 0, 0, 1)) for o in offsets]
        objs = [(b, math.pi / 2) for b in blocks[first : first + len(offsets)]]
        n = len(offsets)
        steps.append(GoalStep(objs, np.ones((n, n)), row_targets, False, True, "pose", [], worth))
        targets += row_targets
        groups, target_groups = groups + [row] * n, target_groups + [row] * n
        first += n
    return Scene(Progress(steps), blocks, targets, [], [], tuple(groups), tuple(target_groups))


# place-red-in-green: red cubes into fixed green bowls, among 10 movable distractors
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


def place_red_in_green(world: World, rng, test: bool = False) -> Scene:
    """1.2: 1-3 fixed green bowls, 1..n_bowls red 4 cm cubes (0.01 kg), each to be within 5 cm
    of any bowl (yaw ignored, 1/n_blocks each), then 10 movable distractors, each a cube (p =
    0.5) or a bowl."""
    n_bowls = int(rng.integers(1, 4))
    n_blocks = int(rng.integers(1, n_bowls + 1))
    bowls = [_free_pose(world, rng, BOWL) for _ in range(n_bowls)]
    for pose in bowls:
        bowl(world, pose, mass=0.0)
    cube = (0.04, 0.04, 0.04)
    blocks = [world.box(cube, _free_pose(world, rng, cube), 0.01, 1.0) for _ in range(n_blocks)]
    distractors = []
    for _ in range(10):
        if rng.uniform() > 0.5:
            distractors.append(world.box(cube, _free_pose(world, rng, cube), 0.01, 1.0))
        else:
            distractors.append(bowl(world, _free_pose(world, rng, BOWL), mass=0.1))
    objs = [(b, 0.0) for b in blocks]
    goal = GoalStep(objs, np.ones((n_blocks, n_bowls)), bowls, False, True, "pose", [], 1.0, 0.05)
    return Scene(Progress([goal]), blocks, bowls, [], distractors)


# assembling-kits: 5 shapes onto the silhouettes of their shape in a fixed kit board
KIT_SLOTS = ((-0.09, 0.045), (0.0, 0.045), (0.09, 0.045), (-0.045, -0.045), (0.045, -0.045))


def kit_shape(world: World, shape: int, pose) -> int:
    """Kit shape `shape` (`kit_shapes.HULLS`) as a 2 cm tall convex prism of 0.1 kg, friction
    1.0, its origin on its bottom face."""
    hull = kit_shapes.HULLS[shape]
    vertices = [(x, y, z) for z in (0.0, 0.02) for x, y in hull]
    collision = world._call("createCollisionShape", world.p.GEOM_MESH, vertices=vertices)
    extent = np.ptp(np.asarray(hull), axis=0)
    return world.add(collision, pose, 0.1, 1.0, (*extent, 0.02))


def assembling_kits(world: World, rng, test: bool = False) -> Scene:
    """1.7: a fixed kit board 0.28 x 0.20 with 5 silhouettes (random yaws) of 5 shapes drawn
    with replacement (train shapes 0-13; `test`: 14-19); each shape onto a silhouette of its
    own shape, yaw within 15 deg modulo the shape's symmetry, 1/5 each."""
    p = world.p
    kit = _free_pose(world, rng, (0.28, 0.2, 0.005))
    world.box((0.28, 0.2, 0.005), kit, mass=0.0)
    pool = kit_shapes.TEST_SHAPES if test else kit_shapes.TRAIN_SHAPES
    shapes = [int(x) for x in rng.choice(pool, 5)]
    targets = []
    for x, y in KIT_SLOTS:
        turn = yaw_quaternion(rng.uniform(0, 2 * math.pi))
        targets.append(p.multiplyTransforms(*kit, (x, y, 0.0014), turn))
        world.marker((0.06, 0.06, 0.002), targets[-1])  # the silhouette: a pose, no collision
    objects = [kit_shape(world, k, _free_pose(world, rng, (0.08, 0.08, 0.02))) for k in shapes]
    matches = np.array([[a == b for b in shapes] for a in shapes], float)
    objs = [(body, kit_shapes.SYMMETRY[k]) for body, k in zip(objects, shapes)]
    goal = GoalStep(objs, matches, targets, False, True, "pose", [], 1.0)
    return Scene(Progress([goal]), objects, targets, [], [], tuple(shapes), tuple(shapes))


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


# packing-boxes: the boxes of a k-d split of a container's inside, to be packed back into it
MIN_SIDE, GAP = 0.05, 0.01  # a side is split only while longer than 2 MIN_SIDE; GAP between


def kd_split(rng, lo, hi) -> list[tuple[np.ndarray, np.ndarray]]:
    """Ravens' `KDTree`: split the box `lo..hi` along a random axis longer than `2 MIN_SIDE`
    (uniformly among them), at a cut at least `MIN_SIDE` from either end, leaving `GAP`;
    recursively, first part first. The leaves `[(lo, hi)]`."""
    size = hi - lo
    long = size > 2 * MIN_SIDE
    if not long.any():
        return [(lo, hi)]
    axis = rng.choice(len(size), p=long / long.sum())
    cut = rng.uniform() * (size[axis] - 2 * MIN_SIDE) + lo[axis] + MIN_SIDE
    first_hi, second_lo = hi.copy(), lo.copy()
    first_hi[axis], second_lo[axis] = cut - GAP / 2, cut + GAP / 2
    return kd_split(rng, lo, first_hi) + kd_split(rng, second_lo, hi)


def packing_boxes(world: World, rng, test: bool = False) -> Scene:
    """1.8: a fixed container (x, y ~ U[0.05, 0.30], 5 cm deep, 2 mm walls); its inside split
    into boxes (5 cm tall, sides 0.03-0.10) that are moved to free poses; one zone step: the
    fraction of the boxes' points inside the container's footprint. The packed poses are the
    goal's targets (the oracle's), not observed."""
    sx, sy, sz = (*rng.uniform(0.05, 0.30, 2), 0.05)
    container = _free_pose(world, rng, (sx, sy, sz))
    walls = [
        ((sx, sy, 0.002), (0.0, 0.0, -sz / 2 + 0.001)),
        ((sx, 0.002, sz), (0.0, (sy - 0.002) / 2, 0.0)),
        ((sx, 0.002, sz), (0.0, -(sy - 0.002) / 2, 0.0)),
        ((0.002, sy, sz), ((sx - 0.002) / 2, 0.0, 0.0)),
        ((0.002, sy, sz), (-(sx - 0.002) / 2, 0.0, 0.0)),
    ]
    world.compound(*zip(*walls), container, mass=0.0, friction=0.3, bounds=(sx, sy, sz))
    leaves = kd_split(rng, np.array([0.01, 0.01, 0.0]), np.array([sx - 0.01, sy - 0.01, sz]))
    boxes, packed, p = [], [], world.p
    for lo, hi in leaves:
        size = hi - lo
        inside = (*(lo[:2] + size[:2] / 2 - np.array([sx, sy]) / 2), lo[2] + size[2] / 2 - sz / 2)
        packed.append(p.multiplyTransforms(*container, inside, (0, 0, 0, 1)))
        boxes.append(world.box(size, _free_pose(world, rng, size), 0.1, 1.0))
    zone = (container, (sx, sy))
    n = len(boxes)
    goal = GoalStep([(b, 0.0) for b in boxes], np.eye(n), packed, False, True, "zone", [zone], 1.0)
    return Scene(Progress([goal]), boxes, [], [zone], [])


TASKS: dict[str, Task] = {
    "block-insertion": Task(block_insertion, max_steps=3),
    "place-red-in-green": Task(place_red_in_green, max_steps=10),
    "towers-of-hanoi": Task(towers_of_hanoi, max_steps=14),
    "align-box-corner": Task(align_box_corner, max_steps=3),
    "stack-block-pyramid": Task(stack_block_pyramid, max_steps=12),
    "palletizing-boxes": Task(palletizing_boxes, max_steps=30, after_reward=spawn_box),
    "assembling-kits": Task(assembling_kits, max_steps=10),
    "packing-boxes": Task(packing_boxes, max_steps=20),
}
