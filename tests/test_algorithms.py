"""Every `ALGO` through the same trainer: a short run, its records, an exact resume, and the
trainer's first update against the agent's own.

These drive the real trainer loops, so they run jitted even under `JAX_DISABLE_JIT=1` (as
`test_resume.py` does); the algorithms' pure functions have their own tests, jit off and on.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FakeTaskEnv, tiny_train_config
from jax.experimental.compilation_cache import compilation_cache

from camrl_jax.baselines.networks import make_task_conditioned_networks
from camrl_jax.baselines.shared_sac import make_shared_sac
from camrl_jax.baselines.softmodule import make_softmodule_networks
from camrl_jax.baselines.yolor import make_yolor_networks
from camrl_jax.checkpoint import Checkpointer, abstract
from camrl_jax.config import ALGOS, ACConfig, ConfigError, validate
from camrl_jax.train import WALL_CLOCK_FIELDS, build_parts, checkpoint_arrays, run_parts, train

BASELINES = tuple(a for a in ALGOS if a not in ("camrl", "sac"))
# The shared networks of each shared-network baseline, `(act_dim, T, hidden, log_std_range)`:
# their agents are built here by hand, not by `make_agent`.
SHARED_NETWORKS = {
    "mtsac": make_task_conditioned_networks,
    "mhsac": functools.partial(make_task_conditioned_networks, heads=True),
    "softmodule": make_softmodule_networks,
    "yolor": make_yolor_networks,
}


def read_metrics(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def tiny(algo: str, **changes):
    base = {"algo": algo, "epochs": 1, "ac": ACConfig(n_steps=2), "replay_capacity": 64}
    return tiny_train_config(**{**base, **changes})


@pytest.fixture(autouse=True)
def jitted():
    with jax.disable_jit(False):
        yield


@pytest.fixture(scope="module", autouse=True)
def compile_each_program_once(tmp_path_factory):
    """A persistent compilation cache for this module, unless one is set (`make test` sets one
    for the whole session): a run, its two halves and the agent's update called directly
    compile the same programs (new closures each time, so the in-memory caches miss),
    and compiling them (the update step above all: about 30 s for Soft Modularization on a
    loaded 2-core machine) is most of each run."""
    if jax.config.jax_compilation_cache_dir:
        yield
        return
    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_entry_size_bytes",
        "jax_persistent_cache_min_compile_time_secs",
    )
    saved = {name: getattr(jax.config, name) for name in names}
    compilation_cache.set_cache_dir(str(tmp_path_factory.mktemp("compilation_cache")))
    # every program, as `make test` does: by default only those compiling for 1 s or more
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    compilation_cache.reset_cache()
    yield
    for name, value in saved.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()


@pytest.mark.parametrize("algo", BASELINES)
def test_resumed_baseline_run_equals_the_uninterrupted_one(tmp_path, algo):
    """Two epochs in one go (their records: per-task metrics, env steps) against one epoch, a
    new process-like run, one more epoch; for the shared-network baselines, the first update
    of the uninterrupted run against the agent's (`assert_first_update_is_the_agents`)."""
    full = tmp_path / "full"
    with build_parts(tiny(algo, epochs=2, out=str(full)), FakeTaskEnv()) as parts:
        like, initial = abstract(checkpoint_arrays(parts)), parts.learner.state
        first = record_first_update(parts.learner) if algo in SHARED_NETWORKS else None
        run_parts(parts, full)
    for epoch, record in enumerate(read_metrics(full)):
        assert record["mode"] == "parallel"
        assert record["env_steps"] == (0 if algo == "ac" else 16) + 8 * (epoch + 1)
        for key in ("critic_loss", "actor_loss", "train_return", "eval_return"):
            assert len(record[key]) == 3 and np.isfinite(record[key]).all(), key
    config = json.loads((full / "config.json").read_text())
    assert config["config"]["algo"] == algo
    cut = tmp_path / "cut"
    train(tiny(algo, epochs=1, out=str(cut)), env=FakeTaskEnv())
    train(tiny(algo, epochs=2, out=str(cut)), env=FakeTaskEnv())
    strip = lambda records: [
        {k: v for k, v in r.items() if k not in WALL_CLOCK_FIELDS} for r in records
    ]
    assert strip(read_metrics(cut)) == strip(read_metrics(full))
    with Checkpointer(full) as a, Checkpointer(cut) as b:
        left, right = a.restore(None, like)[0], b.restore(None, like)[0]
    assert jax.tree.structure(left) == jax.tree.structure(like)
    for x, y in zip(jax.tree.leaves(left), jax.tree.leaves(right)):
        np.testing.assert_array_equal(host(x), host(y))
    if algo in SHARED_NETWORKS:
        cfg, env = parts.cfg, parts.ctx.env
        log_std_range = (cfg.sac.log_std_min, cfg.sac.log_std_max)
        networks = SHARED_NETWORKS[algo](env.act_dim, 3, cfg.sac.hidden, log_std_range)
        agent = make_shared_sac(cfg.sac, env.obs_dim, env.act_dim, 3, networks)
        assert_first_update_is_the_agents(cfg, initial, first, agent)


def record_first_update(learner) -> dict:
    """Wrap the learner's jitted update call so that its first call is kept: the state and
    key it got, the replay buffer (a copy: the next insert donates it) and the state it gave."""
    update, first = learner._update, {}

    def recording(state, replay, key):
        new_state, metrics = update(state, replay, key)
        if not first:
            replay_copy = jax.tree.map(jnp.copy, replay)
            first.update(state=state, replay=replay_copy, key=key, new_state=new_state)
        return new_state, metrics

    learner._update = recording
    return first


def assert_first_update_is_the_agents(cfg, initial, first: dict, agent) -> None:
    """The run's first update call (after the prefill and the first chunk's insert: on its
    initial state) equals, bitwise, `agent.make_update(batch_size, update_every *
    updates_per_step)` called directly on the run's initial state and that buffer with the
    key its seed gives: `fold_in(split(key(seed), 3)[2], 0)` (init, acting and update keys;
    update call 0)."""
    shape = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype), tree)
    own = jax.eval_shape(functools.partial(agent.init, num_tasks=3), jax.random.key(0))
    assert shape(initial) == shape(own)  # the run built this agent's networks
    assert cfg.overlap and first["state"] is initial  # (with overlap it is not donated)
    np.testing.assert_array_equal(first["replay"].size, [cfg.prefill + cfg.update_every] * 3)
    key = jax.random.fold_in(jax.random.split(jax.random.key(cfg.seed), 3)[2], 0)
    np.testing.assert_array_equal(host(first["key"]), host(key))
    update = agent.make_update(cfg.sac.batch_size, cfg.update_every * cfg.updates_per_step)
    expected, _ = jax.jit(update)(initial, first["replay"], key)
    assert int(expected.steps) == 4  # update_every=4 steps, one per env step
    leaves = jax.tree_util.tree_leaves_with_path(first["new_state"])
    assert jax.tree.structure(first["new_state"]) == jax.tree.structure(expected)
    for (path, x), y in zip(leaves, jax.tree.leaves(expected)):
        np.testing.assert_array_equal(host(x), host(y), err_msg=jax.tree_util.keystr(path))


def host(leaf):
    """A leaf as a numpy array (typed PRNG keys, such as PCGrad's, as their key data)."""
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return np.asarray(leaf)


def test_shared_network_agents_replicate_and_stacked_ones_split(tmp_path):
    env = FakeTaskEnv()
    shared = build_parts(tiny("mtsac"), env).learner.state
    stacked = build_parts(tiny("sac"), FakeTaskEnv()).learner.state
    assert shared.log_alpha.shape == (3,)
    for leaf in jax.tree.leaves(shared.actor_params):
        assert leaf.sharding.is_fully_replicated
    for leaf in jax.tree.leaves(stacked.actor_params):
        assert leaf.shape[0] == 3


def test_bad_algorithm_and_ac_rollout_are_refused():
    with pytest.raises(ConfigError, match=r"unknown algorithm 'maml'; valid choices: camrl, sac"):
        validate(tiny("maml"))
    with pytest.raises(ConfigError, match=r"ac\.n_steps=3; it must divide update_every=4"):
        validate(tiny("ac", ac=ACConfig(n_steps=3)))


@pytest.mark.parametrize("algo", ["sac", "camrl", "distral", "ac"])
def test_init_shared_starts_every_task_from_the_same_parameters(algo):
    """`init=shared` (the default, SPEC section 1): all T rows of every parameter leaf of the
    per-task networks are equal before the first update; `init=independent`: they differ."""
    from camrl_jax.algorithms import make_learner

    env = FakeTaskEnv(num_tasks=3)
    for init in ("shared", "independent"):
        cfg = tiny_train_config(algo=algo, init=init)
        learner = make_learner(cfg, env)
        state = learner.init(jax.random.key(0), 3, None)
        tasks = state.tasks if algo == "distral" else state
        leaves = jax.tree.leaves((tasks.actor_params, tasks.critic_params))
        same = [bool(np.all(np.asarray(x) == np.asarray(x)[:1])) for x in leaves]
        kernels = [x for x in leaves if x.ndim >= 3]  # weight matrices, not zero biases
        assert (
            all(same)
            if init == "shared"
            else not all(np.all(np.asarray(x) == np.asarray(x)[:1]) for x in kernels)
        )
