"""Algorithm 1 of the paper as code: CAMRL's epoch schedule over an env loop and its learner.

Epochs `n < N` are parallel (lines 3-5). Afterwards each epoch computes `I_mul` and draws
`u ~ U[0, 1]` (line 7); SPEC section 3 decides the comparison: a curriculum epoch if
`u < I_mul` (`choose_mode`), else a parallel one (line 9). A curriculum epoch fills positions
`i = 1..T` (lines 11-14): one compiled call selects `t*` and runs Frank-Wolfe on its row of `B`
(`camrl_jax.camrl.curriculum.make_position_step`), then `K` steps of task `t*` alone (only its
environment steps) with the loss `L + kappa * Omega_t`. Every epoch ends with the record of
`I_mul`'s histories and mutual evaluation (SPEC section 7); everything of section 9 goes into
the epoch's record.

The schedule drives any env loop of `camrl_jax.loop` (host-stepped or on device) through its
`parallel_epoch` and `keep_training`, and the loop's CAMRL stepping (`camrl_jax.loop.positions`)
through `train_task` and `policies_on_tasks`; it reads the learner's `state`
and `replay` and imports neither the loop nor the environments. With several processes every
process runs the schedule alike: the jitted steps are global (`B` and the histories
replicated), and what one process measures the positions gather.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from camrl_jax import replay as rb
from camrl_jax.camrl.curriculum import (
    init_camrl_state,
    make_position_step,
    make_regulariser,
    make_task_step,
    make_task_update,
)
from camrl_jax.camrl.indicator import choose_mode, indicator_terms, update_indicator
from camrl_jax.camrl.prior import load_prior
from camrl_jax.checkpoint import rng_state, set_rng_state
from camrl_jax.distributed import fetch
from camrl_jax.sac import SAC
from camrl_jax.sharding import replicate


class TaskTraining(NamedTuple):
    """What an env loop needs to train one task alone: its single-task SAC (`sac`), the jitted
    `act(state, t, obs, step)`, `insert(replay, t, batch)` and regularised
    `step(state, replay, t, key, omega_inputs)`, and `update`, the same step unjitted (the
    on-device loop scans it)."""

    sac: SAC
    act: Callable
    insert: Callable
    step: Callable
    update: Callable


class CAMRLSchedule:
    """`ALGO=camrl`'s epochs over `loop` (module docstring). `make_sac(regulariser)` builds the
    run's single-task SAC functions (None: plain SAC) for the env's spaces; `positions` steps
    one task (`camrl_jax.loop.positions`)."""

    kind = "camrl"

    def __init__(self, ctx, learner, loop, positions, make_sac: Callable[..., SAC]):
        cfg, c, num_tasks = ctx.cfg, ctx.cfg.camrl, ctx.num_tasks
        self.ctx, self.learner, self.loop, self.cfg = ctx, learner, loop, c
        self.positions = positions
        # Replicated on the task mesh, so that jitted outputs and inputs keep one sharding and
        # the position step compiles once (its trace guard checks this).
        self.camrl = replicate(init_camrl_state(num_tasks), ctx.mesh)  # line 2
        self.prior = jnp.asarray(
            load_prior(c.prior, ctx.task_names) if c.prior else np.zeros(num_tasks, np.float32)
        )
        self.sac = sac = make_sac(None)
        task_sac = make_sac(make_regulariser(c))
        num_updates = ctx.updates_per_call
        basis_states = c.transfer_space == "policy"  # Omega on every task's replay states
        self._position = make_position_step(c, has_prior=bool(c.prior))
        self.task = TaskTraining(
            sac,
            act=jax.jit(self._act_one),
            insert=jax.jit(rb.insert_task, donate_argnums=0),
            step=make_task_step(task_sac, cfg.sac.batch_size, num_updates, basis_states),
            update=make_task_update(task_sac, cfg.sac.batch_size, num_updates, basis_states),
        )
        self._act_deterministic = jax.jit(
            lambda state, policy, task, obs: sac.act_deterministic(
                _task(state.actor_params, policy), obs, state.action_mask[task]
            )
        )
        self._indicator = jax.jit(indicator_terms, static_argnames=("a", "b", "c"))
        self._record = jax.jit(update_indicator)
        self._states = jax.jit(_sample_states, static_argnums=2)
        self.embedding_key = jax.random.fold_in(ctx.update_key, 2**31 - 1)
        self.mode_rng = np.random.default_rng([cfg.seed, 1])
        self.mutual_rng = np.random.default_rng([cfg.seed, 2])
        self.policy_loss = np.zeros(num_tasks, np.float32)  # latest L_t of each task
        self.last_return = np.full(num_tasks, np.nan, np.float32)

    def _act_one(self, state, t, obs, step):
        key = jax.random.fold_in(self.ctx.act_key, step)
        return self.sac.act(_task(state.actor_params, t), obs, key, state.action_mask[t])

    # --- the epoch ----------------------------------------------------------------------------
    def epoch(self, epoch: int) -> dict:
        """One epoch `n = epoch` of Algorithm 1 (lines 3-15), then mutual evaluation."""
        c = self.cfg
        # line 7: I_mul from the histories up to the last epoch (empty at epoch 0: z = 0)
        i_mul, terms = fetch(
            self._indicator(
                self.camrl.indicator, epoch, self.policy_loss, self.last_return, a=c.a, b=c.b, c=c.c
            )
        )
        record = {"i_mul": float(i_mul), "i_mul_terms": [float(x) for x in terms]}
        record.update(
            self.curriculum_epoch() if self.curriculum(epoch, i_mul) else self.loop.parallel_epoch()
        )
        self.policy_loss = np.asarray(record["actor_loss"], np.float32)
        self.last_return = np.asarray(record["train_return"], np.float32)
        self.camrl = self.camrl.replace(
            indicator=self._record(self.camrl.indicator, self.policy_loss, self.last_return)
        )
        record.update(self.mutual_evaluation())
        record["transfer"] = fetch(self.camrl.transfer)
        return record

    def curriculum(self, epoch: int, i_mul) -> bool:
        """Whether epoch `epoch` is a curriculum epoch: never in the warm-up (lines 3-5); then
        `u < I_mul` (line 8, SPEC section 3). `T = 1`: nothing to transfer and no order to
        learn, every epoch is parallel (SPEC section 6)."""
        c = self.cfg
        return (
            self.ctx.num_tasks > 1
            and epoch >= c.warmup_epochs
            and (c.always_curriculum or bool(choose_mode(i_mul, self.mode_rng.uniform())))
        )

    def curriculum_epoch(self) -> dict:
        """Positions `i = 1..T` (lines 11-14): select `t*` among the untrained tasks and run
        Frank-Wolfe on its row of `B` (one compiled call), then train `t*` alone for K steps."""
        ctx, num_tasks = self.ctx, self.ctx.num_tasks
        trained, positions, per_task = np.zeros(num_tasks, bool), [], {}
        ctx.stats.clear()
        states = self._embedding_states()
        for _ in range(num_tasks):
            self.camrl, rec, omega_inputs = self._position(  # lines 11-13
                self.camrl,
                self.learner.state,
                jnp.asarray(self.policy_loss),
                self.prior,
                jnp.asarray(trained),
                jnp.asarray(~trained),
                states,
            )
            rec = fetch(rec)
            t = int(rec.task)
            metrics = self.positions.train_task(t, self.task, omega_inputs)  # line 14
            trained[t] = True
            self.policy_loss[t] = metrics["actor_loss"]
            positions.append({"task": t, **rec._asdict(), "metrics": metrics})
            for k, v in metrics.items():
                per_task.setdefault(k, np.full(num_tasks, np.nan))[t] = v
        ctx.env_steps += ctx.cfg.steps_per_epoch
        train_return, train_success = ctx.episode_means()
        return {
            "mode": "curriculum",
            "order": [p["task"] for p in positions],
            "positions": positions,
            "train_return": train_return,
            "train_success": train_success,
            **per_task,
        }

    def _embedding_states(self):
        c, ctx = self.cfg, self.ctx
        if c.similarity != "embedding":
            return jnp.zeros((1, ctx.env.obs_dim), jnp.float32)
        key = jax.random.fold_in(self.embedding_key, ctx.update_calls)
        return self._states(self.learner.replay, key, c.embedding_states)

    # --- mutual evaluation --------------------------------------------------------------------
    def mutual_evaluation(self) -> dict:
        """`mutual_pairs` random pairs `i != j`: task i's deterministic policy on task j and
        j's on i, `p_ij` / `p_ji` = mean return (SPEC section 7), the episodes of different
        tasks stepped together where the envs allow (`policies_on_tasks`). Steps are not
        budgeted. The training episodes are not disturbed (`keep_training`)."""
        c, num_tasks = self.cfg, self.ctx.num_tasks
        if num_tasks < 2 or c.mutual_pairs == 0:
            return {}
        performance, steps = np.array(fetch(self.camrl.performance)), 0
        pairs = [
            [int(x) for x in self.mutual_rng.choice(num_tasks, 2, replace=False)]
            for _ in range(c.mutual_pairs)
        ]
        directions = [d for i, j in pairs for d in ((i, j), (j, i))]
        with self.loop.keep_training() as touched:
            touched.update(t for pair in pairs for t in pair)
            results = self.positions.policies_on_tasks(directions, self._act_deterministic)
        for (policy, task), (p, n) in zip(directions, results, strict=True):
            performance[policy, task] = p
            steps += n
        self.camrl = self.camrl.replace(performance=replicate(performance, self.ctx.mesh))
        return {"mutual_pairs": pairs, "mutual_eval_steps": steps, "performance": performance}

    # --- checkpoints --------------------------------------------------------------------------
    def checkpoint_arrays(self) -> dict:
        """The CAMRL state (`B`, `PR`, the Kendall weights, `I_mul`'s histories) and the latest
        per-task losses and returns."""
        return {
            "camrl": self.camrl,
            "policy_loss": self.policy_loss,
            "last_return": self.last_return,
        }

    def checkpoint_host(self) -> dict:
        return {"mode_rng": rng_state(self.mode_rng), "mutual_rng": rng_state(self.mutual_rng)}

    def load(self, arrays: dict, host: dict) -> None:
        self.camrl = arrays["camrl"]
        self.policy_loss = np.array(arrays["policy_loss"])
        self.last_return = np.array(arrays["last_return"])
        set_rng_state(self.mode_rng, host["mode_rng"])
        set_rng_state(self.mutual_rng, host["mutual_rng"])

    def describe(self) -> dict:
        return {"prior": np.asarray(self.prior).tolist()}


def _sample_states(replay: rb.ReplayState, key, count: int):
    """`count` states pooled uniformly from all tasks' buffers (embedding similarity)."""
    k_task, k_row = jax.random.split(key)
    tasks = jax.random.randint(k_task, (count,), 0, replay.size.shape[0])
    rows = jax.random.randint(k_row, (count,), 0, replay.size[tasks])
    return replay.data.obs[tasks, rows]


def _task(stacked, t):
    return jax.tree.map(lambda x: x[t], stacked)
