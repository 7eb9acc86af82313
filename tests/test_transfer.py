"""Transfer-matrix helpers: similarities against loops, adding a task."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camrl_jax import replay as rb
from camrl_jax.camrl.curriculum import add_task, init_camrl_state
from camrl_jax.camrl.transfer import (
    add_task_to_performance,
    add_task_to_stack,
    add_task_to_transfer,
    cosine_similarity,
    embedding_similarity,
    first_layer_embedding,
    flatten_tasks,
    similarity,
)
from camrl_jax.config import SACConfig
from camrl_jax.sac import make_sac

pytestmark = pytest.mark.pure


SAC = make_sac(SACConfig(hidden=(16, 16)), 5, 2)


def drawn(shapes, seed):
    """Arrays of the `ShapeDtypeStruct`s `shapes` drawn from numpy (the helpers read weights
    as numbers; a real `init` runs its random initialisers op by op under JAX_DISABLE_JIT)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s.shape).astype(s.dtype)), shapes)


def agents():
    """3 tasks' stacked SAC states, every leaf drawn (so the tasks' weights differ)."""
    return drawn(jax.eval_shape(lambda key: SAC.init_stacked(key, 3), jax.random.key(0)), 0)


def new_task_state(seed):
    """One task's state of `SAC`, drawn."""
    return drawn(jax.eval_shape(SAC.init, jax.random.key(0)), seed)


@pytest.mark.parametrize(
    ("name", "field"), [("critic_cosine", "critic"), ("actor_cosine", "actor")]
)
def test_cosine_similarity_against_a_loop(name, field):
    state = agents()
    weights = np.asarray(jax.jit(flatten_tasks)(getattr(state, f"{field}_params")), np.float64)
    sim = np.asarray(jax.jit(similarity, static_argnums=0)(name, state))
    for i in range(3):
        for j in range(3):
            expected = (
                weights[i] @ weights[j] / np.linalg.norm(weights[i]) / np.linalg.norm(weights[j])
            )
            np.testing.assert_allclose(sim[i, j], expected, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(cosine_similarity)(jnp.ones((2, 3))), 1.0, rtol=1e-6)


def test_embedding_similarity_is_negative_rms_distance_of_first_layer():
    state = agents()
    states = jnp.asarray(np.random.default_rng(1).normal(size=(100, 5)), jnp.float32)
    sim = jax.jit(embedding_similarity)(state.actor_params, states)
    embedding = jax.jit(first_layer_embedding)
    emb = [
        embedding(jax.tree.map(lambda x, t=t: x[t], state.actor_params), states) for t in range(3)
    ]
    expected = -np.sqrt(np.mean(np.sum((np.asarray(emb[0]) - np.asarray(emb[2])) ** 2, -1)))
    np.testing.assert_allclose(sim[0, 2], expected, rtol=1e-5)
    np.testing.assert_allclose(np.diag(sim), 0.0, atol=1e-6)
    assert emb[0].shape == (100, 16)
    with pytest.raises(ValueError, match="valid choices: critic_cosine, actor_cosine, embedding"):
        similarity("euclid", state)


def test_add_task_extends_every_leaf_and_b():
    state = agents()
    new = new_task_state(7)
    grown = jax.jit(add_task_to_stack)(state, new)
    for old_leaf, leaf, new_leaf in zip(
        jax.tree.leaves(state), jax.tree.leaves(grown), jax.tree.leaves(new)
    ):
        assert leaf.shape == (4, *old_leaf.shape[1:])
        np.testing.assert_array_equal(leaf[:3], old_leaf)
        np.testing.assert_array_equal(leaf[3], new_leaf)
    B = jnp.array([[1.0, 0.02, 0.0], [0.01, 1.0, 0.03], [0.0, 0.04, 1.0]])
    grown_b = jax.jit(add_task_to_transfer)(B)
    expected = np.zeros((4, 4))
    expected[:3, :3] = B
    expected[3, 3] = 1.0
    np.testing.assert_array_equal(grown_b, expected)
    p = init_camrl_state(3).performance.at[0, 1].set(5.0)
    grown_p = jax.jit(add_task_to_performance)(p)
    assert grown_p.shape == (4, 4) and float(grown_p[0, 1]) == 5.0
    assert np.isnan(np.asarray(grown_p[3])).all() and np.isnan(np.asarray(grown_p[:, 3])).all()


def test_add_task_on_the_whole_run_state():
    state = agents()
    camrl = init_camrl_state(3)
    camrl = camrl.replace(transfer=camrl.transfer.at[0, 2].set(0.04))
    replay = rb.insert(
        rb.init_replay(3, 4, 5, 2),
        rb.Transition(
            jnp.ones((3, 2, 5)),
            jnp.ones((3, 2, 2)),
            jnp.ones((3, 2)),
            jnp.ones((3, 2, 5)),
            jnp.zeros((3, 2)),
        ),
    )
    grown, camrl4, replay4 = jax.jit(add_task)(state, camrl, new_task_state(0), replay)
    assert grown.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == 4
    assert camrl4.transfer.shape == (4, 4) and float(camrl4.transfer[0, 2]) == pytest.approx(0.04)
    assert camrl4.indicator.loss.count.shape == (4,) and float(camrl4.indicator.loss.count[3]) == 0
    np.testing.assert_array_equal(replay4.size, [2, 2, 2, 0])
    assert replay4.data.obs.shape == (4, 4, 5)
