"""`bench.py train` and `bench.py brax`: the training loop end to end, and its parts measured
alone (the shared timers `timed` and `peak_memory_mb` of every `bench.py` benchmark live here).

`train`: end-to-end env-steps/s of the training loop with acting overlapped with learning
(`env_steps_per_s`) and without (`sequential_steps_per_s`), with `env_only_steps_per_s` (random
actions, no learning) and `update_only_steps_per_s` (updates alone, converted to env steps at
the update-to-data ratio), all measured in the same run. Env steps count every task's step.
Each phase also reports the CPU cores it kept busy (this process and its env workers), and
`cpu_bound_ceiling_steps_per_s` is the most any schedule could reach if env stepping and
updates shared the machine's cores at those costs: `cores / (env_core_s + update_core_s)` per
env step.

`brax`: env-steps/s of the on-device Brax epoch against the same suite stepped from Python
through the generic host loop, and env-only rates of both (a jitted scan, a Python loop).
"""

from __future__ import annotations

import resource
import time


def timed(fn, seconds: float) -> tuple[int, float]:
    """Call `fn()` (which blocks until done) repeatedly for about `seconds`; (calls, elapsed)."""
    fn()  # warm-up / compile
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return calls, time.perf_counter() - start


def peak_memory_mb() -> dict:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"peak_rss_mb": round(own, 1), "peak_rss_largest_child_mb": round(children, 1)}


class CoreMeter:
    """CPU seconds of this process and its live children (env workers), via psutil."""

    def __init__(self):
        import psutil

        self.me = psutil.Process()

    def cpu_seconds(self) -> float:
        total = 0.0
        for p in [self.me, *self.me.children(recursive=True)]:
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except Exception:  # a worker that just exited
                pass
        return total


def timed_cores(fn, seconds: float, meter: CoreMeter) -> tuple[int, float, float]:
    """`_timed` plus the cores kept busy meanwhile: `(calls, elapsed, cores)`."""
    fn()
    start_cpu, start = meter.cpu_seconds(), time.perf_counter()
    calls = 0
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    elapsed = time.perf_counter() - start
    return calls, elapsed, (meter.cpu_seconds() - start_cpu) / elapsed


def time_parts(parts, args, meter: CoreMeter, alone: bool) -> dict:
    """Through the parts' public interfaces: with `alone`, the env's steps and the learner's
    update each by itself; then the learner's chunks driven by the env loop."""
    import jax
    import numpy as np

    learner, loop, env, out = parts.learner, parts.loop, parts.ctx.env, {}
    loop.prefill()
    if alone:
        rng = np.random.default_rng(0)
        out["env"] = timed_cores(lambda: env.step(env.random_actions(rng)), args.seconds, meter)
        update = jax.jit(learner.make_update)

        def run_update():
            learner.state, m = update(learner.state, learner.replay, jax.random.key(0))
            jax.block_until_ready(m)

        out["update"] = timed_cores(run_update, args.seconds, meter)
        parts.ctx.obs = env.reset()
    loop.parallel_epoch()  # warm-up, and the next epoch's start (acting refreshed)
    out["chunk"] = timed_cores(lambda: learner.train_chunk(loop), args.seconds, meter)
    learner.fetch_updates()  # the last update (overlap), outside the timing
    return out


def bench_train(args) -> dict:
    """A host-stepped run's parts: the env alone, the learner's update alone, and the chunks of
    the env loop with and without overlap (one run's parts each)."""
    import os

    from camrl_jax.config import TrainConfig
    from camrl_jax.train import build_parts

    cfg = TrainConfig(
        tasks=args.tasks, envs=args.envs, prefill=args.prefill, progress=False, epochs=1000
    )
    meter, rates = CoreMeter(), {}
    for overlap in (True, False):
        with build_parts(cfg.replace(overlap=overlap)) as parts:
            num_tasks, utd = parts.ctx.num_tasks, cfg.updates_per_step
            devices, replay_bytes = parts.ctx.mesh.devices.size, parts.learner.replay_bytes
            acting = str(parts.learner.policies.device)
            timed = time_parts(parts, args, meter, alone=overlap)
        if overlap:
            (env_calls, env_s, env_cores), (upd_calls, upd_s, upd_cores) = (
                timed["env"],
                timed["update"],
            )
        calls, elapsed, cores = timed["chunk"]
        rates[overlap] = (calls * cfg.update_every * num_tasks / elapsed, cores)
    env_only = env_calls * num_tasks / env_s
    update_only = upd_calls * cfg.update_every * utd * num_tasks / upd_s / utd
    (end_to_end, e2e_cores), (sequential, seq_cores) = rates[True], rates[False]
    machine_cores = len(os.sched_getaffinity(0))
    core_s_per_step = env_cores / env_only + upd_cores / update_only
    return {
        "bench": "train",
        "tasks": args.tasks,
        "envs": args.envs,
        "num_tasks": num_tasks,
        "devices": devices,
        "acting_device": acting,
        "update_every": cfg.update_every,
        "env_steps_per_s": round(end_to_end, 1),
        "sequential_steps_per_s": round(sequential, 1),
        "env_only_steps_per_s": round(env_only, 1),
        "update_only_steps_per_s": round(update_only, 1),
        "fraction_of_overlapped": round(end_to_end / min(env_only, update_only), 3),
        "speedup_vs_sequential": round(end_to_end / sequential, 3),
        "cores": machine_cores,
        "env_only_cores": round(env_cores, 2),
        "update_only_cores": round(upd_cores, 2),
        "end_to_end_cores": round(e2e_cores, 2),
        "sequential_cores": round(seq_cores, 2),
        "cpu_bound_ceiling_steps_per_s": round(machine_cores / core_s_per_step, 1),
        "replay_bytes": replay_bytes,
        **peak_memory_mb(),
    }


def bench_brax(args) -> dict:
    """The on-device epoch of a Brax suite against the same suite stepped from Python through the
    generic host loop (`on_device=False`), same config; plus env-only rates of both loops."""
    import jax
    import numpy as np

    from camrl_jax.config import TrainConfig
    from camrl_jax.envs.brax import make_brax_env
    from camrl_jax.train import build_parts

    cfg = TrainConfig(
        tasks=args.tasks, algo="sac", prefill=args.prefill, steps_per_epoch=args.steps,
        progress=False, epochs=1000,
    )  # fmt: skip
    device = build_parts(cfg, make_brax_env(args.tasks, seed=0))
    num_tasks = device.ctx.num_tasks
    device.loop.prefill()
    epoch_calls, epoch_s = timed(device.loop.parallel_epoch, args.seconds)
    on_device = epoch_calls * cfg.steps_per_epoch * num_tasks / epoch_s

    host = build_parts(cfg.replace(on_device=False), make_brax_env(args.tasks, seed=0))
    host.loop.prefill()
    chunk_calls, chunk_s = timed(lambda: host.learner.train_chunk(host.loop), args.seconds)
    host_loop = chunk_calls * cfg.update_every * num_tasks / chunk_s

    rng = np.random.default_rng(0)
    env = host.ctx.env
    host_env_calls, host_env_s = timed(lambda: env.step(env.random_actions(rng)), args.seconds)
    step, n = env.device_env.step, 1000

    @jax.jit
    def scan_random(state, key):
        def body(state, k):
            action = jax.random.uniform(k, (num_tasks, env.act_dim), minval=-1, maxval=1)
            return step(state, action)[0], None

        return jax.lax.scan(body, state, jax.random.split(key, n))[0]

    box = {"state": env.env_state}

    def run_scan():
        box["state"] = jax.block_until_ready(scan_random(box["state"], jax.random.key(0)))

    scan_calls, scan_s = timed(run_scan, args.seconds)
    return {
        "bench": "brax",
        "tasks": args.tasks,
        "num_tasks": num_tasks,
        "steps_per_epoch": cfg.steps_per_epoch,
        "devices": device.ctx.mesh.devices.size,
        "on_device_epoch_steps_per_s": round(on_device, 1),
        "host_loop_steps_per_s": round(host_loop, 1),
        "speedup_on_device_vs_host_loop": round(on_device / host_loop, 2),
        "env_only_on_device_scan_steps_per_s": round(scan_calls * n * num_tasks / scan_s, 1),
        "env_only_host_loop_steps_per_s": round(host_env_calls * num_tasks / host_env_s, 1),
        **peak_memory_mb(),
    }
