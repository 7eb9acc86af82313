"""The on-device epoch (Brax) against the host-driven one: same state in, same parameters out.

Runs jitted even under JAX_DISABLE_JIT=1: brax unrolls its physics substeps in Python when jit
is disabled, which makes one eager step take about 10 s (see tests/test_envs_brax.py). The
cheetah-vel env has a 3-step episode so that auto-resets happen inside the epoch.
"""

from __future__ import annotations

import copy

import jax
import numpy as np
import pytest
from conftest import tiny_train_config

from camrl_jax.camrl.trainer import CAMRLTrainer
from camrl_jax.config import CAMRLConfig
from camrl_jax.device_train import OnDeviceCAMRLTrainer, OnDeviceTrainer
from camrl_jax.envs.brax import make_brax_env
from camrl_jax.train import Trainer, make_trainer

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("brax")]  # one worker compiles Brax


@pytest.fixture(autouse=True)
def _jit_on():
    with jax.disable_jit(False):
        yield


def cfg(**changes):
    camrl = CAMRLConfig(warmup_epochs=0, always_curriculum=True, fw_iters=2, mutual_pairs=0)
    base = dict(tasks="cheetah-vel", steps_per_epoch=4, update_every=2, prefill=8, camrl=camrl)
    return tiny_train_config(**{**base, **changes})


def assert_close(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-5)


def host_copy(x) -> np.ndarray:
    """A host copy of an array leaf (typed PRNG keys as their key data)."""
    typed_key = jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
    return np.array(jax.random.key_data(x) if typed_key else x)


def pair(host_cls, device_cls, config):
    """A host-driven and an on-device trainer; the host one starts from the device one's
    prefilled buffer and env state (their prefills draw random actions differently)."""
    device = device_cls(config, make_brax_env("cheetah-vel", seed=0, episode_length=3))
    host = host_cls(config, make_brax_env("cheetah-vel", seed=0, episode_length=3))
    device.prefill()
    host.replay = jax.tree.map(lambda x: x.copy(), device.replay)
    host.env.env_state = jax.tree.map(lambda x: x.copy(), device.env.env_state)
    host.env._key = device.env._key
    host.obs = np.array(host.env.env_state.obs)
    host.env_steps = device.env_steps
    host.stats = copy.deepcopy(device.stats)  # the episodes running since the prefill
    return host, device


def test_on_device_parallel_epoch_equals_the_host_driven_epoch():
    # The on-device epoch acts with the newest parameters, as the host loop without overlap.
    host, device = pair(Trainer, OnDeviceTrainer, cfg(algo="sac", overlap=False))
    rec_host, rec_device = host.train_epoch(0), device.train_epoch(0)
    assert_close(host.state, device.state)
    assert_close(host.replay, device.replay)
    assert_close(host.env.env_state.obs, device.env.env_state.obs)
    np.testing.assert_allclose(rec_host["critic_loss"], rec_device["critic_loss"], rtol=2e-4)
    np.testing.assert_allclose(rec_host["train_return"], rec_device["train_return"], rtol=2e-4)
    assert (host.act_calls, host.update_calls) == (device.act_calls, device.update_calls)


def test_on_device_curriculum_epoch_equals_the_host_driven_epoch():
    host, device = pair(CAMRLTrainer, OnDeviceCAMRLTrainer, cfg(algo="camrl"))
    rec_host, rec_device = host.train_epoch(0), device.train_epoch(0)
    assert rec_host["mode"] == rec_device["mode"] == "curriculum"
    assert rec_host["order"] == rec_device["order"]
    assert_close(host.state, device.state)
    assert_close(host.replay, device.replay)
    np.testing.assert_allclose(rec_host["train_return"], rec_device["train_return"], rtol=2e-4)


def test_brax_suites_train_on_device_by_default():
    env = make_brax_env("cheetah-vel", seed=0, episode_length=3)
    trainer = make_trainer(cfg(algo="sac"), env)
    assert isinstance(trainer, OnDeviceTrainer)
    assert type(make_trainer(cfg(algo="sac", on_device=False), env)) is Trainer


def test_on_device_evaluation_equals_the_host_evaluation_and_leaves_training_alone():
    host, device = pair(Trainer, OnDeviceTrainer, cfg(algo="sac"))
    key, state = device.env._key, jax.tree.map(host_copy, device.env.env_state)
    on_device = device.evaluate(2)
    on_host = host.evaluate(2)
    for a, b in zip(on_device, on_host):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-5)
    assert on_device[0].shape == (10,) and np.isfinite(on_device[0]).all()
    # the training episodes continue where they were, with the same reset key
    np.testing.assert_array_equal(jax.random.key_data(device.env._key), jax.random.key_data(key))
    for x, y in zip(jax.tree.leaves(device.env.env_state), jax.tree.leaves(state)):
        np.testing.assert_array_equal(host_copy(x), y)
    np.testing.assert_array_equal(jax.random.key_data(host.env._key), jax.random.key_data(key))
    np.testing.assert_allclose(host.obs, state.obs, rtol=1e-6)
