"""CAMRL end to end on a fake suite: modes, curriculum epochs, B, mutual evaluation, records."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FakeTaskEnv, tiny_train_config

from camrl_jax.camrl.trainer import CAMRLTrainer
from camrl_jax.config import CAMRLConfig, preset
from camrl_jax.train import train


def camrl_config(**camrl_changes):
    camrl = CAMRLConfig(**{"warmup_epochs": 1, "fw_iters": 3, **camrl_changes})
    return tiny_train_config(algo="camrl", camrl=camrl, steps_per_epoch=4, update_every=2)


class StepCounter(FakeTaskEnv):
    """Counts steps per task; full steps can be forbidden (curriculum trains one env)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.task_steps = np.zeros(self.num_tasks, int)
        self.forbid_full_step = False

    def step(self, actions):
        assert not self.forbid_full_step, "curriculum mode stepped every environment"
        self.task_steps += 1
        return super().step(actions)

    def step_task(self, t, action):
        self.task_steps[t] += 1
        return super().step_task(t, action)


def test_curriculum_epoch_trains_each_task_alone_for_k_steps():
    """(With the embedding similarity; the end-to-end run below uses the critic cosine.)"""
    env = StepCounter()
    config = camrl_config(always_curriculum=True, similarity="embedding")
    trainer = CAMRLTrainer(config, env=env)
    trainer.prefill()
    env.task_steps[:] = 0
    env.forbid_full_step = True
    record = trainer.curriculum_epoch()
    np.testing.assert_array_equal(env.task_steps, trainer.cfg.steps_per_epoch)
    assert sorted(record["order"]) == [0, 1, 2]
    assert record["mode"] == "curriculum" and len(record["positions"]) == 3
    assert np.isfinite(record["actor_loss"]).all() and len(record["critic_loss"]) == 3


def test_single_task_transitions_chain_obs_to_next_obs():
    trainer = CAMRLTrainer(camrl_config(), env=FakeTaskEnv(horizon=50))
    batch = trainer.collect_task(1, 5)
    assert batch.obs.shape == (5, 5) and batch.action.shape == (5, 2)
    np.testing.assert_allclose(batch.next_obs[:-1], batch.obs[1:])
    assert not np.allclose(batch.obs[0], batch.obs[1])
    np.testing.assert_allclose(trainer.obs[1], batch.next_obs[-1])


def test_end_to_end_records_modes_order_terms_and_a_feasible_b(tmp_path):
    cfg = camrl_config(always_curriculum=True).replace(out=str(tmp_path / "run"), epochs=2)
    run_dir = train(cfg, env=FakeTaskEnv())
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["mode"] for r in records] == ["parallel", "curriculum"]
    for r in records:
        assert r["i_mul"] >= 0.0 and len(r["i_mul_terms"]) == 3
        assert len(r["mutual_pairs"]) == 3 and r["mutual_eval_steps"] > 0
    last = records[-1]
    B = np.array(last["transfer"])
    np.testing.assert_array_equal(np.diag(B), 1.0)
    off = B - np.eye(3)
    assert not np.allclose(off, 0.0)
    assert (off >= -1e-7).all() and (off.sum(axis=1) <= cfg.camrl.radius + 1e-6).all()
    for position in last["positions"]:
        assert len(position["terms"]) == 6 and len(position["lambdas"]) == 6
        assert len(position["gaps"]) == cfg.camrl.fw_iters
        assert len(position["candidates"]) == 3
    performance = np.array(last["performance"], dtype=float)
    assert np.isfinite(performance).sum() >= 2


def test_mode_follows_the_indicator_draw():
    trainer = CAMRLTrainer(camrl_config(), env=FakeTaskEnv())
    trainer.prefill()
    trainer.train_epoch(0)  # warm-up: always parallel
    draws = np.random.default_rng([0, 1])  # the trainer's mode RNG, same seed
    for epoch in (1,):
        u = draws.uniform()
        record = trainer.train_epoch(epoch)
        assert record["mode"] == ("curriculum" if u < record["i_mul"] else "parallel")


def test_presets_and_their_errors():
    assert preset("amrl").zero_lambdas == (2, 3, 4) and preset("amrl").always_curriculum
    assert preset("d0").d == 0.0 and preset("a_inf").a == float("inf")
    with pytest.raises(ValueError, match="valid choices: default, paper, no_mode_switch, amrl"):
        preset("nope")


def test_prior_mt10_needs_its_tasks():
    with pytest.raises(ValueError, match="prior 'mt10' has no rank for task"):
        CAMRLTrainer(camrl_config(prior="mt10"), env=FakeTaskEnv())


def test_position_step_compiles_once_over_a_real_run():
    """Jitted run: curriculum epochs separated by parallel ones and mutual evaluations keep
    one compilation of the position step (its inputs keep their shapes and shardings)."""
    import jax

    with jax.disable_jit(False):
        trainer = CAMRLTrainer(camrl_config(always_curriculum=True), env=FakeTaskEnv())
        trainer.prefill()
        for epoch in range(3):
            trainer.train_epoch(epoch)
        assert trainer._position.trace_counter.n == 1 and trainer._position._cache_size() == 1


def test_mutual_evaluation_leaves_the_training_episodes_bit_identical():
    """SPEC section 7: the evaluated tasks' env state, observations and running episode
    statistics are restored after the pairs' episodes."""
    env = FakeTaskEnv(horizon=50)
    trainer = CAMRLTrainer(camrl_config(), env=env)
    trainer.prefill()
    trainer.parallel_epoch()  # mid-episode: 4 steps into 50-step episodes
    before = (env.get_state(), trainer.obs.copy(), list(trainer.stats.running))
    record = trainer.mutual_evaluation()
    assert record["mutual_eval_steps"] == 3 * 2 * 50  # every episode ran to its time limit
    state, obs, running = env.get_state(), trainer.obs, list(trainer.stats.running)
    assert state["obs"] == before[0]["obs"] and state["t"] == before[0]["t"]
    np.testing.assert_array_equal(obs, before[1])
    assert running == before[2]


def test_single_task_camrl_is_sac_record_for_record(tmp_path):
    """SPEC section 6, T = 1: every epoch is parallel, so CAMRL trains exactly like SAC (two
    real runs, jitted)."""
    import jax

    records = {}
    for algo in ("camrl", "sac"):
        cfg = camrl_config(always_curriculum=True).replace(
            algo=algo, epochs=3, out=str(tmp_path / algo)
        )
        with jax.disable_jit(False):
            run_dir = train(cfg, env=FakeTaskEnv(num_tasks=1))
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        records[algo] = [json.loads(x) for x in lines]
    shared = ("train_return", "critic_loss", "actor_loss", "eval_return", "actor_sq_norm")
    for camrl, sac in zip(records["camrl"], records["sac"], strict=True):
        assert camrl["mode"] == "parallel"
        for key in shared:
            assert camrl[key] == sac[key], key
