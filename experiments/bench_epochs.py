"""`bench.py epochs`: CAMRL's parallel and curriculum epochs of one run, alternately, and where
a curriculum epoch's time goes.

Both kinds are whole epochs of Algorithm 1 as `CAMRLSchedule.epoch` runs them (the indicator,
the epoch, the bookkeeping and the mutual evaluation), with the mode forced instead of drawn.
One JSON line: the medians `parallel_epoch_s`, `curriculum_epoch_s` and their ratio
`curriculum_over_parallel`; the medians per epoch of its parts: `mutual_eval_s` (both kinds),
in curriculum epochs `position_s` (selection and Frank-Wolfe, T calls), `task_collect_s`
(acting and env stepping of the task in training) and `task_update_s` (its G-update steps and
the rest of `train_task`).
"""

from __future__ import annotations

import statistics
import time
from collections import defaultdict
from functools import wraps


class PartTimer:
    """Seconds spent in wrapped methods, summed per part until `take`."""

    def __init__(self):
        self.seconds = defaultdict(float)

    def wrap(self, owner, method: str, part: str, block: bool = False) -> None:
        """Time `owner.method` as `part` (`block`: wait for its JAX outputs, so that the time
        of the work it dispatched is its own)."""
        import jax

        inner = getattr(owner, method)

        @wraps(inner)
        def timed(*args, **kwargs):
            start = time.perf_counter()
            out = inner(*args, **kwargs)
            if block:
                jax.block_until_ready(out)
            self.seconds[part] += time.perf_counter() - start
            return out

        setattr(owner, method, timed)

    def take(self) -> dict:
        parts, self.seconds = dict(self.seconds), defaultdict(float)
        return parts


def bench_epochs(args, env=None, **changes) -> dict:
    """Prefill, one epoch of each kind to compile, then `args.rounds` pairs of a parallel and a
    curriculum epoch of the same run (its state carries on from epoch to epoch). `env` and
    `changes` (config fields) are the tests'."""
    from camrl_jax.config import TrainConfig
    from camrl_jax.train import build_parts

    cfg = TrainConfig(
        tasks=args.tasks,
        algo="camrl",
        envs=args.envs,
        prefill=args.prefill,
        overlap=not args.no_overlap,
        progress=False,
        epochs=1000,
    ).replace(**changes)
    run = build_parts(cfg, env)
    try:
        schedule, timer = run.schedule, PartTimer()
        timer.wrap(schedule, "mutual_evaluation", "mutual_eval_s")
        timer.wrap(schedule, "_position", "position_s", block=True)
        timer.wrap(schedule.positions, "collect_task", "task_collect_s")
        timer.wrap(schedule.positions, "train_task", "train_task_s")
        run.loop.prefill()
        mode = {"curriculum": False}
        schedule.curriculum = lambda epoch, i_mul: mode["curriculum"]
        epochs = {"parallel": [], "curriculum": []}
        parts = {"parallel": [], "curriculum": []}
        epoch = 0
        for round_ in range(args.rounds + 1):  # round 0 compiles
            for kind in ("parallel", "curriculum"):
                mode["curriculum"] = kind == "curriculum"
                start = time.perf_counter()
                schedule.epoch(epoch)  # (an epoch waits for its last update)
                elapsed = time.perf_counter() - start
                epoch += 1
                taken = timer.take()
                if round_:
                    epochs[kind].append(elapsed)
                    parts[kind].append(taken)
        num_tasks, devices = run.ctx.num_tasks, run.ctx.mesh.devices.size
    finally:
        run.close()
    median = lambda xs: round(statistics.median(xs), 3)

    def part(kind, name):
        return median([p.get(name, 0.0) for p in parts[kind]])

    curriculum = {
        "position_s": part("curriculum", "position_s"),
        "task_collect_s": part("curriculum", "task_collect_s"),
        "task_update_s": round(
            part("curriculum", "train_task_s") - part("curriculum", "task_collect_s"), 3
        ),
    }
    parallel_s, curriculum_s = median(epochs["parallel"]), median(epochs["curriculum"])
    return {
        "bench": "epochs",
        "tasks": args.tasks,
        "num_tasks": num_tasks,
        "devices": devices,
        "envs": args.envs,
        "overlap": cfg.overlap,
        "rounds": args.rounds,
        "steps_per_epoch": cfg.steps_per_epoch,
        "parallel_epoch_s": parallel_s,
        "curriculum_epoch_s": curriculum_s,
        "curriculum_over_parallel": round(curriculum_s / parallel_s, 3),
        "parallel_mutual_eval_s": part("parallel", "mutual_eval_s"),
        "curriculum_mutual_eval_s": part("curriculum", "mutual_eval_s"),
        "curriculum_parts": curriculum,
        "parallel_epochs_s": [round(x, 3) for x in epochs["parallel"]],
        "curriculum_epochs_s": [round(x, 3) for x in epochs["curriculum"]],
    }
