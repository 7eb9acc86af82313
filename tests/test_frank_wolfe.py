"""Frank–Wolfe on the nonnegative l1-ball (Eq. 6): LMO, feasibility, O(1/k) rate, gaps, oracle."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from camrl_jax.camrl import frank_wolfe, frank_wolfe_trace, l1_ball_lmo

pytestmark = pytest.mark.pure

RADIUS = 0.05


def jit_enabled() -> bool:
    return not jax.config.jax_disable_jit


def quadratic(b, a, y):
    """f(b) = 0.5 (b - y)^T A (b - y)."""
    d = b - y
    return 0.5 * jnp.dot(d, a @ d)


def random_problem(seed, n):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(n, n))
    a = m @ m.T + 0.1 * np.eye(n)
    y = rng.normal(size=n) * 0.05  # optimum usually on a face of C
    b0 = rng.dirichlet(np.ones(n)) * 0.5 * RADIUS  # feasible warm start
    return a.astype(np.float32), y.astype(np.float32), b0.astype(np.float32)


def project(z, radius=RADIUS):
    """Exact Euclidean projection onto C = {b >= 0, sum(b) <= radius} (numpy, float64)."""
    z = np.maximum(z, 0.0)
    if z.sum() <= radius:
        return z
    u = np.sort(z)[::-1]
    cssv = np.cumsum(u) - radius
    k = np.flatnonzero(u - cssv / np.arange(1, len(u) + 1) > 0)[-1]
    return np.maximum(z - cssv[k] / (k + 1), 0.0)


def f_star(a, y, iters=5000):
    """min_C f by projected gradient descent with step 1/L (linear rate: A is positive definite)."""
    a, y = a.astype(np.float64), y.astype(np.float64)
    step = 1.0 / np.linalg.eigvalsh(a).max()
    b = np.zeros_like(y)
    for _ in range(iters):
        b = project(b - step * a @ (b - y))
    return 0.5 * (b - y) @ a @ (b - y)


# --- the linear minimisation oracle ----------------------------------------------------------


def test_lmo_picks_most_negative_coordinate():
    s = l1_ball_lmo(jnp.array([0.5, -1.0, -3.0, 2.0]), 0.05)
    np.testing.assert_array_equal(s, np.array([0.0, 0.0, 0.05, 0.0], np.float32))


def test_lmo_nonnegative_gradient_gives_zero():
    s = l1_ball_lmo(jnp.array([0.5, 1.0, 0.0, 2.0]), 0.05)  # min is 0: not < 0
    np.testing.assert_array_equal(s, np.zeros(4))
    assert s.dtype == jnp.float32


def test_lmo_ties_go_to_lowest_index():
    s = l1_ball_lmo(jnp.array([1.0, -2.0, 0.0, -2.0]), 0.1)
    np.testing.assert_array_equal(s, np.array([0.0, 0.1, 0.0, 0.0], np.float32))


def test_lmo_respects_mask():
    grad = jnp.array([-5.0, -1.0, 2.0, -3.0])
    s = l1_ball_lmo(grad, 0.05, jnp.array([False, True, True, True]))
    np.testing.assert_array_equal(s, np.array([0.0, 0.0, 0.0, 0.05], np.float32))
    only_positive = jnp.array([False, False, True, False])
    np.testing.assert_array_equal(l1_ball_lmo(grad, 0.05, only_positive), np.zeros(4))
    np.testing.assert_array_equal(l1_ball_lmo(grad, 0.05, jnp.zeros(4, bool)), np.zeros(4))


# --- Frank–Wolfe ---------------------------------------------------------------------------------


def test_fw_linear_objective_by_hand():
    c = jnp.array([1.0, -2.0, -3.0])
    b0 = jnp.array([0.01, 0.02, 0.0])
    b, gaps, values = frank_wolfe_trace(functools.partial(jnp.dot, c), b0, RADIUS, iters=3)
    # s = 0.05 e_2 at every step; gamma_0 = 1 jumps there and the iterate never moves again.
    # gap_0 = <c, b0 - s> = 0.01 - 0.04 + 0.15 = 0.12; f(b0) = 0.01 - 0.04 = -0.03.
    np.testing.assert_allclose(b, [0.0, 0.0, 0.05], atol=1e-8)
    np.testing.assert_allclose(gaps, [0.12, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(values, [-0.03, -0.15, -0.15], atol=1e-7)


def test_fw_warm_step_rule_keeps_a_third_of_the_warm_start_by_hand():
    """`camrl.fw_step=warm`, `gamma_k = 2 / (k + 3)`: on the linear objective above
    `b_1 = b_0 / 3 + (2/3) s`, `b_2 = b_1 / 2 + s / 2`; an unknown rule is refused."""
    c, b0 = jnp.array([1.0, -2.0, -3.0]), jnp.array([0.01, 0.02, 0.0])
    s = jnp.array([0.0, 0.0, RADIUS])
    b, _, values = frank_wolfe_trace(functools.partial(jnp.dot, c), b0, RADIUS, 2, None, "warm")
    b1 = b0 / 3 + 2 * s / 3
    np.testing.assert_allclose(b, b1 / 2 + s / 2, atol=1e-8)
    np.testing.assert_allclose(values, [float(c @ b0), float(c @ b1)], atol=1e-7)
    with pytest.raises(ValueError, match="unknown Frank-Wolfe step rule 'x'; valid choices"):
        frank_wolfe_trace(functools.partial(jnp.dot, c), b0, RADIUS, 2, None, "x")


@pytest.mark.parametrize("seed, n", [(0, 5), (1, 6), (2, 8)])
def test_fw_quadratic_feasible_rate_and_gap(seed, n):
    a, y, b0 = random_problem(seed, n)
    f = functools.partial(quadratic, a=jnp.asarray(a), y=jnp.asarray(y))
    iters = 40
    b, gaps, values = frank_wolfe_trace(f, jnp.asarray(b0), RADIUS, iters)
    fstar = f_star(a, y)
    errors = np.asarray(values, np.float64) - fstar  # errors[k] = f(b_k) - f*
    # (a) every iterate in C (b_iters from the trace, earlier ones from shorter runs).
    iterates = [np.asarray(b)] + [np.asarray(frank_wolfe(f, b0, RADIUS, k)[0]) for k in (1, 2, 7)]
    for it in iterates:
        assert it.min() >= -1e-7 and it.sum() <= RADIUS + 1e-6
    # (b) the classical rate f(b_k) - f* <= 2 L diam^2 / (k + 2), diam^2 = 2 r^2, for k >= 1.
    lipschitz = np.linalg.eigvalsh(a.astype(np.float64)).max()
    k = np.arange(1, iters)
    assert np.all(errors[1:] <= 2 * lipschitz * 2 * RADIUS**2 / (k + 2) + 1e-7)
    # (c) the gap certifies the primal error at the same iterate.
    assert np.all(np.asarray(gaps) >= errors - 1e-6)
    assert errors[-1] < errors[1] and errors.min() >= -1e-6


def test_fw_warm_start_only_through_first_gradient():
    a, y, _ = random_problem(3, 5)
    f = functools.partial(quadratic, a=jnp.asarray(a), y=jnp.asarray(y))
    b_from_zero, _ = frank_wolfe(f, jnp.zeros(5), RADIUS, 10)
    s0 = l1_ball_lmo(jax.grad(f)(jnp.zeros(5)), RADIUS)
    b_from_s0, _ = frank_wolfe(f, s0, RADIUS, 10)  # same s_0 -> same b_1 = s_0 -> same path
    np.testing.assert_allclose(b_from_zero, b_from_s0, atol=1e-8)


def test_fw_mask_solves_the_reduced_problem():
    a, y, b0 = random_problem(4, 6)
    mask = np.array([True, False, True, True, False, True])
    f = functools.partial(quadratic, a=jnp.asarray(a), y=jnp.asarray(y))
    b, gaps = frank_wolfe(f, jnp.asarray(b0), RADIUS, 25, jnp.asarray(mask))
    assert np.all(np.asarray(b)[~mask] == 0.0)  # set to 0 (b0 was not) and kept there

    def f_reduced(c):
        return f(jnp.zeros(6).at[np.flatnonzero(mask)].set(c))

    b_reduced, gaps_reduced = frank_wolfe(f_reduced, jnp.asarray(b0[mask]), RADIUS, 25)
    np.testing.assert_allclose(np.asarray(b)[mask], b_reduced, atol=1e-7)
    np.testing.assert_allclose(gaps, gaps_reduced, atol=1e-7)


def squared_distance(b, y):
    return jnp.sum((b - y) ** 2)


def test_fw_converges_to_euclidean_projection():
    """[jit]: 2000 iterations (the acceptance criterion) reach optax's projection to 1e-4.
    [eager]: op by op, 100 iterations (about 20 ms each here) reach it to 1e-3."""
    ys = jnp.array(
        [
            [0.01, 0.005, 0.02, 0.003],  # inside C: the projection is y itself
            [0.04, 0.03, 0.02, 0.01],  # outside the ball
            [0.06, -0.02, 0.01, -0.05],  # negative entries
        ]
    )
    # measured: distance 4.4e-4 and last gap 4.3e-5 after 100 iterations, 3.5e-5 and 2.3e-6
    # after 2000
    iters = 2000 if jit_enabled() else 100

    def solve(y):  # one vmapped solve for the three cases
        return frank_wolfe(functools.partial(squared_distance, y=y), jnp.zeros(4), RADIUS, iters)

    b, gaps = jax.vmap(solve)(ys)
    expected = jax.vmap(lambda y: optax.projections.projection_l1_ball(jnp.maximum(y, 0), RADIUS))(
        ys
    )
    np.testing.assert_allclose(expected, np.stack([project(y) for y in np.asarray(ys)]), atol=1e-7)
    np.testing.assert_allclose(b, expected, atol=1e-3)
    if jit_enabled():
        np.testing.assert_allclose(b, expected, atol=1e-4)
        assert np.all(np.asarray(gaps)[:, -1] < 2e-5)
    else:
        assert np.all(np.asarray(gaps)[:, -1] < 1e-4)


def test_fw_inside_outer_jit_traces_once():
    traces = []

    @jax.jit
    def outer(a, y, b0, radius):
        traces.append(None)  # runs once per trace (every call when jit is disabled)
        f = functools.partial(quadratic, a=a, y=y)
        return frank_wolfe(f, b0, radius, 10)

    results = []
    for seed, radius in [(5, 0.05), (6, 0.03), (7, 0.1)]:
        a, y, b0 = random_problem(seed, 5)
        b, gaps = outer(a, y, b0 * radius / RADIUS, jnp.float32(radius))
        assert np.asarray(b).min() >= 0 and np.asarray(b).sum() <= radius + 1e-6
        results.append((np.asarray(b), np.asarray(gaps)))
    assert len(traces) == (1 if jit_enabled() else 3)
    # Different data gave different solutions: nothing was baked in at trace time.
    assert not np.allclose(results[0][0], results[1][0])


def test_fw_top_level_retrace_only_on_static_change():
    calls = []

    def f(b):
        calls.append(None)  # Python body runs per trace (per step when jit is disabled)
        return jnp.sum((b - jnp.array([0.02, 0.01, -0.01])) ** 2)

    b1, _ = frank_wolfe(f, jnp.zeros(3), 0.05, 5)
    traced = len(calls)
    b2, _ = frank_wolfe(f, jnp.array([0.01, 0.0, 0.0]), 0.02, 5)  # new values, same shapes
    if jit_enabled():
        assert len(calls) == traced
    assert np.asarray(b2).sum() <= 0.02 + 1e-7 and not np.allclose(b1, b2)
