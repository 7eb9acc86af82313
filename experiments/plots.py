"""What every figure module shares: the matplotlib style (Agg backend), loading run directories
(`Run`, `load_run`, `as_runs`; `check_same_settings` that they are seeds of one configuration,
else `FigureError`), the axis conventions (`x_values`, `X_LABELS`, `SUCCESS_YLIM`),
the title every figure of runs carries (`title`: what is drawn, then the runs' budget and seeds,
`budget`) and saving a figure."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from camrl_jax.config_diff import config_differences
from camrl_jax.envs.registry import suite_of_tasks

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

    @property
    def suite(self) -> str | None:
        """The suite of the run's tasks (None: not a registered one)."""
        return suite_of_tasks(str(self.config.get("config", {}).get("tasks", "")))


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


class FigureError(ValueError):
    """Runs that cannot be drawn together; the message names the runs and the fields."""


def check_same_settings(runs: list[Run]) -> None:
    """Raise `FigureError` unless every run has the first one's settings (seed and directory
    aside), naming each differing field."""
    first = runs[0].config.get("config", {})
    for run in runs[1:]:
        differ = config_differences(first, run.config.get("config", {}), ignore=("seed", "out"))
        if differ:
            shown = "; ".join(f"{name}: {a!r} against {b!r}" for name, a, b in differ)
            raise FigureError(
                f"{run.path} and {runs[0].path} are not seeds of one configuration: they "
                f"differ in {shown}"
            )
        if run.task_names != runs[0].task_names:
            raise FigureError(f"{run.path} has tasks {run.task_names}, {runs[0].path} has others")


def as_runs(runs) -> list[Run]:
    """A run (directory or `Run`) or a list of them -> `[Run]`."""
    if isinstance(runs, (str, Path, Run)):
        return [load_run(runs)]
    return [load_run(r) for r in runs]


# --- axes -----------------------------------------------------------------------------------
SUCCESS_YLIM = (-0.03, 1.03)  # a success rate's whole range, whatever the curve reaches
X_LABELS = {"epoch": "epoch", "env_steps": "env steps per task, prefill included"}


def x_values(epochs, steps, x: str) -> np.ndarray:
    """The x of recorded epochs (0-based `epoch` fields): `epoch + 1` (the epoch's number, 1 to
    `epochs`) for `x="epoch"`, else the records' `env_steps` (per task, prefill included)."""
    if x not in X_LABELS:
        raise ValueError(f"x={x!r}: choose 'epoch' or 'env_steps'")
    return np.asarray(epochs) + 1 if x == "epoch" else np.asarray(steps, float)


# --- what every figure of runs says about them ----------------------------------------------
def seeds_of(runs) -> list:
    return [r.config.get("config", {}).get("seed", "?") for r in runs]


def seed_count(runs) -> str:
    """'1 seed (0)', '3 seeds (0, 1, 2)'."""
    seeds = ", ".join(str(s) for s in seeds_of(runs))
    return f"{len(runs)} seed{'s' if len(runs) > 1 else ''} ({seeds})"


def first_seed(runs) -> str:
    """What a figure drawn from the first of `runs` alone shows: 'seed 0', or with several
    seeds 'seed 0 only (1 of 3 seeds)'."""
    seed = seeds_of(runs)[0]
    return f"seed {seed}" if len(runs) == 1 else f"seed {seed} only (1 of {len(runs)} seeds)"


def budget(runs, seeds: str | None = None) -> str:
    """'<tasks>, <E> epochs x <K> env steps per task (+ <P> prefill), <seeds>' from the first
    run's `config.json` ('?' where it lacks a field; '(after imitation)' for a run with
    demonstrations, which has no prefill); `seeds` defaults to `seed_count(runs)`."""
    cfg = runs[0].config.get("config", {})
    get = lambda name: cfg.get(name, "?")
    first = "after imitation" if cfg.get("demos") else f"+ {get('prefill')} prefill"
    return (
        f"{get('tasks')}, {get('epochs')} epochs x {get('steps_per_epoch')} env steps per task "
        f"({first}), {seeds or seed_count(runs)}"
    )


def title(fig, text: str, runs, seeds: str | None = None, **options) -> None:
    """`fig`'s title: `text`, then on a line of its own the runs' `budget`; `options` go to
    `suptitle`."""
    fig.suptitle(f"{text}\n{budget(runs, seeds)}", **options)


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
