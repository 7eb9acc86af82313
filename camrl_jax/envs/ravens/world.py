"""One Ravens scene in its own PyBullet DIRECT client (`../shared/RAVENS.md` sections 2 and 4.4).

`World` owns a client (every PyBullet call passes `physicsClientId`: Ravens used the global
one), the ground, the bodies a task builds and their sizes, and the floating suction cup that
replaces Ravens' UR5:

- builders: `box` (one box, fixed or movable), `compound` (boxes in one rigid body: the L-block,
  the fixture's walls), `marker` (a visual-only pose: Ravens' corner, zone and square markers
  have no collision);
- `random_pose(size)`: Ravens' `get_random_pose` without rendering: a centre at least half the
  footprint's diagonal from the workspace border and from every footprint placed so far, yaw
  uniform in [0, 2 pi), z = size_z / 2; None when 100 draws find no room;
- `pick_place(pick_xy, place_xy, theta)`: one primitive (section 4.4): a ray picks the first
  body under `pick_xy` (a movable one is held by a fixed constraint, else the step is wasted),
  lifts it, carries it above everything under its footprint at `place_xy` turned by `theta`,
  lowers it until it touches something and releases it; then `settle`. With `drag` (the
  rope) it is lifted 2 cm only and dragged there;
- `push(start_xy, end_xy)`: Ravens' spatula push (sweeping).

Poses are `(position (3,), quaternion xyzw (4,))` tuples of floats, as PyBullet returns them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from camrl_jax.envs.base import MissingDependencyError

BOUNDS = np.array([[0.25, 0.75], [-0.5, 0.5], [0.0, 0.3]])  # Ravens' task.bounds, metres
HZ = 240  # simulation steps per second (Ravens' default; its demos ran at 480)
SETTLE_SPEED = 5e-3  # m/s: a body slower than this is at rest (Ravens' `is_static`)
SETTLE_STEPS = 480  # at most this many steps to come to rest
SUCTION_FORCE = 50.0  # N, the constraint's maxForce (Ravens' suction head)
LIFT = 0.05  # m lifted before the carry
CLEARANCE = 0.02  # m above the highest surface under the footprint before lowering
LOWER_STEP = 0.002  # m per simulation step while lowering
MAX_LOWER_STEPS = 400
DRAG_LIFT, DRAG_SPEED = 0.02, 0.3  # the rope's primitive: m lifted, m/s
SPATULA_HALF = (0.0025, 0.025, 0.055)  # the blade: thickness along the push, width, height
PUSH_BEHIND, PUSH_SHORT = 0.02, 0.05  # m: the push starts behind its start, ends short of its end
PUSH_SPEED, PUSH_FORCE = 0.2, 500.0  # m/s; N, the blade's constraint


def pybullet():
    """The `pybullet` module, or `MissingDependencyError` naming the package."""
    try:
        import pybullet as p
    except ImportError as e:  # pragma: no cover - pybullet is a default dependency
        raise MissingDependencyError(
            "TASKS=ravens10 needs pybullet (pip install pybullet==3.2.7)"
        ) from e
    return p


class Body(NamedTuple):
    """A built body: PyBullet id, its bounding size `(3,)` (Ravens' visual box size, what the
    zone metric's points and the observation use), whether it can move and whether it collides
    (markers do not)."""

    id: int
    size: np.ndarray
    movable: bool
    solid: bool = True


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The xyzw quaternion of a rotation by `yaw` about z."""
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def quaternion_yaw(q) -> float:
    """The z angle of xyzw quaternion `q` in Ravens' XYZ Euler convention."""
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class World:
    """One scene (module docstring). `reset()` empties it; a task then builds its bodies."""

    def __init__(self, hz: int = HZ):
        self.p = pybullet()
        self.client = self.p.connect(self.p.DIRECT)
        self.hz = hz
        self.bodies: dict[int, Body] = {}
        self.reset()

    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(physicsClientId=self.client)
            self.client = None

    def _call(self, name: str, *args, **kwargs):
        return getattr(self.p, name)(*args, **kwargs, physicsClientId=self.client)

    def reset(self) -> None:
        """An empty world: gravity, the time step and the ground (its top at z = -0.001)."""
        self._call("resetSimulation")
        self._call("setGravity", 0, 0, -9.8)
        self._call("setTimeStep", 1.0 / self.hz)
        ground = self._call("createCollisionShape", self.p.GEOM_BOX, halfExtents=[100, 100, 5])
        self.ground = self._call(
            "createMultiBody", 0, ground, basePosition=[0, 0, -5.001], baseOrientation=[0, 0, 0, 1]
        )
        self.bodies, self.footprints = {}, []
        self._held = None

    # --- builders ---------------------------------------------------------------------------
    def box(self, size, pose, mass: float = 0.1, friction: float = 0.5) -> int:
        """A box of `size (3,)` at `pose`; `mass = 0`: fixed."""
        return self.compound([size], [(0.0, 0.0, 0.0)], pose, mass, friction, size)

    def compound(self, sizes, offsets, pose, mass=0.1, friction=0.5, bounds=None) -> int:
        """Boxes of `sizes [n, 3]` at `offsets [n, 3]` in one rigid body at `pose`; `bounds`:
        the size it is known by (default: the boxes' bounding box)."""
        halves = [list(np.asarray(s, float) / 2) for s in sizes]
        shape = self._call(
            "createCollisionShapeArray",
            shapeTypes=[self.p.GEOM_BOX] * len(sizes),
            halfExtents=halves,
            collisionFramePositions=[list(map(float, o)) for o in offsets],
        )
        if bounds is None:
            lo = np.min([np.asarray(o) - np.asarray(s) / 2 for o, s in zip(offsets, sizes)], 0)
            hi = np.max([np.asarray(o) + np.asarray(s) / 2 for o, s in zip(offsets, sizes)], 0)
            bounds = hi - lo
        return self.add(shape, pose, mass, friction, bounds)

    def add(self, shape: int, pose, mass: float, friction: float, bounds) -> int:
        """A body of collision shape `shape` at `pose`, known by the size `bounds`."""
        position, orientation = list(pose[0]), list(pose[1])
        body = self._call(
            "createMultiBody", mass, shape, basePosition=position, baseOrientation=orientation
        )
        self._call("changeDynamics", body, -1, lateralFriction=friction)
        self.bodies[body] = Body(body, np.asarray(bounds, float), mass > 0)
        return body

    def marker(self, size, pose) -> int:
        """A visual-only body (no collision): a pose and a size, what Ravens' markers are."""
        body = self._call(
            "createMultiBody", 0, -1, basePosition=list(pose[0]), baseOrientation=list(pose[1])
        )
        self.bodies[body] = Body(body, np.asarray(size, float), False, solid=False)
        return body

    def pose(self, body: int):
        """`(position, quaternion)` of `body`."""
        return self._call("getBasePositionAndOrientation", body)

    def random_pose(self, rng: np.random.Generator, size, tries: int = 100):
        """A free pose for a footprint of `size` (module docstring), or None; the footprint
        counts as taken from then on."""
        radius = math.hypot(size[0], size[1]) / 2
        lo, hi = BOUNDS[:2, 0] + radius, BOUNDS[:2, 1] - radius
        for _ in range(tries):
            xy = rng.uniform(lo, hi)
            if all(math.dist(xy, c) >= radius + r for c, r in self.footprints):
                self.footprints.append((tuple(xy), radius))
                yaw = rng.uniform(0, 2 * math.pi)
                return (float(xy[0]), float(xy[1]), float(size[2]) / 2), yaw_quaternion(yaw)
        return None

    # --- simulation -------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._call("stepSimulation")

    def settle(self, max_steps: int = SETTLE_STEPS) -> int:
        """Step until every movable body is slower than `SETTLE_SPEED` (at least one step, so a
        body released in the air has started to fall; at most `max_steps`); the steps taken."""
        movable = [b for b in self.bodies.values() if b.movable]
        for k in range(1, max_steps + 1):
            self.step()
            speeds = [np.linalg.norm(self._call("getBaseVelocity", b.id)[0]) for b in movable]
            if all(s < SETTLE_SPEED for s in speeds):
                return k
        return max_steps

    def body_under(self, x: float, y: float) -> tuple[int, np.ndarray] | None:
        """The first body a ray from (x, y, 1) straight down hits, and the hit point."""
        hit = self._call("rayTest", [x, y, 1.0], [x, y, -0.01])[0]
        if hit[0] < 0 or hit[0] == self.ground:
            return None
        return hit[0], np.asarray(hit[3])

    def surface_point(self, body: int, rng: np.random.Generator, tries: int = 200):
        """A point of `body`'s top surface seen from above inside the workspace, uniform over
        it (rejection sampling of rays inside its bounding box: the oracle's pick, which sees
        the workspace's heightmap only), or None."""
        lo, hi = (np.asarray(v) for v in self._call("getAABB", body))
        lo, hi = np.maximum(lo[:2], BOUNDS[:2, 0]), np.minimum(hi[:2], BOUNDS[:2, 1])
        if np.any(lo >= hi):
            return None
        for _ in range(tries):
            x, y = rng.uniform(lo[:2], hi[:2])
            under = self.body_under(x, y)
            if under is not None and under[0] == body:
                return under[1]
        return None

    def pick_place(self, pick_xy, place_xy, theta: float, drag: bool = False) -> bool:
        """One pick-and-place primitive (module docstring); whether something was picked.
        `drag` (the rope's primitive, Ravens' `PickPlace(height=0.02, speed=0.001)`): lifted
        `DRAG_LIFT` only and moved at `DRAG_SPEED` the whole way, so what hangs on it follows,
        instead of carried above everything."""
        under = self.body_under(*pick_xy)
        if under is None or not self.bodies[under[0]].movable:
            self.settle()
            return False
        body, point = under
        position, orientation = self.pose(body)
        inverse = self._call("invertTransform", position, orientation)
        local_point, local_orientation = self._call(
            "multiplyTransforms", inverse[0], inverse[1], list(point), [0, 0, 0, 1]
        )
        grip = self._call(
            "createConstraint",
            body,
            -1,
            -1,
            -1,
            self.p.JOINT_FIXED,
            [0, 0, 0],
            parentFramePosition=local_point,
            childFramePosition=list(point),
            parentFrameOrientation=local_orientation,
        )
        self._call("changeConstraint", grip, maxForce=SUCTION_FORCE)
        lifted = point + np.array([0.0, 0.0, DRAG_LIFT if drag else LIFT])
        self._move(grip, point, lifted, [0, 0, 0, 1], 0.25)
        turn = yaw_quaternion(theta)
        if drag:
            above = np.array([place_xy[0], place_xy[1], lifted[2]])
            self._move(grip, lifted, above, turn, DRAG_SPEED)
            return self._lower_and_release(body, grip, above, turn)
        grip_height = lifted[2] - self._bottom(body)  # of the pivot above the body's bottom
        height = self._surface_under(body, place_xy) + CLEARANCE + grip_height
        above = np.array([place_xy[0], place_xy[1], height])
        self._teleport(body, grip, above, turn, local_point, local_orientation)
        return self._lower_and_release(body, grip, above, turn)

    def _lower_and_release(self, body, grip, pivot, turn) -> bool:
        """Lower the held `body` until it touches something, release it and settle."""
        for _ in range(MAX_LOWER_STEPS):
            if self._touching(body):
                break
            pivot[2] -= LOWER_STEP
            self._drive(grip, pivot, turn)
            self.step()
        self._call("removeConstraint", grip)
        self.settle()
        return True

    def push(self, start_xy, end_xy) -> None:
        """Ravens' `push` with its spatula (a 0.05 m wide, 0.005 m thick, 0.11 m tall blade held
        by a stiff constraint): down `PUSH_BEHIND` behind `start_xy` with the blade across the
        push, along the table to `PUSH_SHORT` short of `end_xy` at `PUSH_SPEED`, then up and
        away; then `settle`."""
        start, end = np.asarray(start_xy, float), np.asarray(end_xy, float)
        direction = end - start
        length = np.linalg.norm(direction)
        if length < 1e-6:
            self.settle()
            return
        direction /= length
        begin, finish = start - PUSH_BEHIND * direction, end - PUSH_SHORT * direction
        yaw = math.atan2(direction[1], direction[0])
        turn = yaw_quaternion(yaw)
        shape = self._call("createCollisionShape", self.p.GEOM_BOX, halfExtents=SPATULA_HALF)
        height = SPATULA_HALF[2] + 0.001  # the blade's bottom just above the table
        blade = self._call(
            "createMultiBody", 0.1, shape, basePosition=[*begin, height], baseOrientation=turn
        )
        hold = self._call(
            "createConstraint", blade, -1, -1, -1, self.p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=[0, 0, 0], childFramePosition=[*begin, height],
            childFrameOrientation=turn,
        )  # fmt: skip
        self._call("changeConstraint", hold, maxForce=PUSH_FORCE)
        self._move(hold, np.array([*begin, height]), np.array([*finish, height]), turn, PUSH_SPEED)
        self._call("removeConstraint", hold)
        self._call("removeBody", blade)
        self.settle()

    def _move(self, grip, start, end, orientation, speed: float) -> None:
        """Drive the held pivot from `start` to `end` at `speed` m/s."""
        steps = max(1, int(np.linalg.norm(end - start) / speed * self.hz))
        for k in range(1, steps + 1):
            target = start + (end - start) * k / steps
            self._drive(grip, target, orientation)
            self.step()

    def _teleport(self, body, grip, pivot, orientation, local_point, local_orientation) -> None:
        """Put `body` where its grip frame is at `pivot` with `orientation` (it stops)."""
        pose = self._call(
            "multiplyTransforms",
            list(pivot),
            orientation,
            *self._call("invertTransform", local_point, local_orientation),
        )
        self._call("resetBasePositionAndOrientation", body, *pose)
        self._call("resetBaseVelocity", body, [0, 0, 0], [0, 0, 0])
        self._drive(grip, pivot, orientation)

    def _drive(self, grip, pivot, orientation) -> None:
        """Move the grip's world frame to `pivot` with `orientation`."""
        self._call(
            "changeConstraint",
            grip,
            jointChildPivot=list(map(float, pivot)),
            jointChildFrameOrientation=list(orientation),
            maxForce=SUCTION_FORCE,
        )

    def _bottom(self, body: int) -> float:
        return self._call("getAABB", body)[0][2]

    def _surface_under(self, held: int, xy) -> float:
        """The top of the highest other body whose bounding box overlaps the held body's
        footprint moved to `xy` (0: the table)."""
        lo, hi = (np.asarray(v) for v in self._call("getAABB", held))
        half = (hi - lo)[:2] / 2 * math.sqrt(2)  # any yaw
        top = 0.0
        for other, known in self.bodies.items():
            if other == held or not known.solid:
                continue
            olo, ohi = self._call("getAABB", other)
            if all(olo[i] <= xy[i] + half[i] and ohi[i] >= xy[i] - half[i] for i in (0, 1)):
                top = max(top, ohi[2])
        return top

    def _touching(self, body: int) -> bool:
        return any(c[2] != body for c in self._call("getContactPoints", bodyA=body))
