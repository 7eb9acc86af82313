"""Checkpoints and resume of a training run (`camrl_jax.train.Trainer.run`).

A run resumed from a checkpoint must equal the uninterrupted run record for record
(`metrics.jsonl` without its wall-clock fields) with bitwise-equal final parameters; a run
killed at random moments, also while it writes a checkpoint, must resume each time from a
readable one; a checkpoint of another config is refused naming the fields.

These tests run jitted even under JAX_DISABLE_JIT=1 (they compare two runs with each other, not
a jitted function with its reference): eager, one short CAMRL run takes about half a minute.
The killed runs are subprocesses (`RUNNER`), which never see JAX_DISABLE_JIT.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import TINY_SAC, FakeTaskEnv, tiny_train_config

from camrl_jax.camrl.indicator import choose_mode
from camrl_jax.checkpoint import (
    COMMIT_FILE,
    TMP_SUFFIX,
    Checkpointer,
    CheckpointMismatchError,
    abstract,
)
from camrl_jax.config import CAMRLConfig, ConfigError, TrainConfig
from camrl_jax.envs.base import TaskEnv
from camrl_jax.run_dir import RUN_MARKER, keep_metrics_before
from camrl_jax.train import WALL_CLOCK_FIELDS, make_trainer, train

ROOT = Path(__file__).resolve().parents[1]
TINY_CAMRL = CAMRLConfig(warmup_epochs=1, fw_iters=2, mutual_pairs=1, mutual_horizon=5)


@pytest.fixture(autouse=True)
def _jit_on():
    with jax.disable_jit(False):
        yield


def config(out, **changes):
    """Prefill 16 and epochs of 8 steps, episodes of 5 and evaluation (which restarts them)
    every 2 epochs: the checkpoint after the first epoch is taken mid-episode."""
    base = dict(out=str(out), ckpt_every=1, eval_every=2, replay_capacity=64, camrl=TINY_CAMRL)
    return tiny_train_config(**{**base, **changes})


def records(run_dir: Path) -> list[dict]:
    """`metrics.jsonl` without the fields that differ between identical runs."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [
        {k: v for k, v in json.loads(line).items() if k not in WALL_CLOCK_FIELDS} for line in lines
    ]


def final_arrays(run_dir: Path, cfg, env=None) -> dict:
    """The arrays of the run's last checkpoint, as numpy (`env`: a FakeTaskEnv by default)."""
    trainer = make_trainer(cfg, fake_env() if env is None else (env or None))
    try:
        with Checkpointer(run_dir) as checkpointer:
            arrays, _ = checkpointer.restore(None, abstract(trainer.checkpoint_arrays()))
    finally:
        trainer.close()
    return jax.tree.map(np.asarray, arrays)


def assert_bitwise_equal(a, b) -> None:
    leaves_a = jax.tree_util.tree_leaves_with_path(a)
    leaves_b = jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for (path, x), y in zip(leaves_a, leaves_b):
        assert x.dtype == y.dtype and x.shape == y.shape, jax.tree_util.keystr(path)
        assert np.array_equal(x, y, equal_nan=True), jax.tree_util.keystr(path)


def fake_env(env_class=FakeTaskEnv):
    return env_class(horizon=5)


class Killed(Exception):
    """Stands in for a SIGKILL right after a checkpoint was written (in-process)."""


def train_killed_after(cfg, step: int, monkeypatch, env_class=FakeTaskEnv) -> None:
    """Train `cfg`, stopping it as if killed once checkpoint `step` is committed."""
    save = Checkpointer.save

    def save_then_die(self, n, arrays, host_state):
        path = save(self, n, arrays, host_state)
        if n == step:
            raise Killed
        return path

    with monkeypatch.context() as patch:
        patch.setattr(Checkpointer, "save", save_then_die)
        with pytest.raises(Killed):
            train(cfg, fake_env(env_class))


@pytest.mark.parametrize("algo", ["sac", "camrl"])
def test_resumed_run_equals_the_uninterrupted_one(tmp_path, algo, monkeypatch):
    """CAMRL is killed after epoch 1, whose mode draw (seed 0's first u: parallel) is in that
    checkpoint, so that epoch 2's curriculum epoch needs the restored mode RNG."""
    kill = 2 if algo == "camrl" else 1
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    train(config(whole, algo=algo, epochs=3), fake_env())
    train_killed_after(config(parts, algo=algo, epochs=3), kill, monkeypatch)
    assert [r["epoch"] for r in records(parts)] == list(range(kill))
    train(config(parts, algo=algo, epochs=3), fake_env())  # the same OUT: resumes
    assert [r["epoch"] for r in records(parts)] == [0, 1, 2]
    assert records(parts) == records(whole)
    if algo == "camrl":  # mode draws and mutual evaluation ran after the resume too
        assert all("i_mul" in r and "performance" in r for r in records(whole))
        assert [r["mode"] for r in records(parts)] == ["parallel", "parallel", "curriculum"]
        # epoch 2 drew seed 0's second u; a mode RNG not restored would redraw the first
        u = np.random.default_rng([0, 1]).uniform(size=2)
        i_mul = records(parts)[2]["i_mul"]
        assert choose_mode(i_mul, u[1]) and not choose_mode(i_mul, u[0])
    cfg = config(whole, algo=algo, epochs=3)
    assert_bitwise_equal(final_arrays(whole, cfg), final_arrays(parts, cfg))


class StatelessEnv(FakeTaskEnv):
    """A suite that cannot save its environments' state."""

    get_state = TaskEnv.get_state


def test_resume_without_env_state_restarts_the_episodes(tmp_path, capsys, monkeypatch):
    """Killed after epoch 0 (no evaluation yet), 4 steps into the 5-step episodes of rows
    20..23 (16 prefill + 8 steps per task): the resumed run starts new episodes at row 24,
    from the start state and with a running return of 0."""
    cfg = config(tmp_path, algo="sac", epochs=2)
    train_killed_after(cfg, 1, monkeypatch, StatelessEnv)
    train(cfg, fake_env(StatelessEnv))
    assert (
        "cannot save its state; the resumed run restarts every episode" in capsys.readouterr().err
    )
    assert [r["epoch"] for r in records(tmp_path)] == [0, 1]
    data = final_arrays(tmp_path, cfg, fake_env(StatelessEnv))["replay"].data
    start = fake_env()._start
    np.testing.assert_array_equal(data.obs[:, 24], start)  # the restarted episode's first obs
    assert not np.allclose(data.next_obs[:, 23], start)  # ... where the old one was mid-way
    np.testing.assert_array_equal(data.obs[:, 25], data.next_obs[:, 24])
    # epoch 1 finished one episode per task, rows 24..28: its return holds none of rows 20..23
    train_return = records(tmp_path)[1]["train_return"]
    np.testing.assert_allclose(train_return, data.reward[:, 24:29].sum(1), rtol=1e-6)


def test_checkpoint_of_another_config_is_refused(tmp_path):
    train(config(tmp_path, epochs=2), fake_env())
    before = (tmp_path / "metrics.jsonl").read_text()
    other = config(tmp_path, epochs=3, seed=1, sac=dataclasses.replace(TINY_SAC, lr=1e-3))
    with pytest.raises(CheckpointMismatchError, match=r"2 fields: sac\.lr: .*; seed: saved 0"):
        train(other, fake_env())
    with pytest.raises(ConfigError, match=r"after epoch 2; epochs=1 would drop epochs"):
        train(config(tmp_path, epochs=1), fake_env())
    assert (tmp_path / "metrics.jsonl").read_text() == before  # nothing lost


def test_run_without_checkpoint_is_not_overwritten(tmp_path):
    (tmp_path / RUN_MARKER).write_text("{}")
    (tmp_path / "metrics.jsonl").write_text('{"epoch": 0}\n')
    with pytest.raises(ConfigError, match="no checkpoint to resume from; choose another OUT"):
        train(config(tmp_path), fake_env())
    assert (tmp_path / "metrics.jsonl").read_text() == '{"epoch": 0}\n'


def test_keep_metrics_before_moves_later_and_cut_off_lines(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"epoch": 0}\n{"epoch": 1}\n{"epoch": 2}\n{"epoch": 3, "x": [1,')
    keep_metrics_before(path, 2)
    assert path.read_text() == '{"epoch": 0}\n{"epoch": 1}\n'
    dropped = (tmp_path / "metrics.dropped.jsonl").read_text()
    assert dropped == '{"epoch": 2}\n{"epoch": 3, "x": [1,\n'
    keep_metrics_before(path, 2)  # nothing more to drop
    assert path.read_text() == '{"epoch": 0}\n{"epoch": 1}\n'


# --- killed runs ------------------------------------------------------------------------------
RUNNER = """
import json, sys
sys.path.insert(0, sys.argv[3])
from conftest import FakeTaskEnv, TINY_SAC
from camrl_jax.config import CAMRLConfig, TrainConfig
from camrl_jax.train import train
changes = json.loads(sys.argv[2])
camrl = CAMRLConfig(**changes.pop("camrl", {}))
env = FakeTaskEnv(horizon=5) if changes.pop("fake", False) else None
train(TrainConfig(out=sys.argv[1], sac=TINY_SAC, camrl=camrl, progress=False, **changes), env)
"""


def launch(run_dir: Path, changes: dict) -> subprocess.Popen:
    """`RUNNER` on `changes` to TrainConfig (plus `camrl`: CAMRLConfig fields, `fake`: train on
    a FakeTaskEnv), jitted, in a subprocess."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}
    args = [str(run_dir), json.dumps(changes), str(ROOT / "tests")]
    return subprocess.Popen(
        [sys.executable, "-c", RUNNER, *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen, timeout: float = 300) -> str:
    """Wait for `proc` to succeed; its stderr."""
    _, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return err


def wait_for(predicate, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            pytest.fail(f"the run ended first: {proc.stderr.read()[-3000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"nothing happened in {timeout}s")
        time.sleep(0.005)


def committed(run_dir: Path) -> list[int]:
    """The committed checkpoint steps of `run_dir`."""
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(
        int(p.name) for p in folder.iterdir() if p.name.isdigit() and (p / COMMIT_FILE).exists()
    )


def writing(run_dir: Path) -> bool:
    """Whether a checkpoint write is under way (its temporary folder exists)."""
    folder = run_dir / "checkpoints"
    return folder.is_dir() and any(TMP_SUFFIX in p.name for p in folder.iterdir())


def resumed_after(err: str) -> int:
    """The epoch a run's stderr says it resumed after."""
    match = re.search(r"resuming .* after epoch (\d+)", err)
    assert match, err[-3000:]
    return int(match.group(1))


@pytest.mark.slow
def test_run_sigkilled_mid_checkpoint_resumes_exactly(tmp_path):
    """ENVS=sync Meta-World mt1, SAC, CKPT_EVERY=1: a run SIGKILLed while it writes a checkpoint
    (one has committed before) resumes from its last readable checkpoint and ends record for
    record, with bitwise-equal arrays, like the run never killed. Epochs of 50 steps end
    mid-episode, so the simulator's state must come back too; a 14 MB replay buffer makes each
    write take a while."""
    changes = dict(
        tasks="mt1", algo="sac", envs="sync", epochs=4, steps_per_epoch=50, update_every=25,
        prefill=50, replay_capacity=40_000, eval_every=2, eval_episodes=1, final_eval_episodes=1,
        ckpt_every=1,
    )  # fmt: skip
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    straight = launch(whole, changes)
    proc, mid_write = launch(killed, changes), False
    for _ in range(3):  # a kill may land just after a write: try again
        wait_for(lambda: writing(killed) and committed(killed), proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate()
        mid_write = writing(killed)
        with Checkpointer(killed) as checkpointer:  # readable: its host state and config
            step, host = checkpointer.restore_host()
        assert step == committed(killed)[-1] == host["epoch"] < 4
        proc = launch(killed, changes)
        if mid_write:
            break
    assert mid_write, "no kill landed during a checkpoint write"
    assert resumed_after(finish(proc)) == step
    finish(straight)
    assert [r["epoch"] for r in records(killed)] == [0, 1, 2, 3]
    assert records(killed) == records(whole)
    cfg = TrainConfig(sac=TINY_SAC, progress=False, **changes)
    assert_bitwise_equal(final_arrays(whole, cfg, env=False), final_arrays(killed, cfg, env=False))
