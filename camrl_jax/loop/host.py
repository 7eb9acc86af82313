"""The host-stepped env loop: every env step is a Python iteration (act, step, copy to the host).

`HostEnvLoop` steps the run's `TaskEnv` (Meta-World, MiniGrid, Atari, or a pure-JAX suite with
`on_device` off) for a learner of `camrl_jax.loop.learner`: the random prefill, parallel-mode
epochs (every task steps together, SPEC section 2) and the evaluation of every task (section
12). Evaluations leave the training episodes where they were (`keep_training`). CAMRL's
stepping of one task alone is `camrl_jax.loop.positions`'.
"""

from __future__ import annotations

import contextlib

import numpy as np

from camrl_jax import replay as rb
from camrl_jax.errors import NonFiniteError
from camrl_jax.evaluate import evaluate
from camrl_jax.loop.context import RunContext


class HostEnvLoop:
    """Steps `ctx.env` from Python for `learner` (module docstring)."""

    kind = "host"

    def __init__(self, ctx: RunContext, learner):
        self.ctx, self.learner = ctx, learner

    # --- stepping all tasks -------------------------------------------------------------------
    def random_actions(self) -> np.ndarray:
        """Uniform random actions of this process's tasks: drawn for all T tasks, so that every
        process's generator and the actions equal a one-process run's."""
        ctx = self.ctx
        if ctx.processes == 1:
            return ctx.env.random_actions(ctx.np_rng)
        return ctx.env.actions_from_uniform(
            ctx.np_rng.uniform(size=(ctx.num_tasks, ctx.env.uniform_width))[ctx.local]
        )

    def collect_steps(self, num_steps: int, act=None, env_action=None) -> list[tuple]:
        """Step this process's tasks `num_steps` times with `act(obs) -> actions` (None:
        uniform random actions), the envs getting `env_action(actions)` (default the actions
        themselves); return each step's `(obs, action, reward, next_obs, terminated, done)`."""
        ctx, steps = self.ctx, []
        env = ctx.env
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
        chunks = [learner.train_chunk(self) for _ in range(ctx.chunks_per_epoch)]
        chunks = [c for c in (*chunks, learner.fetch_updates()) if c is not None]
        metrics = {k: np.mean([c[k] for c in chunks], axis=0) for k in chunks[0]}
        train_return, train_success = ctx.episode_means()
        return {
            "mode": "parallel",
            "train_return": train_return,
            "train_success": train_success,
            **metrics,
        }

    # --- evaluations --------------------------------------------------------------------------
    @contextlib.contextmanager
    def keep_training(self, every_task: bool = False):
        """Inside: evaluation episodes (`TaskEnv.evaluation`). After: the training episodes go
        on where they were (the environments' state saved before is restored). A suite that
        cannot save its state (Atari) restarts the episodes instead: of every task with
        `every_task` (one reset of the whole env), else of the tasks the block adds to the
        yielded set."""
        ctx = self.ctx
        env = ctx.env
        training = env.get_state()
        touched: set[int] = set()
        with env.evaluation():
            yield touched
        if training is not None:
            env.set_state(training)
        elif every_task:
            ctx.restart_episodes()
        else:
            mine = (ctx.local_index(t) for t in touched)
            for task in sorted(t for t in mine if t is not None):
                ctx.obs[task] = env.reset_task(task)
                ctx.stats.discard_task(task)

    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`episodes` deterministic-policy episodes of every task, all tasks stepping together
        (SPEC section 12): `(mean return [T], success rate [T])`. The training episodes are not
        touched (`keep_training`: they continue where they were; a suite that cannot save its
        state, Atari, restarts them). The replay buffer never sees an evaluation step. A NaN or
        inf in it raises `NonFiniteError` (on every process together, as in training)."""
        ctx = self.ctx
        policy = self.learner.policies.deterministic(self.learner.state)
        with self.keep_training(every_task=True):
            try:
                result = evaluate(ctx.env, policy, episodes)
            except NonFiniteError as e:
                if ctx.processes == 1:
                    raise
                ctx.defer(e)  # raised by `agree_finite` below
                result = (np.full(ctx.env.num_tasks, np.nan),) * 2
        ctx.agree_finite()
        return tuple(ctx.gather(r) for r in result)

    # --- checkpoints --------------------------------------------------------------------------
    def load_env_state(self, env_state) -> None:
        """A resume: the environments' saved state (None: restart every episode)."""
        if env_state is None:
            self.ctx.restart_episodes()
        else:
            self.ctx.env.set_state(env_state)
