"""`make experiment`: train one run and write its directory (see README for the options).

Bad input (unknown task set or algorithm, invalid number, a missing optional simulator) prints
one line naming the bad value and the valid choices (or how to install), and exits with code 2;
a NaN/inf in training exits with code 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from camrl_jax.sharding import use_all_cpu_cores


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


def parse_args(argv=None) -> argparse.Namespace:
    p = _OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--tasks",
        default="mt10",
        help="task set: mt10, mt50, mt3, mt1, minigrid9, cheetah-vel, ant-dir, atari10",
    )
    p.add_argument(
        "--algo",
        default="camrl",
        help="algorithm: camrl (default), sac, ac, mtsac, mhsac, pcgrad, distral, softmodule, "
        "yolor",
    )
    p.add_argument("--preset", default="default", help="CAMRL ablation preset (see README)")
    p.add_argument("--prior", default="", help="prior difficulty ranking for term5: mt10")
    p.add_argument("--kappa", type=float, help="CAMRL: weight of Omega_t (default: the preset's)")
    p.add_argument(
        "--radius",
        type=float,
        help="CAMRL: l1-ball radius of each row of B (default: the preset's)",
    )
    p.add_argument(
        "--omega-through-adam",
        action="store_true",
        help="CAMRL: Omega's parameter terms in the loss Adam sees (the literal form), instead of "
        "a decoupled step after Adam",
    )
    p.add_argument("--epochs", type=int, help="epochs of steps_per_epoch env steps per task")
    p.add_argument("--seed", type=int, help="random seed (the first one, with --seeds)")
    p.add_argument(
        "--seeds",
        type=int,
        help="run this many seeds one after another, each in <out>/seed<s>/ (default 1)",
    )
    p.add_argument(
        "--out",
        help="run directory (default runs/<tasks>-<algo>-seed<seed>-<time>); one that holds a "
        "checkpoint is resumed",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the newest run of these tasks, algorithm and seed(s) under runs/ (or --out)",
    )
    p.add_argument(
        "--ckpt-every",
        type=int,
        help="checkpoint every this many epochs (default 0: about every 10 minutes)",
    )
    p.add_argument("--envs", help="async (subprocess workers, default) or sync (in-process)")
    p.add_argument("--curriculum", help="MiniGrid training curriculum: mrcl (default) or none")
    p.add_argument("--steps-per-epoch", type=int, help="K env steps per task per epoch")
    p.add_argument("--prefill", type=int, help="random-action steps per task before epoch 0")
    p.add_argument("--eval-every", type=int, help="evaluate every this many epochs")
    p.add_argument(
        "--eval-episodes", type=int, help="deterministic evaluation episodes per task (default 10)"
    )
    p.add_argument(
        "--final-eval-episodes",
        type=int,
        help="evaluation episodes per task after the last epoch (default 50)",
    )
    p.add_argument("--replay-capacity", type=int, help="transitions per task (0 = auto)")
    p.add_argument("--batch-size", type=int, help="transitions per task per update")
    p.add_argument("--distral-inv-beta", type=float, help="Distral's entropy cost 1/beta")
    p.add_argument("--distral-lr", type=float, help="Distral's learning rate epsilon")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--no-figures", action="store_true", help="do not draw the run's figures")
    p.add_argument(
        "--host-loop",
        action="store_true",
        help="Brax: step the environments from Python instead of running epochs on device",
    )
    p.add_argument(
        "--devices",
        type=int,
        help="devices the task axis is split over; must divide the task count (default 0: the "
        "most that divide it; on a CPU, one host device per core)",
    )
    p.add_argument(
        "--no-overlap",
        action="store_true",
        help="act with the newest parameters and wait for each update (default: act with the "
        "previous update's while the next one runs)",
    )
    p.add_argument(
        "--cpu-acting-device",
        action="store_true",
        help="CPU-only machines: keep one more host device for acting, so that acting overlaps "
        "the updates (off by default: on 2 cores it slowed the updates more than it gained)",
    )
    multi = p.add_argument_group(
        "multi-process runs (or CAMRL_COORDINATOR, CAMRL_NUM_PROCESSES, CAMRL_PROCESS_ID)"
    )
    multi.add_argument("--coordinator", help="HOST:PORT of process 0, the coordinator")
    multi.add_argument("--num-processes", type=int, help="how many processes take part")
    multi.add_argument("--process-id", type=int, help="this process's id, 0 .. N-1")
    return p.parse_args(argv)


def config_from_args(args: argparse.Namespace):
    from camrl_jax.config import DistralConfig, SACConfig, TrainConfig, preset

    fields = (
        "tasks",
        "algo",
        "epochs",
        "seed",
        "out",
        "envs",
        "curriculum",
        "steps_per_epoch",
        "prefill",
        "eval_every",
        "eval_episodes",
        "final_eval_episodes",
        "replay_capacity",
        "ckpt_every",
        "devices",
    )
    changes = {f: getattr(args, f) for f in fields if getattr(args, f) not in (None, "")}
    if args.preset == "paper" and args.epochs is None:
        from camrl_jax.config import PAPER_PROTOCOL

        changes["epochs"] = PAPER_PROTOCOL["epochs"]
    sac = SACConfig() if args.batch_size is None else SACConfig(batch_size=args.batch_size)
    camrl_changes = {
        k: getattr(args, k) for k in ("kappa", "radius") if getattr(args, k) is not None
    }
    if args.prior:
        camrl_changes["prior"] = args.prior
    if args.omega_through_adam:
        camrl_changes["omega_through_adam"] = True
    camrl = preset(args.preset, **camrl_changes)
    distral = {
        k: v
        for k, v in (("inv_beta", args.distral_inv_beta), ("lr", args.distral_lr))
        if v is not None
    }
    return TrainConfig(
        **changes,
        progress=not args.no_progress,
        on_device=not args.host_loop,
        overlap=not args.no_overlap,
        sac=sac,
        camrl=camrl,
        distral=DistralConfig(**distral),
    )


def main(argv=None) -> int:
    args = parse_args(argv)
    from camrl_jax import distributed
    from camrl_jax.config import ConfigError

    try:
        launch = distributed.launch_options(args.coordinator, args.num_processes, args.process_id)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    processes = launch[1] if launch else 1
    # (a bad --devices is refused with the rest of the config below)
    use_all_cpu_cores(
        max(args.devices // processes, 1) if args.devices else None, args.cpu_acting_device
    )
    if launch:
        distributed.initialize(*launch)
    from camrl_jax.checkpoint import CheckpointError, CheckpointMismatchError
    from camrl_jax.envs import MissingDependencyError
    from camrl_jax.train import NonFiniteError, train

    try:
        cfg = config_from_args(args)
        if args.resume and not cfg.out:
            cfg = cfg.replace(out=str(latest_run(cfg, seeds_of(args))))
        if args.resume and not Path(cfg.out).is_dir():
            raise ConfigError(f"--resume: there is no run directory {cfg.out} to resume")
        configs = seed_configs(cfg, seeds_of(args))
        run_dirs = []
        for cfg in configs:
            run_dirs.append(train(cfg))
            print(f"run written to {run_dirs[-1]}")
    except (ConfigError, MissingDependencyError, CheckpointError, CheckpointMismatchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not args.no_figures and distributed.is_main():
        for run_dir in run_dirs:  # each run's own, then the seeds' together in <out>/figures
            _figures([run_dir], run_dir / "figures")
        if len(run_dirs) > 1:
            _figures(run_dirs, run_dirs[0].parent / "figures")
    return 0


def seeds_of(args) -> int:
    """`--seeds`, or the paper's 5 with `--preset paper`, else 1."""
    from camrl_jax.config import PAPER_PROTOCOL

    if args.seeds is not None:
        return args.seeds
    return PAPER_PROTOCOL["seeds"] if args.preset == "paper" else 1


def seed_configs(cfg, seeds: int) -> list:
    """`seeds` configs with seeds `cfg.seed, cfg.seed + 1, ...`, each in `<out>/seed<s>/` (default
    `<out>` = `runs/<tasks>-<algo>-<time>`); `cfg` unchanged if `seeds` is 1. The seeds run one
    after another: their environments are host-stepped processes."""
    import datetime as dt

    from camrl_jax.config import ConfigError

    if not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"invalid seeds={seeds!r}; it must be a positive integer")
    if seeds == 1:
        return [cfg]
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(cfg.out or f"runs/{cfg.tasks}-{cfg.algo}-{stamp}")
    return [
        cfg.replace(seed=cfg.seed + i, out=str(out / f"seed{cfg.seed + i}")) for i in range(seeds)
    ]


def latest_run(cfg, seeds: int) -> Path:
    """`--resume` without `--out`: the newest run directory under `runs/` that `seed_configs`
    and `camrl_jax.train.run_dir_for` would have named for these tasks, algorithm and seed."""
    from camrl_jax.config import ConfigError

    pattern = (
        f"{cfg.tasks}-{cfg.algo}-seed{cfg.seed}-*" if seeds == 1 else f"{cfg.tasks}-{cfg.algo}-2*"
    )
    found = sorted(p for p in Path("runs").glob(pattern) if p.is_dir())
    if not found:
        raise ConfigError(f"--resume: no run directory runs/{pattern} to resume; give --out")
    return found[-1]


def _figures(run_dirs, out) -> None:
    """The figures (experiments/figures.py) of a run, or of seeds together, into `out`; a
    failure to draw them is reported and leaves the runs as written."""
    try:
        from figures import make_figures

        for name, path in make_figures(list(run_dirs), out).items():
            print(f"figure {name}: {path}")
    except Exception as e:  # the run is complete; never lose it over a plot
        print(f"warning: figures not drawn ({type(e).__name__}: {e})", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
