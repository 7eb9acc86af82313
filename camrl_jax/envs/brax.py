"""Brax same-morphology task families (cheetah-vel, ant-dir) as pure JAX functions and a `TaskEnv`.

`make_device_env` gives pure, jittable ``reset``/``step`` over all T tasks (the ``[T]`` vmaps of
``reset_one``/``step_one``), with in-function auto-reset so that they run inside ``lax.scan``;
`make_brax_env` wraps them as a host `TaskEnv` (numpy in, numpy out) that keeps the device state
in its public ``env_state`` attribute for an on-device trainer to read, scan and write back.

Rewards are computed here from brax's per-step torso velocities (``metrics['x_velocity']`` /
``['y_velocity']``: the torso's displacement over one env step divided by ``dt``), not taken from
brax's built-in reward:

* cheetah-vel (brax ``halfcheetah``), target velocity ``v_t = 0.5 + t * 2.5 / 9`` m/s, t < 10:
  ``r = -|x_vel - v_t| - CHEETAH_CTRL_COST * sum(a^2)`` with ``CHEETAH_CTRL_COST = 0.05`` (PEARL's
  ``HalfCheetahVelEnv``: ``0.5 * 1e-1``); no termination.
* ant-dir (brax ``ant``), goal angle ``theta_t = t * 2 pi / 8``, t < 8:
  ``r = x_vel cos(theta_t) + y_vel sin(theta_t) - ANT_CTRL_COST * sum(a^2) + ANT_HEALTHY_REWARD``
  with brax's (and PEARL's ``AntDirEnv``) 0.5 and 1.0, no contact cost (brax's ant has none);
  terminated when brax's ant is unhealthy (torso z outside [0.2, 1.0]), as brax does.

Every episode is cut at ``episode_length`` steps (200 by default, the PEARL convention) as a time
limit: ``truncated`` (bootstrap through it), never ``terminated``; a step that terminates at the
time limit is reported as terminated only (brax's ``EpisodeWrapper`` convention). Actions are
clipped to [-1, 1] before they reach brax (the control cost uses the clipped action).
"""

from __future__ import annotations

import functools
import io
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import ant as brax_ant
from brax.envs import half_cheetah as brax_half_cheetah
from brax.envs.base import State as BraxState

from camrl_jax.envs import snapshot
from camrl_jax.envs.base import StepResult, TaskEnv
from camrl_jax.envs.registry import canonical_name, get_task_set

CHEETAH_TARGET_VELOCITIES: tuple[float, ...] = tuple(0.5 + t * 2.5 / 9 for t in range(10))
"""cheetah-vel task t's target forward velocity (m/s), in `registry.CHEETAH_VEL_TASKS` order."""
ANT_GOAL_ANGLES: tuple[float, ...] = tuple(t * 2.0 * math.pi / 8 for t in range(8))
"""ant-dir task t's goal direction (radians from +x), in `registry.ANT_DIR_TASKS` order."""
CHEETAH_CTRL_COST = 0.05
ANT_CTRL_COST = 0.5
ANT_HEALTHY_REWARD = 1.0
DEFAULT_EPISODE_LENGTH = 200
BRAX_TASK_SETS: tuple[str, ...] = ("cheetah-vel", "ant-dir")
BRAX_BACKENDS: tuple[str, ...] = ("spring", "positional", "generalized", "mjx")


class EnvState(NamedTuple):
    """Per-task env state; every leaf has a leading [T] axis when batched, none for one task.

    ``pipeline_state`` is brax's physics state; ``obs`` [o] f32 is the observation to act on;
    ``steps`` [] int32 counts the steps taken in the current episode; ``key`` is the PRNG key
    that the next auto-reset draws from (split every step).
    """

    pipeline_state: Any
    obs: jax.Array
    steps: jax.Array
    key: jax.Array


class DeviceStep(NamedTuple):
    """One step of all T tasks, jax arrays with the same meaning as base.StepResult:
    obs [T, o] (what to act on next: the reset obs where an episode ended), next_obs [T, o] (true
    successor), reward [T] f32, terminated [T] bool, truncated [T] bool, success [T] f32 (zeros)."""

    obs: jax.Array
    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    success: jax.Array


class DeviceEnv(NamedTuple):
    """T tasks of one brax family as pure functions (all jittable, deterministic given keys).

    ``reset(key) -> EnvState`` ([T, ...] leaves); ``step(state, actions [T, act_dim]) -> (state,
    DeviceStep)``; ``reset_one(key, t) -> EnvState`` and ``step_one(state_t, t, action [act_dim])
    -> (state_t, DeviceStep)`` are the per-task versions (no T axis; ``t`` may be traced).
    """

    task_names: tuple[str, ...]
    num_tasks: int
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    reset: Callable[[jax.Array], EnvState]
    step: Callable[[EnvState, jax.Array], tuple[EnvState, DeviceStep]]
    reset_one: Callable[[jax.Array, jax.Array], EnvState]
    step_one: Callable[[EnvState, jax.Array, jax.Array], tuple[EnvState, DeviceStep]]


def _brax_set_name(name: str) -> str:
    """Canonical registry key of brax task set `name`; ValueError for any other set."""
    key = canonical_name(name)
    suite = get_task_set(key).suite
    if suite != "brax":
        raise ValueError(f"task set {name!r} belongs to suite {suite!r}, not brax")
    return key


def make_device_env(
    name: str, *, backend: str = "spring", episode_length: int = DEFAULT_EPISODE_LENGTH
) -> DeviceEnv:
    """Pure JAX functions of brax task set `name` ('cheetah-vel' or 'ant-dir', any case).

    ``backend`` is the brax physics pipeline ('spring', the fast one on CPU, 'positional',
    'generalized' or 'mjx'); ``episode_length`` the time limit in steps. Builds the brax system
    (JAX ops: call it after choosing devices). Cached: equal arguments give the same functions,
    so their jit caches are shared.
    """
    key = _brax_set_name(name)
    if backend not in BRAX_BACKENDS:
        raise ValueError(f"unknown brax backend {backend!r}; valid choices: {BRAX_BACKENDS}")
    if int(episode_length) != episode_length or episode_length < 1:
        raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
    return _build_device_env(key, backend, int(episode_length))


@functools.cache
def _build_device_env(key: str, backend: str, episode_length: int) -> DeviceEnv:
    """`make_device_env` for a canonical task-set key and checked arguments (cached). (Over 80
    lines: a closure factory whose short nested step and reset functions share the Brax env.)"""
    tasks = get_task_set(key).tasks
    if key == "cheetah-vel":
        env = brax_half_cheetah.Halfcheetah(backend=backend)
        params = np.asarray(CHEETAH_TARGET_VELOCITIES, np.float32)  # [T]
    else:
        env = brax_ant.Ant(
            backend=backend, ctrl_cost_weight=ANT_CTRL_COST, healthy_reward=ANT_HEALTHY_REWARD
        )
        params = np.stack([np.cos(ANT_GOAL_ANGLES), np.sin(ANT_GOAL_ANGLES)], -1)  # [T, 2]
        params = params.astype(np.float32)
    num_tasks, act_dim = len(tasks), int(env.action_size)
    obs_dim = int(jax.eval_shape(env.reset, jax.random.key(0)).obs.shape[-1])

    def reward_and_termination(metrics, done, t, action):
        """Task t's reward [] f32 and terminal flag [] bool from brax's step metrics."""
        ctrl = jnp.sum(jnp.square(action))
        if key == "cheetah-vel":
            target = jnp.asarray(params)[t]
            reward = -jnp.abs(metrics["x_velocity"] - target) - CHEETAH_CTRL_COST * ctrl
            return reward, jnp.zeros((), bool)
        direction = jnp.asarray(params)[t]
        forward = metrics["x_velocity"] * direction[0] + metrics["y_velocity"] * direction[1]
        reward = forward - ANT_CTRL_COST * ctrl + ANT_HEALTHY_REWARD
        return reward, jnp.asarray(done) > 0.5

    def reset_one(rng: jax.Array, t: jax.Array) -> EnvState:
        """One task's fresh episode from key `rng` (the start state does not depend on `t`)."""
        del t  # same morphology: the task only changes the reward
        rng, reset_rng = jax.random.split(rng)
        state = env.reset(reset_rng)
        obs = state.obs.astype(jnp.float32)
        return EnvState(state.pipeline_state, obs, jnp.zeros((), jnp.int32), rng)

    def step_one(state: EnvState, t: jax.Array, action: jax.Array) -> tuple[EnvState, DeviceStep]:
        """Advance task t by one step with `action` [act_dim]; auto-reset at the episode end."""
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        zero = jnp.zeros((), jnp.float32)
        # A fresh metrics dict: brax's step updates it in place.
        stepped = env.step(BraxState(state.pipeline_state, state.obs, zero, zero, {}), action)
        reward, terminated = reward_and_termination(stepped.metrics, stepped.done, t, action)
        next_obs = stepped.obs.astype(jnp.float32)
        steps = state.steps + 1
        time_up = steps >= episode_length
        done = terminated | time_up
        fresh = reset_one(state.key, t)
        pipeline_state = jax.tree.map(
            lambda r, s: jnp.where(done, r, s), fresh.pipeline_state, stepped.pipeline_state
        )
        obs = jnp.where(done, fresh.obs, next_obs)
        new_state = EnvState(pipeline_state, obs, jnp.where(done, 0, steps), fresh.key)
        out = DeviceStep(
            obs=obs,
            next_obs=next_obs,
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            truncated=time_up & ~terminated,
            success=zero,
        )
        return new_state, out

    def reset(rng: jax.Array) -> EnvState:
        """All T tasks' fresh episodes from key `rng` (one split per task); leaves [T, ...]."""
        return jax.vmap(reset_one)(jax.random.split(rng, num_tasks), jnp.arange(num_tasks))

    def step(state: EnvState, actions: jax.Array) -> tuple[EnvState, DeviceStep]:
        """Advance all T tasks with `actions` [T, act_dim]; the DeviceStep fields are [T, ...]."""
        return jax.vmap(step_one)(state, jnp.arange(num_tasks), actions)

    return DeviceEnv(
        task_names=tasks,
        num_tasks=num_tasks,
        obs_dim=obs_dim,
        act_dim=act_dim,
        max_episode_steps=int(episode_length),
        reset=reset,
        step=step,
        reset_one=reset_one,
        step_one=step_one,
    )


def _slice(tree: Any, t: jax.Array) -> Any:
    """Task t's slice of a [T, ...] pytree."""
    return jax.tree.map(lambda x: x[t], tree)


def _put(tree: Any, t: jax.Array, tree_t: Any) -> Any:
    """`tree` ([T, ...] leaves) with task t's slice replaced by `tree_t`."""
    return jax.tree.map(lambda x, y: x.at[t].set(y), tree, tree_t)


@functools.cache
def _host_functions(device_env: DeviceEnv) -> tuple[Callable, ...]:
    """Jitted (reset, step, reset_task, step_task) of `device_env`, shared by its adapters.

    ``reset_task(state, t, key)`` and ``step_task(state, t, action)`` run ``reset_one`` /
    ``step_one`` on task t's slice of the [T, ...] ``state`` and write it back.
    """

    def reset_task(state: EnvState, t: jax.Array, rng: jax.Array) -> EnvState:
        return _put(state, t, device_env.reset_one(rng, t))

    def step_task(state: EnvState, t: jax.Array, action: jax.Array):
        state_t, out = device_env.step_one(_slice(state, t), t, action)
        return _put(state, t, state_t), out

    return tuple(jax.jit(f) for f in (device_env.reset, device_env.step, reset_task, step_task))


class BraxTaskEnv(TaskEnv):
    """A `DeviceEnv` behind the host `TaskEnv` interface (numpy in and out, continuous actions).

    ``device_env`` is the pure interface; ``env_state`` (public, [T, ...] leaves) is the current
    state of all tasks, which an on-device trainer may read, advance with its own jitted scan of
    ``device_env.step`` and assign back. Resets draw from a key kept here, seeded by ``seed``.
    """

    def __init__(self, device_env: DeviceEnv, seed: int):
        self.device_env = device_env
        self.task_names = device_env.task_names
        self.num_tasks, self.obs_dim = device_env.num_tasks, device_env.obs_dim
        self.act_dim, self.max_episode_steps = device_env.act_dim, device_env.max_episode_steps
        self.action_low = -np.ones(self.act_dim, np.float32)
        self.action_high = np.ones(self.act_dim, np.float32)
        self.discrete = False
        self._key = jax.random.key(int(seed))
        self._reset, self._step, self._reset_task, self._step_task = _host_functions(device_env)
        self.env_state: EnvState | None = None
        self.reset()

    def _next_key(self) -> jax.Array:
        self._key, rng = jax.random.split(self._key)
        return rng

    def peek_reset(self) -> EnvState:
        """The state `reset` would start, [T, ...] leaves, without consuming the reset key or
        touching ``env_state`` (evaluation episodes run from it)."""
        return self._reset(jax.random.split(self._key)[1])

    def reset(self) -> np.ndarray:
        self.env_state = self._reset(self._next_key())
        return np.array(self.env_state.obs)  # a writable host copy

    def step(self, actions: np.ndarray) -> StepResult:
        actions = np.asarray(actions, np.float32)
        if actions.shape != (self.num_tasks, self.act_dim):
            raise ValueError(
                f"actions must be [{self.num_tasks}, {self.act_dim}], got {actions.shape}"
            )
        self.env_state, out = self._step(self.env_state, actions)
        return StepResult(*(np.array(x) for x in jax.device_get(tuple(out))))

    def reset_task(self, t: int) -> np.ndarray:
        t = self._task_index(t)
        self.env_state = self._reset_task(self.env_state, t, self._next_key())
        return np.array(self.env_state.obs[t])

    def step_task(self, t: int, action: np.ndarray) -> StepResult:
        t, action = self._task_index(t), np.asarray(action, np.float32)
        if action.shape != (self.act_dim,):
            raise ValueError(f"action must be [{self.act_dim}], got {action.shape}")
        self.env_state, out = self._step_task(self.env_state, t, action)
        return StepResult(*(np.array(x) for x in jax.device_get(tuple(out))))

    def _task_index(self, t: int) -> np.ndarray:
        """`t` as an int32 0-d array (a traced argument: one compile for every task)."""
        if not 0 <= int(t) < self.num_tasks:
            raise IndexError(f"task index {t} out of range for {self.num_tasks} tasks")
        return np.asarray(t, np.int32)

    def get_state(self) -> dict:
        """The reset key and every leaf of ``env_state`` (an npz archive, base64-encoded; typed
        PRNG keys as their key data, listed in ``key_leaves``)."""
        leaves = jax.tree.leaves(self.env_state)
        keys = [
            i for i, x in enumerate(leaves) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
        ]
        leaves = [jax.random.key_data(x) if i in keys else x for i, x in enumerate(leaves)]
        buffer = io.BytesIO()
        np.savez(buffer, *jax.device_get(leaves))
        return {
            "tasks": list(self.task_names),
            "key": np.asarray(jax.random.key_data(self._key)).tolist(),
            "key_leaves": keys,
            "env_state": snapshot.encode(buffer.getvalue()),
        }

    def set_state(self, state: dict) -> None:
        if state.get("tasks") != list(self.task_names):
            raise ValueError(
                f"env state of tasks {state.get('tasks')}, this env has {list(self.task_names)}"
            )
        with np.load(io.BytesIO(snapshot.decode(state["env_state"]))) as archive:
            leaves = [archive[f"arr_{i}"] for i in range(len(archive.files))]
        keys = set(state["key_leaves"])
        leaves = [
            jax.random.wrap_key_data(x) if i in keys else jnp.asarray(x)
            for i, x in enumerate(leaves)
        ]
        live, treedef = jax.tree.flatten(self.env_state)
        bad = [i for i, (a, b) in enumerate(zip(leaves, live)) if a.shape != b.shape]
        bad += [i for i, (a, b) in enumerate(zip(leaves, live)) if a.dtype != b.dtype]
        if len(leaves) != len(live) or bad:
            raise ValueError(f"env state does not fit this env's state (leaves {bad or 'count'})")
        self.env_state = jax.tree.unflatten(treedef, leaves)
        self._key = jax.random.wrap_key_data(np.asarray(state["key"], np.uint32))

    def close(self) -> None:
        pass


def make_brax_env(
    name: str,
    *,
    seed: int,
    backend: str = "spring",
    episode_length: int = DEFAULT_EPISODE_LENGTH,
) -> BraxTaskEnv:
    """Build brax task set `name` ('cheetah-vel' or 'ant-dir', any case) as a `TaskEnv`, reset.

    Same ``seed`` -> same start states and, for the same actions, the same trajectories.
    Raises `UnknownTaskSetError` (a ValueError) for an unknown name, ValueError for a set of
    another suite.
    """
    device_env = make_device_env(name, backend=backend, episode_length=episode_length)
    return BraxTaskEnv(device_env, seed)
