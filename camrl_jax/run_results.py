"""The run's results table: per-task mean return and success rate, as Markdown and CSV."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


def _fmt(value: float, digits: int) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _episodes(n) -> str:
    return "an unrecorded number of episodes" if n is None else f"{n} episode{'s' * (n != 1)}"


def _budget(record: dict, steps_per_epoch: int | None) -> str:
    """The record's env steps per task as `metrics.jsonl` counts them, split into training and
    random prefill steps where `steps_per_epoch` is known."""
    steps = record.get("env_steps")
    if steps is None:
        return "an unrecorded number of env steps per task"
    text = f"{steps:,} env steps per task"
    trained = None if steps_per_epoch is None else (record["epoch"] + 1) * steps_per_epoch
    if trained is not None and steps >= trained:
        prefill = steps - trained
        text += f": {trained:,} training steps" + (
            f" and {prefill:,} random prefill steps" if prefill else ""
        )
    return text + "; evaluation not counted"


def write_results(run_dir: Path, task_names, record: dict, steps_per_epoch=None) -> None:
    """Write `results.md` and `results.csv` from an epoch record holding `eval_return` and
    `eval_success` (`[T]` each), overwriting the previous table; `steps_per_epoch` (the run's)
    splits the env steps into training and prefill steps."""
    returns = np.asarray(record["eval_return"], float)
    success = np.asarray(record["eval_success"], float)
    run_dir = Path(run_dir)
    with open(run_dir / "results.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(["task", "mean_return", "success_rate"])
        for name, r, s in zip(task_names, returns, success):
            writer.writerow([name, f"{r:.4f}", f"{s:.4f}"])
        writer.writerow(["mean", f"{np.mean(returns):.4f}", f"{np.mean(success):.4f}"])
    after = "the imitation phase" if record["epoch"] < 0 else f"epoch {record['epoch'] + 1}"
    lines = [
        f"# Results after {after} ({_budget(record, steps_per_epoch)})",
        "",
        f"Deterministic-policy evaluation, {_episodes(record.get('eval_episodes'))} per task "
        "(a success rate is the fraction of them that succeeded); one run, one seed.",
        "",
        "| task | mean return | success rate |",
        "| --- | ---: | ---: |",
    ]
    for name, r, s in zip(task_names, returns, success):
        lines.append(f"| {name} | {_fmt(r, 1)} | {_fmt(s, 2)} |")
    lines.append(f"| **mean** | {_fmt(np.mean(returns), 1)} | {_fmt(np.mean(success), 2)} |")
    (run_dir / "results.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
