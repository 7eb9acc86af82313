"""The on-device env loop of pure-JAX suites (Brax): acting, env steps, insertion and updates in
one jitted call per epoch (DESIGN.md, performance design).

The host loop (`camrl_jax.loop.host`) runs each env step as its own Python iteration. Here a
parallel epoch is a `lax.scan` over its `steps_per_epoch / update_every` chunks, each a
`lax.scan` over `update_every` env steps of all tasks, then one insertion and the `G` vmapped
updates (a curriculum position's `K` steps of one task: `camrl_jax.loop.positions`). Evaluation
runs on device too.

The random streams are the host loop's: action keys `fold_in(act_key, act_calls)` (split over
the tasks in parallel mode), update keys `fold_in(update_key, update_calls)`, and the env's own
auto-reset keys. So from the same state the on-device epoch computes what the host-driven
epoch computes (tested), up to XLA's fusion of floating-point operations.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np

from camrl_jax import replay as rb
from camrl_jax.errors import check_finite
from camrl_jax.loop.context import RunContext
from camrl_jax.loop.host import HostEnvLoop
from camrl_jax.loop.learner import ReplayLearner
from camrl_jax.sharding import shard_tasks


class DeviceEnvLoop:
    """Steps `ctx.env.device_env` (a pure `DeviceEnv`, `camrl_jax.envs.brax`) inside jitted
    scans for a `ReplayLearner` (module docstring)."""

    kind = "device"

    def __init__(self, ctx: RunContext, learner: ReplayLearner):
        self.ctx, self.learner = ctx, learner
        self.host = HostEnvLoop(ctx, learner)  # mutual evaluation steps tasks from the host
        env = ctx.env
        self.device_env = env.device_env
        # The env state is stacked [T, ...] like the agents: split it over the same task mesh,
        # so that each device steps the environments of its own tasks.
        env.env_state = shard_tasks(env.env_state, ctx.mesh)
        self.prefill_key = jax.random.fold_in(ctx.act_key, 2**31 - 1)  # past any act_calls
        self._epoch = jax.jit(self._epoch_impl, donate_argnums=(0, 1, 2))
        self._prefill_chunk = jax.jit(self._random_chunk, donate_argnums=(0, 1))
        self._evaluate = jax.jit(self._evaluate_impl, static_argnums=2)

    # --- the jitted programs ------------------------------------------------------------------
    def _collect(self, state, env_state, act_calls):
        """`n` steps of all tasks: transitions `[T, n, ...]` and per-step outputs `[n, T]`."""
        ctx, agent = self.ctx, self.learner.agent

        def body(env_state, i):
            keys = jax.random.split(jax.random.fold_in(ctx.act_key, act_calls + i), ctx.num_tasks)
            action = agent.act(state, env_state.obs, keys)
            new_state, out = self.device_env.step(env_state, action)
            terminal = out.terminated.astype(jnp.float32)
            transition = rb.Transition(env_state.obs, action, out.reward, out.next_obs, terminal)
            return new_state, (transition, step_record(out, action))

        n = ctx.cfg.update_every
        env_state, (transitions, record) = jax.lax.scan(body, env_state, jnp.arange(n))
        return env_state, _swap_steps_and_tasks(transitions), record

    def _epoch_impl(self, state, replay, env_state, act_calls, update_calls):
        cfg, update = self.ctx.cfg, self.learner.make_update
        n = cfg.update_every

        def chunk(carry, c):
            state, replay, env_state = carry
            env_state, transitions, record = self._collect(state, env_state, act_calls + c * n)
            replay = rb.insert(replay, transitions)
            key = jax.random.fold_in(self.ctx.update_key, update_calls + c)
            state, metrics = update(state, replay, key)
            return (state, replay, env_state), (metrics, record)

        carry, (metrics, record) = jax.lax.scan(
            chunk, (state, replay, env_state), jnp.arange(cfg.steps_per_epoch // n)
        )
        return *carry, metrics, record

    def _random_chunk(self, replay, env_state, key):
        """`n` uniform-random-action steps of all tasks, inserted (prefill)."""
        env = self.ctx.env

        def body(env_state, k):
            action = jax.random.uniform(k, (env.num_tasks, env.act_dim), minval=-1.0, maxval=1.0)
            new_state, out = self.device_env.step(env_state, action)
            terminal = out.terminated.astype(jnp.float32)
            transition = rb.Transition(env_state.obs, action, out.reward, out.next_obs, terminal)
            return new_state, (transition, step_record(out, action))

        keys = jax.random.split(key, self.ctx.cfg.update_every)
        env_state, (transitions, record) = jax.lax.scan(body, env_state, keys)
        return rb.insert(replay, _swap_steps_and_tasks(transitions)), env_state, record

    # --- parallel mode ------------------------------------------------------------------------
    def prefill(self) -> None:
        """`cfg.prefill` uniform-random-action steps per task, on device, in chunks of
        `update_every` (rounded up to whole chunks)."""
        ctx, learner, env = self.ctx, self.learner, self.ctx.env
        for c in range(-(-ctx.cfg.prefill // ctx.cfg.update_every)):
            key = jax.random.fold_in(self.prefill_key, c)
            learner.replay, env.env_state, record = self._prefill_chunk(
                learner.replay, env.env_state, key
            )
            self._record_steps(record)
        ctx.obs = np.array(env.env_state.obs)

    def parallel_epoch(self) -> dict:
        """One parallel-mode epoch as one jitted call; see the module docstring."""
        ctx, cfg, learner, env = self.ctx, self.ctx.cfg, self.learner, self.ctx.env
        ctx.stats.clear()
        learner.state, learner.replay, env.env_state, metrics, record = self._epoch(
            learner.state, learner.replay, env.env_state, ctx.act_calls, ctx.update_calls
        )
        ctx.act_calls += cfg.steps_per_epoch
        ctx.update_calls += ctx.chunks_per_epoch
        self._record_steps(jax.device_get(record))
        metrics = jax.device_get(metrics)  # [chunks, T]
        ctx.check_finite({k: np.moveaxis(v, -1, 0) for k, v in metrics.items()})  # [T, chunks]
        ctx.advance_progress(cfg.steps_per_epoch * env.num_tasks)
        ctx.obs = np.array(env.env_state.obs)
        train_return, train_success = ctx.stats.means()
        return {
            "mode": "parallel",
            "train_return": train_return,
            "train_success": train_success,
            **{k: np.mean(v, axis=0) for k, v in metrics.items()},
        }

    def _record_steps(self, record) -> None:
        """Feed per-step outputs `[..., n, T]` to the episode statistics, checking finiteness
        in the host loop's order (action, then reward and observation, step by step)."""
        ctx = self.ctx
        record = {k: np.asarray(v).reshape(-1, *np.shape(v)[-1:]) for k, v in record.items()}
        for i in range(record["reward"].shape[0]):
            ctx.check_finite({"action": record["action"][i]})
            ctx.check_finite({"reward": record["reward"][i], "observation": record["obs"][i]})
            ctx.stats.add(record["reward"][i], record["success"][i], record["done"][i])
            ctx.env_steps += 1

    # --- evaluations --------------------------------------------------------------------------
    @contextlib.contextmanager
    def keep_training(self):
        """`HostEnvLoop.keep_training`; the restored env state goes back onto the mesh."""
        with self.host.keep_training() as touched:
            yield touched
        env = self.ctx.env
        env.env_state = shard_tasks(env.env_state, self.ctx.mesh)

    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`episodes` deterministic-policy episodes of every task, on device, from their own
        reset: the one the host loop's evaluation makes (the env's next reset key, which is not
        consumed). The training episodes' env state and the reset key stay as they were. A NaN
        or inf action, reward or observation in the steps the host loop would take (or a
        non-finite mean return) raises `NonFiniteError` naming the task, as `evaluate` does."""
        start = shard_tasks(self.ctx.env.peek_reset(), self.ctx.mesh)
        mean_return, success, bad = jax.device_get(
            self._evaluate(self.learner.state, start, episodes)
        )
        flags = {name: np.where(b, np.nan, 0.0) for name, b in bad.items()}
        check_finite(
            {**flags, "return": mean_return},
            self.ctx.task_names,
            f"during evaluation (on device; {episodes} episodes counted)",
        )
        return mean_return, success

    def _evaluate_impl(self, state, env_state, episodes: int):
        """Scan `episodes * max_episode_steps` steps (enough for `episodes` episodes of every
        task) and average the first `episodes` finished ones: `(return [T], success [T], bad)`,
        `bad` `{"action", "reward", "observation": [T] bool}`: that quantity was NaN or inf at
        a step the host loop takes (while some task has fewer than `episodes` episodes)."""
        num_tasks, max_steps = self.ctx.env.num_tasks, self.ctx.env.max_episode_steps
        act = self.learner.agent.act_deterministic

        def body(carry, _):
            env_state, running, succeeded, done_count, total, total_success, bad = carry
            action = act(state, env_state.obs)
            env_state, out = self.device_env.step(env_state, action)
            active = (done_count < episodes).any()
            bad = {
                "action": bad["action"] | (active & ~_finite_rows(action)),
                "reward": bad["reward"] | (active & ~jnp.isfinite(out.reward)),
                "observation": bad["observation"] | (active & ~_finite_rows(out.next_obs)),
            }
            running = running + out.reward
            succeeded = succeeded | (out.success > 0)
            done = out.terminated | out.truncated
            counted = done & (done_count < episodes)
            total = total + jnp.where(counted, running, 0.0)
            total_success = total_success + jnp.where(counted, succeeded, 0.0)
            done_count = done_count + done
            running, succeeded = jnp.where(done, 0.0, running), succeeded & ~done
            carry = (env_state, running, succeeded, done_count, total, total_success, bad)
            return carry, None

        zeros = jnp.zeros(num_tasks)
        bad = {k: zeros > 0 for k in ("action", "reward", "observation")}
        init = (env_state, zeros, zeros > 0, jnp.zeros(num_tasks, jnp.int32), zeros, zeros, bad)
        carry, _ = jax.lax.scan(body, init, None, length=episodes * max_steps)
        return carry[4] / episodes, carry[5] / episodes, carry[6]

    # --- checkpoints --------------------------------------------------------------------------
    def load_env_state(self, env_state) -> None:
        """A resume: the saved env state, put back onto the task mesh."""
        self.host.load_env_state(env_state)
        env = self.ctx.env
        env.env_state = shard_tasks(env.env_state, self.ctx.mesh)


def _swap_steps_and_tasks(tree):
    """Scan outputs `[n, T, ...]` -> buffer layout `[T, n, ...]`."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


def _finite_rows(x):
    """`[T]`: whether every entry of row `t` of `x` `[T, ...]` is finite."""
    return jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1)


def step_record(out, action) -> dict:
    """What the host needs of one step of all tasks: `[T]` each."""
    return {
        "reward": out.reward,
        "success": out.success,
        "done": out.terminated | out.truncated,
        "obs": jnp.sum(out.next_obs, axis=-1),
        "action": jnp.mean(action, axis=-1),
    }
