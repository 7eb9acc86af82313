"""`train(cfg)`: one run from its config, the trainer picked by the algorithm registry.

The trainers are `camrl_jax.trainer.Trainer` (parallel mode: every algorithm but CAMRL on
host-stepped suites), `camrl_jax.camrl.trainer.CAMRLTrainer` (the mode switch), the on-device
loop of pure-JAX suites (`camrl_jax.device_train`) and the on-policy loop (`camrl_jax.on_policy`).
`train` validates the config, refuses a bad run directory or device count before any
environment is built, resumes a run directory that holds a checkpoint, and turns a signal into
a checkpoint at the epoch's end (`camrl_jax.interrupt`).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from camrl_jax import distributed
from camrl_jax.algorithms import ALGORITHMS
from camrl_jax.camrl.trainer import CAMRLTrainer
from camrl_jax.checkpoint import Checkpointer, check_compatible
from camrl_jax.config import ConfigError, TrainConfig, validate
from camrl_jax.device_train import OnDeviceCAMRLTrainer, OnDeviceTrainer
from camrl_jax.envs import TASK_SETS, TaskEnv, get_task_set
from camrl_jax.errors import NonFiniteError  # re-exported: `from camrl_jax.train import`
from camrl_jax.interrupt import RunInterrupted, StopRequest
from camrl_jax.on_policy import OnPolicyTrainer
from camrl_jax.run_dir import (
    check_run_dir,
    claim_run_dir,
    has_checkpoint,
    latest_epoch,
    run_dir_for,
)
from camrl_jax.trainer import RESUMABLE_FIELDS, Trainer, check_epochs_after, suite_of

__all__ = ["NonFiniteError", "Trainer", "make_trainer", "train"]


def make_trainer(cfg: TrainConfig, env: TaskEnv | None = None, **kwargs) -> Trainer:
    """The trainer of `cfg.algo`'s registry row (`camrl_jax.algorithms`): a rollout learner =
    the on-policy loop (which steps every suite from Python); else the on-device loop for a
    pure-JAX suite (Brax) unless `cfg.on_device` is off; the schedule picks parallel mode or
    CAMRL's mode switch. `kwargs` go to the trainer (`replay_capacity`)."""
    row = ALGORITHMS[cfg.algo]
    if row.learner == "rollout":
        return OnPolicyTrainer(cfg, env, **kwargs)
    camrl = row.schedule == "camrl"
    pure_jax = hasattr(env, "device_env") if env is not None else suite_of(cfg) == "brax"
    if cfg.on_device and pure_jax:
        trainer = OnDeviceCAMRLTrainer if camrl else OnDeviceTrainer
    else:
        trainer = CAMRLTrainer if camrl else Trainer
    return trainer(cfg, env, **kwargs)


def train(cfg: TrainConfig, env: TaskEnv | None = None) -> Path:
    """Train one run from `cfg` and return its run directory; a run directory with a
    checkpoint is resumed (see `Trainer.run`)."""
    if distributed.process().count > 1 and not cfg.out:
        raise ConfigError("a multi-process run needs OUT: every process writes the same run")
    run_dir = check_run_dir(run_dir_for(validate(cfg, tuple(TASK_SETS))))
    if env is None:  # the envs will be built from cfg.tasks: refuse a device count before
        check_devices_divide(cfg.devices, len(get_task_set(cfg.tasks).tasks), cfg.tasks)
    capacity = saved_replay_capacity(cfg, run_dir) if has_checkpoint(run_dir) else None
    if distributed.is_main():
        claim_run_dir(run_dir)
    # One process stops on a signal at an epoch's end; several would have to agree first.
    stop = StopRequest() if distributed.process().count == 1 else None
    with stop or contextlib.nullcontext():
        try:
            trainer = make_trainer(cfg, env, replay_capacity=capacity)
            try:
                return trainer.run(run_dir, stop)
            finally:
                trainer.close()
        except RunInterrupted as e:  # (a second signal: raised wherever the run was)
            e.run_dir, e.epoch = run_dir, latest_epoch(run_dir) if e.epoch is None else e.epoch
            raise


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
