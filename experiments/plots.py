"""What every figure module shares: the matplotlib style (Agg backend), loading a run directory
(`Run`, `load_run`) and saving a figure."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

STYLE = {
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "legend.fontsize": 10,
    "figure.titlesize": 14,
    "figure.dpi": 100,
}


class Run(NamedTuple):
    """One run directory: its path, task names, algorithm, `config.json` and epoch records."""

    path: Path
    task_names: tuple[str, ...]
    algo: str
    config: dict
    records: list[dict]

    @property
    def is_camrl(self) -> bool:
        return any("transfer" in r for r in self.records)


def load_run(run_dir: Path | Run) -> Run:
    """`config.json` and `metrics.jsonl` of a run directory (a cut-off last line is dropped)."""
    if isinstance(run_dir, Run):
        return run_dir
    run_dir = Path(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    lines = [x for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    records = []
    for k, line in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if k < len(lines) - 1:
                raise
    if not records:
        raise ValueError(f"{run_dir / 'metrics.jsonl'} holds no epoch record")
    algo = config.get("config", {}).get("algo", "camrl" if "i_mul" in records[0] else "sac")
    return Run(run_dir, tuple(config["task_names"]), algo, config, records)


def as_array(value) -> np.ndarray:
    """A record's (nested) list -> float array, null -> NaN."""
    return np.array(value, dtype=float)


def task_ticks(ax, names, num):
    size = 10 if num <= 12 else 7
    rotation = 45 if num <= 12 else 90
    ax.set_xticks(range(num), names, rotation=rotation, ha="right", rotation_mode="anchor")
    ax.tick_params(labelsize=size)
    ax.set_yticks(range(num), names)


def save(fig, out: Path, **options) -> Path:
    """`fig` as the PNG `out` (its folder made), then closed; `options` go to `savefig`."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, **options)
    plt.close(fig)
    return out


def integer_x(ax) -> None:
    """Integer x ticks, with a range of at least 2 (one epoch alone would get fractional
    ticks around it)."""
    lo, hi = ax.get_xlim()
    if hi - lo < 2:
        mid = (lo + hi) / 2
        ax.set_xlim(mid - 1, mid + 1)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
