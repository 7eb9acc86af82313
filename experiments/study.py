"""`make study`: does CAMRL help? A pre-registered comparison with paired seeds.

    python experiments/study.py                                  # mt3, 30 epochs, 5 seeds
    python experiments/study.py --tasks mt10 --epochs 150 --seeds 5   # the full study

Arms (fixed before any result was seen; every arm runs seeds 0..n-1, so seed s of each arm
starts from the same networks and environments):

- `sac`: independent SAC, the baseline;
- `camrl-through-adam`: CAMRL with Omega's parameter terms in the loss Adam sees (the
  behaviour before SPEC section 6's decision, option `omega_through_adam`);
- `camrl`: CAMRL as SPEC section 6 decides (a decoupled step after Adam);
- `camrl-transfer`: CAMRL with `PRESET=transfer` (a row radius that allows a real mixture of
  other tasks' actors, see the README);
- `camrl-no-mode-switch`: CAMRL with `PRESET=no_mode_switch` (every epoch after warm-up is a
  curriculum epoch).

Runs go to `<out>/<arm>/seed<s>/` (default out: `runs/study-<tasks>`), seed by seed so that an
interrupted study holds complete pairs. A finished run is reused only if its configuration is
identical (else the arm goes to `<arm>-<digest>/`, as in `make compare`); an unfinished one is
resumed from its last checkpoint (every `CKPT_EVERY` epochs); one interrupted before its first
checkpoint is moved aside to `<dir>.interrupted-<time>/` and started again. `<out>/study.md`
holds the tables of SPEC section 12 (rliable's aggregates with 95% CIs, the probability of
improvement and the paired per-seed differences against `sac`) and the answers to the study's
three questions (`findings`); the figures go to `<out>/figures/`. `--from-json
<out>/study-scores.json` rebuilds every `study.*` file from the score matrices alone (no runs).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import _figures, place_run, plan_dirs, run_plan
from report import command_line
from tables import (
    TableError,
    load_runs,
    rebuild_from_json,
    score_metric,
    suite_of,
    write_tables,
)

from camrl_jax.aggregate import BOOTSTRAP_REPS, paired_difference

ARMS = {  # arm: (algorithm, CAMRL preset, further camrl.* changes)
    "sac": ("sac", "default", {}),
    "camrl-through-adam": ("camrl", "default", {"omega_through_adam": True}),
    "camrl": ("camrl", "default", {}),
    "camrl-transfer": ("camrl", "transfer", {}),
    "camrl-no-mode-switch": ("camrl", "no_mode_switch", {}),
}
BASELINE = "sac"
NON_INFERIORITY = 0.05  # margin: CAMRL is non-inferior if the CI's lower end > -5% of SAC's mean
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
    runs = {}
    for seed in range(base.seed, base.seed + args.seeds):
        for arm, (algo, preset_name, changes) in ARMS.items():
            camrl = dataclasses.replace(preset(preset_name), **changes)
            cfg = base.replace(algo=algo, seed=seed, out="", camrl=camrl)
            run_dir, cfg = place_run(out, arm, seed, validate(cfg, tuple(TASK_SETS)))
            runs[arm, seed] = (run_dir, cfg, [*to_args(cfg), "--no-figures"])
    return runs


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


def findings(runs: dict, score: str, reps: int) -> str:
    """The study's three questions, answered from paired differences of the per-seed task mean
    of `score` with 95% bootstrap CIs over the seeds."""
    matrix = lambda arm: runs[arm].success if score == "success" else runs[arm].returns
    seeds = min(len(r.seeds) for r in runs.values())
    pairs = (
        ("camrl", "sac", "Is fixed CAMRL non-inferior to SAC?"),
        (
            "camrl",
            "camrl-through-adam",
            "Does the fix change the outcome against the old behaviour?",
        ),
        ("camrl-transfer", "camrl", "Does PRESET=transfer help or hurt (against fixed CAMRL)?"),
        ("camrl-transfer", "sac", "PRESET=transfer against SAC"),
        ("camrl-no-mode-switch", "camrl", "PRESET=no_mode_switch against fixed CAMRL"),
    )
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
    for x, y, question in pairs:
        d = paired_difference(matrix(x)[:seeds], matrix(y)[:seeds], reps=reps)
        margin = -NON_INFERIORITY * abs(base) if (x, y) == ("camrl", "sac") else None
        answer = verdict(d, margin) if seeds >= MIN_SEEDS else "no claim (too few seeds)"
        interval = f"[{d.low:+.3f}, {d.high:+.3f}]"
        lines.append(f"| {question} `{x}` - `{y}` | {d.point:+.3f} | {interval} | {answer} |")
    lines += [
        "",
        f"Non-inferiority margin: {NON_INFERIORITY:.0%} of SAC's mean {score} ({base:.3f}).",
    ]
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
    cost = (document.get("extra") or {}).get("cost", "Cost: not recorded.")
    text = "\n\n".join([text, findings(runs, score, reps), cost])
    (Path(path).parent / "study.md").write_text(text + "\n", encoding="utf-8")
    return text


def _main(argv=None) -> int:
    from camrl_jax.config import ConfigError

    try:
        args, base = parse_study_args(argv)
        if args.from_json:
            print(rebuild_study(Path(args.from_json), command_line(__file__, argv)))
            return 0
        out = Path(base.out or f"runs/study-{base.tasks.replace(',', '+')}")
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
        extra={"cost": cost},
    )
    text = "\n\n".join([text, findings(loaded, score_metric(suite), args.bootstrap_reps), cost])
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
