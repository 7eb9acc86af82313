"""`make experiment`: train one run and write its directory (see README for the options).

Every field of `camrl_jax.config.TrainConfig` is a flag (`--help` lists them with their
defaults); `--out <run>` alone resumes a run with its stored configuration. `--seeds n` runs a
seed group, `<out>/seed<s>/` for seeds `seed .. seed+n-1` one after another, whose configuration
and seed count `<out>/seed_group.json` holds: `--out <group>` alone resumes it (finished seeds
are skipped, an interrupted one resumes, missing ones start). Bad input (unknown task set or
algorithm, invalid number, a missing optional simulator) prints one line naming the bad value
and the valid choices (or how to install) and exits with code 2; a NaN/inf in training exits
with code 1; a run stopped by SIGINT / SIGTERM saves a checkpoint, prints the command that
resumes it (a seed group's: the group's) and exits with 130 / 143.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import sys
from dataclasses import dataclass
from pathlib import Path

from camrl_jax.sharding import use_all_cpu_cores


@dataclass(frozen=True)
class RunOptions:
    """Options of `run.py` that are not part of a run's configuration."""

    # CAMRL preset, the camrl.* defaults (config.PRESETS): default; paper (the defaults, and
    # also --epochs 10000 and --seeds 5); the ablations no_mode_switch, amrl, a_inf, b_inf, c0,
    # d0, lambda2_0, lambda3_0, lambda4_0; transfer (radius 1, kappa 2.5: README)
    preset: str = "default"
    net: str = "paper"  # network preset (config.NETS): paper 128-64-32-16, metaworld 400-400-400
    # this many seeds seed, seed+1, ... one after another, each in <out>/seed<s>/: a seed group,
    # which --out <group> alone resumes (paper: 5)
    seeds: int = 1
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

    argv = sys.argv[1:] if argv is None else list(argv)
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
    from camrl_jax.run_dir import set_aside_if_unresumable
    from camrl_jax.train import NonFiniteError, train

    try:
        group = None
        if args.resume and not cfg.out:  # as `--out <found>`: its stored settings the defaults
            args, cfg = parse_args([*argv, "--out", str(latest_run(cfg, args.seeds))])
            print(f"--resume: resuming {cfg.out}, the newest resumable run of these settings")
        if args.resume and not Path(cfg.out).is_dir():
            raise ConfigError(f"--resume: there is no run directory {cfg.out} to resume")
        configs = seed_configs(cfg, args.seeds)
        group = claim_seed_group(configs)
        run_dirs = []
        for cfg in configs:
            if group is not None and finished(cfg):
                print(f"{cfg.out}: finished ({cfg.epochs} epochs), skipped")
                run_dirs.append(Path(cfg.out))
                continue
            if group is not None:
                set_aside_if_unresumable(Path(cfg.out))
            run_dirs.append(train(cfg))
            print(f"run written to {run_dirs[-1]}")
    except (ConfigError, MissingDependencyError, CheckpointError, CheckpointMismatchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except RunInterrupted as e:
        print(interrupted_line(e, cfg.epochs, group), file=sys.stderr)
        return e.exit_code
    if args.figures and distributed.is_main():
        for run_dir in run_dirs:  # each run's own, then the seeds' together in <out>/figures
            _figures([run_dir], run_dir / "figures")
        if group is not None:
            _figures(run_dirs, group / "figures")
    return 0


def interrupted_line(e, epochs: int, group: Path | None = None) -> str:
    """The one line a run stopped by a signal prints: where it stopped, what was saved, and
    the command that resumes it (`--out` alone: the run directory holds its configuration; a
    seed of a seed `group`: the group's, which resumes every seed)."""
    if group is not None:
        resume = (
            "resume the group (finished seeds are skipped, this one resumes, the others start) "
            f"with: make experiment OUT={group}"
        )
        if e.epoch is None:
            return (
                f"{e.signal_name}: stopped at once in {e.run_dir}, a seed of the group {group}, "
                f"before its first checkpoint; {resume}"
            )
        saved = "saved a checkpoint" if e.saved else f"kept the checkpoint after epoch {e.epoch}"
        stopped = f"stopped after epoch {e.epoch} of {epochs}" if e.saved else "stopped at once"
        return (
            f"{e.signal_name}: {stopped} and {saved} in {e.run_dir}, a seed of the group "
            f"{group}; {resume}"
        )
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


def claim_seed_group(configs: list) -> Path | None:
    """The seed group folder of `seed_configs`' `configs` (None for one seed), checked before
    anything is written and its `SEED_GROUP_FILE` (the group's config and seed count) written:
    refused if the settings are invalid, if it holds anything but a seed group, if its seeds ran
    with other settings (naming the fields; `config.RESUMABLE_FIELDS` may change) or if fewer
    seeds are asked for than it has. One seed whose OUT is a seed group is refused too."""
    from camrl_jax import distributed
    from camrl_jax.cli import SEED_GROUP_FILE, seed_group
    from camrl_jax.config import RESUMABLE_FIELDS, ConfigError, validate
    from camrl_jax.config_diff import config_differences
    from camrl_jax.envs import TASK_SETS
    from camrl_jax.run_dir import is_run_dir
    from camrl_jax.run_log import write_json

    first = configs[0]
    if len(configs) == 1:
        found = seed_group(first.out) if first.out else None
        if found is not None:
            raise ConfigError(
                f"OUT '{first.out}' is a seed group of {found.seeds} seeds: resume it with "
                f"--seeds {found.seeds} (SEEDS={found.seeds}) or alone, or one of its seeds as "
                f"OUT={first.out}/seed<s>"
            )
        return None
    folder = Path(first.out).parent
    cfg = validate(first.replace(out=str(folder)), tuple(TASK_SETS))
    found = seed_group(folder)
    entries = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []
    if entries and found is None:
        shown = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if entries[5:] else "")
        raise ConfigError(
            f"OUT '{folder}' holds files that are not a camrl_jax seed group ({shown}); give a "
            "new or empty directory, or a seed group (nothing was written)"
        )
    if found is not None and any(is_run_dir(p) for p in folder.glob("seed*")):
        if len(configs) < found.seeds:
            raise ConfigError(
                f"OUT '{folder}' is a seed group of {found.seeds} seeds; --seeds {len(configs)} "
                f"would leave some out: give --seeds {found.seeds} or more (or none)"
            )
        differ = config_differences(found.config, cfg, RESUMABLE_FIELDS, type(cfg)())
        if differ:
            shown = "; ".join(f"{name}: group {a!r}, now {b!r}" for name, a, b in differ)
            raise ConfigError(f"the seed group in '{folder}' ran with other settings: {shown}")
    if distributed.is_main():
        stored = {"project": "camrl_jax", "seeds": len(configs)}
        stored["config"] = dataclasses.asdict(cfg)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            write_json(folder / SEED_GROUP_FILE, stored)  # atomically
        except OSError as e:
            raise ConfigError(f"cannot write the seed group '{folder}': {e.strerror}") from None
    return folder


def finished(cfg) -> bool:
    """Whether the run in `cfg.out` has trained its `cfg.epochs` epochs with `cfg`'s settings
    (`config.RESUMABLE_FIELDS` aside): a resumed seed group skips it."""
    from camrl_jax.cli import stored_run_config
    from camrl_jax.config import RESUMABLE_FIELDS
    from camrl_jax.config_diff import config_differences
    from camrl_jax.run_dir import latest_epoch

    if latest_epoch(Path(cfg.out)) != cfg.epochs:
        return False
    stored = stored_run_config(cfg.out)
    return stored is not None and not config_differences(stored, cfg, RESUMABLE_FIELDS)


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
