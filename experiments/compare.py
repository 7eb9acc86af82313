"""`make compare`: several algorithms (and CAMRL ablation presets) on the same tasks, seeds and
budget, one table.

    python experiments/compare.py --tasks mt10 --algos camrl,sac --seeds 3 --epochs 20 \
        --baseline sac
    python experiments/compare.py --tasks mt10 --algos "" --presets default,amrl,c0 --seeds 3
    python experiments/compare.py --tasks mt10 --algos camrl --distral-grid --seeds 3

Every `TrainConfig` field is a flag as in `run.py` (`--help`): `--seed` is the first seed,
`--out` the comparison's folder, and each of `--algos` replaces `--algo`. Each run goes to
`<out>/<algo>/seed<s>/` (a full run directory; seeds seed..seed+n-1), each preset's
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

import dataclasses
import datetime as dt
import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import command_line
from tables import (
    ABLATION_PREFIX,
    TableError,
    ablation_table,
    algorithm_table,
    load_runs,
)

from camrl_jax.aggregate import BOOTSTRAP_REPS
from camrl_jax.config import TrainConfig
from camrl_jax.config_diff import config_differences, config_fields
from camrl_jax.run_dir import set_aside_if_unresumable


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
        differ = config_differences(stored, wanted, defaults=TrainConfig())
        if not differ:
            return run_dir, wanted
        shown = "; ".join(f"{name}: {a!r} there, {b!r} here" for name, a, b in differ)
        print(f"{column} seed {seed}: {run_dir} holds a run with other settings ({shown})")
    raise ConfigError(f"no directory for {column} seed {seed}: {run_dir} is taken as well")


def start_run(cmd: list[str]) -> int:
    """One `run.py` command in its own process; its exit code."""
    return subprocess.run(cmd).returncode


def run_plan(plan: dict) -> int:
    """Train every run of `plan` (`{(column, seed): (run_dir, cfg, run.py options)}`) that has
    not finished, one process each (a fresh JAX runtime; env workers fork cleanly): an
    unfinished run resumes from its checkpoint, one interrupted before its first is set aside
    and started again. Returns 0, or the exit code of the first run that failed. A Ctrl-C or
    SIGTERM reaches the running run, which saves and stops (`camrl_jax.interrupt`); the plan
    then stops with its exit code, and running it again resumes it."""
    from camrl_jax.interrupt import StopRequest

    for (column, seed), (run_dir, cfg, options) in plan.items():
        if finished(run_dir, cfg.epochs):
            print(f"{column} seed {seed}: using the finished run in {run_dir} (same settings)")
            continue
        set_aside_if_unresumable(run_dir)
        cmd = [sys.executable, str(Path(__file__).parent / "run.py"), *options]
        with StopRequest():  # (the first signal is the run's to handle; a second stops here too)
            code = start_run(cmd)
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


def algorithm_columns(args) -> list[str]:
    """The columns of the algorithm table: `--algos`, then the Distral grid's."""
    from camrl_jax.config import DISTRAL_GRID

    grid = [distral_column(b, e) for b, e in DISTRAL_GRID] if args.distral_grid else []
    return _names(args.algos) + grid


def explicit_camrl(args, base) -> dict:
    """The `camrl.*` fields the command line set beyond `--preset`'s (`{field: value}`): every
    preset column keeps them."""
    from camrl_jax.config import preset

    default = preset(args.preset)
    return {
        f.name: getattr(base.camrl, f.name)
        for f in dataclasses.fields(default)
        if getattr(base.camrl, f.name) != getattr(default, f.name)
    }


def _plan(args, base, out: Path) -> dict:
    """`{(column, seed): (run directory, TrainConfig, run.py options)}` of every run: `base` (the
    command line's config) with each column's algorithm, preset and Distral setting, and each
    seed; the options are the flags that rebuild that config (`camrl_jax.cli.to_args`). Raises
    ConfigError."""
    from camrl_jax.cli import to_args
    from camrl_jax.config import DISTRAL_GRID, ConfigError, preset, validate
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
    explicit, distral = explicit_camrl(args, base), base.distral
    columns = [(algo, algo, args.preset, distral) for algo in algos]
    columns += [(f"{ABLATION_PREFIX}{name}", "camrl", name, distral) for name in presets]
    if args.distral_grid:
        columns += [
            (distral_column(b, e), "distral", args.preset, distral.__class__(distral.alpha, b, e))
            for b, e in DISTRAL_GRID
        ]
    plan = {}
    for column, algo, preset_name, distral_cfg in columns:
        for seed in range(base.seed, base.seed + args.seeds):
            cfg = base.replace(
                algo=algo,
                seed=seed,
                out="",
                camrl=preset(preset_name, **explicit),
                distral=distral_cfg,
            )
            cfg = validate(cfg, tuple(TASK_SETS))
            run_dir, cfg = place_run(out, column, seed, cfg)
            plan[column, seed] = (run_dir, cfg, to_args(cfg))
    return plan


@dataclass(frozen=True)
class CompareOptions:
    """Options of `compare.py`; the runs' settings are `TrainConfig`'s flags (module docstring)."""

    algos: str = "camrl,sac"  # comma-separated algorithms, one column each (replace --algo)
    presets: str = ""  # comma-separated CAMRL presets, each a column of the ablation table
    preset: str = "default"  # the CAMRL preset of --algos camrl
    net: str = "paper"  # network preset of every run (config.NETS)
    seeds: int = 1  # seeds seed..seed+n-1 of every column
    distral_grid: bool = False  # also Distral at the paper's nine (1/beta, epsilon) settings
    baseline: str = ""  # an algorithm of --algos: probability of improvement, paired differences
    bootstrap_reps: int = BOOTSTRAP_REPS  # bootstrap replications of every confidence interval
    figures: bool = True  # draw the comparison figures


def parse_compare_args(argv=None):
    """`(CompareOptions, TrainConfig)` of `make compare`'s command line."""
    from camrl_jax.cli import parse

    return parse(CompareOptions, argv, description=__doc__.splitlines()[0], prog="compare.py")


def _main(argv=None) -> int:
    from camrl_jax.config import ConfigError
    from camrl_jax.envs import get_task_set

    try:
        args, base = parse_compare_args(argv)
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path(base.out or f"runs/compare-{base.tasks}-{stamp}")
        plan = _plan(args, base, out)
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
    suite = get_task_set(base.tasks).suite
    columns = algorithm_columns(args)
    algos = {c: r for c, r in runs.items() if c in columns}
    presets = {c[len(ABLATION_PREFIX) :]: r for c, r in runs.items() if c not in algos}
    common = dict(suite=suite, reps=args.bootstrap_reps, command=command_line(__file__, argv))
    if algos:
        print(algorithm_table(out, algos, baseline=args.baseline, run_dirs=dirs, **common))
        print(f"table written to {out / 'compare.md'}")
    if presets:
        base = "default" if "default" in presets and len(presets) > 1 else ""
        preset_dirs = {c[len(ABLATION_PREFIX) :]: d for c, d in dirs.items() if c not in algos}
        print(ablation_table(out, presets, baseline=base, run_dirs=preset_dirs, **common))
        print(f"ablation table written to {out / 'ablation.md'}")
    if args.figures:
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
        for column, paths in dirs.items():
            if len(paths) > 1:
                make_figures(paths, Path(paths[0]).parent / "figures", name=column)
        print(f"seed-group figures in {out.parent}/<column>/figures/")
    except Exception as e:  # the runs are complete; never lose them over a plot
        print(f"warning: figures not drawn ({type(e).__name__}: {e})", file=sys.stderr)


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
