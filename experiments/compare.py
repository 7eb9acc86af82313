"""`make compare`: several algorithms on the same tasks, seeds and budget, one table.

    python experiments/compare.py --tasks mt10 --algos camrl,sac --seeds 1 --epochs 20

Each run goes to `<out>/<algo>/seed<s>/` (a full run directory); the side-by-side table of
the final deterministic evaluation (per-task mean return with the standard error over seeds
in brackets, the best in bold; then the success rate) is written to `<out>/compare.md` and
`<out>/compare.csv`.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import _OneLineParser


def final_eval(run_dir: Path) -> dict:
    """The last record with an evaluation of a run directory."""
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [r for r in records if r.get("eval_return") is not None][-1]


def finished(run_dir: Path, epochs: int) -> bool:
    """Whether `run_dir` holds a complete run of `epochs` epochs (then compare reuses it)."""
    path = run_dir / "metrics.jsonl"
    if not path.exists() or not path.read_text().strip():
        return False
    return json.loads(path.read_text().splitlines()[-1])["epoch"] == epochs - 1


def mean_se(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over axis 0 (seeds); the error is 0 with one seed."""
    mean = values.mean(axis=0)
    se = values.std(axis=0, ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0 * mean
    return mean, se


def write_table(out: Path, task_names, results: dict, budget: str) -> str:
    """`results[algo] = (returns [S, T], success [S, T])` -> compare.md / compare.csv."""
    algos = list(results)
    stats = {a: (*mean_se(r[0]), *mean_se(r[1])) for a, r in results.items()}
    header = "| task | " + " | ".join(algos) + " |"
    lines = [
        f"# Comparison ({budget})",
        "",
        "Mean deterministic evaluation return (standard error over seeds); best in bold.",
        "",
        header,
        "|---" + "|---:" * len(algos) + "|",
    ]
    rows = [
        [
            "task",
            *(f"{a}_{k}" for a in algos for k in ("return", "return_se", "success", "success_se")),
        ]
    ]
    for t, name in enumerate([*task_names, "mean"]):
        pick = (lambda x, t=t: x[t]) if t < len(task_names) else (lambda x: x.mean())
        means = [pick(stats[a][0]) for a in algos]
        best = int(np.argmax(means))
        cells = []
        for k, a in enumerate(algos):
            cell = f"{means[k]:.1f} ({pick(stats[a][1]):.1f})"
            cells.append(f"**{cell}**" if k == best and len(algos) > 1 else cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        rows.append([name, *(f"{pick(stats[a][i]):.4f}" for a in algos for i in range(4))])
    lines += ["", "Success rate:", "", header, "|---" + "|---:" * len(algos) + "|"]
    for t, name in enumerate(task_names):
        lines.append(
            f"| {name} | "
            + " | ".join(f"{stats[a][2][t]:.2f} ({stats[a][3][t]:.2f})" for a in algos)
            + " |"
        )
    text = "\n".join(lines) + "\n"
    (out / "compare.md").write_text(text, encoding="utf-8")
    with open(out / "compare.csv", "w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerows(rows)
    return text


def main(argv=None) -> int:
    p = _OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="mt10")
    p.add_argument("--algos", default="camrl,sac", help="comma-separated algorithms")
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..n-1 per algorithm")
    p.add_argument("--epochs", type=int)
    p.add_argument("--envs")
    p.add_argument("--preset", default="default")
    p.add_argument("--prior", default="")
    p.add_argument("--out", help="default runs/compare-<tasks>-<time>")
    args = p.parse_args(argv)
    from camrl_jax.config import ConfigError, TrainConfig, preset, validate
    from camrl_jax.envs import TASK_SETS

    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out or f"runs/compare-{args.tasks}-{stamp}")
    try:
        camrl = preset(args.preset, **({"prior": args.prior} if args.prior else {}))
        base = {k: v for k, v in (("epochs", args.epochs), ("envs", args.envs)) if v}
        if args.seeds < 1:
            raise ConfigError(f"invalid seeds={args.seeds}; it must be at least 1")
        configs = {
            (algo, seed): validate(
                TrainConfig(
                    tasks=args.tasks,
                    algo=algo,
                    seed=seed,
                    out=str(out / algo / f"seed{seed}"),
                    camrl=camrl,
                    **base,
                ),
                tuple(TASK_SETS),
            )
            for algo in args.algos.split(",")
            for seed in range(args.seeds)
        }
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # One process per run: each gets a fresh JAX runtime and forks its env workers cleanly.
    for (algo, seed), cfg in configs.items():
        if finished(Path(cfg.out), cfg.epochs):
            print(f"{algo} seed {seed}: using the finished run in {cfg.out}")
            continue
        cmd = [
            sys.executable,
            str(Path(__file__).parent / "run.py"),
            "--tasks",
            args.tasks,
            "--algo",
            algo,
            "--seed",
            str(seed),
            "--out",
            cfg.out,
            "--preset",
            args.preset,
            *(["--prior", args.prior] if args.prior else []),
            *(["--epochs", str(args.epochs)] if args.epochs else []),
            *(["--envs", args.envs] if args.envs else []),
        ]
        code = subprocess.run(cmd).returncode
        if code:
            print(f"error: run {algo} seed {seed} failed (exit code {code})", file=sys.stderr)
            return code
    results, names = {}, None
    for algo in args.algos.split(","):
        evals = [final_eval(out / algo / f"seed{s}") for s in range(args.seeds)]
        names = json.loads((out / algo / "seed0" / "config.json").read_text())["task_names"]
        results[algo] = (
            np.array([e["eval_return"] for e in evals], float),
            np.array([e["eval_success"] for e in evals], float),
        )
    cfg0 = next(iter(configs.values()))
    budget = (
        f"{args.tasks}, {cfg0.epochs} epochs x {cfg0.steps_per_epoch} steps per task, "
        f"{args.seeds} seed(s)"
    )
    print(write_table(out, names, results, budget))
    print(f"table written to {out / 'compare.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
