"""`experiments/run.py`: every bad input is one line naming the value and the choices, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import run  # noqa: E402


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--tasks", "mt11"], ["'mt11'", "mt10", "mt50"]),
        (["--algo", "ppo"], ["'ppo'", "sac"]),
        (["--envs", "threads"], ["'threads'", "async", "sync"]),
        (["--epochs", "0"], ["epochs=0"]),
        (["--epochs", "-3"], ["epochs=-3"]),
        (["--epochs", "ten"], ["--epochs", "'ten'"]),
        (["--seed", "-1"], ["seed=-1"]),
        (["--batch-size", "0"], ["batch_size=0"]),
    ],
)
def test_bad_input_is_one_line_with_exit_code_2(argv, expected, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(run.main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    for word in expected:
        assert word in err
    assert not (tmp_path / "r").exists()


def test_bad_input_from_the_command_line_has_no_traceback():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "run.py"), "--tasks", "nope"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "error: unknown task set 'nope'; valid choices: mt1, mt3, mt10, mt50"
    ]
