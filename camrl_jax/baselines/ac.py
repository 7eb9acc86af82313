"""`ALGO=ac`, the paper's "Single AC" (Konda & Tsitsiklis 2000): an independent n-step
advantage actor-critic per task, written for one task and vmapped over the `[T, ...]`-stacked
state.

On-policy: every update uses only the last `ACConfig.n_steps` transitions of each task (a
`Rollout`, leaves `[T, n, ...]`), never the replay buffer. Per task, with `V` the state-value
critic and `pi` the actor (the paper's network for both, `SACConfig.hidden`):

- targets (`n_step_targets`): `R_k = r_k + gamma (1 - terminal_k) * (V(s'_k) if done_k or
  k = n-1 else R_{k+1})`, `V(s')` without gradient; advantages `A_k = R_k - V(s_k)`;
- loss: `-mean(log pi(a_k|s_k) sg(A_k)) - entropy_coef mean(H(pi(.|s_k)))
  + value_coef mean((R_k - V(s_k))^2)`, one Adam step on actor and critic together after
  global-norm clipping (`max_grad_norm`, 0 = off). Metrics: `actor_loss` (the policy-gradient
  term), `critic_loss` (`mean((R - V)^2)`, before `value_coef`), `entropy`, `value_mean`
  (`mean V(s)`), `advantage_mean`.

Continuous actions are the raw sample of a diagonal Gaussian `N(mean, exp(log_std)^2)` (no
tanh): `log pi` and the analytic entropy are the Gaussian's, and the environment receives
`env_action(a) = clip(a, -1, 1)` while the rollout stores the raw `a`. Discrete actions use a
masked categorical (each task's valid actions in `ACState.action_mask`), with the exact entropy
over the valid actions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from camrl_jax.config import ACConfig, SACConfig
from camrl_jax.nets import LOG_SQRT_2PI, MLP, encode, make_networks, masked_log_softmax
from camrl_jax.optim import gradient_step
from camrl_jax.sac import stack_task_states
from camrl_jax.sharding import shard_tasks

Params = Any


class Rollout(NamedTuple):
    """`n` on-policy steps of every task: leaves `[T, n, ...]` (one task's: `[n, ...]`).

    `action`: float32 `[T, n, A]`, the raw Gaussian sample before clipping (continuous), or
    int32 `[T, n]` (discrete). `terminal`: a true terminal (no bootstrap). `done`: the episode
    ended after this step, by a terminal or a time-limit truncation (a truncation bootstraps
    from `V(next_obs)`). Both float32 in {0, 1}.
    """

    obs: jax.Array  # [T, n, o]
    action: jax.Array  # [T, n, A] float32 or [T, n] int32
    reward: jax.Array  # [T, n]
    next_obs: jax.Array  # [T, n, o]
    terminal: jax.Array  # [T, n]
    done: jax.Array  # [T, n]


class ACState(struct.PyTreeNode):
    """All learnable state of one task's agent (or of T tasks, every leaf stacked `[T, ...]`)."""

    actor_params: Params
    critic_params: Params  # the state-value network V(s)
    opt_state: optax.OptState  # one optimiser over (actor_params, critic_params)
    steps: jax.Array  # [] int32, gradient steps taken
    action_mask: jax.Array  # [A] bool: the task's valid actions (discrete; all True otherwise)


class ValueNetwork(nn.Module):
    """State-value critic `V(s)`: `obs [..., o] -> [...]`, the paper's MLP on `encode(obs)`."""

    hidden: Sequence[int]
    image_shape: tuple[int, int, int] | None = None
    prestrided: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = encode(obs, self.image_shape, self.prestrided)
        return MLP(self.hidden, 1)(x)[..., 0]


class AC(NamedTuple):
    """The pure functions of `ALGO=ac` (see `make_ac`)."""

    init: Callable
    act: Callable
    env_action: Callable
    act_deterministic: Callable
    update: Callable
    update_task: Callable
    loss: Callable
    targets_and_advantages: Callable
    discrete: bool
    shard: Callable = shard_tasks


def n_step_targets(
    reward: jax.Array,
    terminal: jax.Array,
    done: jax.Array,
    next_value: jax.Array,
    gamma: float,
) -> jax.Array:
    """Bootstrapped n-step return targets of one task's rollout, all `[n]`, by a backward
    `lax.scan`: `R_k = r_k + gamma (1 - terminal_k) * (V(s'_k) if done_k or k = n-1 else
    R_{k+1})`, with `next_value[k] = V(s'_k)`."""
    bootstrap_here = jnp.asarray(done, bool).at[-1].set(True)

    def backward(next_return, step):
        r, term, boot, value = step
        future = jnp.where(boot, value, next_return)
        target = r + gamma * (1.0 - term) * future
        return target, target

    steps = (reward, terminal, bootstrap_here, next_value)
    _, targets = jax.lax.scan(backward, jnp.zeros_like(reward[0]), steps, reverse=True)
    return targets


def make_ac(
    cfg: ACConfig,
    sac_cfg: SACConfig,
    obs_dim: int,
    act_dim: int,
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
    independent_init: bool = False,
) -> AC:
    """Build the pure functions of `ALGO=ac`; see the module docstring. (Over 80 lines: a
    closure factory whose short nested functions share its arguments and networks.)

    - `init(key, num_tasks, action_mask [T, A] | None) -> ACState` `[T, ...]`: one common
      initialisation broadcast, or independent ones with `independent_init` (`init=independent`);
    - `act(state, obs [T, o], keys [T]) -> [T, A]` raw Gaussian samples / `[T]` int32;
    - `env_action(action) -> action` for the environment: clipped to [-1, 1] (continuous);
    - `act_deterministic(state, obs [T, o])`: `clip(mean, -1, 1)` / the most probable valid
      action;
    - `update(state [T], rollout [T, n], key) -> (state, metrics {name: [T]})`: one gradient
      step of every task on its own rollout (`jax.vmap(update_task)`);
    - `update_task(state, rollout [n], key)`, `loss(actor_params, critic_params, action_mask,
      rollout [n]) -> (loss, metrics)` and `targets_and_advantages(critic_params, rollout [n])
      -> (R [n], A [n])`: one task's parts.

    The update needs no randomness (the loss is exact given the rollout); `key` keeps the
    signature of the other agents. `image_shape`/`prestrided` as in `make_sac`.
    """
    image = (None if image_shape is None else tuple(image_shape), prestrided)
    actor = make_networks(
        act_dim,
        sac_cfg.hidden,
        (sac_cfg.log_std_min, sac_cfg.log_std_max),
        discrete=discrete,
        image_shape=image[0],
        prestrided=prestrided,
    ).actor
    critic = ValueNetwork(tuple(sac_cfg.hidden), *image)
    clip = [optax.clip_by_global_norm(cfg.max_grad_norm)] if cfg.max_grad_norm > 0 else []
    optimiser = optax.chain(*clip, optax.adam(cfg.lr))
    obs_dtype = jnp.float32 if image_shape is None else jnp.uint8

    def init_task(key: jax.Array) -> ACState:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), obs_dtype)
        actor_params = actor.init(k_actor, obs)
        critic_params = critic.init(k_critic, obs)
        return ACState(
            actor_params=actor_params,
            critic_params=critic_params,
            opt_state=optimiser.init((actor_params, critic_params)),
            steps=jnp.zeros((), jnp.int32),
            action_mask=jnp.ones(act_dim, bool),
        )

    def init(key: jax.Array, num_tasks: int, action_mask=None) -> ACState:
        return stack_task_states(init_task, key, num_tasks, independent_init, action_mask)

    def log_prob_and_entropy(actor_params, obs, action, mask):
        """`log pi(a|s)` and `H(pi(.|s))`, both `[n]`: the raw diagonal Gaussian's (continuous)
        or the masked categorical's, exact over the valid actions (discrete)."""
        if discrete:
            log_pi = masked_log_softmax(actor.apply(actor_params, obs), mask)
            taken = jnp.take_along_axis(log_pi, action[:, None], axis=-1)[:, 0]
            return taken, -jnp.sum(jnp.exp(log_pi) * log_pi, axis=-1)
        mean, log_std = actor.apply(actor_params, obs)
        log_prob = jax.scipy.stats.norm.logpdf(action, mean, jnp.exp(log_std)).sum(-1)
        entropy = jnp.sum(log_std + 0.5 + LOG_SQRT_2PI, axis=-1)
        return log_prob, entropy

    def targets_and_values(critic_params, rollout: Rollout):
        """`(R [n], V(s) [n])` of one task; `R` takes no gradient (`V(s')` is stopped)."""
        next_value = jax.lax.stop_gradient(critic.apply(critic_params, rollout.next_obs))
        targets = n_step_targets(
            rollout.reward, rollout.terminal, rollout.done, next_value, sac_cfg.gamma
        )
        return targets, critic.apply(critic_params, rollout.obs)

    def targets_and_advantages(critic_params, rollout: Rollout):
        """`(R [n], A = R - V(s) [n])` of one task's rollout `[n]`."""
        targets, values = targets_and_values(critic_params, rollout)
        return targets, targets - values

    def loss(actor_params, critic_params, action_mask, rollout: Rollout):
        """The A2C loss of one task's rollout `[n]` (module docstring) and its metrics."""
        targets, values = targets_and_values(critic_params, rollout)
        advantage = targets - values
        log_prob, entropy = log_prob_and_entropy(
            actor_params, rollout.obs, rollout.action, action_mask
        )
        policy_loss = -jnp.mean(log_prob * jax.lax.stop_gradient(advantage))
        value_loss = jnp.mean(advantage**2)
        total = policy_loss - cfg.entropy_coef * jnp.mean(entropy) + cfg.value_coef * value_loss
        metrics = {
            "actor_loss": policy_loss,
            "critic_loss": value_loss,
            "entropy": jnp.mean(entropy),
            "value_mean": jnp.mean(values),
            "advantage_mean": jnp.mean(advantage),
        }
        return total, metrics

    def update_task(state: ACState, rollout: Rollout, key: jax.Array | None = None):
        """One gradient step of one task on its rollout (leaves `[n, ...]`)."""
        del key  # the loss is exact given the rollout
        (actor_params, critic_params), opt_state, (_, metrics) = gradient_step(
            optimiser,
            lambda p: loss(p[0], p[1], state.action_mask, rollout),
            (state.actor_params, state.critic_params),
            state.opt_state,
            has_aux=True,
        )
        new_state = state.replace(
            actor_params=actor_params,
            critic_params=critic_params,
            opt_state=opt_state,
            steps=state.steps + 1,
        )
        return new_state, metrics

    def update(state: ACState, rollout: Rollout, key: jax.Array | None = None):
        """One gradient step of all T tasks, each on its own rollout (leaves `[T, n, ...]`)."""
        del key  # the loss is exact given the rollout
        return jax.vmap(update_task)(state, rollout)

    def act_task(actor_params, obs, key, mask):
        if discrete:
            logits = masked_log_softmax(actor.apply(actor_params, obs), mask)
            return jax.random.categorical(key, logits).astype(jnp.int32)
        mean, log_std = actor.apply(actor_params, obs)
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)

    def act(state: ACState, obs: jax.Array, keys: jax.Array) -> jax.Array:
        """Exploration actions of all tasks: raw Gaussian samples `[T, A]` (no tanh, not
        clipped: store these, send `env_action` of them) or valid indices `[T]` int32."""
        return jax.vmap(act_task)(state.actor_params, obs, keys, state.action_mask)

    def env_action(action: jax.Array) -> jax.Array:
        """The action the environment receives: `clip(a, -1, 1)` (continuous), else `a`."""
        return action if discrete else jnp.clip(action, -1.0, 1.0)

    def act_deterministic_task(actor_params, obs, mask):
        if discrete:
            logits = masked_log_softmax(actor.apply(actor_params, obs), mask)
            return jnp.argmax(logits, axis=-1).astype(jnp.int32)
        return jnp.clip(actor.apply(actor_params, obs)[0], -1.0, 1.0)

    def act_deterministic(state: ACState, obs: jax.Array) -> jax.Array:
        """Evaluation actions `[T, ...]`: `clip(mean, -1, 1)`, or the most probable valid one."""
        return jax.vmap(act_deterministic_task)(state.actor_params, obs, state.action_mask)

    return AC(
        init=init,
        act=act,
        env_action=env_action,
        act_deterministic=act_deterministic,
        update=update,
        update_task=update_task,
        loss=loss,
        targets_and_advantages=targets_and_advantages,
        discrete=discrete,
    )
