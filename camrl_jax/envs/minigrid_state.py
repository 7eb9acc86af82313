"""The checkpoint format of `MiniGridTaskEnv` (`get_state` / `set_state`): its checks and parts.

A state is a JSON-serialisable dict of ``format`` (`STATE_FORMAT`), what must match on restore
(``task_names``, ``curriculum``, ``seed``, ``variants``) and the adapter's own state (the keys
of `STATE_KEYS`; see `MiniGridTaskEnv.get_state`). `check_state` checks a state against a live
env and decodes its variant sampler; `restore_teachers` and `restore_envs` build the teachers
and gym envs of a state without touching the live ones, so that a state that does not fit
raises ValueError before anything changes.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import gymnasium as gym
import numpy as np

from camrl_jax.envs import snapshot
from camrl_jax.envs.mrcl import MasteringRateTeacher

STATE_FORMAT = "camrl_jax.minigrid/1"  # the "format" entry of `MiniGridTaskEnv.get_state`
STATE_KEYS = (
    "task_names",
    "curriculum",
    "seed",
    "variants",
    "rng",
    "seeded",
    "variant",
    "return",
    "ready",
    "eval_episode",
    "teachers",
    "envs",
)


def snapshot_envs(envs: list[list[gym.Env]]) -> list[list[str]]:
    """[T][V] `snapshot.snapshot` blobs (base64) of every variant's gym env."""
    return [[snapshot.encode(snapshot.snapshot(env)) for env in row] for row in envs]


def check_state(
    state: Any, identity: dict[str, Any], shape: list[int], num_tasks: int
) -> tuple[np.ndarray, np.random.Generator]:
    """``state``'s variants [T] and variant sampler, after checking that it is a state of an
    env of ``identity`` (task names, curriculum, seed, variants) with ``shape`` variants per
    task; ValueError naming what does not fit."""
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"env state format {got!r}, expected {STATE_FORMAT!r}")
    missing = [k for k in STATE_KEYS if k not in state]
    if missing:
        raise ValueError(f"env state lacks {missing}")
    for key, value in identity.items():
        if state[key] != value:
            raise ValueError(f"env state has {key} {state[key]!r}, this env {value!r}")
    for key in ("seeded", "envs"):
        if [len(row) for row in state[key]] != shape:
            raise ValueError(f"env state's {key} is not [T][V] for variants {shape}")
    for key in ("variant", "return", "ready", "eval_episode", "teachers"):
        if len(state[key]) != num_tasks:
            raise ValueError(f"env state's {key} needs {num_tasks} entries")
    variant = np.array(state["variant"], np.int64)
    if not ((variant >= 0) & (variant < shape)).all():
        raise ValueError(f"env state's variant {variant.tolist()} is out of range {shape}")
    rng = np.random.Generator(np.random.PCG64())
    try:
        rng.bit_generator.state = json.loads(state["rng"])
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"env state's rng does not fit a PCG64 generator: {e}") from e
    return variant, rng


def restore_teachers(
    teachers: tuple[MasteringRateTeacher | None, ...], saved: list[dict | None]
) -> tuple[MasteringRateTeacher | None, ...]:
    """Copies of the live ``teachers`` (same hyper-parameters) with the ``saved`` states; the
    live ones stay as they are. ValueError if a saved state does not fit."""
    restored = []
    for t, (tch, state) in enumerate(zip(teachers, saved)):
        if (tch is None) != (state is None):
            raise ValueError(f"env state's teacher of task {t} does not fit the curriculum")
        if tch is not None:
            tch = copy.deepcopy(tch)
            try:
                tch.load_state_dict(state)
            except ValueError as e:
                raise ValueError(f"env state's teacher of task {t}: {e}") from e
        restored.append(tch)
    return tuple(restored)


def restore_envs(live: list[list[gym.Env]], saved: list[list[str]]) -> list[list[gym.Env]]:
    """The gym envs of the ``saved`` [T][V] blobs, each restored around its ``live`` env
    (`snapshot.restore`); ValueError naming the task and variant of a blob that does not fit."""
    envs = []
    for t, (row, blobs) in enumerate(zip(live, saved)):
        envs.append([])
        for v, (env, text) in enumerate(zip(row, blobs)):
            try:
                envs[-1].append(snapshot.restore(snapshot.decode(text), env))
            except snapshot.SnapshotMismatch as e:
                raise ValueError(f"env state of task {t} variant {v}: {e}") from e
    return envs
