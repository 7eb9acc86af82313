"""Every `ALGO` through the same trainer: a short run, its records, and an exact resume.

These drive the real trainer loops, so they run jitted even under `JAX_DISABLE_JIT=1` (as
`test_resume.py` does); the algorithms' pure functions have their own tests, jit off and on.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from conftest import FakeTaskEnv, tiny_train_config

from camrl_jax.checkpoint import Checkpointer
from camrl_jax.config import ALGOS, ACConfig, ConfigError, validate
from camrl_jax.train import WALL_CLOCK_FIELDS, make_trainer, train

BASELINES = tuple(a for a in ALGOS if a not in ("camrl", "sac"))
RESUMED = ("ac", "pcgrad", "distral")  # their short runs are in the resume test


def read_metrics(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def tiny(algo: str, **changes):
    base = {"algo": algo, "epochs": 1, "ac": ACConfig(n_steps=2), "replay_capacity": 64}
    return tiny_train_config(**{**base, **changes})


@pytest.fixture(autouse=True)
def jitted():
    with jax.disable_jit(False):
        yield


@pytest.mark.parametrize("algo", [a for a in BASELINES if a not in RESUMED])
def test_every_baseline_trains_evaluates_and_logs_per_task_metrics(tmp_path, algo):
    run_dir = train(tiny(algo, out=str(tmp_path / algo)), env=FakeTaskEnv())
    (record,) = read_metrics(run_dir)
    assert record["mode"] == "parallel"
    assert record["env_steps"] == (0 if algo == "ac" else 16) + 8
    for key in ("critic_loss", "actor_loss", "train_return", "eval_return"):
        assert len(record[key]) == 3 and np.isfinite(record[key]).all(), key
    config = json.loads((run_dir / "config.json").read_text())
    assert config["config"]["algo"] == algo


@pytest.mark.parametrize("algo", RESUMED)
def test_resumed_baseline_run_equals_the_uninterrupted_one(tmp_path, algo):
    """Two epochs in one go against one epoch, a new process-like trainer, one more epoch."""
    full = train(tiny(algo, epochs=2, out=str(tmp_path / "full")), env=FakeTaskEnv())
    for record in read_metrics(full):
        for key in ("critic_loss", "actor_loss", "train_return", "eval_return"):
            assert len(record[key]) == 3 and np.isfinite(record[key]).all(), key
    cut = tmp_path / "cut"
    train(tiny(algo, epochs=1, out=str(cut)), env=FakeTaskEnv())
    train(tiny(algo, epochs=2, out=str(cut)), env=FakeTaskEnv())
    strip = lambda records: [
        {k: v for k, v in r.items() if k not in WALL_CLOCK_FIELDS} for r in records
    ]
    assert strip(read_metrics(cut)) == strip(read_metrics(full))
    like = make_trainer(tiny(algo, epochs=2), FakeTaskEnv()).checkpoint_arrays()
    with Checkpointer(full) as a, Checkpointer(cut) as b:
        left, right = a.restore(None, like)[0], b.restore(None, like)[0]
    assert jax.tree.structure(left) == jax.tree.structure(like)
    for x, y in zip(jax.tree.leaves(left), jax.tree.leaves(right)):
        np.testing.assert_array_equal(host(x), host(y))


def host(leaf):
    """A leaf as a numpy array (typed PRNG keys, such as PCGrad's, as their key data)."""
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return np.asarray(leaf)


def test_shared_network_agents_replicate_and_stacked_ones_split(tmp_path):
    env = FakeTaskEnv()
    shared = make_trainer(tiny("mtsac"), env)
    stacked = make_trainer(tiny("sac"), FakeTaskEnv())
    assert shared.state.log_alpha.shape == (3,)
    for leaf in jax.tree.leaves(shared.state.actor_params):
        assert leaf.sharding.is_fully_replicated
    for leaf in jax.tree.leaves(stacked.state.actor_params):
        assert leaf.shape[0] == 3


def test_bad_algorithm_and_ac_rollout_are_refused():
    with pytest.raises(ConfigError, match=r"unknown algorithm 'maml'; valid choices: camrl, sac"):
        validate(tiny("maml"))
    with pytest.raises(ConfigError, match=r"ac\.n_steps=3; it must divide update_every=4"):
        validate(tiny("ac", ac=ACConfig(n_steps=3)))
