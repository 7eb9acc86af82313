"""Exact snapshots of host-side gymnasium envs, for checkpoints that resume bitwise.

`snapshot` pickles an env's whole object graph (wrappers, RNGs, episode counters, the task
list) into a zlib-compressed blob; `restore` rebuilds it from a blob around a *live* env of the
same kind, which it then replaces. Envs and wrappers are pickled by their ``__dict__``, past any
``__reduce__`` / ``__getstate__`` of their own: Meta-World's and ``EzPickle``'s rebuild the env
from its constructor arguments and keep only ``qpos`` / ``qvel``, which is not exact.

MuJoCo objects stay out of the pickle: they are pickled as references to the live env's own
(``persistent_id``), and what changes in them is saved beside (`camrl_jax.envs.snapshot_mujoco`).
Arrays that view MuJoCo memory (Meta-World's ``init_left_pad`` is a live view of ``data.xpos``)
come back as views of the same field of the live objects, and numpy views of other arrays in the
graph as views of their (shared) base, so aliasing survives.

`SnapshotWrapper` is the outermost wrapper of each env that a vector env can snapshot: its
methods run in the env's own process through gymnasium's ``vector_env.call`` (one blob per env
staged with ``vector_env.set_attr``). `wrap_env_fn` makes the env constructors. Blobs are
pickles: load only checkpoints you trust.
"""

from __future__ import annotations

import base64
import copyreg
import io
import pickle
import zlib
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from camrl_jax.envs.snapshot_mujoco import (
    check_simulation,
    field_ranges,
    heavy_types,
    model_and_data,
    mujoco_objects,
    save_simulation,
    write_simulation,
)

SNAPSHOT_VERSION = 1
STAGED = "staged_snapshot"  # the `SnapshotWrapper` attribute that `set_attr` stages a blob in


class SnapshotMismatch(ValueError):
    """A snapshot does not fit the live env it is restored into; the message says how."""


def encode(blob: bytes) -> str:
    """``blob`` as a base64 (ASCII) string, for a JSON document."""
    return base64.b64encode(blob).decode("ascii")


def decode(text: str) -> bytes:
    """The bytes of an `encode` string; SnapshotMismatch if it is not base64."""
    if not isinstance(text, str):
        raise SnapshotMismatch(f"env snapshot must be a base64 string, got {type(text).__name__}")
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except ValueError as e:
        raise SnapshotMismatch(f"env snapshot is not base64: {e}") from e


def _root(array: np.ndarray) -> Any:
    """The object that owns ``array``'s memory (an ndarray, or e.g. MuJoCo's capsule)."""
    base = array
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    return base


def _address(array: np.ndarray) -> int:
    return array.__array_interface__["data"][0]


def _view_args(array: np.ndarray, base_address: int) -> tuple:
    return (
        _address(array) - base_address,
        array.shape,
        array.strides,
        array.dtype,
        bool(array.flags.writeable),
    )


def _make_view(
    base: np.ndarray, offset: int, shape: tuple, strides: tuple, dtype: np.dtype, writeable: bool
) -> np.ndarray:
    """A view of contiguous ``base`` at byte ``offset`` (inverse of `_view_args`)."""
    flat = base.ravel(order="K").view(np.uint8)
    view = np.ndarray(shape, dtype, buffer=flat, offset=offset, strides=strides)
    if not writeable:
        view.flags.writeable = False
    return view


def _set_dict(obj: Any, state: dict) -> None:
    obj.__dict__.update(state)


# ---------------------------------------------------------------------------- pickle / unpickle


class _Pickler(pickle.Pickler):
    """Envs and wrappers by ``__dict__``; MuJoCo objects (and views of their memory) by name."""

    def __init__(self, file: io.BytesIO, objects: dict[str, Any]):
        super().__init__(file, protocol=5)
        self._objects = {id(v): k for k, v in objects.items()}
        self._source = objects
        self._heavy = heavy_types()
        self._ranges: list | None = None

    def persistent_id(self, obj: Any) -> Any:
        name = self._objects.get(id(obj))
        if name is not None:
            return ("object", name)
        if self._heavy and isinstance(obj, self._heavy):
            raise TypeError(f"cannot snapshot a {type(obj).__name__} that is not the env's own")
        if isinstance(obj, np.ndarray) and obj.base is not None:
            root = _root(obj)
            if not isinstance(root, np.ndarray) and self._source:
                return self._mujoco_view(obj)
        return None

    def _mujoco_view(self, array: np.ndarray) -> tuple | None:
        """("view", owner, field, ...) of an array inside a MuJoCo field, else None."""
        if self._ranges is None:
            self._ranges = field_ranges(self._source)
        addr = _address(array)
        for start, end, owner, field, _ in self._ranges:
            if start <= addr < end:
                return ("view", owner, field, *_view_args(array, start))
        return None

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, (gym.Env, gym.Wrapper)) and not isinstance(obj, type):
            return (copyreg.__newobj__, (type(obj),), obj.__dict__, None, None, _set_dict)
        if (
            type(obj) is np.ndarray
            and obj.base is not None
            and obj.dtype != object
            and isinstance(root := _root(obj), np.ndarray)
            and (root.flags.c_contiguous or root.flags.f_contiguous)
        ):
            return (_make_view, (root, *_view_args(obj, _address(root))))
        return NotImplemented


class _Unpickler(pickle.Unpickler):
    """Resolves `_Pickler`'s persistent ids against a live env's MuJoCo objects."""

    def __init__(self, file: io.BytesIO, objects: dict[str, Any]):
        super().__init__(file)
        self._live = objects

    def persistent_load(self, pid: Any) -> Any:
        kind, owner = pid[0], pid[1]
        if owner not in self._live:
            raise SnapshotMismatch(f"snapshot refers to {owner!r}, which the live env lacks")
        if kind == "object":
            return self._live[owner]
        if kind == "view":
            field, offset, shape, strides, dtype, writeable = pid[2:]
            base = getattr(self._live[owner], field, None)
            if not isinstance(base, np.ndarray) or base.dtype != dtype:
                raise SnapshotMismatch(f"live env's {owner}.{field} does not fit the snapshot")
            extents = [(n - 1) * s for n, s in zip(shape, strides) if n]
            low = offset + sum(min(0, e) for e in extents)
            high = offset + sum(max(0, e) for e in extents) + dtype.itemsize * all(shape)
            if low < 0 or high > base.nbytes:
                raise SnapshotMismatch(f"live env's {owner}.{field} is smaller than the snapshot's")
            return _make_view(base, offset, shape, strides, dtype, writeable)
        raise SnapshotMismatch(f"unknown persistent id {pid!r}")


def _describe(env: gym.Env) -> dict:
    """What a snapshot must match: the unwrapped env's class, its spec id, its MuJoCo objects."""
    cls = type(env.unwrapped)
    spec = getattr(env, "spec", None)
    return {
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "spec": getattr(spec, "id", None),
        "objects": sorted(mujoco_objects(env)),
    }


def snapshot(env: gym.Env) -> bytes:
    """The whole state of ``env`` (a gymnasium env and its wrappers) as a compressed blob.

    Raises TypeError for MuJoCo objects other than the unwrapped env's own model, data and
    renderer (they cannot be referenced on restore).
    """
    objects = mujoco_objects(env)
    sim = save_simulation(objects)
    buffer = io.BytesIO()
    pickle.dump((SNAPSHOT_VERSION, _describe(env)), buffer, protocol=5)  # checked first
    _Pickler(buffer, objects).dump((env, sim))
    return zlib.compress(buffer.getvalue(), 6)


def restore(blob: bytes, live: gym.Env, *, check_only: bool = False) -> gym.Env | None:
    """Rebuild the env of `snapshot` blob ``blob`` around ``live``, an env of the same kind.

    Returns the restored env, to use in place of ``live`` (whose MuJoCo model, data and
    renderer it takes over, with the snapshot's state written into them). Raises
    SnapshotMismatch (a ValueError) before changing anything if the blob does not fit ``live``;
    ``check_only``: only check that, change nothing and return None.
    """
    objects = mujoco_objects(live)
    try:
        raw = zlib.decompress(blob)
    except zlib.error as e:
        raise SnapshotMismatch(f"env snapshot is not a zlib stream: {e}") from e
    stream = io.BytesIO(raw)
    try:
        version, described = _Unpickler(stream, {}).load()
        if version != SNAPSHOT_VERSION:
            raise SnapshotMismatch(f"env snapshot version {version}, expected {SNAPSHOT_VERSION}")
        expected = _describe(live)
        for key, value in expected.items():
            if described.get(key) != value:
                raise SnapshotMismatch(
                    f"env snapshot is of {key} {described.get(key)!r}, the live env's is {value!r}"
                )
        env, sim = _Unpickler(stream, objects).load()
    except SnapshotMismatch:
        raise
    except Exception as e:
        raise SnapshotMismatch(f"env snapshot does not unpickle: {type(e).__name__}: {e}") from e
    model, data = model_and_data(objects)
    if model is not None:
        reason = check_simulation(model, sim)
        if reason is not None:
            raise SnapshotMismatch(reason)
        if not check_only:
            write_simulation(model, data, sim)
    return None if check_only else env


# --------------------------------------------------------------------------- vector env plumbing


class SnapshotWrapper(gym.Wrapper):
    """Outermost wrapper whose methods snapshot / restore the env inside it, in its process.

    ``vector_env.call('get_snapshot')`` returns every env's `snapshot` blob (Sync or
    AsyncVectorEnv alike); ``vector_env.set_attr(STAGED, blobs)`` gives each env its blob and
    ``vector_env.call('load_staged_snapshot')`` restores them. Loading returns None, or the
    reason a blob does not fit (a str; nothing changed), so that a mismatch never kills an async
    worker. The restored env replaces the wrapped one, so the vector env's reference stays valid.
    """

    staged_snapshot: bytes | None = None
    """The blob `load_staged_snapshot` loads (set through ``vector_env.set_attr(STAGED, ...)``)."""

    def get_snapshot(self) -> bytes:
        """`snapshot` of the wrapped env."""
        return snapshot(self.env)

    def load_snapshot(self, blob: bytes, check_only: bool = False) -> str | None:
        """`restore` ``blob`` in place of the wrapped env (``check_only``: change nothing); a
        str says why it does not fit."""
        try:
            env = restore(blob, self.env, check_only=check_only)
        except SnapshotMismatch as e:
            return str(e)
        if env is not None:
            self.env = env
        return None

    def load_staged_snapshot(self, check_only: bool = False) -> str | None:
        """`load_snapshot` of the staged blob, which a load (not a check) then drops."""
        if self.staged_snapshot is None:
            return "no env snapshot staged"
        reason = self.load_snapshot(self.staged_snapshot, check_only)
        if not check_only and reason is None:
            self.staged_snapshot = None
        return reason


class _SnapshotEnvFn:
    """An env constructor whose env comes wrapped in a `SnapshotWrapper` (picklable)."""

    def __init__(self, env_fn: Callable[[], gym.Env]):
        self.env_fn = env_fn

    def __call__(self) -> SnapshotWrapper:
        return SnapshotWrapper(self.env_fn())


def wrap_env_fn(env_fn: Callable[[], gym.Env]) -> Callable[[], gym.Env]:
    """``env_fn`` whose env is wrapped in a `SnapshotWrapper`; `snapshots_supported` sees it."""
    return _SnapshotEnvFn(env_fn)


def snapshots_supported(vec: gym.vector.VectorEnv) -> bool:
    """Whether every env of a Sync/AsyncVectorEnv is a `SnapshotWrapper` (checked on the envs
    in sync mode, on the constructors, from `wrap_env_fn`, in async mode)."""
    envs = getattr(vec, "envs", None)
    if envs is not None:
        return all(isinstance(env, SnapshotWrapper) for env in envs)
    env_fns = getattr(vec, "env_fns", None)
    return bool(env_fns) and all(isinstance(fn, _SnapshotEnvFn) for fn in env_fns)
