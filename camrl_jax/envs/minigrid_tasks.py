"""The MiniGrid tasks' curricula and observation encoding, for `camrl_jax.envs.minigrid`.

`CURRICULA` lists each of the paper's nine tasks (`registry.MINIGRID9_TASKS`) with its chain of
easier variants for the 'mrcl' curriculum, and the teachers' initial return range
(`teacher_min_return`, `TEACHER_MAX_RETURN`). `encode_observation` turns MiniGrid's dict
observation into the ``[OBS_DIM]`` float32 vector the agents see: the egocentric 7x7x3 image
(object, colour, state indices) flattened row-major and divided per channel by the largest index
of `minigrid.core.constants`, then a one-hot of the direction (4).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

CURRICULA_CHOICES: tuple[str, ...] = ("mrcl", "none")

VIEW, NUM_DIRECTIONS, NUM_ACTIONS = 7, 4, 7
OBS_DIM = VIEW * VIEW * 3 + NUM_DIRECTIONS  # 151


def _chain(prefix: str, names: str) -> tuple[str, ...]:
    return tuple(f"MiniGrid-{prefix}{n}-v0" for n in names.split())


# Each task's variants, easy -> hard; the last one is the task itself. All ids exist in
# minigrid 3.2.0 (checked by the tests), so none had to be substituted.
CURRICULA: dict[str, tuple[str, ...]] = {
    "MiniGrid-DistShift2-v0": _chain("DistShift", "1 2"),
    "MiniGrid-DoorKey-16x16-v0": _chain("DoorKey-", "5x5 6x6 8x8 16x16"),
    "MiniGrid-Dynamic-Obstacles-16x16-v0": _chain("Dynamic-Obstacles-", "5x5 6x6 8x8 16x16"),
    "MiniGrid-Empty-16x16-v0": _chain("Empty-", "5x5 6x6 8x8 16x16"),
    "MiniGrid-Fetch-8x8-N3-v0": _chain("Fetch-", "5x5-N2 6x6-N2 8x8-N3"),
    "MiniGrid-KeyCorridorS6R3-v0": _chain("KeyCorridor", "S3R1 S3R2 S3R3 S4R3 S5R3 S6R3"),
    "MiniGrid-LavaCrossingS9N3-v0": _chain("LavaCrossing", "S9N1 S9N2 S9N3"),
    "MiniGrid-LavaGapS7-v0": _chain("LavaGap", "S5 S6 S7"),
    "MiniGrid-MemoryS17Random-v0": _chain("Memory", "S7 S9 S11 S13 S13Random S17Random"),
}

# Initial min/max returns of the teachers: MiniGrid pays 1 - 0.9 * steps / max_steps on success,
# so returns lie in [0, 1] (Dynamic-Obstacles: -1 on a collision, so [-1, 1]). A mean return of
# 0.5 starts as "mastered", as in the authors' MiniGrid curricula ("min": 0, "max": 0.5); the
# teacher raises the max to the best mean return it sees.
TEACHER_MAX_RETURN = 0.5


def teacher_min_return(task: str) -> float:
    """The initial min return of task ``task``'s teacher: -1 for Dynamic-Obstacles, else 0."""
    return -1.0 if task.startswith("MiniGrid-Dynamic-Obstacles") else 0.0


# Per-feature scale of the flattened image: 1 / largest index of (object, colour, state).
_IMAGE_SCALE = np.tile(
    1.0
    / np.array(
        [max(OBJECT_TO_IDX.values()), max(COLOR_TO_IDX.values()), max(STATE_TO_IDX.values())],
        np.float32,
    ),
    VIEW * VIEW,
).astype(np.float32)


def encode_observation(obs: dict[str, Any]) -> np.ndarray:
    """MiniGrid's dict observation -> ``[151]`` float32: scaled image (147), one-hot direction."""
    out = np.zeros(OBS_DIM, np.float32)
    np.multiply(obs["image"].reshape(-1), _IMAGE_SCALE, out=out[: OBS_DIM - NUM_DIRECTIONS])
    out[OBS_DIM - NUM_DIRECTIONS + int(obs["direction"])] = 1.0
    return out
