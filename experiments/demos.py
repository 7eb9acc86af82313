"""`make demos`: Ravens' oracle demonstrations, as `demos.py` of Ravens keeps them (`RAVENS.md`
4.6): train-seed episodes (seed `2 k`, even) of the oracle, kept only when the episode's total
reward is above 0.99, until `--demos` are kept per task.

    python experiments/demos.py --tasks ravens10 --demos 1000 --out runs/demos

Writes per task `<out>/<task>.npz` (`obs [N, 732]`, `action [N, 5]`, `reward [N]`,
`next_obs [N, 732]`, `terminated [N]`, `truncated [N]`, `episode [N]`: the kept episodes'
transitions) and `<out>/demos.json` (per task `kept`, `rejected`, `rejection_rate`,
`transitions`), with a progress bar per task and one line of its rejection rate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")
MAX_TRIES_PER_DEMO = 20  # train seeds tried per demonstration kept before giving up


def oracle_episode(env, seed: int) -> tuple[list[tuple], float]:
    """One oracle episode of train seed `seed`: its transitions and total reward."""
    import numpy as np

    from camrl_jax.envs.ravens.oracle import oracle_action

    obs, _ = env.reset(seed=seed)
    rng, steps, total = np.random.default_rng(seed), [], 0.0
    for _ in range(env.task.max_steps):
        action = oracle_action(env.world, env.scene, rng)
        if action is None:
            break
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps.append((obs, action, reward, next_obs, terminated, truncated))
        obs, total = next_obs, info["score"]
        if terminated or truncated:
            break
    return steps, total


def task_demos(task: str, demos: int, progress: bool = True) -> tuple[dict, dict]:
    """`(arrays, summary)` of `demos` kept episodes of `task` (module docstring)."""
    import numpy as np
    from tqdm import tqdm

    from camrl_jax.envs.ravens.env import RavensEnv

    env, rows, kept, rejected, seed = RavensEnv(task), [], 0, 0, 0
    bar = tqdm(total=demos, desc=task, disable=not progress, leave=False)
    try:
        while kept < demos:
            if seed >= 2 * MAX_TRIES_PER_DEMO * demos:
                raise RuntimeError(
                    f"{task}: {kept} of {demos} demonstrations after {seed // 2} episodes"
                )
            steps, total = oracle_episode(env, seed)
            seed += 2
            if total > 0.99:
                rows += [(*step, kept) for step in steps]
                kept += 1
                bar.update()
            else:
                rejected += 1
    finally:
        bar.close()
        env.close()
    arrays = {name: np.asarray(column) for name, column in zip(FIELDS, zip(*rows))}
    arrays = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in arrays.items()}
    rate = rejected / (kept + rejected)
    summary = {"kept": kept, "rejected": rejected, "rejection_rate": rate, "transitions": len(rows)}
    return arrays, summary


def main(argv=None) -> int:
    import numpy as np
    from oracle import ravens_tasks

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="ravens10", help="ravens10, or a list of its tasks")
    parser.add_argument("--demos", type=int, default=1000, help="episodes kept per task")
    parser.add_argument("--out", default="runs/demos", help="folder of the .npz files")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        tasks = ravens_tasks(args.tasks, args.demos, "--demos")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = {}
    for task in tasks:
        arrays, summaries[task] = task_demos(task, args.demos, not args.no_progress)
        np.savez_compressed(out / f"{task}.npz", **arrays)
        s = summaries[task]
        print(f"{task}: kept {s['kept']}, rejected {s['rejected']} ({s['rejection_rate']:.1%})")
    (out / "demos.json").write_text(json.dumps(summaries, indent=1) + "\n", encoding="utf-8")
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
