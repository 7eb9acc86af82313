"""What every part of a run shares: its config, environments, task layout, counters and checks.

A `RunContext` holds the run's tasks (with several processes, `camrl_jax.distributed`, each
process builds and steps the environments of its own block `local` of them; per-task host
values are gathered), the task mesh the state is split over, the random keys and the counters
that index them (`act_calls`, `update_calls`), the episode bookkeeping (`obs`, `stats`) and the
NaN/inf checks that name a task. The env loops, the learners and the schedules read and advance
it; a checkpoint saves its counters.
"""

from __future__ import annotations

import jax
import numpy as np

from camrl_jax import distributed
from camrl_jax.checkpoint import rng_state, set_rng_state
from camrl_jax.config import ConfigError, TrainConfig
from camrl_jax.envs import TaskEnv, UnknownTaskSetError, get_task_set, make_env
from camrl_jax.errors import NonFiniteError, check_finite
from camrl_jax.loop.episodes import EpisodeStats
from camrl_jax.sharding import from_local_rows, local_task_slice, task_mesh

COUNTERS = ("epoch", "env_steps", "update_calls", "act_calls", "wall_time")


class RunContext:
    """The run's tasks, environments, mesh, keys, counters and checks (module docstring)."""

    def __init__(self, cfg: TrainConfig, env: TaskEnv | None = None, shared_network=False):
        """`cfg` is validated and its multi-process support checked (`camrl_jax.train`). With
        several processes `env` holds this process's tasks (`make_env(..., tasks=)`); None
        builds the config's environments. `shared_network`: the algorithm's registry row's."""
        self.cfg, self.shared_network = cfg, shared_network
        self.processes = distributed.process().count
        self.task_names, self.local = self._task_split(env)
        # Build the environments before JAX starts its threads (async workers fork).
        self.env = env or make_env(
            cfg.tasks,
            seed=cfg.seed,
            vector_strategy=cfg.envs,
            curriculum=cfg.curriculum,
            tasks=self.local if self.processes > 1 else None,
        )
        try:
            self._check_layout()
        except Exception:
            self.env.close()  # no orphaned environment workers
            raise
        # derived sizes: G gradient steps per update call, chunks of `update_every` per epoch
        self.updates_per_call = cfg.update_every * cfg.updates_per_step
        self.chunks_per_epoch = cfg.steps_per_epoch // cfg.update_every
        k_init, self.act_key, self.update_key = jax.random.split(jax.random.key(cfg.seed), 3)
        self.init_key = k_init
        self.np_rng = np.random.default_rng(cfg.seed)
        self.epoch = 0  # epochs done = the next epoch's index
        self.env_steps = 0  # per task
        self.update_calls = 0
        self.act_calls = 0
        self.wall_time = 0.0  # training seconds before this process (a resumed run's)
        self.progress = None
        self._local_error = None  # a non-finite value this process saw (several processes)
        self.stats = EpisodeStats(self.env.num_tasks)
        self.obs = self.env.reset()

    def _task_split(self, env: TaskEnv | None) -> tuple[tuple[str, ...], slice]:
        """The run's task names and this process's block of them; with one process both come
        from the env once it is built (`_check_layout`)."""
        if self.processes == 1:
            return (), slice(None)
        names = tuple(getattr(env, "all_task_names", ())) or get_task_set(self.cfg.tasks).tasks
        return names, distributed.process_task_slice(len(names))

    def _check_layout(self) -> None:
        """The task names from the env, the task mesh, and their agreement across processes."""
        env = self.env
        if self.processes == 1:
            self.task_names, self.local = tuple(env.task_names), slice(0, env.num_tasks)
        elif tuple(env.task_names) != self.task_names[self.local]:
            raise ConfigError(
                f"process {distributed.process().index} owns tasks {self.task_names[self.local]} "
                f"but its env holds {tuple(env.task_names)}"
            )
        self.num_tasks = len(self.task_names)
        self.mesh = task_mesh(self.num_tasks, self.cfg.devices or self._default_devices())
        if local_task_slice(self.mesh, self.num_tasks) != self.local:
            raise ConfigError(
                f"this process's devices hold tasks {local_task_slice(self.mesh, self.num_tasks)}"
                f", not its own {self.local}: give every process the same number of devices"
            )

    def _default_devices(self) -> int:
        """The device count of `devices=0`: 0 (the most that divide T), except 1 for the
        shared-network algorithms in a one-process CPU run. Their replicated update all-reduces
        its gradients at every step, and between host devices that costs more than splitting
        the batch gains (T=10: MT-SAC 486 task-updates/s on 2 host devices, 1235 on one)."""
        return (
            1
            if self.shared_network and self.processes == 1 and jax.default_backend() == "cpu"
            else 0
        )

    # --- rows of the tasks over the processes -------------------------------------------------
    def gather(self, rows) -> np.ndarray:
        """Every process's rows `[T_local, ...]` of a per-task host array, as `[T, ...]`."""
        return distributed.gather_tasks(rows) if self.processes > 1 else np.asarray(rows)

    def local_index(self, t: int) -> int | None:
        """Task `t`'s index among this process's tasks, None if another process owns it."""
        return t - self.local.start if self.local.start <= t < self.local.stop else None

    def episode_means(self) -> tuple[np.ndarray, np.ndarray]:
        """`EpisodeStats.means` of all T tasks (gathered from every process)."""
        return tuple(self.gather(m) for m in self.stats.means())

    def all_rows(self, rows: np.ndarray) -> np.ndarray:
        """`[T, ...]` with this process's rows `[T_local, ...]` in place, zeros elsewhere (the
        policies act on every row; only this process's actions are used)."""
        if self.processes == 1:
            return rows
        full = np.zeros((self.num_tasks, *rows.shape[1:]), rows.dtype)
        full[self.local] = rows
        return full

    def to_mesh(self, tree):
        """Global `[T, ...]` arrays split over the task mesh from this process's host rows."""
        return from_local_rows(tree, self.mesh, self.num_tasks)

    def advance_progress(self, steps: int) -> None:
        """Move the progress bar by `steps` env steps (all tasks together)."""
        if self.progress is not None:
            self.progress.update(steps)

    # --- NaN / inf ----------------------------------------------------------------------------
    def check_finite(self, values: dict, task: int | None = None, names=None) -> None:
        """`errors.check_finite` in training: `values` are arrays `[T, ...]` over the tasks
        `names` (default all T), or values of task `task` alone; the message says after how
        many env steps per task."""
        if task is not None:
            names = (self.task_names[task],)
        names = self.task_names if names is None else names
        check_finite(values, names, f"after {self.env_steps} env steps per task")

    def check_local(self, values: dict) -> None:
        """`check_finite` of `[T_local]` values of this process's tasks. With several
        processes the error waits for `agree_finite`, so that every process stops together."""
        try:
            self.check_finite(values, names=self.task_names[self.local])
        except NonFiniteError as e:
            if self.processes == 1:
                raise
            self.defer(e)

    def defer(self, error: NonFiniteError) -> None:
        """Keep this process's first error for `agree_finite` (several processes)."""
        self._local_error = self._local_error or error

    def agree_finite(self) -> None:
        """Several processes: raise on every process if any of them saw a non-finite value."""
        if self.processes == 1:
            return
        failed = self.gather(np.array([self._local_error is not None]))
        if failed.any():
            first = int(np.flatnonzero(failed)[0])
            raise self._local_error or NonFiniteError(
                f"process {first} found a non-finite value (its error names the task); stopping"
            )

    # --- checkpoints --------------------------------------------------------------------------
    def counters(self) -> dict:
        """The counters a checkpoint keeps, the generator's state and the running episodes."""
        return {
            **{name: getattr(self, name) for name in COUNTERS},
            "np_rng": rng_state(self.np_rng),
            "running_return": self.gather(self.stats.running).tolist(),
            "running_success": self.gather(self.stats.succeeded).tolist(),
        }

    def load_counters(self, host: dict) -> None:
        """Put `counters()`'s values back (a resume)."""
        for name in COUNTERS:
            setattr(self, name, host[name])
        set_rng_state(self.np_rng, host["np_rng"])
        self.stats.running[:] = np.asarray(host["running_return"])[self.local]
        self.stats.succeeded[:] = np.asarray(host["running_success"])[self.local]

    def restart_episodes(self) -> None:
        """Restart every training episode (an env state that cannot be saved or restored)."""
        self.obs = self.env.reset()
        self.stats.discard_running()


def suite_of(cfg: TrainConfig) -> str:
    """The suite of `cfg.tasks` ("metaworld", "brax", ...); "" if it names none (`validate`
    says so)."""
    try:
        return get_task_set(cfg.tasks).suite
    except UnknownTaskSetError:
        return ""
