"""`experiments/tables.py` and `compare.py`'s tables, from compare directories written by hand
(config.json and metrics.jsonl, no training)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import compare  # noqa: E402
import rliable.metrics as rl_metrics  # noqa: E402
import run  # noqa: E402
import tables  # noqa: E402

from camrl_jax.envs.registry import TASK_SETS  # noqa: E402
from camrl_jax.run_log import to_jsonable  # noqa: E402
from camrl_jax.table_format import tables_from_csv  # noqa: E402

MT3 = list(TASK_SETS["mt3"].tasks)
FEW_REPS = ["--bootstrap-reps", "50"]  # the bootstrap's cost is what a test of tables pays


def write_run(run_dir: Path, evals, tasks="mt3", epochs=2, written=None, seed=None):
    """A run of `epochs` epochs with its first `written` (default all) epoch records; the
    evaluations `evals[i] = (returns [T], success [T])` are at the last written epochs (the
    last one of 50 episodes, earlier ones of 10). The seed defaults to the directory's."""
    names = list(TASK_SETS[tasks].tasks)
    written = epochs if written is None else written
    run_dir.mkdir(parents=True)
    seed = int(run_dir.name[4:] or 0) if seed is None else seed
    config = {"tasks": tasks, "algo": "sac", "epochs": epochs, "steps_per_epoch": 500}
    config |= {"prefill": 5000, "seed": seed}
    (run_dir / "config.json").write_text(json.dumps({"config": config, "task_names": names}))
    at = {written - len(evals) + i: e for i, e in enumerate(evals)}
    records = []
    for epoch in range(written):
        record = {"epoch": epoch, "train_return": [0.0] * len(names)}
        record["env_steps"] = config["prefill"] + (epoch + 1) * config["steps_per_epoch"]
        if epoch in at:
            record["eval_return"], record["eval_success"] = at[epoch]
            record["eval_episodes"] = 50 if epoch == epochs - 1 else 10
        records.append(record)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


@pytest.fixture
def compare_dir(tmp_path):
    """mt3, 2 epochs: sac and camrl with 2 seeds, presets default and c0 with 2 seeds."""
    out = tmp_path / "cmp"
    # per seed: (eval_return [3], eval_success [3]); an early evaluation that must be ignored
    early = ([-1e6] * 3, [0.0] * 3)
    data = {
        "sac": [([10.0, 0.0, 5.0], [1.0, 0.0, 0.0]), ([14.0, 2.0, 5.0], [1.0, 0.0, 1.0])],
        "camrl": [([8.0, 4.0, 6.0], [0.0, 1.0, 1.0]), ([8.0, 6.0, 6.0], [1.0, 1.0, 1.0])],
        "camrl-c0": [([1.0, 1.0, 1.0], [0.0, 0.0, 0.0]), ([3.0, 1.0, 1.0], [0.0, 0.0, 0.0])],
        "camrl-default": [([8.0, 4.0, 6.0], [0.0, 1.0, 1.0]), ([8.0, 6.0, 6.0], [1.0, 1.0, 1.0])],
    }
    for column, seeds in data.items():
        for s, final in enumerate(seeds):
            write_run(out / column / f"seed{s}", [early, final])
    return out


def test_final_eval_is_the_last_record_with_an_evaluation(tmp_path):
    write_run(tmp_path / "r", [([1.0] * 3, [0.0] * 3), ([2.0] * 3, [1.0] * 3)], epochs=3)
    path = tmp_path / "r" / "metrics.jsonl"
    path.write_text(path.read_text() + json.dumps({"epoch": 3, "eval_return": None}) + "\n")
    assert tables.final_eval(tmp_path / "r")["eval_return"] == [2.0] * 3


def test_final_eval_errors_name_the_file(tmp_path):
    (tmp_path / "r").mkdir()
    with pytest.raises(tables.TableError, match=r"no metrics\.jsonl in"):
        tables.final_eval(tmp_path / "r")
    (tmp_path / "r" / "metrics.jsonl").write_text('{"epoch": 0}\n{"epo')
    with pytest.raises(tables.TableError, match=r"metrics\.jsonl line 2 is not JSON"):
        tables.final_eval(tmp_path / "r")
    (tmp_path / "r" / "metrics.jsonl").write_text('{"epoch": 0}\n')
    with pytest.raises(tables.TableError, match="has no record with eval_return"):
        tables.final_eval(tmp_path / "r")


def test_load_group(compare_dir):
    runs = tables.load_group(compare_dir / "sac", range(2))
    assert runs.task_names == MT3 and runs.notes == []
    np.testing.assert_array_equal(runs.returns, [[10.0, 0.0, 5.0], [14.0, 2.0, 5.0]])
    np.testing.assert_array_equal(runs.success, [[1.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    with pytest.raises(tables.TableError, match=r"no metrics\.jsonl in .*seed2"):
        tables.load_group(compare_dir / "sac", range(3))


def test_load_group_needs_config_json(compare_dir):
    (compare_dir / "sac" / "seed1" / "config.json").unlink()
    with pytest.raises(tables.TableError, match=r"seed1/config\.json is missing or has no task"):
        tables.load_group(compare_dir / "sac", range(2))


PROTOCOL = (
    "Budget: 6,000 env steps per task, counting the 5,000 random prefill steps (2 epochs x 500 "
    "= 1,000 training steps; evaluation not counted); 2 seed(s); final evaluation: 50 "
    "deterministic episodes per task. With fewer than 3 seeds no claim of a difference is "
    "possible."
)


def test_rebuild_from_a_compare_directory(compare_dir, capsys):
    assert tables.main([str(compare_dir), "--baseline", "sac", "--bootstrap-reps", "200"]) == 0
    md = (compare_dir / "compare.md").read_text()
    assert md.startswith("# Comparison: mt3\n")
    assert md.count(PROTOCOL) == 3  # both per-task tables and the aggregates
    # columns in name order; reach: camrl [8, 8] -> 8 (0), sac [10, 14] -> 12 (2)
    assert "| task | camrl | sac |" in md
    assert "| reach-v3 | 8.0 (0.0) | **12.0 (2.0)** |" in md
    # drawer-close: camrl [4, 6] -> 5 (1), sac [0, 2] -> 1 (1)
    assert "| drawer-close-v3 | **5.0 (1.0)** | 1.0 (1.0) |" in md
    # button-press: camrl [6, 6] -> 6 (0) beats sac [5, 5] -> 5 (0)
    assert "| button-press-topdown-v3 | **6.0 (0.0)** | 5.0 (0.0) |" in md
    # per-seed means over tasks: camrl [6, 20/3] -> 6.33 (0.33); sac [5, 7] -> 6 (1)
    assert "| mean | **6.3 (0.3)** | 6.0 (1.0) |" in md
    # success per-seed means: camrl [2/3, 1] -> 0.83 (0.17); sac [1/3, 2/3] -> 0.50 (0.17)
    assert "| mean | **0.83 (0.17)** | 0.50 (0.17) |" in md
    # the aggregates of the 2 x 3 success matrices: camrl's six values 0, 1, 1, 1, 1, 1 ->
    # IQM drops one value each end -> 1; sac's 1, 0, 0, 1, 0, 1 -> (0 + 0 + 1 + 1) / 4 = .5.
    # Paired per-seed differences of the task means: success [1/3, 1/3], return [1, -1/3].
    lines = md.splitlines()
    assert (
        "| algorithm | IQM | mean | median | optimality gap | P(X > sac) | success − sac | "
        "return − sac |"
    ) in lines
    camrl = next(x for x in lines if x.startswith("| camrl | 1.00 ["))
    assert "| 0.83 [" in camrl and "| 0.33 [0.33, 0.33] | 0.3 [-0.3, 1.0] |" in camrl
    sac = next(x for x in lines if x.startswith("| sac | 0.50 ["))
    assert sac.endswith("| – | – | – |")  # the baseline has no comparison
    back = tables_from_csv((compare_dir / "compare.csv").read_text())
    assert [t.name for t in back] == ["return", "success"]
    assert back[0].rows == (*MT3, "mean") and back[1].rows == (*MT3, "mean")
    np.testing.assert_allclose(back[0].mean[-1], [19 / 3, 6.0])
    tex = (compare_dir / "compare.tex").read_text()
    assert r"\label{tab:compare-return}" in tex and r"\label{tab:compare-aggregates}" in tex
    assert r"reach-v3 & 8.0 (0.0) & \textbf{12.0} (2.0) \\" in tex
    assert "Budget: 6,000 env steps per task, counting the 5,000 random prefill" in tex
    scores = json.loads((compare_dir / "compare-scores.json").read_text())
    assert scores["score"] == "success" and scores["tasks"] == MT3
    assert scores["columns"]["sac"]["success"] == [[1.0, 0.0, 0.0], [1.0, 0.0, 1.0]]
    assert scores["columns"]["sac"]["seeds"] == [0, 1]
    assert "camrl,IQM (success),1.0," in (compare_dir / "compare-aggregates.csv").read_text()
    # the ablation: presets in PRESETS order (default first), from camrl-<preset>/, against
    # the default preset
    ablation = (compare_dir / "ablation.md").read_text()
    assert ablation.startswith("# CAMRL ablation presets: mt3\n")
    assert "| task | default | c0 |" in ablation and "P(X > default)" in ablation
    assert "| reach-v3 | **8.0 (0.0)** | 2.0 (1.0) |" in ablation
    assert (compare_dir / "ablation.csv").exists() and (compare_dir / "ablation.tex").exists()
    out = capsys.readouterr()
    assert out.err == "" and "# CAMRL ablation presets" in out.out


def test_the_iqm_equals_rliables_on_the_written_score_matrix(compare_dir):
    tables.rebuild(compare_dir, reps=100)
    scores = json.loads((compare_dir / "compare-scores.json").read_text())
    rows = (compare_dir / "compare-aggregates.csv").read_text().splitlines()
    for column in ("camrl", "sac"):
        matrix = np.array(scores["columns"][column]["success"])
        iqm = next(r for r in rows if r.startswith(f"{column},IQM (success),"))
        assert float(iqm.split(",")[2]) == rl_metrics.aggregate_iqm(matrix)


def runs_of(names, returns, success, seeds=(0, 1)) -> tables.Runs:
    config = {"config": {"epochs": 2, "steps_per_epoch": 500}}
    return tables.Runs(list(names), returns, success, config, [], list(seeds), [50, 50])


def test_success_rows_only_for_suites_with_a_success_flag(tmp_path):
    """Success tables for Meta-World, MiniGrid and Ravens; Ravens' aggregates score the return."""
    names = list(TASK_SETS["cheetah-vel"].tasks)[:2]
    runs = {"sac": runs_of(names, np.ones((2, 2)), np.zeros((2, 2)))}
    text = tables.algorithm_table(tmp_path, runs, reps=50)  # suite inferred: brax
    assert "success" not in text and "## Aggregates (return)" in text
    assert "optimality gap" not in text
    grid = list(TASK_SETS["minigrid9"].tasks)[:2]
    runs = {"sac": runs_of(grid, np.ones((2, 2)), np.zeros((2, 2)))}
    assert "## Aggregates (success)" in tables.algorithm_table(tmp_path, runs, reps=50)
    # Ravens: both tables, the aggregates of its return (the mean total reward, in [0, 1])
    ravens = list(TASK_SETS["ravens10"].tasks)[:2]
    runs = {"sac": runs_of(ravens, np.full((2, 2), 0.5), np.zeros((2, 2)))}
    text = tables.algorithm_table(tmp_path, runs, reps=50)
    assert "success rate" in text and "## Aggregates (return)" in text
    # a return in [0, 1] with 3 decimals, in the per-task table and the aggregates
    assert f"| {ravens[0]} | 0.500 (0.000) |" in text and "| sac | 0.500 [0.500, 0.500] |" in text
    runs = {"sac": runs_of(["a", "b"], np.ones((2, 2)), np.zeros((2, 2)))}
    assert "success rate" in tables.algorithm_table(tmp_path, runs, "metaworld", reps=50)
    assert "success rate" not in tables.algorithm_table(tmp_path, runs, reps=50)


def test_protocol_text_states_budget_seeds_and_episodes():
    config = {"epochs": 25, "steps_per_epoch": 500, "prefill": 0}
    assert tables.protocol_text(config, 3, [50, 50, 50]) == (
        "Budget: 12,500 env steps per task, no prefill (25 epochs x 500 = 12,500 training "
        "steps; evaluation not counted); 3 seed(s); final evaluation: 50 deterministic "
        "episodes per task."
    )
    assert "fewer than 3 seeds" in tables.protocol_text(config, 2, [50])
    assert "1-50 deterministic episodes" in tables.protocol_text(config, 3, [1, 50, None])
    assert "episodes not recorded" in tables.protocol_text(config, 3, [None])
    # an imitation phase instead of the random prefill: the prefill setting counts nothing
    imitated = {"epochs": 10, "steps_per_epoch": 30, "prefill": 300, "demos": "runs/demos"}
    assert tables.protocol_text(imitated, 3, [10]).startswith(
        "Budget: 300 env steps per task, no random prefill: an imitation phase on "
        "demonstrations first (10 epochs x 30 = 300 training steps; evaluation not counted)"
    )


def test_build_tables_checks_shapes():
    with pytest.raises(ValueError, match=r"results\['sac'\] has returns \(2, 2\) .* T = 3 tasks"):
        tables.build_tables(MT3, {"sac": (np.zeros((2, 2)), np.zeros((2, 2)))})


def test_rebuild_notes_unfinished_and_skipped_runs(tmp_path, capsys):
    out = tmp_path / "cmp"
    write_run(out / "sac" / "seed0", [([1.0] * 3, [0.0] * 3)])
    # seed1 is still running: 4 of 10 epochs written, the last one evaluated
    write_run(out / "sac" / "seed1", [([3.0] * 3, [1.0] * 3)], epochs=10, written=4)
    write_run(out / "sac" / "seed2", [], written=1)  # no evaluation yet
    assert tables.main([str(out), *FEW_REPS]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2
    assert err[0].startswith("note: ") and err[0].endswith(
        "seed1 is unfinished: its last evaluation is of epoch 4 of 10"
    )
    assert err[1].startswith("note: skipped ") and "seed2" in err[1]
    # seeds 0 and 1: reach [1, 3] -> 2 (1)
    assert "| reach-v3 | 2.0 (1.0) |" in (out / "compare.md").read_text()


def test_rebuild_refuses_runs_of_different_tasks(tmp_path, capsys):
    out = tmp_path / "cmp"
    write_run(out / "sac" / "seed0", [([1.0] * 3, [0.0] * 3)])
    write_run(out / "camrl" / "seed0", [([1.0] * 10, [0.0] * 10)], tasks="mt10")
    assert tables.main([str(out), *FEW_REPS]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    assert "sac has tasks ['reach-v3'" in err


@pytest.mark.parametrize("make", ["missing", "empty"])
def test_cli_errors_are_one_line_with_exit_code_2(tmp_path, capsys, make):
    out = tmp_path / "cmp"
    if make == "empty":
        out.mkdir()
    assert tables.main([str(out), *FEW_REPS]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    assert str(out) in err


def test_tables_command_line(compare_dir):
    (compare_dir / "compare.md").unlink(missing_ok=True)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "tables.py"), str(compare_dir), *FEW_REPS],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert (compare_dir / "compare.md").exists() and "| IQM |" in proc.stdout


def write_planned(out: Path, argv: list[str], data: dict) -> dict:
    """The runs `compare` plans for `argv`, written finished with the exact configurations it
    asks for and the final evaluations `data[column][seed]`; returns the plan."""
    plan = compare._plan(*compare.parse_compare_args([*argv, "--out", str(out)]), out)
    for (column, seed), (run_dir, cfg, _) in plan.items():
        write_run(run_dir, [data[column][seed]], epochs=cfg.epochs)
        document = json.loads((run_dir / "config.json").read_text())
        document["config"] = to_jsonable(dataclasses.asdict(cfg))
        (run_dir / "config.json").write_text(json.dumps(document))
    return plan


def fake_training(monkeypatch, final, epochs: int = 2, tasks: str = "mt3") -> list:
    """compare's `start_run` replaced: each run.py command writes a finished run of
    `epochs` epochs with the final evaluation `final` into its `--out`. Returns the commands."""
    commands = []

    def record_run(cmd):
        commands.append(cmd)
        write_run(Path(cmd[cmd.index("--out") + 1]), [final], tasks=tasks, epochs=epochs)
        return 0

    monkeypatch.setattr(compare, "start_run", record_run)
    return commands


COMPARE_ARGV = ["--tasks", "mt3", "--algos", "sac,camrl", "--presets", "c0,default", "--seeds", "2"]


def test_compare_reuses_runs_of_the_same_settings(tmp_path, monkeypatch, capsys):
    def no_training(*args, **kwargs):
        raise AssertionError(f"compare started a run: {args}")

    out = tmp_path / "cmp"
    finals = {
        "sac": [([10.0, 0.0, 5.0], [1.0, 0.0, 0.0]), ([14.0, 2.0, 5.0], [1.0, 0.0, 1.0])],
        "camrl": [([8.0, 4.0, 6.0], [0.0, 1.0, 1.0]), ([8.0, 6.0, 6.0], [1.0, 1.0, 1.0])],
        "camrl-c0": [([1.0, 1.0, 1.0], [0.0, 0.0, 0.0]), ([3.0, 1.0, 1.0], [0.0, 0.0, 0.0])],
        "camrl-default": [([8.0, 4.0, 6.0], [0.0, 1.0, 1.0]), ([8.0, 6.0, 6.0], [1.0, 1.0, 1.0])],
    }
    argv = [*COMPARE_ARGV, "--epochs", "2", "--bootstrap-reps", "100", "--no-figures"]
    plan = write_planned(out, argv, finals)
    assert {run_dir for run_dir, _, _ in plan.values()} == {
        out / column / f"seed{s}" for column in finals for s in (0, 1)
    }
    monkeypatch.setattr(compare, "start_run", no_training)
    assert compare.main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("using the finished run") == 8
    md = (out / "compare.md").read_text()
    # columns in --algos order
    assert "| task | sac | camrl |" in md and "| reach-v3 | **12.0 (2.0)** | 8.0 (0.0) |" in md
    ablation = (out / "ablation.md").read_text()
    assert "| task | c0 | default |" in ablation  # --presets order
    assert "| mean | 0.00 (0.00) | **0.83 (0.17)** |" in ablation
    assert (out / "compare-scores.csv").read_text().startswith("column,seed,task,return,success")


def test_compare_trains_afresh_when_a_stored_run_has_other_settings(tmp_path, monkeypatch, capsys):
    out = tmp_path / "cmp"
    final = ([1.0] * 3, [0.0] * 3)
    argv = ["--tasks", "mt3", "--algos", "sac", "--bootstrap-reps", "50", "--no-figures"]
    write_planned(out, [*argv, "--epochs", "2"], {"sac": [final]})
    before = (out / "sac" / "seed0" / "metrics.jsonl").read_bytes()
    commands = fake_training(monkeypatch, ([5.0] * 3, [1.0] * 3), epochs=3)
    assert compare.main([*argv, "--epochs", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{out / 'sac' / 'seed0'} holds a run with other settings (epochs: 2 there, 3 here)" in (
        printed
    )
    (command,) = commands
    fresh = Path(command[command.index("--out") + 1])
    assert fresh.parent.name.startswith("sac-") and fresh.name == "seed0"
    assert (out / "sac" / "seed0" / "metrics.jsonl").read_bytes() == before  # left alone
    assert "| reach-v3 | 5.0 (0.0) |" in (out / "compare.md").read_text()  # the fresh run


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--presets", "nope"], ["'nope'", "no_mode_switch", "lambda4_0"]),
        (["--algos", "", "--presets", ""], ["nothing to run"]),
        (["--algos", "ppo"], ["'ppo'", "sac"]),
        (["--seeds", "0"], ["seeds=0"]),
        (["--seeds", "two"], ["--seeds", "'two'"]),
    ],
)
def test_compare_bad_input_is_one_line_with_exit_code_2(argv, expected, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(compare.main([*argv, "--tasks", "mt3", "--out", str(tmp_path / "c")]))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    for word in expected:
        assert word in err
    assert not (tmp_path / "c").exists()


def test_compare_distral_grid_runs_the_papers_nine_settings(tmp_path, monkeypatch, capsys):
    commands = fake_training(monkeypatch, ([1.0] * 9, [0.0] * 9), tasks="minigrid9")
    argv = ["--tasks", "minigrid9", "--algos", "ac", "--distral-grid", "--curriculum", "mrcl"]
    argv += [*FEW_REPS, "--no-figures"]
    assert compare.main([*argv, "--epochs", "2", "--out", str(tmp_path / "c")]) == 0
    assert len(commands) == 1 + 9
    assert all(cmd[cmd.index("--curriculum") + 1] == "mrcl" for cmd in commands)
    configs = [run.parse_args(c[2:])[1] for c in commands]  # each command rebuilds its config
    assert [c.algo for c in configs] == ["ac"] + ["distral"] * 9
    grid = {(c.distral.inv_beta, c.distral.lr) for c in configs[1:]}
    assert grid == {(b, e) for b in (3e-4, 1e-3, 3e-3) for e in (2e-4, 4e-4, 8e-4)}
    header = (tmp_path / "c" / "compare.md").read_text().splitlines()
    assert any(line.startswith("| task | ac | distral-ib0.0003-lr0.0002 |") for line in header)
    assert (tmp_path / "c" / "distral-ib0.003-lr0.0008" / "seed0" / "metrics.jsonl").exists()
