"""Multi-host runs on JAX's own distributed runtime (`jax.distributed`).

Every process runs the same program. `initialize` connects it to the others (coordinator
address, process count and this process's id: CLI options, or the environment variables
`CAMRL_COORDINATOR`, `CAMRL_NUM_PROCESSES`, `CAMRL_PROCESS_ID`). The task mesh then spans every
process's devices (`camrl_jax.sharding.task_mesh`); process `p` owns the contiguous block of
tasks `process_task_slice(T)`, builds and steps only their environments, and feeds its rows of
each observation and transition into the global arrays
(`jax.make_array_from_process_local_data`). The jitted updates are the single-process ones,
compiled to one program over all devices. Per-task values the host needs (metrics, episode
statistics, evaluation) are all-gathered, so every process holds the same `[T]` records;
process 0 alone writes them (`is_main`), and every process takes part in checkpoints (orbax
writes each process's shards).

On CPU the processes talk through gloo (`jax_cpu_collectives_implementation`).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from camrl_jax.config import ConfigError

ENV_VARS = ("CAMRL_COORDINATOR", "CAMRL_NUM_PROCESSES", "CAMRL_PROCESS_ID")


class Process(NamedTuple):
    """This process's place in the run: its id and the number of processes."""

    index: int = 0
    count: int = 1


_process = Process()


def process() -> Process:
    """This process's id and the process count (`Process(0, 1)` before `initialize`)."""
    return _process


def is_main() -> bool:
    """Whether this process writes the run directory's files (process 0)."""
    return _process.index == 0


def launch_options(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> tuple[str, int, int] | None:
    """`(coordinator, num_processes, process_id)` from the arguments, else the `ENV_VARS`;
    None for a single-process run. ConfigError names a missing or bad value."""
    coordinator = coordinator or os.environ.get(ENV_VARS[0], "")
    if num_processes is None and os.environ.get(ENV_VARS[1]):
        num_processes = _integer(ENV_VARS[1], os.environ[ENV_VARS[1]])
    if process_id is None and os.environ.get(ENV_VARS[2]):
        process_id = _integer(ENV_VARS[2], os.environ[ENV_VARS[2]])
    given = [coordinator, num_processes, process_id]
    if all(v in ("", None) for v in given) or num_processes == 1:
        return None
    if any(v in ("", None) for v in given):
        raise ConfigError(
            "a multi-process run needs all of --coordinator HOST:PORT, --num-processes N and "
            f"--process-id I (or {', '.join(ENV_VARS)}); got coordinator={coordinator!r}, "
            f"num_processes={num_processes!r}, process_id={process_id!r}"
        )
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ConfigError(
            f"invalid process_id={process_id} of num_processes={num_processes}; it must lie in "
            f"0..{num_processes - 1}"
        )
    return coordinator, num_processes, process_id


def _integer(name: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"invalid {name}={text!r}; it must be an integer") from None


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join the `num_processes`-process run coordinated at `coordinator` ('host:port', served
    by process 0) as process `process_id`. Call it before any other JAX work."""
    global _process
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )
    _process = Process(process_id, num_processes)


def process_task_slice(num_tasks: int) -> slice:
    """The block of tasks this process owns: `T / P` consecutive tasks (ConfigError if the
    process count does not divide T)."""
    index, count = _process
    if num_tasks % count:
        raise ConfigError(
            f"{count} processes cannot split the {num_tasks} tasks evenly (each process steps "
            f"whole tasks): use a process count that divides {num_tasks}"
        )
    per = num_tasks // count
    return slice(index * per, (index + 1) * per)


def gather_tasks(x) -> np.ndarray:
    """All processes' rows `[T_local, ...]` of a host array concatenated to `[T, ...]` in process
    order (`x` itself in a one-process run); every process must call it."""
    x = np.ascontiguousarray(x)
    if _process.count == 1:
        return x
    from jax.experimental import multihost_utils

    # As raw bytes: JAX would make float64 values float32 (and bools integers) on the way.
    raw = x.reshape(len(x), -1).view(np.uint8)
    gathered = np.asarray(multihost_utils.process_allgather(raw, tiled=True))
    return gathered.view(x.dtype).reshape(-1, *x.shape[1:])


def barrier(name: str) -> None:
    """Wait until every process gets here (no-op in a one-process run)."""
    if _process.count > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def fetch(tree):
    """Host copies of a tree of global (task-sharded or replicated) arrays, on every process."""
    import jax

    if _process.count == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
