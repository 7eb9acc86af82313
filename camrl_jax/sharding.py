"""The task axis over devices: a 1-D mesh named `tasks`, the acting device, placement helpers.

Every `[T, ...]`-stacked leaf (agents, optimiser states, replay) is split over the mesh, so the
vmapped updates and the CAMRL computations compile to sharded programs; shared networks are
replicated. `DEVICES=n` (`TrainConfig.devices`) picks how many devices the mesh spans: `n` must
divide T (a T it does not divide is refused, naming the counts that work); the default 0 takes
the largest number of available devices that divides T. With several processes
(`camrl_jax.distributed`) the mesh spans every process's devices and each process holds a
contiguous block of tasks.

On a CPU-only machine XLA exposes one device; `use_all_cpu_cores` (called by the entry points
before JAX starts) asks it for one single-threaded host device per core, so each core runs its
own shard of the task axis (at these network sizes that beats XLA's intra-op threading).

The acting device is where policies act while the learner devices run an update
(`TrainConfig.overlap`): next to an accelerator, the host CPU. A CPU device runs one program at
a time, so on a CPU-only machine acting on a learner device waits for the update;
`use_all_cpu_cores(acting_device=True)` adds one more host device for acting. It is off by
default: on the 2-core machines here the extra device slowed the updates by about 30%, more
than the overlap gained (README, Measured).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from camrl_jax.config import ConfigError

AXIS = "tasks"
_SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
_reserved_acting_device = False  # whether `use_all_cpu_cores` added a host device for acting


def use_all_cpu_cores(num_devices: int | None = None, acting_device: bool = False) -> None:
    """Ask for `num_devices` (default: one per usable core) single-threaded host devices for the
    task mesh, and with `acting_device` one more for acting.

    Takes effect only before JAX initialises its backend (later it changes nothing). Leaves
    alone a device count or thread setting the user chose (`XLA_FLAGS`, `JAX_NUM_CPU_DEVICES`):
    then every device is a learner device and acting shares them.
    """
    global _reserved_acting_device
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or "JAX_NUM_CPU_DEVICES" in os.environ:
        return
    try:
        learners = num_devices or len(os.sched_getaffinity(0))
        jax.config.update("jax_num_cpu_devices", learners + int(acting_device))
    except RuntimeError:  # JAX already started in this process (e.g. under pytest): keep it
        return
    _reserved_acting_device = acting_device
    if "intra_op_parallelism_threads" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_SINGLE_THREAD}".strip()


def _reserved(device) -> bool:
    """Whether `device` is a process's reserved acting device (its last CPU device)."""
    if not _reserved_acting_device or device.platform != "cpu":
        return False
    own = [d for d in jax.devices() if d.process_index == device.process_index]
    return len(own) > 1 and device == own[-1]


def learner_devices() -> list:
    """Every process's devices that may hold tasks (all but the reserved acting devices)."""
    return [d for d in jax.devices() if not _reserved(d)]


def acting_device():
    """Where this process's policies act while an update runs: the reserved host device, the
    host CPU next to an accelerator, or None (act on the task mesh)."""
    local = jax.local_devices()
    if any(_reserved(d) for d in local):
        return local[-1]
    if jax.default_backend() != "cpu":
        return jax.local_devices(backend="cpu")[0]
    return None


def task_mesh(num_tasks: int, devices: int = 0) -> Mesh:
    """A 1-D mesh named `tasks` over `devices` learner devices (0: the largest count that
    divides `num_tasks`). With P processes the count is a multiple of P: each process gives
    its first `devices / P`, in process order. Raises ConfigError if `devices` does not divide
    `num_tasks`, is not such a multiple, or exceeds the devices there are."""
    available = learner_devices()
    processes = jax.process_count()
    if devices < 0 or not isinstance(devices, int):
        raise ConfigError(f"invalid devices={devices!r}; it must be 0 (all) or a positive integer")
    if devices > len(available):
        raise ConfigError(
            f"devices={devices}, but there are only {len(available)} "
            f"{jax.default_backend()} devices for the task axis"
        )
    per_process = len(available) // processes
    counts = [k * processes for k in range(1, per_process + 1) if num_tasks % (k * processes) == 0]
    if not counts:
        raise ConfigError(
            f"{processes} processes cannot split the {num_tasks} tasks evenly: use a process "
            f"count that divides {num_tasks}"
        )
    if devices and devices not in counts:
        each = " (the same number on every process)" if processes > 1 else ""
        raise ConfigError(
            f"devices={devices} does not divide the {num_tasks} tasks (a task lives on one "
            f"device{each}); valid choices here: {', '.join(map(str, counts))} (or 0 = the "
            "largest)"
        )
    n = devices or counts[-1]
    of_process = lambda p: [d for d in available if d.process_index == p]
    chosen = [d for p in range(processes) for d in of_process(p)[: n // processes]]
    return Mesh(np.array(chosen), (AXIS,))


def local_task_slice(mesh: Mesh, num_tasks: int) -> slice:
    """The contiguous block of tasks whose shards live on this process's devices."""
    per_device = num_tasks // mesh.devices.size
    own = [i for i, d in enumerate(mesh.devices.flat) if d.process_index == jax.process_index()]
    return slice(own[0] * per_device, (own[-1] + 1) * per_device)


def shard_tasks(tree, mesh: Mesh):
    """Place every leaf of a `[T, ...]`-stacked tree with its leading axis split over `mesh`
    (each process places its own rows of the identical host values)."""
    return _place(tree, NamedSharding(mesh, PartitionSpec(AXIS)))


def replicate(tree, mesh: Mesh):
    """Place every leaf of `tree` whole on each device of `mesh` (a shared network's state)."""
    return _place(tree, NamedSharding(mesh, PartitionSpec()))


def _place(tree, sharding: NamedSharding):
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def place(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = _place(jax.random.key_data(x), sharding)
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(place, tree)


def create_sharded(fn, mesh: Mesh):
    """Build the `[T, ...]` tree `fn()` directly split over `mesh`, so each device allocates only
    its own shard (no whole copy first: the replay buffer is the run's largest allocation)."""
    return jax.jit(fn, out_shardings=NamedSharding(mesh, PartitionSpec(AXIS)))()


def from_local_rows(tree, mesh: Mesh, num_tasks: int):
    """The global `[T, ...]` arrays split over `mesh` from this process's rows
    (`local_task_slice`) of every leaf: host arrays `[T_local, ...]`."""
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(
            sharding, np.asarray(x), (num_tasks, *np.shape(x)[1:])
        ),
        tree,
    )


def task_block(tree, t: int):
    """The rows of a `[T, ...]` tree split over the task mesh (`shard_tasks`) that live on the
    device holding task `t`, as arrays on that device alone: `(block, row, device, put_back)`,
    `row` = task `t`'s index in `block`, `put_back(new_block)` = the whole tree with that
    block replaced (the other devices' shards as they were). A jitted call on the block runs
    on that one device, leaving the others free. The block's buffers may be donated to the
    call (`put_back` holds the other shards, not the donated arrays). With several processes,
    only the process whose devices hold task `t` can take its block (ValueError elsewhere)."""
    leaves, treedef = jax.tree.flatten(tree)
    num_tasks = leaves[0].shape[0]
    rows = lambda s: range(*s.index[0].indices(num_tasks))
    shards = [sorted(x.addressable_shards, key=lambda s: rows(s).start) for x in leaves]
    ks = [i for i, s in enumerate(shards[0]) if t in rows(s)]
    if not ks:
        raise ValueError(f"task {t} does not live on this process's devices")
    k = ks[0]
    others = [[s.data for s in leaf_shards] for leaf_shards in shards]
    block = treedef.unflatten([leaf_shards[k].data for leaf_shards in shards])

    def put_back(new_block):
        rebuilt = []
        for x, datas, new in zip(leaves, others, jax.tree.leaves(new_block), strict=True):
            datas = [new if i == k else d for i, d in enumerate(datas)]
            rebuilt.append(jax.make_array_from_single_device_arrays(x.shape, x.sharding, datas))
        return treedef.unflatten(rebuilt)

    return block, t - rows(shards[0][k]).start, shards[0][k].device, put_back


def local_rows(x) -> np.ndarray:
    """This process's rows of a `[T, ...]` array split over the task mesh, as a host array (the
    whole array in a one-process run)."""
    if x.is_fully_addressable:
        return np.asarray(x)
    unique = {s.index[0].start or 0: s for s in x.addressable_shards}  # one per row block
    return np.concatenate([np.asarray(unique[start].data) for start in sorted(unique)])
