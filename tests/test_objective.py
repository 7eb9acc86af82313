"""J's terms on a hand-computed 3-task example, selection, and the gradient of Omega_t."""

from __future__ import annotations

import math

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from camrl_jax.camrl.objective import (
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

pytestmark = pytest.mark.pure
NAN = float("nan")


def example_inputs(lambdas=(1.0, 1.0, 1.0, 1.0, 1.0, 1.0), transfer=None, untrained=(1, 1, 0)):
    """3 tasks; P = {2}, U = {0, 1}; w0 = [1, 0], w1 = [0, 1], w2 = [1, 1]; B = I, B_21 = 0.5."""
    weights = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    if transfer is None:
        transfer = jnp.eye(3).at[2, 1].set(0.5)
    untrained = jnp.array(untrained, bool)
    return position_inputs(
        weights=weights,
        transfer=transfer,
        trained=~untrained,
        untrained=untrained,
        policy_loss=jnp.array([-2.0, -1.0, -3.0]),
        performance=jnp.array([[NAN, 10.0, 5.0], [NAN, NAN, NAN], [NAN, NAN, NAN]]),
        similarity=jnp.array([[1.0, 0.0, 0.0], [0.2, 1.0, 0.0], [0.9, 0.0, 1.0]]),
        prior=jnp.array([5.0, 1.0, 9.0]),
        lambdas=jnp.asarray(lambdas),
    )


def test_each_term_on_a_hand_computed_example():
    b = jnp.array([0.7, 0.02, 0.03])  # b_0 is the fixed diagonal: ignored inside J
    terms = objective_terms(jnp.int32(0), b, example_inputs(), ObjectiveConfig(0.01, 0.01, 200.0))
    # term0 = (1 + 0.01 (0.02 + 0.03)) (-2) - 0.01 (0.02 (-1) + 0.03 (-3)) = -2.001 + 0.0011
    # term1: U - {0} = {1}; C_1 = B_21 w_2 = [0.5, 0.5];
    #        ||w_1 - C_1 - b_1 w_0||^2 = ||[-0.52, 0.5]||^2 = 0.2704 + 0.25
    # soft ranks over {1, 2} at d = 200: y_1 = 1 + sigma(0.01) = 1.5 + 0.5 tanh(2) = 1.9820138,
    #                                    y_2 = 1 + sigma(-0.01) = 1.5 - 0.5 tanh(2) = 1.0179862
    # term2: p_01 = 10 > p_02 = 5 -> ranks [1, 2]: (1 - y_1)^2 + (2 - y_2)^2 = 2 * 0.9820138^2
    # term3: L_1 = -1 > L_2 = -3 -> ranks [1, 2]: the same as term2
    # term4: sim(2, 0) = 0.9 > sim(1, 0) = 0.2 -> ranks [2, 1]: 2 * 0.0179862^2
    # term5: prior 9 (task 2) harder than 1 (task 1) -> ranks [2, 1]: the same as term4
    half_tanh = 0.5 * math.tanh(2.0)
    expected = [
        -2.001 + 0.0011,
        0.2704 + 0.25,
        2 * (0.5 + half_tanh) ** 2,
        2 * (0.5 + half_tanh) ** 2,
        2 * (0.5 - half_tanh) ** 2,
        2 * (0.5 - half_tanh) ** 2,
    ]
    np.testing.assert_allclose(terms, expected, rtol=1e-4, atol=1e-6)


def test_objective_is_the_lambda_weighted_sum():
    lambdas = (1.0, 2.0, 0.5, 0.0, 3.0, 0.25)
    inp, cfg = example_inputs(lambdas), ObjectiveConfig()
    b = jnp.array([0.0, 0.01, 0.04])
    terms = objective_terms(jnp.int32(0), b, inp, cfg)
    np.testing.assert_allclose(
        objective(jnp.int32(0), b, inp, cfg), jnp.dot(jnp.array(lambdas), terms), rtol=1e-6
    )


def test_term2_is_zero_with_fewer_than_two_measurements():
    inp = example_inputs()
    inp = inp._replace(performance=inp.performance.at[0, 2].set(NAN))
    terms = objective_terms(jnp.int32(0), jnp.array([0.0, 0.02, 0.03]), inp, ObjectiveConfig())
    assert float(terms[2]) == 0.0


def test_selection_takes_the_argmin_and_ties_go_to_the_lowest_index():
    only_loss = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    inp = example_inputs(only_loss, transfer=jnp.eye(3), untrained=(1, 1, 1))
    inp = inp._replace(policy_loss=jnp.array([0.5, -1.0, -1.0]))  # J_t = L_t with b_t = 0
    task, values = select_task(inp, ObjectiveConfig())
    np.testing.assert_allclose(values, [0.5, -1.0, -1.0])
    assert int(task) == 1
    inp = inp._replace(untrained=jnp.array([True, False, True]))
    task, values = select_task(inp, ObjectiveConfig())
    assert int(task) == 2 and values[1] == jnp.inf


def omega(w_t, policy_loss, inp: OmegaInputs, mu1: float):
    """`Omega_t(w_t)` of SPEC section 6 (Eq. 3 plus Eq. 15's basis term) from the two parts the
    training uses apart: the weight of `L(w_t)` that goes through Adam, and the penalty."""
    return omega_loss_scale(inp, mu1) * policy_loss + omega_penalty(w_t, inp)


def omega_inputs(task=1):
    weights = jax.random.normal(jax.random.key(0), (3, 4))
    transfer = jnp.eye(3).at[0, 1].set(0.03).at[1, 2].set(0.02).at[0, 2].set(0.01)
    trained = jnp.array([True, False, False])  # P = {0}; task 1 trains; U - {1} = {2}
    return OmegaInputs(
        jnp.int32(task), weights, transfer, trained, ~trained, jnp.array([1.3, 0.7, 0, 0, 0, 0])
    )


def test_omega_matches_its_formula():
    inp = omega_inputs()
    w, loss = jnp.array([0.1, -0.2, 0.3, 0.4]), jnp.float32(-1.5)
    W, B = inp.weights, inp.transfer
    pull = jnp.sum((w - B[0, 1] * W[0]) ** 2)  # Eq. 3: P = {0}
    basis = jnp.sum((W[2] - B[0, 2] * W[0] - B[1, 2] * w) ** 2)  # Eq. 15, s = 2
    expected = 1.3 * (1 + 0.01 * 0.02) * loss + 0.7 * (pull + basis)
    np.testing.assert_allclose(omega(w, loss, inp, mu1=0.01), expected, rtol=1e-5)


def test_regularised_gradient_is_grad_l_plus_kappa_grad_omega_and_only_w_t_moves():
    inp, kappa, mu1 = omega_inputs(), 0.01, 0.01
    target = jnp.array([0.5, 0.1, -0.3, 0.2])
    policy_loss = lambda w: jnp.sum((w - target) ** 2) - 1.0
    total = lambda w: policy_loss(w) + kappa * omega(w, policy_loss(w), inp, mu1)
    w = jnp.array([0.1, -0.2, 0.3, 0.4])
    grad = jax.grad(total)(w)
    eps = 1e-2  # float32 central differences of Omega (a quadratic: exact up to rounding)
    om = lambda v: omega(v, policy_loss(v), inp, mu1)
    fd_omega = jnp.array([(om(w + eps * e) - om(w - eps * e)) / (2 * eps) for e in jnp.eye(4)])
    np.testing.assert_allclose(
        grad, jax.grad(policy_loss)(w) + kappa * fd_omega, rtol=1e-3, atol=1e-4
    )

    def of_all(weights):  # Omega with the stacked weights as the argument
        return omega(weights[1], policy_loss(weights[1]), inp._replace(weights=weights), mu1)

    grads = jax.grad(of_all)(inp.weights)
    np.testing.assert_array_equal(grads[0], 0.0)
    np.testing.assert_array_equal(grads[2], 0.0)
    assert float(jnp.abs(grads[1]).sum()) > 0


def test_first_position_pull_term_is_plain_weight_decay():
    inp = omega_inputs()._replace(trained=jnp.zeros(3, bool), untrained=jnp.ones(3, bool))
    inp = inp._replace(lambdas=jnp.array([0.0, 1.0, 0, 0, 0, 0]))
    w = jnp.array([0.1, -0.2, 0.3, 0.4])
    W, B = inp.weights, inp.transfer
    basis = jnp.sum((W[0] - B[1, 0] * w) ** 2) + jnp.sum((W[2] - B[1, 2] * w) ** 2)
    np.testing.assert_allclose(omega(w, 0.0, inp, 0.01), jnp.sum(w**2) + basis, rtol=1e-5)


def tiny_policy(params, obs):
    """A two-layer network `tanh(obs @ w1) @ w2`: `[B, 2] -> [B, 2]`."""
    return jnp.tanh(obs @ params["w1"]) @ params["w2"]


def policy_space_example(trained):
    """3 tasks' tiny networks (stacked, flattened into `weights`), task 1 training with live
    parameters that moved from its row, and a batch of 4 states for each task."""
    rng = np.random.default_rng(5)
    draw = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    stacked = {"w1": draw(3, 2, 3), "w2": draw(3, 3, 2)}
    live = {"w1": stacked["w1"][1] + 0.1, "w2": stacked["w2"][1] - 0.2}
    weights = jax.vmap(lambda p: jax.flatten_util.ravel_pytree(p)[0])(stacked)
    transfer = jnp.eye(3).at[0, 1].set(0.03).at[1, 2].set(0.02).at[0, 2].set(0.01)
    trained = jnp.asarray(trained, bool)
    inp = OmegaInputs(
        jnp.int32(1), weights, transfer, trained, ~trained, jnp.array([1.3, 0.7, 0, 0, 0, 0])
    )
    obs, states = draw(4, 2), draw(3, 4, 2)
    return inp._replace(states=states), stacked, live, obs


def test_the_function_space_pull_and_basis_term_match_their_formula():
    """`transfer_space=policy` (SPEC section 6), hand-computed with numpy, task by task."""
    inp, stacked, live, obs = policy_space_example(trained=(1, 0, 0))  # P = {0}, U = {1, 2}
    m = lambda p, x: np.tanh(np.asarray(x) @ np.asarray(p["w1"])) @ np.asarray(p["w2"])
    task = lambda j: {k: v[j] for k, v in stacked.items()}
    B, X = np.asarray(inp.transfer), np.asarray(inp.states)
    sq = lambda r: np.mean(np.sum(r**2, axis=-1))
    pull = sq(m(live, obs) - B[0, 1] * m(task(0), obs))  # Eq. 3 on task 1's states
    basis = sq(m(task(2), X[2]) - B[0, 2] * m(task(0), X[2]) - B[1, 2] * m(live, X[2]))
    value = omega_policy_penalty(live, inp, obs, tiny_policy)
    np.testing.assert_allclose(value, 0.7 * (pull + basis), rtol=1e-5)
    # only the training task's network receives gradient
    of_weights = lambda w: omega_policy_penalty(live, inp._replace(weights=w), obs, tiny_policy)
    np.testing.assert_array_equal(jax.grad(of_weights)(inp.weights), 0.0)
    assert float(jnp.abs(jax.grad(omega_policy_penalty)(live, inp, obs, tiny_policy)["w1"]).sum())

    # the first position (P empty): no pull, and the basis term targets the others' own actions
    inp, stacked, live, obs = policy_space_example(trained=(0, 0, 0))
    basis = sum(sq(m(task(s), X[s]) - B[1, s] * m(live, X[s])) for s in (0, 2))
    value = omega_policy_penalty(live, inp, obs, tiny_policy)
    np.testing.assert_allclose(value, 0.7 * basis, rtol=1e-5)
