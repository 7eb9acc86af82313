"""`make compare`: several algorithms (and CAMRL ablation presets) on the same tasks, seeds and
budget, one table.

    python experiments/compare.py --tasks mt10 --algos camrl,sac --seeds 3 --epochs 20
    python experiments/compare.py --tasks mt10 --algos "" --presets default,amrl,c0 --seeds 3
    python experiments/compare.py --tasks mt10 --algos camrl --distral-grid --seeds 3

Each run goes to `<out>/<algo>/seed<s>/` (a full run directory; seeds 0..n-1), each preset's
CAMRL runs to `<out>/camrl-<preset>/seed<s>/`; with `--distral-grid` the paper's nine Distral
settings `(1/beta, epsilon)` run as columns `distral-ib<1/beta>-lr<epsilon>` (the paper reports
the best one). Finished runs are reused. The side-by-side table
of the final deterministic evaluation (per-task mean return with the standard error over seeds
in brackets, the best in bold, the mean over tasks; then for Meta-World and MiniGrid the success
rate with its mean over tasks and IQM over seeds) is written to `<out>/compare.{md,csv,tex}`,
the presets' table to `<out>/ablation.{md,csv,tex}` (see experiments/tables.py).
"""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import _OneLineParser
from tables import (
    ABLATION_PREFIX,
    ablation_table,
    algorithm_table,
    budget_text,
    final_eval,  # noqa: F401  (part of this script's interface)
    load_group,
)


def finished(run_dir: Path, epochs: int) -> bool:
    """Whether `run_dir` holds a complete run of `epochs` epochs (then compare reuses it)."""
    path = run_dir / "metrics.jsonl"
    if not path.exists() or not path.read_text().strip():
        return False
    try:
        return json.loads(path.read_text().splitlines()[-1])["epoch"] == epochs - 1
    except (json.JSONDecodeError, KeyError):
        return False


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


def _configs(args, out: Path) -> dict:
    """`{(column dir, seed): (TrainConfig, preset name)}` of every run; raises ConfigError."""
    from camrl_jax.config import (
        DISTRAL_GRID,
        ConfigError,
        DistralConfig,
        TrainConfig,
        preset,
        validate,
    )
    from camrl_jax.envs import TASK_SETS

    algos, presets = _names(args.algos), _names(args.presets)
    if not algos and not presets and not args.distral_grid:
        raise ConfigError("nothing to run: --algos and --presets are both empty")
    if args.seeds < 1:
        raise ConfigError(f"invalid seeds={args.seeds}; it must be at least 1")
    prior = {"prior": args.prior} if args.prior else {}
    fields = (("epochs", args.epochs), ("envs", args.envs), ("curriculum", args.curriculum))
    base = {k: v for k, v in fields if v}
    runs = [(algo, algo, args.preset, DistralConfig()) for algo in algos]
    runs += [(f"{ABLATION_PREFIX}{name}", "camrl", name, DistralConfig()) for name in presets]
    if args.distral_grid:
        runs += [
            (distral_column(b, e), "distral", args.preset, DistralConfig(inv_beta=b, lr=e))
            for b, e in DISTRAL_GRID
        ]
    camrl = {name: preset(name, **prior) for name in dict.fromkeys([args.preset, *presets])}
    return {
        (column, seed): (
            validate(
                TrainConfig(
                    tasks=args.tasks,
                    algo=algo,
                    seed=seed,
                    out=str(out / column / f"seed{seed}"),
                    camrl=camrl[name],
                    distral=distral,
                    **base,
                ),
                tuple(TASK_SETS),
            ),
            name,
        )
        for column, algo, name, distral in runs
        for seed in range(args.seeds)
    }


def main(argv=None) -> int:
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
    p.add_argument(
        "--distral-grid",
        action="store_true",
        help="also run Distral at the paper's nine (1/beta, epsilon) settings",
    )
    p.add_argument("--preset", default="default", help="the CAMRL preset of --algos camrl")
    p.add_argument("--prior", default="")
    p.add_argument("--out", help="default runs/compare-<tasks>-<time>")
    args = p.parse_args(argv)
    from camrl_jax.config import ConfigError
    from camrl_jax.envs import TASK_SETS

    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or f"runs/compare-{args.tasks}-{stamp}")
    try:
        configs = _configs(args, out)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # One process per run: each gets a fresh JAX runtime and forks its env workers cleanly.
    for (column, seed), (cfg, preset_name) in configs.items():
        if finished(Path(cfg.out), cfg.epochs):
            print(f"{column} seed {seed}: using the finished run in {cfg.out}")
            continue
        cmd = [
            sys.executable,
            str(Path(__file__).parent / "run.py"),
            "--tasks",
            args.tasks,
            "--algo",
            cfg.algo,
            "--seed",
            str(seed),
            "--out",
            cfg.out,
            "--preset",
            preset_name,
            *(["--prior", args.prior] if args.prior else []),
            *(["--epochs", str(args.epochs)] if args.epochs else []),
            *(["--envs", args.envs] if args.envs else []),
            *(["--curriculum", args.curriculum] if args.curriculum else []),
            *(distral_args(cfg.distral) if cfg.algo == "distral" else []),
        ]
        code = subprocess.run(cmd).returncode
        if code:
            print(f"error: run {column} seed {seed} failed (exit code {code})", file=sys.stderr)
            return code
    runs = {
        column: load_group(out / column, range(args.seeds))
        for column in dict.fromkeys(column for column, _ in configs)
    }
    names = next(iter(runs.values())).task_names
    cfg0 = next(iter(configs.values()))[0]
    budget = budget_text(args.tasks, cfg0.epochs, cfg0.steps_per_epoch, args.seeds)
    suite = TASK_SETS[args.tasks.lower()].suite
    columns = algorithm_columns(args)
    algos = {c: (r.returns, r.success) for c, r in runs.items() if c in columns}
    presets = {
        c[len(ABLATION_PREFIX) :]: (r.returns, r.success) for c, r in runs.items() if c not in algos
    }
    if algos:
        print(algorithm_table(out, names, algos, budget, suite))
        print(f"table written to {out / 'compare.md'}")
    if presets:
        print(ablation_table(out, names, presets, budget, suite))
        print(f"ablation table written to {out / 'ablation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
