"""The multi-task learner interface the trainers drive, and its SAC implementation.

An `Agent` is a bundle of pure functions over one state pytree that holds all T tasks:

- `init(key, num_tasks, action_mask [T, A] | None) -> state`;
- `act(state, obs [T, o], keys [T]) -> actions [T, ...]` (stochastic, for exploration);
- `act_deterministic(state, obs [T, o]) -> actions [T, ...]` (evaluation);
- `make_update(batch_size, num_updates) -> update(state, replay, key) -> (state, metrics)`:
  `num_updates` (G) gradient steps, sampling `batch_size` transitions per task from the replay
  buffer; metrics are `{name: [T]}`, means over the G steps;
- `shard(state, mesh) -> state`: its placement on the task mesh (stacked `[T, ...]` states are
  split over it, shared networks are replicated);
- `acting_view(state) -> state`: the state with only what `act` and `act_deterministic` read
  (the other fields None): what the trainer copies to the acting device after each update;
- `diagnostics(state, obs [T, M, o]) -> {name: [T]}` or None: per-task network health, recorded
  every epoch (`sac_agent`: `actor_sq_norm`, `actor_dead_units`).

`ALGO=sac` (`sac_agent`) is T independent SAC agents, stacked and vmapped. The baselines of
`camrl_jax.baselines` implement the same interface; `make_agent` picks one by name. `ALGO=ac`
is on-policy and has its own rollout interface (`camrl_jax.baselines.ac`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from camrl_jax.config import ConfigError, TrainConfig
from camrl_jax.sac import SAC, make_multitask_update, make_sac
from camrl_jax.sharding import shard_tasks

if TYPE_CHECKING:
    from camrl_jax.envs import TaskEnv


class Agent(NamedTuple):
    """A multi-task learner: pure functions over one state of all T tasks (module docstring)."""

    init: Callable
    act: Callable
    act_deterministic: Callable
    make_update: Callable
    shard: Callable = shard_tasks
    acting_view: Callable = lambda state: state
    diagnostics: Callable | None = None


def keep_fields(*names: str) -> Callable:
    """An `acting_view` for a flax-struct state: the fields `names` kept, every other one None."""

    def view(state):
        return state.replace(
            **{f.name: None for f in dataclasses.fields(state) if f.name not in names}
        )

    return view


POLICY_FIELDS = ("actor_params", "action_mask")  # what a SAC-style policy acts with


def sac_agent(sac: SAC) -> Agent:
    """T independent SAC agents (`ALGO=sac`): `make_sac`'s single-task functions vmapped over
    the `[T, ...]`-stacked `SACState`."""

    def act(state, obs, keys):
        return jax.vmap(sac.act)(state.actor_params, obs, keys, state.action_mask)

    def act_deterministic(state, obs):
        return jax.vmap(sac.act_deterministic)(state.actor_params, obs, state.action_mask)

    def make_update(batch_size: int, num_updates: int):
        return make_multitask_update(sac, batch_size, num_updates)

    def diagnostics(state, obs):
        """`actor_sq_norm [T]`: `||w_t||^2` of each actor; `actor_dead_units [T]`: the fraction
        of its first hidden layer's ReLU units that are zero on every state of `obs [T, M, o]`."""
        pre = jax.vmap(sac.first_hidden)(state.actor_params, obs)  # [T, M, H]
        return {
            "actor_sq_norm": actor_sq_norms(state.actor_params),
            "actor_dead_units": jnp.mean(jnp.all(pre <= 0.0, axis=1), axis=-1),
        }

    return Agent(
        sac.init_stacked, act, act_deterministic, make_update, shard_tasks,
        keep_fields(*POLICY_FIELDS), diagnostics,
    )  # fmt: skip


def actor_sq_norms(stacked_params) -> jax.Array:
    """`[T]`: the squared norm of each task's parameters, leaves `[T, ...]`."""
    leaves = jax.tree.leaves(stacked_params)
    return sum(jnp.sum(jnp.square(x).reshape(x.shape[0], -1), axis=1) for x in leaves)


def env_sac(cfg: TrainConfig, env: TaskEnv, regulariser=None) -> SAC:
    """The single-task SAC functions for `env`'s spaces: discrete SAC for discrete suites, the
    conv torso for image observations (SPEC section 1); `regulariser` is the actor-loss hook."""
    return make_sac(
        cfg.sac,
        env.obs_dim,
        env.act_dim,
        regulariser,
        discrete=env.discrete,
        image_shape=env.image_shape,
        prestrided=env.image_prestrided,
    )


# Off-policy algorithms with one network shared by all tasks: their networks.
SHARED_NETWORK_ALGOS = ("mtsac", "mhsac", "pcgrad", "softmodule", "yolor")


def make_agent(cfg: TrainConfig, env: TaskEnv, num_tasks: int | None = None) -> Agent:
    """The replay-based `Agent` of `cfg.algo` for `env`'s spaces and `num_tasks` tasks (default
    `env.num_tasks`; a process of a multi-process run holds only some of them). `camrl` and
    `sac`: stacked SAC; the baselines: `camrl_jax.baselines`. `ac` is on-policy: see
    `camrl_jax.on_policy`."""
    num_tasks = num_tasks or env.num_tasks
    spaces = dict(discrete=env.discrete, image_shape=env.image_shape)
    if cfg.algo in ("camrl", "sac"):
        return sac_agent(env_sac(cfg, env))
    if cfg.algo == "distral":
        from camrl_jax.baselines.distral import make_distral

        return make_distral(
            cfg.sac, cfg.distral, env.obs_dim, env.act_dim, prestrided=env.image_prestrided,
            **spaces,
        )  # fmt: skip
    if cfg.algo in SHARED_NETWORK_ALGOS:
        from camrl_jax.baselines.shared_sac import make_shared_sac

        networks = shared_networks(cfg, env, num_tasks)
        transform = None
        if cfg.algo == "pcgrad":
            from camrl_jax.baselines.pcgrad import pcgrad

            transform = pcgrad(cfg.seed)
        return make_shared_sac(
            cfg.sac, env.obs_dim, env.act_dim, num_tasks, networks,
            gradient_transform=transform, **spaces,
        )  # fmt: skip
    raise ConfigError(
        f"algorithm {cfg.algo!r} has no replay-based agent; valid choices: camrl, sac, distral, "
        f"{', '.join(SHARED_NETWORK_ALGOS)}"
    )


def shared_networks(cfg: TrainConfig, env: TaskEnv, num_tasks: int | None = None):
    """The shared networks of a `SHARED_NETWORK_ALGOS` algorithm: MT-SAC's one-hot MLP (`mtsac`,
    `pcgrad`), with a head per task (`mhsac`), Soft Modularization or YOLOR-SAC's."""
    num_tasks = num_tasks or env.num_tasks
    args = (env.act_dim, num_tasks, cfg.sac.hidden, (cfg.sac.log_std_min, cfg.sac.log_std_max))
    spaces = dict(
        discrete=env.discrete, image_shape=env.image_shape, prestrided=env.image_prestrided
    )
    if cfg.algo == "softmodule":
        from camrl_jax.baselines.softmodule import make_softmodule_networks

        return make_softmodule_networks(*args, **spaces)
    if cfg.algo == "yolor":
        from camrl_jax.baselines.yolor import make_yolor_networks

        return make_yolor_networks(*args, **spaces)
    from camrl_jax.baselines.networks import make_task_conditioned_networks

    return make_task_conditioned_networks(*args, heads=cfg.algo == "mhsac", **spaces)
