"""CAMRL's per-task stepping: a curriculum position's `K` steps of one task alone with its
regularised updates (Algorithm 1 line 14, SPEC sections 2 and 6), and mutual evaluation's
episodes of one task's policy on another task (section 7), on the host-stepped loop and on
device.

The generic loops (`camrl_jax.loop.host`, `camrl_jax.loop.device`) step all tasks together and
know nothing of curricula; `camrl_jax.train` gives CAMRL's schedule the positions of its loop
(`make_positions`). A position's updates run on the one device that holds the task's rows
(`sharding.task_block`), the others left free.

Several processes (the host loop): task `t` steps and trains on the process that owns it (its
env and its rows live there) while the others advance the counters alike and wait; the
position's metrics and episode statistics are gathered, so `B`, `I_mul`'s histories and the
order stay the same on every process, and the keys (`fold_in(key, counter)`) those of a
one-process run. Mutual evaluation gathers every task's policy to each process and runs each
direction on the process of its task.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from camrl_jax import distributed
from camrl_jax import replay as rb
from camrl_jax.errors import NonFiniteError, check_finite
from camrl_jax.evaluate import EpisodeTally
from camrl_jax.loop.context import RunContext
from camrl_jax.loop.device import DeviceEnvLoop, step_record
from camrl_jax.sharding import task_block


def make_positions(ctx: RunContext, learner, loop):
    """The positions of `loop`'s kind: `DevicePositions` for the on-device loop, else
    `HostPositions`."""
    return (DevicePositions if isinstance(loop, DeviceEnvLoop) else HostPositions)(
        ctx, learner, loop
    )


class HostPositions:
    """Curriculum positions and mutual evaluation over a host-stepped loop (module docstring)."""

    def __init__(self, ctx: RunContext, learner, loop):
        self.ctx, self.learner, self.loop = ctx, learner, loop
        self._metric_names = None  # of a task update's metrics (several processes)

    # --- a curriculum position ----------------------------------------------------------------
    def train_task(self, t: int, task, omega_inputs) -> dict:
        """`K` env steps of task `t` only, in chunks of `update_every`, each followed by G
        regularised updates of that task alone (`task`: CAMRL's `TaskTraining`) on the one
        device that holds task `t`'s rows: the chunks' mean metrics `{name: float}`.

        With `cfg.overlap` and another device to act on (a second mesh device or the acting
        device), each chunk after the first acts there with the policies before the latest
        update while that update runs, as in parallel epochs (its metrics are checked after
        the next chunk's env steps). On one device acting would wait for the update, so there
        is nothing to overlap: every chunk acts with the newest policies, as with
        `overlap=False`. With several processes the owner of `t` trains it (module
        docstring)."""
        ctx, cfg = self.ctx, self.ctx.cfg
        chunks = ctx.chunks_per_epoch
        metrics = None
        if ctx.processes > 1:  # every task's weights (Eq. 3) on the owner's device
            omega_inputs = distributed.fetch(omega_inputs)
        if ctx.local_index(t) is not None:
            try:
                metrics = self._train_here(t, task, omega_inputs)
            except NonFiniteError as e:
                if ctx.processes == 1:
                    raise
                ctx.defer(e)
        else:
            ctx.act_calls += cfg.steps_per_epoch
            ctx.update_calls += chunks
            ctx.advance_progress(cfg.steps_per_epoch)
        if ctx.processes == 1:
            return metrics
        ctx.agree_finite()
        return self._from_owner(metrics, t, task, omega_inputs)

    def _train_here(self, t: int, task, omega_inputs) -> dict:
        """`train_task` on this process: the rows of task `t`'s device (agents and replay)
        are taken off the mesh once, trained for the position and put back at its end, also
        when a check raises (`learner` then holds the latest rows, not donated ones)."""
        ctx, cfg, learner = self.ctx, self.ctx.cfg, self.learner
        view = learner.policies.agent.acting_view
        agents, row, device, put_agents = task_block(learner.state, t)
        replay, _, _, put_replay = task_block(learner.replay, t)
        acting = self._acting_device(device)
        overlap = cfg.overlap and acting != device
        inputs = jax.device_put(omega_inputs, device)
        policies = jax.device_put(view(agents), acting)  # task t's device's rows (row `row`)
        chunks, pending = [], None
        try:
            for _ in range(ctx.chunks_per_epoch):
                batch = self.collect_task(t, cfg.update_every, task.act, (policies, row))
                if pending is not None:
                    chunks.append(self._task_metrics(pending, t))
                replay = task.insert(replay, row, jax.device_put(batch, device))
                if overlap:  # the next chunk acts with the policies before this update
                    policies = jax.device_put(view(agents), acting)
                key = jax.random.fold_in(ctx.update_key, ctx.update_calls)
                agents, metrics = task.step(agents, replay, row, key, inputs)
                ctx.update_calls += 1
                if overlap:
                    pending = metrics
                else:
                    chunks.append(self._task_metrics(metrics, t))
                    policies = jax.device_put(view(agents), acting)
                ctx.advance_progress(cfg.update_every)
            if pending is not None:
                chunks.append(self._task_metrics(pending, t))
        finally:
            learner.state, learner.replay = put_agents(agents), put_replay(replay)
        return {k: float(np.mean([m[k] for m in chunks])) for k in chunks[0]}

    def _acting_device(self, device):
        """Where a curriculum position acts while task updates run on `device`: the acting
        device, else another of this process's mesh devices, else `device` itself."""
        if self.learner.policies.device is not None:
            return self.learner.policies.device
        local = jax.process_index()
        others = [d for d in self.ctx.mesh.devices.flat if d != device and d.process_index == local]
        return others[0] if others else device

    def _task_metrics(self, metrics, t: int) -> dict:
        metrics = jax.device_get(metrics)
        self.ctx.check_finite(metrics, task=t)
        return metrics

    def _from_owner(self, metrics: dict | None, t: int, task, omega_inputs) -> dict:
        """The position's metrics on every process: those of the owner of task `t`."""
        if self._metric_names is None:  # every process: one of its own tasks stands in
            learner, own = self.learner, self.ctx.local.start
            agents, replay = (task_block(x, own)[0] for x in (learner.state, learner.replay))
            key = self.ctx.update_key
            shapes = jax.eval_shape(task.step, agents, replay, 0, key, omega_inputs)
            self._metric_names = list(shapes[1])
        names = self._metric_names
        mine = np.zeros((1, len(names)), np.float64)  # float64: the owner's floats exactly
        if metrics is not None:
            mine[0] = [metrics[k] for k in names]
        values = distributed.gather_tasks(mine)[self.owner(t)]
        return {k: float(v) for k, v in zip(names, values)}

    def owner(self, t: int) -> int:
        """The process that steps task `t` (each holds `T / P` consecutive tasks)."""
        return t // (self.ctx.local.stop - self.ctx.local.start)

    def collect_task(self, t: int, num_steps: int, act, policies=None) -> rb.Transition:
        """Step task `t`'s environment (this process's) alone `num_steps` times with
        `act(block, row, obs, step)`, `policies = (block, row)`: the policies of the rows on
        `t`'s device (`task_block`; default the current ones) and `t`'s row in them. Host
        arrays `[n, ...]`."""
        ctx = self.ctx
        steps, here = [], ctx.local_index(t)
        if policies is None:
            policies = task_block(self.learner.policies.agent.acting_view(self.learner.state), t)
        block, row = policies[:2]
        for _ in range(num_steps):
            obs = ctx.obs[here].copy()  # ctx.obs[here] is overwritten in place below
            action = np.asarray(act(block, row, obs, ctx.act_calls))
            ctx.act_calls += 1
            result = ctx.env.step_task(here, action)
            if not (math.isfinite(result.reward) and math.isfinite(action.sum())):  # then name it
                ctx.check_finite({"reward": result.reward, "action": action.sum()}, task=t)
            steps.append((obs, action, result.reward, result.next_obs, result.terminated))
            done = bool(result.terminated) or bool(result.truncated)
            ctx.stats.add_task(here, float(result.reward), float(result.success), done)
            ctx.obs[here] = result.obs
        return self.learner.transition(steps, axis=0)

    # --- mutual evaluation --------------------------------------------------------------------
    def policies_on_tasks(self, directions, act_deterministic) -> list[tuple[float, int]]:
        """For each direction `(policy, task)`: the mean return of task `policy`'s deterministic
        policy (`act_deterministic(state, policy, task, obs)`, every task's policy copied to one
        device) over `mutual_episodes` episodes on task `task`, each capped at `mutual_horizon`
        steps, acting among `task`'s valid actions; and the steps taken. Leaves the tasks
        mid-episode (run it in the loop's `keep_training`).

        With envs that step together (`TaskEnv.steps_tasks_together`: async workers),
        directions on different tasks step together (`TaskEnv.step_tasks`) and those on one
        task go one after another in the given order, so every env sees the resets, actions and
        steps of running the directions one by one, and the results are the same; other envs
        run the directions one by one. With several processes each runs the directions on its
        own tasks, and the results are gathered.

        As in `camrl_jax.evaluate.evaluate`: a NaN or inf action, reward or observation (or
        return) raises `NonFiniteError` naming both tasks, so `p_ij` is never silently NaN
        ("not measured"); an episode cut short by a crashed env worker is discarded and run
        again (RuntimeError after more than `MAX_DISCARDED_EPISODES` of them)."""
        ctx = self.ctx
        policies = self.learner.policies.copy(self.learner.state, one_device=True)
        here = [k for k, (_, task) in enumerate(directions) if ctx.local_index(task) is not None]
        groups = [here] if ctx.env.steps_tasks_together else [[k] for k in here]
        results = {}
        try:
            for group in groups:
                results.update(self._run_together(directions, group, policies, act_deterministic))
        except NonFiniteError as e:
            if ctx.processes == 1:
                raise
            ctx.defer(e)
        if ctx.processes == 1:
            return [results[k] for k in range(len(directions))]
        ctx.agree_finite()
        mine = np.zeros((1, len(directions), 2), np.float64)
        for k, result in results.items():
            mine[0, k] = result
        gathered = distributed.gather_tasks(mine)  # [P, D, 2]
        return [
            (float(gathered[self.owner(task), k, 0]), int(gathered[self.owner(task), k, 1]))
            for k, (_, task) in enumerate(directions)
        ]

    def _run_together(self, directions, indices, policies, act) -> dict[int, tuple[float, int]]:
        """The directions `indices` of `directions` (all on this process's tasks), those on
        different tasks stepped together (`policies_on_tasks`): `{k: (mean return, steps)}`."""
        ctx = self.ctx
        env, c, names = ctx.env, ctx.cfg.camrl, ctx.task_names
        queues: dict[int, list[int]] = {}
        for k in indices:
            queues.setdefault(directions[k][1], []).append(k)
        results: dict[int, tuple[float, int]] = {}
        runs: dict[int, _MutualRun] = {}

        def start_next(task: int) -> None:  # the task's next direction, or none left
            if queues[task]:
                k = queues[task].pop(0)
                policy = directions[k][0]
                runs[task] = _MutualRun(k, policy, task, ctx.local_index(task), names, c)
                runs[task].start_episode(env)
            else:
                del runs[task]

        for task in queues:
            start_next(task)
        while runs:
            tasks = sorted(runs)
            actions = []
            for task in tasks:
                run = runs[task]
                action = np.asarray(act(policies, run.policy, task, run.obs))
                check_finite({"action": action}, (names[task],), run.during)
                actions.append(action)
            stepped = env.step_tasks([runs[task].here for task in tasks], actions)
            for task, result in zip(tasks, stepped):
                run = runs[task]
                if not run.record_step(env, result):
                    continue
                if not run.tally.complete[0]:
                    run.start_episode(env)
                    continue
                results[run.k] = run.result()
                start_next(task)
        return dict(sorted(results.items()))


class DevicePositions(HostPositions):
    """Curriculum positions of the on-device loop: a position's `K` steps and updates in one
    jitted scan; mutual evaluation steps the tasks from the host (`HostPositions`)."""

    def __init__(self, ctx: RunContext, learner, loop: DeviceEnvLoop):
        super().__init__(ctx, learner, loop)
        self._train_task = None  # built by the first `train_task`

    def _make_train_task(self, task):
        cfg, ctx, sac = self.ctx.cfg, self.ctx, task.sac
        n, chunks = cfg.update_every, ctx.chunks_per_epoch
        step_one, task_update = self.loop.device_env.step_one, task.update

        def train_task(state, replay, env_state, t, omega_inputs, act_calls, update_calls):
            def chunk(carry, c):
                state, replay, env_state = carry
                one = jax.tree.map(lambda x: x[t], env_state)
                actor = jax.tree.map(lambda x: x[t], state.actor_params)

                def body(one, i):
                    key = jax.random.fold_in(ctx.act_key, act_calls + c * n + i)
                    action = sac.act(actor, one.obs, key, state.action_mask[t])
                    new, out = step_one(one, t, action)
                    terminal = out.terminated.astype(jnp.float32)
                    transition = rb.Transition(one.obs, action, out.reward, out.next_obs, terminal)
                    return new, (transition, step_record(out, action))

                one, (transitions, record) = jax.lax.scan(body, one, jnp.arange(n))
                env_state = jax.tree.map(lambda xs, x: xs.at[t].set(x), env_state, one)
                replay = rb.insert_task(replay, t, transitions)
                key = jax.random.fold_in(ctx.update_key, update_calls + c)
                state, metrics = task_update(state, replay, t, key, omega_inputs)
                return (state, replay, env_state), (metrics, record)

            carry, (metrics, record) = jax.lax.scan(
                chunk, (state, replay, env_state), jnp.arange(chunks)
            )
            return *carry, metrics, record

        return jax.jit(train_task, donate_argnums=(0, 1, 2))

    def train_task(self, t: int, task, omega_inputs) -> dict:
        """`K` env steps of task `t` only and its regularised updates (`task`: CAMRL's
        `TaskTraining`), in one jitted call (one process)."""
        ctx, cfg, learner = self.ctx, self.ctx.cfg, self.learner
        env = ctx.env
        if self._train_task is None:
            self._train_task = self._make_train_task(task)
        learner.state, learner.replay, env.env_state, metrics, record = self._train_task(
            learner.state,
            learner.replay,
            env.env_state,
            np.int32(t),
            omega_inputs,
            ctx.act_calls,
            ctx.update_calls,
        )
        ctx.act_calls += cfg.steps_per_epoch
        ctx.update_calls += ctx.chunks_per_epoch
        metrics = jax.device_get(metrics)  # [chunks]
        ctx.check_finite({k: np.asarray(v).reshape(-1) for k, v in metrics.items()}, task=t)
        record = jax.device_get(record)  # [chunks, n] scalars of task t
        fields = ("reward", "success", "done", "obs", "action")
        for reward, success, done, obs, action in zip(
            *(np.asarray(record[k]).reshape(-1) for k in fields)
        ):
            ctx.check_finite({"action": action, "reward": reward, "observation": obs}, task=t)
            ctx.stats.add_task(t, float(reward), float(success), bool(done))
        ctx.obs[t] = np.asarray(env.env_state.obs[t])
        ctx.advance_progress(cfg.steps_per_epoch)
        return {k: float(np.mean(v)) for k, v in metrics.items()}


class _MutualRun:
    """One direction of `policies_on_tasks` in progress: direction `k`, task `policy`'s policy
    on task `task` (this process's task `here`); its episodes are an `EpisodeTally` of one row,
    each episode starting from a reset of the task and ending at `mutual_horizon` steps."""

    def __init__(self, k: int, policy: int, task: int, here: int, names, c):
        self.k, self.policy, self.task, self.here = k, policy, task, here
        self.names = (names[task],)
        self.during = f"during mutual evaluation (task '{names[policy]}''s policy on it)"
        self.tally = EpisodeTally(
            self.names, c.mutual_episodes, c.mutual_horizon, "mutual evaluation"
        )

    def start_episode(self, env) -> None:
        self.obs = env.reset_task(self.here)
        self.restarts = env.worker_restart_counts()[self.here]  # a restart in the reset is fine

    def record_step(self, env, result) -> bool:
        """Add one step's `result`; whether the episode ended (a crashed one is discarded)."""
        values = {"reward": result.reward, "observation": result.next_obs}
        check_finite(values, self.names, self.during)
        self.obs = result.obs
        crashed = env.worker_restart_counts()[self.here] > self.restarts
        ended = bool(result.terminated) or bool(result.truncated)
        return bool(self.tally.add(result.reward, 0.0, ended, crashed)[0])

    def result(self) -> tuple[float, int]:
        mean = self.tally.means()[0]
        check_finite({"return": mean}, self.names, self.during)
        return float(mean[0]), int(self.tally.steps[0])
