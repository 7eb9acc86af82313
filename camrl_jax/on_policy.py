"""The on-policy loop of `ALGO=ac` (the paper's "Single AC", `camrl_jax.baselines.ac`).

Every task steps with its own policy; each rollout of `ac.n_steps` env steps per task is one
vmapped actor-critic update of all T tasks (one jitted call), with no replay buffer and no
random prefill. An epoch is `steps_per_epoch` env steps per task, like the off-policy
trainers', so the runs of every algorithm share budgets, logging, evaluation and checkpoints.
Pure-JAX suites (Brax) are stepped from Python here.
"""

from __future__ import annotations

import jax
import numpy as np

from camrl_jax.agent import Agent
from camrl_jax.algorithms import make_learner
from camrl_jax.baselines.ac import Rollout
from camrl_jax.trainer import Trainer


class OnPolicyTrainer(Trainer):
    """`ALGO=ac`: `Trainer` with rollouts and actor-critic updates instead of replay."""

    def build_agent(self) -> Agent:
        self.ac = make_learner(self.cfg, self.env, self.num_tasks)
        return Agent(self.ac.init, self.ac.act, self.ac.act_deterministic, None, self.ac.shard)

    def _init_storage(self, replay_capacity: int | None) -> None:
        """No replay buffer: the rollout of each update is the only storage."""
        self.capacity, self.replay, self.replay_bytes = 0, None, 0
        self._rollout_update = jax.jit(self.ac.update, donate_argnums=0)

    def prefill(self) -> None:
        """On-policy: nothing to prefill."""

    def collect_rollout(self) -> Rollout:
        """`ac.n_steps` steps of every task with the current policies: host arrays `[T, n, ...]`
        (the raw actions; the environments get `ac.env_action` of them)."""
        env, steps = self.env, []
        for _ in range(self.cfg.ac.n_steps):
            action = np.asarray(self._act(self.state, self.obs, self.act_calls))
            self.act_calls += 1
            self._check_finite({"action": action.reshape(env.num_tasks, -1).mean(axis=-1)})
            result = env.step(np.asarray(self.ac.env_action(action)))
            self._check_finite({"reward": result.reward, "observation": result.next_obs.sum(-1)})
            done = result.terminated | result.truncated
            steps.append(
                (self.obs, action, result.reward, result.next_obs, result.terminated, done)
            )
            self.stats.add(result.reward, result.success, done)
            self.obs = result.obs
            self.env_steps += 1
        columns = (np.stack(c, axis=1) for c in zip(*steps))
        obs, action, reward, next_obs, terminal, done = columns
        f32 = np.float32
        return Rollout(
            obs, action, reward.astype(f32), next_obs, terminal.astype(f32), done.astype(f32)
        )

    def train_chunk(self) -> dict:
        """`update_every` env steps per task: one update per rollout of `ac.n_steps` steps."""
        rollouts, metrics = self.cfg.update_every // self.cfg.ac.n_steps, []
        for _ in range(rollouts):
            rollout = self.collect_rollout()
            key = jax.random.fold_in(self.update_key, self.update_calls)
            self.state, m = self._rollout_update(self.state, rollout, key)
            self.update_calls += 1
            m = jax.device_get(m)
            self._check_finite(m)
            metrics.append(m)
        if self.progress is not None:
            self.progress.update(self.cfg.update_every * self.env.num_tasks)
        return {k: np.mean([m[k] for m in metrics], axis=0) for k in metrics[0]}

    def checkpoint_arrays(self) -> dict:
        """The agents with their optimiser states and the observations to act on next."""
        return {"agents": self.state, "obs": np.asarray(self.obs)}
