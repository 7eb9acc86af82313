"""Soft rank (the tanh ranking of Eq. 15) and hard rank against numpy references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camrl_jax.camrl import hard_rank, sigma_d, soft_rank

pytestmark = pytest.mark.pure


def rank_reference(values, mask=None):
    """Descending rank by double argsort within the valid set, ties averaged; 0 outside."""
    values = np.asarray(values, np.float64)
    valid = np.ones(values.shape, bool) if mask is None else np.asarray(mask, bool)
    valid = valid & ~np.isnan(values)
    out = np.zeros(values.shape)
    idx = np.flatnonzero(valid)
    v = values[idx]
    order_rank = np.empty(len(v))
    order_rank[np.argsort(-v, kind="stable")] = np.arange(1, len(v) + 1)
    for value in np.unique(v):  # tied entries share the mean of their positions
        tied = v == value
        order_rank[tied] = order_rank[tied].mean()
    out[idx] = order_rank
    return out


def test_sigma_d_values():
    np.testing.assert_allclose(sigma_d(jnp.array([-1.0, 0.0, 1.0]), 0.0), [0.5, 0.5, 0.5])
    np.testing.assert_allclose(sigma_d(jnp.array([-1.0, 0.0, 1.0]), 1e4), [0.0, 0.5, 1.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_soft_rank_large_d_is_exact_rank(seed):
    values = np.random.default_rng(seed).permutation(7) * 0.1 + 0.05  # distinct, spaced 0.1
    expected = rank_reference(values)
    np.testing.assert_allclose(soft_rank(jnp.asarray(values), 1e4), expected, atol=1e-5)
    assert expected[np.argmax(values)] == 1.0


def test_soft_rank_tie_gives_half_steps():
    np.testing.assert_allclose(soft_rank(jnp.array([0.3, 0.3, 0.1]), 1e4), [1.5, 1.5, 3.0])


def test_soft_rank_mask_excludes_entries():
    values = jnp.array([0.9, 0.5, 0.7, 0.1, jnp.nan])
    mask = jnp.array([False, True, True, True, False])
    # Among {0.5, 0.7, 0.1} only: 0.7 -> 1, 0.5 -> 2, 0.1 -> 3; excluded (also the NaN) -> 0.
    np.testing.assert_allclose(soft_rank(values, 1e4, mask), [0.0, 2.0, 1.0, 3.0, 0.0])


def test_soft_rank_d_zero_is_constant():
    values = jnp.array([0.4, -1.0, 2.0, 0.0, 3.0])
    mask = jnp.array([True, True, False, True, True])  # q = 4
    np.testing.assert_allclose(soft_rank(values, 0.0), np.full(5, 1 + 4 / 2))
    np.testing.assert_allclose(soft_rank(values, 0.0, mask), [2.5, 2.5, 0.0, 2.5, 2.5])


def test_soft_rank_intermediate_d_matches_formula():
    values, d = np.array([0.02, 0.01, 0.04]), 50.0
    sig = lambda x: 0.5 * np.tanh(d * x) + 0.5
    expected = [1 + sum(sig(values[s] - values[j]) for s in range(3) if s != j) for j in range(3)]
    np.testing.assert_allclose(soft_rank(jnp.asarray(values), d), expected, rtol=1e-6)


@pytest.mark.parametrize(
    "d, mask",
    [
        (200.0, None),
        (0.0, None),
        (200.0, [True, False, True, True, False]),
        (200.0, [False] * 5),
        (1e6, [True, False, True, True, False]),
    ],
)
def test_soft_rank_gradients_are_finite(d, mask):
    values = jnp.array([0.01, jnp.inf, 0.01, 0.03, jnp.nan])  # ties, and bad values...
    if mask is None:  # ...that are only allowed where masked out
        values = jnp.array([0.01, 0.02, 0.01, 0.03, 0.0])
    mask = None if mask is None else jnp.array(mask)
    target = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0])
    loss = lambda b: jnp.sum((target - soft_rank(b, d, mask)) ** 2)
    grad = jax.grad(loss)(values)
    assert np.all(np.isfinite(grad))
    if mask is not None:
        assert np.all(np.asarray(grad)[~np.asarray(mask)] == 0.0)
    if d == 0.0:
        assert np.all(np.asarray(grad) == 0.0)


def test_soft_rank_gradient_pushes_toward_target():
    # Target says entry 0 should rank first: increasing b_0 must lower the loss.
    b, target = jnp.array([0.01, 0.02, 0.03]), jnp.array([1.0, 2.0, 3.0])
    grad = jax.grad(lambda x: jnp.sum((target - soft_rank(x, 200.0)) ** 2))(b)
    assert grad[0] < 0 and grad[2] > 0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_hard_rank_matches_reference(seed):
    rng = np.random.default_rng(seed)
    values = rng.integers(0, 4, size=9).astype(np.float32)  # many ties
    values[rng.random(9) < 0.3] = np.nan
    mask = rng.random(9) < 0.8
    np.testing.assert_array_equal(hard_rank(jnp.asarray(values)), rank_reference(values))
    np.testing.assert_array_equal(
        hard_rank(jnp.asarray(values), jnp.asarray(mask)), rank_reference(values, mask)
    )


def test_hard_rank_edge_cases():
    np.testing.assert_array_equal(hard_rank(jnp.array([0.3, 0.3, 0.1])), [1.5, 1.5, 3.0])
    np.testing.assert_array_equal(hard_rank(jnp.full(3, jnp.nan)), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(hard_rank(jnp.array([2, 5, 5])), [3.0, 1.5, 1.5])


def test_hard_rank_is_soft_rank_limit():
    values = jnp.array([0.5, -0.2, 0.9, 0.0, 0.3, jnp.nan])
    mask = jnp.array([True, True, False, True, True, True])
    in_set = mask & ~jnp.isnan(values)
    np.testing.assert_allclose(hard_rank(values, mask), soft_rank(values, 1e5, in_set), atol=1e-5)


def test_ranks_vmap_over_rows():
    rng = np.random.default_rng(4)
    values = jnp.asarray(rng.normal(size=(4, 6)), jnp.float32)
    masks = jnp.asarray(rng.random((4, 6)) < 0.7)
    soft = jax.vmap(soft_rank, in_axes=(0, None, 0))(values, 1e5, masks)
    hard = jax.vmap(hard_rank)(values, masks)
    for row in range(4):
        expected = rank_reference(values[row], masks[row])
        np.testing.assert_allclose(soft[row], expected, atol=1e-4)
        np.testing.assert_array_equal(hard[row], expected)


def test_ranks_under_jit_with_traced_d():
    values = jnp.array([0.2, 0.1, 0.3])
    soft = jax.jit(soft_rank)(values, jnp.float32(1e4))
    np.testing.assert_allclose(soft, [2.0, 3.0, 1.0], atol=1e-5)
    np.testing.assert_array_equal(jax.jit(hard_rank)(values, None), [2.0, 3.0, 1.0])
