"""The run directory's writer: `config.json`, `metrics.jsonl` and TensorBoard (`RunLogger`), the
results tables, `events.log` and the checkpoints. With several processes only process 0 writes
files; every process takes part in a checkpoint (`Checkpointer`)."""

from __future__ import annotations

from pathlib import Path

from camrl_jax import distributed
from camrl_jax.checkpoint import Checkpointer
from camrl_jax.run_log import RunLogger
from camrl_jax.run_results import write_results


class Recorder:
    """Writes one run directory (module docstring); `close()` closes its files."""

    def __init__(self, run_dir: Path, task_names: tuple[str, ...]):
        self.run_dir, self.task_names = Path(run_dir), task_names
        self.main = distributed.is_main()
        self.checkpointer = Checkpointer(self.run_dir)
        self.logger = None
        self.steps_per_epoch = None  # the run's (results.md's budget)

    def open(self, description: dict) -> None:
        """Start writing: `config.json` holds `description` (`camrl_jax.train.describe`)."""
        self.steps_per_epoch = description.get("config", {}).get("steps_per_epoch")
        if self.main:
            self.logger = RunLogger(self.run_dir, self.task_names)
            self.logger.write_config(description)

    def record_epoch(self, record: dict) -> None:
        """One epoch's record: a line of `metrics.jsonl` and TensorBoard scalars; the results
        tables after an evaluation."""
        if self.main:
            self.logger.log_epoch(record)
            if "eval_return" in record:
                write_results(self.run_dir, self.task_names, record, self.steps_per_epoch)

    def log_events(self, epoch: int, events: list[str], process: int | None = None) -> None:
        """Append this epoch's env-worker restarts (each naming its task) to `events.log`."""
        if events:
            where = f" process {process}" if process is not None else ""
            with open(self.run_dir / "events.log", "a", encoding="utf-8") as f:
                f.writelines(f"epoch {epoch}{where}: {event}\n" for event in events)

    def save(self, step: int, arrays: dict, host: dict) -> None:
        self.checkpointer.save(step, arrays, host)

    def close(self) -> None:
        if self.logger is not None:
            self.logger.close()
            self.logger = None
        self.checkpointer.close()
