"""The learners an env loop feeds: replay-backed (an `Agent`) or rollout-backed (`ALGO=ac`).

Both hold the run's state pytree of all T tasks on the task mesh and the policies the env loop
acts with (`Policies`). `ReplayLearner.train_chunk` takes a chunk of `update_every` env steps
per task, inserts it into the replay buffer in one call and runs `update_every *
updates_per_step` updates in one jitted call (SPEC section 2). `RolloutLearner.train_chunk`
collects rollouts of `ac.n_steps` steps and makes one actor-critic update per rollout, with no
replay buffer and no random prefill.

Acting overlaps learning (`cfg.overlap`, on by default): the update call is dispatched
asynchronously and the next chunk's env steps act, on the acting device
(`camrl_jax.sharding.acting_device`), with a copy of the policy taken just before that update.
So the policies act with parameters one update call (G gradient steps) old, except in each
epoch's first chunk, which acts with the current ones; a NaN in an update's losses is reported
after the next chunk's env steps, before its parameters ever act. `overlap=False` acts with the
newest parameters and waits for each update.
"""

from __future__ import annotations

import jax
import numpy as np

from camrl_jax import distributed
from camrl_jax import replay as rb
from camrl_jax.agent import Agent
from camrl_jax.baselines.ac import AC, Rollout
from camrl_jax.config import replay_capacity_for
from camrl_jax.imitation import IMITATION_STREAM, check_capacity, make_imitation
from camrl_jax.loop.context import RunContext
from camrl_jax.sharding import acting_device, create_sharded

DIAGNOSTIC_STATES = 256  # replay states per task that `actor_dead_units` looks at


class Policies:
    """The agent's jitted acting functions and the copy of the policies the env loop acts with."""

    def __init__(self, ctx: RunContext, agent: Agent):
        self.ctx, self.agent = ctx, agent
        self.device = acting_device()
        self._act = jax.jit(self._act_impl)
        self._act_deterministic = jax.jit(agent.act_deterministic)
        self.acting = None

    def _act_impl(self, state, obs, step):
        keys = jax.random.split(jax.random.fold_in(self.ctx.act_key, step), obs.shape[0])
        return self.agent.act(state, obs, keys)

    def set_acting(self, state) -> None:
        """Act with `state`'s policies from now on (`copy`)."""
        self.acting = self.copy(state)

    def copy(self, state, one_device: bool = False):
        """`state`'s `acting_view` (all T tasks: with several processes, gathered from every
        process) on the acting device; without one, on this process's first device if there
        are several processes or `one_device`, else left on the task mesh. (On host devices a
        policy split over the mesh costs more than it computes: MT10 on 2 CPU devices, 1.36 ms
        a step against 0.05 ms on one.)"""
        view = self.agent.acting_view(state)
        if self.ctx.processes > 1:
            view = distributed.fetch(view)
        device = self.device
        if device is None and (self.ctx.processes > 1 or one_device):
            device = jax.local_devices()[0]
        return view if device is None else jax.device_put(view, device)

    def explore(self, obs: np.ndarray, state=None) -> np.ndarray:
        """Exploration actions of this process's tasks at `obs` `[T_local, o]` (host array),
        with the acting copy (or `state`); advances `act_calls`."""
        ctx = self.ctx
        policies = self.acting if state is None else state
        action = self._act(policies, ctx.all_rows(obs), ctx.act_calls)
        ctx.act_calls += 1
        return np.asarray(action)[ctx.local]

    def deterministic(self, state):
        """The deterministic policy of `state` as a host function of `[T_local, o]` obs."""
        acting, ctx = self.copy(state, one_device=True), self.ctx
        return lambda obs: np.asarray(self._act_deterministic(acting, ctx.all_rows(obs)))[ctx.local]


def init_state(ctx: RunContext, agent: Agent):
    """The agent's initial state of all T tasks, placed on the task mesh."""
    mask = ctx.env.action_mask
    state = agent.init(ctx.init_key, ctx.num_tasks, None if mask is None else ctx.gather(mask))
    return agent.shard(state, ctx.mesh)


class ReplayLearner:
    """An `Agent` of `camrl_jax.agent` fed from the replay buffer (module docstring)."""

    kind = "replay"

    def __init__(
        self,
        ctx: RunContext,
        agent: Agent,
        replay_capacity: int | None = None,
        demos: list[rb.Transition] | None = None,
    ):
        """`replay_capacity` overrides the config's (a resumed run keeps its checkpoint's).
        `demos`: each task's demonstrations for the imitation phase (`imitate`); the automatic
        capacity counts the most of them instead of `cfg.prefill`, and a capacity below them is
        refused."""
        cfg, env = ctx.cfg, ctx.env
        self.ctx, self.agent = ctx, agent
        self.state = init_state(ctx, agent)
        num_tasks, obs_dim, act_dim = ctx.num_tasks, env.obs_dim, env.act_dim
        buffer = dict(discrete=env.discrete, obs_dtype=env.obs_dtype)
        per_transition = rb.bytes_per_transition(obs_dim, act_dim, **buffer)
        sized = cfg if not demos else cfg.replace(prefill=max(len(d.reward) for d in demos))
        self.capacity = replay_capacity or replay_capacity_for(sized, num_tasks, per_transition)
        if demos:
            check_capacity(demos, ctx.task_names, self.capacity)
        self.replay = create_sharded(
            lambda: rb.init_replay(num_tasks, self.capacity, obs_dim, act_dim, **buffer),
            ctx.mesh,
        )
        self.replay_bytes = self.capacity * num_tasks * per_transition
        self._insert = jax.jit(rb.insert, donate_argnums=0)
        self.make_update = agent.make_update(cfg.sac.batch_size, ctx.updates_per_call)  # unjitted
        # Overlap acts with the state before an update while it runs: it must stay alive.
        self._update = jax.jit(self.make_update, donate_argnums=() if cfg.overlap else 0)
        self.policies = Policies(ctx, agent)
        self._diagnostics = jax.jit(self._diagnostics_impl)
        self.policies.set_acting(self.state)
        self._pending = []  # metrics of dispatched updates not yet fetched and checked

    def start_epoch(self) -> None:
        """Each epoch starts acting with the current policies."""
        self.policies.set_acting(self.state)

    def explore(self, obs: np.ndarray) -> np.ndarray:
        return self.policies.explore(obs)

    def transition(self, steps, axis: int) -> rb.Transition:
        """Stack per-step `(obs, action, reward, next_obs, terminal)` tuples along `axis` into
        host arrays of the replay buffer's dtypes."""
        dtypes = rb.Transition(*(leaf.dtype for leaf in self.replay.data))
        columns = (np.stack(c, axis=axis) for c in zip(*steps))
        return rb.Transition(*(c.astype(d, copy=False) for c, d in zip(columns, dtypes)))

    def insert(self, transitions: rb.Transition) -> None:
        """Insert this process's host rows `[T_local, n, ...]` into the buffer."""
        self.replay = self._insert(self.replay, self.ctx.to_mesh(transitions))

    def imitate(self, demos: list[rb.Transition]) -> dict:
        """The imitation phase (`camrl_jax.imitation`): task t's demonstrations `demos[t]` into
        its buffer, then behaviour cloning of the actors. Returns `demo_transitions`,
        `imitation_loss_before` and `imitation_loss` (each `[T]`) and `imitation_steps`."""
        ctx, cfg = self.ctx, self.ctx.cfg
        insert = jax.jit(rb.insert_task, donate_argnums=0)
        for t, transitions in enumerate(demos):
            self.replay = insert(self.replay, np.int32(t), transitions)
        imitate = jax.jit(
            make_imitation(self.agent, cfg.sac.batch_size, cfg.imitation_steps, cfg.imitation_lr)
        )
        key = jax.random.fold_in(ctx.update_key, IMITATION_STREAM)
        self.state, before, after = imitate(self.state, self.replay, key)
        before, after = distributed.fetch((before, after))
        ctx.check_finite({"imitation_loss": after})
        self.policies.set_acting(self.state)
        return {
            "demo_transitions": [len(d.reward) for d in demos],
            "imitation_steps": cfg.imitation_steps,
            "imitation_loss_before": np.asarray(before),
            "imitation_loss": np.asarray(after),
        }

    def train_chunk(self, loop) -> dict | None:
        """`update_every` env steps per task (`loop.collect`), one insert, then one jitted call
        of G updates. Returns the metrics `{name: [T]}` of this chunk's update, or with
        `cfg.overlap` those of the previous chunk's (None in an epoch's first chunk): this
        one's is still running."""
        ctx, cfg = self.ctx, self.ctx.cfg
        transitions = loop.collect(cfg.update_every)
        metrics = self.fetch_updates()
        self.insert(transitions)
        key = jax.random.fold_in(ctx.update_key, ctx.update_calls)
        if cfg.overlap:
            self.policies.set_acting(self.state)  # the policies the next chunk acts with
        self.state, update_metrics = self._update(self.state, self.replay, key)
        self._pending.append(update_metrics)
        ctx.update_calls += 1
        ctx.advance_progress(cfg.update_every * ctx.num_tasks)
        if not cfg.overlap:
            self.policies.set_acting(self.state)
            metrics = self.fetch_updates()
        return metrics

    def fetch_updates(self) -> dict | None:
        """Wait for the dispatched updates; return their metrics `{name: [T]}` (None if none is
        pending) after checking them for NaN/inf."""
        if not self._pending:
            return None
        pending, self._pending = self._pending, []
        for metrics in (fetched := distributed.fetch(pending)):
            self.ctx.check_finite(metrics)
        return fetched[-1]

    def _diagnostics_impl(self, state, replay, key):
        keys = jax.random.split(key, self.ctx.num_tasks)
        states = rb.sample(replay, keys, DIAGNOSTIC_STATES).obs  # [T, M, o]
        return self.agent.diagnostics(state, states)

    def diagnostics(self, epoch: int) -> dict:
        """The agent's per-task network diagnostics (`Agent.diagnostics`, `{name: [T]}`) on
        `DIAGNOSTIC_STATES` replay states per task; {} for an agent without them. Its key is its
        own: no other random stream moves."""
        if self.agent.diagnostics is None:
            return {}
        key = jax.random.fold_in(jax.random.fold_in(self.ctx.update_key, 2**31 - 2), epoch)
        values = distributed.fetch(self._diagnostics(self.state, self.replay, key))
        return {name: np.asarray(v) for name, v in values.items()}

    def checkpoint_arrays(self) -> dict:
        """The agents with their optimiser states and the replay buffer."""
        return {"agents": self.state, "replay": self.replay}

    def free(self) -> None:
        """Drop the arrays before a restore reads the saved ones."""
        self.state = self.replay = None

    def load(self, arrays: dict) -> None:
        self.state, self.replay = arrays["agents"], arrays["replay"]


class RolloutLearner:
    """`ALGO=ac`: every task steps with its own policy; each rollout of `ac.n_steps` env steps
    per task is one vmapped actor-critic update of all T tasks (one jitted call)."""

    kind = "rollout"
    capacity = replay_bytes = 0
    replay = None

    def __init__(self, ctx: RunContext, ac: AC, replay_capacity=None, demos=None):
        """(No replay buffer: `replay_capacity` and `demos`, the arguments every learner of
        the registry takes, do not apply; `validate` refuses demonstrations for `ac`.)"""
        self.ctx, self.ac = ctx, ac
        self.agent = Agent(ac.init, ac.act, ac.act_deterministic, None, ac.shard)
        self.state = init_state(ctx, self.agent)
        self._rollout_update = jax.jit(ac.update, donate_argnums=0)
        self.policies = Policies(ctx, self.agent)
        self.policies.set_acting(self.state)

    def start_epoch(self) -> None:
        self.policies.set_acting(self.state)

    def train_chunk(self, loop) -> dict:
        """`update_every` env steps per task: one update per rollout of `ac.n_steps` steps,
        acting with the newest policies."""
        ctx, cfg = self.ctx, self.ctx.cfg
        metrics = []
        for _ in range(cfg.update_every // cfg.ac.n_steps):
            rollout = self.collect_rollout(loop)
            key = jax.random.fold_in(ctx.update_key, ctx.update_calls)
            self.state, m = self._rollout_update(self.state, rollout, key)
            ctx.update_calls += 1
            m = jax.device_get(m)
            ctx.check_finite(m)
            metrics.append(m)
        ctx.advance_progress(cfg.update_every * ctx.num_tasks)
        return {k: np.mean([m[k] for m in metrics], axis=0) for k in metrics[0]}

    def collect_rollout(self, loop) -> Rollout:
        """`ac.n_steps` steps of every task with the current policies: host arrays `[T, n, ...]`
        (the raw actions; the environments get `ac.env_action` of them)."""
        steps = loop.collect_steps(
            self.ctx.cfg.ac.n_steps,
            lambda obs: self.policies.explore(obs, self.state),
            env_action=lambda action: np.asarray(self.ac.env_action(action)),
        )
        obs, action, reward, next_obs, terminal, done = (np.stack(c, axis=1) for c in zip(*steps))
        f32 = np.float32
        return Rollout(
            obs, action, reward.astype(f32), next_obs, terminal.astype(f32), done.astype(f32)
        )

    def fetch_updates(self) -> None:
        """Nothing is pending: each update is fetched and checked at once."""

    def diagnostics(self, epoch: int) -> dict:
        return {}

    def checkpoint_arrays(self) -> dict:
        """The agents with their optimiser states (no replay buffer)."""
        return {"agents": self.state}

    def free(self) -> None:
        self.state = None

    def load(self, arrays: dict) -> None:
        self.state = arrays["agents"]
