"""Checkpoints: round trips, retention, shardings, compatibility, corruption and SIGKILL."""

from __future__ import annotations

import dataclasses
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from camrl_jax.checkpoint import (
    Checkpointer,
    CheckpointError,
    CheckpointMismatchError,
    abstract,
    check_compatible,
    rng_state,
    set_rng_state,
)
from camrl_jax.config import RESUMABLE_FIELDS, SACConfig, TrainConfig

ROOT = Path(__file__).resolve().parents[1]
TMP_SUFFIX = ".orbax-checkpoint-tmp"


class Agent(struct.PyTreeNode):
    params: dict
    key: jax.Array
    steps: jax.Array


def make_arrays(step: int = 0) -> dict:
    return {
        "agent": Agent(
            params={"w": jnp.full((3, 4), step, jnp.float32), "b": jnp.arange(3.0) + step},
            key=jax.random.split(jax.random.key(step), 3),
            steps=jnp.array([step, 2, 3], jnp.int32),
        ),
        "done": jnp.array([True, False, step % 2 == 0]),
        "act_key": jax.random.key(7),
        "small": jnp.arange(4, dtype=jnp.int8),
        # optax's EmptyState is an empty node: orbax records it as None
        "opt": optax.adam(1e-3).init({"w": jnp.full((3,), float(step))}),
    }


def assert_equal_trees(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.dtype == y.dtype and x.shape == y.shape
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            assert jax.random.key_impl(x) == jax.random.key_impl(y)
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_arrays_keys_and_host_state(tmp_path):
    arrays, rng = make_arrays(5), np.random.default_rng(11)
    rng.normal(size=3)  # a state other than the seed's
    host = {
        "epoch": 4,
        "act_calls": 17,
        "np_rng": rng_state(rng),
        "returns": [[1.5, float("nan")], []],
        "config": dataclasses.asdict(TrainConfig()),
    }
    with Checkpointer(tmp_path) as ckpt:
        assert ckpt.save(3, arrays, host) == tmp_path / "checkpoints" / "3"
    expected = rng.normal(size=5)
    with Checkpointer(tmp_path) as ckpt:  # a fresh process's view of the folder
        restored, restored_host = ckpt.restore(None, make_arrays(0))
    assert_equal_trees(restored, arrays)
    assert isinstance(restored["agent"], Agent)
    # keys are still usable typed keys
    np.testing.assert_array_equal(
        jax.random.key_data(jax.random.fold_in(restored["act_key"], 1)),
        jax.random.key_data(jax.random.fold_in(arrays["act_key"], 1)),
    )
    assert restored_host["epoch"] == 4 and restored_host["act_calls"] == 17
    assert restored_host["returns"][0][0] == 1.5 and np.isnan(restored_host["returns"][0][1])
    fresh = np.random.default_rng(0)
    set_rng_state(fresh, restored_host["np_rng"])
    np.testing.assert_array_equal(fresh.normal(size=5), expected)
    check_compatible(restored_host["config"], TrainConfig(), ())  # tuples came back as lists


def test_keep_retention_and_latest_step(tmp_path):
    with Checkpointer(tmp_path, keep=2) as ckpt:
        assert ckpt.latest_step() is None and ckpt.steps() == []
        for step in (0, 10, 20, 30):
            ckpt.save(step, make_arrays(step), {"step": step})
        assert ckpt.steps() == [20, 30] and ckpt.latest_step() == 30
        with pytest.raises(CheckpointError, match="steps must increase"):
            ckpt.save(30, make_arrays(), {})
    folder = tmp_path / "checkpoints"
    assert sorted(p.name for p in folder.iterdir()) == ["20", "30"]  # no (empty) .trash left
    with Checkpointer(tmp_path, keep=2) as ckpt:
        assert ckpt.latest_step() == 30
        restored, host = ckpt.restore(20, make_arrays())
    assert host == {"step": 20}
    assert_equal_trees(restored, make_arrays(20))


def test_async_save(tmp_path):
    with Checkpointer(tmp_path, keep=1, async_save=True) as ckpt:
        ckpt.save(1, make_arrays(1), {"step": 1})
        ckpt.save(2, make_arrays(2), {"step": 2})
        ckpt.wait()
        assert ckpt.steps() == [2]
        restored, host = ckpt.restore(None, make_arrays())
    assert host == {"step": 2}
    assert_equal_trees(restored, make_arrays(2))


def test_restore_into_sharding(tmp_path):
    mesh = Mesh(jax.devices()[:1], ("tasks",))
    tasks = NamedSharding(mesh, PartitionSpec("tasks"))
    stacked = lambda step: {
        k: v for k, v in make_arrays(step).items() if k not in ("act_key", "opt")
    }
    arrays = jax.device_put(stacked(2), tasks)
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(0, arrays, {})
        like = abstract(arrays)
        del arrays  # the live copy may go before restoring
        restored, _ = ckpt.restore(0, like)
    for leaf in jax.tree.leaves(restored):
        assert leaf.sharding == tasks
    assert_equal_trees(restored, stacked(2))


TWO_DEVICES = """
import sys
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from camrl_jax.checkpoint import Checkpointer, abstract
assert len(jax.devices()) == 2
mesh = Mesh(jax.devices(), ("tasks",))
split, replicated = NamedSharding(mesh, P("tasks")), NamedSharding(mesh, P())
tree = {"obs": jnp.arange(4 * 6, dtype=jnp.float32).reshape(4, 6), "key": jax.random.split(
    jax.random.key(0), 4)}
with Checkpointer(sys.argv[1]) as ckpt:
    ckpt.save(0, jax.device_put(tree, split), {})
    for sharding in (split, replicated):
        out, _ = ckpt.restore(0, jax.device_put(tree, sharding))
        for leaf in jax.tree.leaves(out):
            # (jax labels a replicated key array P(None,), equivalent to P())
            assert leaf.sharding.is_equivalent_to(sharding, leaf.ndim), leaf.sharding
        obs = out["obs"]
        rows = {s.data.shape[0] for s in obs.addressable_shards}
        assert rows == ({2} if sharding is split else {4}), rows
        np.testing.assert_array_equal(np.asarray(obs), np.asarray(tree["obs"]))
        np.testing.assert_array_equal(jax.random.key_data(out["key"]),
                                      jax.random.key_data(tree["key"]))
print("ok")
"""


def test_restore_across_two_devices(tmp_path):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    env.pop("JAX_NUM_CPU_DEVICES", None)
    result = subprocess.run(
        [sys.executable, "-c", TWO_DEVICES, str(tmp_path)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-3000:]


def test_check_compatible_names_every_field():
    saved = dataclasses.asdict(TrainConfig())
    now = TrainConfig(
        tasks="mt3", epochs=3, out="elsewhere", sac=SACConfig(batch_size=64, hidden=(8,))
    )
    with pytest.raises(CheckpointMismatchError) as info:
        check_compatible(saved, dataclasses.asdict(now), RESUMABLE_FIELDS)
    message = str(info.value)
    assert "3 fields" in message
    assert "sac.batch_size: saved 128, now 64" in message
    assert "sac.hidden: saved [128, 64, 32, 16], now [8]" in message
    assert "tasks: saved 'mt10', now 'mt3'" in message
    assert "epochs" not in message and "out" not in message  # a resume may change them
    check_compatible(saved, now, ignore=("tasks", "sac", "epochs", "out"))
    with pytest.raises(CheckpointMismatchError, match=r"extra: saved \(absent\), now 1"):
        check_compatible({"a": 1}, {"a": 1, "extra": 1}, ())


def test_restore_with_other_shapes_names_the_arrays(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(0, {"replay": {"obs": jnp.zeros((3, 8, 2))}, "key": jax.random.key(0)}, {})
        like = {"replay": {"obs": jnp.zeros((3, 16, 2))}, "extra": jnp.zeros(1)}
        with pytest.raises(CheckpointMismatchError) as info:
            ckpt.restore(0, like)
    message = str(info.value)
    assert "replay.obs: saved float32[3, 8, 2], this run float32[3, 16, 2]" in message
    assert "extra: missing from the checkpoint" in message and "key: not in this run" in message


def _truncate_data(step_dir: Path) -> None:
    for f in step_dir.glob("arrays/**/d/*"):
        with open(f, "r+b") as fh:
            fh.truncate(f.stat().st_size // 2)


CORRUPTIONS = {
    "truncated array data": _truncate_data,
    "deleted host state": lambda d: (d / "host" / "metadata").unlink(),
    "garbled host state": lambda d: (d / "host" / "metadata").write_text("{nope"),
    "deleted commit marker": lambda d: (d / "commit_success.txt").unlink(),
    "deleted array metadata": lambda d: (d / "arrays" / "_METADATA").unlink(),
}


# orbax reads arrays in concurrent tasks and raises the first failure, leaving the others'
# exceptions unretrieved (asyncio then reports them while closing its loop).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("corrupt", CORRUPTIONS)
def test_corrupt_checkpoint_raises_and_keeps_files(tmp_path, corrupt):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, make_arrays(1), {"step": 1})
        ckpt.save(2, make_arrays(2), {"step": 2})
    step_dir = tmp_path / "checkpoints" / "2"
    CORRUPTIONS[corrupt](step_dir)
    before = sorted(p for p in (tmp_path / "checkpoints").rglob("*"))
    with Checkpointer(tmp_path) as ckpt:
        with pytest.raises(CheckpointError, match=str(step_dir)) as info:
            ckpt.restore(None, make_arrays())
        assert "steps [1]" in str(info.value)
        _, host = ckpt.restore(1, make_arrays())  # the earlier one still restores
    assert host == {"step": 1}
    assert sorted(p for p in (tmp_path / "checkpoints").rglob("*")) == before


def test_missing_checkpoint_and_bad_inputs(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        with pytest.raises(CheckpointError, match="no checkpoint in"):
            ckpt.restore(None, make_arrays())
        with pytest.raises(TypeError, match=r"host_state\['stats'\]\['running'\] is a ndarray"):
            ckpt.save(0, make_arrays(), {"stats": {"running": np.zeros(3)}})
        with pytest.raises(TypeError, match=r"arrays\['count'\] is a int"):
            ckpt.save(0, {"count": 3}, {})
        ckpt.save(0, make_arrays(), {})
        with pytest.raises(CheckpointError, match=r"no checkpoint .*checkpoints/5"):
            ckpt.restore(5, make_arrays())


@pytest.mark.parametrize("bit_generator", [np.random.PCG64, np.random.MT19937, np.random.Philox])
def test_rng_state_round_trip(bit_generator):
    import json

    rng = np.random.Generator(bit_generator(3))
    rng.integers(100, size=7)
    state = json.loads(json.dumps(rng_state(rng)))
    expected = rng.random(4)
    other = np.random.Generator(bit_generator(0))
    set_rng_state(other, state)
    np.testing.assert_array_equal(other.random(4), expected)
    if bit_generator is not np.random.PCG64:
        with pytest.raises(CheckpointMismatchError, match="PCG64"):
            set_rng_state(np.random.default_rng(), state)


# --- SIGKILL at random moments --------------------------------------------------------------
KILL_CHILD = """
import sys
import jax.numpy as jnp
from camrl_jax.checkpoint import Checkpointer
ckpt = Checkpointer(sys.argv[1], keep=2)
latest = ckpt.latest_step()
step = 0 if latest is None else latest + 1
while True:  # about 4 MB a step
    arrays = {"x": jnp.full((1_000_000,), step, jnp.float32), "y": jnp.full((7,), step % 100,
              jnp.int8)}
    ckpt.save(step, arrays, {"step": step})
    print(step, flush=True)
    step += 1
"""


def _read_lines(proc, timeout: float) -> list[int]:
    """The steps the child reported as saved within `timeout` seconds (at least one)."""
    steps, deadline = [], time.monotonic() + timeout
    while not steps:
        ready, _, _ = select.select([proc.stdout], [], [], max(deadline - time.monotonic(), 0))
        if not ready:
            proc.kill()
            pytest.fail(f"the checkpointing child saved nothing in {timeout}s")
        line = proc.stdout.readline()
        if not line:
            pytest.fail(f"the checkpointing child died: {proc.stderr.read()[-3000:]}")
        steps.append(int(line))
    return steps


def test_sigkill_leaves_the_latest_checkpoint_readable(tmp_path):
    """Killed twice (the second child resumes after the first one's last committed step), and
    again until a kill has landed during a write."""
    rng = np.random.default_rng(0)
    folder, mid_write, kills, saved = tmp_path / "checkpoints", 0, 0, -1
    like = {"x": jnp.zeros((1_000_000,), jnp.float32), "y": jnp.zeros((7,), jnp.int8)}
    while kills < 2 or (mid_write == 0 and kills < 10):
        proc = subprocess.Popen(
            [sys.executable, "-c", KILL_CHILD, str(tmp_path)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        reported = _read_lines(proc, timeout=60)
        time.sleep(rng.uniform(0.0, 0.5))
        os.kill(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        kills += 1
        reported += [int(s) for s in out.split()]
        assert reported[0] == saved + 1  # resumed after the last committed step
        mid_write += any(p.name.endswith(TMP_SUFFIX) for p in folder.iterdir())
        with Checkpointer(tmp_path, keep=2) as ckpt:  # removes the killed write's tmp folder
            latest = ckpt.latest_step()
            assert latest >= reported[-1]  # everything reported as saved is there
            restored, host = ckpt.restore(None, like)
        assert host == {"step": latest}
        np.testing.assert_array_equal(np.asarray(restored["x"]), np.full(1_000_000, latest))
        np.testing.assert_array_equal(np.asarray(restored["y"]), np.full(7, latest % 100))
        assert not any(p.name.endswith(TMP_SUFFIX) for p in folder.iterdir())
        saved = latest
    assert mid_write > 0, "no kill landed during a write"
