"""What a table set records besides its tables (`experiments/tables.py`): the protocol
sentence of its captions, its provenance (command, commit, date) and its score matrices,
`<stem>-scores.json` (read back by `read_scores`) and `<stem>-scores.csv`.

The budget counts env steps per task as a run's `results.md` and TensorBoard do: the random
prefill included, evaluation episodes (and CAMRL's mutual evaluations) not.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from camrl_jax.run_log import provenance, to_jsonable
from camrl_jax.table_format import csv_number

SETTINGS = ("tasks", "epochs", "steps_per_epoch", "prefill", "demos")
"""The run settings a table's caption states (kept in `<stem>-scores.json`)."""


class TableError(ValueError):
    """A compare directory or scores file cannot be tabulated; the message names it."""


class Runs(NamedTuple):
    """The final evaluations of one column's runs: `returns` and `success` are `[S, T]`, row
    `i` from seed `seeds[i]`."""

    task_names: list[str]
    returns: np.ndarray
    success: np.ndarray
    config: dict  # config.json of the first run
    notes: list[str]  # runs that are unfinished or were skipped
    seeds: list[int]
    eval_episodes: list[int | None]  # episodes per task of each run's final evaluation
    env_steps: Sequence[int | None] = ()  # env steps per task of each run's last record


def budget_text(config: dict, env_steps: dict | None = None) -> str:
    """The budget in env steps per task as `results.md` and TensorBoard count it: the random
    prefill included, evaluation episodes not. `env_steps[column]`: the counts of its runs' last
    records; a column that counted otherwise (an on-policy run does no prefill) is named."""
    epochs, steps, prefill = (config.get(k) for k in ("epochs", "steps_per_epoch", "prefill"))
    if not (isinstance(epochs, int) and isinstance(steps, int)):
        return "an unknown number of env steps per task"
    demos = config.get("demos")  # the imitation phase instead of the random prefill
    train, prefill = epochs * steps, 0 if demos else prefill or 0
    total = train + prefill
    parts = [f"{epochs} epochs x {steps} = {train:,} training steps", "evaluation not counted"]
    other = [
        f"{column} {n:,}" + (", no prefill" if n == train else "")
        for column, counts in (env_steps or {}).items()
        for n in sorted(set(counts) - {None, total})
    ]
    if other:
        parts.append(f"recorded otherwise: {', '.join(other)}")
    counted = f"counting the {prefill:,} random prefill steps" if prefill else "no prefill"
    if demos:
        counted = "no random prefill: an imitation phase on demonstrations first"
    return f"{total:,} env steps per task, {counted} ({'; '.join(parts)})"


def protocol_text(config: dict, seeds: int, eval_episodes, env_steps: dict | None = None) -> str:
    """The caption sentence every table carries (SPEC section 12): budget in env steps per
    task (`budget_text`), seeds, evaluation episodes; with fewer than 3 seeds, that no
    difference can be claimed. `config` is a run's `config.json` "config"; `eval_episodes` the
    episodes of the final evaluations (one value, or several if the runs differ)."""
    budget = budget_text(config, env_steps)
    shown = sorted({e for e in eval_episodes if e is not None})
    episodes = "episodes not recorded"
    if shown:
        span = f"{shown[0]}" if len(shown) == 1 else f"{shown[0]}-{shown[-1]}"
        episodes = f"{span} deterministic episodes per task"
    text = f"Budget: {budget}; {seeds} seed(s); final evaluation: {episodes}."
    if seeds < 3:
        text += " With fewer than 3 seeds no claim of a difference is possible."
    return text


def score_matrices(runs: dict, run_dirs: dict | None = None) -> dict:
    """The `runs x tasks` matrices the tables used, as JSON (NaN as null): per column its seeds,
    run directories (if given), evaluation episodes, env steps, `return` and `success`."""
    first = next(iter(runs.values()))
    columns = {
        column: {
            "seeds": list(r.seeds),
            **({"run_dirs": [str(d) for d in run_dirs[column]]} if run_dirs else {}),
            "eval_episodes": list(r.eval_episodes),
            "env_steps": list(r.env_steps),
            "return": r.returns,
            "success": r.success,
        }
        for column, r in runs.items()
    }
    return to_jsonable({"tasks": list(first.task_names), "columns": columns})


def score_csv(runs: dict) -> str:
    """The score matrices as long CSV: `column,seed,task,return,success` (plain numbers, NaN
    as an empty cell)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["column", "seed", "task", "return", "success"])
    for column, r in runs.items():
        for i, seed in enumerate(r.seeds):
            for t, task in enumerate(r.task_names):
                values = (r.returns[i][t], r.success[i][t])
                writer.writerow([column, seed, task, *map(csv_number, values)])
    return out.getvalue()


def write_scores(out: Path, stem: str, runs: dict, run_dirs: dict | None, fields: dict) -> None:
    """`<out>/<stem>-scores.json` (`fields`, then `score_matrices`; strict JSON, NaN as null)
    and `<out>/<stem>-scores.csv` (`score_csv`)."""
    document = to_jsonable({**fields, **score_matrices(runs, run_dirs)})
    text = json.dumps(document, indent=1, allow_nan=False)
    (Path(out) / f"{stem}-scores.json").write_text(text, encoding="utf-8")
    (Path(out) / f"{stem}-scores.csv").write_text(score_csv(runs), encoding="utf-8")


def command_line(script: str, argv) -> str:
    """The command `python <script> <argv>` as one shell line (argv None: this process's own
    arguments), the interpreter and the script relative to the working directory where they lie
    inside it (`.venv/bin/python experiments/tables.py`), as a user would type it."""
    argv = sys.argv[1:] if argv is None else argv
    return shlex.join([_as_typed(sys.executable), _as_typed(script), *argv])


def _as_typed(path: str) -> str:
    """`path` relative to the working directory if it lies inside it."""
    path = Path(path).absolute()
    return str(path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path)


def made_by(command: str | None = None, source: dict | None = None) -> dict:
    """A report's provenance: `camrl_jax.run_log.provenance` (commit, dirty flag, versions,
    the command line, or `command`), the date (UTC) and `made_from`, the provenance of the
    score matrices it was rebuilt from (`source`; none when made from the runs)."""
    made = provenance()
    made["command_line"] = command or made["command_line"]
    made["date"] = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    return {**made, **({"made_from": source} if source else {})}


def _commit(made: dict) -> str:
    commit = made.get("git_commit")
    if not commit:
        return "an unrecorded commit"
    return f"commit `{commit[:12]}`" + (
        " with uncommitted changes" if made.get("git_dirty") else ""
    )


def provenance_text(made: dict, scores: str, run_dirs: bool) -> str:
    """The Markdown line of a report's provenance (`made_by`); `scores`: its scores file."""
    text = f"Made by `{made['command_line']}` at {_commit(made)} on {made['date']}"
    source = made.get("made_from")
    if source:
        text += (
            f", from the score matrices in `{scores}`, which "
            f"`{source.get('command_line') or 'an unrecorded command'}` made at "
            f"{_commit(source)} on {source.get('date') or 'an unrecorded date'}"
        )
    text += "."
    if run_dirs:
        text += (
            f" The run folders named in `{scores}` are local to the machine that made the runs; "
            "they are not committed."
        )
    return text


def read_scores(path: Path) -> dict:
    """A `<stem>-scores.json` (`write_scores`); raises `TableError` naming the file."""
    try:
        document = json.loads(Path(path).read_text(encoding="utf-8"))
        if not isinstance(document["tasks"], list):
            raise TypeError("tasks is not a list")
        for name, column in document["columns"].items():
            missing = {"seeds", "return", "success"} - set(column)
            if missing:
                raise KeyError(f"column {name!r} has no {', '.join(sorted(missing))}")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise TableError(f"{path} is not a scores JSON of experiments/tables.py ({e})") from None
    return document


def runs_from_scores(document: dict) -> dict:
    """`{column: Runs}` of a scores JSON (`read_scores`): the matrices and the settings."""
    config = {"config": dict(document.get("settings") or {})}
    return {
        column: Runs(
            list(document["tasks"]),
            np.array(c["return"], float),
            np.array(c["success"], float),
            config,
            [],
            list(c["seeds"]),
            list(c.get("eval_episodes") or [None] * len(c["seeds"])),
            list(c.get("env_steps") or []),
        )
        for column, c in document["columns"].items()
    }
