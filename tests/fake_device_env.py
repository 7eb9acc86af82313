"""A tiny pure-JAX `DeviceEnv` (camrl_jax.envs.brax's interface) for the on-device loop's tests.

T deterministic linear systems, ``x' = 0.9 x + a @ mix_t + drift_t``, observed directly; reward
``-|x'|^2``, success ``reward > -1``; terminated when ``x'[0] > TERMINATE_ABOVE`` (task 0 drifts
there), truncated at the time limit; auto-reset to ``start_t`` plus key-drawn noise. Wrapped in
`BraxTaskEnv` it is a host `TaskEnv` too, so the host-driven and on-device trainers run the same
pure functions: every on-device code path without Brax's compile or eager cost.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from camrl_jax.envs.brax import BraxTaskEnv, DeviceEnv, DeviceStep, EnvState

TERMINATE_ABOVE = 1.0


@functools.cache
def make_fake_device_env(
    num_tasks: int = 3, obs_dim: int = 5, act_dim: int = 2, horizon: int = 3
) -> DeviceEnv:
    """The fake env's pure functions (cached: equal arguments share their jit caches)."""
    rng = np.random.default_rng(0)
    mix = jnp.asarray(rng.normal(size=(num_tasks, act_dim, obs_dim)) * 0.3, jnp.float32)
    start = jnp.asarray(rng.normal(size=(num_tasks, obs_dim)) * 0.5, jnp.float32)
    drift = np.zeros((num_tasks, obs_dim), np.float32)
    drift[0, 0] = 0.8  # task 0 terminates within its time limit, the others do not
    drift = jnp.asarray(drift)

    def reset_one(rng: jax.Array, t: jax.Array) -> EnvState:
        rng, noise_key = jax.random.split(rng)
        x = start[t] + 0.1 * jax.random.normal(noise_key, (obs_dim,), jnp.float32)
        return EnvState(x, 1.0 * x, jnp.zeros((), jnp.int32), rng)  # obs: a buffer of its own

    def step_one(state: EnvState, t: jax.Array, action: jax.Array):
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        next_obs = 0.9 * state.pipeline_state + action @ mix[t] + drift[t]
        reward = -jnp.sum(jnp.square(next_obs))
        terminated = next_obs[0] > TERMINATE_ABOVE
        steps = state.steps + 1
        time_up = steps >= horizon
        done = terminated | time_up
        fresh = reset_one(state.key, t)
        x = jnp.where(done, fresh.pipeline_state, next_obs)
        obs = jnp.where(done, fresh.obs, next_obs)
        new_state = EnvState(x, obs, jnp.where(done, 0, steps), fresh.key)
        success = (reward > -1.0).astype(jnp.float32)
        out = DeviceStep(obs, next_obs, reward, terminated, time_up & ~terminated, success)
        return new_state, out

    def reset(rng: jax.Array) -> EnvState:
        return jax.vmap(reset_one)(jax.random.split(rng, num_tasks), jnp.arange(num_tasks))

    def step(state: EnvState, actions: jax.Array):
        return jax.vmap(step_one)(state, jnp.arange(num_tasks), actions)

    return DeviceEnv(
        task_names=tuple(f"fake-{i}" for i in range(num_tasks)),
        num_tasks=num_tasks,
        obs_dim=obs_dim,
        act_dim=act_dim,
        max_episode_steps=horizon,
        reset=reset,
        step=step,
        reset_one=reset_one,
        step_one=step_one,
    )


def fake_device_task_env(seed: int = 0, **kwargs) -> BraxTaskEnv:
    """`make_fake_device_env(**kwargs)` as a host `TaskEnv` (reset)."""
    return BraxTaskEnv(make_fake_device_env(**kwargs), seed)
