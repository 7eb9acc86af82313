"""Learning check: mean evaluation return over epochs of several algorithms on one suite, against
the uniform-random policy (the issue's cheetah-vel check; any suite works).

    python experiments/learning_check.py --tasks cheetah-vel --algos camrl,sac --epochs 60

Trains each algorithm (or reuses a finished run in `<out>/<algo>/`), then writes
`learning_check.md` with one row per evaluated epoch: the task-mean deterministic evaluation
return of each algorithm, and the random policy's return measured on the same environments.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from camrl_jax.sharding import use_all_cpu_cores


def random_policy_return(tasks: str, seed: int, episodes: int) -> float:
    """Task-mean return of uniform-random actions over `episodes` episodes per task."""
    from camrl_jax.envs import make_env
    from camrl_jax.evaluate import evaluate

    rng = np.random.default_rng(seed)
    with make_env(tasks, seed=seed, vector_strategy="sync") as env:
        returns, _ = evaluate(env, lambda obs: env.random_actions(rng), episodes)
    return float(np.mean(returns))


def eval_curve(run_dir: Path) -> dict[int, float]:
    """`{epoch: task-mean eval return}` of a run's `metrics.jsonl`."""
    curve = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if "eval_return" in record:
            curve[record["epoch"]] = float(np.nanmean(np.asarray(record["eval_return"], float)))
    return curve


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="cheetah-vel")
    p.add_argument("--algos", default="camrl,sac")
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--eval-every", type=int, default=5)
    p.add_argument("--eval-episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/learning-check")
    args = p.parse_args(argv)
    use_all_cpu_cores()
    from camrl_jax.config import TrainConfig
    from camrl_jax.train import train

    out, algos, curves = Path(args.out), args.algos.split(","), {}
    for algo in algos:
        run_dir = out / algo
        if not (run_dir / "results.csv").exists():
            cfg = TrainConfig(
                tasks=args.tasks,
                algo=algo,
                epochs=args.epochs,
                eval_every=args.eval_every,
                eval_episodes=args.eval_episodes,
                final_eval_episodes=args.eval_episodes,  # one curve, one protocol
                seed=args.seed,
                out=str(run_dir),
                progress=False,
            )
            train(cfg)
        curves[algo] = eval_curve(run_dir)
    random_return = random_policy_return(args.tasks, args.seed, args.eval_episodes)
    epochs = sorted(set().union(*curves.values()))
    lines = [
        f"# Learning check: {args.tasks}, seed {args.seed}",
        "",
        f"Task-mean deterministic evaluation return ({args.eval_episodes} episodes per task); "
        f"uniform-random policy: {random_return:.1f}.",
        "",
        "| epoch | " + " | ".join(algos) + " |",
        "| --- | " + " | ".join("---" for _ in algos) + " |",
    ]
    for epoch in epochs:
        cells = [f"{curves[a][epoch]:.1f}" if epoch in curves[a] else "" for a in algos]
        lines.append(f"| {epoch + 1} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "learning_check.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
