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
three questions (`findings`); the figures go to `<out>/figures/`.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import _figures, place_run, plan_dirs, run_plan
from run import _OneLineParser, config_from_args, parse_args
from tables import TableError, load_runs, score_metric, suite_of, write_tables

from camrl_jax.aggregate import BOOTSTRAP_REPS, paired_difference

ARMS = {  # column: (algorithm, extra run.py options)
    "sac": ("sac", ()),
    "camrl-through-adam": ("camrl", ("--omega-through-adam",)),
    "camrl": ("camrl", ()),
    "camrl-transfer": ("camrl", ("--preset", "transfer")),
    "camrl-no-mode-switch": ("camrl", ("--preset", "no_mode_switch")),
}
BASELINE = "sac"
NON_INFERIORITY = 0.05  # margin: CAMRL is non-inferior if the CI's lower end > -5% of SAC's mean
CKPT_EVERY = 5  # epochs between checkpoints: an interruption loses at most this many
MIN_SEEDS = 3  # fewer seeds support no claim (SPEC section 12)


def parse_study_args(argv=None):
    p = _OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="mt3")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seeds", type=int, default=5, help="paired seeds 0..n-1 of every arm")
    p.add_argument("--envs", help="async (default) or sync")
    p.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per task")
    p.add_argument(
        "--final-eval-episodes",
        type=int,
        default=10,
        help="episodes per task of the evaluation after the last epoch (the table's scores)",
    )
    p.add_argument("--bootstrap-reps", type=int, default=BOOTSTRAP_REPS)
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument("--out", help="default runs/study-<tasks>")
    return p.parse_args(argv)


def run_options(args, algo: str, extra, seed: int) -> list[str]:
    """The `run.py` options of one run (all but `--out`)."""
    options = [
        *("--tasks", args.tasks, "--algo", algo, "--seed", str(seed)),
        *("--epochs", str(args.epochs), "--ckpt-every", str(CKPT_EVERY)),
        *("--eval-episodes", str(args.eval_episodes)),
        *("--final-eval-episodes", str(args.final_eval_episodes)),
        *(["--envs", args.envs] if args.envs else []),
        *extra,
    ]
    return options


def plan(args, out: Path) -> dict:
    """`{(arm, seed): (run directory, TrainConfig, run.py options)}`, seed-major; each config
    the one run.py builds from those options. Raises ConfigError."""
    from camrl_jax.config import ConfigError, validate
    from camrl_jax.envs import TASK_SETS

    if args.seeds < 1 or args.epochs < 1:
        raise ConfigError(
            f"invalid seeds={args.seeds}, epochs={args.epochs}; both must be at least 1"
        )
    runs = {}
    for seed in range(args.seeds):
        for arm, (algo, extra) in ARMS.items():
            options = run_options(args, algo, extra, seed)
            cfg = validate(config_from_args(parse_args(options)), tuple(TASK_SETS))
            run_dir, cfg = place_run(out, arm, seed, cfg)
            runs[arm, seed] = (run_dir, cfg, [*options, "--out", str(run_dir), "--no-figures"])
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


def main(argv=None) -> int:
    args = parse_study_args(argv)
    from camrl_jax.config import ConfigError

    out = Path(args.out or f"runs/study-{args.tasks}")
    try:
        runs = plan(args, out)
    except ConfigError as e:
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
    text = write_tables(
        out, "study", "Study", loaded, suite, BASELINE, args.bootstrap_reps, run_dirs=dirs
    )
    minutes = run_time(p for paths in dirs.values() for p in paths) / 60
    cost = (
        f"Cost: {minutes:.1f} minutes of training in all {len(runs)} runs (their recorded wall "
        f"time, summed over resumes); this invocation ran {elapsed / 60:.1f} minutes."
    )
    text = "\n\n".join([text, findings(loaded, score_metric(suite), args.bootstrap_reps), cost])
    (out / "study.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    print(f"study written to {out / 'study.md'}")
    if not args.no_figures:
        _figures(dirs, out / "figures", args.bootstrap_reps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
