"""Programs `tests/test_sharding.py` runs in subprocesses: JAX must start with the device count
or the process group they need. `python tests/multidevice.py sharded` (4 forced host devices),
`python tests/multidevice.py run OUT [PROCESS_ID NUM_PROCESSES PORT]` (one process of a
multi-process run, or the one-process reference without the last three).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

T = 4  # tasks: 4 devices or 2 processes hold 1 or 2 each
ALGOS_ACROSS_PROCESSES = ("distral",)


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


def sharded() -> None:
    """Sharded over 4 devices equals unsharded; stacked leaves are really split; T that the
    device count does not divide is refused; NaN detection still names task and quantity."""
    import jax
    from conftest import FakeTaskEnv

    from camrl_jax.config import ConfigError
    from camrl_jax.train import NonFiniteError, make_trainer

    assert len(jax.devices()) == 4, jax.devices()
    for algo in ("distral", "camrl"):  # split and replicated leaves; CAMRL's computations
        runs = []
        for devices in (4, 1):
            trainer = make_trainer(config(algo, devices=devices), FakeTaskEnv(num_tasks=T))
            assert trainer.mesh.devices.size == devices
            trainer.prefill()
            records = [trainer.train_epoch(epoch) for epoch in range(2)]
            split = [x for x in jax.tree.leaves(trainer.replay) if x.ndim and x.shape[0] == T]
            assert split and all(len(x.sharding.device_set) == devices for x in split)
            runs.append((host_leaves(trainer.state), records))
            trainer.close()
        (state4, rec4), (state1, rec1) = runs
        # CAMRL's transfer matrix sums over tasks, in another order when sharded: Adam turns
        # float noise in a near-zero gradient into up to lr-sized steps.
        assert_close_leaves(state4, state1, f"{algo} state", 1e-4 if algo == "camrl" else 1e-5)
        for r4, r1 in zip(rec4, rec1):
            assert r4["mode"] == r1["mode"]
            np.testing.assert_allclose(r4["train_return"], r1["train_return"], rtol=1e-4)
            np.testing.assert_allclose(r4["critic_loss"], r1["critic_loss"], rtol=1e-3)
        if algo == "camrl":
            assert [r["mode"] for r in rec4] == ["parallel", "curriculum"]
    # The default device count: all 4 for stacked agents, 1 for a shared network on the CPU.
    for algo, devices in (("sac", 4), ("mtsac", 1)):
        trainer = make_trainer(config(algo), FakeTaskEnv(num_tasks=T))
        assert trainer.mesh.devices.size == devices, (algo, trainer.mesh)
    try:
        make_trainer(config("sac", devices=3), FakeTaskEnv(num_tasks=T))
    except ConfigError as e:
        assert "devices=3 does not divide the 4 tasks" in str(e) and "1, 2, 4" in str(e), e
    else:
        raise AssertionError("devices=3 with 4 tasks was not refused")
    trainer = make_trainer(config("sac", devices=4), FakeTaskEnv(num_tasks=T, nan_after=17))
    trainer.prefill()
    try:
        trainer.train_epoch(0)
    except NonFiniteError as e:
        assert "non-finite reward in task 'fake-1'" in str(e), e
    else:
        raise AssertionError("the NaN reward was not detected")
    print("ok")


def run(out: str, process_id: int | None = None, processes: int = 1, port: int = 0) -> None:
    """Train Distral (per-task learners split over the devices, `pi_0` replicated: its gradient
    is reduced across the processes) on 4 fake tasks into `out/<algo>`, save the final
    parameters as `out/<algo>.npz` (process 0). Several processes each step their own 2 tasks."""
    from conftest import FakeTaskEnv

    from camrl_jax import distributed

    if process_id is not None:
        distributed.initialize(f"127.0.0.1:{port}", processes, process_id)
    from camrl_jax.train import Trainer

    for algo in ALGOS_ACROSS_PROCESSES:
        cfg = config(algo, out=str(Path(out) / algo), epochs=2)
        env = FakeTaskEnv(num_tasks=T, tasks=distributed.process_task_slice(T))
        trainer = Trainer(cfg, env)
        assert trainer.mesh.devices.size == 2 and trainer.env.num_tasks == T // processes
        trainer.run(Path(cfg.out))
        leaves = host_leaves(distributed.fetch(trainer.state))
        if distributed.is_main():
            np.savez(Path(out) / f"{algo}.npz", *leaves)
        trainer.close()
    print("ok")


if __name__ == "__main__":
    mode, *args = sys.argv[1:]
    if mode == "sharded":
        sharded()
    else:
        run(args[0], *map(int, args[1:]))
