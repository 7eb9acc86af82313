"""The CAMRL outer loop: warm-up, the mode draw, curriculum epochs, mutual evaluation.

Epochs `n < N` are parallel (SPEC section 2). Afterwards each epoch draws `u ~ U[0, 1]` and
runs a curriculum epoch if `u < I_mul` (section 3): positions `i = 1..T`, each one compiled
call that selects `t*` and runs Frank-Wolfe on its row of `B`, then `K` steps of task `t*`
alone (only its environment steps) with the loss `L + kappa * Omega_t`. Every epoch ends with
mutual evaluation (section 7) and a record for `I_mul`'s histories; everything of section 9
goes into the epoch's metrics record.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from camrl_jax import replay as rb
from camrl_jax.agent import Agent
from camrl_jax.algorithms import env_sac
from camrl_jax.camrl.curriculum import (
    init_camrl_state,
    make_position_step,
    make_regulariser,
    make_task_step,
)
from camrl_jax.camrl.indicator import choose_mode, indicator_terms, update_indicator
from camrl_jax.camrl.prior import load_prior
from camrl_jax.checkpoint import rng_state, set_rng_state
from camrl_jax.config import TrainConfig
from camrl_jax.envs import TaskEnv
from camrl_jax.evaluate import MAX_DISCARDED_EPISODES, check_finite, too_many_crashes
from camrl_jax.sac import sac_agent
from camrl_jax.trainer import Trainer


class CAMRLTrainer(Trainer):
    """`ALGO=camrl`: the parallel trainer plus CAMRL's state, modes and mutual evaluation."""

    def __init__(self, cfg: TrainConfig, env: TaskEnv | None = None, **kwargs):
        super().__init__(cfg, env, **kwargs)
        try:
            self._init_camrl(cfg)
        except Exception:
            self.env.close()  # no orphaned environment workers
            raise

    def build_agent(self) -> Agent:
        """Stacked SAC; `self.sac` keeps its single-task functions for the curriculum."""
        self.sac = env_sac(self.cfg, self.env)
        return sac_agent(self.sac)

    def _init_camrl(self, cfg: TrainConfig) -> None:
        c, num_tasks = cfg.camrl, self.env.num_tasks
        # Replicated on the task mesh, so that jitted outputs and inputs keep one sharding and
        # the position step compiles once (its trace guard checks this).
        self._replicated = NamedSharding(self.mesh, PartitionSpec())
        self.camrl = jax.device_put(init_camrl_state(num_tasks), self._replicated)
        self.prior = jnp.asarray(
            load_prior(c.prior, self.task_names) if c.prior else np.zeros(num_tasks, np.float32)
        )
        sac_reg = self._task_sac = env_sac(cfg, self.env, make_regulariser(c))
        num_updates = cfg.update_every * cfg.updates_per_step
        self._position = make_position_step(c, has_prior=bool(c.prior))
        self._task_step = make_task_step(sac_reg, cfg.sac.batch_size, num_updates)
        self._insert_task = jax.jit(rb.insert_task, donate_argnums=0)
        self._act_one = jax.jit(self._act_one_impl)
        self._act_det_one = jax.jit(
            lambda state, policy, task, obs: self.sac.act_deterministic(
                _task(state.actor_params, policy), obs, state.action_mask[task]
            )
        )
        self._indicator = jax.jit(indicator_terms, static_argnames=("a", "b", "c"))
        self._record = jax.jit(update_indicator)
        self._states = jax.jit(_sample_states, static_argnums=2)
        self.embedding_key = jax.random.fold_in(self.update_key, 2**31 - 1)
        self.mode_rng = np.random.default_rng([cfg.seed, 1])
        self.mutual_rng = np.random.default_rng([cfg.seed, 2])
        self.policy_loss = np.zeros(num_tasks, np.float32)  # latest L_t of each task
        self.last_return = np.full(num_tasks, np.nan, np.float32)

    def _act_one_impl(self, state, t, obs, step):
        key = jax.random.fold_in(self.act_key, step)
        return self.sac.act(_task(state.actor_params, t), obs, key, state.action_mask[t])

    # --- the epoch ----------------------------------------------------------------------------
    def train_epoch(self, epoch: int = 0) -> dict:
        c = self.cfg.camrl
        # I_mul from the histories up to the last epoch (empty at epoch 0: z-scores are 0)
        i_mul, terms = self._indicator(
            self.camrl.indicator, epoch, self.policy_loss, self.last_return, a=c.a, b=c.b, c=c.c
        )
        record = {"i_mul": float(i_mul), "i_mul_terms": [float(x) for x in terms]}
        # T = 1: nothing to transfer and no order to learn, every epoch is parallel (SPEC 6)
        curriculum = (
            self.env.num_tasks > 1
            and epoch >= c.warmup_epochs
            and (c.always_curriculum or bool(choose_mode(i_mul, self.mode_rng.uniform())))
        )
        record.update(self.curriculum_epoch() if curriculum else self.parallel_epoch())
        self.policy_loss = np.asarray(record["actor_loss"], np.float32)
        self.last_return = np.asarray(record["train_return"], np.float32)
        self.camrl = self.camrl.replace(
            indicator=self._record(self.camrl.indicator, self.policy_loss, self.last_return)
        )
        record.update(self.mutual_evaluation())
        record["transfer"] = np.asarray(self.camrl.transfer)
        return record

    def curriculum_epoch(self) -> dict:
        """Positions `i = 1..T`: select, Frank-Wolfe, train `t*` alone for K steps (SPEC 2)."""
        num_tasks = self.env.num_tasks
        trained, positions, per_task = np.zeros(num_tasks, bool), [], {}
        self.stats.clear()
        states = self._embedding_states()
        for _ in range(num_tasks):
            self.camrl, rec, omega_inputs = self._position(
                self.camrl,
                self.state,
                jnp.asarray(self.policy_loss),
                self.prior,
                jnp.asarray(trained),
                jnp.asarray(~trained),
                states,
            )
            rec = jax.device_get(rec)
            t = int(rec.task)
            metrics = self.train_task(t, omega_inputs)
            trained[t] = True
            self.policy_loss[t] = metrics["actor_loss"]
            positions.append({"task": t, **rec._asdict(), "metrics": metrics})
            for k, v in metrics.items():
                per_task.setdefault(k, np.full(num_tasks, np.nan))[t] = v
        self.env_steps += self.cfg.steps_per_epoch
        train_return, train_success = self.stats.means()
        return {
            "mode": "curriculum",
            "order": [p["task"] for p in positions],
            "positions": positions,
            "train_return": train_return,
            "train_success": train_success,
            **per_task,
        }

    def _embedding_states(self):
        c = self.cfg.camrl
        if c.similarity != "embedding":
            return jnp.zeros((1, self.env.obs_dim), jnp.float32)
        key = jax.random.fold_in(self.embedding_key, self.update_calls)
        return self._states(self.replay, key, c.embedding_states)

    def train_task(self, t: int, omega_inputs) -> dict:
        """`K` env steps of task `t` only, in chunks of `update_every`, each followed by G
        regularised updates of that task alone."""
        chunks = []
        for _ in range(self.cfg.steps_per_epoch // self.cfg.update_every):
            batch = self.collect_task(t, self.cfg.update_every)
            self.replay = self._insert_task(self.replay, t, batch)
            key = jax.random.fold_in(self.update_key, self.update_calls)
            self.state, metrics = self._task_step(self.state, self.replay, t, key, omega_inputs)
            self.update_calls += 1
            metrics = jax.device_get(metrics)
            self._check_finite(metrics, task=t)
            chunks.append(metrics)
            if self.progress is not None:
                self.progress.update(self.cfg.update_every)
        return {k: float(np.mean([m[k] for m in chunks])) for k in chunks[0]}

    def collect_task(self, t: int, num_steps: int) -> rb.Transition:
        """Step task `t`'s environment alone `num_steps` times: host arrays `[n, ...]`."""
        steps = []
        for _ in range(num_steps):
            obs = self.obs[t].copy()  # self.obs[t] is overwritten in place below
            action = np.asarray(self._act_one(self.state, t, obs, self.act_calls))
            self.act_calls += 1
            result = self.env.step_task(t, action)
            self._check_finite({"reward": result.reward, "action": action.sum()}, task=t)
            steps.append((obs, action, result.reward, result.next_obs, result.terminated))
            done = bool(result.terminated) or bool(result.truncated)
            self.stats.add_task(t, float(result.reward), float(result.success), done)
            self.obs[t] = result.obs
        return self._transition(steps, axis=0)

    # --- mutual evaluation --------------------------------------------------------------------
    def mutual_evaluation(self) -> dict:
        """`mutual_pairs` random pairs `i != j`: task i's deterministic policy on task j and
        j's on i, `p_ij` / `p_ji` = mean return (SPEC section 7). Steps are not budgeted. The
        training episodes are not disturbed: the environments' state is saved before and
        restored after (a suite that cannot save it, Atari, restarts the two tasks' episodes)."""
        c, num_tasks = self.cfg.camrl, self.env.num_tasks
        if num_tasks < 2 or c.mutual_pairs == 0:
            return {}
        performance, pairs, steps = np.asarray(self.camrl.performance).copy(), [], 0
        training = self.env.get_state()
        with self.env.evaluation():
            for _ in range(c.mutual_pairs):
                i, j = (int(x) for x in self.mutual_rng.choice(num_tasks, 2, replace=False))
                for policy, task in ((i, j), (j, i)):
                    performance[policy, task], n = self.policy_on_task(policy, task)
                    steps += n
                pairs.append([i, j])
        if training is not None:
            self.env.set_state(training)
        else:
            for task in sorted({t for pair in pairs for t in pair}):
                self.obs[task] = self.env.reset_task(task)
                self.stats.discard_task(task)
        performance = jax.device_put(jnp.asarray(performance), self._replicated)
        self.camrl = self.camrl.replace(performance=performance)
        return {"mutual_pairs": pairs, "mutual_eval_steps": steps, "performance": performance}

    def policy_on_task(self, policy: int, task: int) -> tuple[float, int]:
        """Mean return of task `policy`'s deterministic policy on task `task`, episodes capped
        at `mutual_horizon` steps, acting among `task`'s valid actions; and the steps taken.
        Leaves `task` mid-episode (the caller restores its training episode).

        As in `camrl_jax.evaluate.evaluate`: a NaN or inf action, reward or observation (or
        return) raises `NonFiniteError` naming both tasks, so `p_ij` is never silently NaN
        ("not measured"); an episode cut short by a crashed env worker is discarded and run
        again (RuntimeError after more than `MAX_DISCARDED_EPISODES` of them)."""
        c, returns, steps, discarded = self.cfg.camrl, [], 0, 0
        names = (self.task_names[task],)
        during = f"mutual evaluation (task '{self.task_names[policy]}''s policy on it)"
        while len(returns) < c.mutual_episodes:
            obs, total, crashed = self.env.reset_task(task), 0.0, False
            restarts = self.env.worker_restart_counts()[task]  # a restart in the reset is fine
            for _ in range(c.mutual_horizon):
                action = np.asarray(self._act_det_one(self.state, policy, task, obs))
                check_finite({"action": action}, names, during)
                result = self.env.step_task(task, action)
                values = {"reward": result.reward, "observation": result.next_obs}
                check_finite(values, names, during)
                total, obs, steps = total + float(result.reward), result.obs, steps + 1
                crashed = self.env.worker_restart_counts()[task] > restarts
                if crashed or bool(result.terminated) or bool(result.truncated):
                    break
            if crashed:
                discarded += 1
                if discarded > MAX_DISCARDED_EPISODES:
                    raise too_many_crashes(names[0], "mutual evaluation")
                continue
            returns.append(total)
        check_finite({"return": np.mean(returns)}, names, during)
        return float(np.mean(returns)), steps

    def describe(self) -> dict:
        return {**super().describe(), "prior": np.asarray(self.prior).tolist()}

    # --- checkpoints --------------------------------------------------------------------------
    def checkpoint_arrays(self) -> dict:
        """The parallel trainer's arrays plus the CAMRL state (`B`, `PR`, the Kendall weights,
        `I_mul`'s histories) and the latest per-task losses and returns."""
        return {
            **super().checkpoint_arrays(),
            "camrl": self.camrl,
            "policy_loss": self.policy_loss,
            "last_return": self.last_return,
        }

    def checkpoint_host(self) -> dict:
        return {
            **super().checkpoint_host(),
            "mode_rng": rng_state(self.mode_rng),
            "mutual_rng": rng_state(self.mutual_rng),
        }

    def load_checkpoint(self, arrays: dict, host: dict) -> None:
        super().load_checkpoint(arrays, host)
        self.camrl = arrays["camrl"]
        self.policy_loss = np.array(arrays["policy_loss"])
        self.last_return = np.array(arrays["last_return"])
        set_rng_state(self.mode_rng, host["mode_rng"])
        set_rng_state(self.mutual_rng, host["mutual_rng"])


def _sample_states(replay: rb.ReplayState, key, count: int):
    """`count` states pooled uniformly from all tasks' buffers (embedding similarity)."""
    k_task, k_row = jax.random.split(key)
    tasks = jax.random.randint(k_task, (count,), 0, replay.size.shape[0])
    rows = jax.random.randint(k_row, (count,), 0, replay.size[tasks])
    return replay.data.obs[tasks, rows]


def _task(stacked, t):
    return jax.tree.map(lambda x: x[t], stacked)
