"""Results tables of a compare directory: algorithms side by side, CAMRL ablation presets.

    python experiments/tables.py runs/compare-mt10-20250101-120000 [--baseline sac]

A compare directory holds run directories `<out>/<algo>/seed<s>/` and
`<out>/camrl-<preset>/seed<s>/`; each run counts with its final evaluation (`final_eval`).
`algorithm_table` writes `<out>/compare.*` (algorithms as columns), `ablation_table` writes
`<out>/ablation.*` (presets as columns). Each has the per-task mean return with the standard
error over seeds and the mean over tasks, for suites with a success flag (Meta-World, MiniGrid,
Ravens) the same of the success rate, and then the rliable aggregates of the `runs x tasks` score
matrix (the success rate; Ravens: the return, its mean total reward; SPEC section 12;
`camrl_jax.aggregate`): IQM, mean, median and optimality gap with 95% stratified-bootstrap CIs
and, against a baseline, the probability of improvement and the paired per-seed differences.
Files: `<stem>.md` (all of it), `<stem>.csv` (the per-task tables),
`<stem>.tex`, `<stem>-aggregates.csv` and the score matrices `<stem>-scores.json` / `.csv`.
Every caption states the budget, the seeds and the evaluation episodes; the Markdown and the
JSON record the command, commit and date that made them. The command line rebuilds both from
an existing compare directory, or (`--from-json`) every file of a table set from its
`<stem>-scores.json` alone (no run directories needed).

    python experiments/tables.py --from-json runs/compare-mt10-20250101-120000/compare-scores.json
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import (
    SETTINGS,
    Runs,
    TableError,
    command_line,
    made_by,
    protocol_text,
    provenance_text,
    read_scores,
    runs_from_scores,
    write_scores,
)

from camrl_jax.aggregate import (
    BOOTSTRAP_REPS,
    Comparison,
    compare_columns,
    mean_se,
    summarize_over_tasks,
)
from camrl_jax.envs.registry import (
    SUCCESS_SUITES,
    TASK_SETS,
    return_digits,
    score_metric,
    suite_of_tasks,
)
from camrl_jax.table_format import (
    Table,
    comparison_caption,
    comparison_cells,
    comparison_csv,
    tables_to_csv,
    text_table_latex,
    text_table_markdown,
)

ABLATION_PREFIX = "camrl-"
"""A preset's runs live in `<out>/camrl-<preset>/seed<s>/`."""

TITLES = {"compare": "Comparison", "ablation": "CAMRL ablation presets", "study": "Study"}


def final_eval(run_dir: Path) -> dict:
    """The last record of `run_dir/metrics.jsonl` holding `eval_return`."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise TableError(f"no metrics.jsonl in {run_dir}")
    evals = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        try:
            record = json.loads(line) if line.strip() else {}
        except json.JSONDecodeError as e:
            raise TableError(f"{path} line {n} is not JSON ({e.msg})") from None
        if record.get("eval_return") is not None:
            evals.append(record)
    if not evals:
        raise TableError(f"{path} has no record with eval_return (no evaluation yet)")
    return evals[-1]


def _seed_dirs(group_dir: Path) -> list[Path]:
    found = [d for d in group_dir.iterdir() if re.fullmatch(r"seed\d+", d.name) and d.is_dir()]
    return sorted(found, key=lambda d: int(d.name[4:]))


def load_group(group_dir: Path, seeds=None) -> Runs:
    """`load_runs` of `group_dir/seed<s>/` for `seeds` (every seed directory if None)."""
    group_dir = Path(group_dir)
    dirs = [group_dir / f"seed{s}" for s in seeds] if seeds is not None else _seed_dirs(group_dir)
    if not dirs:
        raise TableError(f"no evaluated runs in {group_dir} (expected seed<s>/metrics.jsonl)")
    return load_runs(dirs, required=seeds is not None)


def load_runs(run_dirs, required: bool = True) -> Runs:
    """The final evaluations of `run_dirs` (runs of one configuration but the seed).

    With `required`, each run must have an evaluation (else `TableError`); without, runs that
    have none are skipped and named in `notes`, as are runs that are not finished.
    """
    names, rows, config, notes, first = None, [], None, [], None
    for run_dir in map(Path, run_dirs):
        try:
            record = final_eval(run_dir)
        except TableError as e:
            if required:
                raise
            notes.append(f"skipped {run_dir}: {e}")
            continue
        try:
            run_cfg = json.loads((run_dir / "config.json").read_text(encoding="utf-8"))
            run_names = list(run_cfg["task_names"])
        except (OSError, ValueError, KeyError, TypeError):
            raise TableError(f"{run_dir / 'config.json'} is missing or has no task_names") from None
        if names is not None and run_names != names:
            raise TableError(f"{run_dir} has tasks {run_names}; {first} has {names}")
        names, config, first = run_names, config or run_cfg, first or run_dir
        settings = run_cfg.get("config", {})
        epochs = settings.get("epochs")
        if epochs is not None and record["epoch"] != epochs - 1:
            notes.append(
                f"{run_dir} is unfinished: its last evaluation is of epoch {record['epoch'] + 1} "
                f"of {epochs}"
            )
        success = record.get("eval_success")
        success = [np.nan] * len(names) if success is None else success
        seed = settings.get("seed", int(run_dir.name[4:]) if run_dir.name[4:].isdigit() else 0)
        rows.append((record["eval_return"], success, seed, *map(record.get, COUNTS)))
    if not rows:
        raise TableError(f"no evaluated runs in {', '.join(map(str, run_dirs))}")
    returns, success = (np.array([r[i] for r in rows], float) for i in (0, 1))
    return Runs(names, returns, success, config, notes, *([r[i] for r in rows] for i in (2, 3, 4)))


COUNTS = ("eval_episodes", "env_steps")  # what `Runs` keeps of each run's last evaluation


def suite_of(task_names) -> str | None:
    """The suite of the registered task set holding all of `task_names`, or None."""
    names = set(task_names)
    return next((ts.suite for ts in TASK_SETS.values() if names <= set(ts.tasks)), None)


def build_tables(task_names, results: dict, suite: str | None = None, note: str = "") -> list:
    """`results[column] = (returns [S, T], success [S, T])` -> the return table and, for a
    suite in `SUCCESS_SUITES`, the success-rate table (`suite` None: inferred from the tasks);
    `note` ends each caption (the protocol). S may differ between columns; NaN marks a missing
    value (see `camrl_jax.aggregate`)."""
    names, columns = list(task_names), list(results)
    if not columns:
        raise ValueError("no results to tabulate")
    arrays = {}
    for key, (ret, suc) in results.items():
        ret, suc = np.asarray(ret, float), np.asarray(suc, float)
        if ret.ndim != 2 or ret.shape[1] != len(names) or suc.shape != ret.shape:
            raise ValueError(
                f"results[{key!r}] has returns {ret.shape} and success {suc.shape}; expected "
                f"[S, T] with T = {len(names)} tasks"
            )
        arrays[key] = (ret, suc)
    suite = suite or suite_of(names)
    metrics = [("return", 0, return_digits(suite), "Deterministic evaluation return")]
    if suite in SUCCESS_SUITES:
        metrics.append(("success", 1, 2, "Deterministic evaluation success rate"))
    tables, t = [], len(names)
    for name, index, digits, what in metrics:
        mean = np.full((t + 1, len(columns)), np.nan)  # rows: the tasks, then "mean"
        se = mean.copy()
        for c, key in enumerate(columns):
            values = arrays[key][index]
            mean[:t, c], se[:t, c] = mean_se(values)
            mean[t, c], se[t, c] = summarize_over_tasks(values)
        caption = (
            f"{what} per task, the mean over seeds (standard error in brackets); best in bold. "
            f"mean: the mean over tasks. {note}"
        ).strip()
        tables.append(
            Table(
                [*names, "mean"],
                columns,
                mean,
                se,
                digits=digits,
                name=name,
                caption=caption,
                summary_rows=1,
            )
        )
    return tables


# --- rliable aggregates ------------------------------------------------------------------------
def compare_runs(
    runs: dict, suite: str | None, baseline: str = "", reps: int = BOOTSTRAP_REPS
) -> Comparison:
    """`runs[column] = Runs` -> `camrl_jax.aggregate.compare_columns` of their final
    evaluations (score: the success rate where the suite has one, else the return)."""
    if baseline and baseline not in runs:
        raise TableError(f"baseline {baseline!r} is not among the columns {', '.join(runs)}")
    values = {c: {"success": r.success, "return": r.returns} for c, r in runs.items()}
    seeds = {c: list(r.seeds) for c, r in runs.items()}
    return compare_columns(values, seeds, score_metric(suite), baseline, reps)


# --- writing -----------------------------------------------------------------------------------
def write_tables(
    out: Path,
    stem: str,
    title: str,
    runs: dict,
    suite: str | None = None,
    baseline: str = "",
    reps: int = BOOTSTRAP_REPS,
    run_dirs: dict | None = None,
    command: str | None = None,
    source: dict | None = None,
    extra: dict | None = None,
) -> str:
    """Every file of one table set (see the module docstring) for `runs[column] = Runs`;
    returns the Markdown text. `command`, `source`: see `report.made_by`; `extra`: the scores
    JSON's "extra" field (what a caller adds, e.g. a study's cost)."""
    out, first = Path(out), next(iter(runs.values()))
    names, settings = first.task_names, first.config.get("config", {})
    seeds = min(len(r.seeds) for r in runs.values())
    episodes = [e for r in runs.values() for e in r.eval_episodes]
    note = protocol_text(settings, seeds, episodes, {c: r.env_steps for c, r in runs.items()})
    tables = build_tables(names, {c: (r.returns, r.success) for c, r in runs.items()}, suite, note)
    suite = suite or suite_of(names)
    comparison = compare_runs(runs, suite, baseline, reps)
    sizes = [len(r.seeds) for r in runs.values()]
    caption = comparison_caption(comparison, sizes, len(names), note)
    header, rows = comparison_cells(comparison, return_digits(suite))
    made = made_by(command, source)
    made_line = provenance_text(made, f"{stem}-scores.json", bool(run_dirs))
    heading = f"{title}: {settings['tasks']}" if settings.get("tasks") else title
    aggregates = [
        f"## Aggregates ({comparison.score})",
        "",
        text_table_markdown(header, rows, caption),
    ]
    text = "\n".join(
        [f"# {heading}", "", made_line, "", *(t.to_markdown() for t in tables), *aggregates]
    )
    (out / f"{stem}.md").write_text(text, encoding="utf-8")
    (out / f"{stem}.csv").write_text(tables_to_csv(tables), encoding="utf-8")
    (out / f"{stem}-aggregates.csv").write_text(comparison_csv(comparison), encoding="utf-8")
    fields = dict(stem=stem, title=title, score=comparison.score, suite=suite, baseline=baseline)
    fields |= dict(bootstrap_reps=reps, settings={k: settings.get(k) for k in SETTINGS})
    write_scores(out, stem, runs, run_dirs, {**fields, "provenance": made, "extra": extra or {}})
    latex = [f"% {heading}; written by experiments/tables.py, needs \\usepackage{{booktabs}}"]
    latex.append(f"% {made_line}")
    latex += [t.to_latex(label=f"tab:{stem}-{t.name}") for t in tables]
    latex.append(text_table_latex(header, rows, caption, f"tab:{stem}-aggregates"))
    (out / f"{stem}.tex").write_text("\n".join(latex), encoding="utf-8")
    return text


def rebuild_from_json(path: Path, command: str | None = None) -> tuple[str, dict, dict]:
    """Every file of the table set of `path` (a `<stem>-scores.json`) rebuilt from it alone, in
    its folder, with its own baseline and replications: `(Markdown, {column: Runs}, the JSON)`."""
    path = Path(path)
    doc = read_scores(path)
    stem = doc.get("stem") or path.name.removesuffix("-scores.json")
    dirs = {c: v["run_dirs"] for c, v in doc["columns"].items() if "run_dirs" in v}
    source = doc.get("provenance") or {}
    runs = runs_from_scores(doc)
    text = write_tables(
        path.parent,
        stem,
        doc.get("title") or TITLES.get(stem, stem),
        runs,
        doc.get("suite"),
        doc.get("baseline") or "",
        doc.get("bootstrap_reps") or BOOTSTRAP_REPS,
        dirs if len(dirs) == len(runs) else None,
        command,
        source.get("made_from", source) or None,
        doc.get("extra"),
    )
    return text, runs, doc


def algorithm_table(out, runs: dict, suite=None, baseline="", reps=BOOTSTRAP_REPS, **kw) -> str:
    """`runs[algo] = Runs` -> `<out>/compare.*`; returns the Markdown text."""
    return write_tables(Path(out), "compare", "Comparison", runs, suite, baseline, reps, **kw)


def ablation_table(out, runs: dict, suite=None, baseline="", reps=BOOTSTRAP_REPS, **kw) -> str:
    """`runs[preset] = Runs` (CAMRL with each ablation preset, e.g. default, no_mode_switch,
    amrl, a_inf, ...) -> `<out>/ablation.*`; returns the Markdown text."""
    return write_tables(
        Path(out), "ablation", "CAMRL ablation presets", runs, suite, baseline, reps, **kw
    )


def rebuild(out: Path, baseline: str = "", reps: int = BOOTSTRAP_REPS, argv=None) -> str:
    """Rebuild the tables of the compare directory `out` from its runs; returns the Markdown.
    Notes on unfinished or skipped runs go to stderr. `baseline` (a column of the algorithm
    table) adds the comparisons against it; the ablation table's baseline is `default`.
    `argv`: the command line's arguments, recorded in the reports (`command_line`)."""
    out = Path(out)
    if not out.is_dir():
        raise TableError(f"no compare directory {str(out)!r}")
    groups = {d.name: d for d in sorted(out.iterdir()) if d.is_dir() and _seed_dirs(d)}
    if not groups:
        raise TableError(f"no runs in {out}: expected <out>/<algo>/seed<s>/metrics.jsonl")
    runs = {name: load_group(d) for name, d in groups.items()}
    first = next(iter(runs))
    names = runs[first].task_names
    for name, r in runs.items():
        for note in r.notes:
            print(f"note: {note}", file=sys.stderr)
        if r.task_names != names:
            raise TableError(f"{out / name} has tasks {r.task_names}; {out / first} has {names}")
    config = runs[first].config.get("config", {})
    suite = suite_of_tasks(str(config.get("tasks", "")))
    algos = {k: r for k, r in runs.items() if not k.startswith(ABLATION_PREFIX)}
    presets = {
        k[len(ABLATION_PREFIX) :]: r for k, r in runs.items() if k.startswith(ABLATION_PREFIX)
    }
    texts, command = [], command_line(__file__, argv)
    if algos:
        texts.append(algorithm_table(out, algos, suite, baseline, reps, command=command))
    if presets:
        presets = _preset_order(presets)
        base = "default" if "default" in presets and len(presets) > 1 else ""
        texts.append(ablation_table(out, presets, suite, base, reps, command=command))
    return "\n".join(texts)


def _preset_order(results: dict) -> dict:
    """Presets in `camrl_jax.config.PRESETS` order (default first), unknown ones after."""
    from camrl_jax.config import PRESETS

    known = [p for p in PRESETS if p in results]
    return {p: results[p] for p in known + sorted(set(results) - set(known))}


class _OneLineParser(argparse.ArgumentParser):
    """A bad option is one line on stderr and exit code 2 (not argparse's usage block)."""

    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def main(argv=None) -> int:
    p = _OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "out", nargs="?", help="a compare directory (<out>/<algo>/seed<s>/, <out>/camrl-<p>/...)"
    )
    p.add_argument("--baseline", default="", help="compare every algorithm against this one")
    p.add_argument(
        "--bootstrap-reps",
        type=int,
        default=BOOTSTRAP_REPS,
        help=f"bootstrap replications of every CI (default {BOOTSTRAP_REPS})",
    )
    p.add_argument(
        "--from-json",
        default="",
        help="rebuild every file of a table set from its <stem>-scores.json alone (its own "
        "baseline and replications)",
    )
    args = p.parse_args(argv)
    try:
        if bool(args.out) == bool(args.from_json):
            raise TableError("give a compare directory or --from-json <stem>-scores.json")
        if args.from_json and read_scores(args.from_json).get("stem") == "study":
            raise TableError(f"{args.from_json} is a study's: experiments/study.py --from-json")
        if args.from_json:
            print(rebuild_from_json(Path(args.from_json), command_line(__file__, argv))[0])
        else:
            print(rebuild(Path(args.out), args.baseline, args.bootstrap_reps, argv))
    except TableError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"tables written to {args.out or Path(args.from_json).parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
