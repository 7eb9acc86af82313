"""`camrl_jax.run_log`: TensorBoard scalars read back from the event file (per task, the
aggregate tags, wall time as a float), and the provenance `config.json` records."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from camrl_jax.run_log import PROVENANCE_PACKAGES, RunLogger, provenance


def scalars(run_dir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    return {
        tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]
    }


def test_tensorboard_gets_per_task_and_aggregate_tags(tmp_path):
    logger = RunLogger(tmp_path, ("a", "b"))
    record = {
        "epoch": 0,
        "env_steps": 500,
        "wall_time": 1234.625,  # exact in float32
        "eval_success": [0.2, 0.5],
        "eval_return": [10.0, 30.0],
        "train_return": [1.0, None],  # no finished episode in task b: no mean
        "critic_loss": [0.5, 1.5],
    }
    logger.log_epoch(record)
    logger.close()
    tags = scalars(tmp_path)
    assert tags["eval_success/a"] == [(500, pytest.approx(0.2))]
    assert tags["eval_success/mean"] == [(500, pytest.approx(0.35))]
    assert tags["eval_return/mean"] == [(500, 20.0)]
    assert tags["wall_time"] == [(500, 1234.625)]
    assert "train_return/mean" not in tags and "train_return/a" in tags
    assert "critic_loss/mean" not in tags  # only the listed aggregates
    assert "time" not in tags  # the clock time would be rounded to 128 s in float32


def test_provenance_records_commit_command_line_and_versions(tmp_path):
    record = provenance()
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a checkout (CI clones one)
        assert record["git_commit"] == head.stdout.strip()
        assert isinstance(record["git_dirty"], bool)
    assert record["command_line"].startswith(sys.executable)
    versions = record["versions"]
    assert set(versions) == {"python", *PROVENANCE_PACKAGES}
    assert versions["jax"] == metadata.version("jax")
    assert versions["python"].count(".") == 2
    assert all(isinstance(v, str) for v in versions.values())  # every one is installed here


def test_git_dirty_counts_untracked_files(tmp_path):
    """A file git does not ignore, new in the checkout, makes the tree differ from its commit."""
    root = Path(__file__).resolve().parents[1]
    if provenance()["git_commit"] is None:
        pytest.skip("not a git checkout")
    untracked = root / f"untracked-{tmp_path.name}.txt"
    untracked.write_text("not committed")
    try:
        assert provenance()["git_dirty"] is True
    finally:
        untracked.unlink()
