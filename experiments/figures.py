"""Figures of a run, of a seed group and of a comparison, as PNG files (matplotlib, Agg).

    python experiments/figures.py RUN [RUN ...] [--out DIR] [--x epoch|env_steps]
    python experiments/figures.py --soft-rank --out DIR      # the paper's Figure 2

Several run directories are seeds of one configuration: they must agree in every setting but
the seed and the directory, else the command exits with code 2 naming the differing fields.
One run's figures go to `<RUN>/figures/`; several runs' to a directory of their own,
`<common parent>/figures-<n>-runs-<digest>/` (with `runs.txt` listing them), never over a
run's own figures. Per run or seed group (`make_figures`):
- `curves.png`: the mean over tasks of the evaluation success rate (suites with a success flag),
  the evaluation return and the training return, with a 95% bootstrap band over seeds (none
  for one seed, and the title says so);
- `rewards.png`, `success.png`: per-task small multiples, mean and standard error over seeds
  (success rates on a fixed [0, 1] axis);
- `diagnostics.png`: each task's actor `||w||^2`, dead first-layer units and (CAMRL's
  curriculum epochs) Omega's gradient ratio over epochs, mean over seeds;
- for CAMRL (experiments/camrl_figures.py): `i_mul.png` (mean over seeds, each seed faint),
  `transfer_rank.png` and `frank_wolfe.png` (the first seed's, as their titles say).
Every title names the configuration (`name`, default the algorithm) and, on a second line, the
budget and seeds from `config.json`; an epoch axis counts epochs from 1, an env-step axis as
`metrics.jsonl`'s `env_steps` does (per task, prefill included).
`comparison_figures` (`make compare`) draws every column's task-mean curves in one figure, the
rliable interval estimates of the final scores and their performance profiles. Every figure
function writes one PNG and returns the arrays it plotted.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from camrl_figures import (  # noqa: F401  (part of this module's interface)
    TERM_LABELS,
    diagnostic_curves,
    frank_wolfe_convergence,
    frank_wolfe_progress,
    i_mul_curves,
    performance_rank,
    soft_rank_curves,
    transfer_rank,
)
from plots import (
    STYLE,
    SUCCESS_YLIM,
    X_LABELS,
    FigureError,
    Run,
    as_array,
    as_runs,
    check_same_settings,
    first_seed,
    integer_x,
    load_run,
    save,
    title,
    x_values,
)
from rliable import plot_utils
from tables import load_runs

from camrl_jax.aggregate import (
    BOOTSTRAP_REPS,
    interval_estimates,
    mean_curve,
    mean_se,
    performance_profiles,
)
from camrl_jax.envs.registry import SUCCESS_SUITES, score_metric

LABELS = {
    "eval_success": "evaluation success rate",
    "eval_return": "evaluation return",
    "train_return": "training return",
    "train_success": "training success rate",
}


def has_success(run: Run) -> bool:
    """Whether the run's suite sets a success flag (Meta-World, MiniGrid, Ravens)."""
    return run.suite in SUCCESS_SUITES


def _stack(runs: list[Run], key: str, x: str):
    """`(epochs [E], x [E], values [S, E, T])` of `key` at the epochs every run records it."""
    by_epoch = [{r["epoch"]: r for r in run.records if r.get(key) is not None} for run in runs]
    epochs = sorted(set.intersection(*(set(b) for b in by_epoch)))
    values = np.array([[as_array(b[e][key]) for e in epochs] for b in by_epoch], float)
    values = values.reshape(len(runs), len(epochs), len(runs[0].task_names))
    steps = np.array([by_epoch[0][e].get("env_steps", np.nan) for e in epochs], float)
    return np.asarray(epochs), x_values(epochs, steps, x), values


# --- per-task small multiples ---------------------------------------------------------------
def reward_stats(runs: list[Run], key: str, x: str = "epoch") -> dict | None:
    """`key` (a per-task list) over the epochs that record it, mean and SE over `runs`:
    `epochs [E]` (as recorded, from 0), `x [E]` (`x_values`), `mean [E, T]`, `se [E, T]`."""
    by_epoch = [{r["epoch"]: r for r in run.records if r.get(key) is not None} for run in runs]
    epochs = sorted(set().union(*by_epoch))
    if not epochs:
        return None
    values = np.full((len(runs), len(epochs), len(runs[0].task_names)), np.nan)
    steps = np.full(len(epochs), np.nan)
    for s, recs in enumerate(by_epoch):
        for e, epoch in enumerate(epochs):
            if epoch in recs:
                values[s, e] = as_array(recs[epoch][key])
                steps[e] = recs[epoch].get("env_steps", np.nan)
    mean, se = mean_se(values)
    return {"epochs": np.asarray(epochs), "x": x_values(epochs, steps, x), "mean": mean, "se": se}


def task_curves(runs, out: Path, keys, ylabel: str, x: str = "epoch", name=None) -> dict:
    """Per-task curves of the per-task record entries `keys` over epochs (or env steps), mean
    and SE over the seeds `runs` (one seed: its curve, no band), one subplot per task (5 a
    row); success rates on `SUCCESS_YLIM`. Returns `{key: reward_stats(...)}` for the keys
    recorded."""
    runs = as_runs(runs)
    names, band = runs[0].task_names, len(runs) > 1
    for r in runs[1:]:
        if r.task_names != names:
            raise ValueError(f"{r.path} has tasks {r.task_names}, {runs[0].path} has {names}")
    x_values([], [], x)  # checks x
    curves = {k: c for k in keys if (c := reward_stats(runs, k, x))}
    num = len(names)
    cols = min(num, 5)
    rows = math.ceil(num / cols)
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            rows, cols, figsize=(3.8 * cols, 2.9 * rows + 1.0), squeeze=False, layout="constrained"
        )
        for t, ax in enumerate(axes.flat):
            if t >= num:
                ax.set_visible(False)
                continue
            for k, (key, c) in enumerate(curves.items()):
                ok = np.isfinite(c["mean"][:, t]) & np.isfinite(c["x"])  # join across gaps
                xs, m, e = c["x"][ok], c["mean"][ok, t], c["se"][ok, t]
                marker = "." if len(xs) < 40 else None
                label = f"{LABELS[key]} (mean)" if band else LABELS[key]
                ax.plot(xs, m, color=f"C{k}", marker=marker, label=label)
                if band:
                    ax.fill_between(xs, m - e, m + e, color=f"C{k}", alpha=0.25, label="± SE")
            ax.set_title(names[t])
            ax.grid(alpha=0.3)
            integer_x(ax)
            if all(key.endswith("success") for key in curves):
                ax.set_ylim(*SUCCESS_YLIM)
            if t % cols == 0:
                ax.set_ylabel(ylabel)
            if t >= num - cols:
                ax.set_xlabel(X_LABELS[x])
        fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="outside lower center", ncol=4)
        shown = "mean ± standard error over seeds" if band else f"{first_seed(runs)}, no band"
        title(fig, f"{name or runs[0].algo}: per-task {ylabel}, {shown}", runs)
        save(fig, out)
    return curves


def reward_curves(runs, out: Path, x: str = "epoch", name=None) -> dict:
    """`task_curves` of the evaluation and training returns (the appendix reward curves)."""
    return task_curves(runs, out, ("eval_return", "train_return"), "episode return", x, name)


# --- task-mean curves with a band over seeds ------------------------------------------------
def task_mean_curves(runs, key: str, x: str = "epoch", reps: int = 2000) -> dict | None:
    """The mean over tasks of `key` at each epoch every run records it, then its mean over the
    seeds `runs` with a 95% bootstrap band (`camrl_jax.aggregate.mean_curve`): `epochs`, `x`,
    `mean`, `low`, `high` (each `[E]`) and `seeds` (how many; one seed's band is not drawn).
    Tasks with no value at a point (a training return with no finished episode) are left out
    of that point's mean; None if nothing is recorded."""
    runs = as_runs(runs)
    epochs, xs, values = _stack(runs, key, x)
    with warnings.catch_warnings():  # a point where no task has a value stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        per_seed = np.nanmean(values, axis=2) if len(epochs) else np.zeros((len(runs), 0))
    ok = np.isfinite(per_seed).all(axis=0) & np.isfinite(xs)
    if not ok.any():
        return None
    mean, low, high = mean_curve(per_seed[:, ok], reps=reps)
    curve = {"epochs": epochs[ok], "x": xs[ok], "mean": mean, "low": low, "high": high}
    return curve | {"seeds": len(runs)}


def _curve_keys(run: Run) -> list[str]:
    return [*(["eval_success"] if has_success(run) else []), "eval_return", "train_return"]


def _draw_curves(ax, curve: dict, label: str, color: str) -> None:
    marker = "." if len(curve["x"]) < 40 else None
    ax.plot(curve["x"], curve["mean"], color=color, marker=marker, label=label)
    if curve["seeds"] > 1:
        ax.fill_between(curve["x"], curve["low"], curve["high"], color=color, alpha=0.2)


def _decorate(ax, key: str, x: str) -> None:
    ax.set_title(f"{LABELS[key]}, mean over tasks")
    ax.set_xlabel(X_LABELS[x])
    ax.grid(alpha=0.3)
    if key.endswith("success"):
        ax.set_ylim(*SUCCESS_YLIM)
    if x == "epoch":
        integer_x(ax)


def summary_curves(runs, out: Path, x: str = "epoch", reps: int = 2000, name=None) -> dict:
    """`curves.png`: one panel per `_curve_keys` entry, its `task_mean_curves`. Returns them."""
    runs = as_runs(runs)
    curves = {k: c for k in _curve_keys(runs[0]) if (c := task_mean_curves(runs, k, x, reps))}
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, len(curves), figsize=(5 * len(curves), 4), squeeze=False, layout="constrained"
        )
        for ax, (key, curve) in zip(axes.flat, curves.items()):
            _draw_curves(ax, curve, name or runs[0].algo, "C0")
            _decorate(ax, key, x)
        shown = (
            "mean over seeds, 95% bootstrap band over seeds"
            if len(runs) > 1
            else f"{first_seed(runs)}, no band"
        )
        title(fig, f"{name or runs[0].algo} on {len(runs[0].task_names)} tasks: {shown}", runs)
        save(fig, out)
    return curves


# --- a run or a seed group ------------------------------------------------------------------
def make_figures(
    run_dirs: list[Path], out_dir: Path, x: str = "epoch", name: str | None = None
) -> dict[str, Path]:
    """Every figure of `run_dirs` (seeds of one configuration, `check_same_settings`) into
    `out_dir`, titled with `name` (a comparison's column; default the algorithm); the CAMRL
    figures are skipped, with a printed note, for other algorithms. Returns the PNG paths."""
    runs = as_runs(run_dirs)
    check_same_settings(runs)
    out_dir, name = Path(out_dir), name or runs[0].algo
    paths = {figure: out_dir / f"{figure}.png" for figure in ("curves", "rewards")}
    summary_curves(runs, paths["curves"], x=x, name=name)
    reward_curves(runs, paths["rewards"], x=x, name=name)
    if has_success(runs[0]):
        paths["success"] = out_dir / "success.png"
        keys = ("eval_success", "train_success")
        task_curves(runs, paths["success"], keys, "success rate", x, name)
    if diagnostic_curves(runs, out_dir / "diagnostics.png", name) is not None:
        paths["diagnostics"] = out_dir / "diagnostics.png"
    first = runs[0]
    if not first.is_camrl:
        print(
            f"{first.path}: a {first.algo} run has no CAMRL records; "
            "skipping the B - I / PR, I_mul and Frank-Wolfe figures"
        )
        return paths
    paths["transfer_rank"] = out_dir / "transfer_rank.png"
    transfer_rank(runs, paths["transfer_rank"], name=name)
    paths["i_mul"] = out_dir / "i_mul.png"
    i_mul_curves(runs, paths["i_mul"], name=name)
    if any("positions" in r for r in first.records):
        paths["frank_wolfe"] = out_dir / "frank_wolfe.png"
        frank_wolfe_convergence(runs, paths["frank_wolfe"], name=name)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "frank_wolfe_progress.json").write_text(json.dumps(frank_wolfe_progress(runs)))
    else:
        print(f"{first.path}: no curriculum epoch; skipping the Frank-Wolfe figure")
    return paths


def group_figure_dir(run_dirs) -> Path:
    """Where several runs' figures go: `<common parent>/figures-<n>-runs-<digest>/`, the digest
    naming the set of runs (one run: `<run>/figures`)."""
    paths = sorted(str(Path(r).resolve()) for r in run_dirs)
    if len(paths) == 1:
        return Path(run_dirs[0]) / "figures"
    parent = Path(os.path.commonpath(paths))
    digest = hashlib.sha256("\n".join(paths).encode()).hexdigest()[:8]
    return parent / f"figures-{len(paths)}-runs-{digest}"


# --- a comparison ---------------------------------------------------------------------------
def comparison_figures(
    dirs: dict, out: Path, x: str = "epoch", reps: int = BOOTSTRAP_REPS, band_reps: int = 2000
) -> dict:
    """`dirs[column] = [run dirs]` (`make compare`'s columns) -> into `out`:
    `comparison_curves.png` (every column's `task_mean_curves`), `interval_estimates.png`
    (rliable's IQM, mean, median and optimality gap of the final scores with 95% CIs of `reps`
    replications, as in the tables) and `performance_profile.png` (the fraction of runs x tasks
    scores above each threshold). The curves' and profiles' bands use `band_reps`."""
    out = Path(out)
    groups = {column: [load_run(d) for d in paths] for column, paths in dirs.items()}
    first = next(iter(groups.values()))[0]
    keys = _curve_keys(first)[:-1]  # the evaluation curves
    paths = {"comparison_curves": out / "comparison_curves.png"}
    every_run = [run for runs in groups.values() for run in runs]
    counts = sorted({len(runs) for runs in groups.values()})
    per_column = "-".join(map(str, counts[:: max(len(counts) - 1, 1)]))
    seeds = f"{per_column} seed{'s' if counts[-1] > 1 else ''} per column"
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, len(keys), figsize=(6 * len(keys), 4.5), squeeze=False, layout="constrained"
        )
        for ax, key in zip(axes.flat, keys):
            for k, (column, runs) in enumerate(groups.items()):
                if (curve := task_mean_curves(runs, key, x, band_reps)) is not None:
                    label = f"{column} ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
                    _draw_curves(ax, curve, label, f"C{k % 10}")
            _decorate(ax, key, x)
        fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="outside right center")
        shown = "Mean over seeds with a 95% bootstrap band over seeds"
        if counts == [1]:
            shown = "One seed per column: its curve, no band"
        elif counts[0] == 1:
            shown += " (none for a column of one seed)"
        title(fig, shown, every_run, seeds)
        save(fig, paths["comparison_curves"])
    finals = {column: load_runs(paths_) for column, paths_ in dirs.items()}
    score = score_metric(first.suite)
    scores = {c: r.success if score == "success" else r.returns for c, r in finals.items()}
    estimates = interval_estimates(scores, gap=score == "success", reps=reps)
    names = list(next(iter(estimates.values())))
    fig, _ = plot_utils.plot_interval_estimates(
        {c: np.array([e[n].point for n in names]) for c, e in estimates.items()},
        {c: np.array([[e[n].low, e[n].high] for n in names]).T for c, e in estimates.items()},
        metric_names=names,
        algorithms=list(estimates),
        xlabel=f"final {score}: point estimate and 95% CI over runs x tasks",
        row_height=max(0.45, 2.4 / len(estimates)),
        max_ticks=3,
        xlabel_y_coordinate=-0.25 if len(estimates) < 4 else -0.1,
    )
    fig.canvas.draw()  # rliable's figure has no layout engine: the title goes above its axes
    top = max(ax.get_tightbbox().transformed(fig.transFigure.inverted()).y1 for ax in fig.axes)
    shown = f"Final {score}: aggregates over runs x tasks"
    title(fig, shown, every_run, seeds, y=top + 0.03, va="bottom")
    paths["interval_estimates"] = save(fig, out / "interval_estimates.png", bbox_inches="tight")
    every = np.concatenate([s.ravel() for s in scores.values()])
    taus = (
        np.linspace(0, 1, 51) if score == "success" else np.linspace(every.min(), every.max(), 51)
    )
    profiles = performance_profiles(scores, taus, reps=band_reps)
    fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
    plot_utils.plot_performance_profiles(
        {c: np.array([e.point for e in p]) for c, p in profiles.items()},
        taus,
        performance_profile_cis={
            c: np.array([[e.low for e in p], [e.high for e in p]]) for c, p in profiles.items()
        },
        ax=ax,
        xlabel=f"final {score} (τ)",
        ylabel=r"fraction of runs x tasks with score > τ",
    )
    ax.legend(loc="upper right")
    title(fig, f"Performance profiles of the final {score}", every_run, seeds)
    paths["performance_profile"] = save(fig, out / "performance_profile.png")
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", type=Path, help="run directories (seeds of one run)")
    parser.add_argument("--out", type=Path, help="output folder (default: see above)")
    parser.add_argument(
        "--x", choices=("epoch", "env_steps"), default="epoch", help="the curves' x axis"
    )
    parser.add_argument(
        "--soft-rank", action="store_true", help="draw the paper's Figure 2 (soft rank) into --out"
    )
    args = parser.parse_args(argv)
    if args.soft_rank:
        if args.out is None:
            parser.error("--soft-rank needs --out")
        soft_rank_curves(args.out / "soft_rank.png")
        print(f"soft_rank: {args.out / 'soft_rank.png'}")
        return 0
    if not args.runs:
        parser.error("give one or more run directories (or --soft-rank)")
    for run_dir in args.runs:
        if not (run_dir / "metrics.jsonl").is_file() or not (run_dir / "config.json").is_file():
            parser.error(f"{run_dir} is not a run directory (no config.json / metrics.jsonl)")
    out = args.out or group_figure_dir(args.runs)
    try:
        paths = make_figures(args.runs, out, x=args.x)
    except FigureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if len(args.runs) > 1:
        (out / "runs.txt").write_text("".join(f"{r}\n" for r in args.runs), encoding="utf-8")
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
