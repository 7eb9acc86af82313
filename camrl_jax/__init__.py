"""camrl_jax: CAMRL (curriculum-based asymmetric multi-task RL) in functional JAX.

The public API, short and explicit:

- configuration: `SACConfig`, `TrainConfig`, `ConfigError`;
- multi-task SAC: `make_sac` (pure single-task update, vmapped across stacked `[T, ...]` agents),
  `make_multitask_step` (G updates of all T tasks in one jitted `lax.scan`), `SACState`;
- replay: the `replay` module (`init_replay`, `insert`, `sample`, ...);
- environments: `make_env`, `TASK_SETS`;
- CAMRL (`camrl_jax.camrl`): `soft_rank`, `hard_rank`, `frank_wolfe`, `l1_ball_lmo`, the
  objective, the indicator and the curriculum steps;
- the baselines (`ALGO=ac, mtsac, mhsac, pcgrad, distral, softmodule, yolor`): the `Agent`
  interface in `camrl_jax.agent`, the registry of every `ALGO` in `camrl_jax.algorithms`, the
  algorithms in `camrl_jax.baselines`;
- training: `train` in `camrl_jax.train` runs the parts of `camrl_jax.loop` that `build_parts`
  composes (run context, host-stepped or on-device env loop, replay- or rollout-backed learner,
  parallel schedule or CAMRL's Algorithm 1 from `camrl_jax.camrl.schedule`; recorder):
  `camrl_jax/loop/README.md`.
"""

from camrl_jax import replay
from camrl_jax.camrl import frank_wolfe, frank_wolfe_trace, hard_rank, l1_ball_lmo, soft_rank
from camrl_jax.config import CAMRLConfig, ConfigError, SACConfig, TrainConfig
from camrl_jax.envs import TASK_SETS, make_env
from camrl_jax.sac import SACState, make_multitask_step, make_sac

__version__ = "0.1.0"

__all__ = [
    "TASK_SETS",
    "CAMRLConfig",
    "ConfigError",
    "SACConfig",
    "SACState",
    "TrainConfig",
    "frank_wolfe",
    "frank_wolfe_trace",
    "hard_rank",
    "l1_ball_lmo",
    "make_env",
    "make_multitask_step",
    "make_sac",
    "replay",
    "soft_rank",
]
