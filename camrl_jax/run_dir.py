"""Run directories: their names, the marker that tells a run of this project from anything
else, the checks that keep OUT safe (nothing outside a run is ever written over), the latest
committed checkpoint, and the trimming of `metrics.jsonl` on a resume."""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path

from camrl_jax.config import ConfigError, TrainConfig


def run_dir_for(cfg: TrainConfig) -> Path:
    """`cfg.out`, or `runs/<tasks>-<algo>-seed<seed>-<timestamp>` (a task list's names joined
    by `+`)."""
    if cfg.out:
        return Path(cfg.out)
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    tasks = "+".join(x.strip() for x in cfg.tasks.split(","))
    return Path("runs") / f"{tasks}-{cfg.algo}-seed{cfg.seed}-{stamp}"


def has_checkpoint(run_dir: Path) -> bool:
    """Whether `run_dir` holds a committed checkpoint (see `camrl_jax.checkpoint`)."""
    return latest_epoch(run_dir) is not None


def latest_epoch(run_dir: Path) -> int | None:
    """The epochs done at `run_dir`'s latest committed checkpoint; None if it has none."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return None
    done = [
        int(p.name)
        for p in folder.iterdir()
        if p.name.isdigit() and (p / "commit_success.txt").exists()
    ]
    return max(done, default=None)


RUN_MARKER = ".camrl_jax-run"  # the first file of every run directory: `is_run_dir` looks for it


def is_run_dir(run_dir: Path) -> bool:
    """Whether `run_dir` holds a run of this project: its `RUN_MARKER`, or (a run written before
    the marker existed) a committed checkpoint or a `config.json` of this project's form."""
    run_dir = Path(run_dir)
    if (run_dir / RUN_MARKER).is_file() or has_checkpoint(run_dir):
        return True
    try:
        config = json.loads((run_dir / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and {"config", "task_names"} <= set(config)


def check_run_dir(run_dir: Path) -> Path:
    """Refuse an OUT that is not safe to write into, before anything is written: a file, a
    directory that holds something other than a run of this project (naming what it holds), or
    one that holds a run without a checkpoint (a run with a checkpoint is resumed instead)."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"OUT '{run_dir}' is a file, not a directory; give a new or empty one")
    entries = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else []
    if entries and not is_run_dir(run_dir):
        shown = ", ".join(entries[:5]) + (
            f" and {len(entries) - 5} more" if len(entries) > 5 else ""
        )
        raise ConfigError(
            f"OUT '{run_dir}' holds files that are not a camrl_jax run ({shown}); give a new or "
            "empty directory (nothing was written)"
        )
    if (run_dir / "metrics.jsonl").exists() and not has_checkpoint(run_dir):
        raise ConfigError(
            f"run directory '{run_dir}' already holds a run but no checkpoint to resume from; "
            "choose another OUT"
        )
    return run_dir


def claim_run_dir(run_dir: Path) -> None:
    """Create `run_dir` (checked by `check_run_dir`) and write its `RUN_MARKER`; a directory
    that cannot be created is refused with the reason."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        marker = run_dir / RUN_MARKER
        if not marker.exists():
            marker.write_text(json.dumps({"project": "camrl_jax"}) + "\n", encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot create the run directory '{run_dir}': {e.strerror}") from None


def keep_metrics_before(path: Path, epoch: int) -> None:
    """Keep the records of epochs `< epoch` in `metrics.jsonl` (those after the checkpoint are
    trained again); the others, and a line cut off by a kill, move to `metrics.dropped.jsonl`.
    The file is replaced atomically."""
    if not path.exists():
        return
    keep, drop = [], []
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        try:
            before = json.loads(line)["epoch"] < epoch
        except (ValueError, KeyError, TypeError):
            before = False
        (keep if before and line.endswith("\n") else drop).append(line)
    if not drop:
        return
    with open(path.with_name("metrics.dropped.jsonl"), "a", encoding="utf-8") as f:
        f.writelines(line if line.endswith("\n") else line + "\n" for line in drop)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(keep), encoding="utf-8")
    os.replace(tmp, path)


def set_aside_if_unresumable(run_dir: Path) -> None:
    """A run directory with records but no checkpoint cannot be resumed: move it to
    `<dir>.interrupted-<time>` (nothing is deleted) so the run starts again."""
    if (run_dir / "metrics.jsonl").exists() and not has_checkpoint(run_dir):
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        aside = run_dir.with_name(f"{run_dir.name}.interrupted-{stamp}")
        run_dir.rename(aside)
        print(f"{run_dir} was interrupted before its first checkpoint: moved to {aside}")
