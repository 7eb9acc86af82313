"""The algorithm registry: one row per `ALGO`, read by the training loop, the CLI and the tools.

A row says what `camrl_jax.train.build_parts` builds for an algorithm, as factories: its
functions (`make`: an `Agent` of `camrl_jax.agent` for the replay-backed algorithms, the rollout
functions `AC` for `ac`), the learner that holds and feeds them (`learner`: `ReplayLearner` or
`RolloutLearner`), what an epoch is (`schedule`: parallel mode, or CAMRL's Algorithm 1), whether
all tasks share one network, and whether a multi-process run supports it. `config.ALGOS` is the
one list of names; the rows follow it (checked at import).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

from camrl_jax.agent import Agent
from camrl_jax.baselines.ac import AC, make_ac
from camrl_jax.baselines.distral import make_distral
from camrl_jax.baselines.networks import make_task_conditioned_networks
from camrl_jax.baselines.pcgrad import pcgrad
from camrl_jax.baselines.shared_sac import make_shared_sac
from camrl_jax.baselines.softmodule import make_softmodule_networks
from camrl_jax.baselines.yolor import make_yolor_networks
from camrl_jax.camrl.schedule import CAMRLSchedule
from camrl_jax.config import ALGOS, TrainConfig
from camrl_jax.loop.learner import ReplayLearner, RolloutLearner
from camrl_jax.loop.positions import make_positions
from camrl_jax.loop.schedule import ParallelSchedule
from camrl_jax.sac import SAC, make_sac, sac_agent

if TYPE_CHECKING:
    from camrl_jax.envs import TaskEnv
    from camrl_jax.loop.context import RunContext
    from camrl_jax.loop.parts import EnvLoop, Learner, Schedule


def parallel_schedule(ctx: RunContext, learner: Learner, loop: EnvLoop) -> Schedule:
    """Every epoch trains all tasks together (SPEC section 2)."""
    return ParallelSchedule(loop)


def camrl_schedule(ctx: RunContext, learner: Learner, loop: EnvLoop) -> Schedule:
    """CAMRL's Algorithm 1 over `loop`, its positions stepping one task on `loop`'s kind."""
    make_task_sac = functools.partial(env_sac, ctx.cfg, ctx.env)  # (regulariser) -> SAC
    return CAMRLSchedule(ctx, learner, loop, make_positions(ctx, learner, loop), make_task_sac)


class Algorithm(NamedTuple):
    """One `ALGO`: `make(cfg, env, num_tasks)` builds its functions (module docstring)."""

    make: Callable[[TrainConfig, TaskEnv, int], Agent | AC]
    # (ctx, made, replay_capacity, demos) -> Learner: an Agent fed from the replay buffer, or AC
    learner: Callable[..., Learner] = ReplayLearner
    schedule: Callable[[RunContext, Learner, EnvLoop], Schedule] = parallel_schedule
    shared_network: bool = False  # one network for all tasks (replicated on the task mesh)
    multi_process: bool = True  # a multi-process run supports it (ac: one process)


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
        independent_init=cfg.init == "independent",
    )


def _spaces(env: TaskEnv) -> dict:
    return dict(discrete=env.discrete, image_shape=env.image_shape, prestrided=env.image_prestrided)


def _stacked_sac(cfg: TrainConfig, env: TaskEnv, num_tasks: int) -> Agent:
    return sac_agent(env_sac(cfg, env))


def _ac(cfg: TrainConfig, env: TaskEnv, num_tasks: int) -> AC:
    independent = cfg.init == "independent"
    return make_ac(
        cfg.ac, cfg.sac, env.obs_dim, env.act_dim, **_spaces(env), independent_init=independent
    )


def _distral(cfg: TrainConfig, env: TaskEnv, num_tasks: int) -> Agent:
    independent = cfg.init == "independent"
    return make_distral(
        cfg.sac, cfg.distral, env.obs_dim, env.act_dim, **_spaces(env), independent_init=independent
    )


def shared_networks(cfg: TrainConfig, env: TaskEnv, num_tasks: int):
    """The networks of a shared-network algorithm: MT-SAC's one-hot MLP (`mtsac`, `pcgrad`),
    with a head per task (`mhsac`), Soft Modularization's (`softmodule`) or YOLOR-SAC's."""
    args = (env.act_dim, num_tasks, cfg.sac.hidden, (cfg.sac.log_std_min, cfg.sac.log_std_max))
    if cfg.algo == "softmodule":
        return make_softmodule_networks(*args, **_spaces(env))
    if cfg.algo == "yolor":
        return make_yolor_networks(*args, **_spaces(env))
    return make_task_conditioned_networks(*args, heads=cfg.algo == "mhsac", **_spaces(env))


def _shared_sac(cfg: TrainConfig, env: TaskEnv, num_tasks: int) -> Agent:
    transform = pcgrad(cfg.seed) if cfg.algo == "pcgrad" else None
    spaces = dict(discrete=env.discrete, image_shape=env.image_shape)
    networks = shared_networks(cfg, env, num_tasks)
    return make_shared_sac(
        cfg.sac, env.obs_dim, env.act_dim, num_tasks, networks,
        gradient_transform=transform, **spaces,
    )  # fmt: skip


_SHARED = dict(make=_shared_sac, shared_network=True)
ALGORITHMS: dict[str, Algorithm] = {
    "camrl": Algorithm(_stacked_sac, schedule=camrl_schedule),
    "sac": Algorithm(_stacked_sac),
    "ac": Algorithm(_ac, learner=RolloutLearner, multi_process=False),
    "mtsac": Algorithm(**_SHARED),
    "mhsac": Algorithm(**_SHARED),
    "pcgrad": Algorithm(**_SHARED),
    "distral": Algorithm(_distral),
    "softmodule": Algorithm(**_SHARED),
    "yolor": Algorithm(**_SHARED),
}
if tuple(ALGORITHMS) != ALGOS:
    raise AssertionError(f"the registry's rows {tuple(ALGORITHMS)} must be config.ALGOS {ALGOS}")

SHARED_NETWORK_ALGOS = tuple(name for name, row in ALGORITHMS.items() if row.shared_network)
MULTI_PROCESS_ALGOS = tuple(name for name, row in ALGORITHMS.items() if row.multi_process)
REPLAY_ALGOS = tuple(name for name, row in ALGORITHMS.items() if row.learner is ReplayLearner)


def make_learner(cfg: TrainConfig, env: TaskEnv, num_tasks: int | None = None) -> Agent | AC:
    """`cfg.algo`'s learner for `env`'s spaces and `num_tasks` tasks (default `env.num_tasks`;
    a process of a multi-process run holds only some of them)."""
    return ALGORITHMS[cfg.algo].make(cfg, env, num_tasks or env.num_tasks)
