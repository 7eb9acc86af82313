"""Shared test helpers: tiny configs (T=3, batch 8, hidden 16) and a fake multi-task env, and the
two variants of every `pure` test.

`make test` runs the suite with jit disabled (the user's requirement: every op dispatches
alone). Each test marked `pure` runs twice in that one session: `[eager]` as it is, and `[jit]`
inside `jax.disable_jit(False)`, so the pure functions are also checked compiled. A test marked
`jitted` enables jit itself (a trace count means nothing without it) and runs once.
"""

from __future__ import annotations

import contextlib
import os

import jax
import numpy as np
import pytest

from camrl_jax.config import SACConfig, TrainConfig
from camrl_jax.envs.base import StepResult, TaskEnv

# XLA compiles every op of an op-by-op test on its first use (a single op takes tens of
# milliseconds), and compiling is most of the suite's time. These flags make XLA's CPU compiler
# about twice as fast: no LLVM optimisation, and the classic elemental emitters instead of the
# fusion emitters. The suite compares results with each other and with recorded outputs; it
# never times anything. XLA rounds some results differently with them (reference outputs are
# recorded with the flags they ran under). Read when JAX starts its backend, not on import: set
# when pytest starts, before any test uses JAX; the test subprocesses inherit them.
FAST_COMPILE_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
    "--xla_cpu_use_fusion_emitters=false"
)


def use_fast_compile_flags() -> None:
    """Add `FAST_COMPILE_FLAGS` to `XLA_FLAGS` (once)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FAST_COMPILE_FLAGS not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAGS}".strip()


def pytest_configure(config):
    use_fast_compile_flags()


TINY_SAC = SACConfig(hidden=(16, 16), batch_size=8)
JIT_VARIANTS = ("eager", "jit")


def pytest_generate_tests(metafunc):
    """Every `pure` test (not `jitted`) in its `JIT_VARIANTS`, see the module docstring."""
    definition = metafunc.definition
    if definition.get_closest_marker("pure") and not definition.get_closest_marker("jitted"):
        metafunc.parametrize("jit_variant", JIT_VARIANTS, indirect=True)


# The costliest files first (worker-seconds measured with --durations), so that the two
# pytest-xdist workers, each given whole files (`--dist loadfile`, Makefile), end together; the
# rest in file order.
HEAVIEST_FIRST = (
    "test_resume", "test_sharding", "test_reference_outputs", "test_algorithms", "test_sac",
    "test_evaluate", "test_envs_brax", "test_ac", "test_shared_sac", "test_loop_device",
    "test_train", "test_envs_metaworld", "test_envs_ravens", "test_imitation", "test_figures",
    "test_distral", "test_softmodule",
    "test_camrl_schedule", "test_curriculum", "test_env_state", "test_sac_discrete",
    "test_run_outputs", "test_cli", "test_frank_wolfe", "test_worker_restart", "test_checkpoint",
)  # fmt: skip


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))


@pytest.fixture(autouse=True)
def jit_variant(request):
    """Runs a `pure` test op by op (`eager`) or jitted (`jit`), any other test as it is. Autouse,
    so that it is in every test's fixture closure: pytest never sets up a fixture that only
    `pytest_generate_tests` names, and every `[jit]` variant then ran op by op too."""
    variant = getattr(request, "param", None)
    if variant is None:
        yield None
        return
    with jax.disable_jit(variant == "eager"):
        yield variant


def task(tree, t):
    """Task `t`'s slice of a `[T, ...]`-stacked pytree."""
    return jax.tree.map(lambda x: x[t], tree)


def tiny_train_config(**changes) -> TrainConfig:
    """A run of seconds: sac (CAMRL's tests ask for it), 2 epochs of 8 steps on mt3's names."""
    base = dict(
        tasks="mt3",
        algo="sac",
        epochs=2,
        steps_per_epoch=8,
        prefill=16,
        update_every=4,
        eval_every=1,
        eval_episodes=1,
        final_eval_episodes=1,
        envs="sync",
        progress=False,
        sac=TINY_SAC,
    )
    return TrainConfig(**{**base, **changes})


class FakeTaskEnv(TaskEnv):
    """T deterministic linear systems with a time limit; `nan_after` injects a NaN reward into
    task 1 after that many steps; `tasks` keeps a block of the T tasks (a process's share).
    `evaluating` says whether the steps are an evaluation's (inside `evaluation()`)."""

    evaluating = False

    @contextlib.contextmanager
    def evaluation(self):
        self.evaluating = True
        try:
            yield
        finally:
            self.evaluating = False

    def __init__(
        self, num_tasks=3, obs_dim=5, act_dim=2, horizon=6, seed=0, nan_after=None, tasks=None
    ):
        tasks = slice(None) if tasks is None else tasks
        self.all_task_names = tuple(f"fake-{i}" for i in range(num_tasks))
        self.task_names = self.all_task_names[tasks]
        self._rows = np.arange(num_tasks)[tasks]  # global task indices
        self.num_tasks, self.obs_dim, self.act_dim = len(self.task_names), obs_dim, act_dim
        self.action_low = -np.ones(act_dim, np.float32)
        self.action_high = np.ones(act_dim, np.float32)
        self.max_episode_steps, self.discrete = horizon, False
        rng = np.random.default_rng(seed)
        mix = rng.normal(size=(num_tasks, act_dim, obs_dim)).astype(np.float32) * 0.1
        self._mix, self._start = mix[tasks], rng.normal(size=(num_tasks, obs_dim))[tasks]
        self._start = self._start.astype(np.float32)
        self._nan_after, self._calls = nan_after, 0
        self.reset()

    def reset(self):
        self._obs, self._t = self._start.copy(), np.zeros(self.num_tasks, int)
        return self._obs.copy()

    def step(self, actions):
        return self._advance(np.arange(self.num_tasks), np.asarray(actions))

    def _advance(self, tasks, actions):
        self._calls += 1
        mix, obs = self._mix[tasks], self._obs[tasks]
        next_obs = (0.9 * obs + np.einsum("ta,tao->to", actions, mix)).astype(np.float32)
        reward = -np.square(next_obs).sum(-1).astype(np.float32)
        if self._nan_after is not None and self._calls > self._nan_after:
            reward[self._rows[tasks] == 1] = np.nan
        self._t[tasks] += 1
        truncated = self._t[tasks] >= self.max_episode_steps
        obs = np.where(truncated[:, None], self._start[tasks], next_obs).astype(np.float32)
        self._obs[tasks], self._t[tasks] = obs, np.where(truncated, 0, self._t[tasks])
        success = (reward > -1.0).astype(np.float32)
        terminated = np.zeros(len(tasks), bool)
        return StepResult(obs.copy(), next_obs, reward, terminated, truncated, success)

    def reset_task(self, t):
        self._obs[t], self._t[t] = self._start[t], 0
        return self._obs[t].copy()

    def step_task(self, t, action):
        result = self._advance(np.array([t]), np.asarray(action)[None])
        return StepResult(*(x[0] for x in result))

    def get_state(self):
        return {"obs": self._obs.tolist(), "t": self._t.tolist(), "calls": self._calls}

    def set_state(self, state):
        self._obs = np.array(state["obs"], np.float32)
        self._t, self._calls = np.array(state["t"]), state["calls"]

    def close(self):
        pass


@pytest.fixture
def fake_env():
    return FakeTaskEnv()


def assert_bitwise_equal(a, b) -> None:
    """Two pytrees of host arrays: the same structure, dtypes, shapes and bits (NaN too)."""
    leaves_a = jax.tree_util.tree_leaves_with_path(a)
    leaves_b = jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for (path, x), y in zip(leaves_a, leaves_b):
        assert x.dtype == y.dtype and x.shape == y.shape, jax.tree_util.keystr(path)
        assert np.array_equal(x, y, equal_nan=True), jax.tree_util.keystr(path)
