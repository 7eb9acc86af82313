"""`make study`: does CAMRL help? Pre-registered comparisons with paired seeds.

    python experiments/study.py                                  # mt3, 30 epochs, 5 seeds
    python experiments/study.py --tasks mt10 --epochs 150 --seeds 5   # the full study
    python experiments/study.py --study transfer                 # the transfer study

Two studies (`--study`, `make study STUDY=`), their arms and questions fixed before any of
their results was seen; every arm runs seeds 0..n-1, so seed s of each arm starts from the
same environments (and, for arms of the same `init`, the same networks).

`fix` (the default), arms:

- `sac`: independent SAC, the baseline;
- `camrl-through-adam`: CAMRL with Omega's parameter terms in the loss Adam sees (the
  behaviour before SPEC section 6's decision, option `omega_through_adam`);
- `camrl`: CAMRL as SPEC section 6 decides (a decoupled step after Adam);
- `camrl-transfer`: CAMRL with `PRESET=transfer` (a row radius that allows a real mixture of
  other tasks' actors, see the README);
- `camrl-no-mode-switch`: CAMRL with `PRESET=no_mode_switch` (every epoch after warm-up is a
  curriculum epoch).

`transfer` (issue 28: can CAMRL's transfer help once it acts?), arms, each with its `init`
fixed (the code's default is `shared`):
- `sac`: SAC, `init=independent`;
- `sac-shared`: SAC, `init=shared`;
- `camrl-transfer`: `PRESET=transfer`, `init=independent`;
- `camrl-transfer-shared`: `PRESET=transfer`, `init=shared`, `camrl.transfer_ratio=0.1`;
- `camrl-transfer-policy`: `PRESET=transfer`, `init=independent`,
  `camrl.transfer_space=policy`, `camrl.transfer_ratio=0.1`.

Runs go to `<out>/<arm>/seed<s>/` (default out: `runs/study-<tasks>`, `runs/study-transfer-
<tasks>` for `transfer`), seed by seed so that an
interrupted study holds complete pairs. A finished run is reused only if its configuration is
identical (else the arm goes to `<arm>-<digest>/`, as in `make compare`); an unfinished one is
resumed from its last checkpoint (every `CKPT_EVERY` epochs); one interrupted before its first
checkpoint is moved aside to `<dir>.interrupted-<time>/` and started again. `<out>/study.md`
holds the tables of SPEC section 12 (rliable's aggregates with 95% CIs, the probability of
improvement and the paired per-seed differences against `sac`) and the answers to the study's
questions (`findings`); the figures go to `<out>/figures/`. `--from-json
<out>/study-scores.json` rebuilds every `study.*` file from the score matrices alone (no runs).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import _figures, place_run, plan_dirs, run_plan
from report import command_line
from tables import (
    TableError,
    load_runs,
    rebuild_from_json,
    suite_of,
    write_tables,
)

from camrl_jax.aggregate import BOOTSTRAP_REPS, paired_difference
from camrl_jax.envs.registry import score_metric


class Arm(NamedTuple):
    """One arm: its algorithm, CAMRL preset, further `camrl.*` changes and `TrainConfig`
    changes (`init`)."""

    algo: str
    preset: str = "default"
    camrl: dict | None = None  # None: no change
    run: dict | None = None


class Question(NamedTuple):
    """A paired difference `x - y` of the study and what it asks; `margin`: judged as
    non-inferiority at that fraction of the baseline's mean (else against 0)."""

    x: str
    y: str
    question: str
    margin: float | None = None


NON_INFERIORITY = 0.05  # margin: CAMRL is non-inferior if the CI's lower end > -5% of SAC's mean
HELD = {"transfer_ratio": 0.1}
STUDIES = {
    "fix": (
        {
            "sac": Arm("sac"),
            "camrl-through-adam": Arm("camrl", camrl={"omega_through_adam": True}),
            "camrl": Arm("camrl"),
            "camrl-transfer": Arm("camrl", "transfer"),
            "camrl-no-mode-switch": Arm("camrl", "no_mode_switch"),
        },
        (
            Question("camrl", "sac", "Is fixed CAMRL non-inferior to SAC?", NON_INFERIORITY),
            Question(
                "camrl",
                "camrl-through-adam",
                "Does the fix change the outcome against the old behaviour?",
            ),
            Question(
                "camrl-transfer",
                "camrl",
                "Does PRESET=transfer help or hurt (against fixed CAMRL)?",
            ),
            Question("camrl-transfer", "sac", "PRESET=transfer against SAC"),
            Question("camrl-no-mode-switch", "camrl", "PRESET=no_mode_switch against fixed CAMRL"),
        ),
    ),
    "transfer": (
        {
            "sac": Arm("sac", run={"init": "independent"}),
            "sac-shared": Arm("sac", run={"init": "shared"}),
            "camrl-transfer": Arm("camrl", "transfer", run={"init": "independent"}),
            "camrl-transfer-shared": Arm("camrl", "transfer", HELD, {"init": "shared"}),
            "camrl-transfer-policy": Arm(
                "camrl", "transfer", {**HELD, "transfer_space": "policy"}, {"init": "independent"}
            ),
        },
        (
            Question("sac-shared", "sac", "Does shared initialisation change SAC?"),
            Question("camrl-transfer", "sac", "Does a transfer arm beat SAC?"),
            Question("camrl-transfer-shared", "sac", "Does a transfer arm beat SAC?"),
            Question("camrl-transfer-policy", "sac", "Does a transfer arm beat SAC?"),
            Question(
                "camrl-transfer-shared",
                "camrl-transfer",
                "Does shared initialisation (with the held ratio) change the transfer arm?",
            ),
            Question(
                "camrl-transfer-policy",
                "camrl-transfer",
                "Does the function-space pull (with the held ratio) change the transfer arm?",
            ),
        ),
    ),
}
BASELINE = "sac"
CKPT_EVERY = 5  # epochs between checkpoints: an interruption loses at most this many
MIN_SEEDS = 3  # fewer seeds support no claim (SPEC section 12)


# The study's own defaults of the run settings (any TrainConfig flag changes them).
STUDY_DEFAULTS = {
    "tasks": "mt3",
    "epochs": 30,
    "ckpt_every": CKPT_EVERY,
    "eval_episodes": 10,
    "final_eval_episodes": 10,  # the table's scores
}


@dataclass(frozen=True)
class StudyOptions:
    """Options of `study.py`; the runs' settings are `TrainConfig`'s flags (`--tasks`,
    `--epochs`, `--envs`, ...; the study's defaults: `STUDY_DEFAULTS`)."""

    study: str = "fix"  # which pre-registered study: fix or transfer (module docstring)
    seeds: int = 5  # paired seeds seed..seed+n-1 of every arm
    bootstrap_reps: int = BOOTSTRAP_REPS  # bootstrap replications of every confidence interval
    figures: bool = True  # draw the figures
    from_json: str = ""  # rebuild study.* from this study-scores.json alone (nothing is run)


def parse_study_args(argv=None):
    """`(StudyOptions, TrainConfig)` of `make study`'s command line."""
    from camrl_jax.cli import parse
    from camrl_jax.config import TrainConfig

    defaults = TrainConfig(**STUDY_DEFAULTS)
    return parse(StudyOptions, argv, defaults=defaults, description=__doc__.splitlines()[0])


def plan(args, base, out: Path) -> dict:
    """`{(arm, seed): (run directory, TrainConfig, run.py options)}`, seed-major: `base` (the
    command line's config) with each arm's algorithm and CAMRL settings. Raises ConfigError."""
    from camrl_jax.cli import to_args
    from camrl_jax.config import ConfigError, preset, validate
    from camrl_jax.envs import TASK_SETS

    if args.seeds < 1:
        raise ConfigError(f"invalid seeds={args.seeds}; it must be at least 1")
    arms = study_arms(args.study)
    runs = {}
    for seed in range(base.seed, base.seed + args.seeds):
        for arm, row in arms.items():
            camrl = dataclasses.replace(preset(row.preset), **(row.camrl or {}))
            cfg = base.replace(algo=row.algo, seed=seed, out="", camrl=camrl, **(row.run or {}))
            run_dir, cfg = place_run(out, arm, seed, validate(cfg, tuple(TASK_SETS)))
            runs[arm, seed] = (run_dir, cfg, [*to_args(cfg), "--no-figures"])
    return runs


def study_arms(name: str) -> dict[str, Arm]:
    """The arms of study `name`; ConfigError naming the studies for any other."""
    from camrl_jax.config import ConfigError

    if name not in STUDIES:
        raise ConfigError(f"unknown study {name!r}; valid choices: {', '.join(STUDIES)}")
    return STUDIES[name][0]


def verdict(diff, margin: float | None = None) -> str:
    """Words for a paired difference's 95% CI: against 0, or (margin) a non-inferiority test."""
    if margin is not None:
        if diff.low > margin:
            return f"non-inferior (the CI's lower end {diff.low:+.3f} is above {margin:+.3f})"
        return (
            f"non-inferiority not shown (the CI's lower end {diff.low:+.3f} is not above "
            f"{margin:+.3f})"
        )
    if diff.low > 0:
        return "higher (the CI excludes 0)"
    if diff.high < 0:
        return "lower (the CI excludes 0)"
    return "no difference detected (the CI includes 0)"


def findings(runs: dict, score: str, reps: int, study: str = "fix") -> str:
    """Study `study`'s questions, answered from paired differences of the per-seed task mean of
    `score` with 95% bootstrap CIs over the seeds."""
    matrix = lambda arm: runs[arm].success if score == "success" else runs[arm].returns
    seeds = min(len(r.seeds) for r in runs.values())
    lines = [
        "## Findings",
        "",
        f"Paired differences of the per-seed mean over tasks of the final evaluation {score} "
        f"(seeds 0..{seeds - 1}, 95% percentile-bootstrap CIs over seeds, {reps} replications).",
    ]
    if seeds < MIN_SEEDS:
        claim = f"**{seeds} seed(s) support no claim** (at least {MIN_SEEDS} are needed)"
        lines += ["", f"{claim}; the differences below are reported, not judged."]
    lines += ["", "| question | difference | 95% CI | answer |", "|---|---|---|---|"]
    base = float(matrix(BASELINE)[:seeds].mean())
    questions = STUDIES[study][1]
    for x, y, question, fraction in questions:
        d = paired_difference(matrix(x)[:seeds], matrix(y)[:seeds], reps=reps)
        margin = None if fraction is None else -fraction * abs(base)
        answer = verdict(d, margin) if seeds >= MIN_SEEDS else "no claim (too few seeds)"
        interval = f"[{d.low:+.3f}, {d.high:+.3f}]"
        lines.append(f"| {question} `{x}` - `{y}` | {d.point:+.3f} | {interval} | {answer} |")
    for fraction in sorted({q.margin for q in questions if q.margin is not None}):
        lines += ["", f"Non-inferiority margin: {fraction:.0%} of SAC's mean {score} ({base:.3f})."]
    return "\n".join(lines)


def run_time(run_dirs) -> float:
    """Seconds of training the runs took (their last records' `wall_time`, summed over resumes)."""
    total = 0.0
    for run_dir in run_dirs:
        lines = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
        total += float(json.loads(lines[-1]).get("wall_time", 0.0)) if lines else 0.0
    return total


def rebuild_study(path: Path, command: str | None = None) -> str:
    """Every `study.*` file rebuilt from `path` (a `study-scores.json`) alone: the tables, the
    findings and the cost it recorded; returns the text of `study.md`."""
    text, runs, document = rebuild_from_json(path, command)
    score, reps = document.get("score", "success"), document.get("bootstrap_reps", BOOTSTRAP_REPS)
    extra = document.get("extra") or {}
    cost, study = extra.get("cost", "Cost: not recorded."), extra.get("study", "fix")
    text = "\n\n".join([text, findings(runs, score, reps, study), cost])
    (Path(path).parent / "study.md").write_text(text + "\n", encoding="utf-8")
    return text


def _main(argv=None) -> int:
    from camrl_jax.config import ConfigError

    try:
        args, base = parse_study_args(argv)
        if args.from_json:
            print(rebuild_study(Path(args.from_json), command_line(__file__, argv)))
            return 0
        study_arms(args.study)
        prefix = "study" if args.study == "fix" else f"study-{args.study}"
        out = Path(base.out or f"runs/{prefix}-{base.tasks.replace(',', '+')}")
        runs = plan(args, base, out)
    except (ConfigError, TableError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    began = time.perf_counter()
    code = run_plan(runs)
    if code:
        return code
    elapsed = time.perf_counter() - began
    dirs = plan_dirs(runs)
    try:
        loaded = {arm: load_runs(paths) for arm, paths in dirs.items()}
    except TableError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    names = next(iter(loaded.values())).task_names
    suite = suite_of(names)
    out.mkdir(parents=True, exist_ok=True)
    minutes = run_time(p for paths in dirs.values() for p in paths) / 60
    cost = (
        f"Cost: {minutes:.1f} minutes of training in all {len(runs)} runs (their recorded wall "
        f"time, summed over resumes); this invocation ran {elapsed / 60:.1f} minutes."
    )
    command = command_line(__file__, argv)
    text = write_tables(
        out,
        "study",
        "Study",
        loaded,
        suite,
        BASELINE,
        args.bootstrap_reps,
        dirs,
        command,
        extra={"cost": cost, "study": args.study},
    )
    score = score_metric(suite)
    text = "\n\n".join([text, findings(loaded, score, args.bootstrap_reps, args.study), cost])
    (out / "study.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    print(f"study written to {out / 'study.md'}")
    if args.figures:
        _figures(dirs, out / "figures", args.bootstrap_reps)
    return 0


def main(argv=None) -> int:
    """`_main`, with a second Ctrl-C during a run as one line and the shell's exit status."""
    from camrl_jax.interrupt import RunInterrupted

    try:
        return _main(argv)
    except RunInterrupted as e:
        print(
            f"{e.signal_name}: stopped at once; every run keeps its last checkpoint",
            file=sys.stderr,
        )
        return e.exit_code


if __name__ == "__main__":
    sys.exit(main())
