"""What a multi-process run refuses, reached in one process by posing as process 0 of 2."""

from __future__ import annotations

import pytest
from conftest import tiny_train_config

from camrl_jax import distributed
from camrl_jax.config import ConfigError
from camrl_jax.train import train


@pytest.fixture
def two_processes(monkeypatch):
    monkeypatch.setattr(distributed, "_process", distributed.Process(index=0, count=2))


def test_a_multi_process_run_needs_out(two_processes):
    with pytest.raises(ConfigError, match="multi-process run needs OUT"):
        train(tiny_train_config(tasks="mt3", algo="sac"))


@pytest.mark.parametrize(
    ("tasks", "algo"),
    [("mt3", "ac"), ("cheetah-vel", "sac"), ("cheetah-vel", "camrl"), ("minigrid9", "sac")],
)
def test_a_multi_process_run_refuses_what_it_cannot_split(two_processes, tmp_path, tasks, algo):
    """Refused before any environment is built (no env is given, none may be made)."""
    cfg = tiny_train_config(
        tasks=tasks, algo=algo, out=str(tmp_path / "run"), update_every=5, steps_per_epoch=10
    )
    with pytest.raises(ConfigError, match="multi-process run supports the algorithms") as exc:
        train(cfg.replace(curriculum="none"))
    for word in ("sac", "camrl", "mtsac", "metaworld", "atari", "one process"):
        assert word in str(exc.value)
