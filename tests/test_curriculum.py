"""The curriculum position step (one compiled call) and the single-task regularised update."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_SAC

from camrl_jax import replay as rb
from camrl_jax.camrl.curriculum import (
    init_camrl_state,
    make_position_step,
    make_regulariser,
    make_task_step,
    position_lambdas,
)
from camrl_jax.camrl.objective import OmegaInputs
from camrl_jax.camrl.stats import init_stats, update_stats
from camrl_jax.camrl.transfer import flatten_tasks
from camrl_jax.config import CAMRLConfig, SACConfig
from camrl_jax.sac import make_sac

pytestmark = pytest.mark.pure
T, OBS, ACT = 3, 5, 2


def setup():
    sac = make_sac(SACConfig(hidden=(16, 16), batch_size=8), OBS, ACT, independent_init=True)
    agents = sac.init_stacked(jax.random.key(0), T)
    camrl = init_camrl_state(T)
    camrl = camrl.replace(performance=camrl.performance.at[0, 1].set(3.0).at[0, 2].set(1.0))
    return sac, agents, camrl


def run_positions(step, agents, camrl, policy_loss=(-1.0, -3.0, -2.0)):
    """One curriculum epoch's positions with the position `step`, by hand."""
    trained, order, records = np.zeros(T, bool), [], []
    for _ in range(T):
        camrl, rec, omega_inputs = step(
            camrl,
            agents,
            jnp.asarray(policy_loss),
            jnp.zeros(T),
            jnp.asarray(trained),
            jnp.asarray(~trained),
            jnp.zeros((1, OBS)),
        )
        t = int(rec.task)
        assert not trained[t]
        trained[t] = True
        order.append(t)
        records.append(rec)
    return camrl, order, records, omega_inputs


def test_positions_visit_every_task_once_and_the_task_step_updates_only_the_chosen_task():
    """One epoch of positions (B feasible, records), then G regularised updates of the last
    chosen task; jitted, also one compilation of the position step over two epochs."""
    cfg = CAMRLConfig(fw_iters=2)
    _, agents, camrl = setup()
    step = make_position_step(cfg, has_prior=False)
    camrl, order, records, omega_inputs = run_positions(step, agents, camrl)
    # every task once; B keeps a unit diagonal and feasible rows, and moved off the identity
    assert sorted(order) == [0, 1, 2]
    B = np.asarray(camrl.transfer)
    np.testing.assert_array_equal(np.diag(B), 1.0)
    off = B - np.eye(T)
    assert (off >= -1e-7).all() and (off.sum(axis=1) <= cfg.radius + 1e-6).all()
    assert not np.allclose(B, np.eye(T))
    for rec in records:
        assert rec.gaps.shape == (2,) and rec.values.shape == (2,) and rec.terms.shape == (6,)
        assert float(rec.lambdas[5]) == 0.0  # no prior
        assert (np.asarray(rec.gaps) >= -1e-6).all()
    assert int(camrl.term_stats.count[0]) == T  # one record per position

    # jitted: a second epoch (other losses, the updated state) reuses the one compilation
    if not jax.config.jax_disable_jit:
        run_positions(step, agents, camrl, policy_loss=(-2.0, -2.0, -2.0))
        assert step.trace_counter.n == 1 and step._cache_size() == 1

    # the task step: G = 2 regularised updates of the chosen task alone
    sac_reg = make_sac(TINY_SAC, OBS, ACT, regulariser=make_regulariser(CAMRLConfig()))
    data = rb.Transition(
        jnp.ones((T, 16, OBS)),
        jnp.zeros((T, 16, ACT)),
        jnp.ones((T, 16)),
        jnp.ones((T, 16, OBS)),
        jnp.zeros((T, 16)),
    )
    replay = rb.insert(rb.init_replay(T, 16, OBS, ACT), data)
    task = omega_inputs.task
    before = jax.device_get(agents)
    task_step = make_task_step(sac_reg, batch_size=8, num_updates=2)
    after, metrics = task_step(agents, replay, task, jax.random.key(1), omega_inputs)
    t = int(task)
    for old, new in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
        for other in set(range(T)) - {t}:
            np.testing.assert_array_equal(new[other], old[other])
    kernel = lambda s: s.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(kernel(after)[t], kernel(before)[t])
    assert float(metrics["regulariser"]) != 0.0 and np.isfinite(metrics["actor_loss"])
    assert int(after.steps[t]) == 2 and int(after.steps[(t + 1) % T]) == 0


def test_lambdas_fallback_kendall_and_ablation_zeros():
    stats = init_stats((6,))
    np.testing.assert_allclose(
        position_lambdas(stats, CAMRLConfig(), False), [1.0, 0.01, 0.01, 0.01, 0.01, 0.0]
    )
    for x in ([1.0, 2, 3, 4, 5, 6], [3.0, 2, 5, 4, 9, 6]):
        stats = update_stats(stats, jnp.asarray(x))
    # each term's two records differ by d: population std d / 2; no spread keeps the fallback
    sigma = np.array([2.0, 0, 2, 0, 4, 0]) / 2
    expected = np.r_[1 / (2 * sigma[0] ** 2 + 0.01), 1 / (4 * sigma[1:] ** 2 + 0.01)]
    expected[[1, 3, 5]] = 0.01
    np.testing.assert_allclose(position_lambdas(stats, CAMRLConfig(), True), expected, rtol=1e-5)
    ablated = position_lambdas(stats, CAMRLConfig(zero_lambdas=(2, 3, 4)), True)
    np.testing.assert_allclose(ablated[2:5], 0.0)
    np.testing.assert_allclose(np.asarray(ablated)[[0, 1, 5]], expected[[0, 1, 5]], rtol=1e-5)


def first_position_inputs(agents, task: int, lambdas) -> OmegaInputs:
    """The first position with `B = I`: `P` empty, so `Omega_t`'s parameter part is
    `lambda1 (||w_t||^2 + sum_{s != t} ||w_s||^2)` and `dOmega/dw_t = 2 lambda1 w_t`."""
    return OmegaInputs(
        jnp.int32(task),
        flatten_tasks(agents.actor_params),
        jnp.eye(T),
        jnp.zeros(T, bool),
        jnp.ones(T, bool),
        jnp.asarray(lambdas, jnp.float32),
    )


@pytest.mark.parametrize("through_adam", [False, True])
def test_omega_on_a_coordinate_without_policy_gradient(through_adam):
    """SPEC section 6, decided: a first-layer weight of a constant-zero observation dimension
    gets no policy gradient; the decoupled step moves it by exactly `lr * kappa * lambda1 *
    2 w` per update (hand-computed), `omega_through_adam` by about `lr` (Adam's first step)."""
    cfg = CAMRLConfig(kappa=0.01, omega_through_adam=through_adam)
    _, agents, _ = setup()
    lam1, lr = 0.5, TINY_SAC.lr
    inputs = first_position_inputs(agents, 1, [1.0, lam1, 0.01, 0.01, 0.01, 0.0])
    sac_reg = make_sac(TINY_SAC, OBS, ACT, regulariser=make_regulariser(cfg))
    obs = jax.random.normal(jax.random.key(3), (T, 16, OBS)).at[..., 0].set(0.0)
    data = rb.Transition(obs, jnp.zeros((T, 16, ACT)), jnp.ones((T, 16)), obs, jnp.zeros((T, 16)))
    replay = rb.insert(rb.init_replay(T, 16, OBS, ACT), data)
    row0 = lambda s: np.asarray(s.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"][1, 0])
    before = row0(agents)
    after, _ = make_task_step(sac_reg, batch_size=8, num_updates=2)(
        agents, replay, inputs.task, jax.random.key(1), inputs
    )
    if through_adam:
        moved = np.abs(row0(after) - before)
        assert moved.max() > lr  # two steps of about lr each, whatever the penalty's size
    else:
        expected = before * (1.0 - lr * cfg.kappa * lam1 * 2.0) ** 2
        np.testing.assert_allclose(row0(after), expected, rtol=1e-6)
