"""`train`: run directory contents, truncation handling, determinism, NaN detection.

Run op by op (JAX_DISABLE_JIT=1), so the runs are short (`short`): epochs of 2 steps, one update
call of 2 updates each.
"""

from __future__ import annotations

import csv
import json

import jax
import numpy as np
import pytest
from conftest import FakeTaskEnv, tiny_train_config

from camrl_jax.checkpoint import Checkpointer
from camrl_jax.config import MAX_REPLAY_PER_TASK, CAMRLConfig, replay_capacity_for
from camrl_jax.train import NonFiniteError, build_parts, train


def short(**changes):
    """`tiny_train_config` with epochs of 2 env steps and 2 updates per task."""
    return tiny_train_config(**{"steps_per_epoch": 2, "update_every": 2, **changes})


def read_metrics(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_run_writes_the_run_directory(tmp_path):
    run_dir = train(short(out=str(tmp_path / "run")), env=FakeTaskEnv())
    assert {"config.json", "metrics.jsonl", "results.md", "results.csv", "tb"} <= {
        p.name for p in run_dir.iterdir()
    }
    records = read_metrics(run_dir)
    assert [r["epoch"] for r in records] == [0, 1]
    for r in records:
        assert "i_mul" not in r and "transfer" not in r  # algo sac: no CAMRL trainer
        for key in ("critic_loss", "actor_loss", "alpha", "train_return", "eval_return"):
            assert len(r[key]) == 3
        assert np.isfinite(r["critic_loss"]).all()
    assert [r["env_steps"] for r in records] == [16 + 2, 16 + 2 * 2]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["task_names"] == ["fake-0", "fake-1", "fake-2"]
    assert config["config"]["algo"] == "sac"
    # the results tables hold the last record's evaluation (results.py: CSV to 4 decimals,
    # Markdown to 1 for returns and 2 for success rates)
    last, names = records[-1], ["fake-0", "fake-1", "fake-2"]
    returns, success = np.array(last["eval_return"]), np.array(last["eval_success"])
    assert np.isfinite(returns).all() and np.isfinite(success).all()
    with open(run_dir / "results.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["task", "mean_return", "success_rate"]
    assert [row[0] for row in rows[1:]] == [*names, "mean"]
    table = np.array([[float(x) for x in row[1:]] for row in rows[1:]])
    expected = np.column_stack([[*returns, returns.mean()], [*success, success.mean()]])
    np.testing.assert_allclose(table, expected, rtol=0, atol=5e-5 + 1e-9)  # 4 decimals
    markdown = (run_dir / "results.md").read_text()
    assert markdown.startswith(
        "# Results after epoch 2 (20 env steps per task: 4 training steps and 16 random prefill "
        "steps; evaluation not counted)"
    )
    assert b"\r" not in (run_dir / "results.csv").read_bytes()
    assert "1 episode per task" in markdown and "| task | mean return | success rate |" in markdown
    cells = {}
    for line in markdown.splitlines():
        parts = [p.strip() for p in line.strip("|").split("|")]
        if line.startswith("| ") and parts[0] in (*names, "**mean**"):
            cells[parts[0]] = (float(parts[1]), float(parts[2]))
    assert list(cells) == [*names, "**mean**"]
    md = np.array(list(cells.values()))
    np.testing.assert_allclose(md[:, 0], expected[:, 0], rtol=0, atol=0.05 + 1e-9)
    np.testing.assert_allclose(md[:, 1], expected[:, 1], rtol=0, atol=0.005 + 1e-9)
    # TensorBoard: scalars at step env_steps, as float32 (run_log.py)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    for tag, values in (
        ("critic_loss/fake-2", [r["critic_loss"][2] for r in records]),
        ("eval_return/mean", [np.mean(r["eval_return"]) for r in records]),
    ):
        scalars = events.Scalars(tag)
        assert [e.step for e in scalars] == [r["env_steps"] for r in records]
        np.testing.assert_allclose([e.value for e in scalars], values, rtol=1e-6)


def test_finished_run_directory_is_resumed_not_overwritten(tmp_path):
    cfg = short(out=str(tmp_path / "run"), epochs=1)
    run_dir = train(cfg, env=FakeTaskEnv())
    before = (run_dir / "metrics.jsonl").read_text()
    train(cfg, env=FakeTaskEnv())  # resumes after its last epoch: nothing left to train
    assert (run_dir / "metrics.jsonl").read_text() == before
    (run_dir / "checkpoints" / "1" / "commit_success.txt").unlink()  # as if never committed
    with pytest.raises(ValueError, match="already holds a run but no checkpoint"):
        train(cfg, env=FakeTaskEnv())
    assert (run_dir / "metrics.jsonl").read_text() == before


def test_truncated_steps_are_stored_as_non_terminal_with_the_final_obs():
    env = FakeTaskEnv(horizon=3)
    parts = build_parts(tiny_train_config(), env=env)
    batch = parts.loop.collect(4, random=True)
    assert batch.obs.shape == (3, 4, 5) and batch.terminal.shape == (3, 4)
    np.testing.assert_array_equal(batch.terminal, 0.0)
    # step 3 truncated: its next_obs is the final state, the following obs is the reset state
    assert not np.allclose(batch.next_obs[:, 2], batch.obs[:, 3])
    np.testing.assert_allclose(batch.obs[:, 3], env._start)
    np.testing.assert_allclose(batch.next_obs[:, 1], batch.obs[:, 2])
    assert all(len(r) == 1 for r in parts.ctx.stats.returns)


def test_same_seed_gives_identical_parameters():
    def params(seed):
        parts = build_parts(short(seed=seed), env=FakeTaskEnv())
        parts.loop.prefill()
        parts.schedule.epoch(0)
        return jax.device_get(parts.learner.state.actor_params)

    a, b, c = params(0), params(0), params(1)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not all(np.allclose(x, z) for x, z in zip(jax.tree.leaves(a), jax.tree.leaves(c)))


def test_nan_reward_stops_the_run_naming_task_and_keeps_metrics(tmp_path):
    # eval_every=2: no evaluation after epoch 0 (its steps would be the first NaN ones, and an
    # evaluation's NaN stops the run too, tests/test_evaluate.py); epoch 1's first step is
    cfg = short(out=str(tmp_path / "run"), epochs=3, ckpt_every=1, eval_every=2)
    with pytest.raises(NonFiniteError, match=r"non-finite reward in task 'fake-1' after"):
        train(cfg, env=FakeTaskEnv(nan_after=16 + 2))
    records = read_metrics(tmp_path / "run")
    assert [r["epoch"] for r in records] == [0]
    with Checkpointer(tmp_path / "run") as checkpointer:  # the last checkpoint is intact
        assert checkpointer.restore_host()[0] == 1


def test_diverging_loss_stops_the_run_naming_task_and_quantity(tmp_path):
    from camrl_jax.config import SACConfig

    cfg = short(
        out=str(tmp_path / "run"), epochs=2, sac=SACConfig(hidden=(16, 16), batch_size=8, lr=1e30)
    )
    with pytest.raises(NonFiniteError, match=r"non-finite (critic_loss|q_mean) in task 'fake-"):
        train(cfg, env=FakeTaskEnv())


def test_default_replay_capacity_stays_under_the_memory_budget():
    from camrl_jax.config import TrainConfig
    from camrl_jax.replay import bytes_per_transition

    per = bytes_per_transition(39, 4)
    long_run = TrainConfig(epochs=4000)
    for num_tasks in (10, 50):
        capacity = replay_capacity_for(long_run, num_tasks, per)
        assert capacity <= MAX_REPLAY_PER_TASK
        assert capacity * num_tasks * per < 4 * 1024**3
    short = TrainConfig(epochs=2, prefill=100)
    assert replay_capacity_for(short, 10, per) == 100 + 2 * 500
    assert replay_capacity_for(TrainConfig(replay_capacity=777), 10, per) == 777


def test_checkpoint_cadence():
    """After the first epoch; then every `ckpt_every` epochs, or (0) once `CKPT_SECONDS` have
    passed since the last save (the last epoch always saves, in `train.run_epochs`)."""
    from camrl_jax.train import CKPT_SECONDS, checkpoint_due

    assert checkpoint_due(0, 0, 0.0) and checkpoint_due(0, 5, 0.0)
    assert [e for e in range(12) if checkpoint_due(e, 5, 0.0)] == [0, 4, 9]
    assert not checkpoint_due(3, 0, CKPT_SECONDS - 1e-3) and checkpoint_due(3, 0, CKPT_SECONDS)
    assert CKPT_SECONDS == 600.0  # about every 10 minutes (README)


def test_a_part_that_fails_to_build_closes_the_environments():
    """`build_parts` owns the environments: a part's constructor error (here CAMRL's schedule: the
    mt10 prior has no rank for the fake tasks) closes them before it propagates."""

    class Closing(FakeTaskEnv):
        closed = False

        def close(self):
            self.closed = True

    env = Closing()
    cfg = tiny_train_config(algo="camrl", camrl=CAMRLConfig(prior="mt10"))
    with pytest.raises(ValueError, match="prior 'mt10' has no rank for task"):
        build_parts(cfg, env)
    assert env.closed
