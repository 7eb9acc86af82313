"""The paper's ten Atari games (``atari10``, gymnasium + ale-py) behind the `TaskEnv` interface.

ale-py is an optional extra (``pip install -e '.[atari]'``); it is imported only when an env is
built. One gymnasium vector env (`camrl_jax.envs.gym_vector`, SAME_STEP autoreset) holds one
``ALE/<Game>-v5`` env per task, in `ATARI10_TASKS` order; game ``t`` is seeded with
``seed + t`` at construction. Preprocessing:

- observation: the RGB frame, 210x160x3 uint8, reduced in the worker to the pixels the paper's
  first convolution reads (kernel (3, 4), stride (12, 16): the 3x4 corner of every 12x16 block,
  `camrl_jax.conv_layout.first_conv_pixels`), a 54x40x3 image flattened (row-major H, W, C) to
  ``obs_dim = 6480``, ``obs_dtype = uint8``; the network's first conv then strides by its kernel
  and computes exactly what it computes on the full frame (``image_prestrided``), at 1/16 of the
  memory in replay and of the traffic from the workers; no grayscale, resizing or frame stacking
- ``frameskip=4`` (the v5 default): one agent step is 4 emulator frames, rewards summed
- sticky actions, ``repeat_action_probability=0.25`` (the v5 default)
- ``full_action_space=True``: all 18 actions in every game (``act_dim = 18``, ``action_mask``
  all True)
- life loss is not a terminal: only game over terminates
- rewards raw (unclipped), float32
- time limit 27000 agent steps (v5's 108000-frame cap), a truncation; counted in agent steps
  (ALE's own frame cap is off, since ALE counts a game-dependent number of reset frames)
- ``success`` is always 0 (Atari has no success flag)

`AtariTaskEnv.get_state` is None: ALE cannot save a game exactly (see there), so a run resumed
from a checkpoint restarts the games' episodes.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np

from camrl_jax.conv_layout import first_conv_pixels
from camrl_jax.envs.base import MissingDependencyError, check_vector_strategy
from camrl_jax.envs.gym_vector import GymVectorTaskEnv, make_vector_env
from camrl_jax.envs.registry import canonical_name, get_task_set

FRAME_SHAPE: tuple[int, int, int] = (210, 160, 3)  # ALE's RGB frame
IMAGE_SHAPE: tuple[int, int, int] = (54, 40, 3)  # the pixels the first conv reads
NUM_ACTIONS = 18  # ALE's full action set
MAX_EPISODE_STEPS = 27000  # v5's max_num_frames_per_episode=108000 at frameskip 4
FRAMESKIP = 4
REPEAT_ACTION_PROBABILITY = 0.25

_INSTALL_HINT = "TASKS=atari10 needs the optional Atari extra: pip install -e '.[atari]' (ale-py)"


def _import_ale() -> Any:
    """Import ale_py (registering the ``ALE/`` env ids) or raise `MissingDependencyError`."""
    try:
        import ale_py
    except ImportError as e:
        raise MissingDependencyError(_INSTALL_HINT) from e
    gym.register_envs(ale_py)
    return ale_py


def make_game(game_id: str, *, seed: int, max_episode_steps: int = MAX_EPISODE_STEPS) -> gym.Env:
    """One ``ALE/<Game>-v5`` env with this module's preprocessing, seeded with ``seed``.

    Observations `IMAGE_SHAPE` (54, 40, 3) uint8 (the first conv's pixels of the 210x160x3
    frame), Discrete(18) actions, TimeLimit ``max_episode_steps``.
    """
    _import_ale()
    env = _make_raw_game(game_id, max_episode_steps)
    rows, cols = first_conv_pixels(FRAME_SHAPE)
    space = gym.spaces.Box(0, 255, (len(rows), len(cols), 3), np.uint8)
    env = gym.wrappers.TransformObservation(env, lambda frame: frame[rows][:, cols], space)
    try:
        env.reset(seed=seed)  # seeds ALE (sticky actions) for this and all later episodes
    except BaseException:
        env.close()
        raise
    return env


def _make_raw_game(game_id: str, max_episode_steps: int) -> gym.Env:
    return gym.make(
        game_id,
        obs_type="rgb",
        frameskip=FRAMESKIP,
        repeat_action_probability=REPEAT_ACTION_PROBABILITY,
        full_action_space=True,
        max_num_frames_per_episode=0,  # off: the TimeLimit below truncates
        max_episode_steps=max_episode_steps,
    )


def make_atari_env(
    name: str,
    *,
    seed: int,
    vector_strategy: str = "async",
    max_episode_steps: int = MAX_EPISODE_STEPS,
    tasks: slice | None = None,
) -> AtariTaskEnv:
    """Build registered Atari task set `name` ('atari10'); game ``t`` is seeded with ``seed + t``.
    Only its block `tasks` if given (each game as in the whole set).

    ``vector_strategy`` is 'async' (one subprocess per game, frames through shared memory) or
    'sync' (in-process; same seed and actions -> identical trajectories). ``max_episode_steps``
    (default 27000) is the time limit in agent steps; smaller values are for tests. Raises
    `MissingDependencyError` without ale-py.
    """
    check_vector_strategy(vector_strategy)
    key = canonical_name(name)
    task_set = get_task_set(key)
    if task_set.suite != "atari":
        raise ValueError(f"task set {name!r} belongs to suite {task_set.suite!r}, not atari")
    if not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
    _import_ale()
    for game_id in task_set.tasks:
        gym.spec(game_id)  # an unknown id fails here, before any worker starts
    indices = range(len(task_set.tasks))[tasks or slice(None)]
    names = tuple(task_set.tasks[t] for t in indices)
    env_fns = [
        partial(make_game, game_id, seed=int(seed) + t, max_episode_steps=int(max_episode_steps))
        for game_id, t in zip(names, indices)
    ]
    vec = make_vector_env(env_fns, vector_strategy, shared_memory=True, copy=False)
    try:
        return AtariTaskEnv(vec, names, max_episode_steps=int(max_episode_steps))
    except BaseException:
        vec.close()
        raise


class AtariTaskEnv(GymVectorTaskEnv):
    """A `GymVectorTaskEnv` of ALE games: flattened uint8 RGB frames, 18 discrete actions.

    Built by `make_atari_env`. ``obs`` / ``next_obs`` are uint8 ``[T, 6480]`` (``image_shape``
    (54, 40, 3) flattened, the first conv's pixels of each frame); actions are int indices in
    ``[0, 18)``, ``[T]`` for `step` and 0-d for `step_task`; ``action_low`` / ``action_high``
    are 0 / 17 ([18], unused for discrete actions); ``success`` is always 0.
    """

    discrete = True
    obs_dtype = np.dtype(np.uint8)
    image_shape: tuple[int, int, int] = IMAGE_SHAPE
    image_prestrided = True
    success_key = None

    def __init__(
        self, vec: gym.vector.VectorEnv, task_names: tuple[str, ...], *, max_episode_steps: int
    ):
        frames = vec.single_observation_space
        if getattr(frames, "shape", None) != IMAGE_SHAPE or frames.dtype != np.uint8:
            raise ValueError(f"need {IMAGE_SHAPE} uint8 frames, got {frames}")
        actions = vec.single_action_space
        if not isinstance(actions, gym.spaces.Discrete) or actions.n != NUM_ACTIONS:
            raise ValueError(f"need Discrete({NUM_ACTIONS}) actions (full action set): {actions}")
        super().__init__(vec, task_names, max_episode_steps=max_episode_steps)
        self.act_dim = NUM_ACTIONS
        self.action_low = np.zeros(NUM_ACTIONS, np.float32)
        self.action_high = np.full(NUM_ACTIONS, NUM_ACTIONS - 1, np.float32)

    def _batch_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as int64 [T]; ValueError on another shape, dtype or an index out of range."""
        what = f"actions must be [{self.num_tasks}] integers"
        return self._indices(actions, (self.num_tasks,), what)

    def _one_action(self, action: Any) -> np.int64:
        """``action`` (a 0-d int) as np.int64; ValueError like `_batch_actions`."""
        return np.int64(self._indices(action, (), "action must be a 0-d integer"))

    def _indices(self, x: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
        x = np.asarray(x)
        if x.shape != shape or not np.issubdtype(x.dtype, np.integer):
            raise ValueError(f"{what}, got shape {x.shape} dtype {x.dtype}")
        if ((x < 0) | (x >= self.act_dim)).any():
            raise ValueError(f"action indices must be in [0, {self.act_dim}), got {x.tolist()}")
        return x.astype(np.int64)

    def get_state(self) -> None:
        """None: an ALE game cannot be saved exactly. ``cloneState(include_rng=True)`` keeps the
        emulator and its RNG but not the sticky-action memory (the last action, which each frame
        repeats with probability 0.25; ``StellaEnvironment::m_player_a_action`` in ALE), and
        ale-py cannot set it; a game restored from it diverges within a few steps (checked
        with ale-py 0.12.1). A resumed run restarts the games' episodes."""
        return None

    def path_lengths(self) -> np.ndarray:
        """Agent steps taken in each game's current episode (its time limit's count), [T] int."""
        self._check_open()
        return np.asarray(self.vector_env.get_attr("_elapsed_steps"), dtype=np.int64)
