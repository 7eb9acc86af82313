"""What a run, `make compare` and `make study` write, loaded as a user would: `pandas.read_csv`
with numeric columns, strict `json.load`, TensorBoard's `EventAccumulator` with the tags each
`metrics.jsonl` key should get; the README's table of those keys; a run's record of its starts;
a seed group resumed by its folder alone."""

from __future__ import annotations

import json
import re
import signal
import sys
from pathlib import Path

import jax
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import compare  # noqa: E402
import run  # noqa: E402
import study  # noqa: E402
from conftest import TINY_SAC, FakeTaskEnv, tiny_train_config  # noqa: E402
from test_study import ARGV as STUDY_ARGV  # noqa: E402
from test_study import finished_study  # noqa: E402
from test_tables import write_planned  # noqa: E402

import camrl_jax.train  # noqa: E402
from camrl_jax.config import CAMRLConfig  # noqa: E402
from camrl_jax.interrupt import RunInterrupted  # noqa: E402
from camrl_jax.run_log import RECORD_KEYS, STARTS_FILE, tensorboard_scalars  # noqa: E402

NAMES = ("a", "b", "c")


def strict_json(text: str):
    """`json.loads` that refuses NaN and Infinity (not JSON; other tools choke on them)."""
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))


def event_scalars(run_dir: Path) -> dict:
    """`{tag: {step: value}}` of a run's TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    return {tag: {e.step: e.value for e in events.Scalars(tag)} for tag in events.Tags()["scalars"]}


def test_tensorboard_tags_follow_each_keys_kind_not_a_lists_length():
    record = {
        "epoch": 3,
        "mode": "curriculum",
        "order": [2, 0, 1],  # the task at each position
        "i_mul_terms": [0.5, 0.25, 0.125],  # three terms, as long as T here
        "eval_success": [1.0, None, 0.0],  # a null: no tag, and no mean
        "critic_loss": [1.0, 2.0, 3.0],
        "mutual_pairs": [[0, 1]],
        "performance": [[None, 1.0, None], [2.0, None, None], [None, None, None]],
        "not_a_known_key": [1.0, 2.0, 3.0],
    }
    tags = tensorboard_scalars(record, NAMES)
    assert {k: v for k, v in tags.items() if k.startswith("position/")} == {
        "position/c": 1,
        "position/a": 2,
        "position/b": 3,
    }
    assert not any(tag.startswith("order") for tag in tags)
    assert [tags[f"i_mul_terms/{t}"] for t in ("term_i", "term_ii", "term_iii")] == [
        0.5,
        0.25,
        0.125,
    ]
    assert not any(
        tag.startswith(("i_mul_terms/a", "performance", "mutual", "not_a")) for tag in tags
    )
    assert "eval_success/b" not in tags and "eval_success/mean" not in tags
    assert tags["eval_success/a"] == 1.0 and tags["critic_loss/c"] == 3.0 and tags["epoch"] == 3
    # with T = 5 the three terms keep their names, and per-task keys get five tags
    five = tensorboard_scalars({**record, "critic_loss": [1.0] * 5}, tuple("vwxyz"))
    assert {"i_mul_terms/term_i", "i_mul_terms/term_iii", "critic_loss/z"} <= set(five)


def readme_record_keys() -> set[str]:
    """The keys in the first column of the README's table of `metrics.jsonl` keys."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("**The keys of `metrics.jsonl`.**") :]
    section = section[: section.index("\n\n", section.index("| key |"))]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    return {key for row in rows for key in re.findall(r"`([a-z_0-9]+)`", row.split(" | ")[0])}


def test_the_readme_documents_every_record_key():
    assert readme_record_keys() == set(RECORD_KEYS)
    # every key the five algorithms write on three suites (the recorded reference runs)
    cases = json.loads((ROOT / "tests" / "reference_outputs.json").read_text())["cases"]
    written = {key for case in cases.values() for r in case["records"] for key in r}
    assert written <= set(RECORD_KEYS), written - set(RECORD_KEYS)


def test_every_file_of_a_camrl_run_loads_as_a_user_would(tmp_path):
    camrl = CAMRLConfig(
        warmup_epochs=1, always_curriculum=True, fw_iters=2, mutual_pairs=1, mutual_horizon=6
    )
    cfg = tiny_train_config(algo="camrl", epochs=3, camrl=camrl, out=str(tmp_path / "run"))
    with jax.disable_jit(False):  # as users' runs are (op by op it takes minutes)
        run_dir = camrl_jax.train.train(cfg, FakeTaskEnv())
    names = json.loads((run_dir / "config.json").read_text())["task_names"]

    results = pd.read_csv(run_dir / "results.csv")
    assert list(results.columns) == ["task", "mean_return", "success_rate"]
    assert numeric(results, ["mean_return", "success_rate"])
    assert list(results["task"]) == [*names, "mean"]
    assert b"\r" not in (run_dir / "results.csv").read_bytes()

    records = [strict_json(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert set().union(*records) <= set(RECORD_KEYS)
    curriculum = [r for r in records if r["mode"] == "curriculum"]
    assert curriculum, "no curriculum epoch"
    [start] = [strict_json(line) for line in (run_dir / STARTS_FILE).read_text().splitlines()]
    assert start["resumed_after_epoch"] is None and start["config_changes"] == {}

    scalars = event_scalars(run_dir)
    expected = {tag for r in records for tag in tensorboard_scalars(r, names)}
    assert set(scalars) == expected
    assert not any(tag.startswith("order") for tag in scalars)
    assert {"i_mul_terms/term_i", "i_mul_terms/term_ii", "i_mul_terms/term_iii"} <= set(scalars)
    for r in curriculum:  # each task's tag holds its own position
        for k, t in enumerate(r["order"]):
            assert scalars[f"position/{names[t]}"][r["env_steps"]] == k + 1
    last = records[-1]
    assert scalars[f"eval_return/{names[0]}"][last["env_steps"]] == pytest.approx(
        last["eval_return"][0]
    )
    assert not (run_dir / "checkpoints" / ".trash").exists()


def test_a_resume_keeps_the_first_start_in_config_json_and_records_each_start(
    tmp_path, monkeypatch
):
    out = tmp_path / "run"
    with jax.disable_jit(False):  # (jitted: seconds)
        monkeypatch.setattr(sys, "argv", ["first-start", "--epochs", "1"])
        camrl_jax.train.train(tiny_train_config(epochs=1, out=str(out)), FakeTaskEnv())
        monkeypatch.setattr(sys, "argv", ["second-start"])
        camrl_jax.train.train(tiny_train_config(epochs=2, out=str(out)), FakeTaskEnv())
    config = json.loads((out / "config.json").read_text())
    assert config["provenance"]["command_line"].endswith("first-start --epochs 1")
    assert config["config"]["epochs"] == 2
    first, second = (strict_json(x) for x in (out / STARTS_FILE).read_text().splitlines())
    assert first["provenance"] == config["provenance"] and first["resumed_after_epoch"] is None
    assert second["resumed_after_epoch"] == 1 and second["checkpoint"] == "checkpoints/1"
    assert second["config_changes"] == {"epochs": [1, 2]}
    assert second["provenance"]["command_line"].endswith("second-start")
    assert second["time"] >= first["time"] and second["utc"].endswith("+00:00")


RUN_FLAGS = [
    "--tasks", "mt3", "--algo", "sac", "--epochs", "2", "--steps-per-epoch", "8",
    "--prefill", "16", "--update-every", "4", "--eval-every", "1", "--eval-episodes", "1",
    "--final-eval-episodes", "1", "--envs", "sync", "--no-progress", "--no-figures",
    "--sac.hidden", *map(str, TINY_SAC.hidden), "--sac.batch-size", str(TINY_SAC.batch_size),
]  # fmt: skip


def test_a_seed_group_resumes_by_its_folder_alone_and_finishes_every_seed(
    tmp_path, monkeypatch, capsys
):
    """`make experiment SEEDS=2`, stopped by Ctrl-C after seed 1's first epoch, then
    `make experiment OUT=<group>`: seed 0 is skipped, seed 1 resumes and finishes."""
    group, real_train = tmp_path / "group", camrl_jax.train.train

    def interrupted_in_seed_1(cfg):
        if cfg.seed == 0:
            return real_train(cfg, FakeTaskEnv())
        real_train(cfg.replace(epochs=1), FakeTaskEnv())
        raise RunInterrupted(signal.SIGINT, saved=True, run_dir=Path(cfg.out), epoch=1)

    monkeypatch.setattr(camrl_jax.train, "train", interrupted_in_seed_1)
    with jax.disable_jit(False):  # (jitted: seconds)
        assert run.main([*RUN_FLAGS, "--seeds", "2", "--out", str(group)]) == 130
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"a seed of the group {group}" in line and line.endswith(f"make experiment OUT={group}")
    seed0 = (group / "seed0" / "metrics.jsonl").read_bytes()

    monkeypatch.setattr(camrl_jax.train, "train", lambda cfg: real_train(cfg, FakeTaskEnv()))
    with jax.disable_jit(False):
        assert run.main(["--out", str(group), "--no-figures"]) == 0
    assert "finished (2 epochs), skipped" in capsys.readouterr().out
    assert (group / "seed0" / "metrics.jsonl").read_bytes() == seed0
    for seed in (0, 1):
        lines = (group / f"seed{seed}" / "metrics.jsonl").read_text().splitlines()
        assert [strict_json(x)["epoch"] for x in lines] == [0, 1]
    assert json.loads((group / "seed1" / "config.json").read_text())["config"]["seed"] == 1


def numeric(frame: pd.DataFrame, columns) -> bool:
    return all(pd.api.types.is_float_dtype(frame[c]) for c in columns)


def test_compare_and_study_files_load_as_a_user_would(tmp_path, monkeypatch):
    out = tmp_path / "cmp"
    finals = {
        "sac": [([10.0, 0.0, 5.0], [1.0, 0.0, 0.0]), ([14.0, 2.0, 5.0], [1.0, 0.0, 1.0])],
        "camrl": [([8.0, 4.0, 6.0], [0.0, 1.0, 1.0]), ([8.0, 6.0, 6.0], [1.0, 1.0, 1.0])],
    }
    argv = ["--tasks", "mt3", "--algos", "sac,camrl", "--seeds", "2", "--epochs", "2"]
    argv += ["--bootstrap-reps", "50", "--no-figures", "--baseline", "sac"]
    write_planned(out, argv, finals)
    monkeypatch.setattr(compare, "start_run", lambda cmd: pytest.fail("trained"))
    assert compare.main([*argv, "--out", str(out)]) == 0
    study_out = tmp_path / "study"
    finished_study(study_out, seeds=3, camrl_success=0.5)
    assert study.main([*STUDY_ARGV, "--out", str(study_out)]) == 0
    for folder, stem in ((out, "compare"), (study_out, "study")):
        scores = pd.read_csv(folder / f"{stem}-scores.csv")
        assert list(scores.columns) == ["column", "seed", "task", "return", "success"]
        assert numeric(scores, ["return", "success"]) and pd.api.types.is_integer_dtype(
            scores["seed"]
        )
        tables = pd.read_csv(folder / f"{stem}.csv")
        assert numeric(tables, tables.columns[2:])
        aggregates = pd.read_csv(folder / f"{stem}-aggregates.csv")
        assert numeric(aggregates, aggregates.columns[2:])
        document = strict_json((folder / f"{stem}-scores.json").read_text())
        assert document["stem"] == stem and document["provenance"]["command_line"]
        assert set(document["columns"]) >= {"sac"}
        md = (folder / f"{stem}.md").read_text()
        assert "Made by `" in md and "commit" in md
        assert r"P(X \textgreater{} sac)" in (folder / f"{stem}.tex").read_text()


REPORTS = ROOT / "experiments" / "reports"


@pytest.mark.parametrize(
    "path", sorted(REPORTS.glob("**/*-scores.csv")), ids=lambda p: str(p.relative_to(REPORTS))
)
def test_the_committed_reports_hold_numbers(path):
    scores = pd.read_csv(path)
    assert numeric(scores, ["return", "success"])
    document = strict_json(path.with_suffix(".json").read_text())
    assert document["tasks"] and "provenance" in document
