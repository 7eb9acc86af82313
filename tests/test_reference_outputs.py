"""Fixed-seed outputs of whole runs: the metrics records and the final checkpoint's arrays of
sac, camrl, mtsac, distral and ac (sync envs, a budget of seconds). A change of the loop that
changes any number fails here, on any x86 CPU.

`tests/reference_outputs.json` holds, per case, every record of `metrics.jsonl` (wall-clock
fields left out), per checkpoint array its sha256, dtype, sum and sum of absolute values, the
machine kind that recorded them, and how far other machine kinds drift from them (`drift`).

What is guaranteed where:
- **On the machine kind that recorded a case** (the same CPU model and SIMD instruction sets,
  `XLA_FLAGS`, jax and numpy: `machine()`), the check is bitwise: every record equal, every
  array's sha256 equal.
- **On any other machine kind** XLA compiles other vector code (AVX-512 against AVX2, FMA or
  not), which rounds differently, and a few ulps grow through the training steps. There the
  check asserts: (1) the run is deterministic on this machine (the same cases run again in a
  fresh process give identical bits); (2) every non-float field (epochs, env steps, modes,
  orders, pairs, None) equals the recorded one, and nested records (dicts, lists of dicts) are
  compared field by field with the same rule; (3) every float agrees with the recorded one to
  `|a - b| <= rtol_e * max(|b|, SCALE_FLOOR)`, and every float array's sum to `rtol *
  max(sum |x|, SCALE_FLOOR)` (integer arrays: sha256, as they hold keys and counts).
  `rtol_e` is measured, not guessed: `--record` runs the case under `EMULATIONS`, XLA flags
  that make this machine round as others do (no FMA at `--xla_cpu_max_isa=AVX`, 128-bit vectors
  at `SSE4_2`, the other optimisation level), and stores each one's largest relative
  difference per epoch; `rtol_e` is `SAFETY` times the largest drift up to epoch e (at least
  `FLOOR`). Measured on AMD EPYC for fake-distral, the most sensitive case: 1.5e-5, 5.7e-5 and
  1.8e-4 at epochs 0-2; an Intel Xeon gave 3.1e-4 at epoch 2 (issue 31), within 10 times.
  Where another rounding changes a discrete outcome (on Brax's chaotic cheetah, CAMRL's
  curriculum order by epoch 2), `--record` finds the epoch (`diverges_at`), and elsewhere the
  check covers the epochs before it and not the final arrays: beyond it, no two machine
  kinds can be expected to agree.

In the suite: the five cases on conftest's `FakeTaskEnv` ('fake-<algo>'), jitted as users' runs
are, with the suite's fast-compile XLA flags (conftest); the cross-machine comparison is also
exercised on every run, against a temporary copy of the records whose machine field says
another CPU, and against a run under an emulated machine kind. The same algorithms on
Meta-World mt3 ('mt3-<algo>', op by op, about a minute each) and sac and camrl on Brax
cheetah-vel ('cheetah-vel-<algo>', jitted: minutes of compiling) are checked outside it with
XLA's default flags: `python tests/test_reference_outputs.py --check mt3-sac ...`. `--record`
stores cases (and measures their drift), only for a change meant to alter the numbers, with the
reason in the commit; each case runs in a fresh process with the flags it is recorded under.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import FAST_COMPILE_FLAGS, TINY_SAC, FakeTaskEnv, tiny_train_config

from camrl_jax.config import ACConfig, CAMRLConfig

REFERENCE = Path(__file__).with_name("reference_outputs.json")
ALGOS = ("sac", "camrl", "mtsac", "distral", "ac")
FAKE_CASES = tuple(f"fake-{algo}" for algo in ALGOS)  # conftest's FakeTaskEnv
# In the suite, all five (jitted, 20 s together): the host loop's two modes and mutual
# evaluation, a shared-network agent, Distral's two networks, the on-policy loop.
SUITE_CASES = FAKE_CASES
# The path of another machine kind (a fresh process's bits, then the tolerance) on one of them,
# on the records' own machine kind; elsewhere every case takes that path, and this reuses them.
OTHER_KIND_CASES = ("fake-sac",)
OUTSIDE_CASES = (*(f"mt3-{algo}" for algo in ALGOS), "cheetah-vel-sac", "cheetah-vel-camrl")
WALL_CLOCK_FIELDS = ("time", "wall_time", "env_steps_per_s", "eval_time")

# The instruction sets XLA's CPU code generator chooses its vector code from.
SIMD_FLAG = re.compile(r"^(sse|ssse|avx|fma|f16c|xop|amx)")
# XLA flags that make one machine round as other CPUs do, added to the recording's flags
# ("opt-level" swaps the suite's fast-compile flags for XLA's defaults or back).
EMULATIONS = {
    "no-fma": "--xla_cpu_max_isa=AVX",
    "128-bit": "--xla_cpu_max_isa=SSE4_2",
    "opt-level": None,
}
SUITE_EMULATION = "no-fma"  # the suite's emulated machine kind: as fast to compile as its own
SAFETY = 10.0  # tolerance over the largest measured drift
FLOOR = 1e-6  # the least relative tolerance (8 float32 ulps)
SCALE_FLOOR = 1e-3  # differences of values smaller than this are relative to it


def case_config(case: str, out: Path, **sac_changes):
    """The run of `case` ('<tasks>-<algo>'): 3 epochs of 4 steps (camrl: one warm-up epoch,
    then the mode draw), updates every 2 steps, one final evaluation episode per task."""
    tasks, algo = case.rsplit("-", 1)
    tasks = "mt3" if tasks == "fake" else tasks  # the names of FakeTaskEnv's 3 tasks
    camrl = CAMRLConfig(warmup_epochs=1, fw_iters=2, mutual_pairs=1, mutual_horizon=8)
    sac = dataclasses.replace(TINY_SAC, **sac_changes)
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
        sac=sac,
    )


def recorded_flags(case: str) -> str:
    """The XLA flags `case` is recorded and checked under (module docstring)."""
    return FAST_COMPILE_FLAGS if case.startswith("fake-") else ""


def machine() -> dict:
    """What decides whether the same program gives the same bits: the CPU model and its SIMD
    instruction sets (XLA compiles for the host's vector units), XLA's flags, jax and numpy."""
    import jax

    info = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return {
        "cpu": info.get("model name", platform.processor()),
        "simd": " ".join(sorted(f for f in info.get("flags", "").split() if SIMD_FLAG.match(f))),
        "xla_flags": " ".join(sorted(os.environ.get("XLA_FLAGS", "").split())),
        "jax": jax.__version__,
        "numpy": np.__version__,
    }


def run_case(case: str, **sac_changes) -> dict:
    """Train `case` in a temporary directory: `{"records": [...], "arrays": {path: summary},
    "machine": machine()}` of its metrics and final checkpoint (`summarise`)."""
    import orbax.checkpoint as ocp

    from camrl_jax.train import train

    with tempfile.TemporaryDirectory() as tmp:
        env = FakeTaskEnv() if case.startswith("fake-") else None
        run_dir = train(case_config(case, Path(tmp) / "run", **sac_changes), env)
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
    """`{leaf path: {"sha256", "dtype", "sum", "abs_sum", "nonfinite"}}` of a nested dict/list
    of arrays: sums in float64 of the finite entries, and how many are not finite (CAMRL's
    unmeasured performance entries are NaN)."""
    import jax

    out = {}
    for key_path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        x = np.asarray(leaf)
        if x.dtype.kind not in "biuf":  # typed PRNG keys restore as raw key data
            x = np.asarray(jax.random.key_data(leaf))
        finite = np.isfinite(x)
        values = np.where(finite, x, 0).astype(np.float64)
        out[jax.tree_util.keystr(key_path)] = {
            "sha256": hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest(),
            "dtype": x.dtype.name,
            "sum": float(values.sum()),
            "abs_sum": float(np.abs(values).sum()),
            "nonfinite": int(x.size - finite.sum()),
        }
    return out


def _compare_value(where: str, a, b, rtol: float | None) -> None:
    """`a` equals the recorded `b`: floats to `rtol` (module docstring; None: bitwise), all else
    exactly, dicts and lists field by field."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and sorted(a) == sorted(b), f"{where}: other fields"
        for key in b:
            _compare_value(f"{where}.{key}", a[key], b[key], rtol)
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), f"{where}: another length"
        for i, (x, y) in enumerate(zip(a, b)):
            _compare_value(f"{where}[{i}]", x, y, rtol)
    elif rtol is not None and type(a) is float and type(b) is float:
        drift = abs(a - b) / max(abs(b), SCALE_FLOOR)
        assert drift <= rtol, (
            f"{where}: {a!r} against the recorded {b!r}, a relative difference of {drift:.2g}, "
            f"over this epoch's cross-machine tolerance {rtol:.2g}"
        )
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != the recorded {b!r}"


def compare(got: dict, want: dict, tolerance: dict | None) -> None:
    """AssertionError naming the first difference: bitwise if `tolerance` is None, else to
    `tolerance(want)`'s relative tolerances, for the epochs it has (and the arrays unless it
    has none for them: the module docstring's diverging cases)."""
    records, arrays = got["records"], got["arrays"]
    assert len(records) == len(want["records"]), "another number of records"
    compared = len(records) if tolerance is None else len(tolerance["records"])
    for epoch, (a, b) in enumerate(zip(records[:compared], want["records"])):
        rtol = None if tolerance is None else tolerance["records"][epoch]
        _compare_value(f"epoch {epoch}", a, b, rtol)
    assert sorted(arrays) == sorted(want["arrays"]), "other checkpoint arrays"
    if tolerance is not None and tolerance["arrays"] is None:
        return
    for name, w in want["arrays"].items():
        g = arrays[name]
        for key in ("dtype", "nonfinite"):
            assert g[key] == w[key], f"array {name}: {key} {g[key]} != the recorded {w[key]}"
        if tolerance is None or np.dtype(w["dtype"]).kind != "f":
            assert g["sha256"] == w["sha256"], f"array {name} differs"
            continue
        drift = abs(g["sum"] - w["sum"]) / max(w["abs_sum"], SCALE_FLOOR)
        assert drift <= tolerance["arrays"], (
            f"array {name}: sum {g['sum']!r} against the recorded {w['sum']!r}, {drift:.2g} of "
            f"its absolute sum, over the cross-machine tolerance {tolerance['arrays']:.2g}"
        )


def measure_drift(got: dict, want: dict) -> dict:
    """How far `got` (another machine kind, emulated) is from `want`: `{"records": [largest
    relative difference of a float, per epoch], "arrays": largest of the float arrays' sums}`,
    by `compare`'s measures. Where a non-float field differs (a curriculum order that another
    rounding flipped), the records stop before that epoch, `diverges_at` names it, and
    `arrays` is None (the final arrays are not comparable); the same where an integer array or
    a count of non-finite entries differs."""
    per_epoch = []
    for epoch, (a, b) in enumerate(zip(got["records"], want["records"])):
        try:
            _compare_value(f"epoch {epoch}", a, b, np.inf)
        except AssertionError:
            return {"records": per_epoch, "arrays": None, "diverges_at": epoch}
        drifts = (abs(x - y) / max(abs(y), SCALE_FLOOR) for x, y in zip(_floats(a), _floats(b)))
        per_epoch.append(max(drifts, default=0.0))
    try:
        compare(got, want, {"records": [np.inf] * len(per_epoch), "arrays": np.inf})
    except AssertionError:
        return {"records": per_epoch, "arrays": None, "diverges_at": len(per_epoch)}
    arrays = [
        abs(got["arrays"][name]["sum"] - w["sum"]) / max(w["abs_sum"], SCALE_FLOOR)
        for name, w in want["arrays"].items()
        if np.dtype(w["dtype"]).kind == "f"
    ]
    return {"records": per_epoch, "arrays": max(arrays, default=0.0)}


def _floats(value):
    """The floats of a record value, depth first."""
    if isinstance(value, dict):
        for key in sorted(value):
            yield from _floats(value[key])
    elif isinstance(value, list):
        for v in value:
            yield from _floats(v)
    elif type(value) is float:
        yield value


def tolerance(want: dict) -> dict:
    """The relative tolerances of a case on another machine kind: `SAFETY` times the largest
    measured drift up to each epoch (arrays: the largest of all), at least `FLOOR`; only for
    the epochs before the first at which an emulation diverged, and none for the arrays (None)
    if one did (`measure_drift`)."""
    drift = want.get("drift")
    assert drift, "no measured drift for this case: record it again (--record) to measure it"
    epochs = min(len(d["records"]) for d in drift.values())
    per_epoch = np.max([d["records"][:epochs] for d in drift.values()], axis=0, initial=0.0)
    running = np.maximum.accumulate(np.maximum(np.atleast_1d(per_epoch)[:epochs], FLOOR))
    diverged = any(d["arrays"] is None for d in drift.values())
    arrays = None if diverged else SAFETY * max(FLOOR, *(d["arrays"] for d in drift.values()))
    return {"records": [SAFETY * float(r) for r in running], "arrays": arrays}


def check(got: dict, want: dict, rerun) -> str:
    """`compare` `got` with the recorded `want`, bitwise on the machine kind that recorded it;
    elsewhere `rerun()` (the same case in a fresh process) must give the same bits as `got`, and
    `got` agree to `tolerance(want)`. Returns how it compared."""
    if got["machine"] == want["machine"]:
        compare(got, want, None)
        return "bitwise"
    try:
        compare(rerun(), got, None)
    except AssertionError as error:
        raise AssertionError(f"not deterministic on this machine: {error}") from None
    rtol = tolerance(want)
    compare(got, want, rtol)
    if len(rtol["records"]) < len(want["records"]) or rtol["arrays"] is None:
        return (
            f"to the measured cross-machine tolerance, epochs 0-{len(rtol['records']) - 1} "
            "(other machine kinds diverge after them)"
        )
    return "to the measured cross-machine tolerance"


def load(path: Path = REFERENCE) -> dict:
    return json.loads(path.read_text()) if path.exists() else {"cases": {}}


def emulated_flags(flags: str, emulation: str) -> str:
    """XLA flags that round as another machine kind would (`EMULATIONS`), from `flags`."""
    added = EMULATIONS[emulation]
    if added is not None:
        return f"{flags} {added}".strip()
    return "" if FAST_COMPILE_FLAGS in flags else FAST_COMPILE_FLAGS


def run_in_fresh_process(cases, xla_flags: str) -> dict:
    """`{case: run_case(case)}` of `cases` run in a new Python process under `xla_flags`."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "runs.json"
        command = [sys.executable, __file__, *cases, "--run", str(out)]
        env = {**os.environ, "XLA_FLAGS": xla_flags}
        done = subprocess.run(command, env=env, capture_output=True, text=True)
        assert done.returncode == 0, f"{' '.join(command)} failed:\n{done.stderr[-3000:]}"
        return json.loads(out.read_text())


# --- in the suite: one run per case in this process, one per case in fresh processes ---


@functools.cache
def suite_run(case: str) -> dict:
    import jax

    with jax.disable_jit(False):  # as recorded (module docstring)
        return run_case(case)


@functools.cache
def fresh_runs(xla_flags: str, cases: tuple[str, ...] = SUITE_CASES) -> dict:
    """The suite's `cases` in a fresh process under `xla_flags`."""
    return run_in_fresh_process(cases, xla_flags)


def _suite_flags() -> str:
    return os.environ.get("XLA_FLAGS", "")


@pytest.mark.slow
@pytest.mark.parametrize("case", SUITE_CASES)
def test_a_run_reproduces_its_recorded_outputs(case: str) -> None:
    reference = load()
    assert case in reference["cases"], f"no recorded outputs for {case}"
    check(suite_run(case), reference["cases"][case], lambda: fresh_runs(_suite_flags())[case])


@pytest.mark.slow
def test_records_of_another_machine_kind_are_checked_to_the_measured_tolerance(tmp_path):
    """The records in a temporary copy whose machine field names another CPU: the same runs
    pass, through the determinism and tolerance checks (`OTHER_KIND_CASES`)."""
    reference = load()
    recorded_here = machine() == reference["cases"][OTHER_KIND_CASES[0]]["machine"]
    cases = OTHER_KIND_CASES if recorded_here else SUITE_CASES
    for case in cases:
        reference["cases"][case]["machine"]["cpu"] = "Another CPU"
    copy_path = tmp_path / "reference_outputs.json"
    copy_path.write_text(json.dumps(reference))
    for case, want in load(copy_path)["cases"].items():
        if case in cases:
            rerun = lambda case=case: fresh_runs(_suite_flags(), cases)[case]
            assert check(suite_run(case), want, rerun).startswith("to the measured")


@pytest.mark.slow
def test_an_emulated_machine_kind_agrees_to_the_measured_tolerance():
    """The cases under XLA flags that round as another CPU does (`SUITE_EMULATION`): other bits,
    and the same records to the measured tolerance (determinism is the test above's)."""
    flags = emulated_flags(_suite_flags(), SUITE_EMULATION)
    reference = load()["cases"]
    got = fresh_runs(flags)
    hashes = {
        name: (a["sha256"], reference[case]["arrays"][name]["sha256"])
        for case in SUITE_CASES
        for name, a in got[case]["arrays"].items()
    }
    assert any(x != y for x, y in hashes.values()), "the emulation changed no bit"
    for case in SUITE_CASES:
        assert got[case]["machine"] != reference[case]["machine"]
        compare(got[case], reference[case], tolerance(reference[case]))


@pytest.mark.slow
def test_a_change_of_one_hyper_parameter_fails_the_check_on_every_machine_kind():
    """A 2% smaller discount in fake-sac: not bitwise, and out of the cross-machine tolerance."""
    want = load()["cases"]["fake-sac"]
    import jax

    with jax.disable_jit(False):
        got = run_case("fake-sac", gamma=TINY_SAC.gamma * 0.98)
    with pytest.raises(AssertionError):
        compare(got, want, None)
    with pytest.raises(AssertionError, match="cross-machine tolerance"):
        compare(got, want, tolerance(want))


def test_the_drift_an_intel_xeon_showed_is_within_the_tolerance():
    """Issue 31's Intel Xeon against the AMD EPYC record: fake-distral's `distill_loss` at
    epoch 2 (3.1e-4 apart) passes, and its candidate value in fake-camrl too."""
    reference = load()["cases"]
    intel, amd = [1.210179, 2.444478, 3.25723], [1.210179, 2.445242, 3.25742]
    rtol = tolerance(reference["fake-distral"])["records"][2]
    _compare_value("distill_loss", intel, amd, rtol)
    with pytest.raises(AssertionError):
        _compare_value("distill_loss", intel, amd, 1e-5)  # the tolerance before issue 31
    rtol = tolerance(reference["fake-camrl"])["records"][2]
    _compare_value("candidate", -0.5668621063232422, -0.5668622255325317, rtol)


def test_nested_records_are_compared_field_by_field():
    want = {"positions": [{"candidates": [1.0, 2.0], "task": 1}], "mode": "curriculum"}
    near = copy.deepcopy(want)
    near["positions"][0]["candidates"][1] = 2.0 * (1 + 1e-6)
    _compare_value("r", near, want, rtol=1e-5)
    with pytest.raises(AssertionError, match=r"positions\[0\].candidates\[1\]"):
        _compare_value("r", near, want, rtol=None)
    for field, value in (("task", 2), ("candidates", [1.0])):
        other = copy.deepcopy(want)
        other["positions"][0][field] = value
        with pytest.raises(AssertionError, match=rf"positions\[0\].{field}"):
            _compare_value("r", other, want, rtol=1.0)
    with pytest.raises(AssertionError, match="mode"):
        _compare_value("r", {**want, "mode": "parallel"}, want, rtol=1.0)


def test_a_case_whose_machine_kinds_diverge_is_checked_before_the_divergence():
    """Another rounding flips an order at epoch 1: `measure_drift` finds it, and elsewhere the
    check compares epoch 0 (to its tolerance) and neither later epochs nor the arrays."""
    array = {"sha256": "a", "dtype": "float32", "sum": 1.0, "abs_sum": 1.0, "nonfinite": 0}
    want = {
        "records": [{"loss": 1.0, "order": [0, 1]}, {"loss": 2.0, "order": [1, 0]}],
        "arrays": {"w": array},
        "machine": {"cpu": "A"},
    }
    other = copy.deepcopy(want)
    other["records"][0]["loss"] = 1.0 + 1e-6
    other["records"][1] = {"loss": 5.0, "order": [0, 1]}
    other["arrays"]["w"] = {**array, "sha256": "b", "sum": 3.0}
    other["machine"] = {"cpu": "B"}
    drift = measure_drift(other, want)
    assert drift["diverges_at"] == 1 and drift["arrays"] is None
    assert drift["records"][0] == pytest.approx(1e-6)
    want["drift"] = {"no-fma": drift}
    assert tolerance(want) == {"records": [pytest.approx(1e-5)], "arrays": None}
    assert "epochs 0-0" in check(other, want, rerun=lambda: copy.deepcopy(other))
    other["records"][0]["loss"] = 1.001
    with pytest.raises(AssertionError, match=r"epoch 0\.loss"):
        check(other, want, rerun=lambda: copy.deepcopy(other))


# --- the command line ---


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("cases", nargs="+", choices=(*FAKE_CASES, *OUTSIDE_CASES))
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--record", action="store_true", help="run, measure drift and store")
    mode.add_argument("--check", action="store_true", help="run and compare with the store")
    mode.add_argument("--run", metavar="JSON", help="run here (XLA_FLAGS as given), write JSON")
    args = parser.parse_args()
    if args.run:
        return _run_here(args.cases, Path(args.run))
    reference = load()
    for case in args.cases:
        flags = recorded_flags(case)
        got = run_in_fresh_process([case], flags)[case]
        if args.check:
            rerun = lambda case=case, flags=flags: run_in_fresh_process([case], flags)[case]
            print(f"{case}: reproduced ({check(got, reference['cases'][case], rerun)})")
            continue
        old = reference["cases"].get(case)
        got["drift"] = {
            name: measure_drift(
                run_in_fresh_process([case], emulated_flags(flags, name))[case], got
            )
            for name in EMULATIONS
        }
        reference["cases"][case] = got
        REFERENCE.write_text(json.dumps(reference, indent=1, sort_keys=True) + "\n")
        print(f"{case}: recorded ({_against_old_record(got, old)}); drift {got['drift']}")


def _run_here(cases, out: Path) -> None:
    """`--run`: each case as recorded (mt3: op by op, the rest jitted) in this process."""
    import jax

    runs = {}
    for case in cases:
        jax.config.update("jax_disable_jit", case.startswith("mt3-"))
        runs[case] = run_case(case)
    out.write_text(json.dumps(runs))


def _against_old_record(got: dict, old: dict | None) -> str:
    """Whether a new record repeats the old one's numbers (bits of records and arrays)."""
    if old is None:
        return "new"
    same_records = got["records"] == old["records"]
    digest = lambda a: a["sha256"] if isinstance(a, dict) else a[0]  # the old [sha256, sum]
    same_arrays = {k: digest(a) for k, a in got["arrays"].items()} == {
        k: digest(a) for k, a in old["arrays"].items()
    }
    if same_records and same_arrays:
        return "the same bits as the previous record"
    return f"changed: records {'same' if same_records else 'differ'}, arrays " + (
        "same" if same_arrays else "differ"
    )


if __name__ == "__main__":
    main()
