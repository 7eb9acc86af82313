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


def write_results(run_dir: Path, task_names, record: dict) -> None:
    """Write `results.md` and `results.csv` from an epoch record holding `eval_return` and
    `eval_success` (`[T]` each), overwriting the previous table."""
    returns = np.asarray(record["eval_return"], float)
    success = np.asarray(record["eval_success"], float)
    run_dir = Path(run_dir)
    with open(run_dir / "results.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "mean_return", "success_rate"])
        for name, r, s in zip(task_names, returns, success):
            writer.writerow([name, f"{r:.4f}", f"{s:.4f}"])
        writer.writerow(["mean", f"{np.mean(returns):.4f}", f"{np.mean(success):.4f}"])
    lines = [
        f"# Results after epoch {record['epoch'] + 1} ({record.get('env_steps', '?')} env steps "
        "per task)",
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
