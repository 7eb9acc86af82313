"""The jitted parts of a curriculum (AMTL) epoch: one call per position, one per training chunk.

`make_position_step` returns the CAMRL bookkeeping of one position as a single compiled call
(SPEC section 2, steps 1-2): evaluate `J` for every candidate at once, take the argmin over
`U`, run Frank-Wolfe on the chosen row, record the terms. Sets are masks and the position is
data, so it compiles once for the whole run. `make_task_step` trains the chosen task alone for
`G` updates with the regularised actor loss `L + kappa * Omega_t` (SPEC section 6).
"""

from __future__ import annotations

import functools
import types
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from camrl_jax import replay as rb
from camrl_jax.camrl.frank_wolfe import frank_wolfe_trace
from camrl_jax.camrl.indicator import IndicatorState, init_indicator
from camrl_jax.camrl.objective import (
    NUM_TERMS,
    ObjectiveConfig,
    OmegaInputs,
    objective,
    objective_terms,
    omega_loss_scale,
    omega_penalty,
    omega_policy_penalty,
    position_inputs,
    select_task,
)
from camrl_jax.camrl.stats import RunningStats, init_stats, kendall_weights, update_stats
from camrl_jax.camrl.transfer import (
    add_task_to_performance,
    add_task_to_stack,
    add_task_to_transfer,
    flatten_tasks,
    similarity,
)
from camrl_jax.config import CAMRLConfig
from camrl_jax.optim import sampled_update, scan_updates
from camrl_jax.sac import SAC, ActorRegulariser

FIXED_LAMBDAS = (1.0, 0.01, 0.01, 0.01, 0.01, 0.01)  # the Kendall fallback, SPEC section 4


class CAMRLState(struct.PyTreeNode):
    """CAMRL's own state: `transfer [T, T]` (B), `performance [T, T]` (p_ij = return of task i's
    policy on task j, NaN = not measured), the objective terms' history (`[6]`, one record per
    curriculum position) and the indicator's histories."""

    transfer: jax.Array
    performance: jax.Array
    term_stats: RunningStats
    indicator: IndicatorState


def init_camrl_state(num_tasks: int) -> CAMRLState:
    """`B = I` (Algorithm 1), nothing measured, empty histories."""
    return CAMRLState(
        transfer=jnp.eye(num_tasks, dtype=jnp.float32),
        performance=jnp.full((num_tasks, num_tasks), jnp.nan, jnp.float32),
        term_stats=init_stats((NUM_TERMS,)),
        indicator=init_indicator(num_tasks),
    )


def add_task(agents, camrl: CAMRLState, new_agent, replay: rb.ReplayState | None = None):
    """A new task (SPEC section 8): every stacked leaf grows by `new_agent` (one task's state,
    initialised like the others), `B -> [[B, 0], [0, 1]]`, its mutual-evaluation row and column
    are unmeasured and its histories empty; existing rows, histories and agents are untouched.
    Returns `(agents, camrl)`, or `(agents, camrl, replay)` with an empty buffer slot added."""
    empty = lambda tree: jax.tree.map(lambda x: jnp.zeros_like(x[0]), tree)
    camrl = camrl.replace(
        transfer=add_task_to_transfer(camrl.transfer),
        performance=add_task_to_performance(camrl.performance),
        indicator=add_task_to_stack(camrl.indicator, empty(camrl.indicator)),
    )
    agents = add_task_to_stack(agents, new_agent)
    if replay is None:
        return agents, camrl
    return agents, camrl, add_task_to_stack(replay, empty(replay))


class PositionRecord(NamedTuple):
    """What one position reports: `task []`, `candidates [T]` (J of each candidate, inf outside
    U), `terms [6]` and `lambdas [6]` (after Frank-Wolfe), `gaps [M]` and `values [M]` (the
    Frank-Wolfe gap and objective at each iterate `b_0..b_{M-1}`, `values[0]` the warm start's)
    and `final_value []` (the objective at the row it returns, `b_M`)."""

    task: jax.Array
    candidates: jax.Array
    terms: jax.Array
    lambdas: jax.Array
    gaps: jax.Array
    values: jax.Array
    final_value: jax.Array


def position_lambdas(term_stats: RunningStats, cfg: CAMRLConfig, has_prior: bool) -> jax.Array:
    """`lambda [6]`, frozen for the position: Kendall weights from the terms' history (or the
    fixed fallback), with the ablated ones (and lambda5 without a prior) forced to 0."""
    if cfg.weights == "kendall":
        lambdas = kendall_weights(term_stats)
    else:
        lambdas = jnp.asarray(FIXED_LAMBDAS, jnp.float32)
    off = set(cfg.zero_lambdas) | (set() if has_prior else {NUM_TERMS - 1})
    keep = jnp.asarray([k not in off for k in range(NUM_TERMS)])
    return jnp.where(keep, lambdas, 0.0)


def make_position_step(cfg: CAMRLConfig, has_prior: bool):
    """Jitted `(camrl, agents, policy_loss [T], prior [T], trained [T], untrained [T],
    states [M, o]) -> (camrl, PositionRecord, OmegaInputs)`: select `t*` (SPEC 2, step 1),
    Frank-Wolfe on its row (step 2, Eq. 6), and the inputs of `Omega_{t*}` for its training."""
    obj_cfg = ObjectiveConfig(cfg.mu1, cfg.mu2, cfg.d)

    def step(camrl: CAMRLState, agents, policy_loss, prior, trained, untrained, states):
        weights = flatten_tasks(agents.actor_params)
        sim = similarity(cfg.similarity, agents, states)
        lambdas = position_lambdas(camrl.term_stats, cfg, has_prior)
        inp = position_inputs(
            weights,
            camrl.transfer,
            trained,
            untrained,
            policy_loss,
            camrl.performance,
            sim,
            prior,
            lambdas,
        )
        task, candidates = select_task(inp, obj_cfg)
        others = jnp.arange(weights.shape[0]) != task
        b0 = jnp.where(others, camrl.transfer[task], 0.0)
        b, gaps, values = frank_wolfe_trace(
            lambda row: objective(task, row, inp, obj_cfg),
            b0,
            cfg.radius,
            cfg.fw_iters,
            others,
            cfg.fw_step,
        )
        terms = objective_terms(task, b, inp, obj_cfg)
        final_value = jnp.dot(lambdas, terms)  # J(t*, b_M), as `objective` computes it
        transfer = camrl.transfer.at[task].set(jnp.where(others, b, 1.0))
        camrl = camrl.replace(transfer=transfer, term_stats=update_stats(camrl.term_stats, terms))
        record = PositionRecord(task, candidates, terms, lambdas, gaps, values, final_value)
        return camrl, record, OmegaInputs(task, weights, transfer, trained, untrained, lambdas)

    return _jit_counting_traces(step, "the curriculum position step")


def _jit_counting_traces(fn, what: str):
    """`jax.jit(fn)` with a live `trace_counter`; a second trace warns. The position step must
    compile once per run (its tests assert `trace_counter.n == 1`)."""
    counter = types.SimpleNamespace(n=0)  # the traces so far (jit disabled: not counted)

    @functools.wraps(fn)
    def counted(*args):
        if not jax.config.jax_disable_jit:
            counter.n += 1
            if counter.n == 2:
                warnings.warn(
                    f"{what} was traced again; a recompilation per position costs time "
                    "(check the shapes, dtypes and shardings of its inputs)",
                    stacklevel=2,
                )
        return fn(*args)

    jitted = jax.jit(counted)
    jitted.trace_counter = counter
    return jitted


def make_regulariser(cfg: CAMRLConfig) -> ActorRegulariser:
    """`kappa * Omega_t` as the SAC actor update's regulariser (SPEC section 6), `w_t` = the
    flattened actor of the task in training: the policy-loss part scales the loss that Adam
    sees; the parameter-space part is a decoupled step after Adam's update, or (option
    `omega_through_adam`, the literal form) part of that loss. `transfer_space=policy`
    measures that part on mean actions (`omega_policy_penalty`); `transfer_ratio > 0` holds
    its step's strength."""
    if cfg.transfer_space == "policy":

        def penalty(params, inputs, obs, policy):
            return cfg.kappa * omega_policy_penalty(params, inputs, obs, policy)
    else:

        def penalty(params, inputs, obs, policy):
            return cfg.kappa * omega_penalty(ravel_pytree(params)[0], inputs)

    return ActorRegulariser(
        loss_scale=lambda inputs: cfg.kappa * omega_loss_scale(inputs, cfg.mu1),
        penalty=penalty,
        decoupled=not cfg.omega_through_adam,
        ratio=cfg.transfer_ratio,
    )


def make_task_step(sac: SAC, batch_size: int, num_updates: int, basis_states: bool = False):
    """Jitted `(agents [T,...], replay, task, key, omega_inputs) -> (agents, metrics)`: `G`
    updates of task `task` alone (a traced index, so no recompiles across tasks), sampling
    only its buffer (with `basis_states`, also a batch of every task's states per update:
    `OmegaInputs.states`); the other tasks' agents are untouched. The agents are donated."""
    return jax.jit(make_task_update(sac, batch_size, num_updates, basis_states), donate_argnums=0)


def make_task_update(sac: SAC, batch_size: int, num_updates: int, basis_states: bool = False):
    """The pure function that `make_task_step` jits, for use inside larger jitted loops."""

    def step(agents, replay: rb.ReplayState, task, key, omega_inputs):
        single = jax.tree.map(lambda x: x[task], agents)

        def update(state, batch, k):
            inputs = omega_inputs
            if basis_states:  # its own stream: the update's keys are those without it
                keys = jax.random.split(jax.random.fold_in(k, 1), replay.size.shape[0])
                inputs = inputs._replace(states=rb.sample(replay, keys, batch_size).obs)
            return sac.update(state, batch, k, inputs)

        one_step = sampled_update(lambda k: rb.sample_task(replay, task, k, batch_size), update)
        single, metrics = scan_updates(one_step, single, key, num_updates)
        agents = jax.tree.map(lambda xs, x: xs.at[task].set(x), agents, single)
        return agents, metrics

    return step
