"""Distral (Teh et al. 2017, "Distral: Robust Multitask Reinforcement Learning") in its SAC form.

Per-task policies `pi_i` are regularised towards ONE shared, task-agnostic distilled policy
`pi_0(a|s)` (it sees the observation only) by a KL term and an entropy term: each task
maximises the regularised reward `r + c_0 log pi_0(a|s) - c_ent log pi_i(a|s)` with
`c_ent = 1/beta` and `c_0 = alpha/beta` (`DistralConfig.inv_beta`, `alpha = 0.5`); the
temperature is fixed by beta (no learned alpha). One gradient step on a batch `[T, B]`:

1. per task (stacked `[T, ...]`, vmapped, as `camrl_jax.sac`), critic:
   `L_Q = sum_k mean_b (Q_k(s, a) - y)^2`, `y = r + gamma (1 - terminal) V(s')`,
   `V(s') = E_{a'~pi_i}[min_k Qbar_k(s', a') + c_0 log pi_0(a'|s') - c_ent log pi_i(a'|s')]`;
2. per task, actor (with the updated critic, pi_0's parameters held fixed):
   `L_pi = mean_b E_{a~pi_i}[c_ent log pi_i(a|s) - c_0 log pi_0(a|s) - min_k Q_k(s, a)]`;
3. Polyak targets `Qbar <- tau Q + (1 - tau) Qbar`;
4. pi_0, by distillation: `L_0 = mean_i -mean_b E_{a~pi_i}[log pi_0(a|s)]` on each task's
   states, the actions (or, discrete, the probabilities) of pi_i held fixed: exactly those the
   actor loss of step 2 drew, i.e. pi_i before that step's actor update.

Expectations are written once for both action kinds (`PolicyTerms`): discrete suites take them
exactly over the task's valid actions (`masked_log_softmax`; pi_0 is masked with task i's mask
when it is evaluated for task i); continuous ones use one reparameterised tanh-Gaussian sample,
with `log pi_0` of that squashed action from `tanh_gaussian_log_prob`. Every network is
`make_networks`' (`SACConfig.hidden`); every optimiser is Adam(`DistralConfig.lr`)
(`SACConfig.lr` is unused). The per-task state is split over the task mesh, pi_0's replicated.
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
from camrl_jax.config import DistralConfig, SACConfig
from camrl_jax.nets import (
    make_networks,
    masked_log_softmax,
    sample_tanh_gaussian,
    tanh_gaussian_log_prob,
)
from camrl_jax.optim import gradient_step, sampled_update, scan_updates, stepped_state
from camrl_jax.sac import make_optimiser, stack_task_states
from camrl_jax.sharding import replicate, shard_tasks

Params = Any


class DistralTaskState(struct.PyTreeNode):
    """One task's SAC learner (or all T, every leaf stacked `[T, ...]`); no temperature."""

    actor_params: Params
    critic_params: Params  # twin critic: leaves [2, ...]
    target_critic_params: Params
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    steps: jax.Array  # [] int32, gradient steps taken
    action_mask: jax.Array  # [A] bool: the task's valid actions (all True if continuous)


class DistilledState(struct.PyTreeNode):
    """The shared distilled policy pi_0 (unstacked): an actor over the observation only."""

    params: Params
    opt_state: optax.OptState


class DistralState(struct.PyTreeNode):
    tasks: DistralTaskState  # [T, ...]
    distilled: DistilledState


class PolicyTerms(NamedTuple):
    """pi_i and pi_0 at a batch of states as weighted actions, `E_{a~pi_i}[f(a)] = sum_k
    weight_k f(a_k)`: discrete, all A actions weighted by `pi_i(a|s)` (exact); continuous, one
    reparameterised sample `a ~ pi_i` of weight 1. Every field `[B, K]` (K = A, or 1)."""

    weight: jax.Array
    log_pi: jax.Array  # log pi_i(a_k|s)
    log_pi0: jax.Array  # log pi_0(a_k|s)
    q_min: jax.Array  # min_k Q_k(s, a_k)


def regularised_value(terms: PolicyTerms, c_0: float, c_ent: float) -> jax.Array:
    """`E_{a~pi_i}[min_k Q_k(s, a) + c_0 log pi_0(a|s) - c_ent log pi_i(a|s)]` `[B]`: the
    soft value `V(s')` (with the target critics) and minus the actor loss's integrand."""
    return jnp.sum(terms.weight * (terms.q_min + c_0 * terms.log_pi0 - c_ent * terms.log_pi), -1)


def critic_loss_of(q_taken, reward, terminal, next_value, gamma: float) -> jax.Array:
    """Twin TD loss `sum_k mean_b (Q_k(s, a) - y)^2`, `y = r + gamma (1 - terminal) V(s')`;
    `q_taken [2, B]`, the rest `[B]`; no gradient flows into `y`."""
    target = jax.lax.stop_gradient(reward + gamma * (1.0 - terminal) * next_value)
    return jnp.sum(jnp.mean((q_taken - target) ** 2, axis=-1))


def actor_loss_of(terms: PolicyTerms, c_0: float, c_ent: float) -> jax.Array:
    """`mean_b E_{a~pi_i}[c_ent log pi_i(a|s) - c_0 log pi_0(a|s) - min_k Q_k(s, a)]`."""
    return -jnp.mean(regularised_value(terms, c_0, c_ent))


def distillation_loss_of(weight: jax.Array, log_pi0: jax.Array) -> jax.Array:
    """`-mean_b E_{a~pi_i}[log pi_0(a|s)]` with pi_i's weights held fixed (`[B, K]` each)."""
    return -jnp.mean(jnp.sum(jax.lax.stop_gradient(weight) * log_pi0, axis=-1))


def kl_and_entropy(terms: PolicyTerms) -> tuple[jax.Array, jax.Array]:
    """`mean_b KL(pi_i || pi_0)` and `mean_b H(pi_i)` (exact, or one-sample estimates)."""
    kl = jnp.sum(terms.weight * (terms.log_pi - terms.log_pi0), axis=-1)
    entropy = -jnp.sum(terms.weight * terms.log_pi, axis=-1)
    return jnp.mean(kl), jnp.mean(entropy)


def discrete_terms(logits, logits_0, q_min, mask) -> PolicyTerms:
    """Discrete `PolicyTerms` from network outputs `[B, A]` and the task's mask `[A]`: pi_i and
    pi_0 both restricted to the valid actions (masked ones get weight exactly 0)."""
    log_pi = masked_log_softmax(logits, mask)
    return PolicyTerms(jnp.exp(log_pi), log_pi, masked_log_softmax(logits_0, mask), q_min)


class Distral(NamedTuple):
    """The pure functions behind the `Agent` (for tests and other trainers).

    - `init(key, num_tasks, action_mask [T, A] | None) -> DistralState`;
    - `task_update(task_state, pi0_params, batch [B], key) -> (task_state, metrics, target)`:
      steps 1-3 of one task; `target` is what pi_0 is distilled from (continuous: the actions
      `[B, A]` drawn in the actor loss; discrete: pi_i's probabilities `[B, A]`);
    - `distillation_losses(pi0_params, obs [T, B, o], target [T, B, A], action_mask [T, A])
      -> (L_0, per-task losses [T])`;
    - `update(state, batch [T, B], keys [T]) -> (state, metrics {name: [T]})`, one step;
    - `policy_terms(actor_params, pi0_params, critic_params, obs [B, o], key, mask [A])
      -> (PolicyTerms, target)`;
    - `act(state, obs [T, o], keys [T])`, `act_deterministic(state, obs [T, o])`.
    """

    init: Callable
    task_update: Callable
    distillation_losses: Callable
    update: Callable
    policy_terms: Callable
    act: Callable
    act_deterministic: Callable
    discrete: bool


def make_distral_functions(
    sac_cfg: SACConfig,
    distral_cfg: DistralConfig,
    obs_dim: int,
    act_dim: int,
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
    independent_init: bool = False,
) -> Distral:
    """Build Distral's pure functions; see the module docstring and `Distral`. (Over 80 lines: a
    closure factory whose short nested functions share its arguments and networks.)"""
    nets = make_networks(
        act_dim,
        sac_cfg.hidden,
        (sac_cfg.log_std_min, sac_cfg.log_std_max),
        discrete=discrete,
        image_shape=image_shape,
        prestrided=prestrided,
    )
    optimiser = make_optimiser(sac_cfg, lr=distral_cfg.lr)
    obs_dtype = jnp.float32 if image_shape is None else jnp.uint8
    c_ent = distral_cfg.inv_beta
    c_0 = distral_cfg.alpha * distral_cfg.inv_beta

    def init_task(key: jax.Array) -> DistralTaskState:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim), obs_dtype)
        actor_params = nets.actor.init(k_actor, obs)
        if discrete:
            critic_params = nets.critic.init(k_critic, obs)
        else:
            critic_params = nets.critic.init(k_critic, obs, jnp.zeros((1, act_dim), jnp.float32))
        return DistralTaskState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params),
            actor_opt_state=optimiser.init(actor_params),
            critic_opt_state=optimiser.init(critic_params),
            steps=jnp.zeros((), jnp.int32),
            action_mask=jnp.ones(act_dim, bool),
        )

    def init(key: jax.Array, num_tasks: int, action_mask=None) -> DistralState:
        """Per-task learners as `camrl_jax.sac`'s `init_stacked` (one common initialisation,
        or independent ones with `independent_init`); pi_0 from its own key."""
        k_tasks, k_pi0 = jax.random.split(key)
        tasks = stack_task_states(init_task, k_tasks, num_tasks, independent_init, action_mask)
        pi0_params = nets.actor.init(k_pi0, jnp.zeros((1, obs_dim), obs_dtype))
        return DistralState(tasks, DistilledState(pi0_params, optimiser.init(pi0_params)))

    def pi0_log_prob(pi0_params, obs, target, mask):
        """`(weight, log pi_0)` `[..., K]` of the distillation targets (see `Distral`)."""
        if discrete:
            return target, masked_log_softmax(nets.actor.apply(pi0_params, obs), mask)
        log_pi0 = tanh_gaussian_log_prob(*nets.actor.apply(pi0_params, obs), target)
        return jnp.ones_like(log_pi0)[..., None], log_pi0[..., None]

    def policy_terms(actor_params, pi0_params, critic_params, obs, key, mask):
        if discrete:
            q_min = jnp.min(nets.critic.apply(critic_params, obs), axis=0)
            logits_0 = nets.actor.apply(pi0_params, obs)
            terms = discrete_terms(nets.actor.apply(actor_params, obs), logits_0, q_min, mask)
            return terms, terms.weight
        action, log_pi = sample_tanh_gaussian(*nets.actor.apply(actor_params, obs), key)
        weight, log_pi0 = pi0_log_prob(pi0_params, obs, action, mask)
        q_min = jnp.min(nets.critic.apply(critic_params, obs, action), axis=0)
        return PolicyTerms(weight, log_pi[:, None], log_pi0, q_min[:, None]), action

    def q_taken(critic_params, obs, action):
        """`Q_k(s, a)` of the stored actions: `[2, B]`."""
        if discrete:
            q_all = nets.critic.apply(critic_params, obs)  # [2, B, A]
            return jnp.take_along_axis(q_all, action[None, :, None], axis=-1)[..., 0]
        return nets.critic.apply(critic_params, obs, action)

    def critic_loss(critic_params, state: DistralTaskState, pi0_params, batch, key):
        next_terms, _ = policy_terms(
            state.actor_params,
            pi0_params,
            state.target_critic_params,
            batch.next_obs,
            key,
            state.action_mask,
        )
        next_value = regularised_value(next_terms, c_0, c_ent)
        q = q_taken(critic_params, batch.obs, batch.action)
        return critic_loss_of(q, batch.reward, batch.terminal, next_value, sac_cfg.gamma), q

    def actor_loss(actor_params, critic_params, pi0_params, obs, key, mask):
        """Differentiated in `actor_params` only: pi_0 and the critic are held fixed (the
        gradient still flows through the reparameterised action into `log pi_0(a|s)`)."""
        terms, target = policy_terms(actor_params, pi0_params, critic_params, obs, key, mask)
        return actor_loss_of(terms, c_0, c_ent), (terms, target)

    def task_update(state: DistralTaskState, pi0_params, batch: rb.Transition, key):
        """Steps 1-3 of one task: `batch` leaves `[B, ...]`."""
        k_critic, k_actor = jax.random.split(key)
        critic_params, critic_opt_state, (c_loss, q) = gradient_step(
            optimiser, critic_loss, state.critic_params, state.critic_opt_state,
            state, pi0_params, batch, k_critic, has_aux=True,
        )  # fmt: skip
        actor_params, actor_opt_state, (a_loss, (terms, target)) = gradient_step(
            optimiser, actor_loss, state.actor_params, state.actor_opt_state,
            critic_params, pi0_params, batch.obs, k_actor, state.action_mask, has_aux=True,
        )  # fmt: skip

        new_state = stepped_state(
            state, sac_cfg.tau, (actor_params, actor_opt_state), (critic_params, critic_opt_state)
        )
        kl, entropy = kl_and_entropy(terms)
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "kl_to_pi0": kl,
            "entropy": entropy,
            "q_mean": jnp.mean(q),
        }
        return new_state, metrics, jax.lax.stop_gradient(target)

    def distillation_losses(pi0_params, obs, target, action_mask):
        """`L_0 = mean_i L_0,i` and `L_0,i` `[T]`: `obs [T, B, o]`, `target [T, B, A]`."""

        def one_task(obs_i, target_i, mask_i):
            return distillation_loss_of(*pi0_log_prob(pi0_params, obs_i, target_i, mask_i))

        per_task = jax.vmap(one_task)(obs, target, action_mask)
        return jnp.mean(per_task), per_task

    def update(state: DistralState, batch: rb.Transition, keys: jax.Array):
        """One Distral step on `batch` `[T, B, ...]` with per-task `keys` `[T]`."""
        pi0 = state.distilled
        tasks, metrics, target = jax.vmap(task_update, in_axes=(0, None, 0, 0))(
            state.tasks, pi0.params, batch, keys
        )
        params, opt_state, (_, per_task) = gradient_step(
            optimiser, distillation_losses, pi0.params, pi0.opt_state,
            batch.obs, target, state.tasks.action_mask, has_aux=True,
        )  # fmt: skip
        distilled = DistilledState(params, opt_state)
        return DistralState(tasks, distilled), {**metrics, "distill_loss": per_task}

    def act_one(actor_params, obs, key, mask):
        if discrete:
            logits = masked_log_softmax(nets.actor.apply(actor_params, obs), mask)
            return jax.random.categorical(key, logits).astype(jnp.int32)
        return sample_tanh_gaussian(*nets.actor.apply(actor_params, obs), key)[0]

    def act_deterministic_one(actor_params, obs, mask):
        if discrete:
            logits = masked_log_softmax(nets.actor.apply(actor_params, obs), mask)
            return jnp.argmax(logits, axis=-1).astype(jnp.int32)
        return jnp.tanh(nets.actor.apply(actor_params, obs)[0])

    def act(state: DistralState, obs, keys):
        """Exploration actions of each task's pi_i: `[T, A]` float, or int32 `[T]` (discrete)."""
        tasks = state.tasks
        return jax.vmap(act_one)(tasks.actor_params, obs, keys, tasks.action_mask)

    def act_deterministic(state: DistralState, obs):
        """Evaluation actions of each pi_i: `tanh(mean)`, or the most probable valid action."""
        tasks = state.tasks
        return jax.vmap(act_deterministic_one)(tasks.actor_params, obs, tasks.action_mask)

    return Distral(
        init,
        task_update,
        distillation_losses,
        update,
        policy_terms,
        act,
        act_deterministic,
        discrete,
    )


def make_distral_update(distral: Distral, batch_size: int, num_updates: int) -> Callable:
    """Pure `(state, replay, key) -> (state, metrics {name: [T]})`: `num_updates` Distral steps
    in one `lax.scan`, each sampling `batch_size` transitions per task (`rb.sample`); metrics
    are means over the steps, so a NaN or inf in any step shows in them."""

    def step(state: DistralState, replay: rb.ReplayState, key: jax.Array):
        num_tasks = replay.size.shape[0]
        sample = lambda k: rb.sample(replay, jax.random.split(k, num_tasks), batch_size)
        update = lambda s, batch, k: distral.update(s, batch, jax.random.split(k, num_tasks))
        return scan_updates(sampled_update(sample, update), state, key, num_updates)

    return step


def shard_distral(state: DistralState, mesh) -> DistralState:
    """Per-task leaves split over the task mesh, pi_0's replicated on every device."""
    return DistralState(shard_tasks(state.tasks, mesh), replicate(state.distilled, mesh))


def make_distral(
    sac_cfg: SACConfig,
    distral_cfg: DistralConfig,
    obs_dim: int,
    act_dim: int,
    *,
    discrete: bool = False,
    image_shape: tuple[int, int, int] | None = None,
    prestrided: bool = False,
    independent_init: bool = False,
) -> Agent:
    """`ALGO=distral` as an `Agent` (`camrl_jax.agent`); see the module docstring.

    `discrete`: categorical policies over `act_dim` (padded) actions, each task's mask from
    `init`; `image_shape`/`prestrided`: the conv torso in every network, as `make_sac`."""
    distral = make_distral_functions(
        sac_cfg,
        distral_cfg,
        obs_dim,
        act_dim,
        discrete=discrete,
        image_shape=image_shape,
        prestrided=prestrided,
        independent_init=independent_init,
    )

    def make_update(batch_size: int, num_updates: int) -> Callable:
        return make_distral_update(distral, batch_size, num_updates)

    def acting_view(state: DistralState) -> DistralState:
        return DistralState(keep_fields(*POLICY_FIELDS)(state.tasks), None)

    return Agent(
        distral.init, distral.act, distral.act_deterministic, make_update, shard_distral,
        acting_view,
    )  # fmt: skip
