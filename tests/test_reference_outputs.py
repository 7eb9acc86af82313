"""Fixed-seed outputs of whole runs: the metrics records and the final checkpoint's arrays of
sac, camrl, mtsac, distral and ac (sync envs, a budget of seconds). A change of the loop that
changes any number fails here.

`tests/reference_outputs.json` holds, per case, every record of `metrics.jsonl` (wall-clock
fields left out), per checkpoint array its sha256 and float64 sum, and the machine that
recorded them. On that machine kind (the same CPU model and flags, `XLA_FLAGS`, jax and numpy
versions) the check is bitwise: records equal, every array's sha256 equal. Elsewhere XLA's CPU
code may round differently, so numbers and sums are compared to 1e-5 and the hashes are not.

The cases run on conftest's `FakeTaskEnv` ('fake-<algo>', all in the suite), jitted as
users' runs are, with the suite's fast-compile XLA flags (conftest). They were recorded op by
op before the runtime was redesigned, reproduced bitwise after it, and recorded again jitted
with these flags (op by op, `fake-camrl` was 60-75 s of the suite's time; the `[eager]` tests
run its functions op by op). The same algorithms on Meta-World mt3 ('mt3-<algo>', about a
minute each op by op) and sac and camrl on Brax cheetah-vel on device ('cheetah-vel-<algo>',
jitted: minutes of compiling), recorded before the redesign, are checked outside it with
XLA's default flags: `python tests/test_reference_outputs.py --check mt3-sac ...` (fake and
outside cases in separate commands); `--record` stores cases, only for a change meant to alter
the numbers, with the reason in the commit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import FakeTaskEnv, tiny_train_config, use_fast_compile_flags

from camrl_jax.config import ACConfig, CAMRLConfig

REFERENCE = Path(__file__).with_name("reference_outputs.json")
ALGOS = ("sac", "camrl", "mtsac", "distral", "ac")
FAKE_CASES = tuple(f"fake-{algo}" for algo in ALGOS)  # conftest's FakeTaskEnv
# In the suite, all five (jitted, 20 s together): the host loop's two modes and mutual
# evaluation, a shared-network agent, Distral's two networks, the on-policy loop.
SUITE_CASES = FAKE_CASES
OUTSIDE_CASES = (*(f"mt3-{algo}" for algo in ALGOS), "cheetah-vel-sac", "cheetah-vel-camrl")
WALL_CLOCK_FIELDS = ("time", "wall_time", "env_steps_per_s", "eval_time")


def case_config(case: str, out: Path):
    """The run of `case` ('<tasks>-<algo>'): 3 epochs of 4 steps (camrl: one warm-up epoch,
    then the mode draw), updates every 2 steps, one final evaluation episode per task."""
    tasks, algo = case.rsplit("-", 1)
    tasks = "mt3" if tasks == "fake" else tasks  # the names of FakeTaskEnv's 3 tasks
    camrl = CAMRLConfig(warmup_epochs=1, fw_iters=2, mutual_pairs=1, mutual_horizon=8)
    return tiny_train_config(
        tasks=tasks,
        algo=algo,
        epochs=3,
        steps_per_epoch=4,
        update_every=2,
        prefill=8,
        replay_capacity=32,
        eval_every=100,
        ckpt_every=1,
        camrl=camrl,
        out=str(out),
        ac=ACConfig(n_steps=2),
    )


def machine() -> dict:
    """What decides whether the same program gives the same bits: the CPU model and its
    instruction-set flags (XLA compiles for the host's vector units), XLA's flags, jax and
    numpy."""
    import jax

    info = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = " ".join(sorted(info.get("flags", "").split()))
    return {
        "cpu": info.get("model name", platform.processor()),
        "cpu_flags": hashlib.sha256(flags.encode()).hexdigest()[:16],
        "xla_flags": " ".join(sorted(os.environ.get("XLA_FLAGS", "").split())),
        "jax": jax.__version__,
        "numpy": np.__version__,
    }


def run_case(case: str) -> dict:
    """Train `case` in a temporary directory: `{"records": [...], "arrays": {path: [sha256,
    sum]}, "machine": machine()}` of its metrics and final checkpoint."""
    import orbax.checkpoint as ocp

    from camrl_jax.train import train

    with tempfile.TemporaryDirectory() as tmp:
        env = FakeTaskEnv() if case.startswith("fake-") else None
        run_dir = train(case_config(case, Path(tmp) / "run"), env)
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        records = [
            {k: v for k, v in json.loads(line).items() if k not in WALL_CLOCK_FIELDS}
            for line in lines
        ]
        steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
        path = run_dir / "checkpoints" / str(steps[-1]) / "arrays"
        arrays = ocp.StandardCheckpointer().restore(path.absolute())
    return {"records": records, "arrays": summarise(arrays), "machine": machine()}


def summarise(tree) -> dict:
    """`{leaf path: [sha256 of its bytes, float64 sum]}` of a nested dict/list of arrays."""
    import jax

    out = {}
    for key_path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        x = np.asarray(leaf)
        if x.dtype.kind not in "biuf":  # typed PRNG keys restore as raw key data
            x = np.asarray(jax.random.key_data(leaf))
        name = jax.tree_util.keystr(key_path)
        out[name] = [hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest(), float(x.sum())]
    return out


def compare(got: dict, want: dict, exact: bool) -> None:
    """AssertionError naming the first difference (see the module docstring)."""
    assert len(got["records"]) == len(want["records"]), "another number of records"
    for epoch, (a, b) in enumerate(zip(got["records"], want["records"])):
        assert sorted(a) == sorted(b), f"epoch {epoch}: other fields {sorted(set(a) ^ set(b))}"
        for key in a:
            if exact or not _numeric(a[key]):
                assert a[key] == b[key], f"epoch {epoch}: {key} {a[key]} != {b[key]}"
            else:
                x, y = (np.asarray(v, float) for v in (a[key], b[key]))
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=key)
    assert sorted(got["arrays"]) == sorted(want["arrays"]), "other checkpoint arrays"
    for name, (digest, total) in want["arrays"].items():
        if exact:
            assert got["arrays"][name][0] == digest, f"array {name} differs"
        else:
            np.testing.assert_allclose(got["arrays"][name][1], total, rtol=1e-5, err_msg=name)


def _numeric(value) -> bool:
    """Whether a record value is a number or a (nested) list of numbers and None."""
    if isinstance(value, list):
        return all(_numeric(v) for v in value)
    return value is None or (isinstance(value, int | float) and not isinstance(value, bool))


def load() -> dict:
    return json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {"cases": {}}


def check(got: dict, want: dict) -> str:
    """`compare`, bitwise where `want` was recorded on this machine kind: how it compared."""
    exact = got["machine"] == want["machine"]
    compare(got, want, exact)
    return "bitwise" if exact else "1e-5"


@pytest.mark.slow
@pytest.mark.parametrize("case", SUITE_CASES)
def test_a_run_reproduces_its_recorded_outputs(case: str) -> None:
    reference = load()
    assert case in reference["cases"], f"no recorded outputs for {case}"
    import jax

    with jax.disable_jit(False):  # as recorded (module docstring)
        got = run_case(case)
    check(got, reference["cases"][case])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("cases", nargs="+", choices=(*FAKE_CASES, *OUTSIDE_CASES))
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--record", action="store_true", help="run and store the cases")
    mode.add_argument("--check", action="store_true", help="run and compare with the store")
    args = parser.parse_args()
    fake = {case.startswith("fake-") for case in args.cases}
    if len(fake) > 1:
        sys.exit("fake and outside cases run in separate commands: XLA's flags are per process")
    if fake == {True}:
        use_fast_compile_flags()  # as in the suite
    reference = load()
    for case in args.cases:
        eager = case.startswith("mt3-")  # as recorded (module docstring)
        os.environ["JAX_DISABLE_JIT"] = "1" if eager else "0"
        import jax

        jax.config.update("jax_disable_jit", eager)
        got = run_case(case)
        if args.record:
            reference["cases"][case] = got
            REFERENCE.write_text(json.dumps(reference, indent=1, sort_keys=True) + "\n")
            print(f"{case}: recorded")
        else:
            print(f"{case}: reproduced ({check(got, reference['cases'][case])})")


if __name__ == "__main__":
    main()
