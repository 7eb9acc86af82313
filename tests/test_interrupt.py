"""SIGINT / SIGTERM: the run stops at the end of the epoch, saves, prints one line naming the
command that resumes it, and `--out <run>` alone finishes it (issue: runs a user never loses)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from camrl_jax.interrupt import RunInterrupted, StopRequest

ROOT = Path(__file__).resolve().parents[1]


def test_the_first_signal_is_a_request_and_the_second_stops_at_once():
    before = signal.getsignal(signal.SIGINT)
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signum == signal.SIGTERM  # noted, nothing raised
        with pytest.raises(RunInterrupted) as exc:
            os.kill(os.getpid(), signal.SIGINT)
    assert not exc.value.saved and exc.value.exit_code == 130
    assert signal.getsignal(signal.SIGINT) is before  # the handlers are restored


def records(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return [json.loads(line) for line in lines]


@pytest.mark.jitted
def test_ctrl_c_saves_prints_the_resume_command_and_out_alone_finishes(tmp_path):
    """A real run (Meta-World mt1, async workers), jitted for speed: Ctrl-C (SIGINT to the
    process group) during epoch 2 of 5."""
    run_dir = tmp_path / "run"
    flags = ["--tasks", "mt1", "--algo", "sac", "--epochs", "5", "--steps-per-epoch", "50"]
    flags += ["--update-every", "50", "--prefill", "64", "--eval-every", "100"]
    flags += ["--eval-episodes", "1", "--final-eval-episodes", "1", "--sac.hidden", "16"]
    flags += ["--sac.batch-size", "8", "--no-progress", "--no-figures", "--out", str(run_dir)]
    env = {**os.environ, "JAX_DISABLE_JIT": "0"}
    script = [sys.executable, str(ROOT / "experiments" / "run.py")]
    proc = subprocess.Popen(
        [*script, *flags], env=env, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    deadline = time.time() + 300
    while len(records(run_dir)) < 1 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Error" not in err
    done = len(records(run_dir))
    assert 1 <= done < 5
    assert err.strip().splitlines() == [
        f"SIGINT: stopped after epoch {done} of 5 and saved a checkpoint in {run_dir}; "
        f"resume with: make experiment OUT={run_dir}"
    ]
    resumed = subprocess.run(
        [*script, "--out", str(run_dir)], env=env, capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr
    assert [r["epoch"] for r in records(run_dir)] == list(range(5))
