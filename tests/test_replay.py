"""Replay buffer: wrap-around, per-task independence, sampling inside the filled part."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from camrl_jax import replay as rb

T, OBS, ACT = 3, 2, 1


def numbered(lead, start=0.0) -> rb.Transition:
    """Transitions whose reward is their index (+ start), other fields derived from it (numpy,
    so that building them runs no JAX op)."""
    r = start + np.arange(int(np.prod(lead)), dtype=np.float32).reshape(lead)
    return jax.tree.map(
        jnp.asarray,
        rb.Transition(
            obs=np.repeat(r[..., None], OBS, -1),
            action=r[..., None],
            reward=r,
            next_obs=np.repeat(r[..., None], OBS, -1) + np.float32(0.5),
            terminal=np.zeros(lead, np.float32),
        ),
    )


# jitted (op by op in an `[eager]` variant); the batch size static
insert, insert_task = jax.jit(rb.insert), jax.jit(rb.insert_task)
sample, sample_task = (
    jax.jit(rb.sample, static_argnums=2),
    jax.jit(rb.sample_task, static_argnums=3),
)


@pytest.mark.pure
def test_insert_wraps_around_per_task():
    replay = rb.init_replay(T, 4, OBS, ACT)
    replay = insert(replay, numbered((T, 3)))  # rewards 0..8, task t holds 3t..3t+2
    replay = insert(replay, numbered((T, 3), start=100.0))
    np.testing.assert_array_equal(replay.pointer, [2, 2, 2])
    np.testing.assert_array_equal(replay.size, [4, 4, 4])
    # task 0: slots 0..2 got 0,1,2; then 100,101,102 went to slots 3,0,1
    np.testing.assert_array_equal(replay.data.reward[0], [101.0, 102.0, 2.0, 100.0])
    np.testing.assert_array_equal(replay.data.reward[2], [107.0, 108.0, 8.0, 106.0])
    np.testing.assert_array_equal(replay.data.next_obs[0, :, 0], [101.5, 102.5, 2.5, 100.5])


@pytest.mark.pure
def test_insert_task_touches_only_that_task():
    replay = insert(rb.init_replay(T, 5, OBS, ACT), numbered((T, 2)))
    before = jax.device_get(replay)
    replay = insert_task(replay, jnp.int32(1), numbered((4,), start=50.0))
    np.testing.assert_array_equal(replay.size, [2, 5, 2])
    np.testing.assert_array_equal(replay.pointer, [2, 1, 2])
    np.testing.assert_array_equal(replay.data.reward[1], [53.0, 3.0, 50.0, 51.0, 52.0])
    for t in (0, 2):
        for new, old in zip(jax.tree.leaves(replay.data), jax.tree.leaves(before.data)):
            np.testing.assert_array_equal(new[t], old[t])


@pytest.mark.pure
def test_sample_stays_inside_each_tasks_filled_part_and_sample_task_draws_the_same():
    replay = rb.init_replay(T, 50, OBS, ACT)
    replay = insert_task(replay, jnp.int32(0), numbered((3,)))
    replay = insert_task(replay, jnp.int32(1), numbered((20,), start=100.0))
    replay = insert_task(replay, jnp.int32(2), numbered((1,), start=7.0))
    keys = jax.random.split(jax.random.key(0), T)
    batch = sample(replay, keys, 64)
    assert batch.obs.shape == (T, 64, OBS) and batch.action.shape == (T, 64, ACT)
    assert set(np.asarray(batch.reward[0]).tolist()) <= {0.0, 1.0, 2.0}
    assert np.all((batch.reward[1] >= 100) & (batch.reward[1] < 120))
    np.testing.assert_array_equal(batch.reward[2], 7.0)
    # each sampled row is one whole transition
    np.testing.assert_array_equal(batch.next_obs[..., 0], batch.reward + 0.5)
    # `sample_task` draws exactly what `sample` draws for that task with the same key
    for t in range(T):
        one = sample_task(replay, jnp.int32(t), keys[t], 64)
        np.testing.assert_array_equal(one.reward, batch.reward[t])
        np.testing.assert_array_equal(one.obs, batch.obs[t])


def test_bytes_per_transition():
    assert rb.bytes_per_transition(39, 4) == 4 * (39 + 39 + 4 + 1 + 1)
