"""What a Ravens task builds and how a scene is drawn: `Scene` (the goal bookkeeping and what the
observation shows), `Task` (a reset, Ravens' `max_steps`, an after-reward hook, the primitive),
`free_pose` and `draw_scene` (a scene drawn again when it does not fit the workspace)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from camrl_jax.envs.ravens.goals import Progress
from camrl_jax.envs.ravens.world import World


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
    """A task: its `reset`, Ravens' `max_steps`, what runs after every `reward()` (Ravens'
    palletizing spawns its next box there) and its primitive."""

    reset: Callable[[World, np.random.Generator, bool], Scene]
    max_steps: int
    after_reward: Callable[[World, Scene, np.random.Generator], None] | None = None
    primitive: str = "pick_place"  # or "drag" (rope), "push" (sweeping: the spatula)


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


def free_pose(world: World, rng, size):
    pose = world.random_pose(rng, size)
    if pose is None:
        raise SceneError(f"no free pose for a footprint of {tuple(size)}")
    return pose
