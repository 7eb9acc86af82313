"""One SAC agent shared by all tasks: MT-SAC, MH-SAC (Yu et al. 2019) and PCGrad (Yu et al.
2020), the paper's shared-network baselines.

ONE actor and twin critic (+ target critic) take the task index as an input (`SharedNetworks`,
the interface of `camrl_jax.baselines`); each task keeps its own temperature (`log_alpha [T]`,
MT-SAC's per-task alpha) and, for discrete suites, its own action mask (`action_mask [T, A]`).
The algorithms differ only in what is passed in:

- `ALGO=mtsac`: `make_task_conditioned_networks(act_dim, T, hidden)` (one-hot task input);
- `ALGO=mhsac`: the same with `heads=True` (one output head per task);
- `ALGO=pcgrad`: MT-SAC's networks and `gradient_transform=pcgrad(seed)`.

One gradient step (`SharedSAC.update`) on a batch `[T, B]` (B transitions of every task, row t
acting as task t) follows `camrl_jax.sac`'s step, with each task's losses exactly single-task
SAC's on that task's rows (its own alpha, target entropy and mask):

1. critic: `L_Q = mean_t L_Q,t`, `L_Q,t = sum_i mean_b (Q_i(s, a, t) - y)^2`,
   `y = r + gamma (1 - terminal) V(s')`, `V(s') = E_{a'~pi(.|s', t)}[min_i Qbar_i(s', a', t)
   - alpha_t log pi(a'|s', t)]`;
2. actor (with the updated critic): `L_pi = mean_t mean_b E_{a~pi}[alpha_t log pi(a|s, t) -
   min_i Q_i(s, a, t)]`;
3. temperatures: `L_alpha,t = -mean_b log_alpha_t (E[log pi] + target_entropy_t)`; the entries
   of `log_alpha` are independent (the gradient of each is that of its own task's loss);
4. Polyak: `Qbar <- tau Q + (1 - tau) Qbar` (`optax.incremental_update`).

Discrete SAC takes exact expectations over the task's valid actions. Without a
`gradient_transform` the gradients of the task means `L_Q` and `L_pi` go to Adam; with one, the
per-task gradients of `L_Q,t` and `L_pi,t` (a `jax.vmap` over the task axis, the shared
parameters broadcast, leaves `[T, ...]`) go to `optax.chain(gradient_transform, adam)`, one
chain (and state) for the critic and one for the actor. The state is replicated on the mesh.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from camrl_jax import replay as rb
from camrl_jax.agent import POLICY_FIELDS, Agent, keep_fields
from camrl_jax.baselines.networks import SharedNetworks
from camrl_jax.config import SACConfig
from camrl_jax.nets import masked_log_softmax, sample_tanh_gaussian
from camrl_jax.optim import opt_step, sampled_update, scan_updates, stepped_state
from camrl_jax.sac import make_optimiser
from camrl_jax.sharding import replicate

Params = Any


class SharedSACState(struct.PyTreeNode):
    """All learnable state of the shared agent: network parts unstacked, per-task parts `[T]`."""

    actor_params: Params
    critic_params: Params  # twin critic: leaves [2, ...]
    target_critic_params: Params
    log_alpha: jax.Array  # [T] per-task log temperature
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    steps: jax.Array  # [] int32, gradient steps taken
    action_mask: jax.Array  # [T, A] bool: each task's valid actions (all True if continuous)


class SharedSAC(NamedTuple):
    """The pure functions behind the `Agent` (for tests and other trainers).

    - `init(key, num_tasks, action_mask [T, A] | None) -> SharedSACState`;
    - `update(state, batch [T, B], key) -> (state, metrics {name: [T]})`, one gradient step;
    - `critic_losses(critic_params, state, batch [T, B], keys [T]) -> (L_Q,t [T], mean Q [T])`;
    - `actor_losses(actor_params, critic_params, log_alpha [T], obs [T, B, o], keys [T],
      action_mask [T, A]) -> (L_pi,t [T], E[log pi] [T, B])`;
    - `alpha_losses(log_alpha [T], log_prob [T, B], action_mask [T, A]) -> L_alpha,t [T]`;
    - `act(state, obs [T, o], keys [T])`, `act_deterministic(state, obs [T, o])`.
    """

    init: Callable
    update: Callable
    critic_losses: Callable
    actor_losses: Callable
    alpha_losses: Callable
    act: Callable
    act_deterministic: Callable


def make_shared_sac_functions(
    cfg: SACConfig,
    obs_dim: int,
    act_dim: int,
    num_tasks: int,
    networks: SharedNetworks,
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    gradient_transform: optax.GradientTransformation | None = None,
) -> SharedSAC:
    """Build the shared agent's pure functions (module docstring). `networks` must be built for
    `num_tasks` tasks; `image_shape` set means the observations are flat uint8 frames.
    (Over 80 lines: a closure factory whose short nested functions share its arguments and
    networks.)"""
    actor, critic = networks
    adam = make_optimiser(cfg)  # (the temperature's; the networks' may project first)
    projection = () if gradient_transform is None else (gradient_transform,)
    net_optimiser = make_optimiser(cfg, before=projection)
    obs_dtype = jnp.float32 if image_shape is None else jnp.uint8

    def target_entropy(action_mask):
        """One task's `-scale |A|` (continuous) or `scale * 0.98 log |A_valid|` (discrete)."""
        if discrete:
            return cfg.target_entropy_scale * 0.98 * jnp.log(jnp.sum(action_mask))
        return -cfg.target_entropy_scale * act_dim

    networks_tasks = num_tasks

    def init(key: jax.Array, num_tasks: int, action_mask=None) -> SharedSACState:
        """`action_mask [T, A]` bool: each task's valid actions (default all valid)."""
        if num_tasks != networks_tasks:
            raise ValueError(f"init got num_tasks={num_tasks}; the networks have {networks_tasks}")
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), obs_dtype)
        task = jnp.zeros((1,), jnp.int32)
        action = None if discrete else jnp.zeros((1, act_dim), jnp.float32)
        actor_params = actor.init(k_actor, obs, task)
        critic_params = critic.init(k_critic, obs, action, task)
        log_alpha = jnp.full((num_tasks,), cfg.init_log_alpha, jnp.float32)
        if action_mask is None:
            mask = jnp.ones((num_tasks, act_dim), bool)
        else:
            mask = jnp.asarray(action_mask, bool)
            if mask.shape != (num_tasks, act_dim):
                raise ValueError(f"action_mask has shape {mask.shape}, not {(num_tasks, act_dim)}")
        return SharedSACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt_state=net_optimiser.init(actor_params),
            critic_opt_state=net_optimiser.init(critic_params),
            alpha_opt_state=adam.init(log_alpha),
            steps=jnp.zeros((), jnp.int32),
            action_mask=mask,
        )

    # --- one task's losses (vmapped over the task axis, shared parameters broadcast) --------
    def policy_sample(actor_params, obs, task, key, mask):
        """Continuous: reparameterised `(a [B, A], log pi(a|s, t) [B])`; discrete: the whole
        distribution `(pi [B, A], log pi [B, A])` over the task's valid actions."""
        if discrete:
            log_pi = masked_log_softmax(actor.apply(actor_params, obs, task), mask)
            return jnp.exp(log_pi), log_pi
        mean, log_std = actor.apply(actor_params, obs, task)
        return sample_tanh_gaussian(mean, log_std, key)

    def soft_next_value(actor_params, target_params, log_alpha, next_obs, task, key, mask):
        """`V(s') = E_{a'~pi}[min_i Qbar_i(s', a', t) - alpha_t log pi(a'|s', t)]` `[B]`."""
        alpha = jnp.exp(log_alpha)
        if discrete:
            pi, log_pi = policy_sample(actor_params, next_obs, task, key, mask)
            next_q = jnp.min(critic.apply(target_params, next_obs, None, task), axis=0)
            return jnp.sum(pi * (next_q - alpha * log_pi), axis=-1)
        next_action, next_log_prob = policy_sample(actor_params, next_obs, task, key, mask)
        next_q = critic.apply(target_params, next_obs, next_action, task)
        return jnp.min(next_q, axis=0) - alpha * next_log_prob

    def q_taken(critic_params, obs, action, task):
        """`Q_i(s, a, t)` of the stored actions: `[2, B]`."""
        if discrete:
            q_all = critic.apply(critic_params, obs, None, task)  # [2, B, A]
            return jnp.take_along_axis(q_all, action[None, :, None], axis=-1)[..., 0]
        return critic.apply(critic_params, obs, action, task)

    def task_critic_loss(critic_params, state, batch, task, log_alpha, mask, key):
        """`L_Q,t` of one task's rows `batch [B]` and `mean Q`."""
        soft_value = soft_next_value(
            state.actor_params,
            state.target_critic_params,
            log_alpha,
            batch.next_obs,
            task,
            key,
            mask,
        )
        target = batch.reward + cfg.gamma * (1.0 - batch.terminal) * soft_value
        target = jax.lax.stop_gradient(target)
        q = q_taken(critic_params, batch.obs, batch.action, task)  # [2, B]
        return jnp.sum(jnp.mean((q - target) ** 2, axis=-1)), jnp.mean(q)

    def task_actor_loss(actor_params, critic_params, log_alpha, obs, task, key, mask):
        """`L_pi,t` of one task's observations `[B, o]` and `E[log pi]` `[B]`."""
        alpha = jnp.exp(log_alpha)
        if discrete:
            pi, log_pi = policy_sample(actor_params, obs, task, key, mask)
            q = jnp.min(critic.apply(critic_params, obs, None, task), axis=0)  # [B, A]
            loss = jnp.mean(jnp.sum(pi * (alpha * log_pi - q), axis=-1))
            return loss, jnp.sum(pi * log_pi, axis=-1)
        action, log_prob = policy_sample(actor_params, obs, task, key, mask)
        q = jnp.min(critic.apply(critic_params, obs, action, task), axis=0)
        return jnp.mean(alpha * log_prob - q), log_prob

    def task_alpha_loss(log_alpha, log_prob, mask):
        """`L_alpha,t = -mean(log_alpha_t (E[log pi] + target_entropy_t))`."""
        return -jnp.mean(log_alpha * (jax.lax.stop_gradient(log_prob) + target_entropy(mask)))

    def task_ids(batch_size):
        return jnp.broadcast_to(jnp.arange(num_tasks)[:, None], (num_tasks, batch_size))

    # --- all tasks ------------------------------------------------------------------------
    critic_in_axes = (None, None, 0, 0, 0, 0, 0)
    actor_in_axes = (None, None, 0, 0, 0, 0, 0)

    def critic_losses(critic_params, state: SharedSACState, batch: rb.Transition, keys):
        tasks = task_ids(batch.reward.shape[1])
        return jax.vmap(task_critic_loss, in_axes=critic_in_axes)(
            critic_params, state, batch, tasks, state.log_alpha, state.action_mask, keys
        )

    def actor_losses(actor_params, critic_params, log_alpha, obs, keys, action_mask):
        tasks = task_ids(obs.shape[1])
        return jax.vmap(task_actor_loss, in_axes=actor_in_axes)(
            actor_params, critic_params, log_alpha, obs, tasks, keys, action_mask
        )

    def alpha_losses(log_alpha, log_prob, action_mask):
        return jax.vmap(task_alpha_loss)(log_alpha, log_prob, action_mask)

    def gradients(task_loss, in_axes, params, *args):
        """`(per-task losses [T], aux [T, ...]), grads`: the gradient of the task mean, or the
        per-task gradients `[T, ...]` when a `gradient_transform` combines them."""
        if gradient_transform is None:

            def mean_loss(p):
                losses, aux = jax.vmap(task_loss, in_axes=in_axes)(p, *args)
                return jnp.mean(losses), (losses, aux)

            (_, out), grads = jax.value_and_grad(mean_loss, has_aux=True)(params)
            return out, grads
        per_task = jax.value_and_grad(task_loss, has_aux=True)
        return jax.vmap(per_task, in_axes=in_axes)(params, *args)

    def update(state: SharedSACState, batch: rb.Transition, key: jax.Array):
        """One gradient step on `batch [T, B]` (module docstring): metrics `{name: [T]}`."""
        k_critic, k_actor = jax.random.split(key)
        critic_keys = jax.random.split(k_critic, num_tasks)
        actor_keys = jax.random.split(k_actor, num_tasks)
        tasks = task_ids(batch.reward.shape[1])

        (c_losses, q_means), c_grads = gradients(
            task_critic_loss,
            critic_in_axes,
            state.critic_params,
            state,
            batch,
            tasks,
            state.log_alpha,
            state.action_mask,
            critic_keys,
        )
        critic_params, critic_opt_state = opt_step(
            net_optimiser, state.critic_params, state.critic_opt_state, c_grads
        )

        (a_losses, log_prob), a_grads = gradients(
            task_actor_loss,
            actor_in_axes,
            state.actor_params,
            critic_params,
            state.log_alpha,
            batch.obs,
            tasks,
            actor_keys,
            state.action_mask,
        )
        actor_params, actor_opt_state = opt_step(
            net_optimiser, state.actor_params, state.actor_opt_state, a_grads
        )

        t_losses, t_grads = jax.vmap(jax.value_and_grad(task_alpha_loss))(
            state.log_alpha, log_prob, state.action_mask
        )
        log_alpha, alpha_opt_state = opt_step(adam, state.log_alpha, state.alpha_opt_state, t_grads)

        new_state = stepped_state(
            state,
            cfg.tau,
            (actor_params, actor_opt_state),
            (critic_params, critic_opt_state),
            (log_alpha, alpha_opt_state),
        )
        metrics = {
            "critic_loss": c_losses,
            "actor_loss": a_losses,
            "alpha_loss": t_losses,
            "alpha": jnp.exp(log_alpha),
            "entropy": -jnp.mean(log_prob, axis=-1),
            "q_mean": q_means,
        }
        return new_state, metrics

    def act(state: SharedSACState, obs: jax.Array, keys: jax.Array) -> jax.Array:
        """Exploration actions, row t acting as task t: `[T, A]` tanh-Gaussian samples, or int32
        `[T]` drawn from each task's masked categorical."""
        tasks = jnp.arange(obs.shape[0])
        if discrete:
            logits = actor.apply(state.actor_params, obs, tasks)
            log_pi = masked_log_softmax(logits, state.action_mask)
            return jax.vmap(jax.random.categorical)(keys, log_pi).astype(jnp.int32)
        mean, log_std = actor.apply(state.actor_params, obs, tasks)
        return jax.vmap(sample_tanh_gaussian)(mean, log_std, keys)[0]

    def act_deterministic(state: SharedSACState, obs: jax.Array) -> jax.Array:
        """Evaluation actions: `tanh(mean)` `[T, A]`, or each task's most probable valid action
        (int32 `[T]`)."""
        tasks = jnp.arange(obs.shape[0])
        if discrete:
            logits = actor.apply(state.actor_params, obs, tasks)
            log_pi = masked_log_softmax(logits, state.action_mask)
            return jnp.argmax(log_pi, axis=-1).astype(jnp.int32)
        return jnp.tanh(actor.apply(state.actor_params, obs, tasks)[0])

    return SharedSAC(
        init, update, critic_losses, actor_losses, alpha_losses, act, act_deterministic
    )


def make_shared_update(shared: SharedSAC, batch_size: int, num_updates: int) -> Callable:
    """Pure `(state, replay, key) -> (state, metrics {name: [T]})`: `num_updates` (G) gradient
    steps in one `lax.scan`, each sampling `batch_size` transitions per task (one key per task,
    `rb.sample`); metrics are means over the G steps."""

    def step(state: SharedSACState, replay: rb.ReplayState, key: jax.Array):
        num_tasks = replay.size.shape[0]
        sample = lambda k: rb.sample(replay, jax.random.split(k, num_tasks), batch_size)
        return scan_updates(sampled_update(sample, shared.update), state, key, num_updates)

    return step


def make_shared_sac(
    cfg: SACConfig,
    obs_dim: int,
    act_dim: int,
    num_tasks: int,
    networks: SharedNetworks,
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    gradient_transform: optax.GradientTransformation | None = None,
) -> Agent:
    """The shared-network SAC `Agent` (module docstring): MT-SAC, MH-SAC or, with
    `gradient_transform=pcgrad(seed)`, PCGrad. Its state is replicated on the task mesh."""
    shared = make_shared_sac_functions(
        cfg,
        obs_dim,
        act_dim,
        num_tasks,
        networks,
        discrete=discrete,
        image_shape=image_shape,
        gradient_transform=gradient_transform,
    )

    def make_update(batch_size: int, num_updates: int):
        return make_shared_update(shared, batch_size, num_updates)

    return Agent(
        shared.init, shared.act, shared.act_deterministic, make_update, replicate,
        keep_fields(*POLICY_FIELDS),
    )  # fmt: skip
