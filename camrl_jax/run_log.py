"""Run-directory output: `config.json`, `metrics.jsonl`, TensorBoard events, a progress bar.

`metrics.jsonl` holds one JSON record per epoch, appended and flushed as it is written, so a run
that stops early keeps every finished epoch. Per-task values are lists in task order.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from camrl_jax.config_diff import config_fields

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

# What each `metrics.jsonl` key holds, which decides its TensorBoard tags (never a list's length).
# README "What a run writes" documents every key (`tests/test_run_outputs.py` compares the two).
SCALAR_KEYS = (
    "epoch", "env_steps", "wall_time", "env_steps_per_s", "eval_episodes", "eval_time", "i_mul",
    "mutual_eval_steps", "worker_restarts", "imitation_steps",
)  # fmt: skip
"""Numbers: the tag `<key>`."""
PER_TASK_KEYS = (
    "train_return", "train_success", "eval_return", "eval_success", "critic_loss", "q_mean",
    "actor_loss", "alpha_loss", "alpha", "entropy", "regulariser", "omega_grad_ratio",
    "omega_pull_ratio", "actor_sq_norm", "actor_dead_units", "value_mean", "advantage_mean",
    "distill_loss", "kl_to_pi0", "demo_transitions", "imitation_loss_before", "imitation_loss",
)  # fmt: skip
"""Lists `[T]` in task order: the tags `<key>/<task>`."""
I_MUL_TERMS = ("term_i", "term_ii", "term_iii")
"""The names of `I_mul`'s three terms (`camrl_jax.camrl.indicator.indicator_terms`)."""
NAMED_KEYS = {"i_mul_terms": I_MUL_TERMS}
"""Lists of named parts: the tags `<key>/<name>`."""
ORDER_KEY, POSITION_TAG = "order", "position"
"""`order` lists the tasks by curriculum position; TensorBoard gets each task's position
(1 = trained first) as `position/<task>`."""
FILE_ONLY_KEYS = (
    "time", "mode", "transfer", "performance", "mutual_pairs", "positions", "mrcl_distribution",
    "mrcl_mastering",
)  # fmt: skip
"""Not in TensorBoard: the clock time (float32 would round it to 128 s; `wall_time` is kept), a
string, matrices, pairs, nested and ragged entries."""
RECORD_KEYS = (*SCALAR_KEYS, *PER_TASK_KEYS, *NAMED_KEYS, ORDER_KEY, *FILE_ONLY_KEYS)
"""Every key a `metrics.jsonl` record may hold."""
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
    """What produced a run: the git commit of the camrl_jax source and whether its tree differs
    from it (uncommitted changes or untracked files that git does not ignore; None outside a
    git checkout), the exact command line, and the versions of Python and
    `PROVENANCE_PACKAGES` (None for one that is not installed)."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=normal") if commit else None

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


STARTS_FILE = "starts.jsonl"
"""One JSON line per start of a run (`record_start`)."""


def record_start(run_dir: Path, config: dict, resumed_after: int | None) -> dict:
    """Append this start of the run in `run_dir` to `STARTS_FILE` and return the provenance that
    `config.json` keeps: the first start's (on a resume `config.json`'s; this start's if it has
    none). A line holds `time` (Unix seconds) and `utc` (ISO 8601) of the start,
    `resumed_after_epoch` and `checkpoint` (the epochs done and the checkpoint folder it goes on
    from; null on the first start), `config_changes` (`{field: [before, now]}` against
    `config.json`'s config, `config` being `dataclasses.asdict` of this start's) and this
    start's `provenance()`."""
    run_dir, now = Path(run_dir), provenance()
    first, changes = now, {}
    if resumed_after is not None:
        try:
            previous = json.loads((run_dir / "config.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            previous = {}
        previous = previous if isinstance(previous, dict) else {}
        if isinstance(previous.get("provenance"), dict):
            first = previous["provenance"]
        if isinstance(previous.get("config"), dict):
            before, after = config_fields(previous["config"]), config_fields(config)
            changes = {
                k: [before.get(k), after.get(k)]
                for k in sorted({*before, *after})
                if before.get(k) != after.get(k)
            }
    line = {
        "time": time.time(),
        "utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "resumed_after_epoch": resumed_after,
        "checkpoint": None if resumed_after is None else f"checkpoints/{resumed_after}",
        "config_changes": changes,
        "provenance": now,
    }
    with open(run_dir / STARTS_FILE, "a", encoding="utf-8") as f:
        f.write(json.dumps(to_jsonable(line)) + "\n")
    return first


def write_json(path: Path, value) -> None:
    """Write `to_jsonable(value)` to `path` as indented JSON, replacing it atomically."""
    tmp = Path(path).with_name(Path(path).name + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(value), indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def to_jsonable(value):
    """Numbers, arrays and nested containers -> plain JSON; NaN and inf become null (a record's
    non-finite values are the unmeasured or not applicable ones: a NaN or inf the run measures
    stops it, `camrl_jax.errors.NonFiniteError`)."""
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


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def tensorboard_scalars(record: dict, task_names) -> dict[str, float]:
    """`{tag: value}` of a JSON `record` (`to_jsonable`), each key by its kind (`SCALAR_KEYS`,
    `PER_TASK_KEYS`, ...); a key these do not list gets a tag only if it is a number. Nulls
    have no tag, and a `<key>/mean` (`AGGREGATE_TAGS`) needs every task's value."""
    tags = {}
    for key, value in record.items():
        if key in FILE_ONLY_KEYS:
            continue
        if key in PER_TASK_KEYS and isinstance(value, list):
            parts = {f"{key}/{name}": v for name, v in zip(task_names, value)}
            if key in AGGREGATE_TAGS and len(value) == len(task_names) and all(map(_number, value)):
                parts[f"{key}/mean"] = float(np.mean(value))
        elif key in NAMED_KEYS and isinstance(value, list):
            parts = {f"{key}/{name}": v for name, v in zip(NAMED_KEYS[key], value)}
        elif key == ORDER_KEY and isinstance(value, list):
            parts = {f"{POSITION_TAG}/{task_names[t]}": k + 1 for k, t in enumerate(value)}
        else:
            parts = {key: value}
        tags.update((tag, v) for tag, v in parts.items() if _number(v))
    return tags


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
        """Write `config.json` (replaced atomically: a resume reads its provenance)."""
        write_json(self.run_dir / "config.json", config)

    def log_epoch(self, record: dict) -> None:
        """Append `record` to `metrics.jsonl`; its `tensorboard_scalars` at step `env_steps`."""
        record = to_jsonable({"time": time.time(), **record})
        self._metrics.write(json.dumps(record) + "\n")
        self._metrics.flush()
        if self._tb is None:
            return
        step = record.get("env_steps", record.get("epoch", 0))
        for tag, value in tensorboard_scalars(record, self.task_names).items():
            self._tb.add_scalar(tag, value, step)

    def close(self) -> None:
        self._metrics.close()
        if self._tb is not None:
            self._tb.close()
