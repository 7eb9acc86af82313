"""Checkpoints of a run with orbax: step directories under `<run_dir>/checkpoints/`.

A checkpoint holds two items: `arrays`, a pytree of arrays (agents, optimiser states, replay,
CAMRL state, typed PRNG keys), restored straight into the target shardings; and `host`, a JSON
dict (counters, numpy RNG states from `rng_state`, episode statistics, the config).

Atomicity: orbax writes step `n` into `checkpoints/n.orbax-checkpoint-tmp`, writes
`commit_success.txt` there last, then renames the folder to `checkpoints/n` (one `rename(2)`
on one filesystem). A process killed at any moment leaves the earlier steps untouched and at
most one temporary folder, which is never listed and is removed when a `Checkpointer` next opens
the folder. Old steps leave the same way round: renamed into `checkpoints/.trash/` (atomic),
then deleted. This covers a killed process. After a power cut or OS crash the newest step may
be damaged (tensorstore fsyncs the array files, but orbax neither its small files nor the
rename); `restore` then raises `CheckpointError` and names the other steps.

Saving is synchronous by default: `save` returns once the step is committed, so the caller may
donate or overwrite the arrays at once, and a failed write raises there. With `async_save=True`
`save` returns after copying the arrays to host memory and commits in a background thread;
`wait` or the next `save` waits for it (and raises its error).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from camrl_jax import distributed
from camrl_jax.config_diff import config_differences

COMMIT_FILE = "commit_success.txt"  # what orbax writes last, before the rename
TRASH = ".trash"  # old steps are renamed here, then deleted
TMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a step folder being written
ITEMS = ("arrays", "host")
_NDARRAY = "__ndarray__"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupt or cannot be written; names the path."""


class CheckpointMismatchError(ValueError):
    """A checkpoint does not fit this run (config fields or array shapes); names each field."""


class Checkpointer:
    """The last `keep` checkpoints (None: all) of the run in `run_dir`, in `run_dir/checkpoints`.

    Steps must increase. One process writes a folder at a time.
    """

    def __init__(self, run_dir: str | Path, keep: int | None = 2, async_save: bool = False):
        if keep is not None and (not isinstance(keep, int) or keep < 1):
            raise ValueError(f"invalid keep={keep!r}; it must be a positive integer or None")
        self.directory = Path(run_dir).absolute() / "checkpoints"
        self.keep, self.async_save = keep, async_save
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            create=True,
            todelete_subdir=TRASH,
            enable_async_checkpointing=async_save,
        )
        self._remove_uncommitted()
        try:
            self._manager = ocp.CheckpointManager(
                self.directory,
                options=options,
                item_handlers={
                    "arrays": ocp.StandardCheckpointHandler(),
                    "host": ocp.JsonCheckpointHandler(),
                },
            )
        except Exception as e:
            raise CheckpointError(f"cannot open checkpoint folder {self.directory}: {e}") from e
        self._purge_trash()

    # --- listing ------------------------------------------------------------------------------
    def steps(self) -> list[int]:
        """The committed steps, oldest first."""
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        """The newest committed step, or None if there is none."""
        return self._manager.latest_step()

    def path(self, step: int) -> Path:
        """The folder of checkpoint `step`."""
        return self.directory / str(step)

    # --- saving -------------------------------------------------------------------------------
    def save(self, step: int, arrays: Any, host_state: dict) -> Path:
        """Write checkpoint `step`: `arrays` a pytree of jax/numpy arrays, `host_state` a JSON
        dict (tuples come back as lists). Returns the step's folder; drops steps beyond `keep`."""
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise ValueError(f"invalid checkpoint step {step!r}; it must be an integer >= 0")
        _check_arrays(arrays)
        _check_json(host_state, "host_state")
        self.wait()
        latest = self.latest_step()
        if latest is not None and step <= latest:
            raise CheckpointError(
                f"cannot save step {step} in {self.directory}: it already holds step {latest} "
                "and steps must increase"
            )
        args = ocp.args.Composite(
            arrays=ocp.args.StandardSave(arrays), host=ocp.args.JsonSave(host_state)
        )
        try:
            self._manager.save(step, args=args, force=True)
        except Exception as e:
            raise CheckpointError(f"writing checkpoint {self.path(step)} failed: {e}") from e
        if not self.async_save:
            self._purge_trash()
        return self.path(step)

    def wait(self) -> None:
        """Wait until an asynchronous save is committed (raises its error); no-op when sync."""
        try:
            self._manager.wait_until_finished()
        except Exception as e:
            raise CheckpointError(f"writing a checkpoint in {self.directory} failed: {e}") from e
        self._purge_trash()

    def _remove_uncommitted(self) -> None:
        """Delete the temporary folders of writes that never committed (a killed run's)."""
        # orbax's own `cleanup_tmp_directories` runs in a background thread that `close` does
        # not wait for; this is the same match, done before orbax opens the folder. Process 0
        # alone cleans up in a multi-process run (each process takes part in every save).
        if not distributed.is_main():
            return
        if self.directory.is_dir():
            for entry in self.directory.iterdir():
                if TMP_SUFFIX in entry.name and entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)

    def _purge_trash(self) -> None:
        """Delete the steps orbax renamed into `TRASH`, and the folder (orbax makes it again)."""
        trash = self.directory / TRASH
        if distributed.is_main() and trash.is_dir():
            for entry in trash.iterdir():
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
            trash.rmdir()

    # --- restoring ----------------------------------------------------------------------------
    def restore(self, step: int | None, like: Any) -> tuple[Any, dict]:
        """`(arrays, host_state)` of checkpoint `step` (None: the latest).

        `like` gives the target tree, shapes, dtypes and shardings: arrays, or
        `jax.ShapeDtypeStruct`s (see `abstract`, which lets the caller free the live arrays
        first). Each device reads only its own shards. Raises `CheckpointMismatchError` if the
        saved arrays differ in names, shapes or dtypes, `CheckpointError` if the checkpoint is
        missing or unreadable; nothing is ever deleted.
        """
        step, path, hint = self._complete_step(step, ITEMS)
        target = abstract(like)
        try:
            saved = self._manager.item_metadata(step)["arrays"]
            saved = getattr(saved, "tree", saved)
            if not isinstance(saved, Mapping | list):
                raise ValueError(f"no array metadata ({type(saved).__name__})")
        except Exception as e:
            raise CheckpointError(f"checkpoint {path} is unreadable: {_first_line(e)}{hint}") from e
        _check_matches(saved, target, path)
        args = ocp.args.Composite(
            arrays=ocp.args.StandardRestore(target), host=ocp.args.JsonRestore()
        )
        try:
            restored = self._manager.restore(step, args=args)
        except Exception as e:
            raise CheckpointError(f"checkpoint {path} is corrupt: {_first_line(e)}{hint}") from e
        host = restored["host"]
        if not isinstance(host, dict):
            raise CheckpointError(f"checkpoint {path} is corrupt: host state is not a dict{hint}")
        return restored["arrays"], host

    def restore_host(self, step: int | None = None) -> tuple[int, dict]:
        """`(step, host_state)` of checkpoint `step` (None: the latest), without reading its
        arrays: what a caller checks (the config) before it builds the arrays to restore into.
        Raises `CheckpointError` like `restore`."""
        step, path, hint = self._complete_step(step, ("host",))
        try:
            host = self._manager.restore(step, args=ocp.args.Composite(host=ocp.args.JsonRestore()))
            host = host["host"]
        except Exception as e:
            raise CheckpointError(f"checkpoint {path} is corrupt: {_first_line(e)}{hint}") from e
        if not isinstance(host, dict):
            raise CheckpointError(f"checkpoint {path} is corrupt: host state is not a dict{hint}")
        return step, host

    def _complete_step(self, step: int | None, items) -> tuple[int, Path, str]:
        """`(step, folder, hint naming the other steps)` of committed checkpoint `step` (None:
        the latest) holding `items`, after waiting for a pending save; `CheckpointError` if it
        is missing or incomplete."""
        self.wait()
        steps = self.steps()
        if step is None:
            if not steps:
                raise CheckpointError(f"no checkpoint in {self.directory}")
            step = steps[-1]
        path, others = self.path(step), [s for s in steps if s != step]
        hint = f" (other checkpoints there: steps {others})" if others else ""
        if step not in steps:
            raise CheckpointError(f"no checkpoint {path}{hint}")
        missing = [p for p in (COMMIT_FILE, *items) if not (path / p).exists()]
        if missing:
            raise CheckpointError(f"checkpoint {path} is incomplete: no {missing[0]}{hint}")
        return step, path, hint

    def close(self) -> None:
        """Wait for a pending save, then release orbax's threads."""
        try:
            self.wait()
        finally:
            self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def abstract(tree: Any) -> Any:
    """`tree` with each array replaced by a `jax.ShapeDtypeStruct` of its shape, dtype and
    sharding (numpy arrays and unsharded structs: the first device)."""

    def leaf(x):
        sharding = getattr(x, "sharding", None)
        if sharding is None:
            sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    return jax.tree.map(leaf, tree)


# --- numpy generators -------------------------------------------------------------------------
def rng_state(rng: np.random.Generator) -> dict:
    """The JSON-serialisable state of `rng`'s bit generator (arrays in it become lists)."""
    return _encode(rng.bit_generator.state)


def set_rng_state(rng: np.random.Generator, state: dict) -> None:
    """Put `rng` into `state` (from `rng_state`); its bit generator must be of the same kind."""
    kind = type(rng.bit_generator).__name__
    if state.get("bit_generator") != kind:
        raise CheckpointMismatchError(
            f"saved generator state is of a {state.get('bit_generator')!r} bit generator, "
            f"this generator's is {kind!r}"
        )
    rng.bit_generator.state = _decode(state)


def _encode(value):
    if isinstance(value, np.ndarray):
        return {_NDARRAY: value.tolist(), "dtype": value.dtype.str}
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    return value.item() if isinstance(value, np.generic) else value


def _decode(value):
    if isinstance(value, dict):
        if _NDARRAY in value:
            return np.array(value[_NDARRAY], dtype=value["dtype"])
        return {k: _decode(v) for k, v in value.items()}
    return value


# --- compatibility ----------------------------------------------------------------------------
def check_compatible(
    saved_config: Mapping | Any,
    config: Mapping | Any,
    ignore: Iterable[str],
    defaults: Mapping | Any | None = None,
) -> None:
    """Raise `CheckpointMismatchError` naming every field (dotted: `sac.batch_size`) whose value
    differs between the checkpoint's config and this run's, except `ignore`d fields (a name
    ignores its sub-fields too; a resume ignores `config.RESUMABLE_FIELDS`);
    `camrl_jax.config_diff.config_differences` compares them (a field the checkpoint lacks takes
    its value in `defaults`)."""
    differ = [
        f"{name}: saved {saved!r}, now {now!r}"
        for name, saved, now in config_differences(saved_config, config, ignore, defaults)
    ]
    if differ:
        raise CheckpointMismatchError(
            f"the checkpoint's config differs from this run's in {len(differ)} field"
            f"{'s' if len(differ) > 1 else ''}: " + "; ".join(differ)
        )


def _no_json(value):
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


# --- checks -----------------------------------------------------------------------------------
def _check_json(value, where: str) -> None:
    """Raise TypeError naming the first entry of `value` that JSON would not round-trip."""
    if value is None or isinstance(value, bool | int | float | str):
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{where} has a non-string key {key!r}; JSON keys are strings")
            _check_json(item, f"{where}[{key!r}]")
        return
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_json(item, f"{where}[{i}]")
        return
    hint = " (use .tolist(), or rng_state for a numpy Generator)"
    raise TypeError(f"{where} is a {type(value).__name__}, not JSON-serialisable{hint}")


def _check_arrays(arrays) -> None:
    for path, leaf in jax.tree_util.tree_leaves_with_path(arrays):
        if not isinstance(leaf, jax.Array | np.ndarray):
            raise TypeError(
                f"checkpoint arrays{jax.tree_util.keystr(path)} is a {type(leaf).__name__}, "
                "not an array; put host values into host_state"
            )


def _leaf_name(path) -> str:
    parts = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return ".".join(parts)


def _stored(x) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype as stored: a typed PRNG key array is stored as its key data."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(x.shape, x.dtype))
    return tuple(x.shape), np.dtype(x.dtype)


def _check_matches(saved, target, path: Path) -> None:
    """Raise `CheckpointMismatchError` naming every array missing, extra or of another shape."""
    # orbax records an empty node (optax's EmptyState) as None: no leaf
    is_leaf = lambda x: x is not None and not isinstance(x, dict | list | tuple)
    saved = {
        _leaf_name(p): m for p, m in jax.tree_util.tree_leaves_with_path(saved, is_leaf=is_leaf)
    }
    wanted = {_leaf_name(p): x for p, x in jax.tree_util.tree_leaves_with_path(target)}
    problems = [f"{n}: missing from the checkpoint" for n in sorted(wanted.keys() - saved.keys())]
    problems += [f"{n}: not in this run" for n in sorted(saved.keys() - wanted.keys())]
    for name in sorted(wanted.keys() & saved.keys()):
        shape, dtype = _stored(wanted[name])
        meta = saved[name]
        saved_shape = tuple(getattr(meta, "shape", ()) or ())
        saved_dtype = getattr(meta, "dtype", None)
        if saved_shape != shape or (saved_dtype is not None and np.dtype(saved_dtype) != dtype):
            problems.append(
                f"{name}: saved {saved_dtype}{list(saved_shape)}, this run {dtype}{list(shape)}"
            )
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {path} does not fit this run's arrays: " + "; ".join(problems)
        )


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:500]
