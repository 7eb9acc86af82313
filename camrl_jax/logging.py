"""Run-directory output: `config.json`, `metrics.jsonl`, TensorBoard events, a progress bar.

`metrics.jsonl` holds one JSON record per epoch, appended and flushed as it is written, so a run
that stops early keeps every finished epoch. Per-task values are lists in task order.
"""

from __future__ import annotations

import json
import math
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

PROVENANCE_PACKAGES = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "mujoco",
    "metaworld",
    "brax",
    "gymnasium",
    "minigrid",
    "numpy",
    "rliable",
)
"""Packages whose versions `config.json` records (besides Python's)."""

AGGREGATE_TAGS = ("eval_success", "eval_return", "train_return", "train_success")
"""Per-task record entries that TensorBoard also gets as their mean over tasks (`<key>/mean`)."""


def _git(*args: str) -> str | None:
    root = Path(__file__).resolve().parent.parent
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def provenance() -> dict:
    """What produced a run: the git commit of the camrl_jax source and whether its tree had
    uncommitted changes (None outside a git checkout), the exact command line, and the versions
    of Python and `PROVENANCE_PACKAGES` (None for one that is not installed)."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
        "command_line": shlex.join([sys.executable, *sys.argv]),
        "versions": {
            "python": platform.python_version(),
            **{name: version(name) for name in PROVENANCE_PACKAGES},
        },
    }


def to_jsonable(value):
    """Numbers, arrays and nested containers -> plain JSON (NaN/inf become null)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray) or hasattr(value, "__array__"):
        return to_jsonable(np.asarray(value).tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


class RunLogger:
    """Writes one run directory; `log_epoch` appends a record and mirrors scalars to TensorBoard."""

    def __init__(self, run_dir: Path, task_names: tuple[str, ...], tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.task_names = task_names
        self._metrics = open(self.run_dir / "metrics.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir / "tb"))

    def write_config(self, config: dict) -> None:
        path = self.run_dir / "config.json"
        path.write_text(json.dumps(to_jsonable(config), indent=2) + "\n", encoding="utf-8")

    def log_epoch(self, record: dict) -> None:
        record = to_jsonable({"time": time.time(), **record})
        self._metrics.write(json.dumps(record) + "\n")
        self._metrics.flush()
        if self._tb is None:
            return
        step = record.get("env_steps", record.get("epoch", 0))
        for key, value in record.items():
            if key == "time":  # the clock time: float32 would round it to 128 s (wall_time is kept)
                continue
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                self._tb.add_scalar(key, value, step)
            elif isinstance(value, list) and len(value) == len(self.task_names):
                numbers = [v for v in value if isinstance(v, (int, float))]
                for name, v in zip(self.task_names, value):
                    if isinstance(v, (int, float)):
                        self._tb.add_scalar(f"{key}/{name}", v, step)
                if key in AGGREGATE_TAGS and len(numbers) == len(value):
                    self._tb.add_scalar(f"{key}/mean", float(np.mean(numbers)), step)

    def close(self) -> None:
        self._metrics.close()
        if self._tb is not None:
            self._tb.close()
