"""PCGrad: hand-computed projections, a numpy loop reference, edge cases, chaining with Adam."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from camrl_jax.baselines.pcgrad import pcgrad, project_conflicting, task_orders

pytestmark = pytest.mark.pure

# Three tasks whose every row is projected twice and depends on the order (checked below).
THREE = np.array([[1.0, 0.0, 0.5, 0.0], [-1.0, 1.0, 0.0, 0.5], [0.2, -1.0, -1.0, 0.0]], np.float32)


def numpy_pcgrad(grads: np.ndarray, orders) -> tuple[np.ndarray, int]:
    """Yu et al. 2020, Algorithm 1, as a plain loop: projected gradients and projection count."""
    projected, count = [], 0
    for i, g in enumerate(grads.astype(np.float64)):
        g = g.copy()
        for j in orders[i]:
            dot = g @ grads[j]
            if dot < 0:
                g -= dot / (grads[j] @ grads[j]) * grads[j]
                count += 1
        projected.append(g)
    return np.array(projected), count


def test_conflicting_pair_is_projected_exactly():
    grads = jnp.array([[1.0, 0.0], [-1.0, 1.0]])
    orders = task_orders(jax.random.key(0), 2)
    np.testing.assert_array_equal(orders, [[1], [0]])
    # g1' = g1 - (-1 / 2) g2 = [0.5, 0.5];  g2' = g2 - (-1 / 1) g1 = [0, 1]
    np.testing.assert_array_equal(project_conflicting(grads, orders), [[0.5, 0.5], [0.0, 1.0]])
    tx = pcgrad()
    combined, _ = tx.update({"w": grads}, tx.init({"w": jnp.zeros(2)}))
    np.testing.assert_array_equal(combined["w"], [0.25, 0.75])


def test_non_conflicting_pair_is_unchanged():
    grads = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_array_equal(
        project_conflicting(grads, task_orders(jax.random.key(0), 2)), grads
    )
    tx = pcgrad()
    combined, _ = tx.update({"w": grads}, tx.init({"w": jnp.zeros(2)}))
    np.testing.assert_array_equal(combined["w"], [1.0, 0.5])


def test_task_orders_are_random_permutations_of_the_other_tasks():
    num_tasks = 5
    orders = np.asarray(task_orders(jax.random.key(0), num_tasks))
    assert orders.shape == (num_tasks, num_tasks - 1) and orders.dtype == np.int32
    for i, row in enumerate(orders):
        assert sorted(row) == [j for j in range(num_tasks) if j != i]
    draws = {tuple(np.asarray(task_orders(jax.random.key(k), num_tasks)).ravel()) for k in range(8)}
    assert len(draws) > 1


def test_three_tasks_match_the_numpy_loop():
    flat = jnp.asarray(THREE)
    for seed in range(4):
        orders = np.asarray(task_orders(jax.random.key(seed), 3))
        expected, count = numpy_pcgrad(THREE, orders)
        assert count > 0
        np.testing.assert_allclose(project_conflicting(flat, orders), expected, rtol=1e-5)
    # every row depends on the order, so the orders are really used
    forward, _ = numpy_pcgrad(THREE, [[1, 2], [0, 2], [0, 1]])
    backward, _ = numpy_pcgrad(THREE, [[2, 1], [2, 0], [1, 0]])
    assert np.all(np.abs(forward - backward).max(axis=1) > 0.1)


def test_each_step_draws_fresh_orders_from_the_state_key():
    tx = pcgrad(seed=3)
    state = tx.init({"w": jnp.zeros(4)})
    keys = []
    for _ in range(2):
        key = state.key
        combined, state = tx.update({"w": jnp.asarray(THREE)}, state)
        orders = np.asarray(task_orders(jax.random.split(key)[1], 3))
        np.testing.assert_allclose(
            combined["w"], numpy_pcgrad(THREE, orders)[0].mean(axis=0), rtol=1e-5
        )
        keys.append(jax.random.key_data(key))
    assert not np.array_equal(keys[0], keys[1])


def test_single_task_is_the_identity():
    grads = {"w": jnp.array([[1.0, -2.0, 3.0]]), "b": jnp.array([[0.5]])}
    tx = pcgrad()
    combined, _ = tx.update(grads, tx.init(jax.tree.map(lambda g: g[0], grads)))
    chex.assert_trees_all_equal(combined, jax.tree.map(lambda g: g[0], grads))


def test_zero_gradient_is_safe():
    grads = jnp.array([[0.0, 0.0], [-1.0, 1.0], [1.0, 0.0]])
    projected = project_conflicting(grads, task_orders(jax.random.key(0), 3))
    assert np.all(np.isfinite(projected))
    np.testing.assert_array_equal(projected[0], [0.0, 0.0])
    zeros = project_conflicting(jnp.zeros((3, 2)), task_orders(jax.random.key(0), 3))
    np.testing.assert_array_equal(zeros, np.zeros((3, 2)))
    grad_of_zero = jax.grad(lambda g: jnp.sum(project_conflicting(g, jnp.array([[1], [0]]))))
    assert np.all(np.isfinite(grad_of_zero(jnp.zeros((2, 2)))))


def test_dot_products_span_all_leaves():
    # leaf by leaf the tasks agree on `a` and conflict on `b`; together g1 . g2 = 1 - 3 = -2
    grads = {"a": jnp.array([[1.0], [1.0]]), "b": jnp.array([[1.0, 1.0], [-1.5, -1.5]])}
    g1, g2 = np.array([1.0, 1.0, 1.0]), np.array([1.0, -1.5, -1.5])
    expected = numpy_pcgrad(np.stack([g1, g2]), [[1], [0]])[0].mean(axis=0)
    tx = pcgrad()
    combined, _ = tx.update(grads, tx.init({"a": jnp.zeros(1), "b": jnp.zeros(2)}))
    np.testing.assert_allclose(combined["a"], expected[:1], rtol=1e-6)
    np.testing.assert_allclose(combined["b"], expected[1:], rtol=1e-6)


def test_sum_reduction_and_invalid_reduction():
    grads = {"w": jnp.array([[1.0, 0.0], [-1.0, 1.0]])}
    tx = pcgrad(reduction="sum")
    combined, _ = tx.update(grads, tx.init({"w": jnp.zeros(2)}))
    np.testing.assert_array_equal(combined["w"], [0.5, 1.5])
    with pytest.raises(ValueError, match="reduction"):
        pcgrad(reduction="max")


def test_chained_with_adam_is_adam_of_the_combined_gradient():
    params = {"w": jnp.ones((2, 2)), "b": jnp.zeros(2)}
    grads = {
        "w": jnp.stack([jnp.array([[1.0, 0.0], [0.0, 1.0]]), -jnp.ones((2, 2))]),
        "b": jnp.array([[1.0, -1.0], [0.5, 2.0]]),
    }
    chained = optax.chain(pcgrad(), optax.adam(1e-2))
    state = chained.init(params)
    updates, state = jax.jit(chained.update)(grads, state, params)
    surgery = pcgrad()
    combined, _ = surgery.update(grads, surgery.init(params))
    adam = optax.adam(1e-2)
    expected, _ = adam.update(combined, adam.init(params), params)
    chex.assert_trees_all_close(updates, expected, rtol=1e-6)
    chex.assert_trees_all_equal_shapes(updates, params)
