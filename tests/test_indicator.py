"""Mode indicator I_mul: hand-computed terms, ablation switches, NaN tasks, mode frequencies."""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camrl_jax.camrl import indicator as ind

pytestmark = pytest.mark.pure
INF = float("inf")

# 3 epochs x 3 tasks. Rows are epochs n = 0, 1, 2; columns are tasks.
LOSSES = np.array([[1.0, 0.0, 4.0], [2.0, 0.0, 2.0], [3.0, 3.0, 0.0]], np.float32)
RETURNS = np.array([[0.0, 1.0, 4.0], [0.0, 2.0, 2.0], [3.0, 3.0, 0.0]], np.float32)


@pytest.fixture
def terms_fn():
    """`indicator_terms` jitted with a, b, c static: op by op in a test's [eager] variant,
    compiled in its [jit] one."""
    return jax.jit(ind.indicator_terms, static_argnames=("a", "b", "c"))


def history(epochs: int) -> ind.IndicatorState:
    state = ind.init_indicator(3)
    for n in range(epochs):
        state = ind.update_indicator(state, LOSSES[n], RETURNS[n])
    return state


def terms_at(terms_fn, n, **abc):
    i_mul, terms = terms_fn(history(n + 1), n, LOSSES[n], RETURNS[n], **abc)
    return float(i_mul), np.array(terms, np.float64)


def test_first_epoch_has_no_normalised_signal(terms_fn):
    i_mul, (t1, t2, t3) = terms_at(terms_fn, 0)
    # one value per task -> every z = 0 -> L_nor = 0, all z equal (std_nor = 0)
    # term_i = exp(0) = 1, term_ii = exp(0) = 1, term_iii = 0 -> I_mul = 2/3
    np.testing.assert_allclose([t1, t2, t3], [1.0, 1.0, 0.0])
    np.testing.assert_allclose(i_mul, 2.0 / 3.0, rtol=1e-6)


def test_terms_match_a_hand_computed_history(terms_fn):
    # Epoch n = 2, histories per task (current value last, std ddof=0, z = dev / (std + 1e-5)):
    #   losses  t0 [1,2,3]: mean 2, std sqrt(2/3)=0.8165  -> z = +1 / 0.8165 = +1.22473
    #           t1 [0,0,3]: mean 1, std sqrt(2)  =1.4142  -> z = +2 / 1.4142 = +1.41420
    #           t2 [4,2,0]: mean 2, std sqrt(8/3)=1.6330  -> z = -2 / 1.6330 = -1.22474
    #   L_nor = (1.22473 + 1.41420 - 1.22474) / 3 = 0.471399
    #   term_i  = exp(-2 / 1000)       = 0.998002
    #   term_ii = exp(-0.471399 / 40)  = 0.988284
    #   returns t0 [0,0,3] -> +1.41420, t1 [1,2,3] -> +1.22473, t2 [4,2,0] -> -1.22474
    #   R_nor = 0.471399, deviations +0.94281, +0.75333, -1.69614, std_nor = 1.20184
    #   |dev| / std_nor = 0.784, 0.627, 1.411 -> with c = 1 only t2 is outside: term_iii = 1/3
    #   I_mul = (0.998002 + 0.988284 + 0.333333) / 3 = 0.773207
    i_mul, terms = terms_at(terms_fn, 2, c=1.0)
    np.testing.assert_allclose(terms, [0.998002, 0.988284, 1.0 / 3.0], rtol=1e-5)
    np.testing.assert_allclose(i_mul, 0.773207, rtol=1e-5)
    # c = 2 (default): 1.411 < 2, nothing outside (with T = 3 no z is > sqrt(2) stds away)
    i_mul, terms = terms_at(terms_fn, 2)
    np.testing.assert_allclose(terms, [0.998002, 0.988284, 0.0], rtol=1e-5)
    np.testing.assert_allclose(i_mul, (0.998002 + 0.988284) / 3, rtol=1e-5)


def test_second_epoch_two_tasks_outside(terms_fn):
    # Epoch n = 1. Returns t0 [0,0] -> z 0, t1 [1,2] -> +0.5/0.50001 = +0.99998,
    # t2 [4,2] -> -1/1.00001 = -0.99999. R_nor = -3.3e-6, std_nor = 0.81648,
    # |dev| / std_nor = 0.000004, 1.2247, 1.2247 -> with c = 1: term_iii = 2/3.
    # Losses t0 [1,2] -> +0.99998, t1 [0,0] -> 0, t2 [4,2] -> -0.99999: L_nor = -3.3e-6,
    # term_ii = exp(3.3e-6 / 40) = 1.0000001; term_i = exp(-1 / 1000) = 0.9990005.
    _, terms = terms_at(terms_fn, 1, c=1.0)
    np.testing.assert_allclose(terms, [0.9990005, 1.0, 2.0 / 3.0], rtol=1e-6)


@pytest.mark.parametrize(
    "abc, expected",
    [
        (dict(a=INF, c=1.0), [0.0, 0.988284, 1.0 / 3.0]),
        (dict(b=INF, c=1.0), [0.998002, 0.0, 1.0 / 3.0]),
        (dict(c=0.0), [0.998002, 0.988284, 0.0]),
        (dict(a=INF, b=INF, c=0.0), [0.0, 0.0, 0.0]),
    ],
)
def test_switched_off_terms_are_zero(terms_fn, abc, expected):
    i_mul, terms = terms_at(terms_fn, 2, **abc)
    np.testing.assert_allclose(terms, expected, rtol=1e-5)
    np.testing.assert_allclose(i_mul, sum(expected) / 3, rtol=1e-5)


def test_b_inf_with_zero_loss_signal_is_not_nan(terms_fn):
    # epoch 0: L_nor = 0 exactly, so a naive exp(-inf * 0) would be NaN
    i_mul, terms = terms_at(terms_fn, 0, b=INF)
    np.testing.assert_allclose(terms, [1.0, 0.0, 0.0])
    assert math.isfinite(i_mul)


def test_tasks_without_a_value_are_left_out(terms_fn):
    state = history(2)
    loss, ret = LOSSES[2].copy(), RETURNS[2].copy()
    loss[1] = np.nan  # task 1 diverged this epoch
    state = ind.update_indicator(state, loss, ret, where=jnp.array([True, True, False]))
    np.testing.assert_array_equal(state.loss.count, [3, 2, 2])
    np.testing.assert_array_equal(state.ret.count, [3, 3, 2])
    np.testing.assert_array_equal(state.loss_fresh, [True, False, False])
    _, (_, term_ii, term_iii) = terms_fn(state, 2, loss, ret, c=0.5)
    # only task 0 enters L_nor: z = +1.22473 -> term_ii = exp(-1.22473 / 40) = 0.969845
    np.testing.assert_allclose(term_ii, 0.969845, rtol=1e-5)
    # only tasks 0, 1 enter term_iii: z = +1.41420, +1.22473, each 1 std_nor from their mean,
    # so with c = 0.5 both are outside: 2 of 2 (task 2 is not in the denominator)
    np.testing.assert_allclose(term_iii, 1.0)


def test_equal_z_values_give_no_outliers(terms_fn):
    state = ind.init_indicator(4)
    for x in (1.0, 2.0, 3.0):
        state = ind.update_indicator(state, jnp.full(4, x), jnp.full(4, x))
    _, (_, _, term_iii) = terms_fn(state, 5, jnp.full(4, 3.0), jnp.full(4, 3.0), c=0.5)
    np.testing.assert_allclose(term_iii, 0.0)


@pytest.mark.parametrize("i_mul", [0.3, 0.773207, 1.2])
def test_curriculum_frequency_matches_i_mul(i_mul):
    draws = 20000
    u = np.random.default_rng(1234).uniform(size=draws).astype(np.float32)
    chosen = np.asarray(jax.jit(ind.choose_mode)(jnp.float32(i_mul), u))
    p = min(i_mul, 1.0)
    stderr = math.sqrt(p * (1 - p) / draws)
    assert abs(chosen.mean() - p) <= 4 * stderr + 1e-12, (chosen.mean(), p)
    assert bool(ind.choose_mode(jnp.float32(i_mul), jnp.float32(0.0))) is True
    assert bool(ind.choose_mode(jnp.float32(0.0), jnp.float32(0.0))) is False


@pytest.mark.jitted
def test_jitted_terms_do_not_retrace_across_epochs():
    chex.clear_trace_counter()
    counted = chex.assert_max_traces(ind.indicator_terms, n=1)
    terms = jax.jit(functools.partial(counted, a=1000.0, b=1 / 40, c=2.0))
    update = jax.jit(ind.update_indicator)
    rng = np.random.default_rng(0)
    with jax.disable_jit(False):  # the trace count only means something when jitting
        state = ind.init_indicator(3)
        for n in range(6):
            loss, ret = rng.normal(size=3), rng.normal(size=3)
            state = update(state, loss, ret)
            i_mul, _ = terms(state, jnp.int32(n), jnp.asarray(loss), jnp.asarray(ret))
            assert np.isfinite(i_mul)
