"""`make experiment`: train one run and write its directory (see README for the options).

Every field of `camrl_jax.config.TrainConfig` is a flag (`--help` lists them with their
defaults); `--out <run>` alone resumes a run with its stored configuration. Bad input (unknown
task set or algorithm, invalid number, a missing optional simulator) prints one line naming the
bad value and the valid choices (or how to install) and exits with code 2; a NaN/inf in training
exits with code 1; a run stopped by SIGINT / SIGTERM saves a checkpoint, prints the command that
resumes it and exits with 130 / 143.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from camrl_jax.sharding import use_all_cpu_cores


@dataclass(frozen=True)
class RunOptions:
    """Options of `run.py` that are not part of a run's configuration."""

    preset: str = "default"  # CAMRL preset (config.PRESETS): the camrl.* defaults
    net: str = "paper"  # network preset (config.NETS): paper 128-64-32-16, metaworld 400-400-400
    seeds: int = 1  # this many seeds one after another, each in <out>/seed<s>/ (paper: 5)
    resume: bool = False  # continue the newest resumable run of these tasks, algo and seed(s)
    figures: bool = True  # draw the run's figures
    cpu_acting_device: bool = False  # CPU only: one more host device for acting (slower on 2 cores)
    coordinator: str | None = None  # multi-process: HOST:PORT of process 0 (or CAMRL_COORDINATOR)
    num_processes: int | None = None  # multi-process: how many (or CAMRL_NUM_PROCESSES)
    process_id: int | None = None  # multi-process: this one's id, 0..N-1 (or CAMRL_PROCESS_ID)


def parse_args(argv=None):
    """`(RunOptions, TrainConfig)` of a command line (`camrl_jax.cli.parse`)."""
    from camrl_jax.cli import parse

    return parse(RunOptions, argv, description=__doc__.splitlines()[0], prog="run.py")


def main(argv=None) -> int:
    from camrl_jax import distributed
    from camrl_jax.config import ConfigError

    try:
        args, cfg = parse_args(argv)
        launch = distributed.launch_options(args.coordinator, args.num_processes, args.process_id)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    processes = launch[1] if launch else 1
    # (a bad --devices is refused with the rest of the config below)
    use_all_cpu_cores(
        max(cfg.devices // processes, 1) if cfg.devices else None, args.cpu_acting_device
    )
    if launch:
        distributed.initialize(*launch)
    from camrl_jax.checkpoint import CheckpointError, CheckpointMismatchError
    from camrl_jax.envs import MissingDependencyError
    from camrl_jax.interrupt import RunInterrupted
    from camrl_jax.train import NonFiniteError, train

    try:
        if args.resume and not cfg.out:
            cfg = cfg.replace(out=str(latest_run(cfg, args.seeds)))
            print(f"--resume: resuming {cfg.out}, the newest resumable run of these settings")
        if args.resume and not Path(cfg.out).is_dir():
            raise ConfigError(f"--resume: there is no run directory {cfg.out} to resume")
        configs = seed_configs(cfg, args.seeds)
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
    except RunInterrupted as e:
        print(interrupted_line(e, cfg.epochs), file=sys.stderr)
        return e.exit_code
    if args.figures and distributed.is_main():
        for run_dir in run_dirs:  # each run's own, then the seeds' together in <out>/figures
            _figures([run_dir], run_dir / "figures")
        if len(run_dirs) > 1:
            _figures(run_dirs, run_dirs[0].parent / "figures")
    return 0


def interrupted_line(e, epochs: int) -> str:
    """The one line a run stopped by a signal prints: where it stopped, what was saved, and
    the command that resumes it (`--out` alone: the run directory holds its configuration)."""
    resume = f"resume with: make experiment OUT={e.run_dir}"
    if e.saved:
        return (
            f"{e.signal_name}: stopped after epoch {e.epoch} of {epochs} and saved a checkpoint "
            f"in {e.run_dir}; {resume}"
        )
    if e.epoch is None:
        return f"{e.signal_name}: stopped at once, before the first checkpoint; nothing to resume"
    return (
        f"{e.signal_name}: stopped at once; the checkpoint after epoch {e.epoch} in {e.run_dir} "
        f"is kept; {resume}"
    )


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
    """`--resume` without `--out`: the newest resumable run directory under `runs/` that
    `seed_configs` and `camrl_jax.run_dir.run_dir_for` would have named for these tasks,
    algorithm and seed (with several seeds: the newest group with a resumable seed)."""
    from camrl_jax.config import ConfigError
    from camrl_jax.run_dir import has_checkpoint

    tasks = "+".join(x.strip() for x in cfg.tasks.split(","))
    pattern = f"{tasks}-{cfg.algo}-seed{cfg.seed}-*" if seeds == 1 else f"{cfg.tasks}-{cfg.algo}-2*"
    resumable = (
        has_checkpoint
        if seeds == 1
        else lambda group: any(has_checkpoint(p) for p in group.glob("seed*"))
    )
    found = sorted(p for p in Path("runs").glob(pattern) if p.is_dir() and resumable(p))
    if not found:
        raise ConfigError(
            f"--resume: no resumable run directory runs/{pattern} (one with a checkpoint); give OUT"
        )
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
