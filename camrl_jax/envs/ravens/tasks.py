"""Ravens' ten tasks (`TASKS`, in the paper's order), each a `reset(world, rng, test) -> Scene`
with the numbers of `RAVENS.md` section 1 (objects, sizes, goals, tolerances) and its
`max_steps`. Here the rigid pick-and-place ones: block-insertion (1.1), place-red-in-green
(1.2), towers-of-hanoi (1.3), align-box-corner (1.4), stack-block-pyramid (1.5),
assembling-kits (1.7) and packing-boxes (1.8); `camrl_jax.envs.ravens.piles` holds the other
three. `test` marks an evaluation episode: only assembling-kits reads it (Ravens'
`mode='test'`, the unseen shapes).
"""

from __future__ import annotations

import math

import numpy as np

from camrl_jax.envs.ravens import kit_shapes
from camrl_jax.envs.ravens.bodies import BOWL, DISK_RADII, bowl, disk, kit_shape
from camrl_jax.envs.ravens.goals import NO_SYMMETRY, GoalStep, Progress
from camrl_jax.envs.ravens.piles import (
    manipulating_rope,
    palletizing_boxes,
    spawn_box,
    sweeping_piles,
)
from camrl_jax.envs.ravens.scene import Scene, SceneError, Task, draw_scene, free_pose
from camrl_jax.envs.ravens.world import World, quaternion_yaw, yaw_quaternion

__all__ = ["TASKS", "Scene", "SceneError", "Task", "draw_scene"]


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
    block = world.compound(sizes, offsets, free_pose(world, rng, size), 0.1, 0.3)
    sizes, offsets = zip(*FIXTURE_WALLS)
    target = free_pose(world, rng, size)
    world.compound(sizes, offsets, target, mass=0.0, bounds=size)
    goal = GoalStep([(block, NO_SYMMETRY)], np.ones((1, 1)), [target], False, True, "pose", [], 1.0)
    return Scene(Progress([goal]), [block], [target], [], [])


# towers-of-hanoi: three ring disks moved from rod 0 to rod 2 by the canonical 7 moves
HANOI_RODS = ((0.0, -0.12, 0.03), (0.0, 0.0, 0.03), (0.0, 0.12, 0.03))  # in the stand's frame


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
    stand = free_pose(world, rng, (0.12, 0.36, 0.01))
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
    corner = free_pose(world, rng, (size[0], size[1], 0.0))
    world.marker((size[0], size[1], 0.001), corner)
    box = world.box(size, free_pose(world, rng, size), mass=0.1, friction=1.0)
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
    base = free_pose(world, rng, (0.05, 0.15, 0.005))
    world.compound(*zip(*panels), base, mass=0.0)
    cube = (0.04, 0.04, 0.04)
    blocks = [world.box(cube, free_pose(world, rng, cube), 0.01, 1.0) for _ in range(6)]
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
def place_red_in_green(world: World, rng, test: bool = False) -> Scene:
    """1.2: 1-3 fixed green bowls, 1..n_bowls red 4 cm cubes (0.01 kg), each to be within 5 cm
    of any bowl (yaw ignored, 1/n_blocks each), then 10 movable distractors, each a cube (p =
    0.5) or a bowl."""
    n_bowls = int(rng.integers(1, 4))
    n_blocks = int(rng.integers(1, n_bowls + 1))
    bowls = [free_pose(world, rng, BOWL) for _ in range(n_bowls)]
    for pose in bowls:
        bowl(world, pose, mass=0.0)
    cube = (0.04, 0.04, 0.04)
    blocks = [world.box(cube, free_pose(world, rng, cube), 0.01, 1.0) for _ in range(n_blocks)]
    distractors = []
    for _ in range(10):
        if rng.uniform() > 0.5:
            distractors.append(world.box(cube, free_pose(world, rng, cube), 0.01, 1.0))
        else:
            distractors.append(bowl(world, free_pose(world, rng, BOWL), mass=0.1))
    objs = [(b, 0.0) for b in blocks]
    goal = GoalStep(objs, np.ones((n_blocks, n_bowls)), bowls, False, True, "pose", [], 1.0, 0.05)
    return Scene(Progress([goal]), blocks, bowls, [], distractors)


# assembling-kits: 5 shapes onto the silhouettes of their shape in a fixed kit board
KIT_SLOTS = ((-0.09, 0.045), (0.0, 0.045), (0.09, 0.045), (-0.045, -0.045), (0.045, -0.045))


def assembling_kits(world: World, rng, test: bool = False) -> Scene:
    """1.7: a fixed kit board 0.28 x 0.20 with 5 silhouettes (random yaws) of 5 shapes drawn
    with replacement (train shapes 0-13; `test`: 14-19); each shape onto a silhouette of its
    own shape, yaw within 15 deg modulo the shape's symmetry, 1/5 each."""
    p = world.p
    kit = free_pose(world, rng, (0.28, 0.2, 0.005))
    world.box((0.28, 0.2, 0.005), kit, mass=0.0)
    pool = kit_shapes.TEST_SHAPES if test else kit_shapes.TRAIN_SHAPES
    shapes = [int(x) for x in rng.choice(pool, 5)]
    targets = []
    for x, y in KIT_SLOTS:
        turn = yaw_quaternion(rng.uniform(0, 2 * math.pi))
        targets.append(p.multiplyTransforms(*kit, (x, y, 0.0014), turn))
        world.marker((0.06, 0.06, 0.002), targets[-1])  # the silhouette: a pose, no collision
    objects = [kit_shape(world, k, free_pose(world, rng, (0.08, 0.08, 0.02))) for k in shapes]
    matches = np.array([[a == b for b in shapes] for a in shapes], float)
    objs = [(body, kit_shapes.SYMMETRY[k]) for body, k in zip(objects, shapes)]
    goal = GoalStep(objs, matches, targets, False, True, "pose", [], 1.0)
    return Scene(Progress([goal]), objects, targets, [], [], tuple(shapes), tuple(shapes))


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
    container = free_pose(world, rng, (sx, sy, sz))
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
        boxes.append(world.box(size, free_pose(world, rng, size), 0.1, 1.0))
    zone = (container, (sx, sy))
    n = len(boxes)
    goal = GoalStep([(b, 0.0) for b in boxes], np.eye(n), packed, False, True, "zone", [zone], 1.0)
    return Scene(Progress([goal]), boxes, [], [zone], [])


TASKS: dict[str, Task] = {  # the paper's order
    "block-insertion": Task(block_insertion, max_steps=3),
    "place-red-in-green": Task(place_red_in_green, max_steps=10),
    "towers-of-hanoi": Task(towers_of_hanoi, max_steps=14),
    "align-box-corner": Task(align_box_corner, max_steps=3),
    "stack-block-pyramid": Task(stack_block_pyramid, max_steps=12),
    "palletizing-boxes": Task(palletizing_boxes, max_steps=30, after_reward=spawn_box),
    "assembling-kits": Task(assembling_kits, max_steps=10),
    "packing-boxes": Task(packing_boxes, max_steps=20),
    "manipulating-rope": Task(manipulating_rope, max_steps=20, primitive="drag"),
    "sweeping-piles": Task(sweeping_piles, max_steps=20, primitive="push"),
}
