"""Throughput benchmarks; each prints one JSON line. Ratios are what matter on noisy machines.

    python experiments/bench.py update --tasks 10 --batch 128 [--torch-peer ~/torch-peer/bin/python]
    python experiments/bench.py update --tasks 10 --algo all
    python experiments/bench.py train --tasks mt10 --seconds 30
    python experiments/bench.py camrl --tasks 50
    python experiments/bench.py brax --tasks cheetah-vel
    python experiments/bench.py epochs --tasks mt10

`update`: task-updates/s of the jitted T-task update (one update of T tasks = T task-updates)
of `--algo` (default `sac`; a comma-separated list or `all` measures every algorithm one after
another in the same run, with ratios to `sac`; CAMRL's parallel-mode update is `sac`'s, its
curriculum bookkeeping is `camrl`). With `--torch-peer PYTHON` it also runs
`../shared/bench/torch_peer_sac.py` with that interpreter right after, in the same run, and
reports the ratio.

`camrl`: one curriculum position's bookkeeping (selection + Frank-Wolfe) against the K
single-task updates that follow it.

`brax` and `train` (`experiments/bench_loops.py`): the on-device Brax epoch against the host
loop, and the host loop end to end against its parts alone.

`epochs`: CAMRL's parallel and curriculum epochs of one run, alternately, and the parts of a
curriculum epoch (`experiments/bench_epochs.py`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from bench_loops import bench_brax, bench_train, timed

from camrl_jax.config import ALGOS
from camrl_jax.sharding import use_all_cpu_cores

PEER = Path(__file__).resolve().parents[1] / ".." / "shared" / "bench" / "torch_peer_sac.py"


UPDATE_ALGOS = tuple(a for a in ALGOS if a != "camrl")  # camrl's update is sac's


def _random_replay(t: int, capacity: int, obs_dim: int, act_dim: int):
    """A full replay buffer of random continuous transitions, `[T, capacity, ...]`."""
    import jax
    import jax.numpy as jnp

    from camrl_jax import replay as rb

    keys = jax.random.split(jax.random.key(1), 3)
    data = rb.Transition(
        obs=jax.random.normal(keys[0], (t, capacity, obs_dim)),
        action=jax.random.uniform(keys[1], (t, capacity, act_dim), minval=-1, maxval=1),
        reward=jax.random.normal(keys[2], (t, capacity)),
        next_obs=jax.random.normal(keys[0], (t, capacity, obs_dim)) * 0.5,
        terminal=jnp.zeros((t, capacity)),
    )
    return rb.ReplayState(data, jnp.zeros(t, jnp.int32), jnp.full(t, capacity, jnp.int32))


def _update_runner(algo: str, args, mesh):
    """`(run, updates_per_call)`: `run()` does one jitted update call of `algo` on random data
    (T tasks, Meta-World-sized spaces) and blocks; AC updates on random rollouts of its
    `n_steps`, one update per call as in its trainer."""
    import types

    import jax

    from camrl_jax.algorithms import make_learner
    from camrl_jax.config import SACConfig, TrainConfig
    from camrl_jax.sharding import shard_tasks

    t, obs_dim, act_dim = args.tasks, args.obs_dim, args.act_dim
    cfg = TrainConfig(algo=algo, sac=SACConfig(batch_size=args.batch))
    spec = types.SimpleNamespace(
        num_tasks=t, obs_dim=obs_dim, act_dim=act_dim, discrete=False, image_shape=None,
        image_prestrided=False,
    )  # fmt: skip
    box = {"i": 0}
    if algo == "ac":
        from camrl_jax.baselines.ac import Rollout

        ac = make_learner(cfg, spec)
        box["state"] = ac.shard(ac.init(jax.random.key(0), t), mesh)
        n, keys = cfg.ac.n_steps, jax.random.split(jax.random.key(2), 4)
        rollout = Rollout(
            jax.random.normal(keys[0], (t, n, obs_dim)),
            jax.random.normal(keys[1], (t, n, act_dim)),
            jax.random.normal(keys[2], (t, n)),
            jax.random.normal(keys[3], (t, n, obs_dim)),
            jax.numpy.zeros((t, n)),
            jax.numpy.zeros((t, n)),
        )
        rollout = shard_tasks(rollout, mesh)
        step, data, per_call = jax.jit(ac.update, donate_argnums=0), rollout, 1
    else:
        agent = make_learner(cfg, spec)
        box["state"] = agent.shard(agent.init(jax.random.key(0), t, None), mesh)
        data = shard_tasks(_random_replay(t, 10_000, obs_dim, act_dim), mesh)
        step = jax.jit(agent.make_update(args.batch, args.updates), donate_argnums=0)
        per_call = args.updates

    def run():
        box["state"], _ = step(box["state"], data, jax.random.key(box["i"]))
        box["i"] += 1
        jax.block_until_ready(box["state"])

    return run, per_call


def bench_update(args) -> dict:
    """Task-updates/s of each algorithm in `--algo` (comma-separated, or `all`), measured one
    after another in this run, with each one's ratio to `sac` when `sac` is among them."""
    from camrl_jax.sharding import task_mesh

    algos = UPDATE_ALGOS if args.algo == "all" else tuple(args.algo.split(","))
    unknown = [a for a in algos if a not in UPDATE_ALGOS]
    if unknown:
        raise SystemExit(f"error: unknown --algo {unknown}; valid: {', '.join(UPDATE_ALGOS)}, all")
    t = args.tasks
    mesh = task_mesh(t, args.devices or 0)
    rates = {}
    for algo in algos:
        run, per_call = _update_runner(algo, args, mesh)
        calls, elapsed = timed(run, args.seconds)
        rates[algo] = round(calls * per_call * t / elapsed, 1)
    out = {
        "bench": "update",
        "tasks": t,
        "batch": args.batch,
        "updates_per_call": args.updates,
        "devices": mesh.devices.size,
        "task_updates_per_s": rates[algos[0]] if len(algos) == 1 else rates,
    }
    if "sac" in rates and len(algos) > 1:
        out["ratio_to_sac"] = {a: round(r / rates["sac"], 3) for a, r in rates.items()}
    if args.torch_peer:
        cmd = [
            args.torch_peer,
            str(PEER.resolve()),
            "--tasks",
            str(t),
            "--batch",
            str(args.batch),
            "--seconds",
            str(args.seconds),
        ]
        peer = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        out["torch_peer_task_updates_per_s"] = peer["task_updates_per_s"]
        if "sac" in rates:
            out["speedup_vs_torch_peer"] = round(rates["sac"] / peer["task_updates_per_s"], 2)
    return out


def bench_camrl(args) -> dict:
    """Time of one curriculum position's bookkeeping (selection + Frank-Wolfe, one compiled
    call) against the K single-task regularised updates that follow it (the update part of the
    position's training; env stepping only adds to it)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from camrl_jax import replay as rb
    from camrl_jax.camrl.curriculum import (
        init_camrl_state,
        make_position_step,
        make_regulariser,
        make_task_step,
    )
    from camrl_jax.config import CAMRLConfig, SACConfig
    from camrl_jax.sac import make_sac

    t, obs_dim, act_dim, k_steps, g = args.tasks, 39, 4, args.steps, 50
    cfg, sac = CAMRLConfig(), make_sac(SACConfig(), obs_dim, act_dim, independent_init=True)
    agents = sac.init_stacked(jax.random.key(0), t)
    camrl = init_camrl_state(t)
    rng = np.random.default_rng(0)
    perf = np.where(rng.uniform(size=(t, t)) < 0.3, rng.normal(size=(t, t)), np.nan)
    camrl = camrl.replace(performance=jnp.asarray(perf, jnp.float32))
    position = make_position_step(cfg, has_prior=False)
    loss, prior, states = (
        jnp.asarray(rng.normal(size=t), jnp.float32),
        jnp.zeros(t),
        jnp.zeros((1, obs_dim)),
    )
    trained = np.zeros(t, bool)
    trained[: t // 2] = True  # mid-epoch: half the tasks trained
    masks = (jnp.asarray(trained), jnp.asarray(~trained))
    box = {}

    def run_position():
        box["out"] = position(camrl, agents, loss, prior, *masks, states)
        jax.block_until_ready(box["out"])

    calls, pos_s = timed(run_position, args.seconds)
    omega_inputs = box["out"][2]
    data = rb.Transition(
        jnp.ones((t, 1000, obs_dim)),
        jnp.zeros((t, 1000, act_dim)),
        jnp.ones((t, 1000)),
        jnp.ones((t, 1000, obs_dim)),
        jnp.zeros((t, 1000)),
    )
    replay = rb.ReplayState(data, jnp.zeros(t, jnp.int32), jnp.full(t, 1000, jnp.int32))
    sac_cfg = SACConfig()
    sac_reg = make_sac(sac_cfg, obs_dim, act_dim, make_regulariser(cfg), independent_init=True)
    task_step = make_task_step(sac_reg, sac_cfg.batch_size, g)
    box["agents"] = agents

    def run_training():  # K updates of one task, as after one position
        for i in range(k_steps // g):
            box["agents"], m = task_step(
                box["agents"], replay, omega_inputs.task, jax.random.key(i), omega_inputs
            )
        jax.block_until_ready(m)

    train_calls, train_s = timed(run_training, args.seconds)
    position_ms, training_ms = 1e3 * pos_s / calls, 1e3 * train_s / train_calls
    return {
        "bench": "camrl",
        "tasks": t,
        "fw_iters": cfg.fw_iters,
        "k_steps": k_steps,
        "position_ms": round(position_ms, 2),
        "task_training_updates_ms": round(training_ms, 1),
        "position_fraction_of_training": round(position_ms / training_ms, 4),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="bench", required=True)
    u = sub.add_parser("update", help="task-updates/s of the vmapped multi-task update")
    u.add_argument(
        "--algo", default="sac", help=f"{', '.join(UPDATE_ALGOS)} (comma-separated) or all"
    )
    u.add_argument("--tasks", type=int, default=10)
    u.add_argument("--batch", type=int, default=128)
    u.add_argument("--obs-dim", type=int, default=39)
    u.add_argument("--act-dim", type=int, default=4)
    u.add_argument("--updates", type=int, default=50, help="updates per jitted call (G)")
    u.add_argument("--seconds", type=float, default=20.0)
    u.add_argument("--devices", type=int, default=None, help="task-axis devices (default all)")
    u.add_argument("--torch-peer", help="python of a venv with torch: also run the torch peer")
    c = sub.add_parser("camrl", help="curriculum position bookkeeping vs the K-step training")
    c.add_argument("--tasks", type=int, default=50)
    c.add_argument("--steps", type=int, default=500, help="K env steps (= updates) per task")
    c.add_argument("--seconds", type=float, default=10.0)
    c.add_argument("--devices", type=int, default=None)
    t = sub.add_parser("train", help="end-to-end env-steps/s against env-only and update-only")
    t.add_argument("--tasks", default="mt10")
    t.add_argument("--envs", default="async")
    t.add_argument("--seconds", type=float, default=30.0)
    t.add_argument("--prefill", type=int, default=1000)
    t.add_argument("--devices", type=int, default=None, help="host devices (default: cores)")
    t.add_argument(
        "--cpu-acting-device", action="store_true", help="one more host device for acting"
    )
    b = sub.add_parser("brax", help="on-device Brax epoch vs the host-stepped loop")
    b.add_argument("--tasks", default="cheetah-vel")
    b.add_argument("--steps", type=int, default=500, help="env steps per task per epoch")
    b.add_argument("--seconds", type=float, default=30.0)
    b.add_argument("--prefill", type=int, default=1000)
    b.add_argument("--devices", type=int, default=None, help="host devices (default: cores)")
    e = sub.add_parser("epochs", help="CAMRL's parallel against its curriculum epochs")
    e.add_argument("--tasks", default="mt10")
    e.add_argument("--envs", default="async")
    e.add_argument("--rounds", type=int, default=3, help="timed pairs of epochs (after one)")
    e.add_argument("--prefill", type=int, default=1000)
    e.add_argument("--no-overlap", action="store_true", help="OVERLAP=0")
    e.add_argument("--devices", type=int, default=None, help="host devices (default: cores)")
    args = p.parse_args(argv)
    use_all_cpu_cores(args.devices, getattr(args, "cpu_acting_device", False))
    benches = {"update": bench_update, "camrl": bench_camrl, "train": bench_train}
    if args.bench == "epochs":
        from bench_epochs import bench_epochs

        benches["epochs"] = bench_epochs
    run = {**benches, "brax": bench_brax}[args.bench]
    result = run(args)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
