"""Soft actor-critic, written for one task and vmapped across tasks (SPEC section 1).

`make_sac` returns pure closures over the networks and the config:

- `init(key) -> SACState` of one task; `init_stacked(key, T)` the `[T, ...]`-stacked state;
- `update(state, batch, key, reg_inputs) -> (state, metrics)`, one gradient step of one task
  (twin-Q critic, then actor, then temperature, then Polyak targets);
- `act(actor_params, obs, key, mask)` / `act_deterministic(actor_params, obs, mask)`;
- `first_hidden(actor_params, obs)`: the first hidden layer's pre-activations (diagnostics).

Continuous suites use tanh-Gaussian SAC; discrete ones (MiniGrid, Atari) discrete SAC
(Christodoulou 2019, SPEC section 1): a categorical actor over the task's valid actions (the
mask lives in the state), critics `Q(s, .)`, and exact expectations over actions in the
targets, the policy loss and the temperature loss.

`make_multitask_step` wraps `update` into the jitted training call: `G` steps of
`jax.vmap(update)` over all `T` tasks in one `lax.scan`, sampling from the replay buffer
inside the scan, with the state donated. `sac_agent` is all of it as an `Agent`
(`camrl_jax.agent`): T independent SAC agents, `ALGO=sac` and CAMRL's learner.

The actor update takes an `ActorRegulariser` (CAMRL's `kappa * Omega_t`, SPEC section 6): a
scale `c` of the policy loss, so that Adam sees the gradient of `(1 + c) L(w)`, and a
parameter-space penalty applied as a decoupled step `w <- w - lr * grad` after Adam's update
(or, `decoupled=False`, added to the loss as the literal form). Only the actor sees it;
`metrics['actor_loss']` stays the plain policy loss `L(w_t)`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from camrl_jax import replay as rb
from camrl_jax.agent import POLICY_FIELDS, Agent, actor_sq_norms, keep_fields
from camrl_jax.config import SACConfig
from camrl_jax.nets import make_networks, masked_log_softmax, sample_tanh_gaussian
from camrl_jax.optim import gradient_step, opt_step, sampled_update, scan_updates, stepped_state
from camrl_jax.sharding import shard_tasks

Params = Any


class ActorRegulariser(NamedTuple):
    """Additions to one task's actor update; `inputs` is the update's `reg_inputs`.

    `loss_scale(inputs) -> c []`: the actor's loss is `(1 + c) L(w)` (through Adam).
    `penalty(actor_params, inputs, obs, policy_output) -> []`: a parameter-space term, applied
    as a decoupled gradient step at the actor's learning rate after Adam's update
    (`decoupled`, as AdamW decouples weight decay), or added to the loss that Adam sees
    (`decoupled=False`); `obs [B, o]` is the update's batch and `policy_output(actor_params,
    obs) -> [B, A]` the actor's pre-squashing mean action (the logits, discrete).
    `ratio > 0` (decoupled only): the step's gradient is rescaled at every update to `ratio`
    times the norm of the policy-loss gradient (`camrl.transfer_ratio`).
    """

    loss_scale: Callable[[Any], jax.Array]
    penalty: Callable[[Params, Any, jax.Array, Callable], jax.Array]
    decoupled: bool = True
    ratio: float = 0.0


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
    action_mask: jax.Array  # [A] bool: the task's valid actions (discrete; all True otherwise)


class SAC(NamedTuple):
    init: Callable
    init_stacked: Callable
    update: Callable
    act: Callable
    act_deterministic: Callable
    discrete: bool
    first_hidden: Callable


def make_optimiser(
    cfg: SACConfig, lr: float | None = None, before: tuple = ()
) -> optax.GradientTransformation:
    """Adam at `lr` (default `cfg.lr`) with epsilon `cfg.adam_eps`, after the transforms
    `before` (PCGrad's projection) and global-norm clipping at `cfg.max_grad_norm` (0: none).
    One optimiser step per network; with the defaults it is plain `optax.adam(cfg.lr)`."""
    steps = [*before]
    if cfg.max_grad_norm:
        steps.append(optax.clip_by_global_norm(cfg.max_grad_norm))
    adam = optax.adam(cfg.lr if lr is None else lr, eps=cfg.adam_eps)
    return optax.chain(*steps, adam) if steps else adam


def make_sac(
    cfg: SACConfig,
    obs_dim: int,
    act_dim: int,
    regulariser: ActorRegulariser | None = None,
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
    independent_init: bool = False,
) -> SAC:
    """Build the pure SAC functions of one task; see the module docstring. (Over 80 lines: a
    closure factory whose short nested functions share its arguments and networks.)

    `discrete`: discrete SAC over `act_dim` (padded) actions, `batch.action` int32 `[B]`;
    otherwise tanh-Gaussian SAC, `batch.action` `[B, act_dim]`. `image_shape` (H, W, C): the
    observations are flattened uint8 frames and both networks start with the conv torso
    (`prestrided`: the frames hold only the pixels its first convolution reads).
    `independent_init` (`init=independent`): `init_stacked` draws each task's networks from a
    key of its own instead of broadcasting one draw.
    """
    nets = make_networks(
        act_dim,
        cfg.hidden,
        (cfg.log_std_min, cfg.log_std_max),
        discrete=discrete,
        image_shape=image_shape,
        prestrided=prestrided,
    )
    optimiser = make_optimiser(cfg)
    obs_dtype = jnp.float32 if image_shape is None else jnp.uint8

    def target_entropy(action_mask):
        """`-scale |A|` (continuous); `scale * 0.98 log |A_valid|` (discrete, SPEC 1)."""
        if discrete:
            return cfg.target_entropy_scale * 0.98 * jnp.log(jnp.sum(action_mask))
        return -cfg.target_entropy_scale * act_dim

    def init(key: jax.Array, action_mask: jax.Array | None = None) -> SACState:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), obs_dtype)
        actor_params = nets.actor.init(k_actor, obs)
        if discrete:
            critic_params = nets.critic.init(k_critic, obs)
        else:
            critic_params = nets.critic.init(k_critic, obs, jnp.zeros((1, act_dim), jnp.float32))
        log_alpha = jnp.asarray(cfg.init_log_alpha, jnp.float32)
        mask = jnp.ones(act_dim, bool) if action_mask is None else jnp.asarray(action_mask, bool)
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            log_alpha=log_alpha,
            actor_opt_state=optimiser.init(actor_params),
            critic_opt_state=optimiser.init(critic_params),
            alpha_opt_state=optimiser.init(log_alpha),
            steps=jnp.zeros((), jnp.int32),
            action_mask=mask,
        )

    def init_stacked(key: jax.Array, num_tasks: int, action_mask=None) -> SACState:
        """`[T, ...]` state: one common initialisation broadcast to all tasks (SPEC section 1),
        or independent ones with `independent_init`. `action_mask` `[T, A]` bool (discrete:
        each task's valid actions; default all valid)."""
        return stack_task_states(init, key, num_tasks, independent_init, action_mask)

    # --- policy-specific parts -------------------------------------------------------------
    def policy_output(actor_params, obs):
        """The actor's raw output `[B, A]`: the logits (discrete) or the Gaussian's mean
        before the tanh squashing."""
        out = nets.actor.apply(actor_params, obs)
        return out if discrete else out[0]

    def policy_sample(actor_params, obs, key, mask):
        """Continuous: reparameterised `(a [B, A], log pi(a|s) [B])`. Discrete: the full
        distribution `(pi [B, A], log pi [B, A])` (expectations are exact, SPEC section 1)."""
        if discrete:
            log_pi = masked_log_softmax(nets.actor.apply(actor_params, obs), mask)
            return jnp.exp(log_pi), log_pi
        mean, log_std = nets.actor.apply(actor_params, obs)
        return sample_tanh_gaussian(mean, log_std, key)

    def soft_next_value(state: SACState, next_obs, key):
        """`V(s') = E_{a'~pi} [min_i Qbar_i(s', a') - alpha log pi(a'|s')]` `[B]`."""
        alpha = jnp.exp(state.log_alpha)
        if discrete:
            pi, log_pi = policy_sample(state.actor_params, next_obs, key, state.action_mask)
            next_q = jnp.min(nets.critic.apply(state.target_critic_params, next_obs), axis=0)
            return jnp.sum(pi * (next_q - alpha * log_pi), axis=-1)
        next_action, next_log_prob = policy_sample(state.actor_params, next_obs, key, None)
        next_q = nets.critic.apply(state.target_critic_params, next_obs, next_action)
        return jnp.min(next_q, axis=0) - alpha * next_log_prob

    def q_taken(critic_params, obs, action):
        """`Q_i(s, a)` of the stored actions: `[2, B]`."""
        if discrete:
            q_all = nets.critic.apply(critic_params, obs)  # [2, B, A]
            return jnp.take_along_axis(q_all, action[None, :, None], axis=-1)[..., 0]
        return nets.critic.apply(critic_params, obs, action)

    def critic_loss(critic_params, state: SACState, batch: rb.Transition, key):
        """Twin-Q TD loss: `sum_i mean (Q_i(s,a) - y)^2`, `y = r + gamma (1 - terminal) V(s')`."""
        soft_value = soft_next_value(state, batch.next_obs, key)
        target = batch.reward + cfg.gamma * (1.0 - batch.terminal) * soft_value
        target = jax.lax.stop_gradient(target)
        q = q_taken(critic_params, batch.obs, batch.action)  # [2, B]
        return jnp.sum(jnp.mean((q - target) ** 2, axis=-1)), jnp.mean(q)

    def policy_loss_of(actor_params, critic_params, log_alpha, obs, key, mask):
        """`L(w) = mean_s E_{a~pi}[alpha log pi(a|s) - min_i Q_i(s, a)]` and `E[log pi]` `[B]`:
        reparameterised (continuous) or exact over the actions (discrete)."""
        alpha = jnp.exp(log_alpha)
        if discrete:
            pi, log_pi = policy_sample(actor_params, obs, key, mask)
            q = jnp.min(nets.critic.apply(critic_params, obs), axis=0)  # [B, A]
            loss = jnp.mean(jnp.sum(pi * (alpha * log_pi - q), axis=-1))
            return loss, jnp.sum(pi * log_pi, axis=-1)
        action, log_prob = policy_sample(actor_params, obs, key, mask)
        q = jnp.min(nets.critic.apply(critic_params, obs, action), axis=0)
        return jnp.mean(alpha * log_prob - q), log_prob

    def actor_step(state: SACState, critic_params, obs, key, reg_inputs):
        """Adam on the policy loss (scaled by the regulariser, plus its penalty if that is not
        decoupled), then the decoupled penalty step: `(actor_params, opt_state, L, E[log pi],
        extra metrics)`. Extra metrics with a regulariser: `regulariser` (`c L + penalty`),
        `omega_grad_ratio` (`||c grad L + grad penalty|| / ||grad L||`) and `omega_pull_ratio`
        (`||grad penalty|| / ||grad L||`: the parameter-space part alone, `regulariser.ratio`
        when that holds it; `regulariser` then counts the penalty at the held strength)."""
        params = state.actor_params
        (p_loss, log_prob), g_policy = jax.value_and_grad(policy_loss_of, has_aux=True)(
            params, critic_params, state.log_alpha, obs, key, state.action_mask
        )
        if regulariser is None:
            params, opt_state = opt_step(optimiser, params, state.actor_opt_state, g_policy)
            return params, opt_state, p_loss, log_prob, {"regulariser": jnp.zeros(())}
        scale = regulariser.loss_scale(reg_inputs)
        penalty, g_penalty = jax.value_and_grad(regulariser.penalty)(
            params, reg_inputs, obs, policy_output
        )
        policy_norm = jnp.maximum(optax.tree.norm(g_policy), jnp.finfo(jnp.float32).tiny)
        if regulariser.ratio:  # the parameter-space step held at `ratio` ||grad L||
            penalty_norm = optax.tree.norm(g_penalty)
            held = regulariser.ratio * policy_norm / jnp.maximum(penalty_norm, 1e-30)
            held = jnp.where(penalty_norm > 0, held, 0.0)
            penalty, g_penalty = held * penalty, jax.tree.map(lambda g: held * g, g_penalty)
        g_adam = jax.tree.map(lambda g: (1.0 + scale) * g, g_policy)
        if not regulariser.decoupled:
            g_adam = jax.tree.map(jnp.add, g_adam, g_penalty)
        params, opt_state = opt_step(optimiser, params, state.actor_opt_state, g_adam)
        if regulariser.decoupled:
            params = jax.tree.map(lambda w, g: w - cfg.lr * g, params, g_penalty)
        g_omega = jax.tree.map(lambda gl, gp: scale * gl + gp, g_policy, g_penalty)
        extra = {
            "regulariser": scale * p_loss + penalty,
            "omega_grad_ratio": optax.tree.norm(g_omega) / policy_norm,
            "omega_pull_ratio": optax.tree.norm(g_penalty) / policy_norm,
        }
        return params, opt_state, p_loss, log_prob, extra

    def alpha_loss(log_alpha, log_prob, action_mask):
        """Temperature loss `-mean(log_alpha (E[log pi] + target_entropy))`."""
        bonus = jax.lax.stop_gradient(log_prob) + target_entropy(action_mask)
        return -jnp.mean(log_alpha * bonus)

    def update(state: SACState, batch: rb.Transition, key: jax.Array, reg_inputs=None):
        """One SAC gradient step of one task: `batch` leaves `[B, ...]`."""
        k_critic, k_actor = jax.random.split(key)
        critic_params, critic_opt_state, (c_loss, q_mean) = gradient_step(
            optimiser, critic_loss, state.critic_params, state.critic_opt_state,
            state, batch, k_critic, has_aux=True,
        )  # fmt: skip

        actor_params, actor_opt_state, p_loss, log_prob, extra = actor_step(
            state, critic_params, batch.obs, k_actor, reg_inputs
        )

        log_alpha, alpha_opt_state, t_loss = gradient_step(
            optimiser, alpha_loss, state.log_alpha, state.alpha_opt_state,
            log_prob, state.action_mask,
        )  # fmt: skip

        new_state = stepped_state(
            state,
            cfg.tau,
            (actor_params, actor_opt_state),
            (critic_params, critic_opt_state),
            (log_alpha, alpha_opt_state),
        )
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": p_loss,
            "alpha_loss": t_loss,
            "alpha": jnp.exp(log_alpha),
            "entropy": -jnp.mean(log_prob),
            "q_mean": q_mean,
            **extra,
        }
        return new_state, metrics

    def act(actor_params, obs, key, action_mask=None):
        """Stochastic action for exploration: `[..., A]` float (continuous), or an int32 index
        `[...]` drawn from the masked categorical (discrete; `action_mask` `[A]` required)."""
        if discrete:
            logits = masked_log_softmax(nets.actor.apply(actor_params, obs), action_mask)
            return jax.random.categorical(key, logits).astype(jnp.int32)
        return policy_sample(actor_params, obs, key, None)[0]

    def act_deterministic(actor_params, obs, action_mask=None):
        """Evaluation action: `tanh(mean)` `[..., A]`, or the most probable valid action."""
        if discrete:
            logits = masked_log_softmax(nets.actor.apply(actor_params, obs), action_mask)
            return jnp.argmax(logits, axis=-1).astype(jnp.int32)
        return jnp.tanh(nets.actor.apply(actor_params, obs)[0])

    def first_hidden(actor_params, obs):
        """Pre-activations of the actor's first fully connected hidden layer `[..., H]`."""
        _, captured = nets.actor.apply(
            actor_params, obs, capture_intermediates=lambda module, _: isinstance(module, nn.Dense)
        )
        return captured["intermediates"]["MLP_0"]["Dense_0"]["__call__"][0]

    return SAC(init, init_stacked, update, act, act_deterministic, discrete, first_hidden)


def stack_task_states(init_one, key, num_tasks: int, independent: bool, action_mask=None):
    """`[T, ...]` stack of one task's state `init_one(key)`: one common initialisation broadcast
    to all tasks (SPEC section 1), or independent ones (`independent`); `action_mask` `[T, A]`
    replaces the state's `action_mask` field (each task's valid actions)."""
    if independent:
        state = jax.vmap(init_one)(jax.random.split(key, num_tasks))
    else:
        one = init_one(key)
        state = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_tasks, *x.shape)).copy(), one)
    if action_mask is not None:
        state = state.replace(action_mask=jnp.asarray(action_mask, bool))
    return state


def make_multitask_step(sac: SAC, batch_size: int, num_updates: int) -> Callable:
    """Jitted `(state [T,...], replay, key) -> (state, metrics [T])`: `num_updates` (G) steps of
    the T-task update `jax.vmap(sac.update)` in one `lax.scan`; the state is donated."""
    return jax.jit(make_multitask_update(sac, batch_size, num_updates), donate_argnums=0)


def make_multitask_update(sac: SAC, batch_size: int, num_updates: int) -> Callable:
    """The pure function that `make_multitask_step` jits, for use inside larger jitted loops.

    Each step samples `batch_size` transitions per task. Metrics are means over the G steps, so
    a NaN or inf in any step shows in them.
    """

    task_step = jax.vmap(
        sampled_update(lambda k, data, size: rb.sample_one(data, size, k, batch_size), sac.update)
    )

    def step(state: SACState, replay: rb.ReplayState, key: jax.Array):
        num_tasks = replay.size.shape[0]
        return scan_updates(
            lambda s, k: task_step(s, k, replay.data, replay.size),
            state, key, num_updates, key_shape=(num_tasks,),
        )  # fmt: skip

    return step


def sac_agent(sac: SAC) -> Agent:
    """T independent SAC agents (`ALGO=sac`): `make_sac`'s single-task functions vmapped over
    the `[T, ...]`-stacked `SACState`."""

    def act(state, obs, keys):
        return jax.vmap(sac.act)(state.actor_params, obs, keys, state.action_mask)

    def act_deterministic(state, obs):
        return jax.vmap(sac.act_deterministic)(state.actor_params, obs, state.action_mask)

    def make_update(batch_size: int, num_updates: int):
        return make_multitask_update(sac, batch_size, num_updates)

    def diagnostics(state, obs):
        """`actor_sq_norm [T]`: `||w_t||^2` of each actor; `actor_dead_units [T]`: the fraction
        of its first hidden layer's ReLU units that are zero on every state of `obs [T, M, o]`."""
        pre = jax.vmap(sac.first_hidden)(state.actor_params, obs)  # [T, M, H]
        return {
            "actor_sq_norm": actor_sq_norms(state.actor_params),
            "actor_dead_units": jnp.mean(jnp.all(pre <= 0.0, axis=1), axis=-1),
        }

    return Agent(
        sac.init_stacked, act, act_deterministic, make_update, shard_tasks,
        keep_fields(*POLICY_FIELDS), diagnostics,
    )  # fmt: skip
