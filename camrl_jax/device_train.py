"""On-device training for pure-JAX suites (Brax): acting, env steps, insertion and updates in
one jitted call per epoch (DESIGN.md, performance design).

The host-driven `Trainer` runs each env step as its own Python iteration (act, step, copy to the
host). Here a parallel epoch is a `lax.scan` over its `steps_per_epoch / update_every` chunks,
each a `lax.scan` over `update_every` env steps of all tasks, then one insertion and the `G`
vmapped updates; a curriculum position's `K` steps of one task are the same with the
single-task step and update. The Python loop only handles epochs and modes.

The random streams are the host trainer's: action keys `fold_in(act_key, act_calls)` (split over
the tasks in parallel mode), update keys `fold_in(update_key, update_calls)`, and the env's own
auto-reset keys. So from the same state the on-device epoch computes what the host-driven
epoch computes (tested), up to XLA's fusion of floating-point operations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from camrl_jax import replay as rb
from camrl_jax.camrl.curriculum import make_task_update
from camrl_jax.camrl.trainer import CAMRLTrainer
from camrl_jax.evaluate import check_finite
from camrl_jax.sharding import shard_tasks
from camrl_jax.trainer import Trainer


def _swap_steps_and_tasks(tree):
    """Scan outputs `[n, T, ...]` -> buffer layout `[T, n, ...]`."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


class OnDeviceLoop:
    """Mixin over `Trainer` / `CAMRLTrainer` for envs with a pure `device_env` (see
    `camrl_jax.envs.brax`): replaces the host acting loops by jitted scans on the env's state."""

    def _init_device_loop(self) -> None:
        cfg, env = self.cfg, self.env
        self.device_env = env.device_env
        # The env state is stacked [T, ...] like the agents: split it over the same task mesh,
        # so that each device steps the environments of its own tasks.
        env.env_state = shard_tasks(env.env_state, self.mesh)
        num_updates = cfg.update_every * cfg.updates_per_step
        chunks = cfg.steps_per_epoch // cfg.update_every
        update = self.agent.make_update(cfg.sac.batch_size, num_updates)
        step_env, n = self.device_env.step, cfg.update_every
        act_key, update_key, agent = self.act_key, self.update_key, self.agent

        def collect(state, env_state, act_calls):
            """`n` steps of all tasks: transitions `[T, n, ...]` and per-step outputs `[n, T]`."""

            def body(carry, i):
                env_state = carry
                keys = jax.random.split(jax.random.fold_in(act_key, act_calls + i), env.num_tasks)
                action = agent.act(state, env_state.obs, keys)
                new_state, out = step_env(env_state, action)
                terminal = out.terminated.astype(jnp.float32)
                transition = rb.Transition(
                    env_state.obs, action, out.reward, out.next_obs, terminal
                )
                return new_state, (transition, _step_record(out, action))

            env_state, (transitions, record) = jax.lax.scan(body, env_state, jnp.arange(n))
            return env_state, _swap_steps_and_tasks(transitions), record

        def epoch(state, replay, env_state, act_calls, update_calls):
            def chunk(carry, c):
                state, replay, env_state = carry
                env_state, transitions, record = collect(state, env_state, act_calls + c * n)
                replay = rb.insert(replay, transitions)
                key = jax.random.fold_in(update_key, update_calls + c)
                state, metrics = update(state, replay, key)
                return (state, replay, env_state), (metrics, record)

            carry, (metrics, record) = jax.lax.scan(
                chunk, (state, replay, env_state), jnp.arange(chunks)
            )
            return *carry, metrics, record

        def random_chunk(replay, env_state, key):
            """`n` uniform-random-action steps of all tasks, inserted (prefill)."""

            def body(env_state, k):
                action = jax.random.uniform(
                    k, (env.num_tasks, env.act_dim), minval=-1.0, maxval=1.0
                )
                new_state, out = step_env(env_state, action)
                terminal = out.terminated.astype(jnp.float32)
                transition = rb.Transition(
                    env_state.obs, action, out.reward, out.next_obs, terminal
                )
                return new_state, (transition, _step_record(out, action))

            env_state, (transitions, record) = jax.lax.scan(
                body, env_state, jax.random.split(key, n)
            )
            return rb.insert(replay, _swap_steps_and_tasks(transitions)), env_state, record

        self._device_epoch = jax.jit(epoch, donate_argnums=(0, 1, 2))
        self._device_prefill_chunk = jax.jit(random_chunk, donate_argnums=(0, 1))
        self.prefill_key = jax.random.fold_in(self.act_key, 2**31 - 1)  # past any act_calls

    # --- parallel mode ------------------------------------------------------------------------
    def prefill(self) -> None:
        """`cfg.prefill` uniform-random-action steps per task, on device, in chunks of
        `update_every` (rounded up to whole chunks)."""
        chunks = -(-self.cfg.prefill // self.cfg.update_every)
        for c in range(chunks):
            key = jax.random.fold_in(self.prefill_key, c)
            self.replay, self.env.env_state, record = self._device_prefill_chunk(
                self.replay, self.env.env_state, key
            )
            self._record_steps(record)
        self.obs = np.array(self.env.env_state.obs)

    def parallel_epoch(self) -> dict:
        """One parallel-mode epoch as one jitted call; see the module docstring."""
        cfg = self.cfg
        self.stats.clear()
        self.state, self.replay, self.env.env_state, metrics, record = self._device_epoch(
            self.state, self.replay, self.env.env_state, self.act_calls, self.update_calls
        )
        chunks = cfg.steps_per_epoch // cfg.update_every
        self.act_calls += cfg.steps_per_epoch
        self.update_calls += chunks
        self._record_steps(jax.device_get(record))
        metrics = jax.device_get(metrics)  # [chunks, T]
        self._check_finite(metrics)
        if self.progress is not None:
            self.progress.update(cfg.steps_per_epoch * self.env.num_tasks)
        self.obs = np.array(self.env.env_state.obs)
        train_return, train_success = self.stats.means()
        return {
            "mode": "parallel",
            "train_return": train_return,
            "train_success": train_success,
            **{k: np.mean(v, axis=0) for k, v in metrics.items()},
        }

    def _record_steps(self, record) -> None:
        """Feed per-step outputs `[..., n, T]` to the episode statistics, checking finiteness
        in the host loop's order (action, then reward and observation, step by step)."""
        record = {k: np.asarray(v).reshape(-1, *np.shape(v)[-1:]) for k, v in record.items()}
        for i in range(record["reward"].shape[0]):
            self._check_finite({"action": record["action"][i]})
            self._check_finite({"reward": record["reward"][i], "observation": record["obs"][i]})
            self.stats.add(record["reward"][i], record["success"][i], record["done"][i])
            self.env_steps += 1

    # --- evaluation ---------------------------------------------------------------------------
    def evaluate(self, episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """`episodes` deterministic-policy episodes of every task, on device, from their own
        reset: the one the host loop's evaluation makes (the env's next reset key, which is not
        consumed). The training episodes' env state and the reset key stay as they were. A NaN
        or inf action, reward or observation in the steps the host loop would take (or a
        non-finite mean return) raises `NonFiniteError` naming the task, as `evaluate` does."""
        if not hasattr(self, "_device_evaluate"):
            self._device_evaluate = jax.jit(self._evaluate_impl, static_argnums=2)
        start = shard_tasks(self.env.peek_reset(), self.mesh)
        mean_return, success, bad = jax.device_get(
            self._device_evaluate(self.state, start, episodes)
        )
        flags = {name: np.where(b, np.nan, 0.0) for name, b in bad.items()}
        check_finite(
            {**flags, "return": mean_return},
            self.task_names,
            f"evaluation (on device; {episodes} episodes counted)",
        )
        return mean_return, success

    def _evaluate_impl(self, state, env_state, episodes: int):
        """Scan `episodes * max_episode_steps` steps (enough for `episodes` episodes of every
        task) and average the first `episodes` finished ones: `(return [T], success [T], bad)`,
        `bad` `{"action", "reward", "observation": [T] bool}`: that quantity was NaN or inf at
        a step the host loop takes (while some task has fewer than `episodes` episodes)."""
        num_tasks = self.env.num_tasks
        act = self.agent.act_deterministic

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
        carry, _ = jax.lax.scan(body, init, None, length=episodes * self.env.max_episode_steps)
        return carry[4] / episodes, carry[5] / episodes, carry[6]

    def load_checkpoint(self, arrays: dict, host: dict) -> None:
        super().load_checkpoint(arrays, host)
        self.env.env_state = shard_tasks(self.env.env_state, self.mesh)  # as `_init_device_loop`

    def describe(self) -> dict:
        return {**super().describe(), "loop": "on-device"}


def _finite_rows(x):
    """`[T]`: whether every entry of row `t` of `x` `[T, ...]` is finite."""
    return jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1)


def _step_record(out, action) -> dict:
    """What the host needs of one step of all tasks: `[T]` each."""
    return {
        "reward": out.reward,
        "success": out.success,
        "done": out.terminated | out.truncated,
        "obs": jnp.sum(out.next_obs, axis=-1),
        "action": jnp.mean(action, axis=-1),
    }


class OnDeviceTrainer(OnDeviceLoop, Trainer):
    """Every replay-based algorithm but CAMRL on a pure-JAX suite, with the epoch on device."""

    def __init__(self, cfg, env=None, **kwargs):
        super().__init__(cfg, env, **kwargs)
        self._init_device_loop()


class OnDeviceCAMRLTrainer(OnDeviceLoop, CAMRLTrainer):
    """`ALGO=camrl` on a pure-JAX suite: parallel epochs and each curriculum position's `K`
    steps of its task run on device; the positions and mutual evaluation stay as in
    `CAMRLTrainer`."""

    def __init__(self, cfg, env=None, **kwargs):
        super().__init__(cfg, env, **kwargs)
        self._init_device_loop()
        self._init_device_task_loop()

    def _init_device_task_loop(self) -> None:
        cfg, sac = self.cfg, self.sac
        n, chunks = cfg.update_every, cfg.steps_per_epoch // cfg.update_every
        task_update = make_task_update(
            self._task_sac, cfg.sac.batch_size, cfg.update_every * cfg.updates_per_step
        )
        step_one, act_key, update_key = self.device_env.step_one, self.act_key, self.update_key

        def train_task(state, replay, env_state, t, omega_inputs, act_calls, update_calls):
            def chunk(carry, c):
                state, replay, env_state = carry
                one = jax.tree.map(lambda x: x[t], env_state)
                actor = jax.tree.map(lambda x: x[t], state.actor_params)

                def body(one, i):
                    key = jax.random.fold_in(act_key, act_calls + c * n + i)
                    action = sac.act(actor, one.obs, key, state.action_mask[t])
                    new, out = step_one(one, t, action)
                    terminal = out.terminated.astype(jnp.float32)
                    transition = rb.Transition(one.obs, action, out.reward, out.next_obs, terminal)
                    return new, (transition, _step_record(out, action))

                one, (transitions, record) = jax.lax.scan(body, one, jnp.arange(n))
                env_state = jax.tree.map(lambda xs, x: xs.at[t].set(x), env_state, one)
                replay = rb.insert_task(replay, t, transitions)
                key = jax.random.fold_in(update_key, update_calls + c)
                state, metrics = task_update(state, replay, t, key, omega_inputs)
                return (state, replay, env_state), (metrics, record)

            carry, (metrics, record) = jax.lax.scan(
                chunk, (state, replay, env_state), jnp.arange(chunks)
            )
            return *carry, metrics, record

        self._device_train_task = jax.jit(train_task, donate_argnums=(0, 1, 2))

    def mutual_evaluation(self) -> dict:
        """`CAMRLTrainer.mutual_evaluation`; the restored env state goes back onto the mesh."""
        record = super().mutual_evaluation()
        self.env.env_state = shard_tasks(self.env.env_state, self.mesh)
        return record

    def train_task(self, t: int, omega_inputs) -> dict:
        """`K` env steps of task `t` only and its regularised updates, in one jitted call."""
        cfg = self.cfg
        chunks = cfg.steps_per_epoch // cfg.update_every
        self.state, self.replay, self.env.env_state, metrics, record = self._device_train_task(
            self.state,
            self.replay,
            self.env.env_state,
            np.int32(t),
            omega_inputs,
            self.act_calls,
            self.update_calls,
        )
        self.act_calls += cfg.steps_per_epoch
        self.update_calls += chunks
        metrics = jax.device_get(metrics)  # [chunks]
        self._check_finite({k: np.asarray(v).reshape(-1) for k, v in metrics.items()}, task=t)
        record = jax.device_get(record)  # [chunks, n] scalars of task t
        fields = ("reward", "success", "done", "obs", "action")
        for reward, success, done, obs, action in zip(
            *(np.asarray(record[k]).reshape(-1) for k in fields)
        ):
            self._check_finite({"action": action, "reward": reward, "observation": obs}, task=t)
            self.stats.add_task(t, float(reward), float(success), bool(done))
        self.obs[t] = np.asarray(self.env.env_state.obs[t])
        if self.progress is not None:
            self.progress.update(cfg.steps_per_epoch)
        return {k: float(np.mean(v)) for k, v in metrics.items()}
