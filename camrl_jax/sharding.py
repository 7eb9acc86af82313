"""The task axis over local devices: a 1-D mesh named `tasks` and helpers to place stacked trees.

On a CPU-only machine XLA exposes one device; `use_all_cpu_cores` (called by the entry points
before JAX starts) asks it for one host device per core, so each core runs its own shard of the
task axis. At these network sizes that beats XLA's intra-op threading, which mostly idles.
"""

from __future__ import annotations

import os

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "tasks"
_SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def use_all_cpu_cores(num_devices: int | None = None) -> None:
    """Ask for `num_devices` (default: one per usable core) single-threaded host devices.

    Takes effect only before JAX initialises its backend (later it changes nothing). Leaves
    alone a device count or thread setting the user chose (`XLA_FLAGS`, `JAX_NUM_CPU_DEVICES`).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or "JAX_NUM_CPU_DEVICES" in os.environ:
        return
    try:
        jax.config.update("jax_num_cpu_devices", num_devices or len(os.sched_getaffinity(0)))
    except RuntimeError:  # JAX already started in this process (e.g. under pytest): keep it
        return
    if "intra_op_parallelism_threads" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_SINGLE_THREAD}".strip()


def task_mesh(num_tasks: int, max_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the largest number of local devices that divides `num_tasks`."""
    devices = jax.local_devices()[: max_devices or None]
    n = max(d for d in range(1, len(devices) + 1) if num_tasks % d == 0)
    return Mesh(devices[:n], (AXIS,))


def shard_tasks(tree, mesh: Mesh):
    """Place every leaf of a `[T, ...]`-stacked tree with its leading axis split over `mesh`."""
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.device_put(tree, sharding)


def create_sharded(fn, mesh: Mesh):
    """Build the `[T, ...]` tree `fn()` directly split over `mesh`, so each device allocates only
    its own shard (no whole copy first: the replay buffer is the run's largest allocation)."""
    return jax.jit(fn, out_shardings=NamedSharding(mesh, PartitionSpec(AXIS)))()


def replicate(tree, mesh: Mesh):
    """Place every leaf of `tree` whole on each device of `mesh` (a shared network's state)."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
