"""`experiments/run.py`: every bad input is one line naming the value and the choices, exit 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import run  # noqa: E402


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--tasks", "mt11"], ["'mt11'", "mt10", "mt50"]),
        (["--algo", "ppo"], ["'ppo'", "sac"]),
        (["--envs", "threads"], ["'threads'", "async", "sync"]),
        (["--epochs", "0"], ["epochs=0"]),
        (["--epochs", "-3"], ["epochs=-3"]),
        (["--epochs", "ten"], ["--epochs", "'ten'"]),
        (["--seed", "-1"], ["seed=-1"]),
        (["--sac.batch-size", "0"], ["sac.batch_size=0"]),
        (["--sac.hidden"], ["sac.hidden=()"]),
        (["--sac.adam-eps", "0"], ["sac.adam_eps=0"]),
        (["--epoch", "3"], ["--epoch", "perhaps you meant", "--epochs", "--help"]),
        (["--net", "huge"], ["'huge'", "paper", "metaworld"]),
        (["--tasks", "mt10", "--devices", "3"], ["devices=3", "10 tasks", "1, 2, 5, 10"]),
        (["--eval-episodes", "0"], ["eval_episodes=0", "positive integer"]),
        (["--eval-every", "0"], ["eval_every=0"]),
        (["--final-eval-episodes", "0"], ["final_eval_episodes=0", "positive integer"]),
        (["--preset", "nope"], ["'nope'", "no_mode_switch", "lambda4_0"]),
        (["--camrl.prior", "mt99"], ["'mt99'", "mt10"]),
        (["--seeds", "0"], ["seeds=0"]),
        (["--tasks", "mt3", "--curriculum", "mrcl"], ["'mrcl'", "'none'"]),
        (["--resume"], ["--resume", "no run directory", "to resume"]),
        (["--ckpt-every", "-1"], ["ckpt_every=-1"]),
        (["--devices", "-2"], ["devices=-2"]),
        (["--coordinator", "10.0.0.1:1234"], ["--num-processes", "--process-id", "None"]),
        (["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"], ["0..1"]),
    ],
)
def test_bad_input_is_one_line_with_exit_code_2(argv, expected, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(run.main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    for word in expected:
        assert word in err
    assert not (tmp_path / "r").exists()


def test_bad_input_from_the_command_line_has_no_traceback():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "run.py"), "--tasks", "nope"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "error: unknown task set 'nope'; valid choices: mt1, mt3, mt10, mt50, minigrid9, "
        "cheetah-vel, ant-dir, atari10, ravens10, or a comma-separated list of task names (MT50's "
        "Meta-World v3 tasks, minigrid9's MiniGrid ids or ravens10's tasks)"
    ]


def test_importing_the_package_does_not_start_jax():
    """Entry points choose the host device count after import; that needs a cold backend."""
    code = (
        "import camrl_jax, camrl_jax.train; from jax._src import xla_bridge; "
        "assert not xla_bridge._backends, 'backend initialised at import'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_compare_table_marks_the_best_and_reports_standard_errors(tmp_path):
    import numpy as np
    import tables

    config = {"config": {"tasks": "mt3", "epochs": 2, "steps_per_epoch": 500}}
    runs = {
        name: tables.Runs(["a", "b"], np.array(ret), np.array(suc), config, [], [0, 1], [50] * 2)
        for name, ret, suc in (
            ("camrl", [[10.0, 1.0], [14.0, 3.0]], [[1.0, 0.0], [1.0, 0.0]]),
            ("sac", [[8.0, 5.0], [8.0, 7.0]], [[0.0, 1.0], [1.0, 1.0]]),
        )
    }
    text = tables.algorithm_table(tmp_path, runs, "metaworld", baseline="sac", reps=50)
    # task a: camrl 12 (se 2 / sqrt 2 * sqrt 2 = 2) beats sac 8 (0); task b: sac 6 (1) wins
    assert "| a | **12.0 (2.0)** | 8.0 (0.0) |" in text
    assert "| b | 2.0 (1.0) | **6.0 (1.0)** |" in text
    # success rates are marked too; mean over tasks per seed: camrl [.5, .5], sac [.5, 1]
    assert "| a | **1.00 (0.00)** | 0.50 (0.50) |" in text
    assert "| mean | 0.50 (0.00) | **0.75 (0.25)** |" in text
    # paired success differences [0, -.5] -> -0.25; returns [(5.5 - 6.5), (8.5 - 7.5)] -> 0
    assert "| -0.25 [-0.50, 0.00] | 0.0 [-1.0, 1.0] |" in text
    csv_header = (tmp_path / "compare.csv").read_text().splitlines()[0]
    assert csv_header == "metric,task,camrl,camrl_se,sac,sac_se"
    assert (tmp_path / "compare.tex").read_text().count(r"\begin{tabular}{lcc}") == 2


def test_seeds_run_one_after_another_in_their_own_directories(tmp_path):
    _, cfg = run.parse_args(["--seed", "3", "--out", str(tmp_path / "x")])
    configs = run.seed_configs(cfg, 3)
    assert [c.seed for c in configs] == [3, 4, 5]
    assert [c.out for c in configs] == [str(tmp_path / "x" / f"seed{s}") for s in (3, 4, 5)]
    assert run.seed_configs(cfg, 1) == [cfg]


def test_paper_preset_is_the_papers_protocol():
    args, cfg = run.parse_args(["--preset", "paper"])
    assert cfg.epochs == 10_000 and args.seeds == 5
    # the paper's values, written out (section 4 and the appendix; SPEC sections 2-7)
    paper = dict(
        warmup_epochs=10, a=1000.0, b=1 / 40, c=2.0, d=200.0, mu1=0.01, mu2=0.01, radius=0.05,
        kappa=0.01, fw_iters=10, weights="kendall", zero_lambdas=(), always_curriculum=False,
        similarity="critic_cosine", mutual_pairs=3, mutual_episodes=1, mutual_horizon=200,
    )  # fmt: skip
    assert {k: getattr(cfg.camrl, k) for k in paper} == paper
    assert cfg.sac.hidden == (128, 64, 32, 16)  # the appendix's network
    assert not cfg.camrl.omega_through_adam  # SPEC section 6's decision
    assert run.parse_args([])[1].camrl == cfg.camrl  # and the defaults
    args, cfg = run.parse_args(["--preset", "paper", "--epochs", "3", "--seeds", "2"])
    assert cfg.epochs == 3 and args.seeds == 2


def test_every_config_field_is_a_flag_and_presets_set_defaults():
    _, cfg = run.parse_args(
        ["--sac.hidden", "256", "256", "--camrl.kappa", "0.1", "--camrl.a", "inf", "--no-overlap",
         "--camrl.zero-lambdas", "2", "3", "--sac.max-grad-norm", "10", "--distral.lr", "1e-3"]
    )  # fmt: skip
    assert cfg.sac.hidden == (256, 256) and cfg.camrl.kappa == 0.1 and cfg.camrl.a == float("inf")
    assert not cfg.overlap and cfg.camrl.zero_lambdas == (2, 3) and cfg.sac.max_grad_norm == 10.0
    assert cfg.distral.lr == 1e-3
    _, cfg = run.parse_args(["--preset", "transfer", "--net", "metaworld", "--camrl.kappa", "1"])
    assert (cfg.camrl.radius, cfg.camrl.kappa) == (1.0, 1.0)  # the preset's, then the flag
    assert cfg.sac.hidden == (400, 400, 400)


def test_to_args_rebuilds_the_config():
    from camrl_jax.cli import to_args
    from camrl_jax.config import TrainConfig, preset

    cfg = TrainConfig(tasks="mt3", epochs=7, overlap=False, progress=False, envs="sync")
    cfg = cfg.replace(camrl=preset("amrl", a=float("inf"), prior="mt10"))
    cfg = cfg.replace(sac=cfg.sac.__class__(hidden=(8,), lr=1e-3), init="independent")
    args = to_args(cfg)
    assert "--no-overlap" in args and "--camrl.zero-lambdas" in args
    assert run.parse_args(args)[1] == cfg
    assert to_args(TrainConfig()) == []


def test_help_lists_every_flag_with_its_default():
    proc = subprocess.run(
        [
            sys.executable,
            str(
                ROOT / "experiments" / "run.py",
            ),
            "--help",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "80"},
    )  # fmt: skip  (80 columns: one column of options, whose text wraps within it)
    assert proc.returncode == 0
    for flag in ("--sac.hidden", "--camrl.kappa", "--ac.n-steps", "--distral.inv-beta"):
        assert flag in proc.stdout
    after = proc.stdout.split("--sac.hidden", 1)[1].split("--sac.lr", 1)[0]
    assert "(default: 128 64 32 16)" in " ".join(after.split())
    text = " ".join(proc.stdout.replace("│", " ").split())
    for words in ("lambda4_0", "--epochs 10000 and --seeds 5", "seeds networks, sampling"):
        assert words in text  # --preset's choices, what paper sets; --seed's description


def test_resume_finds_the_newest_resumable_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("mt3-sac-seed0-20260101-000000", "mt3-sac-seed0-20260102-000000",
                 "mt3-sac-seed0-20260103-000000", "mt3-sac-seed1-20260104-000000",
                 "mt3-camrl-seed0-20260105-000000"):  # fmt: skip
        commit = tmp_path / "runs" / name / "checkpoints" / "1" / "commit_success.txt"
        commit.parent.mkdir(parents=True)
        if name != "mt3-sac-seed0-20260103-000000":  # the newest holds no checkpoint
            commit.write_text("")
    (tmp_path / "runs" / "mt3-sac-20260106-000000" / "seed0" / "checkpoints" / "2").mkdir(
        parents=True
    )
    (tmp_path / "runs" / "mt3-sac-20260105-000000" / "seed1" / "checkpoints" / "2").mkdir(
        parents=True
    )
    (tmp_path / "runs/mt3-sac-20260105-000000/seed1/checkpoints/2/commit_success.txt").write_text(
        ""
    )
    _, cfg = run.parse_args(["--tasks", "mt3", "--algo", "sac"])
    assert run.latest_run(cfg, seeds=1) == Path("runs/mt3-sac-seed0-20260102-000000")
    assert run.latest_run(cfg, seeds=2) == Path("runs/mt3-sac-20260105-000000")


def test_out_alone_takes_the_stored_configuration(tmp_path):
    """`--out <run>` of a run with a checkpoint: its config.json is the default; a flag given
    changes it (train() then names the mismatch, or accepts a resumable field like epochs)."""
    import json

    from camrl_jax.config import TrainConfig, preset
    from camrl_jax.config_diff import config_fields

    stored = TrainConfig(tasks="mt3", algo="sac", epochs=30, camrl=preset("a_inf"))
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints" / "3").mkdir(parents=True)
    (run_dir / "checkpoints" / "3" / "commit_success.txt").write_text("")
    config = json.loads(json.dumps(config_fields(stored)))  # flat; config.json nests it:
    nested = {}
    for key, value in config.items():
        *path, leaf = key.split(".")
        node = nested
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    del nested["sac"]["adam_eps"]  # a field added after the run was written keeps its default
    (run_dir / "config.json").write_text(json.dumps({"config": nested, "task_names": []}))
    _, cfg = run.parse_args(["--out", str(run_dir)])
    assert cfg == stored.replace(out=str(run_dir))
    assert cfg.camrl.a == float("inf")  # JSON's null
    assert run.parse_args(["--out", str(run_dir), "--epochs", "40"])[1].epochs == 40


def make_dry_run(*variables: str) -> subprocess.CompletedProcess:
    """`make -n experiment <variables>`: what make would run, nothing run (as from a shell: not
    as a sub-make of `make test`)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    return subprocess.run(
        ["make", "--no-print-directory", "-n", "experiment", *variables],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )


@pytest.mark.parametrize(
    ("variable", "words"),
    [
        ("EPOCH=3", ["unknown variable EPOCH", "EPOCHS"]),
        ("RESUME=maybe", ["invalid RESUME=maybe", "yes or no"]),
        ("OVERLAP=off", ["invalid OVERLAP=off"]),
    ],
)
def test_make_refuses_unknown_variables_and_bad_booleans(variable, words):
    result = make_dry_run(variable)
    assert result.returncode == 2 and "run.py" not in result.stdout
    for word in words:
        assert word in result.stderr


def test_make_maps_booleans_and_forwards_args():
    assert "--resume" in make_dry_run("RESUME=yes").stdout
    assert "--resume" not in make_dry_run("RESUME=no").stdout
    assert "--no-overlap" in make_dry_run("OVERLAP=false").stdout
    assert make_dry_run("ARGS=--prefill 7").stdout.rstrip().endswith("--prefill 7")
    # a variable not given passes no flag: `OUT=<run>` alone resumes with the stored settings
    assert make_dry_run("OUT=runs/x").stdout.split() == [
        ".venv/bin/python", "experiments/run.py", "--out", "runs/x"
    ]  # fmt: skip
    kappa = make_dry_run("KAPPA=0.5", "NET=metaworld", "OMEGA_THROUGH_ADAM=1").stdout
    assert "--camrl.kappa 0.5" in kappa and "--net metaworld" in kappa
    assert "--camrl.omega-through-adam" in kappa
    # DEMOS: make experiment's folder of demonstrations
    assert make_dry_run("DEMOS=runs/demos").stdout.rstrip().endswith("--demos runs/demos")


def test_a_missing_optional_dependency_is_one_line_with_exit_code_2(capsys, tmp_path):
    import importlib.util

    if importlib.util.find_spec("ale_py") is not None:
        pytest.skip("the Atari extra is installed here")
    code = run.main(["--tasks", "atari10", "--out", str(tmp_path / "r"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "atari10" in err[0] and "pip install -e '.[atari]'" in err[0]


@pytest.mark.parametrize(
    "target, variable, takes",
    [
        ("study", "ALGO=sac", "TASKS"),
        ("compare", "ALGO=sac", "ALGOS"),
        ("experiment", "ALGOS=x", "ALGO"),
    ],
)
def test_make_refuses_a_variable_its_target_does_not_take(target, variable, takes):
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    proc = subprocess.run(
        ["make", "--no-print-directory", "-n", target, variable, "PRESET=transfer"],
        cwd=ROOT, env=env, capture_output=True, text=True,
    )  # fmt: skip
    name = variable.split("=")[0]
    assert proc.returncode != 0 and proc.stdout == "", proc.stdout
    [line] = proc.stderr.strip().splitlines()
    assert f"make {target} does not take {name}" in line
    taken = line.split("it takes ")[1].split(" (")[0].split()
    assert takes in taken and name not in taken


def test_make_help_states_the_defaults_and_each_targets_variables():
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    shown = subprocess.run(["make", "--no-print-directory", "help"], cwd=ROOT, env=env,
                           capture_output=True, text=True).stdout  # fmt: skip
    assert "CKPT_EVERY=(0; checkpoint every n epochs" in shown and "DEVICES=(0;" in shown
    assert "study: ARGS ENVS EPOCHS" in shown
