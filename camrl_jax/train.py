"""`train(cfg)`: one run from its config, composed of the parts of `camrl_jax.loop`.

`build_parts` builds a run's parts (`RunParts`; their interfaces: `camrl_jax.loop.parts`): a
`RunContext` (the tasks, environments, mesh, keys, counters and checks), a learner (replay-backed
`Agent` or the rollout-backed `ac`), an env loop (host-stepped, or on device for a pure-JAX suite
such as Brax unless `cfg.on_device` is off) and a schedule (parallel mode, or CAMRL's Algorithm
1, `camrl_jax.camrl.schedule`), each from the factories of `cfg.algo`'s row of the registry
(`camrl_jax.algorithms`). `train` validates the config, checks and claims the run directory once,
refuses a bad device count before any environment is built, resumes a run directory that holds
a checkpoint, trains the epochs (after the random prefill, or `camrl_jax.imitation`'s phase),
writes the run directory (`Recorder`) and turns a signal into a checkpoint at the epoch's end
(`camrl_jax.interrupt`). `camrl_jax/loop/README.md` draws the parts and the counters' order.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from camrl_jax import distributed
from camrl_jax.algorithms import ALGORITHMS, MULTI_PROCESS_ALGOS, make_learner
from camrl_jax.camrl.prior import load_prior
from camrl_jax.checkpoint import Checkpointer, abstract, check_compatible
from camrl_jax.config import RESUMABLE_FIELDS, ConfigError, TrainConfig, validate
from camrl_jax.envs import TASK_SETS, TaskEnv, get_task_set
from camrl_jax.errors import NonFiniteError  # re-exported: `from camrl_jax.train import`
from camrl_jax.imitation import check_demos, env_demos
from camrl_jax.interrupt import RunInterrupted, StopRequest
from camrl_jax.loop.context import RunContext, suite_of
from camrl_jax.loop.device import DeviceEnvLoop
from camrl_jax.loop.host import HostEnvLoop
from camrl_jax.loop.learner import ReplayLearner
from camrl_jax.loop.parts import EnvLoop, Learner, Schedule
from camrl_jax.loop.recorder import Recorder
from camrl_jax.run_dir import (
    check_run_dir,
    claim_run_dir,
    has_checkpoint,
    keep_metrics_before,
    latest_epoch,
    run_dir_for,
)
from camrl_jax.run_log import provenance, record_start
from camrl_jax.sharding import local_rows

__all__ = ["NonFiniteError", "RunParts", "build_parts", "run_parts", "train"]

# `ckpt_every=0`: after the first epoch, then after the first epoch this long after the last
CKPT_SECONDS = 600.0
# Record fields that differ between identical runs.
WALL_CLOCK_FIELDS = ("time", "wall_time", "env_steps_per_s", "eval_time")
# The suites a multi-process run supports (the algorithms: `algorithms.MULTI_PROCESS_ALGOS`):
# host-stepped suites whose tasks can be built apart.
MULTI_PROCESS_SUITES = ("metaworld", "atari")


@dataclasses.dataclass(frozen=True)
class RunParts:
    """One run's parts (module docstring). `demos`: each task's demonstrations for the
    imitation phase (None: a random prefill, or a resumed run). `close()` (or leaving a `with`
    block) closes the environments."""

    cfg: TrainConfig
    ctx: RunContext
    learner: Learner
    loop: EnvLoop
    schedule: Schedule
    demos: list | None = None

    def close(self) -> None:
        self.ctx.env.close()

    def __enter__(self) -> RunParts:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def build_parts(
    cfg: TrainConfig, env: TaskEnv | None = None, replay_capacity: int | None = None
) -> RunParts:
    """The parts of a run of `cfg` (validated here) over `env` (None: the config's environments,
    built here and closed by `RunParts.close`, also when a part fails to build).
    `replay_capacity` overrides the config's: a resumed run keeps its checkpoint's, and does
    not read the demonstrations again (it has imitated)."""
    cfg = validate(cfg, tuple(TASK_SETS))
    if distributed.process().count > 1:
        check_multi_process(cfg)
    row = ALGORITHMS[cfg.algo]
    ctx = RunContext(cfg, env, shared_network=row.shared_network)
    try:
        resumed = replay_capacity is not None
        demos = None
        if cfg.demos and not resumed:
            demos = env_demos(cfg.demos, ctx.env, ctx.task_names)
        made = make_learner(cfg, ctx.env, ctx.num_tasks)
        learner = row.learner(ctx, made, replay_capacity, demos)
        on_device = (
            isinstance(learner, ReplayLearner) and cfg.on_device and ctx.env.device_env is not None
        )
        loop = (DeviceEnvLoop if on_device else HostEnvLoop)(ctx, learner)
        schedule = row.schedule(ctx, learner, loop)
    except Exception:
        ctx.env.close()  # no orphaned environment workers
        raise
    return RunParts(cfg, ctx, learner, loop, schedule, demos)


def train(cfg: TrainConfig, env: TaskEnv | None = None) -> Path:
    """Train one run from `cfg` and return its run directory. A directory with a checkpoint is
    resumed from its latest one: `metrics.jsonl` keeps the epochs before it and the run goes on
    from there. One process stops on a signal at an epoch's end with a checkpoint, raising
    `RunInterrupted`."""
    if distributed.process().count > 1 and not cfg.out:
        raise ConfigError("a multi-process run needs OUT: every process writes the same run")
    cfg = validate(cfg, tuple(TASK_SETS))
    run_dir = check_run_dir(run_dir_for(cfg))
    if env is None:  # refuse what does not fit cfg.tasks before their envs are built
        check_devices_divide(cfg.devices, len(get_task_set(cfg.tasks).tasks), cfg.tasks)
        check_prior(cfg, get_task_set(cfg.tasks).tasks)
    saved = saved_host(cfg, run_dir) if has_checkpoint(run_dir) else None
    if cfg.demos and saved is None and env is None:  # (a resumed run has imitated)
        check_demos(cfg.demos, get_task_set(cfg.tasks).tasks)
    distributed.barrier("run directory checked")  # before process 0 writes into it
    if distributed.is_main():
        claim_run_dir(run_dir)
    # One process stops on a signal at an epoch's end; several would have to agree first.
    stop = StopRequest() if distributed.process().count == 1 else None
    capacity = None if saved is None else int(saved["replay_capacity_per_task"])
    with stop or contextlib.nullcontext():
        try:
            with build_parts(cfg, env, replay_capacity=capacity) as parts:
                return _run_parts(parts, run_dir, saved is not None, stop or StopRequest())
        except RunInterrupted as e:  # (a second signal: raised wherever the run was)
            e.run_dir, e.epoch = run_dir, latest_epoch(run_dir) if e.epoch is None else e.epoch
            raise


def run_parts(
    parts: RunParts, run_dir: Path, resumed: bool = False, stop: StopRequest | None = None
) -> Path:
    """What `train` does once it has built the parts: restore a `resumed` run from the latest
    checkpoint in `run_dir`, record its start and train its epochs there; return `run_dir`.
    For a tool or a test that reaches into a part before the run (`train` checks the
    directory; this only creates it)."""
    if distributed.is_main():
        claim_run_dir(run_dir)
    return _run_parts(parts, run_dir, resumed, stop or StopRequest())


def _run_parts(parts: RunParts, run_dir: Path, resumed: bool, stop: StopRequest) -> Path:
    """`run_parts` in a claimed `run_dir`."""
    ctx = parts.ctx
    recorder = Recorder(run_dir, ctx.task_names)
    try:
        if resumed:
            restore(parts, recorder.checkpointer)
            if distributed.is_main():
                keep_metrics_before(run_dir / "metrics.jsonl", ctx.epoch)
                print(f"resuming {run_dir} after epoch {ctx.epoch}", file=sys.stderr)
        first = None  # the first start's provenance, which config.json keeps
        if distributed.is_main():
            config = dataclasses.asdict(parts.cfg)
            first = record_start(run_dir, config, ctx.epoch if resumed else None)
        recorder.open(describe(parts, first))
        run_epochs(parts, recorder, resumed, stop)
    finally:
        recorder.close()
    return run_dir


def run_epochs(parts: RunParts, recorder: Recorder, resumed: bool, stop: StopRequest) -> None:
    """The epochs from `ctx.epoch` on (after the prefill or the imitation phase unless
    `resumed`): train, evaluate on schedule, record, checkpoint."""
    cfg, ctx, learner, loop = parts.cfg, parts.ctx, parts.learner, parts.loop
    ctx.progress = progress = _progress(cfg, ctx.num_tasks, ctx.epoch, recorder.main)
    start, last_save = time.perf_counter() - ctx.wall_time, time.perf_counter()
    try:
        if not resumed and parts.demos is not None:
            record = imitation_phase(parts)
            elapsed = time.perf_counter() - start
            recorder.record_epoch({**record, "env_steps": ctx.env_steps, "wall_time": elapsed})
        elif not resumed and learner.kind == "replay":  # (on-policy learners do not prefill)
            loop.prefill()
        for epoch in range(ctx.epoch, cfg.epochs):
            record = {"epoch": epoch, **parts.schedule.epoch(epoch), **ctx.env.epoch_metrics()}
            record.update(learner.diagnostics(epoch))
            last = epoch == cfg.epochs - 1
            if last or (epoch + 1) % cfg.eval_every == 0:
                episodes = cfg.final_eval_episodes if last else cfg.eval_episodes
                record.update(timed_evaluation(loop, episodes))
            restarts = log_worker_restarts(ctx, recorder, epoch)
            if restarts:
                record["worker_restarts"] = restarts
            elapsed = time.perf_counter() - start
            record.update(
                env_steps=ctx.env_steps,
                wall_time=elapsed,
                env_steps_per_s=ctx.env_steps * ctx.num_tasks / elapsed,
            )
            recorder.record_epoch(record)
            ctx.epoch, ctx.wall_time = epoch + 1, elapsed
            due = checkpoint_due(epoch, cfg.ckpt_every, time.perf_counter() - last_save)
            stopping = stop.signum is not None and not last
            if due or last or stopping:
                recorder.save(ctx.epoch, checkpoint_arrays(parts), checkpoint_host(parts))
                last_save = time.perf_counter()
            progress.set_postfix(epoch=epoch + 1)
            if stopping:
                raise RunInterrupted(
                    stop.signum, saved=True, run_dir=recorder.run_dir, epoch=ctx.epoch
                )
    finally:
        progress.close()


def timed_evaluation(loop: EnvLoop, episodes: int) -> dict:
    """`eval_return`, `eval_success` (`[T]` each), `eval_episodes` and `eval_time` of
    `episodes` deterministic episodes per task."""
    began = time.perf_counter()
    mean_return, success = loop.evaluate(episodes)
    return {
        "eval_return": mean_return,
        "eval_success": success,
        "eval_episodes": episodes,
        "eval_time": time.perf_counter() - began,
    }


def imitation_phase(parts: RunParts) -> dict:
    """The imitation phase (`camrl_jax.imitation`, instead of the prefill) and the evaluation
    of its policies: the record of epoch -1 (without its timing)."""
    record = {"epoch": -1, "mode": "imitation", **parts.learner.imitate(parts.demos)}
    return {**record, **timed_evaluation(parts.loop, parts.cfg.eval_episodes)}


def log_worker_restarts(ctx: RunContext, recorder: Recorder, epoch: int) -> int:
    """Log this epoch's env-worker restarts (`TaskEnv.pop_worker_restarts`); return how many
    there were over all processes."""
    events = ctx.env.pop_worker_restarts()
    several = ctx.processes > 1
    recorder.log_events(epoch, events, distributed.process().index if several else None)
    return int(ctx.gather(np.array([len(events)])).sum())


# --- checkpoints ------------------------------------------------------------------------------
def checkpoint_arrays(parts: RunParts) -> dict:
    """The arrays a resume needs: the learner's (agents with their optimiser states, the replay
    buffer), the observations to act on next and the schedule's. (The JAX keys follow from the
    seed; their counters are in `checkpoint_host`.)"""
    ctx = parts.ctx
    obs = np.asarray(ctx.obs) if ctx.processes == 1 else ctx.to_mesh(ctx.obs)
    return {
        **parts.learner.checkpoint_arrays(),
        "obs": obs,
        **parts.schedule.checkpoint_arrays(),
    }


def checkpoint_host(parts: RunParts) -> dict:
    """The JSON part of a checkpoint: counters, RNG states, running episode statistics, the
    environments' state (None if the suite cannot save it) and the config."""
    ctx = parts.ctx
    return {
        **ctx.counters(),
        # Several processes: each env's state stays with its process; a resume restarts the
        # episodes.
        "env": ctx.env.get_state() if ctx.processes == 1 else None,
        "task_names": list(ctx.task_names),
        "replay_capacity_per_task": parts.learner.capacity,
        "config": dataclasses.asdict(parts.cfg),
        **parts.schedule.checkpoint_host(),
    }


def restore(parts: RunParts, checkpointer: Checkpointer) -> None:
    """Continue from the latest checkpoint (its config checked by `saved_host`): load
    everything `checkpoint_arrays` and `checkpoint_host` saved."""
    ctx, learner = parts.ctx, parts.learner
    like = abstract(checkpoint_arrays(parts))
    learner.free()  # free the fresh arrays before reading the saved ones
    arrays, host = checkpointer.restore(None, like)
    learner.load(arrays)
    ctx.obs = np.array(local_rows(arrays["obs"]))  # a writable host copy
    ctx.load_counters(host)
    if host["env"] is None and distributed.is_main():
        why = (
            "a multi-process run keeps no env states"
            if ctx.processes > 1
            else f"{type(ctx.env).__name__} cannot save its state"
        )
        print(f"warning: {why}; the resumed run restarts every episode", file=sys.stderr)
    parts.loop.load_env_state(host["env"])
    parts.schedule.load(arrays, host)


def describe(parts: RunParts, first_provenance: dict | None = None) -> dict:
    """What `config.json` records: the config, the tasks, the resolved sizes and the provenance
    of the run's first start (`first_provenance`; None: this process's)."""
    ctx, learner = parts.ctx, parts.learner
    return {
        "config": dataclasses.asdict(parts.cfg),
        "task_names": list(ctx.task_names),
        "replay_capacity_per_task": learner.capacity,
        "replay_bytes": learner.replay_bytes,
        "devices": [str(d) for d in ctx.mesh.devices.flat],
        "acting_device": str(learner.policies.device or "the task mesh"),
        "processes": ctx.processes,
        "provenance": first_provenance or provenance(),
        **parts.schedule.describe(),
        **({"loop": "on-device"} if parts.loop.kind == "device" else {}),
    }


def check_prior(cfg: TrainConfig, task_names) -> None:
    """ConfigError unless CAMRL's prior ranking (if any) ranks every one of `task_names`."""
    if cfg.algo == "camrl" and cfg.camrl.prior:
        load_prior(cfg.camrl.prior, task_names)


def check_multi_process(cfg: TrainConfig) -> None:
    """ConfigError unless a multi-process run supports `cfg.algo` on `cfg.tasks`' suite."""
    if cfg.algo not in MULTI_PROCESS_ALGOS or suite_of(cfg) not in MULTI_PROCESS_SUITES:
        raise ConfigError(
            f"a multi-process run supports the algorithms {', '.join(MULTI_PROCESS_ALGOS)} on "
            f"the suites {', '.join(MULTI_PROCESS_SUITES)}; got algo {cfg.algo!r} on "
            f"{cfg.tasks!r} (run it in one process)"
        )
    if cfg.demos:
        raise ConfigError("the imitation phase (demos) runs in one process; run it in one")


def saved_host(cfg: TrainConfig, run_dir: Path) -> dict:
    """The JSON part of the latest checkpoint in `run_dir` (its per-task replay capacity: an
    automatic one depends on `epochs`, which a resumed run may change), after checking that its
    config fits `cfg` and `cfg.epochs` keeps its epochs, before any environment is built."""
    with Checkpointer(run_dir) as checkpointer:
        _, host = checkpointer.restore_host()
    check_compatible(host["config"], cfg, RESUMABLE_FIELDS, TrainConfig())
    check_epochs_after(run_dir, host["epoch"], cfg.epochs)
    return host


def check_devices_divide(devices: int, num_tasks: int, tasks: str) -> None:
    """ConfigError unless `devices` (0: any) divides the task count, checked before any env is
    built (`sharding.task_mesh` checks it again with the devices there are)."""
    if devices and num_tasks % devices:
        divisors = ", ".join(str(k) for k in range(1, num_tasks + 1) if num_tasks % k == 0)
        raise ConfigError(
            f"devices={devices} does not divide the {num_tasks} tasks of {tasks!r} (a task lives "
            f"on one device); valid choices: {divisors} (or 0 = the largest available)"
        )


def check_epochs_after(run_dir: Path, done: int, epochs: int) -> None:
    """ConfigError unless a resume's `epochs` keeps the `done` epochs of its checkpoint."""
    if done > epochs:
        raise ConfigError(
            f"the checkpoint in {run_dir} is after epoch {done}; epochs={epochs} would drop "
            f"epochs already trained: choose epochs >= {done}"
        )


def checkpoint_due(epoch: int, ckpt_every: int, since_save: float) -> bool:
    """Whether the run checkpoints after `epoch` (0-based; the last one always does): after the
    first epoch, so that none is lost; then every `ckpt_every` epochs, or with `ckpt_every=0`
    after the first epoch ending `CKPT_SECONDS` or more after the last save (`since_save`)."""
    if epoch == 0:
        return True
    return (epoch + 1) % ckpt_every == 0 if ckpt_every else since_save >= CKPT_SECONDS


def _progress(cfg: TrainConfig, num_tasks: int, done_epochs: int = 0, enabled: bool = True):
    from tqdm import tqdm

    per_epoch = cfg.steps_per_epoch * num_tasks
    return tqdm(
        total=cfg.epochs * per_epoch,
        initial=done_epochs * per_epoch,
        unit="step",
        unit_scale=True,
        disable=not (cfg.progress and enabled),
        desc=f"{cfg.algo} {cfg.tasks}",
        smoothing=0.1,
    )
