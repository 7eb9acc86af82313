"""The MuJoCo part of an env snapshot (`camrl_jax.envs.snapshot`): what it saves, how it restores.

An env's MjModel and MjData (~21 MB each) never go into the pickle: `mujoco_objects` finds them
(and the renderer) on the unwrapped env by attribute name, so that the snapshot refers to them by
name and `restore` takes over the live env's own. What changes in them is saved beside
(`save_simulation`): the MjData's integration state (``mj_getState(..., mjSTATE_INTEGRATION)``:
time, qpos, qvel, act, warm start, controls, applied forces, mocap poses, ...) and the model
fields Meta-World moves on reset (`MODEL_FIELDS`). `write_simulation` writes both into the live
objects and runs ``mj_forward`` for the derived quantities, writing back the few
(`DATA_FIELDS`) that it only reproduces up to the solver's tolerance. `field_ranges` lists the
memory of every MuJoCo array field, where a numpy view in the env may point.
"""

from __future__ import annotations

import sys
from typing import Any

import gymnasium as gym
import numpy as np

MODEL_FIELDS: tuple[str, ...] = (
    "body_pos",
    "body_quat",
    "site_pos",
    "site_quat",
    "geom_pos",
    "geom_quat",
    "eq_data",
)
"""MjModel fields saved with a snapshot: those Meta-World writes (``model.body(..).pos``,
``model.site(..).pos``, ``body_pos``, ``eq_data``), and their orientations. The tests check that
every other model field of a restored env equals the source env's."""

DATA_FIELDS: tuple[str, ...] = (
    "qacc",
    "qfrc_constraint",
    "efc_force",
    "cacc",
    "cfrc_int",
    "cfrc_ext",
    "qH",
    "qHDiagInv",
)
"""MjData results that ``mj_forward`` recomputes only up to the solver's tolerance from the
integration state (it starts from, and then overwrites, the warm start): saved and written back
after it, so that the restored MjData equals the source's in every float field."""


def mujoco_objects(env: gym.Env) -> dict[str, Any]:
    """The unwrapped env's MjModel / MjData / MujocoRenderer attributes, by attribute name."""
    heavy = heavy_types()
    if not heavy:
        return {}
    attrs = vars(env.unwrapped)
    return {k: v for k, v in attrs.items() if isinstance(v, heavy)}


def heavy_types() -> tuple[type, ...]:
    """The MuJoCo types never pickled; none before MuJoCo is imported (no such objects then)."""
    mujoco = sys.modules.get("mujoco")
    rendering = sys.modules.get("gymnasium.envs.mujoco.mujoco_rendering")
    types = () if mujoco is None else (mujoco.MjModel, mujoco.MjData)
    return types + (() if rendering is None else (rendering.MujocoRenderer,))


def model_and_data(objects: dict[str, Any]) -> tuple[Any, Any]:
    """The one MjModel and one MjData among ``objects`` (None, None if there are none)."""
    mujoco = sys.modules.get("mujoco")
    if mujoco is None:
        return None, None
    models = [v for v in objects.values() if isinstance(v, mujoco.MjModel)]
    datas = [v for v in objects.values() if isinstance(v, mujoco.MjData)]
    if not models and not datas:
        return None, None
    if len(models) != 1 or len(datas) != 1:
        raise TypeError(f"need one MjModel and one MjData, got {len(models)} and {len(datas)}")
    return models[0], datas[0]


def field_ranges(objects: dict[str, Any]) -> list[tuple[int, int, str, str, np.ndarray]]:
    """(start address, end address, owner, field, array) of every array field of the MjModel
    and MjData in ``objects``: where a foreign-memory view may point."""
    import mujoco

    ranges = []
    for owner, obj in objects.items():
        if not isinstance(obj, (mujoco.MjModel, mujoco.MjData)):
            continue
        for name in dir(obj):
            if name.startswith("_"):
                continue
            value = getattr(obj, name, None)
            if isinstance(value, np.ndarray) and value.size and value.flags.c_contiguous:
                start = value.__array_interface__["data"][0]
                ranges.append((start, start + value.nbytes, owner, name, value))
    return ranges


def save_simulation(objects: dict[str, Any]) -> dict[str, Any]:
    """What a snapshot saves of the MjModel and MjData among ``objects``: the integration state
    and `MODEL_FIELDS` / `DATA_FIELDS` copies; {} without MuJoCo objects."""
    model, data = model_and_data(objects)
    if model is None:
        return {}
    import mujoco

    integration = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, integration), np.float64)
    mujoco.mj_getState(model, data, state, integration)
    return {
        "integration": state,
        "model": {name: np.array(getattr(model, name)) for name in MODEL_FIELDS},
        "data": {name: np.array(getattr(data, name)) for name in DATA_FIELDS},
    }


def check_simulation(model: Any, sim: dict) -> str | None:
    """Why the snapshot's model fields and MuJoCo state ``sim`` do not fit ``model``; None if
    they fit."""
    import mujoco

    integration = mujoco.mjtState.mjSTATE_INTEGRATION
    state = sim.get("integration")
    size = mujoco.mj_stateSize(model, integration)
    if not isinstance(state, np.ndarray) or state.shape != (size,):
        return f"env snapshot's MuJoCo state is not the model's {size} numbers"
    fields = sim.get("model", {})
    for name in MODEL_FIELDS:
        live = getattr(model, name)
        if name not in fields or fields[name].shape != live.shape:
            return f"env snapshot's model.{name} does not fit the live model"
    return None


def write_simulation(model: Any, data: Any, sim: dict) -> None:
    """Write the snapshot's model fields and integration state, ``mj_forward`` (positions,
    contacts, sensors: bitwise the source's), then the state again (``mj_forward`` moved the
    warm start) and the saved `DATA_FIELDS` (where their sizes fit, as they do when the
    contacts are the same)."""
    import mujoco

    integration = mujoco.mjtState.mjSTATE_INTEGRATION
    for name in MODEL_FIELDS:
        getattr(model, name)[...] = sim["model"][name]
    mujoco.mj_setState(model, data, sim["integration"], integration)
    mujoco.mj_forward(model, data)
    mujoco.mj_setState(model, data, sim["integration"], integration)
    for name, value in sim.get("data", {}).items():
        live = getattr(data, name)
        if live.shape == value.shape:
            live[...] = value
