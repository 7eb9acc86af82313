"""Programs `tests/test_sharding.py` runs in subprocesses: JAX must start with the device count
or the process group they need. `python tests/multidevice.py sharded OUT` (4 forced host devices),
`python tests/multidevice.py run OUT [PROCESS_ID NUM_PROCESSES PORT]` (one process of a
multi-process run, or the one-process reference without the last three).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

T = 4  # tasks: 4 devices or 2 processes hold 1 or 2 each
ALGOS_ACROSS_PROCESSES = ("distral", "camrl")


def config(algo: str, **changes):
    from conftest import tiny_train_config

    from camrl_jax.config import CAMRLConfig

    camrl = CAMRLConfig(warmup_epochs=1, fw_iters=3, always_curriculum=True)
    base = dict(algo=algo, steps_per_epoch=4, update_every=2, camrl=camrl, replay_capacity=64)
    return tiny_train_config(**{**base, **changes})


def host_leaves(tree) -> list[np.ndarray]:
    """Every leaf of a tree of arrays as a host array (typed PRNG keys as their key data)."""
    import jax

    def host(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [host(x) for x in jax.tree.leaves(jax.device_get(tree))]


def assert_close_leaves(a, b, what: str, atol: float = 1e-5) -> None:
    assert len(a) == len(b), what
    for i, (x, y) in enumerate(zip(a, b)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=atol, err_msg=f"{what}: leaf {i}")


def records(run_dir: Path) -> list[dict]:
    import json

    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def sharded(out: str) -> None:
    """Sharded over 4 devices equals unsharded; stacked leaves are really split; a checkpoint
    written on 4 devices resumes on 1; T that the device count does not divide is refused; NaN
    detection still names task and quantity."""
    import shutil

    import jax
    from conftest import FakeTaskEnv

    from camrl_jax.checkpoint import Checkpointer, abstract
    from camrl_jax.config import CAMRLConfig, ConfigError
    from camrl_jax.sharding import shard_tasks, task_block, task_mesh
    from camrl_jax.train import NonFiniteError, build_parts, checkpoint_arrays, run_parts, train

    assert len(jax.devices()) == 4, jax.devices()
    out = Path(out)
    # Distral (split and replicated leaves), whole runs (records, evaluation, checkpoints)
    runs = {}
    for devices in (4, 1):
        cfg = config("distral", devices=devices, out=str(out / f"distral{devices}"))
        parts = build_parts(cfg, FakeTaskEnv(num_tasks=T))
        assert parts.ctx.mesh.devices.size == devices
        run_parts(parts, Path(cfg.out))
        assert_split(parts, devices)
        runs[devices] = host_leaves(parts.learner.state), records(Path(cfg.out))
        if devices == 4:  # a NaN reward is named with its task when sharded
            parts.ctx.env = FakeTaskEnv(num_tasks=T, nan_after=0)
            try:
                parts.schedule.epoch(2)
            except NonFiniteError as e:
                assert "non-finite reward in task 'fake-1'" in str(e), e
            else:
                raise AssertionError("the NaN reward was not detected")
            parts.close()
        else:
            reference = parts  # its arrays' shardings: those of a 1-device run
    assert_same_run(runs[4], runs[1], "distral")
    # The 4-device run resumed on 1 device from its checkpoint after epoch 1 (`devices` is a
    # resumable field): as if killed before checkpoint 2 was written.
    cut = out / "distral4"
    shutil.rmtree(cut / "checkpoints" / "2")
    train(config("distral", devices=1, out=str(cut)), FakeTaskEnv(num_tasks=T))
    with Checkpointer(cut) as checkpointer:
        arrays, _ = checkpointer.restore(None, abstract(checkpoint_arrays(reference)))
    assert_same_run((host_leaves(arrays["agents"]), records(cut)), runs[1], "resumed distral")
    assert [r["epoch"] for r in records(cut)] == [0, 1]
    reference.close()
    # task_block: task 2's rows alone, on the device that holds them; put_back rebuilds
    mesh = task_mesh(T, 4)
    tree = shard_tasks({"x": np.arange(T * 3, dtype=np.float32).reshape(T, 3)}, mesh)
    block, row, device, put_back = task_block(tree, 2)
    assert row == 0 and device == mesh.devices[2] and block["x"].devices() == {device}
    np.testing.assert_array_equal(block["x"], [[6, 7, 8]])
    back = put_back({"x": block["x"] + 100})
    assert back["x"].sharding == tree["x"].sharding
    np.testing.assert_array_equal(
        back["x"], np.asarray(tree["x"]) + 100 * (np.arange(T) == 2)[:, None]
    )
    # CAMRL's computations: a parallel and a curriculum epoch (each position's updates on the
    # task's device), acting with the newest parameters
    runs = {}
    for devices in (4, 1):
        cfg = config("camrl", devices=devices, overlap=False)
        with build_parts(cfg, FakeTaskEnv(num_tasks=T)) as parts:
            assert parts.ctx.mesh.devices.size == devices
            parts.loop.prefill()
            epochs = [parts.schedule.epoch(epoch) for epoch in range(2)]
            assert_split(parts, devices)
            runs[devices] = host_leaves(parts.learner.state), epochs
    # CAMRL's transfer matrix sums over tasks, in another order when sharded: Adam turns
    # float noise in a near-zero gradient into up to lr-sized steps.
    assert_same_run(runs[4], runs[1], "camrl", atol=1e-4)
    assert [r["mode"] for r in runs[4][1]] == ["parallel", "curriculum"]
    # OVERLAP=1 in a curriculum epoch: on 4 devices each chunk after a position's first acts,
    # on another device, with the policies before the latest update, so the positions train
    # otherwise than with OVERLAP=0. (On one device there is nothing to overlap: the fake-camrl
    # reference case, OVERLAP=1, reproduces its record made acting with the newest policies.)
    only = CAMRLConfig(warmup_epochs=0, always_curriculum=True, fw_iters=3)
    positions = {}
    for overlap in (True, False):
        cfg = config("camrl", devices=4, overlap=overlap, camrl=only)
        with build_parts(cfg, FakeTaskEnv(num_tasks=T)) as parts:
            parts.loop.prefill()
            record = parts.schedule.epoch(0)
        assert record["mode"] == "curriculum"
        positions[overlap] = [(p["task"], p["metrics"]) for p in record["positions"]]
    assert positions[True][0][0] == positions[False][0][0]  # the same first task
    assert positions[True] != positions[False]
    # The default device count: all 4 for stacked agents, 1 for a shared network on the CPU.
    for algo, devices in (("sac", 4), ("mtsac", 1)):
        mesh = build_parts(config(algo), FakeTaskEnv(num_tasks=T)).ctx.mesh
        assert mesh.devices.size == devices, (algo, mesh)
    try:
        build_parts(config("sac", devices=3), FakeTaskEnv(num_tasks=T))
    except ConfigError as e:
        assert "devices=3 does not divide the 4 tasks" in str(e) and "1, 2, 4" in str(e), e
    else:
        raise AssertionError("devices=3 with 4 tasks was not refused")
    print("ok")


def assert_split(parts, devices: int) -> None:
    """The replay buffer's `[T, ...]` leaves are split over the run's `devices`."""
    import jax

    split = [x for x in jax.tree.leaves(parts.learner.replay) if x.ndim and x.shape[0] == T]
    assert split and all(len(x.sharding.device_set) == devices for x in split)


def assert_same_run(a, b, what: str, atol: float = 1e-5) -> None:
    """Two runs' `(state leaves, epoch records)` agree (float noise from the sharding)."""
    (state_a, records_a), (state_b, records_b) = a, b
    assert_close_leaves(state_a, state_b, f"{what} state", atol)
    assert len(records_a) == len(records_b) == 2, what
    for ra, rb in zip(records_a, records_b):
        assert ra["mode"] == rb["mode"]
        np.testing.assert_allclose(ra["train_return"], rb["train_return"], rtol=1e-4)
        np.testing.assert_allclose(ra["critic_loss"], rb["critic_loss"], rtol=1e-3)


def run(out: str, process_id: int | None = None, processes: int = 1, port: int = 0) -> None:
    """Train Distral (per-task learners split over the devices, `pi_0` replicated: its gradient
    is reduced across the processes) and CAMRL (a parallel and a curriculum epoch: each
    position on the process of its task, mutual evaluation) on 4 fake tasks into `out/<algo>`,
    save the final parameters as `out/<algo>.npz` (process 0). Several processes each step
    their own 2 tasks."""
    from conftest import FakeTaskEnv

    from camrl_jax import distributed

    if process_id is not None:
        distributed.initialize(f"127.0.0.1:{port}", processes, process_id)
    from camrl_jax.train import build_parts, run_parts

    for algo in ALGOS_ACROSS_PROCESSES:
        # CAMRL with OVERLAP=0: a curriculum position overlaps acting and updates only where its
        # process has a second device, which one process over 2 devices has and each of 2 has not
        overlap = algo != "camrl"
        cfg = config(algo, out=str(Path(out) / algo), epochs=2, overlap=overlap)
        env = FakeTaskEnv(num_tasks=T, tasks=distributed.process_task_slice(T))
        with build_parts(cfg, env) as parts:
            assert parts.ctx.mesh.devices.size == 2 and parts.ctx.env.num_tasks == T // processes
            run_parts(parts, Path(cfg.out))
            leaves = host_leaves(distributed.fetch(parts.learner.state))
        if distributed.is_main():
            np.savez(Path(out) / f"{algo}.npz", *leaves)
    print("ok")


if __name__ == "__main__":
    mode, *args = sys.argv[1:]
    if mode == "sharded":
        sharded(args[0])
    else:
        run(args[0], *map(int, args[1:]))
