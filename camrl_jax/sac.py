"""Soft actor-critic, written for one task and vmapped across tasks (SPEC section 1).

`make_sac` returns pure closures over the networks and the config:

- `init(key) -> SACState` of one task; `init_stacked(key, T)` the `[T, ...]`-stacked state;
- `update(state, batch, key, reg_inputs) -> (state, metrics)`, one gradient step of one task
  (twin-Q critic, then actor, then temperature, then Polyak targets);
- `act(actor_params, obs, key)` / `act_deterministic(actor_params, obs)`.

`make_multitask_step` wraps `update` into the jitted training call: `G` steps of
`jax.vmap(update)` over all `T` tasks in one `lax.scan`, sampling from the replay buffer
inside the scan, with the state donated.

The actor loss takes an additive regulariser hook `regulariser(actor_params, policy_loss,
reg_inputs) -> scalar` (CAMRL plugs `kappa * Omega_t` in there); only the actor's
gradient sees it, and `metrics['actor_loss']` stays the plain policy loss `L(w_t)`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from camrl_jax import replay as rb
from camrl_jax.config import SACConfig
from camrl_jax.nets import make_networks, sample_tanh_gaussian

Params = Any
Regulariser = Callable[[Params, jax.Array, Any], jax.Array]


class SACState(struct.PyTreeNode):
    """All learnable state of one task's agent (or of T tasks, every leaf stacked `[T, ...]`)."""

    actor_params: Params
    critic_params: Params  # twin critic: leaves [2, ...]
    target_critic_params: Params
    log_alpha: jax.Array  # []
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    steps: jax.Array  # [] int32, gradient steps taken


class SAC(NamedTuple):
    init: Callable
    init_stacked: Callable
    update: Callable
    act: Callable
    act_deterministic: Callable
    target_entropy: float


def make_sac(
    cfg: SACConfig, obs_dim: int, act_dim: int, regulariser: Regulariser | None = None
) -> SAC:
    """Build the pure SAC functions of one task; see the module docstring."""
    nets = make_networks(act_dim, cfg.hidden, (cfg.log_std_min, cfg.log_std_max))
    optimiser = optax.adam(cfg.lr)
    target_entropy = -cfg.target_entropy_scale * act_dim

    def init(key: jax.Array) -> SACState:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), jnp.float32)
        act = jnp.zeros((1, act_dim), jnp.float32)
        actor_params = nets.actor.init(k_actor, obs)
        critic_params = nets.critic.init(k_critic, obs, act)
        log_alpha = jnp.asarray(cfg.init_log_alpha, jnp.float32)
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt_state=optimiser.init(actor_params),
            critic_opt_state=optimiser.init(critic_params),
            alpha_opt_state=optimiser.init(log_alpha),
            steps=jnp.zeros((), jnp.int32),
        )

    def init_stacked(key: jax.Array, num_tasks: int) -> SACState:
        """`[T, ...]` state: one common initialisation broadcast to all tasks (SPEC section 1),
        or independent ones if `cfg.independent_init`."""
        if cfg.independent_init:
            return jax.vmap(init)(jax.random.split(key, num_tasks))
        one = init(key)
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_tasks, *x.shape)).copy(), one)

    def policy_sample(actor_params, obs, key):
        mean, log_std = nets.actor.apply(actor_params, obs)
        return sample_tanh_gaussian(mean, log_std, key)

    def critic_loss(critic_params, state: SACState, batch: rb.Transition, key):
        """Twin-Q TD loss: `sum_i mean (Q_i(s,a) - y)^2`,
        `y = r + gamma (1 - terminal) (min_i Qbar_i(s', a') - alpha log pi(a'|s'))`."""
        next_action, next_log_prob = policy_sample(state.actor_params, batch.next_obs, key)
        next_q = nets.critic.apply(state.target_critic_params, batch.next_obs, next_action)
        alpha = jnp.exp(state.log_alpha)
        soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
        target = batch.reward + cfg.gamma * (1.0 - batch.terminal) * soft_value
        target = jax.lax.stop_gradient(target)
        q = nets.critic.apply(critic_params, batch.obs, batch.action)  # [2, B]
        return jnp.sum(jnp.mean((q - target) ** 2, axis=-1)), jnp.mean(q)

    def actor_loss(actor_params, critic_params, log_alpha, obs, key, reg_inputs):
        """`L(w) = mean(alpha log pi(a|s) - min_i Q_i(s, a))`, `a ~ pi(.|s)` reparameterised,
        plus the regulariser hook (curriculum mode)."""
        action, log_prob = policy_sample(actor_params, obs, key)
        q = jnp.min(nets.critic.apply(critic_params, obs, action), axis=0)
        policy_loss = jnp.mean(jnp.exp(log_alpha) * log_prob - q)
        reg = (
            jnp.zeros(())
            if regulariser is None
            else regulariser(actor_params, policy_loss, reg_inputs)
        )
        return policy_loss + reg, (policy_loss, reg, log_prob)

    def alpha_loss(log_alpha, log_prob):
        """Temperature loss `-mean(log_alpha (log pi + target_entropy))`."""
        return -jnp.mean(log_alpha * (jax.lax.stop_gradient(log_prob) + target_entropy))

    def update(state: SACState, batch: rb.Transition, key: jax.Array, reg_inputs=None):
        """One SAC gradient step of one task: `batch` leaves `[B, ...]`."""
        k_critic, k_actor = jax.random.split(key)
        (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, state, batch, k_critic
        )
        c_updates, critic_opt_state = optimiser.update(c_grads, state.critic_opt_state)
        critic_params = optax.apply_updates(state.critic_params, c_updates)

        (_, (p_loss, reg, log_prob)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor_params, critic_params, state.log_alpha, batch.obs, k_actor, reg_inputs
        )
        a_updates, actor_opt_state = optimiser.update(a_grads, state.actor_opt_state)
        actor_params = optax.apply_updates(state.actor_params, a_updates)

        t_loss, t_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, log_prob)
        t_update, alpha_opt_state = optimiser.update(t_grad, state.alpha_opt_state)
        log_alpha = optax.apply_updates(state.log_alpha, t_update)

        target = optax.incremental_update(critic_params, state.target_critic_params, cfg.tau)
        new_state = SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target,
            log_alpha=log_alpha,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
            steps=state.steps + 1,
        )
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": p_loss,
            "alpha_loss": t_loss,
            "alpha": jnp.exp(log_alpha),
            "entropy": -jnp.mean(log_prob),
            "q_mean": q_mean,
            "regulariser": reg,
        }
        return new_state, metrics

    def act(actor_params, obs, key):
        """Stochastic action `[..., A]` for exploration."""
        return policy_sample(actor_params, obs, key)[0]

    def act_deterministic(actor_params, obs):
        """Evaluation action `tanh(mean)`, `[..., A]`."""
        return jnp.tanh(nets.actor.apply(actor_params, obs)[0])

    return SAC(init, init_stacked, update, act, act_deterministic, target_entropy)


def make_multitask_step(sac: SAC, batch_size: int, num_updates: int) -> Callable:
    """Jitted `(state [T,...], replay, key) -> (state, metrics [T])`: `num_updates` (G) steps of
    the T-task update `jax.vmap(sac.update)` in one `lax.scan`; the state is donated.

    Each step samples `batch_size` transitions per task. Metrics are means over the G steps, so
    a NaN or inf in any step shows in them.
    """

    def task_step(state, data, size, key):
        k_sample, k_update = jax.random.split(key)
        batch = rb.sample_one(data, size, k_sample, batch_size)
        return sac.update(state, batch, k_update)

    def step(state: SACState, replay: rb.ReplayState, key: jax.Array):
        num_tasks = replay.size.shape[0]
        keys = jax.random.split(key, (num_updates, num_tasks))
        vmapped = jax.vmap(task_step)
        state, metrics = jax.lax.scan(
            lambda s, k: vmapped(s, replay.data, replay.size, k), state, keys
        )
        return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    return jax.jit(step, donate_argnums=0)
