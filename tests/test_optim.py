"""The optimiser step and the scan of updates against the same steps written out by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from camrl_jax.optim import gradient_step, opt_step, sampled_update, scan_updates

pytestmark = pytest.mark.pure
PARAMS = {"w": jnp.array([1.0, -2.0, 0.5]), "b": jnp.array(0.25)}
X = jnp.array([[1.0, 0.0, 2.0], [0.5, -1.0, 1.0]])  # [2, 3]
TX = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.1))


def loss(params, x):
    """`mean((x w + b)^2)` and the predictions `[2]`."""
    pred = x @ params["w"] + params["b"]
    return jnp.mean(pred**2), pred


def assert_trees_equal(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)


def test_gradient_step_is_value_and_grad_then_one_optax_step():
    opt_state = TX.init(PARAMS)
    params, new_state, (value, pred) = gradient_step(TX, loss, PARAMS, opt_state, X, has_aux=True)
    (want_value, want_pred), grads = jax.value_and_grad(loss, has_aux=True)(PARAMS, X)
    updates, want_state = TX.update(grads, opt_state, PARAMS)
    assert_trees_equal((params, new_state), (optax.apply_updates(PARAMS, updates), want_state))
    assert_trees_equal((value, pred), (want_value, want_pred))
    # Adam's first step moves every coordinate by the learning rate (its sign the gradient's).
    moved = jax.tree.map(lambda a, b, g: (a - b) * jnp.sign(g), PARAMS, params, grads)
    jax.tree.map(lambda m: np.testing.assert_allclose(m, 0.1, rtol=1e-5), moved)
    scalar_params, _, scalar_value = gradient_step(TX, lambda p: loss(p, X)[0], PARAMS, opt_state)
    assert_trees_equal((scalar_params, scalar_value), (params, value))
    assert_trees_equal(opt_step(TX, PARAMS, opt_state, grads), (params, new_state))


def test_scan_updates_equals_a_loop_of_split_sample_update():
    """Two updates of a counter state: each samples a uniform `[T]` from `k_sample` and adds it,
    recording 8 bits of the update key; metrics are the means over the G = 2 steps."""
    sample = lambda k, scale: scale * jax.random.uniform(k, (3,))

    def update(state, batch, k):
        return state + batch, {"batch": batch, "bits": jax.random.bits(k, dtype=jnp.uint8)}

    one_step = sampled_update(sample, update)
    key, state = jax.random.key(7), jnp.zeros(3)
    got, metrics = scan_updates(lambda s, k: one_step(s, k, 2.0), state, key, num_updates=2)
    want, records = state, []
    for k in jax.random.split(key, 2):
        k_sample, k_update = jax.random.split(k)
        want, record = update(want, sample(k_sample, 2.0), k_update)
        records.append(record)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    mean = jax.tree.map(lambda *m: np.mean(np.stack(m), axis=0), *records)
    np.testing.assert_allclose(metrics["batch"], mean["batch"], rtol=1e-6)
    np.testing.assert_array_equal(metrics["bits"], mean["bits"])  # the same update keys
    assert metrics["batch"].shape == (3,)
    # key_shape=(T,): one key per step and task, vmapped.
    per_task = jax.vmap(lambda s, k: one_step(s, k, 1.0))
    got, metrics = scan_updates(per_task, jnp.zeros((2, 3)), key, 2, key_shape=(2,))
    keys = jax.random.split(key, (2, 2))
    want = sum(jax.vmap(lambda k: sample(jax.random.split(k)[0], 1.0))(keys[g]) for g in range(2))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert metrics["bits"].shape == (2,)
