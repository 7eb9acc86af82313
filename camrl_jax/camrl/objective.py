"""The composite objective `J(t, b)` of Eq. 15, candidate selection, and `Omega_t` (SPEC 4, 6).

Every quantity lives on a full task axis of length `T`; sets (trained `P`, untrained `U`,
measured `M_t`) are boolean masks, so nothing changes shape across positions or epochs and the
jitted position step never recompiles. A candidate's row `b` is a `[T]` vector whose own entry
`b_t` is held at 0 inside J (`B_tt = 1` is fixed and never optimised).

`term1` (Eq. 15's basis term) is evaluated from per-position Gram quantities, so `J` costs
`O(T)` per call however large the networks are:
`||R_s - b_s w_t||^2 = ||R_s||^2 - 2 b_s <R_s, w_t> + b_s^2 ||w_t||^2`, `R_s = w_s - sum_{j in P}
B_js w_j`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from camrl_jax.camrl.ranking import hard_rank, soft_rank

NUM_TERMS = 6  # term0..term4 of Eq. 15 and the optional prior term5


class ObjectiveConfig(NamedTuple):
    """The static coefficients of J (paper defaults: mu1 = mu2 = 0.01, d = 200)."""

    mu1: float = 0.01
    mu2: float = 0.01
    d: float = 200.0


class PositionInputs(NamedTuple):
    """Everything `J` needs at one curriculum position; every field is traced.

    `policy_loss [T]` (L_t), `transfer [T, T]` (B), `trained [T]` / `untrained [T]` (P / U masks),
    `resid_sq [T]` (||R_s||^2), `resid_dot [T, T]` (<R_s, w_t> at [s, t]), `weight_sq [T]`
    (||w_t||^2), `performance [T, T]` (p_tj, NaN = not measured), `similarity [T, T]`
    (sim(j, t) at [j, t]), `prior [T]` (difficulty score, larger = harder), `lambdas [6]`.
    """

    policy_loss: jax.Array
    transfer: jax.Array
    trained: jax.Array
    untrained: jax.Array
    resid_sq: jax.Array
    resid_dot: jax.Array
    weight_sq: jax.Array
    performance: jax.Array
    similarity: jax.Array
    prior: jax.Array
    lambdas: jax.Array


def transferred(weights: jax.Array, transfer: jax.Array, trained: jax.Array) -> jax.Array:
    """`C_s = sum_{j in P} B_js w_j` for every s: `weights [T, P], transfer [T, T] -> [T, P]`."""
    return (transfer * trained[:, None]).T @ weights


def position_inputs(
    weights, transfer, trained, untrained, policy_loss, performance, similarity, prior, lambdas
) -> PositionInputs:
    """Gather a position's inputs from the flattened weights `W [T, P]` (one row per task)."""
    resid = weights - transferred(weights, transfer, trained)
    return PositionInputs(
        policy_loss=policy_loss,
        transfer=transfer,
        trained=trained,
        untrained=untrained,
        resid_sq=jnp.sum(resid**2, axis=1),
        resid_dot=resid @ weights.T,
        weight_sq=jnp.sum(weights**2, axis=1),
        performance=performance,
        similarity=similarity,
        prior=prior,
        lambdas=lambdas,
    )


def _ranking_loss(target_values: jax.Array, b: jax.Array, mask: jax.Array, d: float):
    """`sum_{j in S} (rank(target)_j - y_j(b))^2` over `S = mask` minus unmeasured (NaN)."""
    mask = mask & jnp.isfinite(target_values)
    diff = hard_rank(target_values, mask) - soft_rank(b, d, mask)
    return jnp.sum(jnp.where(mask, diff, 0.0) ** 2)


def objective_terms(t: jax.Array, b: jax.Array, inp: PositionInputs, cfg: ObjectiveConfig):
    """The six terms of J for candidate `t` (traced index) with row `b [T]`: `-> [6]` (Eq. 15).

    term0 = (1 + mu1 sum_j b_j) L_t - mu2 b . l_t; term1 = sum_{s in U-t} ||R_s - b_s w_t||^2;
    term2 = ranking loss of b against the mutual-evaluation ranks of p_t. over M_t (0 if
    |M_t| < 2); term3 / term4 / term5 = ranking loss of b against the ranks of L (largest loss =
    1), of sim(., t) (most similar = 1) and of the prior difficulty (hardest = 1), over j != t.
    """
    num_tasks = b.shape[0]
    others = jnp.arange(num_tasks) != t
    b = jnp.where(others, b, 0.0)
    loss = inp.policy_loss
    term0 = (1.0 + cfg.mu1 * jnp.sum(b)) * loss[t] - cfg.mu2 * jnp.dot(b, loss)
    basis = inp.untrained & others
    per_s = inp.resid_sq - 2.0 * b * inp.resid_dot[:, t] + b**2 * inp.weight_sq[t]
    term1 = jnp.sum(jnp.where(basis, per_s, 0.0))
    measured = others & jnp.isfinite(inp.performance[t])
    term2 = jnp.where(
        jnp.sum(measured) >= 2, _ranking_loss(inp.performance[t], b, measured, cfg.d), 0.0
    )
    term3 = _ranking_loss(loss, b, others, cfg.d)
    term4 = _ranking_loss(inp.similarity[:, t], b, others, cfg.d)
    term5 = _ranking_loss(inp.prior, b, others, cfg.d)
    return jnp.stack([term0, term1, term2, term3, term4, term5])


def objective(t, b, inp: PositionInputs, cfg: ObjectiveConfig) -> jax.Array:
    """`J(t, b) = sum_k lambda_k term_k` (Eq. 15, plus lambda5 * term5 with a prior)."""
    return jnp.dot(inp.lambdas, objective_terms(t, b, inp, cfg))


def select_task(inp: PositionInputs, cfg: ObjectiveConfig) -> tuple[jax.Array, jax.Array]:
    """`t* = argmin_{t in U} J(t, b_t)` with each candidate's current row (SPEC 2, step 1).

    All candidates are evaluated at once with `vmap`; ties go to the lowest index. Returns
    `(t*, J [T])` with `J = inf` outside U.
    """
    tasks = jnp.arange(inp.transfer.shape[0])
    values = jax.vmap(lambda t: objective(t, inp.transfer[t], inp, cfg))(tasks)
    values = jnp.where(inp.untrained, values, jnp.inf)
    return jnp.argmin(values), values


class OmegaInputs(NamedTuple):
    """What `Omega_t` needs besides `w_t`: all traced, fixed during the position's training.

    `task []`, `weights [T, P]` (flattened actors, treated as constants), `transfer [T, T]`,
    `trained [T]`, `untrained [T]`, `lambdas [6]` (only lambda0 and lambda1 are used);
    `states [T, B, o]`, a batch of each task's replay states drawn at every update
    (`camrl.transfer_space=policy` only, else None).
    """

    task: jax.Array
    weights: jax.Array
    transfer: jax.Array
    trained: jax.Array
    untrained: jax.Array
    lambdas: jax.Array
    states: jax.Array | None = None


def omega_loss_scale(inp: OmegaInputs, mu1: float) -> jax.Array:
    """`lambda0 (1 + mu1 ||b_t||_1)` `[]`: the weight of `L(w_t)` in `Omega_t` (the part that goes
    through Adam with the policy loss, SPEC section 6)."""
    others = jnp.arange(inp.transfer.shape[0]) != inp.task
    row = jnp.where(others, inp.transfer[inp.task], 0.0)
    return inp.lambdas[0] * (1.0 + mu1 * jnp.sum(row))


def omega_penalty(w_t: jax.Array, inp: OmegaInputs) -> jax.Array:
    """`Omega_t`'s parameter-space part `[]` (SPEC section 6; applied as a decoupled step):
    `lambda1 ||w_t - sum_{j in P} B_jt w_j||^2 + lambda1 sum_{s in U - t} ||w_s - sum_{j in P}
    B_js w_j - B_ts w_t||^2`. Every other task's weights are stop-gradient, so only `w_t`
    receives gradient. With `P` empty the Eq. 3 term is plain weight decay `||w_t||^2`."""
    t, others = inp.task, jnp.arange(inp.transfer.shape[0]) != inp.task
    weights = jax.lax.stop_gradient(inp.weights)
    row = jnp.where(others, inp.transfer[t], 0.0)
    base = transferred(weights, inp.transfer, inp.trained)  # [T, P]
    pull = jnp.sum((w_t - base[t]) ** 2)
    resid = weights - base - row[:, None] * w_t[None, :]
    basis = jnp.sum(jnp.where((inp.untrained & others)[:, None], resid, 0.0) ** 2)
    return inp.lambdas[1] * (pull + basis)


def omega_policy_penalty(actor_params, inp: OmegaInputs, obs: jax.Array, policy) -> jax.Array:
    """`Omega_t`'s parameter-space part measured on what the actors do (`camrl.transfer_space
    = policy`, SPEC section 6): with `m_j(x) = policy(actor_j, x)` `[B, A]` (the pre-squashing
    mean action, or the logits) and every other actor stop-gradient,
    `lambda1 (E_{x ~ D_t} ||m_t(x) - sum_{j in P} B_jt m_j(x)||^2
    + sum_{s in U - t} E_{x ~ D_s} ||m_s(x) - sum_{j in P} B_js m_j(x) - B_ts m_t(x)||^2)`,
    `obs [B, o]` task t's batch, `inp.states [T, B, o]` each task's. The pull is 0 with `P`
    empty (it has no target). Costs `T^2` forward passes of a batch per update."""
    t, num_tasks = inp.task, inp.transfer.shape[0]
    tasks = jnp.arange(num_tasks)
    others = tasks != t
    unravel = ravel_pytree(actor_params)[1]
    actors = jax.vmap(unravel)(jax.lax.stop_gradient(inp.weights))  # every task's actor
    sq_norm = lambda x: jnp.mean(jnp.sum(x**2, axis=-1), axis=-1)  # E_x ||.||^2
    column = jnp.where(inp.trained, inp.transfer[:, t], 0.0)  # B_jt, j in P
    m_on_t = jax.vmap(policy, in_axes=(0, None))(actors, obs)  # [T, B, A]
    pull = sq_norm(policy(actor_params, obs) - jnp.einsum("j,jba->ba", column, m_on_t))
    pull = jnp.where(jnp.any(inp.trained), pull, 0.0)
    on_states = lambda params: jax.vmap(policy, in_axes=(None, 0))(params, inp.states)
    m_all = jax.vmap(on_states)(actors)  # [T_j, T_s, B, A]: m_j on task s's states
    basis_of = jnp.where(inp.trained[:, None], inp.transfer, 0.0)  # B_js, j in P
    row = jnp.where(others, inp.transfer[t], 0.0)  # B_ts
    resid = (
        m_all[tasks, tasks]
        - jnp.einsum("js,jsba->sba", basis_of, m_all)
        - row[:, None, None] * on_states(actor_params)
    )
    basis = jnp.sum(jnp.where(inp.untrained & others, sq_norm(resid), 0.0))
    return inp.lambdas[1] * (pull + basis)
