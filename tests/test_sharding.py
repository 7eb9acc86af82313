"""The task axis over devices and processes, and acting overlapped with learning.

The multi-device and multi-process runs need JAX started with 4 forced host devices, or as
processes of one distributed run, so they run `tests/multidevice.py` in subprocesses (jit on).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import FAST_COMPILE_FLAGS, FakeTaskEnv, tiny_train_config
from multidevice import ALGOS_ACROSS_PROCESSES

from camrl_jax import distributed
from camrl_jax.config import ConfigError
from camrl_jax.sharding import task_mesh
from camrl_jax.train import WALL_CLOCK_FIELDS, build_parts

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "multidevice.py"


def _env(devices: int | None) -> dict:
    """The environment of a subprocess: jit on, `devices` forced host devices (None: 1), and
    the suite's XLA flags (conftest's fast-compile flags: compiling the update steps is most of
    these runs' time, and they are compared with each other, never timed; and any other the
    suite runs under, such as an emulated CPU's `--xla_cpu_max_isa`)."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_DISABLE_JIT", "XLA_FLAGS")}
    env.pop("JAX_NUM_CPU_DEVICES", None)
    flags = os.environ.get("XLA_FLAGS", "").split()
    flags = [f for f in flags if not f.startswith("--xla_force_host_platform_device_count")]
    flags += [f for f in FAST_COMPILE_FLAGS.split() if f not in flags]
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def _run(args, devices=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)],
        env=_env(devices), cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_sharded_over_four_devices_equals_unsharded(tmp_path):
    """Distral (split and replicated leaves; whole runs) and CAMRL (a parallel and a curriculum
    epoch) over 4 devices equal 1 device; the 4-device Distral run resumed on 1 device from its
    first checkpoint ends like the 1-device run; T=4 over 3 devices is refused; a NaN reward is
    named with its task when sharded."""
    result = _run(["sharded", tmp_path], devices=4)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-4000:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _records(path: Path) -> list[dict]:
    lines = path.read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k not in WALL_CLOCK_FIELDS} for x in lines]


def test_two_processes_train_the_same_parameters_as_one(tmp_path):
    """2 processes on 127.0.0.1 (gloo), each stepping 2 of the 4 tasks, train exactly the
    parameters, metrics and evaluations of one process over 2 devices (Distral: per-task
    learners split, the shared `pi_0` reduced across the processes; CAMRL: a curriculum epoch
    whose positions train on their task's process, and mutual evaluation across the
    processes); process 0 alone writes."""
    one, two = tmp_path / "one", tmp_path / "two"
    port = _free_port()
    pipes = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    command = [sys.executable, str(SCRIPT), "run", str(two)]
    workers = [
        subprocess.Popen([*command, str(i), "2", str(port)], env=_env(None), cwd=ROOT, **pipes)
        for i in range(2)
    ]
    reference = _run(["run", one], devices=2)
    try:
        outputs = [w.communicate(timeout=300) for w in workers]
    finally:
        for w in workers:
            w.kill()
    assert reference.returncode == 0, reference.stderr[-4000:]
    for w, (out, err) in zip(workers, outputs):
        assert w.returncode == 0 and out.strip().endswith("ok"), err[-4000:]
    for algo in ALGOS_ACROSS_PROCESSES:
        a, b = np.load(one / f"{algo}.npz"), np.load(two / f"{algo}.npz")
        assert a.files == b.files and len(a.files) > 10
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{algo} {name}")
        assert _records(one / algo / "metrics.jsonl") == _records(two / algo / "metrics.jsonl")
        assert (two / algo / "results.csv").read_text() == (one / algo / "results.csv").read_text()
        assert (two / algo / "checkpoints" / "2" / "commit_success.txt").exists()
    camrl = _records(two / "camrl" / "metrics.jsonl")
    assert [r["mode"] for r in camrl] == ["parallel", "curriculum"]
    assert sorted(camrl[1]["order"]) == [0, 1, 2, 3] and all(r["mutual_pairs"] for r in camrl)


def test_device_counts_that_do_not_fit_are_refused():
    n = len(jax.devices())
    with pytest.raises(ConfigError, match=f"devices={n + 1}, but there are only {n} cpu devices"):
        task_mesh(4, n + 1)
    with pytest.raises(ConfigError, match="invalid devices=-1"):
        build_parts(tiny_train_config(devices=-1), FakeTaskEnv())
    assert task_mesh(3, 1).devices.size == 1


def test_launch_options_come_from_arguments_or_the_environment(monkeypatch):
    for name in distributed.ENV_VARS:
        monkeypatch.delenv(name, raising=False)
    assert distributed.launch_options() is None
    assert distributed.launch_options("10.0.0.1:1234", 2, 1) == ("10.0.0.1:1234", 2, 1)
    monkeypatch.setenv("CAMRL_COORDINATOR", "host:9")
    monkeypatch.setenv("CAMRL_NUM_PROCESSES", "4")
    monkeypatch.setenv("CAMRL_PROCESS_ID", "3")
    assert distributed.launch_options() == ("host:9", 4, 3)
    assert distributed.launch_options(process_id=0) == ("host:9", 4, 0)
    with pytest.raises(ConfigError, match="process_id=4 of num_processes=4"):
        distributed.launch_options(process_id=4)
    monkeypatch.delenv("CAMRL_COORDINATOR")
    with pytest.raises(ConfigError, match="needs all of --coordinator"):
        distributed.launch_options()
    monkeypatch.setenv("CAMRL_NUM_PROCESSES", "two")
    with pytest.raises(ConfigError, match="CAMRL_NUM_PROCESSES='two'"):
        distributed.launch_options()


def test_process_task_slice_refuses_an_uneven_split(monkeypatch):
    monkeypatch.setattr(distributed, "_process", distributed.Process(1, 2))
    assert distributed.process_task_slice(10) == slice(5, 10)
    with pytest.raises(ConfigError, match="2 processes cannot split the 3 tasks"):
        distributed.process_task_slice(3)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def _assert_same(a, b):
    for x, y in zip(_leaves(a), _leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("overlap", [True, False])
def test_overlap_acts_with_the_parameters_before_the_latest_update(overlap):
    """With overlap a chunk acts with the policy from before the update still running, and
    returns the previous update's metrics; without, it acts with the newest policy."""
    cfg = tiny_train_config(algo="sac", overlap=overlap, update_every=1, prefill=8)
    parts = build_parts(cfg, FakeTaskEnv())  # one update per chunk: run op by op
    learner, loop = parts.learner, parts.loop
    loop.prefill()
    view = learner.agent.acting_view
    before = jax.device_get(view(learner.state))
    first = learner.train_chunk(loop)
    after_first = jax.device_get(view(learner.state))
    _assert_same(learner.policies.acting, before if overlap else after_first)
    assert (first is None) == overlap
    second = learner.train_chunk(loop)
    _assert_same(learner.policies.acting, after_first if overlap else view(learner.state))
    assert second["critic_loss"].shape == (3,)
    last = learner.fetch_updates()  # the second update's metrics, if still pending
    assert (last is not None) == overlap and learner.fetch_updates() is None
