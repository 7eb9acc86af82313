"""Checkpoints and resume of a training run (`camrl_jax.train.train`).

A run resumed from a checkpoint must equal the uninterrupted run record for record
(`metrics.jsonl` without its wall-clock fields) with bitwise-equal final parameters; a run
killed at random moments, also while it writes a checkpoint, must resume each time from a
readable one; a run stopped by Ctrl-C resumes from `--out` alone; a checkpoint of another
config is refused naming the fields.

These tests run jitted even under JAX_DISABLE_JIT=1 (they compare two runs with each other, not
a jitted function with its reference): eager, one short CAMRL run takes about half a minute.
The killed runs are subprocesses of `experiments/run.py`, which never see JAX_DISABLE_JIT.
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
from conftest import TINY_SAC, FakeTaskEnv, assert_bitwise_equal, tiny_train_config

from camrl_jax.camrl.indicator import choose_mode
from camrl_jax.checkpoint import (
    COMMIT_FILE,
    TMP_SUFFIX,
    Checkpointer,
    CheckpointMismatchError,
    abstract,
)
from camrl_jax.config import CAMRLConfig, ConfigError
from camrl_jax.envs.base import TaskEnv
from camrl_jax.run_dir import RUN_MARKER, keep_metrics_before
from camrl_jax.train import WALL_CLOCK_FIELDS, build_parts, checkpoint_arrays, train

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import run  # noqa: E402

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


def final_arrays(run_dirs, cfg, env=None) -> list[dict]:
    """The arrays of each run's last checkpoint, as numpy, restored like those of the parts of
    `cfg` (on `env`: a FakeTaskEnv by default; False builds the config's own)."""
    with build_parts(cfg, fake_env() if env is None else (env or None)) as parts:
        like = abstract(checkpoint_arrays(parts))
    return [saved_arrays(run_dir, like) for run_dir in run_dirs]


def saved_arrays(run_dir: Path, like) -> dict:
    """The arrays of the run's last checkpoint restored like `like`, as numpy."""
    with Checkpointer(run_dir) as checkpointer:
        arrays, _ = checkpointer.restore(None, like)
    return jax.tree.map(np.asarray, arrays)


def fake_env(env_class=FakeTaskEnv):
    return env_class(horizon=5)


class Killed(Exception):
    """Stands in for a SIGKILL right after a checkpoint was written (in-process)."""


def train_killed_after(cfg, step: int, monkeypatch, env_class=FakeTaskEnv, env=True) -> None:
    """Train `cfg` (on `fake_env(env_class)`, or with `env=None` on the config's own), stopping
    it as if killed once checkpoint `step` is committed."""
    save = Checkpointer.save

    def save_then_die(self, n, arrays, host_state):
        path = save(self, n, arrays, host_state)
        if n == step:
            raise Killed
        return path

    with monkeypatch.context() as patch:
        patch.setattr(Checkpointer, "save", save_then_die)
        with pytest.raises(Killed):
            train(cfg, fake_env(env_class) if env else None)


def test_resumed_camrl_run_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    """CAMRL is killed after epoch 1, whose mode draw (seed 0's first u: parallel) is in that
    checkpoint, so that epoch 2's curriculum epoch needs the restored mode RNG. (SAC's exact
    resume: `test_interrupted_and_killed_run_resumes_exactly`.)"""
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    train(config(whole, algo="camrl", epochs=3), fake_env())
    train_killed_after(config(parts, algo="camrl", epochs=3), 2, monkeypatch)
    assert [r["epoch"] for r in records(parts)] == [0, 1]
    train(config(parts, algo="camrl", epochs=3), fake_env())  # the same OUT: resumes
    assert [r["epoch"] for r in records(parts)] == [0, 1, 2]
    assert records(parts) == records(whole)
    # mode draws and mutual evaluation ran after the resume too
    assert all("i_mul" in r and "performance" in r for r in records(whole))
    assert [r["mode"] for r in records(parts)] == ["parallel", "parallel", "curriculum"]
    # epoch 2 drew seed 0's second u; a mode RNG not restored would redraw the first
    u = np.random.default_rng([0, 1]).uniform(size=2)
    i_mul = records(parts)[2]["i_mul"]
    assert choose_mode(i_mul, u[1]) and not choose_mode(i_mul, u[0])
    cfg = config(whole, algo="camrl", epochs=3)
    assert_bitwise_equal(*final_arrays((whole, parts), cfg))


def test_run_resumed_after_its_imitation_phase_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    """A run with demonstrations killed after epoch 0 resumes without imitating again (its
    record of epoch -1 kept once, the demonstrations in the restored buffer) and ends like the
    uninterrupted run, record for record and bit for bit; the demonstrations folder is not
    read again."""
    from test_imitation import write_demos

    demos = tmp_path / "demos"
    write_demos(demos, FakeTaskEnv().task_names)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    settings = dict(epochs=2, demos=str(demos), imitation_steps=5)
    train(config(whole, **settings), fake_env())
    train_killed_after(config(parts, **settings), 1, monkeypatch)
    for f in demos.iterdir():
        f.unlink()
    train(config(parts, **settings), fake_env())
    assert [r["epoch"] for r in records(parts)] == [-1, 0, 1]
    assert records(parts) == records(whole)
    like = config(whole, epochs=2)  # the same arrays (replay_capacity 64); no folder to read
    assert_bitwise_equal(*final_arrays((whole, parts), like))


MINIGRID = "MiniGrid-LavaGapS7-v0,MiniGrid-DistShift2-v0"  # short evaluation episodes
ONE_LAYER = dataclasses.replace(TINY_SAC, hidden=(16,))  # fewer new programs to compile


def test_minigrid_run_resumed_with_more_epochs_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    """A MiniGrid run (discrete SAC, the MRCL teachers' and the grids' state) with the automatic
    replay capacity (prefill + 2 epochs = 32) killed after epoch 1 of 2 and resumed with epochs=3
    keeps its checkpoint's capacity (`saved_replay_capacity`; one for 3 epochs would not restore)
    and ends record for record, with bitwise-equal arrays, like an uninterrupted 3-epoch run of
    capacity 32 (which wraps around in epoch 3)."""
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    minigrid = dict(tasks=MINIGRID, replay_capacity=0, epochs=3, eval_every=3, sac=ONE_LAYER)
    train(config(whole, **{**minigrid, "replay_capacity": 32}))
    train_killed_after(config(parts, **{**minigrid, "epochs": 2}), 1, monkeypatch, env=None)
    train(config(parts, **minigrid))
    assert [r["epoch"] for r in records(parts)] == [0, 1, 2]
    assert records(parts) == records(whole)
    assert "mrcl_distribution" in records(whole)[-1]
    config_json = json.loads((parts / "config.json").read_text())
    assert config_json["replay_capacity_per_task"] == 32
    cfg = config(whole, **{**minigrid, "replay_capacity": 32})
    assert_bitwise_equal(*final_arrays((whole, parts), cfg, False))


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
    (arrays,) = final_arrays([tmp_path], cfg, fake_env(StatelessEnv))
    data = arrays["replay"].data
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
RUN_PY = ROOT / "experiments" / "run.py"
EPOCHS = 5
# Meta-World mt1 (async workers), SAC: epochs of 20 steps end mid-episode (500 steps), so the
# simulator's state must come back too; a 14 MB replay buffer makes each write take a while.
FLAGS = [
    "--tasks", "mt1", "--algo", "sac", "--epochs", str(EPOCHS), "--steps-per-epoch", "20",
    "--update-every", "10", "--prefill", "20", "--replay-capacity", "40000", "--eval-every", "2",
    "--eval-episodes", "1", "--final-eval-episodes", "1", "--ckpt-every", "1",
    "--sac.hidden", "16", "16", "--sac.batch-size", "8", "--no-progress", "--no-figures",
]  # fmt: skip


def launch(args: list) -> subprocess.Popen:
    """`experiments/run.py args`, jitted (with the suite's fast-compile XLA flags, inherited:
    the runs are compared with each other, never timed, and compiling is most of their time),
    in a session of its own (a Ctrl-C goes to the whole foreground group)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_DISABLE_JIT"}
    return subprocess.Popen(
        [sys.executable, str(RUN_PY), *map(str, args)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


WARNING_LINE = re.compile(r"^\S+\.py:\d+: \w*Warning: ")


def own_lines(err: str) -> list[str]:
    """The lines of a run's stderr without Python warnings (`file.py:N: XWarning: ...` and the
    source line after it) that libraries print: a test process killed elsewhere in the suite
    can leave a truncated entry in the shared JAX compilation cache, which JAX reports reading
    as a UserWarning and then recompiles."""
    lines, skip = [], False
    for line in err.strip().splitlines():
        if WARNING_LINE.match(line):
            skip = True
        elif not (skip and line.startswith(" ")):
            lines.append(line)
            skip = False
    return lines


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


def epochs_logged(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    return len(path.read_text().splitlines()) if path.exists() else 0


def resumed_after(err: str) -> int:
    """The epoch a run's stderr says it resumed after."""
    match = re.search(r"resuming .* after epoch (\d+)", err)
    assert match, err[-3000:]
    return int(match.group(1))


@pytest.mark.slow
def test_interrupted_and_killed_run_resumes_exactly(tmp_path):
    """`experiments/run.py`, CKPT_EVERY=1 (`FLAGS`): Ctrl-C (SIGINT to the process group) stops
    the run after an epoch with a checkpoint, exit 130 and one line naming the resume command;
    `--out` alone resumes it; SIGKILLed while it writes a checkpoint (one has committed before)
    it resumes, again from `--out` alone, from its last readable checkpoint; it ends record for
    record, with bitwise-equal arrays, like the run never stopped."""
    whole, run_dir = tmp_path / "whole", tmp_path / "run"
    straight, proc = launch([*FLAGS, "--out", whole]), launch([*FLAGS, "--out", run_dir])
    wait_for(lambda: epochs_logged(run_dir) >= 1, proc)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    done = epochs_logged(run_dir)
    assert 1 <= done < EPOCHS and committed(run_dir)[-1] == done
    assert own_lines(err) == [
        f"SIGINT: stopped after epoch {done} of {EPOCHS} and saved a checkpoint in {run_dir}; "
        f"resume with: make experiment OUT={run_dir}"
    ]
    mid_write = False
    for _ in range(3):  # a kill may land just after a write: try again
        proc = launch(["--out", run_dir])
        wait_for(lambda: writing(run_dir), proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate()
        mid_write = writing(run_dir)
        with Checkpointer(run_dir) as checkpointer:  # readable: its host state and config
            step, host = checkpointer.restore_host()
        assert step == committed(run_dir)[-1] == host["epoch"] < EPOCHS
        if mid_write:
            break
    assert mid_write, "no kill landed during a checkpoint write"
    assert resumed_after(finish(launch(["--out", run_dir]))) == step
    finish(straight)
    # config.json keeps the first start's provenance; starts.jsonl has every start
    starts = [json.loads(line) for line in (run_dir / "starts.jsonl").read_text().splitlines()]
    first = json.loads((run_dir / "config.json").read_text())["provenance"]
    assert first == starts[0]["provenance"] and "--epochs" in first["command_line"]
    assert starts[0]["resumed_after_epoch"] is None and len(starts) >= 3  # first, killed, last
    assert all(s["resumed_after_epoch"] is not None for s in starts[1:])
    assert starts[-1]["resumed_after_epoch"] == step and starts[-1]["config_changes"] == {}
    assert starts[-1]["provenance"]["command_line"].endswith(f"--out {run_dir}")
    assert [r["epoch"] for r in records(run_dir)] == list(range(EPOCHS))
    assert records(run_dir) == records(whole)
    last = records(whole)[-1]  # a real Meta-World evaluation: 500 steps of the policy
    assert len(last["eval_return"]) == 1 and last["eval_success"][0] in (0.0, 1.0)
    assert np.isfinite(last["eval_return"][0]) and "reach-v3" in (whole / "results.md").read_text()
    # The arrays' shapes from the parts of the run's config on an env of mt1's dimensions
    # (building Meta-World here would cost seconds and change nothing).
    parts = build_parts(run.parse_args(FLAGS)[1], FakeTaskEnv(1, obs_dim=39, act_dim=4))
    like = abstract(checkpoint_arrays(parts))
    assert_bitwise_equal(*(saved_arrays(d, like) for d in (whole, run_dir)))
