"""`train(cfg)`: one run from its config, composed of the parts of `camrl_jax.loop`.

A `Trainer` is a `RunContext` (the tasks, environments, mesh, keys, counters and checks), a
learner (replay-backed `Agent` or the rollout-backed `ac`), an env loop (host-stepped, or on
device for a pure-JAX suite such as Brax unless `cfg.on_device` is off) and a schedule
(parallel mode, or CAMRL's Algorithm 1, `camrl_jax.camrl.schedule`), each picked by
`cfg.algo`'s row of the registry (`camrl_jax.algorithms`); `Trainer.run` trains the epochs (after
the random prefill, or `camrl_jax.imitation`'s phase) and writes the run directory (`Recorder`).
`train` validates the config once, refuses a bad run directory or device count before any
environment is built, resumes a run directory that holds a checkpoint, and turns a signal into
a checkpoint at the epoch's end (`camrl_jax.interrupt`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from camrl_jax import distributed
from camrl_jax.algorithms import ALGORITHMS, MULTI_PROCESS_ALGOS, env_sac, make_learner
from camrl_jax.camrl.prior import load_prior
from camrl_jax.camrl.schedule import CAMRLSchedule
from camrl_jax.checkpoint import Checkpointer, abstract, check_compatible
from camrl_jax.config import RESUMABLE_FIELDS, ConfigError, TrainConfig, validate
from camrl_jax.envs import TASK_SETS, TaskEnv, get_task_set
from camrl_jax.errors import NonFiniteError  # re-exported: `from camrl_jax.train import`
from camrl_jax.imitation import check_capacity, check_demos, env_demos
from camrl_jax.interrupt import RunInterrupted, StopRequest
from camrl_jax.loop.context import RunContext, suite_of
from camrl_jax.loop.device import DeviceEnvLoop
from camrl_jax.loop.host import HostEnvLoop
from camrl_jax.loop.learner import ReplayLearner, RolloutLearner
from camrl_jax.loop.positions import make_positions
from camrl_jax.loop.recorder import Recorder
from camrl_jax.loop.schedule import ParallelSchedule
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

__all__ = ["NonFiniteError", "Trainer", "make_trainer", "train"]

# `ckpt_every=0`: after the first epoch, then after the first epoch this long after the last
CKPT_SECONDS = 600.0
# Record fields that differ between identical runs.
WALL_CLOCK_FIELDS = ("time", "wall_time", "env_steps_per_s", "eval_time")
# The suites a multi-process run supports (the algorithms: `algorithms.MULTI_PROCESS_ALGOS`):
# host-stepped suites whose tasks can be built apart.
MULTI_PROCESS_SUITES = ("metaworld", "atari")


class Trainer:
    """One run's parts (module docstring) over `env` (None: the config's environments, built
    here and closed by `close`, also when a part fails to build). `replay_capacity` overrides
    the config's (a resumed run keeps its checkpoint's). `cfg` must be valid (`make_trainer`
    validates it)."""

    def __init__(
        self, cfg: TrainConfig, env: TaskEnv | None = None, replay_capacity: int | None = None
    ):
        row = ALGORITHMS[cfg.algo]
        if distributed.process().count > 1:
            check_multi_process(cfg)
        self.cfg = cfg
        self.ctx = ctx = RunContext(cfg, env, shared_network=row.shared_network)
        try:
            check_prior(cfg, ctx.task_names)  # before the networks are built
            learner = make_learner(cfg, ctx.env, ctx.num_tasks)
            # the demonstrations of the imitation phase (`train` gives `replay_capacity` only
            # to a resumed run, which has done it)
            resumed = replay_capacity is not None
            self.demos = (
                env_demos(cfg.demos, ctx.env, ctx.task_names) if cfg.demos and not resumed else None
            )
            if row.learner == "rollout":
                self.learner = RolloutLearner(ctx, learner)
            else:
                most = max(len(d.reward) for d in self.demos) if self.demos else None
                self.learner = ReplayLearner(ctx, learner, replay_capacity, first_fill=most)
                if self.demos:
                    check_capacity(self.demos, ctx.task_names, self.learner.capacity)
            on_device = row.learner == "replay" and cfg.on_device and hasattr(ctx.env, "device_env")
            self.loop = (DeviceEnvLoop if on_device else HostEnvLoop)(ctx, self.learner)
            if row.schedule == "camrl":
                make_sac = lambda regulariser: env_sac(cfg, ctx.env, regulariser)
                positions = make_positions(ctx, self.learner, self.loop)
                self.schedule = CAMRLSchedule(ctx, self.learner, self.loop, positions, make_sac)
            else:
                self.schedule = ParallelSchedule(self.loop)
        except Exception:
            ctx.env.close()  # no orphaned environment workers
            raise

    # the parts' state that tests and tools read
    env = property(lambda self: self.ctx.env, lambda self, v: setattr(self.ctx, "env", v))
    mesh = property(lambda self: self.ctx.mesh)
    stats = property(lambda self: self.ctx.stats)
    task_names = property(lambda self: self.ctx.task_names)
    num_tasks = property(lambda self: self.ctx.num_tasks)
    agent = property(lambda self: self.learner.agent)
    state = property(
        lambda self: self.learner.state, lambda self, v: setattr(self.learner, "state", v)
    )
    replay = property(
        lambda self: self.learner.replay, lambda self, v: setattr(self.learner, "replay", v)
    )
    obs = property(lambda self: self.ctx.obs, lambda self, v: setattr(self.ctx, "obs", v))

    def prefill(self) -> None:
        """Fill the replay buffer with `cfg.prefill` random-action steps per task (SPEC
        section 2); on-policy learners have nothing to prefill."""
        if self.learner.kind == "replay":
            self.loop.prefill()

    def imitation_phase(self) -> dict:
        """The imitation phase (`camrl_jax.imitation`, instead of `prefill`) and the evaluation
        of its policies: the record of epoch -1 (without timing)."""
        cfg = self.cfg
        record = {"epoch": -1, "mode": "imitation", **self.learner.imitate(self.demos)}
        began = time.perf_counter()
        record["eval_return"], record["eval_success"] = self.evaluate(cfg.eval_episodes)
        record["eval_episodes"] = cfg.eval_episodes
        record["eval_time"] = time.perf_counter() - began
        return record

    def train_epoch(self, epoch: int = 0) -> dict:
        """One epoch of the schedule: its record (without counters, evaluation, timing)."""
        return self.schedule.epoch(epoch)

    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`(mean return [T], success rate [T])` of `episodes` deterministic episodes per task."""
        return self.loop.evaluate(episodes)

    # --- the run ------------------------------------------------------------------------------
    def run(self, run_dir: Path, stop: StopRequest | None = None) -> Path:
        """Prefill, train `cfg.epochs` epochs, evaluate periodically, checkpoint, write the run
        directory. A directory with a checkpoint is resumed from its latest one: `metrics.jsonl`
        keeps the epochs before it and the run goes on from there. Once `stop` holds a signal
        the run ends after the epoch it is in, with a checkpoint, raising `RunInterrupted`."""
        run_dir = check_run_dir(Path(run_dir))
        resumed = has_checkpoint(run_dir)
        distributed.barrier("run directory checked")  # before process 0 writes into it
        if distributed.is_main():
            claim_run_dir(run_dir)
        recorder = Recorder(run_dir, self.ctx.task_names)
        try:
            if resumed:
                self.restore(recorder.checkpointer)
                if distributed.is_main():
                    keep_metrics_before(run_dir / "metrics.jsonl", self.ctx.epoch)
                    print(f"resuming {run_dir} after epoch {self.ctx.epoch}", file=sys.stderr)
            first = None  # the first start's provenance, which config.json keeps
            if distributed.is_main():
                config = dataclasses.asdict(self.cfg)
                first = record_start(run_dir, config, self.ctx.epoch if resumed else None)
            recorder.open(self.describe(first))
            self._train(recorder, resumed, stop or StopRequest())
        finally:
            recorder.close()
        return run_dir

    def _train(self, recorder: Recorder, resumed: bool, stop: StopRequest) -> None:
        """The epochs from `ctx.epoch` on: train, evaluate on schedule, record, checkpoint."""
        cfg, ctx = self.cfg, self.ctx
        ctx.progress = progress = _progress(cfg, ctx.num_tasks, ctx.epoch, recorder.main)
        start, last_save = time.perf_counter() - ctx.wall_time, time.perf_counter()
        try:
            if not resumed and self.demos is not None:
                record = self.imitation_phase()
                elapsed = time.perf_counter() - start
                recorder.record_epoch({**record, "env_steps": ctx.env_steps, "wall_time": elapsed})
            elif not resumed:
                self.prefill()
            for epoch in range(ctx.epoch, cfg.epochs):
                record = {"epoch": epoch, **self.train_epoch(epoch), **ctx.env.epoch_metrics()}
                record.update(self.learner.diagnostics(epoch))
                last = epoch == cfg.epochs - 1
                if last or (epoch + 1) % cfg.eval_every == 0:
                    episodes = cfg.final_eval_episodes if last else cfg.eval_episodes
                    began = time.perf_counter()
                    record["eval_return"], record["eval_success"] = self.evaluate(episodes)
                    record["eval_episodes"] = episodes
                    record["eval_time"] = time.perf_counter() - began
                restarts = self.log_worker_restarts(recorder, epoch)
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
                    recorder.save(ctx.epoch, self.checkpoint_arrays(), self.checkpoint_host())
                    last_save = time.perf_counter()
                progress.set_postfix(epoch=epoch + 1)
                if stopping:
                    raise RunInterrupted(
                        stop.signum, saved=True, run_dir=recorder.run_dir, epoch=ctx.epoch
                    )
        finally:
            progress.close()

    def log_worker_restarts(self, recorder: Recorder, epoch: int) -> int:
        """Log this epoch's env-worker restarts (`TaskEnv.pop_worker_restarts`); return how
        many there were over all processes."""
        events = self.ctx.env.pop_worker_restarts()
        several = self.ctx.processes > 1
        recorder.log_events(epoch, events, distributed.process().index if several else None)
        return int(self.ctx.gather(np.array([len(events)])).sum())

    # --- checkpoints --------------------------------------------------------------------------
    def checkpoint_arrays(self) -> dict:
        """The arrays a resume needs: the learner's (agents with their optimiser states, the
        replay buffer), the observations to act on next and the schedule's. (The JAX keys
        follow from the seed; their counters are in `checkpoint_host`.)"""
        ctx = self.ctx
        obs = np.asarray(ctx.obs) if ctx.processes == 1 else ctx.to_mesh(ctx.obs)
        return {**self.learner.checkpoint_arrays(), "obs": obs, **self.schedule.checkpoint_arrays()}

    def checkpoint_host(self) -> dict:
        """The JSON part of a checkpoint: counters, RNG states, running episode statistics, the
        environments' state (None if the suite cannot save it) and the config."""
        ctx = self.ctx
        return {
            **ctx.counters(),
            # Several processes: each env's state stays with its process; a resume restarts
            # the episodes.
            "env": ctx.env.get_state() if ctx.processes == 1 else None,
            "task_names": list(ctx.task_names),
            "replay_capacity_per_task": self.learner.capacity,
            "config": dataclasses.asdict(self.cfg),
            **self.schedule.checkpoint_host(),
        }

    def restore(self, checkpointer: Checkpointer) -> None:
        """Continue from the latest checkpoint: refuse one of another config (naming the
        fields) or other arrays, else load everything `checkpoint_arrays`/`_host` saved."""
        ctx = self.ctx
        _, host = checkpointer.restore_host()
        check_compatible(host["config"], self.cfg, RESUMABLE_FIELDS, TrainConfig())
        check_epochs_after(checkpointer.directory, host["epoch"], self.cfg.epochs)
        like = abstract(self.checkpoint_arrays())
        self.learner.free()  # free the fresh arrays before reading the saved ones
        arrays, host = checkpointer.restore(None, like)
        self.learner.load(arrays)
        ctx.obs = np.array(local_rows(arrays["obs"]))  # a writable host copy
        ctx.load_counters(host)
        if host["env"] is None and distributed.is_main():
            why = (
                "a multi-process run keeps no env states"
                if ctx.processes > 1
                else f"{type(ctx.env).__name__} cannot save its state"
            )
            print(f"warning: {why}; the resumed run restarts every episode", file=sys.stderr)
        self.loop.load_env_state(host["env"])
        self.schedule.load(arrays, host)

    def describe(self, first_provenance: dict | None = None) -> dict:
        """What `config.json` records: the config, the tasks, the resolved sizes and the
        provenance of the run's first start (`first_provenance`; None: this process's)."""
        ctx, learner = self.ctx, self.learner
        return {
            "config": dataclasses.asdict(self.cfg),
            "task_names": list(ctx.task_names),
            "replay_capacity_per_task": learner.capacity,
            "replay_bytes": learner.replay_bytes,
            "devices": [str(d) for d in ctx.mesh.devices.flat],
            "acting_device": str(learner.policies.device or "the task mesh"),
            "processes": ctx.processes,
            "provenance": first_provenance or provenance(),
            **self.schedule.describe(),
            **({"loop": "on-device"} if self.loop.kind == "device" else {}),
        }

    def close(self) -> None:
        self.ctx.env.close()


def make_trainer(cfg: TrainConfig, env: TaskEnv | None = None, **kwargs) -> Trainer:
    """The `Trainer` of the validated `cfg` (`kwargs`: `replay_capacity`)."""
    return Trainer(validate(cfg, tuple(TASK_SETS)), env, **kwargs)


def train(cfg: TrainConfig, env: TaskEnv | None = None) -> Path:
    """Train one run from `cfg` and return its run directory; a run directory with a
    checkpoint is resumed (see `Trainer.run`)."""
    if distributed.process().count > 1 and not cfg.out:
        raise ConfigError("a multi-process run needs OUT: every process writes the same run")
    cfg = validate(cfg, tuple(TASK_SETS))
    run_dir = check_run_dir(run_dir_for(cfg))
    if env is None:  # refuse what does not fit cfg.tasks before their envs are built
        check_devices_divide(cfg.devices, len(get_task_set(cfg.tasks).tasks), cfg.tasks)
        check_prior(cfg, get_task_set(cfg.tasks).tasks)
    capacity = saved_replay_capacity(cfg, run_dir) if has_checkpoint(run_dir) else None
    if cfg.demos and capacity is None and env is None:  # (a resumed run has imitated)
        check_demos(cfg.demos, get_task_set(cfg.tasks).tasks)
    if distributed.is_main():
        claim_run_dir(run_dir)
    # One process stops on a signal at an epoch's end; several would have to agree first.
    stop = StopRequest() if distributed.process().count == 1 else None
    with stop or contextlib.nullcontext():
        try:
            trainer = Trainer(cfg, env, replay_capacity=capacity)
            try:
                return trainer.run(run_dir, stop)
            finally:
                trainer.close()
        except RunInterrupted as e:  # (a second signal: raised wherever the run was)
            e.run_dir, e.epoch = run_dir, latest_epoch(run_dir) if e.epoch is None else e.epoch
            raise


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


def saved_replay_capacity(cfg: TrainConfig, run_dir: Path) -> int:
    """The per-task replay capacity of the run in `run_dir` (an automatic one depends on
    `epochs`, which a resumed run may change), after checking that its latest checkpoint's
    config fits `cfg`, before any environment is built."""
    with Checkpointer(run_dir) as checkpointer:
        _, host = checkpointer.restore_host()
    check_compatible(host["config"], cfg, RESUMABLE_FIELDS, TrainConfig())
    check_epochs_after(run_dir, host["epoch"], cfg.epochs)
    return int(host["replay_capacity_per_task"])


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
