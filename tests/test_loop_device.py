"""The on-device env loop (`camrl_jax.loop.device`) against the host-stepped one: same state in,
same parameters out.

The equality tests run on `fake_device_env` (a tiny pure-JAX `DeviceEnv` behind `BraxTaskEnv`,
3-step episodes and task 0 terminating, so auto-resets happen inside an epoch): the on-device
code is the same for any pure `device_env`, and this one costs neither Brax's compilation nor
its eager steps (~10 s each). The real-Brax check of the loop choice is in
tests/test_envs_brax.py, with the other tests that compile Brax.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import json

import jax
import numpy as np
import pytest
from conftest import assert_bitwise_equal, tiny_train_config
from fake_device_env import fake_device_task_env

from camrl_jax.checkpoint import Checkpointer, abstract
from camrl_jax.config import CAMRLConfig
from camrl_jax.train import WALL_CLOCK_FIELDS, build_parts, checkpoint_arrays, train


@pytest.fixture(autouse=True)
def _jit_on():
    """Jitted even under JAX_DISABLE_JIT=1: op by op, one host-vs-device epoch pair takes
    minutes (the SAC updates' scans unrolled), jitted seconds."""
    with jax.disable_jit(False):
        yield


@contextlib.contextmanager
def counting_compiles():
    """A Counter of the XLA compilations (by module name, e.g. `jit_epoch`) inside the block."""
    counts = collections.Counter()

    def listener(event, duration, fun_name=None, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            counts[fun_name] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def cfg(**changes):
    """`tiny_train_config` (epochs of 2 chunks of 4 steps after a prefill of 16; 3-step
    episodes) with curriculum-only CAMRL; one config for all, so that the tests share their
    compilations (`make test`'s compilation cache)."""
    camrl = CAMRLConfig(warmup_epochs=0, always_curriculum=True, fw_iters=2, mutual_pairs=0)
    return tiny_train_config(**{"camrl": camrl, "overlap": False, **changes})


def assert_close(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)


def host_copy(x) -> np.ndarray:
    """A host copy of an array leaf (typed PRNG keys as their key data)."""
    typed_key = jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
    return np.array(jax.random.key_data(x) if typed_key else x)


def pair(config):
    """The parts of a host-driven and an on-device run of `config`; the host one starts from the
    device one's prefilled buffer and env state (their prefills draw random actions differently)."""
    device = build_parts(config, fake_device_task_env())
    host = build_parts(config.replace(on_device=False), fake_device_task_env())
    assert (host.loop.kind, device.loop.kind) == ("host", "device")
    device.loop.prefill()
    host.learner.replay = jax.tree.map(lambda x: x.copy(), device.learner.replay)
    host.ctx.env.env_state = jax.tree.map(lambda x: x.copy(), device.ctx.env.env_state)
    host.ctx.env._key = device.ctx.env._key
    host.ctx.obs = np.array(host.ctx.env.env_state.obs)
    host.ctx.env_steps = device.ctx.env_steps
    host.ctx.stats = copy.deepcopy(device.ctx.stats)  # the episodes running since the prefill
    return host, device


def test_on_device_parallel_epoch_equals_the_host_driven_epoch():
    # The on-device epoch acts with the newest parameters, as the host loop without overlap.
    host, device = pair(cfg(algo="sac"))
    rec_host, rec_device = host.schedule.epoch(0), device.schedule.epoch(0)
    # the epoch (rows 16..23) crossed episode ends: task 0 terminated, tasks 1, 2 truncated
    data = device.learner.replay.data
    assert data.terminal[0, 16:24].any() and not data.terminal[1:, 16:24].any()
    assert (data.obs[1:, 17:24] != data.next_obs[1:, 16:23]).any(-1).any(-1).all()
    assert_close(host.learner.state, device.learner.state)
    assert_close(host.learner.replay, device.learner.replay)
    assert_close(host.ctx.env.env_state.obs, device.ctx.env.env_state.obs)
    np.testing.assert_allclose(rec_host["critic_loss"], rec_device["critic_loss"], rtol=2e-4)
    np.testing.assert_allclose(rec_host["train_return"], rec_device["train_return"], rtol=2e-4)
    counters = lambda parts: (parts.ctx.act_calls, parts.ctx.update_calls)
    assert counters(host) == counters(device)


def test_on_device_curriculum_epoch_equals_the_host_driven_epoch():
    host, device = pair(cfg(algo="camrl"))
    rec_host, rec_device = host.schedule.epoch(0), device.schedule.epoch(0)
    assert rec_host["mode"] == rec_device["mode"] == "curriculum"
    assert rec_host["order"] == rec_device["order"]
    assert_close(host.learner.state, device.learner.state)
    assert_close(host.learner.replay, device.learner.replay)
    np.testing.assert_allclose(rec_host["train_return"], rec_device["train_return"], rtol=2e-4)


def test_pure_jax_envs_train_on_device_by_default():
    env = fake_device_task_env()
    kinds = lambda parts: (parts.loop.kind, parts.schedule.kind)
    assert kinds(build_parts(cfg(algo="sac"), env)) == ("device", "parallel")
    assert kinds(build_parts(cfg(algo="camrl"), env)) == ("device", "camrl")
    assert kinds(build_parts(cfg(algo="camrl", on_device=False), env)) == ("host", "camrl")


def test_on_device_evaluation_equals_the_host_evaluation_and_leaves_training_alone():
    host, device = pair(cfg(algo="sac"))
    key, state = device.ctx.env._key, jax.tree.map(host_copy, device.ctx.env.env_state)
    on_device = device.loop.evaluate(2)
    on_host = host.loop.evaluate(2)
    for a, b in zip(on_device, on_host):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-5)
    assert on_device[0].shape == (3,) and np.isfinite(on_device[0]).all()
    # the training episodes continue where they were, with the same reset key
    key_data = jax.random.key_data
    np.testing.assert_array_equal(key_data(device.ctx.env._key), key_data(key))
    for x, y in zip(jax.tree.leaves(device.ctx.env.env_state), jax.tree.leaves(state)):
        np.testing.assert_array_equal(host_copy(x), y)
    np.testing.assert_array_equal(jax.random.key_data(host.ctx.env._key), jax.random.key_data(key))
    np.testing.assert_allclose(host.ctx.obs, state.obs, rtol=1e-6)


def records(run_dir) -> list[dict]:
    """`metrics.jsonl` without the fields that differ between identical runs."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [
        {k: v for k, v in json.loads(line).items() if k not in WALL_CLOCK_FIELDS} for line in lines
    ]


def final_arrays(run_dir, config) -> dict:
    """The arrays of the run's last checkpoint, as numpy."""
    parts = build_parts(config, fake_device_task_env())
    with Checkpointer(run_dir) as checkpointer:
        arrays, _ = checkpointer.restore(None, abstract(checkpoint_arrays(parts)))
    return jax.tree.map(np.asarray, arrays)


def test_on_device_camrl_run_switches_mode_and_resumes_exactly(tmp_path, capsys):
    """CAMRL on device: 2 parallel warm-up epochs, then curriculum epochs, each with mutual
    evaluation and an evaluation. A run stopped after the warm-up and resumed equals the
    uninterrupted one (records, bitwise final arrays), and each on-device function compiles
    once per run. Jitted: a compile count needs jit, and the test compares two runs, not a
    jitted function with its reference. Every evaluation is of 1 episode (`eval_episodes` =
    `final_eval_episodes`), so the short run's last epoch logs what the long run's epoch 1
    does."""
    camrl = CAMRLConfig(
        warmup_epochs=2, always_curriculum=True, fw_iters=2, mutual_pairs=1, mutual_horizon=4
    )
    run = lambda out, epochs: cfg(
        algo="camrl", camrl=camrl, out=str(out), epochs=epochs, replay_capacity=32
    )
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    with counting_compiles() as compiles:
        train(run(whole, 4), fake_device_task_env())
    train(run(parts, 2), fake_device_task_env())
    train(run(parts, 4), fake_device_task_env())  # the same OUT: resumes
    assert f"resuming {parts} after epoch 2" in capsys.readouterr().err
    got = records(whole)
    assert [r["mode"] for r in got] == ["parallel"] * 2 + ["curriculum"] * 2
    assert all(len(r["mutual_pairs"]) == 1 and r["eval_episodes"] == 1 for r in got)
    assert records(parts) == got
    final = final_arrays(whole, run(whole, 4))
    # 16 + 4 * 8 steps per task: the buffer wrapped
    assert final["replay"].size.tolist() == [32] * 3 and final["replay"].pointer[0] == 16
    assert_bitwise_equal(final, final_arrays(parts, run(parts, 4)))
    # 4 prefill chunks, 2 epochs, 6 positions and 4 evaluations: one compilation each
    for name in ("_random_chunk", "_epoch_impl", "train_task", "_evaluate_impl"):
        assert compiles[f"jit({name})"] == 1, name
