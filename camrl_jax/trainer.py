"""The trainer of parallel mode: environment stepping, buffer insertion, jitted updates, logging.

Parallel mode (SPEC section 2) trains every task together: each chunk of `update_every` env
steps per task is inserted into the replay buffer in one call, then `update_every *
updates_per_step` updates of the run's `Agent` (`camrl_jax.agent`) run in one jitted call.

With `ALGO=sac` that is the paper's "Single SAC" row: T independent vmapped SAC agents, no term
couples tasks; the off-policy baselines (`mtsac`, `mhsac`, `pcgrad`, `distral`, `softmodule`,
`yolor`) are other agents in the same loop. `ALGO=ac` is on-policy (`camrl_jax.on_policy`),
CAMRL's mode switch is `camrl_jax.camrl.trainer`, Brax's on-device loop `camrl_jax.device_train`;
`camrl_jax.train.train` picks and runs one.

Acting overlaps learning (`cfg.overlap`, on by default): the update call is dispatched
asynchronously and the next chunk's env steps act, on the acting device
(`camrl_jax.sharding.acting_device`), with a copy of the policy taken just before that update.
So the policies act with parameters one update call (G gradient steps) old, except in each
epoch's first chunk, which acts with the current ones; a NaN in an update's losses is reported
after the next chunk's env steps, before its parameters ever act. `overlap=False` acts with the
newest parameters and waits for each update.

With several processes (`camrl_jax.distributed`) each process builds and steps the
environments of its own block of tasks (`self.local`); per-task host values are gathered, and
process 0 writes the run directory.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

from camrl_jax import distributed
from camrl_jax import replay as rb
from camrl_jax.algorithms import MULTI_PROCESS_ALGOS, SHARED_NETWORK_ALGOS, make_learner
from camrl_jax.checkpoint import (
    Checkpointer,
    abstract,
    check_compatible,
    rng_state,
    set_rng_state,
)
from camrl_jax.config import ConfigError, TrainConfig, replay_capacity_for, validate
from camrl_jax.envs import TASK_SETS, TaskEnv, UnknownTaskSetError, get_task_set, make_env
from camrl_jax.errors import NonFiniteError
from camrl_jax.evaluate import evaluate
from camrl_jax.interrupt import RunInterrupted, StopRequest
from camrl_jax.logging import RunLogger, provenance
from camrl_jax.results import write_results
from camrl_jax.run_dir import (
    check_run_dir,
    claim_run_dir,
    has_checkpoint,
    keep_metrics_before,
)
from camrl_jax.sharding import (
    acting_device,
    create_sharded,
    from_local_rows,
    local_rows,
    local_task_slice,
    task_mesh,
)

METRIC_ORDER = ("critic_loss", "q_mean", "actor_loss", "regulariser", "alpha_loss", "alpha")
# Config fields a resumed run may change (the rest must equal the checkpoint's).
RESUMABLE_FIELDS = ("epochs", "out", "progress", "ckpt_every", "devices")
DIAGNOSTIC_STATES = 256  # replay states per task that `actor_dead_units` looks at
# `ckpt_every=0`: after the first epoch, then after the first epoch this long after the last
CKPT_SECONDS = 600.0
# Record fields that differ between identical runs.
WALL_CLOCK_FIELDS = ("time", "wall_time", "env_steps_per_s", "eval_time")
# The suites a multi-process run supports (the algorithms: `algorithms.MULTI_PROCESS_ALGOS`):
# host-stepped suites whose tasks can be built apart.
MULTI_PROCESS_SUITES = ("metaworld", "atari")


class EpisodeStats:
    """Per-task running return and success of the current episodes, and the finished ones."""

    def __init__(self, num_tasks: int):
        self.running = np.zeros(num_tasks)
        self.succeeded = np.zeros(num_tasks, bool)
        self.clear()

    def clear(self) -> None:
        self.returns = [[] for _ in self.running]
        self.successes = [[] for _ in self.running]

    def discard_running(self) -> None:
        self.running[:] = 0.0
        self.succeeded[:] = False

    def add_task(self, t: int, reward, success, done) -> None:
        """Record one step of task `t` alone (curriculum mode)."""
        self.running[t] += reward
        self.succeeded[t] |= bool(success > 0)
        if done:
            self.returns[t].append(self.running[t])
            self.successes[t].append(float(self.succeeded[t]))
            self.running[t], self.succeeded[t] = 0.0, False

    def discard_task(self, t: int) -> None:
        self.running[t], self.succeeded[t] = 0.0, False

    def add(self, reward, success, done) -> None:
        self.running += reward
        self.succeeded |= success > 0
        for t in np.flatnonzero(done):
            self.returns[t].append(self.running[t])
            self.successes[t].append(float(self.succeeded[t]))
        self.running[done] = 0.0
        self.succeeded[done] = False

    def means(self):
        """`(mean return [T], success rate [T])` of episodes finished since `clear`; NaN if none."""
        mean = [float(np.mean(r)) if r else float("nan") for r in self.returns]
        rate = [float(np.mean(s)) if s else float("nan") for s in self.successes]
        return np.array(mean), np.array(rate)


class Trainer:
    """Holds the run's state pytrees and the environment; `run()` trains and writes the run."""

    def __init__(
        self, cfg: TrainConfig, env: TaskEnv | None = None, replay_capacity: int | None = None
    ):
        """`replay_capacity` overrides the config's (a resumed run keeps its checkpoint's).
        With several processes `env` holds this process's tasks (`make_env(..., tasks=)`)."""
        self.cfg = validate(cfg, tuple(TASK_SETS))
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
        env = self.env
        if self.processes == 1:
            self.task_names, self.local = tuple(env.task_names), slice(0, env.num_tasks)
        elif tuple(env.task_names) != self.task_names[self.local]:
            raise ConfigError(
                f"process {distributed.process().index} owns tasks {self.task_names[self.local]} "
                f"but its env holds {tuple(env.task_names)}"
            )
        self.num_tasks = num_tasks = len(self.task_names)
        self.mesh = task_mesh(num_tasks, cfg.devices or self._default_devices())
        if local_task_slice(self.mesh, num_tasks) != self.local:
            raise ConfigError(
                f"this process's devices hold tasks {local_task_slice(self.mesh, num_tasks)}, "
                f"not its own {self.local}: give every process the same number of devices"
            )
        self.agent = self.build_agent()
        k_init, self.act_key, self.update_key = jax.random.split(jax.random.key(cfg.seed), 3)
        mask = env.action_mask
        state = self.agent.init(k_init, num_tasks, None if mask is None else self._gather(mask))
        self.state = self.agent.shard(state, self.mesh)
        self._init_storage(replay_capacity)
        self._acting_device = acting_device()
        self._act = jax.jit(self._act_impl)
        self._act_deterministic = jax.jit(self.agent.act_deterministic)
        self._diagnostics = jax.jit(self._diagnostics_impl)
        self._set_acting(self.state)
        self._pending = []  # metrics of dispatched updates not yet fetched and checked
        self._local_error = None  # a non-finite value this process saw (several processes)
        self.np_rng = np.random.default_rng(cfg.seed)
        self.stats = EpisodeStats(env.num_tasks)
        self.env_steps = 0  # per task
        self.update_calls = 0
        self.act_calls = 0
        self.epoch = 0  # epochs done = the next epoch's index
        self.wall_time = 0.0  # training seconds before this process (a resumed run's)
        self.progress = None
        self.obs = env.reset()

    def _task_split(self, env: TaskEnv | None) -> tuple[tuple[str, ...], slice]:
        """The run's task names and this process's block of them; with one process both come
        from the env once it is built (see `__init__`)."""
        if self.processes == 1:
            return (), slice(None)
        suite = suite_of(self.cfg)
        if self.cfg.algo not in MULTI_PROCESS_ALGOS or suite not in MULTI_PROCESS_SUITES:
            raise ConfigError(
                f"a multi-process run supports the algorithms {', '.join(MULTI_PROCESS_ALGOS)} on "
                f"the suites {', '.join(MULTI_PROCESS_SUITES)}; got algo {self.cfg.algo!r} on "
                f"{self.cfg.tasks!r} (run it in one process)"
            )
        names = tuple(getattr(env, "all_task_names", ())) or get_task_set(self.cfg.tasks).tasks
        return names, distributed.process_task_slice(len(names))

    def _default_devices(self) -> int:
        """The device count of `devices=0`: 0 (the most that divide T), except 1 for the
        shared-network algorithms in a one-process CPU run. Their replicated update all-reduces
        its gradients at every step, and between host devices that costs more than splitting
        the batch gains (T=10: MT-SAC 486 task-updates/s on 2 host devices, 1235 on one)."""
        shared = self.cfg.algo in SHARED_NETWORK_ALGOS
        return 1 if shared and self.processes == 1 and jax.default_backend() == "cpu" else 0

    def _gather(self, rows) -> np.ndarray:
        """Every process's rows `[T_local, ...]` of a per-task host array, as `[T, ...]`."""
        return distributed.gather_tasks(rows) if self.processes > 1 else np.asarray(rows)

    def build_agent(self):
        """The run's `Agent` (`camrl_jax.algorithms.make_learner`)."""
        return make_learner(self.cfg, self.env, self.num_tasks)

    def _init_storage(self, replay_capacity: int | None) -> None:
        """The replay buffer (split over the task mesh) and the jitted insert and update."""
        cfg, env = self.cfg, self.env
        num_tasks, obs_dim, act_dim = self.num_tasks, env.obs_dim, env.act_dim
        buffer = dict(discrete=env.discrete, obs_dtype=env.obs_dtype)
        per_transition = rb.bytes_per_transition(obs_dim, act_dim, **buffer)
        self.capacity = replay_capacity or replay_capacity_for(cfg, num_tasks, per_transition)
        self.replay = create_sharded(
            lambda: rb.init_replay(num_tasks, self.capacity, obs_dim, act_dim, **buffer),
            self.mesh,
        )
        self.replay_bytes = self.capacity * num_tasks * per_transition
        self._insert = jax.jit(rb.insert, donate_argnums=0)
        num_updates = cfg.update_every * cfg.updates_per_step
        update = self.agent.make_update(cfg.sac.batch_size, num_updates)
        # Overlap acts with the state before an update while it runs: it must stay alive.
        self._update = jax.jit(update, donate_argnums=() if cfg.overlap else 0)

    def _act_impl(self, state, obs, step):
        keys = jax.random.split(jax.random.fold_in(self.act_key, step), obs.shape[0])
        return self.agent.act(state, obs, keys)

    def _diagnostics_impl(self, state, replay, key):
        keys = jax.random.split(key, self.num_tasks)
        states = rb.sample(replay, keys, DIAGNOSTIC_STATES).obs  # [T, M, o]
        return self.agent.diagnostics(state, states)

    def diagnostics(self, epoch: int) -> dict:
        """The agent's per-task network diagnostics (`Agent.diagnostics`, `{name: [T]}`) on
        `DIAGNOSTIC_STATES` replay states per task; {} for an agent without them. Its key is its
        own: no other random stream moves."""
        if self.agent.diagnostics is None or getattr(self, "replay", None) is None:
            return {}
        key = jax.random.fold_in(jax.random.fold_in(self.update_key, 2**31 - 2), epoch)
        values = distributed.fetch(self._diagnostics(self.state, self.replay, key))
        return {name: np.asarray(v) for name, v in values.items()}

    # --- acting -------------------------------------------------------------------------------
    def _set_acting(self, state) -> None:
        """Act with `state`'s policies from now on (`_acting_copy`)."""
        self._acting = self._acting_copy(state)

    def _acting_copy(self, state, one_device: bool = False):
        """`state`'s `acting_view` (all T tasks: with several processes, gathered from every
        process) on the acting device; without one, on this process's first device if there
        are several processes or `one_device`, else left on the task mesh. (On host devices a
        policy split over the mesh costs more than it computes: MT10 on 2 CPU devices, 1.36 ms
        a step against 0.05 ms on one.)"""
        view = self.agent.acting_view(state)
        if self.processes > 1:
            view = distributed.fetch(view)
        device = self._acting_device
        if device is None and (self.processes > 1 or one_device):
            device = jax.local_devices()[0]
        return view if device is None else jax.device_put(view, device)

    def _all_rows(self, rows: np.ndarray) -> np.ndarray:
        """`[T, ...]` with this process's rows `[T_local, ...]` in place, zeros elsewhere (the
        policies act on every row; only this process's actions are used)."""
        if self.processes == 1:
            return rows
        full = np.zeros((self.num_tasks, *rows.shape[1:]), rows.dtype)
        full[self.local] = rows
        return full

    def policy_actions(self, obs: np.ndarray) -> np.ndarray:
        """Exploration actions of this process's tasks at `obs` `[T_local, o]` (host array)."""
        action = self._act(self._acting, self._all_rows(obs), self.act_calls)
        self.act_calls += 1
        return np.asarray(action)[self.local]

    def random_actions(self) -> np.ndarray:
        """Uniform random actions of this process's tasks: drawn for all T tasks, so that every
        process's generator and the actions equal a one-process run's."""
        if self.processes == 1:
            return self.env.random_actions(self.np_rng)
        return self.env.actions_from_uniform(
            self.np_rng.uniform(size=(self.num_tasks, self.env.uniform_width))[self.local]
        )

    def collect(self, num_steps: int, random: bool = False) -> rb.Transition:
        """Step this process's tasks `num_steps` times; return the transitions as host arrays
        `[T_local, n, ...]`."""
        env, steps = self.env, []
        for _ in range(num_steps):
            if random:
                action = self.random_actions()
            else:
                action = self.policy_actions(self.obs)
                self._check_local({"action": action.reshape(env.num_tasks, -1).mean(axis=-1)})
            result = env.step(action)
            self._check_local({"reward": result.reward, "observation": result.next_obs.sum(-1)})
            steps.append((self.obs, action, result.reward, result.next_obs, result.terminated))
            self.stats.add(result.reward, result.success, result.terminated | result.truncated)
            self.obs = result.obs
            self.env_steps += 1
        self._agree_finite()
        return self._transition(steps, axis=1)

    def _transition(self, steps, axis: int) -> rb.Transition:
        """Stack per-step `(obs, action, reward, next_obs, terminal)` tuples along `axis` into
        host arrays of the replay buffer's dtypes."""
        dtypes = rb.Transition(*(leaf.dtype for leaf in self.replay.data))
        columns = (np.stack(c, axis=axis) for c in zip(*steps))
        return rb.Transition(*(c.astype(d, copy=False) for c, d in zip(columns, dtypes)))

    def prefill(self) -> None:
        """Fill the buffer with `cfg.prefill` random-action steps per task (SPEC section 2)."""
        remaining = self.cfg.prefill
        while remaining > 0:
            n = min(self.cfg.update_every, remaining)
            self.replay = self._insert(self.replay, self._global(self.collect(n, random=True)))
            remaining -= n

    # --- learning -----------------------------------------------------------------------------
    def _global(self, tree):
        """Global `[T, ...]` arrays split over the task mesh from this process's host rows."""
        return from_local_rows(tree, self.mesh, self.num_tasks)

    def train_chunk(self) -> dict | None:
        """`update_every` env steps per task, one insert, then one jitted call of G updates.
        Returns the metrics `{name: [T]}` of this chunk's update, or with `cfg.overlap` those of
        the previous chunk's (None in an epoch's first chunk): this one's is still running."""
        transitions = self.collect(self.cfg.update_every)
        metrics = self.fetch_updates()
        self.replay = self._insert(self.replay, self._global(transitions))
        key = jax.random.fold_in(self.update_key, self.update_calls)
        if self.cfg.overlap:
            self._set_acting(self.state)  # the policies the next chunk acts with
        self.state, update_metrics = self._update(self.state, self.replay, key)
        self._pending.append(update_metrics)
        self.update_calls += 1
        if self.progress is not None:
            self.progress.update(self.cfg.update_every * self.num_tasks)
        if not self.cfg.overlap:
            self._set_acting(self.state)
            metrics = self.fetch_updates()
        return metrics

    def fetch_updates(self) -> dict | None:
        """Wait for the dispatched updates; return their metrics `{name: [T]}` (None if none is
        pending) after checking them for NaN/inf."""
        if not self._pending:
            return None
        pending, self._pending = self._pending, []
        for metrics in (fetched := distributed.fetch(pending)):
            self._check_finite(metrics)
        return fetched[-1]

    def _check_finite(self, values: dict, task: int | None = None, names=None) -> None:
        """Raise `NonFiniteError` naming the task and quantity of the first NaN/inf: `values`
        are arrays over the tasks `names` (default all T), or scalars of task `task`."""
        names = self.task_names if names is None else names
        # Upstream quantities first: a NaN critic loss makes every later loss NaN too.
        order = sorted(values, key=lambda k: METRIC_ORDER.index(k) if k in METRIC_ORDER else 99)
        for name in order:
            bad = np.flatnonzero(~np.isfinite(np.atleast_1d(np.asarray(values[name]))))
            if bad.size:
                task = names[bad[0]] if task is None else self.task_names[task]
                raise NonFiniteError(
                    f"non-finite {name} in task '{task}' after {self.env_steps} env steps per "
                    "task; stopping (everything written so far is kept)"
                )

    def _check_local(self, values: dict) -> None:
        """`_check_finite` of `[T_local]` values of this process's tasks. With several
        processes the error waits for `_agree_finite`, so that every process stops together."""
        try:
            self._check_finite(values, names=self.task_names[self.local])
        except NonFiniteError as e:
            if self.processes == 1:
                raise
            self._local_error = self._local_error or e

    def _agree_finite(self) -> None:
        """Several processes: raise on every process if any of them saw a non-finite value."""
        if self.processes == 1:
            return
        failed = self._gather(np.array([self._local_error is not None]))
        if failed.any():
            first = int(np.flatnonzero(failed)[0])
            raise self._local_error or NonFiniteError(
                f"process {first} found a non-finite value (its error names the task); stopping"
            )

    def train_epoch(self, epoch: int = 0) -> dict:
        """One epoch of this algorithm: parallel mode (every algorithm but CAMRL)."""
        return self.parallel_epoch()

    def parallel_epoch(self) -> dict:
        """One parallel-mode epoch: `steps_per_epoch` env steps and matching updates per task."""
        self.stats.clear()
        self._set_acting(self.state)  # each epoch starts acting with the current policies
        chunks = [
            self.train_chunk() for _ in range(self.cfg.steps_per_epoch // self.cfg.update_every)
        ]
        chunks = [c for c in (*chunks, self.fetch_updates()) if c is not None]
        metrics = {k: np.mean([c[k] for c in chunks], axis=0) for k in chunks[0]}
        train_return, train_success = self.episode_means()
        return {
            "mode": "parallel",
            "train_return": train_return,
            "train_success": train_success,
            **metrics,
        }

    def episode_means(self) -> tuple[np.ndarray, np.ndarray]:
        """`EpisodeStats.means` of all T tasks (gathered from every process)."""
        return tuple(self._gather(m) for m in self.stats.means())

    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`episodes` deterministic-policy episodes of every task, all tasks stepping together
        (SPEC section 12): `(mean return [T], success rate [T])`. The training episodes are not
        touched: the environments' state is saved before and restored after, so they continue
        where they were (a suite that cannot save its state, Atari, restarts them). The replay
        buffer never sees an evaluation step. A NaN or inf in it raises `NonFiniteError` (on
        every process together, as in training)."""
        acting = self._acting_copy(self.state, one_device=True)
        policy = lambda obs: np.asarray(self._act_deterministic(acting, self._all_rows(obs)))[
            self.local
        ]
        training = self.env.get_state()
        with self.env.evaluation():
            try:
                result = evaluate(self.env, policy, episodes)
            except NonFiniteError as e:
                if self.processes == 1:
                    raise
                self._local_error = self._local_error or e  # raised by `_agree_finite` below
                result = (np.full(self.env.num_tasks, np.nan),) * 2
        if training is not None:
            self.env.set_state(training)
        else:
            self.obs = self.env.reset()
            self.stats.discard_running()
        self._agree_finite()
        return tuple(self._gather(r) for r in result)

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
        checkpointer = Checkpointer(run_dir)
        try:
            if resumed:
                self.restore(checkpointer)
                if distributed.is_main():
                    keep_metrics_before(run_dir / "metrics.jsonl", self.epoch)
                    print(f"resuming {run_dir} after epoch {self.epoch}", file=sys.stderr)
            self._train(run_dir, checkpointer, resumed, stop or StopRequest())
        finally:
            checkpointer.close()
        return run_dir

    def _train(
        self, run_dir: Path, checkpointer: Checkpointer, resumed: bool, stop: StopRequest
    ) -> None:
        cfg = self.cfg
        main = distributed.is_main()
        logger = RunLogger(run_dir, self.task_names) if main else None
        if main:
            logger.write_config(self.describe())
        self.progress = progress = _progress(cfg, self.num_tasks, self.epoch, enabled=main)
        start = time.perf_counter() - self.wall_time
        last_save = time.perf_counter()
        try:
            if not resumed:
                self.prefill()
            for epoch in range(self.epoch, cfg.epochs):
                record = {"epoch": epoch, **self.train_epoch(epoch), **self.env.epoch_metrics()}
                record.update(self.diagnostics(epoch))
                last = epoch == cfg.epochs - 1
                if last or (epoch + 1) % max(cfg.eval_every, 1) == 0:
                    episodes = cfg.final_eval_episodes if last else cfg.eval_episodes
                    began = time.perf_counter()
                    record["eval_return"], record["eval_success"] = self.evaluate(episodes)
                    record["eval_episodes"] = episodes
                    record["eval_time"] = time.perf_counter() - began
                restarts = self.log_worker_restarts(run_dir, epoch)
                if restarts:
                    record["worker_restarts"] = restarts
                elapsed = time.perf_counter() - start
                record.update(
                    env_steps=self.env_steps,
                    wall_time=elapsed,
                    env_steps_per_s=self.env_steps * self.num_tasks / elapsed,
                )
                if main:
                    logger.log_epoch(record)
                    if "eval_return" in record:
                        write_results(run_dir, self.task_names, record)
                self.epoch, self.wall_time = epoch + 1, elapsed
                due = checkpoint_due(epoch, cfg.ckpt_every, time.perf_counter() - last_save)
                stopping = stop.signum is not None and not last
                if due or last or stopping:
                    checkpointer.save(self.epoch, self.checkpoint_arrays(), self.checkpoint_host())
                    last_save = time.perf_counter()
                progress.set_postfix(epoch=epoch + 1)
                if stopping:
                    raise RunInterrupted(stop.signum, saved=True, run_dir=run_dir, epoch=self.epoch)
        finally:
            progress.close()
            if logger is not None:
                logger.close()

    def log_worker_restarts(self, run_dir: Path, epoch: int) -> int:
        """Append this epoch's env-worker restarts (`TaskEnv.pop_worker_restarts`, each naming
        its task) to `<run_dir>/events.log`; return how many there were over all processes."""
        events = self.env.pop_worker_restarts()
        if events:
            where = f" process {distributed.process().index}" if self.processes > 1 else ""
            with open(Path(run_dir) / "events.log", "a", encoding="utf-8") as f:
                f.writelines(f"epoch {epoch}{where}: {event}\n" for event in events)
        return int(self._gather(np.array([len(events)])).sum())

    # --- checkpoints --------------------------------------------------------------------------
    def checkpoint_arrays(self) -> dict:
        """The arrays a resume needs: agents with their optimiser states, the replay buffer and
        the observations to act on next. (The JAX keys follow from the seed; their counters are
        in `checkpoint_host`.)"""
        obs = np.asarray(self.obs) if self.processes == 1 else self._global(self.obs)
        return {"agents": self.state, "replay": self.replay, "obs": obs}

    def checkpoint_host(self) -> dict:
        """The JSON part of a checkpoint: counters, RNG states, running episode statistics, the
        environments' state (None if the suite cannot save it) and the config."""
        return {
            "epoch": self.epoch,
            "env_steps": self.env_steps,
            "update_calls": self.update_calls,
            "act_calls": self.act_calls,
            "wall_time": self.wall_time,
            "np_rng": rng_state(self.np_rng),
            "running_return": self._gather(self.stats.running).tolist(),
            "running_success": self._gather(self.stats.succeeded).tolist(),
            # Several processes: each env's state stays with its process; a resume restarts
            # the episodes.
            "env": self.env.get_state() if self.processes == 1 else None,
            "task_names": list(self.task_names),
            "replay_capacity_per_task": self.capacity,
            "config": dataclasses.asdict(self.cfg),
        }

    def restore(self, checkpointer: Checkpointer) -> None:
        """Continue from the latest checkpoint: refuse one of another config (naming the
        fields) or other arrays, else load everything `checkpoint_arrays`/`_host` saved."""
        _, host = checkpointer.restore_host()
        check_compatible(host["config"], self.cfg, RESUMABLE_FIELDS, TrainConfig())
        check_epochs_after(checkpointer.directory, host["epoch"], self.cfg.epochs)
        like = abstract(self.checkpoint_arrays())
        self.state = self.replay = None  # free the fresh arrays before reading the saved ones
        arrays, host = checkpointer.restore(None, like)
        self.load_checkpoint(arrays, host)

    def load_checkpoint(self, arrays: dict, host: dict) -> None:
        """Put the restored `arrays` and `host` state into this trainer and its environments."""
        self.state, self.replay = arrays["agents"], arrays.get("replay")
        self.obs = np.array(local_rows(arrays["obs"]))  # a writable host copy
        for name in ("epoch", "env_steps", "update_calls", "act_calls", "wall_time"):
            setattr(self, name, host[name])
        set_rng_state(self.np_rng, host["np_rng"])
        self.stats.running[:] = np.asarray(host["running_return"])[self.local]
        self.stats.succeeded[:] = np.asarray(host["running_success"])[self.local]
        if host["env"] is None:
            why = (
                "a multi-process run keeps no env states"
                if self.processes > 1
                else f"{type(self.env).__name__} cannot save its state"
            )
            if distributed.is_main():
                print(f"warning: {why}; the resumed run restarts every episode", file=sys.stderr)
            self.obs = self.env.reset()
            self.stats.discard_running()
        else:
            self.env.set_state(host["env"])

    def describe(self) -> dict:
        """What `config.json` records: the config, the tasks and the resolved sizes."""
        return {
            "config": dataclasses.asdict(self.cfg),
            "task_names": list(self.task_names),
            "replay_capacity_per_task": self.capacity,
            "replay_bytes": self.replay_bytes,
            "devices": [str(d) for d in self.mesh.devices.flat],
            "acting_device": str(self._acting_device or "the task mesh"),
            "processes": self.processes,
            "provenance": provenance(),
        }

    def close(self) -> None:
        self.env.close()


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


def suite_of(cfg: TrainConfig) -> str:
    """The suite of `cfg.tasks` ("metaworld", "brax", ...); "" if it names none (`validate`
    says so)."""
    try:
        return get_task_set(cfg.tasks).suite
    except UnknownTaskSetError:
        return ""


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
