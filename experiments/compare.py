"""`make compare`: several algorithms (and CAMRL ablation presets) on the same tasks, seeds and
budget, one table.

    python experiments/compare.py --tasks mt10 --algos camrl,sac --seeds 3 --epochs 20 \
        --baseline sac
    python experiments/compare.py --tasks mt10 --algos "" --presets default,amrl,c0 --seeds 3
    python experiments/compare.py --tasks mt10 --algos camrl --distral-grid --seeds 3

Each run goes to `<out>/<algo>/seed<s>/` (a full run directory; seeds 0..n-1), each preset's
CAMRL runs to `<out>/camrl-<preset>/seed<s>/`; with `--distral-grid` the paper's nine Distral
settings `(1/beta, epsilon)` run as columns `distral-ib<1/beta>-lr<epsilon>` (the paper reports
the best one). A finished run is reused only if its stored configuration equals the requested
one in every field; a directory that holds a run of other settings is left alone and the run
goes to `<out>/<column>-<digest>/seed<s>/` instead (the digest names the settings), with a line
saying which fields differ. The tables (experiments/tables.py: per-task means with standard
errors, rliable's IQM, mean, median and optimality gap with 95% CIs, and with `--baseline`
the probability of improvement and the paired per-seed differences against it) go to
`<out>/compare.*`, the presets' to `<out>/ablation.*` (baseline: the `default` preset); the
comparison figures (experiments/figures.py) to `<out>/figures/`.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import _OneLineParser, config_from_args, parse_args
from tables import (
    ABLATION_PREFIX,
    TableError,
    ablation_table,
    algorithm_table,
    load_runs,
)

from camrl_jax.aggregate import BOOTSTRAP_REPS
from camrl_jax.config import config_differences, config_fields


def finished(run_dir: Path, epochs: int) -> bool:
    """Whether `run_dir` holds a complete run of `epochs` epochs: its last record is of the last
    epoch and holds the final evaluation."""
    path = run_dir / "metrics.jsonl"
    if not path.exists() or not path.read_text().strip():
        return False
    try:
        last = json.loads(path.read_text().splitlines()[-1])
        return last["epoch"] == epochs - 1 and last.get("eval_return") is not None
    except (json.JSONDecodeError, KeyError, TypeError):
        return False


def stored_config(run_dir: Path) -> dict | None:
    """The configuration in `run_dir/config.json`, or None if there is none (not a run)."""
    try:
        return json.loads((run_dir / "config.json").read_text(encoding="utf-8"))["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def settings_digest(cfg) -> str:
    """8 hex digits naming every setting of `cfg` but the seed and the directory."""
    fields = {k: v for k, v in config_fields(cfg).items() if k not in ("seed", "out")}
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:8]


def place_run(out: Path, column: str, seed: int, cfg):
    """`(run directory, cfg with that out)` of one run: `<out>/<column>/seed<s>/` unless it holds
    a run of other settings, then `<out>/<column>-<digest>/seed<s>/` (printed, naming the
    fields). Raises ConfigError if that one is taken too (it never is but by a digest clash)."""
    from camrl_jax.config import ConfigError

    for group in (column, f"{column}-{settings_digest(cfg)}"):
        run_dir = out / group / f"seed{seed}"
        wanted = cfg.replace(out=str(run_dir))
        stored = stored_config(run_dir)
        if stored is None:
            return run_dir, wanted
        differ = config_differences(stored, wanted)
        if not differ:
            return run_dir, wanted
        shown = "; ".join(f"{name}: {a!r} there, {b!r} here" for name, a, b in differ)
        print(f"{column} seed {seed}: {run_dir} holds a run with other settings ({shown})")
    raise ConfigError(f"no directory for {column} seed {seed}: {run_dir} is taken as well")


def set_aside_if_unresumable(run_dir: Path) -> None:
    """A run directory with records but no checkpoint cannot be resumed: move it to
    `<dir>.interrupted-<time>` (nothing is deleted) so the run starts again."""
    from camrl_jax.train import has_checkpoint

    if (run_dir / "metrics.jsonl").exists() and not has_checkpoint(run_dir):
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        aside = run_dir.with_name(f"{run_dir.name}.interrupted-{stamp}")
        run_dir.rename(aside)
        print(f"{run_dir} was interrupted before its first checkpoint: moved to {aside}")


def run_plan(plan: dict) -> int:
    """Train every run of `plan` (`{(column, seed): (run_dir, cfg, run.py options)}`) that has
    not finished, one process each (a fresh JAX runtime; env workers fork cleanly): an
    unfinished run resumes from its checkpoint, one interrupted before its first is set aside
    and started again. Returns 0, or the exit code of the first run that failed."""
    for (column, seed), (run_dir, cfg, options) in plan.items():
        if finished(run_dir, cfg.epochs):
            print(f"{column} seed {seed}: using the finished run in {run_dir} (same settings)")
            continue
        set_aside_if_unresumable(run_dir)
        cmd = [sys.executable, str(Path(__file__).parent / "run.py"), *options]
        code = subprocess.run(cmd).returncode
        if code:
            print(f"error: run {column} seed {seed} failed (exit code {code})", file=sys.stderr)
            return code
    return 0


def plan_dirs(plan: dict) -> dict[str, list[Path]]:
    """`{column: [run directory of each seed]}` of a plan."""
    dirs = {}
    for (column, _), (run_dir, _, _) in plan.items():
        dirs.setdefault(column, []).append(run_dir)
    return dirs


def _names(text: str) -> list[str]:
    """`"a,b,,a"` -> `["a", "b"]`: comma-separated names, blanks and repeats dropped."""
    return list(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))


def distral_column(inv_beta: float, lr: float) -> str:
    """The column (and directory) name of one Distral grid setting."""
    return f"distral-ib{inv_beta:g}-lr{lr:g}"


def distral_args(distral) -> list[str]:
    """`run.py` options of a Distral setting."""
    return ["--distral-inv-beta", repr(distral.inv_beta), "--distral-lr", repr(distral.lr)]


def algorithm_columns(args) -> list[str]:
    """The columns of the algorithm table: `--algos`, then the Distral grid's."""
    from camrl_jax.config import DISTRAL_GRID

    grid = [distral_column(b, e) for b, e in DISTRAL_GRID] if args.distral_grid else []
    return _names(args.algos) + grid


def run_options(args, algo: str, preset_name: str, distral, seed: int) -> list[str]:
    """The `run.py` options of one run (all but `--out`)."""
    options = [
        *("--tasks", args.tasks, "--algo", algo, "--seed", str(seed), "--preset", preset_name),
        *(["--prior", args.prior] if args.prior else []),
        *(distral_args(distral) if algo == "distral" else []),
    ]
    for flag in ("epochs", "envs", "curriculum", "eval_episodes", "final_eval_episodes"):
        value = getattr(args, flag)
        if value not in (None, ""):
            options += [f"--{flag.replace('_', '-')}", str(value)]
    for flag in ("kappa", "radius"):
        if getattr(args, flag, None) is not None:
            options += [f"--{flag}", repr(getattr(args, flag))]
    if getattr(args, "omega_through_adam", False):
        options.append("--omega-through-adam")
    return options


def _plan(args, out: Path) -> dict:
    """`{(column, seed): (run directory, TrainConfig, run.py options)}` of every run, each config
    the one `run.py` builds from those options; raises ConfigError."""
    from camrl_jax.config import DISTRAL_GRID, ConfigError, DistralConfig, validate
    from camrl_jax.envs import TASK_SETS

    algos, presets = _names(args.algos), _names(args.presets)
    if not algos and not presets and not args.distral_grid:
        raise ConfigError("nothing to run: --algos and --presets are both empty")
    if args.seeds < 1:
        raise ConfigError(f"invalid seeds={args.seeds}; it must be at least 1")
    if args.baseline and args.baseline not in algorithm_columns(args):
        raise ConfigError(
            f"unknown baseline {args.baseline!r}; valid choices: the compared algorithms "
            f"{', '.join(algorithm_columns(args))}"
        )
    columns = [(algo, algo, args.preset, DistralConfig()) for algo in algos]
    columns += [(f"{ABLATION_PREFIX}{name}", "camrl", name, DistralConfig()) for name in presets]
    if args.distral_grid:
        columns += [
            (distral_column(b, e), "distral", args.preset, DistralConfig(inv_beta=b, lr=e))
            for b, e in DISTRAL_GRID
        ]
    plan = {}
    for column, algo, preset_name, distral in columns:
        for seed in range(args.seeds):
            options = run_options(args, algo, preset_name, distral, seed)
            cfg = validate(config_from_args(parse_args(options)), tuple(TASK_SETS))
            run_dir, cfg = place_run(out, column, seed, cfg)
            plan[column, seed] = (run_dir, cfg, [*options, "--out", str(run_dir)])
    return plan


def parse_compare_args(argv=None):
    """The command line of `make compare` (see the module docstring)."""
    p = _OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="mt10")
    p.add_argument("--algos", default="camrl,sac", help="comma-separated algorithms")
    p.add_argument(
        "--presets",
        default="",
        help="comma-separated CAMRL ablation presets (default, no_mode_switch, amrl, a_inf, "
        "...); each runs to <out>/camrl-<preset>/ and an ablation table is written",
    )
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..n-1 per algorithm / preset")
    p.add_argument("--epochs", type=int)
    p.add_argument("--envs")
    p.add_argument("--curriculum", help="MiniGrid: mrcl (default) or none, for every algorithm")
    p.add_argument("--eval-episodes", type=int, help="evaluation episodes per task (default 10)")
    p.add_argument(
        "--final-eval-episodes", type=int, help="final evaluation episodes per task (default 50)"
    )
    p.add_argument(
        "--distral-grid",
        action="store_true",
        help="also run Distral at the paper's nine (1/beta, epsilon) settings",
    )
    p.add_argument("--preset", default="default", help="the CAMRL preset of --algos camrl")
    p.add_argument("--prior", default="")
    p.add_argument("--kappa", type=float, help="CAMRL's weight of Omega_t (every CAMRL run)")
    p.add_argument("--radius", type=float, help="CAMRL's l1-ball radius (every CAMRL run)")
    p.add_argument(
        "--omega-through-adam",
        action="store_true",
        help="CAMRL: Omega's parameter terms through Adam (the literal form; every CAMRL run)",
    )
    p.add_argument(
        "--baseline",
        default="",
        help="an algorithm of --algos: report every other's probability of improvement over it "
        "and the paired per-seed differences",
    )
    p.add_argument(
        "--bootstrap-reps",
        type=int,
        default=BOOTSTRAP_REPS,
        help=f"bootstrap replications of every confidence interval (default {BOOTSTRAP_REPS})",
    )
    p.add_argument("--no-figures", action="store_true", help="do not draw the comparison figures")
    p.add_argument("--out", help="default runs/compare-<tasks>-<time>")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_compare_args(argv)
    from camrl_jax.config import ConfigError
    from camrl_jax.envs import get_task_set

    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or f"runs/compare-{args.tasks}-{stamp}")
    try:
        plan = _plan(args, out)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    code = run_plan(plan)
    if code:
        return code
    dirs = plan_dirs(plan)
    try:
        runs = {column: load_runs(paths) for column, paths in dirs.items()}
    except TableError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    suite = get_task_set(args.tasks).suite
    columns = algorithm_columns(args)
    algos = {c: r for c, r in runs.items() if c in columns}
    presets = {c[len(ABLATION_PREFIX) :]: r for c, r in runs.items() if c not in algos}
    common = dict(suite=suite, reps=args.bootstrap_reps)
    if algos:
        print(algorithm_table(out, algos, baseline=args.baseline, run_dirs=dirs, **common))
        print(f"table written to {out / 'compare.md'}")
    if presets:
        base = "default" if "default" in presets and len(presets) > 1 else ""
        preset_dirs = {c[len(ABLATION_PREFIX) :]: d for c, d in dirs.items() if c not in algos}
        print(ablation_table(out, presets, baseline=base, run_dirs=preset_dirs, **common))
        print(f"ablation table written to {out / 'ablation.md'}")
    if not args.no_figures:
        _figures(dirs, out / "figures", args.bootstrap_reps)
    return 0


def _figures(dirs: dict, out: Path, reps: int) -> None:
    """experiments/figures.py's comparison figures into `out`, and each column's seed-group
    figures into its own `figures/` (its runs drew theirs); a failure to draw them is reported
    and leaves the runs and tables as written."""
    try:
        from figures import comparison_figures, make_figures

        for name, path in comparison_figures(dirs, out, reps=reps).items():
            print(f"figure {name}: {path}")
        for paths in dirs.values():
            if len(paths) > 1:
                make_figures(paths, Path(paths[0]).parent / "figures")
        print(f"seed-group figures in {out.parent}/<column>/figures/")
    except Exception as e:  # the runs are complete; never lose them over a plot
        print(f"warning: figures not drawn ({type(e).__name__}: {e})", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
