"""`experiments/bench.py epochs` on conftest's FakeTaskEnv: both kinds of epoch run, their
medians and ratio are reported, and the curriculum epoch's parts add up to less than it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from bench_epochs import bench_epochs
from conftest import TINY_SAC, FakeTaskEnv

from camrl_jax.config import CAMRLConfig


def test_epochs_bench_times_both_kinds_of_epoch_of_one_run():
    import jax

    args = argparse.Namespace(tasks="mt3", envs="sync", prefill=8, no_overlap=False, rounds=1)
    camrl = CAMRLConfig(fw_iters=2, mutual_pairs=1, mutual_horizon=6)
    tiny = dict(steps_per_epoch=4, update_every=2, replay_capacity=64, sac=TINY_SAC, camrl=camrl)
    with jax.disable_jit(False):  # as the benchmark runs (op by op it takes minutes)
        result = bench_epochs(args, FakeTaskEnv(), **tiny)
    assert len(result["parallel_epochs_s"]) == len(result["curriculum_epochs_s"]) == 1
    parallel, curriculum = result["parallel_epoch_s"], result["curriculum_epoch_s"]
    assert parallel > 0 and curriculum > 0
    assert abs(result["curriculum_over_parallel"] - curriculum / parallel) < 0.01
    parts = result["curriculum_parts"]
    assert all(v >= 0 for v in parts.values()) and parts["task_collect_s"] > 0
    assert sum(parts.values()) + result["curriculum_mutual_eval_s"] <= curriculum + 0.01
    assert result["parallel_mutual_eval_s"] > 0
