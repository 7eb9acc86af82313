"""`make study` (experiments/study.py): its arms, reuse and resume, and the findings' verdicts."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import compare
import study
from test_tables import fake_training, write_run

from camrl_jax.aggregate import Estimate
from camrl_jax.run_log import to_jsonable

FIX_ARMS = study.STUDIES["fix"][0]
ARGV = ["--tasks", "mt3", "--epochs", "2", "--seeds", "3", "--bootstrap-reps", "50", "--no-figures"]


def test_the_arms_are_the_pre_registered_configurations(tmp_path):
    plan = study.plan(*study.parse_study_args(ARGV), tmp_path)
    assert list(plan)[:5] == [(arm, 0) for arm in FIX_ARMS]  # seed by seed
    cfg = {arm: plan[arm, 1][1] for arm in FIX_ARMS}
    assert cfg["sac"].algo == "sac" and cfg["camrl"].algo == "camrl"
    assert cfg["camrl-through-adam"].camrl.omega_through_adam
    assert not cfg["camrl"].camrl.omega_through_adam and cfg["camrl"].camrl.radius == 0.05
    assert (cfg["camrl-transfer"].camrl.radius, cfg["camrl-transfer"].camrl.kappa) == (1.0, 2.5)
    assert cfg["camrl-no-mode-switch"].camrl.always_curriculum
    for arm, c in cfg.items():  # paired: the same seed, budget and evaluation in every arm
        assert (c.seed, c.epochs, c.eval_episodes, c.final_eval_episodes) == (1, 2, 10, 10), arm
        assert c.ckpt_every == study.CKPT_EVERY and c.out == str(tmp_path / arm / "seed1")


def test_the_transfer_study_fixes_each_arm_s_initialisation_and_transfer_options(tmp_path):
    plan = study.plan(*study.parse_study_args([*ARGV, "--study", "transfer"]), tmp_path)
    cfg = {arm: c for (arm, seed), (_, c, _) in plan.items() if seed == 0}
    assert list(cfg) == [
        "sac", "sac-shared", "camrl-transfer", "camrl-transfer-shared", "camrl-transfer-policy"
    ]  # fmt: skip
    inits = {arm: c.init for arm, c in cfg.items()}
    assert inits == {
        "sac": "independent", "sac-shared": "shared", "camrl-transfer": "independent",
        "camrl-transfer-shared": "shared", "camrl-transfer-policy": "independent",
    }  # fmt: skip
    ratio_space = {arm: (c.camrl.transfer_ratio, c.camrl.transfer_space) for arm, c in cfg.items()}
    assert ratio_space["camrl-transfer"] == (0.0, "weights")
    assert ratio_space["camrl-transfer-shared"] == (0.1, "weights")
    assert ratio_space["camrl-transfer-policy"] == (0.1, "policy")
    for arm in ("camrl-transfer", "camrl-transfer-shared", "camrl-transfer-policy"):
        assert (cfg[arm].algo, cfg[arm].camrl.radius, cfg[arm].camrl.kappa) == ("camrl", 1.0, 2.5)
    with pytest.raises(Exception, match="unknown study 'nope'; valid choices: fix, transfer"):
        study.study_arms("nope")


def finished_study(out: Path, seeds: int, camrl_success: float, argv=()) -> None:
    """Every planned run written finished with its exact configuration: sac succeeds on half
    the tasks' episodes, every other arm at `camrl_success` (seed-dependent noise added)."""
    plan = study.plan(*study.parse_study_args([*ARGV, "--seeds", str(seeds), *argv]), out)
    for (arm, seed), (run_dir, cfg, _) in plan.items():
        rate = 0.5 if arm == "sac" else camrl_success
        success = [min(1.0, rate + 0.01 * seed * t) for t in range(3)]
        write_run(run_dir, [([100.0 * s for s in success], success)], epochs=cfg.epochs)
        document = json.loads((run_dir / "config.json").read_text())
        document["config"] = to_jsonable(dataclasses.asdict(cfg))
        (run_dir / "config.json").write_text(json.dumps(document))
        (run_dir / "checkpoints").mkdir()


def test_a_finished_study_is_reused_and_answers_its_questions(tmp_path, monkeypatch, capsys):
    def no_training(*args, **kwargs):
        raise AssertionError(f"the study started a run: {args}")

    out = tmp_path / "study"
    finished_study(out, seeds=3, camrl_success=0.5)
    monkeypatch.setattr(compare, "start_run", no_training)
    assert study.main([*ARGV, "--out", str(out)]) == 0
    assert capsys.readouterr().out.count("using the finished run") == 15
    md = (out / "study.md").read_text()
    for arm in FIX_ARMS:
        assert f"| {arm} |" in md
    assert "## Findings" in md and "`camrl` - `sac`" in md
    assert "non-inferior (the CI's lower end" in md  # equal success: within the 5% margin
    assert "Cost:" in md and (out / "study-scores.json").exists()


def test_the_transfer_study_answers_its_own_questions(tmp_path, monkeypatch):
    out = tmp_path / "study"
    finished_study(out, seeds=3, camrl_success=0.8, argv=["--study", "transfer"])
    monkeypatch.setattr(compare, "start_run", lambda cmd: pytest.fail("trained"))
    assert study.main([*ARGV, "--study", "transfer", "--out", str(out)]) == 0
    md = (out / "study.md").read_text()
    for arm in study.STUDIES["transfer"][0]:
        assert f"| {arm} |" in md
    for pair in ("`sac-shared` - `sac`", "`camrl-transfer-policy` - `sac`",
                 "`camrl-transfer-shared` - `camrl-transfer`"):  # fmt: skip
        assert pair in md
    assert "higher (the CI excludes 0)" in md and "non-inferior" not in md
    rebuilt = study.rebuild_study(out / "study-scores.json")  # the questions come back
    assert "Does the function-space pull" in rebuilt


def test_two_seeds_support_no_claim(tmp_path, monkeypatch):
    out = tmp_path / "study"
    finished_study(out, seeds=2, camrl_success=0.0)
    monkeypatch.setattr(compare, "start_run", lambda cmd: pytest.fail("trained"))
    assert study.main([*ARGV, "--seeds", "2", "--out", str(out)]) == 0
    md = (out / "study.md").read_text()
    assert "**2 seed(s) support no claim**" in md and "no claim (too few seeds)" in md
    assert "non-inferior (" not in md and "not shown" not in md


@pytest.mark.parametrize(
    ("low", "high", "margin", "words"),
    [
        (0.1, 0.3, None, "higher"),
        (-0.3, -0.1, None, "lower"),
        (-0.1, 0.1, None, "no difference detected"),
        (-0.02, 0.1, -0.025, "non-inferior"),
        (-0.03, 0.1, -0.025, "non-inferiority not shown"),
    ],
)
def test_verdicts(low, high, margin, words):
    assert study.verdict(Estimate(0.0, low, high), margin).startswith(words)


def test_a_run_interrupted_before_its_first_checkpoint_is_moved_aside_and_rerun(
    tmp_path, monkeypatch
):
    out = tmp_path / "study"
    argv = [*ARGV, "--seeds", "1"]
    finished_study(out, seeds=1, camrl_success=0.5)
    partial = out / "camrl" / "seed0"  # killed after its first epoch, before any checkpoint
    (partial / "checkpoints").rmdir()
    (partial / "metrics.jsonl").write_text(json.dumps({"epoch": 0}) + "\n")

    commands = fake_training(monkeypatch, ([50.0] * 3, [0.5] * 3), epochs=2)
    assert study.main([*argv, "--out", str(out)]) == 0
    (command,) = commands
    assert Path(command[command.index("--out") + 1]) == partial
    (aside,) = out.glob("camrl/seed0.interrupted-*")
    assert len((aside / "metrics.jsonl").read_text().splitlines()) == 1  # kept, not deleted
