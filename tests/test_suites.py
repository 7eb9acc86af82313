"""Short end-to-end runs of every suite through `train` (the acceptance's `EPOCHS=1` runs, tiny)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from conftest import tiny_train_config

from camrl_jax.config import CAMRLConfig
from camrl_jax.envs.minigrid import MiniGridTaskEnv
from camrl_jax.envs.registry import MINIGRID9_TASKS
from camrl_jax.train import train

pytestmark = pytest.mark.slow


def records(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture
def no_evaluation(monkeypatch):
    """Skip the evaluation episodes of a run (its records then hold zeros): these suites'
    episodes run for thousands of steps; `evaluate` itself is tested on every adapter."""
    skip = lambda env, policy, episodes: (np.zeros(env.num_tasks), np.zeros(env.num_tasks))
    monkeypatch.setattr("camrl_jax.loop.host.evaluate", skip)


def test_minigrid_camrl_curriculum_run_with_the_teacher(tmp_path, no_evaluation):
    """Discrete SAC under CAMRL's curriculum mode on three of the MiniGrid tasks with MRCL: the
    epoch trains each task alone, masked actions never reach Dynamic-Obstacles (its adapter
    raises on one), and the teacher's state is logged. The smallest run with a curriculum
    epoch: no warm-up, one epoch after a prefill of one batch (the warm-up's parallel epochs
    are tested on the fake suite). Jitted, as the trainer runs of test_resume.py are (op by op
    it took 36 s, most of it compiling each op). Evaluation is skipped: the hardest variants
    run up to 2560 steps (the adapter tests cover evaluation)."""
    tasks = tuple(MINIGRID9_TASKS[i] for i in (1, 2, 3))  # DoorKey, Dynamic-Obstacles, Empty
    env = MiniGridTaskEnv(tasks, seed=0, curriculum="mrcl")
    camrl = CAMRLConfig(
        warmup_epochs=0, always_curriculum=True, fw_iters=2, mutual_pairs=1, mutual_horizon=3
    )
    cfg = tiny_train_config(
        tasks="minigrid9",
        algo="camrl",
        camrl=camrl,
        epochs=1,
        steps_per_epoch=2,
        update_every=2,
        prefill=8,
        out=str(tmp_path / "mg"),
    )
    with jax.disable_jit(False):
        run = records(train(cfg, env=env))
    assert [r["mode"] for r in run] == ["curriculum"]
    assert sorted(run[0]["order"]) == [0, 1, 2]
    dist = np.array(run[0]["mrcl_distribution"][0])  # DoorKey: 5x5 -> 6x6 -> 8x8 -> 16x16
    assert dist.shape == (4,) and dist.argmax() == 0
    assert np.isfinite(run[0]["actor_loss"]).all()


def test_atari_sac_run_with_the_conv_torso(tmp_path, no_evaluation):
    """Discrete SAC with the paper's conv torso on the ten games (skipped without ale-py).
    Evaluation is skipped: an Atari episode may last 27000 steps."""
    pytest.importorskip("ale_py")
    cfg = tiny_train_config(
        tasks="atari10",
        algo="sac",
        steps_per_epoch=2,
        update_every=2,
        epochs=1,
        out=str(tmp_path / "atari"),
    )
    run = records(train(cfg))
    assert len(run) == 1 and np.isfinite(run[0]["critic_loss"]).all()
    config = json.loads((tmp_path / "atari" / "config.json").read_text())
    per_task = config["replay_bytes"] / config["replay_capacity_per_task"] / 10
    assert per_task == 2 * 6480 + 4 * 3  # uint8 frames of the first conv's pixels
