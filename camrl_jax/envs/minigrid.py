"""MiniGrid (the paper's nine tasks, ``minigrid9``) behind the `TaskEnv` interface.

Every task is the hardest variant of a MiniGrid family (`registry.MINIGRID9_TASKS`). With the
'mrcl' curriculum, training episodes of task ``t`` run on a chain of easier variants chosen by
one `MasteringRateTeacher` per task (see `CURRICULA`); evaluation (`TaskEnv.evaluation`) always
runs the hardest variant. MiniGrid steps ~10^4 times a second in-process, so all environments
live in this process whatever the vector strategy ('async' runs in-process here too).

Observations, ``[151]`` float32 in [0, 1]: MiniGrid's egocentric image and direction
(`camrl_jax.envs.minigrid_tasks.encode_observation`, beside `CURRICULA`). The mission string is
ignored: in Fetch the target's colour and type are only in the mission, so Fetch is partially
unobservable here (a policy can at best pick the right object by chance); in the other
families the mission is constant.

Actions: integer indices, ``act_dim = 7`` (MiniGrid's full action set); Dynamic-Obstacles has
only 3 (left, right, forward), so `action_mask` marks the first ``action_space.n`` entries of
each task. ``action_low``/``action_high`` are ``0`` / ``act_dim - 1`` (unused for discrete
actions). ``success`` is 1.0 on a step that terminates with reward > 0 (reaching the goal or
the right object), else 0.0; lava, a collision (reward -1) or the wrong object terminate with
``success = 0``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid-* ids)
import numpy as np

from camrl_jax.envs.base import StepResult, TaskEnv, check_vector_strategy
from camrl_jax.envs.minigrid_state import (
    STATE_FORMAT,
    check_state,
    restore_envs,
    restore_teachers,
    snapshot_envs,
)
from camrl_jax.envs.minigrid_tasks import (
    CURRICULA,
    CURRICULA_CHOICES,
    NUM_ACTIONS,
    OBS_DIM,
    TEACHER_MAX_RETURN,
    encode_observation,
    teacher_min_return,
)
from camrl_jax.envs.mrcl import MasteringRateTeacher
from camrl_jax.envs.registry import canonical_name, get_task_set


def make_minigrid_env(
    name: str, *, seed: int, vector_strategy: str = "async", curriculum: str = "mrcl"
) -> MiniGridTaskEnv:
    """Build registered MiniGrid task set `name` (e.g. 'minigrid9') as a `MiniGridTaskEnv`.

    ``vector_strategy`` ('async' or 'sync') is validated but both run in-process (MiniGrid is
    fast enough that worker processes would only add overhead). ``curriculum`` is 'mrcl' (one
    mastering-rate teacher per task picks each training episode's variant) or 'none' (always
    the hardest variant). Raises ValueError for a non-MiniGrid set, strategy or curriculum.
    """
    check_vector_strategy(vector_strategy)
    key = canonical_name(name)
    task_set = get_task_set(key)
    if task_set.suite != "minigrid":
        raise ValueError(f"task set {name!r} belongs to suite {task_set.suite!r}, not minigrid")
    return MiniGridTaskEnv(task_set.tasks, seed=seed, curriculum=curriculum)


class MiniGridTaskEnv(TaskEnv):
    """T MiniGrid tasks, stepped in-process, with an optional per-task variant curriculum.

    One gym env per (task, variant) is built upfront (~0.2 ms each). The first reset of each
    env is seeded from ``(seed, task, variant)``, later resets continue its RNG; the variants
    are sampled with this adapter's own generator, seeded from ``seed``; so the same seed and
    actions give the same results. ``variants[t]`` are task ``t``'s gym ids (easy -> hard),
    ``teachers[t]`` its teacher (None with curriculum 'none'), `current_variants()` the variant
    index each task's running episode uses. ``max_episode_steps`` is the largest MiniGrid
    ``max_steps`` over the variants in use. With curriculum 'none' any MiniGrid gym id can be a
    task; 'mrcl' needs the task in `CURRICULA`.

    Training episodes feed ``(variant, episode return)`` to their task's teacher when they end
    (terminated or truncated), before the next variant is sampled. Inside `evaluation()` every
    reset (and autoreset) uses the hardest variant and nothing is fed. The context resets
    nothing itself, but episodes never mix: a task whose running episode began outside it must
    be reset inside before it is stepped there, and one reset inside must be reset again after
    leaving it (stepping it earlier raises RuntimeError). A task not touched inside keeps its
    training episode across the evaluation.
    """

    discrete = True

    def __init__(self, task_names: tuple[str, ...], *, seed: int, curriculum: str = "mrcl"):
        if curriculum not in CURRICULA_CHOICES:
            raise ValueError(
                f"unknown curriculum {curriculum!r}; valid choices: {', '.join(CURRICULA_CHOICES)}"
            )
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        unknown = [t for t in task_names if t not in CURRICULA]
        if curriculum == "mrcl" and unknown:
            raise ValueError(
                f"no MiniGrid curriculum for {unknown}; tasks with one: {list(CURRICULA)} "
                "(or use curriculum='none')"
            )
        self.task_names = tuple(task_names)
        self.num_tasks = len(self.task_names)
        self.curriculum = curriculum
        self.seed = int(seed)
        self.variants: tuple[tuple[str, ...], ...] = tuple(
            CURRICULA[t] if curriculum == "mrcl" else (t,) for t in self.task_names
        )
        self._envs: list[list[gym.Env]] = []
        try:
            for chain in self.variants:
                self._envs.append([])
                for gym_id in chain:
                    self._envs[-1].append(gym.make(gym_id, disable_env_checker=True))
        except BaseException:
            self._close_envs()
            raise
        self.obs_dim, self.act_dim = OBS_DIM, NUM_ACTIONS
        self.action_low = np.zeros(self.act_dim, np.float32)
        self.action_high = np.full(self.act_dim, self.act_dim - 1, np.float32)
        sizes = [sorted({int(env.action_space.n) for env in envs}) for envs in self._envs]
        mixed = {t: n for t, n in zip(self.task_names, sizes) if len(n) != 1}
        if mixed:
            self._close_envs()
            raise ValueError(f"variants of a task must share one action set; sizes: {mixed}")
        self.num_actions = np.array([n[0] for n in sizes], np.int64)
        self._mask = np.arange(self.act_dim)[None, :] < self.num_actions[:, None]
        self.max_episode_steps = max(env.unwrapped.max_steps for envs in self._envs for env in envs)
        self.teachers: tuple[MasteringRateTeacher | None, ...] = tuple(
            MasteringRateTeacher(len(chain), teacher_min_return(task), TEACHER_MAX_RETURN)
            if curriculum == "mrcl"
            else None
            for task, chain in zip(self.task_names, self.variants)
        )
        self._rng = np.random.default_rng([self.seed, 0x6D72636C])  # variant sampling
        self._seeded = [[False] * len(chain) for chain in self.variants]
        self._variant = np.array([len(chain) - 1 for chain in self.variants], np.int64)
        self._return = np.zeros(self.num_tasks, np.float64)
        self._ready = np.zeros(self.num_tasks, bool)  # reset since construction?
        self._eval_episode = np.zeros(self.num_tasks, bool)  # episode started in evaluation()?
        self._evaluating = False
        self._closed = False

    # ---------------------------------------------------------------------------- properties

    @property
    def action_mask(self) -> np.ndarray:
        """``[T, 7]`` bool: the first ``action_space.n`` actions of each task."""
        return self._mask.copy()

    def current_variants(self) -> np.ndarray:
        """``[T]`` int: the variant index (into ``variants[t]``) of each task's episode."""
        return self._variant.copy()

    def path_lengths(self) -> np.ndarray:
        """``[T]`` int: steps taken in each task's current episode (0 before its first reset)."""
        self._check_open()
        envs = [self._envs[t][v].unwrapped for t, v in enumerate(self._variant)]
        return np.array([getattr(env, "step_count", 0) for env in envs], np.int64)

    # ----------------------------------------------------------------------------- batched API

    def reset(self) -> np.ndarray:
        """Reset every task (tasks in order draw their variants); return [T, 151] float32."""
        self._check_open()
        return np.stack([self._reset_one(t) for t in range(self.num_tasks)])

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every task with ``actions`` [T] int; auto-reset finished episodes.

        Raises ValueError (before any env moves) for a masked or out-of-range action.
        """
        self._check_open()
        actions = np.asarray(actions)
        if actions.shape != (self.num_tasks,) or actions.dtype.kind not in "iu":
            raise ValueError(
                f"actions must be [{self.num_tasks}] integers, got shape {actions.shape} "
                f"dtype {actions.dtype}"
            )
        for t in range(self.num_tasks):
            self._check_action(t, actions[t])
        self._check_ready(range(self.num_tasks))
        rows = [self._step_one(t, int(actions[t])) for t in range(self.num_tasks)]
        obs, next_obs, reward, terminated, truncated, success = zip(*rows)
        return StepResult(
            obs=np.stack(obs),
            next_obs=np.stack(next_obs),
            reward=np.asarray(reward, np.float32),
            terminated=np.asarray(terminated, bool),
            truncated=np.asarray(truncated, bool),
            success=np.asarray(success, np.float32),
        )

    # ---------------------------------------------------------------------------- per-task API

    def reset_task(self, t: int) -> np.ndarray:
        """Reset only task ``t`` (drawing its variant); return its observation, [151] float32."""
        return self._reset_one(self._check_task(t))

    def step_task(self, t: int, action: int) -> StepResult:
        """Step only task ``t`` with the int ``action``; fields are 0-d (``obs`` [151])."""
        t = self._check_task(t)
        action = np.asarray(action)
        if action.shape != () or action.dtype.kind not in "iu":
            raise ValueError(
                f"action must be a 0-d integer, got shape {action.shape} dtype {action.dtype}"
            )
        self._check_action(t, action)
        self._check_ready([t])
        obs, next_obs, reward, terminated, truncated, success = self._step_one(t, int(action))
        return StepResult(
            obs=obs,
            next_obs=next_obs,
            reward=np.asarray(reward, np.float32),
            terminated=np.asarray(terminated),
            truncated=np.asarray(truncated),
            success=np.asarray(success, np.float32),
        )

    # ----------------------------------------------------------------- curriculum and metrics

    @contextlib.contextmanager
    def evaluation(self) -> Iterator[None]:
        """Resets inside use the hardest variants and feed no teacher; the running episodes
        are left alone, but a training episode cannot be stepped inside, nor an evaluation
        episode after (RuntimeError: reset the task first)."""
        self._check_open()
        if self._evaluating:
            raise RuntimeError("already inside evaluation()")
        self._evaluating = True
        try:
            yield
        finally:
            self._evaluating = False

    def epoch_metrics(self) -> dict:
        """Per task (ragged lists, in variant order): the teacher's sampling distribution
        (``mrcl_distribution``) and mastering rates (``mrcl_mastering``); {} without teachers."""
        if self.curriculum != "mrcl":
            return {}
        return {
            "mrcl_distribution": [tch.distribution().tolist() for tch in self.teachers],
            "mrcl_mastering": [tch.mastering_rates().tolist() for tch in self.teachers],
        }

    # ------------------------------------------------------------------------------ checkpoints

    def get_state(self) -> dict:
        """The whole state, JSON-serialisable (outside `evaluation()`; RuntimeError inside).

        ``format`` (`STATE_FORMAT`); what must match on restore: ``task_names``,
        ``curriculum``, ``seed``, ``variants``; the adapter's own state: ``rng`` (the variant
        sampler's bit generator state, a JSON string), ``seeded`` ([T][V] bool), ``variant``
        ([T] int), ``return`` ([T] float, the running episode returns), ``ready`` and
        ``eval_episode`` ([T] bool), ``teachers`` ([T] `MasteringRateTeacher.state_dict` or
        None); ``envs``: [T][V] `snapshot.snapshot` blobs (base64) of every variant's gym env,
        its grid, agent, step count and RNG included.
        """
        self._check_open()
        if self._evaluating:
            raise RuntimeError("get_state() inside evaluation(): save the state outside it")
        return {
            "format": STATE_FORMAT,
            **self._identity(),
            "rng": json.dumps(self._rng.bit_generator.state),
            "seeded": [[bool(x) for x in row] for row in self._seeded],
            "variant": self._variant.tolist(),
            "return": self._return.tolist(),
            "ready": self._ready.tolist(),
            "eval_episode": self._eval_episode.tolist(),
            "teachers": [None if tch is None else tch.state_dict() for tch in self.teachers],
            "envs": snapshot_envs(self._envs),
        }

    def set_state(self, state: dict) -> None:
        """Restore `get_state` output of an env with the same tasks, curriculum, seed and
        variants; ValueError, naming what does not fit, before anything changes."""
        self._check_open()
        if self._evaluating:
            raise RuntimeError("set_state() inside evaluation()")
        shape = [len(chain) for chain in self.variants]
        variant, rng = check_state(state, self._identity(), shape, self.num_tasks)
        teachers = restore_teachers(self.teachers, state["teachers"])
        self._envs = restore_envs(self._envs, state["envs"])
        self.teachers, self._rng = teachers, rng
        self._seeded = [[bool(x) for x in row] for row in state["seeded"]]
        self._variant = variant
        self._return = np.array(state["return"], np.float64)
        self._ready = np.array(state["ready"], bool)
        self._eval_episode = np.array(state["eval_episode"], bool)

    def _identity(self) -> dict:
        """What a state must match: task names, curriculum, seed, variants."""
        return {
            "task_names": list(self.task_names),
            "curriculum": self.curriculum,
            "seed": self.seed,
            "variants": [list(chain) for chain in self.variants],
        }

    def close(self) -> None:
        """Close every env; safe to call twice."""
        if not self._closed:
            self._closed = True
            self._close_envs()

    # -------------------------------------------------------------------------------- helpers

    def _reset_one(self, t: int) -> np.ndarray:
        """Pick task ``t``'s next variant (hardest in evaluation, else the teacher's draw) and
        reset its env; the first reset of each env is seeded from (seed, t, variant)."""
        teacher = self.teachers[t]
        if self._evaluating or teacher is None:
            v = len(self.variants[t]) - 1
        else:
            v = teacher.sample(self._rng)
        seed = None
        if not self._seeded[t][v]:
            seed = int(np.random.SeedSequence([self.seed, t, v]).generate_state(1)[0])
            self._seeded[t][v] = True
        obs, _ = self._envs[t][v].reset(seed=seed)
        self._variant[t] = v
        self._return[t] = 0.0
        self._ready[t] = True
        self._eval_episode[t] = self._evaluating
        return encode_observation(obs)

    def _step_one(self, t: int, action: int) -> tuple:
        """Step task ``t``; on an episode end feed its teacher (training only) and reset it."""
        obs, reward, terminated, truncated, _ = self._envs[t][self._variant[t]].step(action)
        reward, terminated, truncated = float(reward), bool(terminated), bool(truncated)
        self._return[t] += reward
        next_obs = encode_observation(obs)
        success = 1.0 if terminated and reward > 0 else 0.0
        if terminated or truncated:
            teacher = self.teachers[t]
            if teacher is not None and not self._evaluating:
                teacher.update(int(self._variant[t]), self._return[t])
            obs_out = self._reset_one(t)
        else:
            obs_out = next_obs.copy()
        return obs_out, next_obs, reward, terminated, truncated, success

    def _check_action(self, t: int, action: np.ndarray) -> None:
        a = int(action)
        if not (0 <= a < self.act_dim and self._mask[t, a]):
            valid = np.flatnonzero(self._mask[t]).tolist()
            raise ValueError(
                f"action {a} is not valid for task {t} ({self.task_names[t]}); valid: {valid}"
            )

    def _check_ready(self, tasks) -> None:
        never = [t for t in tasks if not self._ready[t]]
        if never:
            raise RuntimeError(f"call reset() or reset_task() first (tasks never reset: {never})")
        other = [t for t in tasks if self._eval_episode[t] != self._evaluating]
        if other:
            if self._evaluating:
                kind, where = "training", "inside evaluation()"
            else:
                kind, where = "evaluation", "after leaving evaluation()"
            raise RuntimeError(
                f"tasks {other} are running {kind} episodes: call reset() or reset_task() "
                f"{where} first, so training and evaluation episodes never mix"
            )

    def _close_envs(self) -> None:
        for envs in self._envs:
            for env in envs:
                env.close()
