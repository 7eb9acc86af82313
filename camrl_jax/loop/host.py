"""The host-stepped env loop: every env step is a Python iteration (act, step, copy to the host).

`HostEnvLoop` steps the run's `TaskEnv` (Meta-World, MiniGrid, Atari, or a pure-JAX suite with
`on_device` off) for a learner of `camrl_jax.loop.learner`: the random prefill, parallel-mode
epochs (every task steps together, SPEC section 2), the `K` steps of one task alone that a
curriculum position trains (`train_task`), the evaluation of every task (section 12) and one
task's episodes under another task's policy (mutual evaluation, section 7). Evaluations leave
the training episodes where they were (`keep_training`).
"""

from __future__ import annotations

import contextlib

import jax
import numpy as np

from camrl_jax import replay as rb
from camrl_jax.errors import NonFiniteError
from camrl_jax.evaluate import MAX_DISCARDED_EPISODES, check_finite, evaluate, too_many_crashes
from camrl_jax.loop.context import RunContext
from camrl_jax.sharding import task_block


class HostEnvLoop:
    """Steps `ctx.env` from Python for `learner` (module docstring)."""

    kind = "host"

    def __init__(self, ctx: RunContext, learner):
        self.ctx, self.learner = ctx, learner

    env = property(lambda self: self.ctx.env)

    # --- stepping all tasks -------------------------------------------------------------------
    def random_actions(self) -> np.ndarray:
        """Uniform random actions of this process's tasks: drawn for all T tasks, so that every
        process's generator and the actions equal a one-process run's."""
        ctx = self.ctx
        if ctx.processes == 1:
            return self.env.random_actions(ctx.np_rng)
        return self.env.actions_from_uniform(
            ctx.np_rng.uniform(size=(ctx.num_tasks, self.env.uniform_width))[ctx.local]
        )

    def collect_steps(self, num_steps: int, act=None, env_action=None) -> list[tuple]:
        """Step this process's tasks `num_steps` times with `act(obs) -> actions` (None:
        uniform random actions), the envs getting `env_action(actions)` (default the actions
        themselves); return each step's `(obs, action, reward, next_obs, terminated, done)`."""
        ctx, env, steps = self.ctx, self.env, []
        for _ in range(num_steps):
            if act is None:
                action = self.random_actions()
            else:
                action = act(ctx.obs)
                ctx.check_local({"action": action.reshape(env.num_tasks, -1).mean(axis=-1)})
            result = env.step(action if env_action is None else env_action(action))
            ctx.check_local({"reward": result.reward, "observation": result.next_obs.sum(-1)})
            done = result.terminated | result.truncated
            steps.append((ctx.obs, action, result.reward, result.next_obs, result.terminated, done))
            ctx.stats.add(result.reward, result.success, done)
            ctx.obs = result.obs
            ctx.env_steps += 1
        ctx.agree_finite()
        return steps

    def collect(self, num_steps: int, random: bool = False) -> rb.Transition:
        """`num_steps` exploration (or uniform random) steps of this process's tasks: the
        transitions as host arrays `[T_local, n, ...]`."""
        act = None if random else self.learner.explore
        steps = self.collect_steps(num_steps, act)
        return self.learner.transition([step[:5] for step in steps], axis=1)

    def prefill(self) -> None:
        """Fill the buffer with `cfg.prefill` random-action steps per task (SPEC section 2)."""
        remaining = self.ctx.cfg.prefill
        while remaining > 0:
            n = min(self.ctx.cfg.update_every, remaining)
            self.learner.insert(self.collect(n, random=True))
            remaining -= n

    def parallel_epoch(self) -> dict:
        """One parallel-mode epoch: `steps_per_epoch` env steps and matching updates per task."""
        ctx, learner = self.ctx, self.learner
        ctx.stats.clear()
        learner.start_epoch()
        num_chunks = ctx.cfg.steps_per_epoch // ctx.cfg.update_every
        chunks = [learner.train_chunk(self) for _ in range(num_chunks)]
        chunks = [c for c in (*chunks, learner.fetch_updates()) if c is not None]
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
        return tuple(self.ctx.gather(m) for m in self.ctx.stats.means())

    # --- one task alone (a curriculum position) -----------------------------------------------
    def train_task(self, t: int, task, omega_inputs) -> dict:
        """`K` env steps of task `t` only, in chunks of `update_every`, each followed by G
        regularised updates of that task alone (`task`: CAMRL's `TaskTraining`) on the one
        device that holds task `t`'s rows (`task_block`), the others left free.

        With `cfg.overlap` and another device to act on (a second mesh device or the acting
        device), each chunk after the first acts there with the policies before the latest
        update while that update runs, as in parallel epochs (its metrics are checked after
        the next chunk's env steps). On one device acting would wait for the update, so there
        is nothing to overlap: every chunk acts with the newest policies, as with
        `overlap=False`."""
        ctx, cfg, learner = self.ctx, self.ctx.cfg, self.learner
        device = task_block(learner.state, t)[2]
        acting = self._acting_device(device)
        overlap = cfg.overlap and acting != device
        policies = learner.policies.copy(learner.state, device=acting)
        chunks, pending = [], None
        for _ in range(cfg.steps_per_epoch // cfg.update_every):
            batch = self.collect_task(t, cfg.update_every, task.act, policies)
            if pending is not None:
                chunks.append(self._task_metrics(pending, t))
            replay, row, device, put_replay = task_block(learner.replay, t)
            replay = task.insert(replay, row, jax.device_put(batch, device))
            learner.replay = put_replay(replay)
            agents, row, device, put_agents = task_block(learner.state, t)
            inputs = jax.device_put(omega_inputs, device)
            if overlap:  # the next chunk acts with the policies before this update
                policies = learner.policies.copy(learner.state, device=acting)
            key = jax.random.fold_in(ctx.update_key, ctx.update_calls)
            agents, metrics = task.step(agents, replay, row, key, inputs)
            learner.state = put_agents(agents)
            ctx.update_calls += 1
            if overlap:
                pending = metrics
            else:
                chunks.append(self._task_metrics(metrics, t))
                policies = learner.policies.copy(learner.state, device=acting)
            ctx.advance_progress(cfg.update_every)
        if pending is not None:
            chunks.append(self._task_metrics(pending, t))
        return {k: float(np.mean([m[k] for m in chunks])) for k in chunks[0]}

    def _acting_device(self, device):
        """Where a curriculum position acts while task updates run on `device`: the acting
        device, else another device of the mesh, else `device` itself."""
        if self.learner.policies.device is not None:
            return self.learner.policies.device
        others = [d for d in self.ctx.mesh.devices.flat if d != device]
        return others[0] if others else device

    def _task_metrics(self, metrics, t: int) -> dict:
        metrics = jax.device_get(metrics)
        self.ctx.check_finite(metrics, task=t)
        return metrics

    def collect_task(self, t: int, num_steps: int, act, policies=None) -> rb.Transition:
        """Step task `t`'s environment alone `num_steps` times with `act(policies, t, obs,
        step)`: host arrays `[n, ...]`. `policies`: by default a copy of the current ones on one
        device (`Policies.copy`: a single observation costs far less there than on the task
        mesh)."""
        ctx, steps = self.ctx, []
        if policies is None:
            policies = self.learner.policies.copy(self.learner.state, one_device=True)
        for _ in range(num_steps):
            obs = ctx.obs[t].copy()  # ctx.obs[t] is overwritten in place below
            action = np.asarray(act(policies, t, obs, ctx.act_calls))
            ctx.act_calls += 1
            result = self.env.step_task(t, action)
            ctx.check_finite({"reward": result.reward, "action": action.sum()}, task=t)
            steps.append((obs, action, result.reward, result.next_obs, result.terminated))
            done = bool(result.terminated) or bool(result.truncated)
            ctx.stats.add_task(t, float(result.reward), float(result.success), done)
            ctx.obs[t] = result.obs
        return self.learner.transition(steps, axis=0)

    # --- evaluations --------------------------------------------------------------------------
    @contextlib.contextmanager
    def keep_training(self):
        """Inside: evaluation episodes (`TaskEnv.evaluation`). After: the training episodes go
        on where they were (the environments' state saved before is restored); a suite that
        cannot save its state (Atari) restarts the episodes of the tasks the block adds to the
        yielded set."""
        training = self.env.get_state()
        touched: set[int] = set()
        with self.env.evaluation():
            yield touched
        if training is not None:
            self.env.set_state(training)
        else:
            for task in sorted(touched):
                self.ctx.obs[task] = self.env.reset_task(task)
                self.ctx.stats.discard_task(task)

    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`episodes` deterministic-policy episodes of every task, all tasks stepping together
        (SPEC section 12): `(mean return [T], success rate [T])`. The training episodes are not
        touched: the environments' state is saved before and restored after, so they continue
        where they were (a suite that cannot save its state, Atari, restarts them). The replay
        buffer never sees an evaluation step. A NaN or inf in it raises `NonFiniteError` (on
        every process together, as in training)."""
        ctx = self.ctx
        policy = self.learner.policies.deterministic(self.learner.state)
        training = self.env.get_state()
        with self.env.evaluation():
            try:
                result = evaluate(self.env, policy, episodes)
            except NonFiniteError as e:
                if ctx.processes == 1:
                    raise
                ctx.defer(e)  # raised by `agree_finite` below
                result = (np.full(self.env.num_tasks, np.nan),) * 2
        if training is not None:
            self.env.set_state(training)
        else:
            ctx.restart_episodes()
        ctx.agree_finite()
        return tuple(ctx.gather(r) for r in result)

    def policy_on_task(self, policy: int, task: int, act_deterministic) -> tuple[float, int]:
        """`policies_on_tasks` of the one direction `(policy, task)`."""
        return self.policies_on_tasks([(policy, task)], act_deterministic)[0]

    def policies_on_tasks(self, directions, act_deterministic) -> list[tuple[float, int]]:
        """For each direction `(policy, task)`: the mean return of task `policy`'s deterministic
        policy (`act_deterministic(state, policy, task, obs)`, the policies copied to one
        device as in `collect_task`) over `mutual_episodes` episodes
        on task `task`, each capped at `mutual_horizon` steps, acting among `task`'s valid
        actions; and the steps taken. Leaves the tasks mid-episode (run it in `keep_training`).

        With envs that step together (`TaskEnv.steps_tasks_together`: async workers),
        directions on different tasks step together (`TaskEnv.step_tasks`) and those on one
        task go one after another in the given order, so every env sees the resets, actions and
        steps of running the directions one by one, and the results are the same; other envs
        run the directions one by one.

        As in `camrl_jax.evaluate.evaluate`: a NaN or inf action, reward or observation (or
        return) raises `NonFiniteError` naming both tasks, so `p_ij` is never silently NaN
        ("not measured"); an episode cut short by a crashed env worker is discarded and run
        again (RuntimeError after more than `MAX_DISCARDED_EPISODES` of them)."""
        if not self.env.steps_tasks_together and len(directions) > 1:
            return [self.policy_on_task(p, t, act_deterministic) for p, t in directions]
        env, c, names = self.env, self.ctx.cfg.camrl, self.ctx.task_names
        policies = self.learner.policies.copy(self.learner.state, one_device=True)
        queues: dict[int, list[int]] = {}
        for k, (_, task) in enumerate(directions):
            queues.setdefault(task, []).append(k)
        results: list = [None] * len(directions)
        runs: dict[int, _MutualRun] = {}

        def start_next(task: int) -> None:  # the task's next direction, or none left
            if queues[task]:
                k = queues[task].pop(0)
                runs[task] = _MutualRun(k, *directions[k], names)
                runs[task].start_episode(env)
            else:
                del runs[task]

        for task in queues:
            runs[task] = None
            start_next(task)
        while runs:
            tasks = sorted(runs)
            actions = []
            for task in tasks:
                run = runs[task]
                action = np.asarray(act_deterministic(policies, run.policy, task, run.obs))
                check_finite({"action": action}, (names[task],), run.during)
                actions.append(action)
            for task, result in zip(tasks, env.step_tasks(tasks, actions)):
                run = runs[task]
                if not run.record_step(env, result, c):
                    continue
                if len(run.returns) < c.mutual_episodes:
                    run.start_episode(env)
                    continue
                results[run.k] = run.result()
                start_next(task)
        return results

    # --- checkpoints --------------------------------------------------------------------------
    def load_env_state(self, env_state) -> None:
        """A resume: the environments' saved state (None: restart every episode)."""
        if env_state is None:
            self.ctx.restart_episodes()
        else:
            self.env.set_state(env_state)


class _MutualRun:
    """One direction of `HostEnvLoop.policies_on_tasks` in progress: direction `k`, task
    `policy`'s policy on task `task`, its finished episodes' returns and its steps."""

    def __init__(self, k: int, policy: int, task: int, names):
        self.k, self.policy, self.task = k, policy, task
        self.names = (names[task],)
        self.during = f"mutual evaluation (task '{names[policy]}''s policy on it)"
        self.returns, self.steps, self.discarded = [], 0, 0

    def start_episode(self, env) -> None:
        self.obs, self.total, self.length = env.reset_task(self.task), 0.0, 0
        self.restarts = env.worker_restart_counts()[self.task]  # a restart in the reset is fine

    def record_step(self, env, result, c) -> bool:
        """Add one step's `result`; whether the episode ended (a crashed one is discarded)."""
        values = {"reward": result.reward, "observation": result.next_obs}
        check_finite(values, self.names, self.during)
        self.total, self.obs = self.total + float(result.reward), result.obs
        self.steps, self.length = self.steps + 1, self.length + 1
        crashed = env.worker_restart_counts()[self.task] > self.restarts
        ended = bool(result.terminated) or bool(result.truncated)
        if not (crashed or ended or self.length >= c.mutual_horizon):
            return False
        if crashed:
            self.discarded += 1
            if self.discarded > MAX_DISCARDED_EPISODES:
                raise too_many_crashes(self.names[0], "mutual evaluation")
        else:
            self.returns.append(self.total)
        return True

    def result(self) -> tuple[float, int]:
        mean = np.mean(self.returns)
        check_finite({"return": mean}, self.names, self.during)
        return float(mean), self.steps
