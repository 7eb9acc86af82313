"""Running statistics: Welford == numpy, masked updates, z-scores, Kendall weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camrl_jax.camrl import stats as st

pytestmark = pytest.mark.pure


@pytest.fixture
def maybe_jit():
    """`jax.jit`: compiled in a test's `[jit]` variant, op by op in its `[eager]` one."""
    return jax.jit


def record(values, masks, maybe_jit):
    """Feeds a sequence `[N, ...]` (with masks `[N, ...]`) through `update_stats`."""
    update = maybe_jit(st.update_stats)
    stats = st.init_stats(values.shape[1:])
    for x, m in zip(values, masks):
        stats = update(stats, jnp.asarray(x), jnp.asarray(m))
    return stats


def test_running_stats_equal_numpy_on_random_masked_sequences(maybe_jit):
    rng = np.random.default_rng(0)
    values = rng.normal(3.0, 2.0, size=(40, 5)).astype(np.float32)
    masks = rng.random((40, 5)) < 0.6
    masks[:, 3] = False  # never recorded
    masks[:, 4] = False
    masks[7, 4] = True  # recorded once
    stats = record(values, masks, maybe_jit)
    for k in range(5):
        seen = values[masks[:, k], k].astype(np.float64)
        assert stats.count[k] == len(seen)
        want_mean = seen.mean() if len(seen) else 0.0
        want_std = seen.std() if len(seen) >= 2 else 0.0  # ddof=0; 0 below two values
        np.testing.assert_allclose(stats.mean[k], want_mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(st.stats_std(stats)[k], want_std, rtol=1e-5, atol=1e-6)


def test_unmasked_update_matches_numpy_on_a_per_task_shape(maybe_jit):
    values = np.random.default_rng(1).uniform(-5, 5, size=(25, 2, 3)).astype(np.float32)
    stats = record(values, np.ones(values.shape, bool), maybe_jit)
    np.testing.assert_allclose(stats.mean, values.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.stats_std(stats), values.std(0), rtol=1e-5, atol=1e-6)


def test_masked_update_leaves_other_entries_bit_identical(maybe_jit):
    update = maybe_jit(st.update_stats)
    stats = update(st.init_stats((3,)), jnp.array([1.0, 2.0, 3.0]))
    stats = update(stats, jnp.array([4.0, 6.0, 5.0]))
    before = jax.device_get(stats)
    # NaN in an unselected entry must not leak into it
    after = update(stats, jnp.array([10.0, jnp.nan, -7.0]), jnp.array([True, False, False]))
    for new, old in zip(after, before):
        np.testing.assert_array_equal(new[1:], old[1:])
    np.testing.assert_array_equal(after.count, [3.0, 2.0, 2.0])
    np.testing.assert_allclose(after.mean[0], 5.0)  # (1 + 4 + 10) / 3
    # m2 of [1, 4, 10]: deviations -4, -1, 5 -> 16 + 1 + 25 = 42
    np.testing.assert_allclose(after.m2[0], 42.0, rtol=1e-6)


def test_zscore_is_zero_below_two_values_and_includes_the_current_value(maybe_jit):
    update, zscore = maybe_jit(st.update_stats), maybe_jit(st.zscore)
    stats = st.init_stats((2,))
    np.testing.assert_array_equal(zscore(stats, jnp.array([5.0, -5.0])), [0.0, 0.0])
    stats = update(stats, jnp.array([1.0, 7.0]))
    np.testing.assert_array_equal(zscore(stats, jnp.array([1.0, 7.0])), [0.0, 0.0])
    np.testing.assert_array_equal(st.stats_std(stats), [0.0, 0.0])
    stats = update(stats, jnp.array([2.0, 7.0]))
    stats = update(stats, jnp.array([3.0, 7.0]))
    # entry 0: history [1, 2, 3], mean 2, std sqrt(2/3) = 0.816497 -> z(3) = 1 / 0.816507
    # entry 1: history [7, 7, 7], std 0 -> z = 0 / 1e-5 = 0
    z = zscore(stats, jnp.array([3.0, 7.0]))
    np.testing.assert_allclose(z, [1.0 / (np.sqrt(2.0 / 3.0) + 1e-5), 0.0], rtol=1e-5)


def test_kendall_weights_follow_the_formulas(maybe_jit):
    update = maybe_jit(st.update_stats)
    stats = st.init_stats((3,))
    stats = update(stats, jnp.array([1.0, 0.0, 9.0]))
    stats = update(stats, jnp.array([3.0, 1.0, 0.0]), jnp.array([True, True, False]))
    stats = update(stats, jnp.array([0.0, 2.0, 0.0]), jnp.array([False, True, False]))
    lambdas = maybe_jit(st.kendall_weights)(stats)
    # term 0: records [1, 3]    -> sigma0^2 = 1     -> lambda0 = 1 / (2 * 1 + 0.01) = 0.497512
    # term 1: records [0, 1, 2] -> sigma1^2 = 2 / 3 -> lambda1 = 1 / (4 * 2/3 + 0.01) = 0.373599
    # term 2: one record [9]    -> fallback lambda2 = 0.01
    np.testing.assert_allclose(lambdas, [0.497512, 0.373599, 0.01], rtol=1e-5)
    # a custom eps: term 1 -> 1 / (8/3 + 0.1) = 0.361446
    lambdas = maybe_jit(st.kendall_weights)(stats, 0.1)
    np.testing.assert_allclose(lambdas[1], 0.361446, rtol=1e-5)


def test_kendall_weights_fallback_with_fewer_than_two_records(maybe_jit):
    weights = maybe_jit(st.kendall_weights)
    empty = st.init_stats((6,))
    np.testing.assert_allclose(weights(empty), [1.0] + [0.01] * 5)
    once = st.update_stats(empty, jnp.arange(6.0))
    np.testing.assert_allclose(weights(once), [1.0] + [0.01] * 5)
    # two equal records: sigma = 0 keeps the fallback (SPEC section 4), not 1 / eps = 100
    twice = st.update_stats(once, jnp.arange(6.0))
    np.testing.assert_allclose(weights(twice), [1.0] + [0.01] * 5)
    # only the term without spread falls back
    spread = st.update_stats(twice, jnp.arange(6.0).at[2].set(4.0))
    sigma2 = np.std([2.0, 2.0, 4.0])
    expected = [1.0, 0.01, 1 / (4 * sigma2**2 + 0.01), 0.01, 0.01, 0.01]
    np.testing.assert_allclose(weights(spread), expected, rtol=1e-5)


def test_mismatched_shapes_are_rejected():
    with pytest.raises(AssertionError):
        st.update_stats(st.init_stats((3,)), jnp.zeros(4))
