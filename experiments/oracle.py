"""`make oracle`: Ravens' oracle on test-seed episodes of each task (`RAVENS.md` 1.0 and 5).

    python experiments/oracle.py --tasks ravens10 --episodes 20 [--out runs/oracle]

Episode `k` of a task is its scene of test seed `2 k + 1` (Ravens: train seeds even, test
seeds odd). Writes `<out>/oracle.json`: per task `episodes`, `completion` (the fraction whose
total reward is above 0.99), `mean_total_reward` (what Ravens and the paper call "success
(%)"), `mean_length` (steps) and `cpu_s_per_episode`; and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def oracle_table(tasks, episodes: int) -> dict:
    """`{task: {episodes, completion, mean_total_reward, mean_length, cpu_s_per_episode}}`."""
    import numpy as np

    from camrl_jax.envs.ravens.env import RavensEnv
    from camrl_jax.envs.ravens.oracle import oracle_action

    table = {}
    for task in tasks:
        env, totals, lengths = RavensEnv(task), [], []
        began = time.process_time()
        try:
            for k in range(episodes):
                seed = 2 * k + 1
                env.reset(seed=seed, options={"test": True})
                rng, info = np.random.default_rng(seed), {"score": 0.0}
                for _ in range(env.task.max_steps):
                    action = oracle_action(env.world, env.scene, rng)
                    if action is None:
                        break
                    _, _, terminated, truncated, info = env.step(action)
                    if terminated or truncated:
                        break
                totals.append(info["score"])
                lengths.append(env.t)
        finally:
            env.close()
        table[task] = {
            "episodes": episodes,
            "completion": float(np.mean(np.asarray(totals) > 0.99)),
            "mean_total_reward": float(np.mean(totals)),
            "mean_length": float(np.mean(lengths)),
            "cpu_s_per_episode": (time.process_time() - began) / episodes,
        }
    return table


def ravens_tasks(name: str, count: int, count_flag: str) -> tuple[str, ...]:
    """The tasks of `name` (ravens10 or a list of its tasks), checked with a count option of
    theirs (`count_flag`, at least 1); ValueError in one line otherwise."""
    from camrl_jax.envs.registry import UnknownTaskSetError, get_task_set

    try:
        task_set = get_task_set(name)
    except UnknownTaskSetError as e:
        raise ValueError(str(e)) from None
    if task_set.suite != "ravens" or count < 1:
        raise ValueError(f"--tasks must be ravens10 or its tasks, {count_flag} >= 1")
    return task_set.tasks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="ravens10", help="ravens10, or a list of its tasks")
    parser.add_argument("--episodes", type=int, default=100, help="test-seed episodes per task")
    parser.add_argument("--out", default="runs/oracle", help="folder of oracle.json")
    args = parser.parse_args(argv)
    try:
        tasks = ravens_tasks(args.tasks, args.episodes, "--episodes")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = oracle_table(tasks, args.episodes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "oracle.json").write_text(json.dumps(table, indent=1) + "\n", encoding="utf-8")
    print("| task | completion | mean total reward | mean length | CPU s / episode |")
    print("|---|---:|---:|---:|---:|")
    for task, row in table.items():
        print(
            f"| {task} | {row['completion']:.2f} | {row['mean_total_reward']:.3f} | "
            f"{row['mean_length']:.1f} | {row['cpu_s_per_episode']:.2f} |"
        )
    print(f"written to {out / 'oracle.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
