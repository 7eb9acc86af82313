"""`experiments/figures.py`: every PNG is drawn from the records, and the arrays each figure
function returns are the recorded numbers (run directories written by hand, no training)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import camrl_figures  # noqa: E402
import figures  # noqa: E402
import plots  # noqa: E402

from camrl_jax import soft_rank  # noqa: E402
from camrl_jax.camrl.ranking import hard_rank  # noqa: E402
from camrl_jax.envs.registry import TASK_SETS  # noqa: E402

NAMES = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3")
CURRICULUM = (3, 5, 6)  # epochs in curriculum mode; warm-up is 2 epochs
STEPS, PREFILL = 4, 2  # env steps per task per epoch, and before the first
PNG = b"\x89PNG\r\n\x1a\n"


def _nullable(x: np.ndarray) -> list:
    return [[None if np.isnan(v) else float(v) for v in row] for row in np.atleast_2d(x)]


def camrl_record(rng, epoch: int, num: int, evaluate: bool) -> dict:
    """One epoch record in the trainer's format (`to_jsonable`: NaN -> null)."""
    train_return = rng.normal(-10, 3, num)
    train_return[rng.random(num) < 0.25] = np.nan  # no finished episode
    perf = rng.normal(-20, 5, (num, num))
    perf[rng.random((num, num)) < 0.4] = np.nan
    np.fill_diagonal(perf, np.nan)
    transfer = np.eye(num) + rng.uniform(0, 0.05 / num, (num, num)) * (1 - np.eye(num))
    terms = [float(np.exp(-epoch / 1000)), float(rng.uniform(0.9, 1.1)), float(rng.random())]
    record = {
        "epoch": epoch,
        "i_mul": sum(terms) / 3,
        "i_mul_terms": terms,
        "mode": "curriculum" if epoch in CURRICULUM else "parallel",
        "train_return": _nullable(train_return)[0],
        "actor_loss": rng.normal(size=num).tolist(),
        "mutual_pairs": [[0, 1], [2, 3], [1, 3]],
        "mutual_eval_steps": 36,
        "performance": _nullable(perf),
        "transfer": transfer.tolist(),
        "env_steps": PREFILL + STEPS * (epoch + 1),  # as the trainer counts: prefill included
    }
    if epoch in CURRICULUM:
        order = rng.permutation(num).tolist()
        record["order"] = order
        record["positions"] = [
            {
                "task": t,
                "candidates": rng.normal(size=num).tolist(),
                "terms": rng.normal(size=6).tolist(),
                "lambdas": rng.uniform(size=6).tolist(),
                "gaps": [*rng.uniform(1e-3, 1.0, 4).tolist(), 0.0],  # a zero gap on log scale
                "values": rng.normal(-10, 2, 5).tolist(),
                "final_value": float(rng.normal(-10, 2)),
                "metrics": {"actor_loss": -1.0},
            }
            for t in order
        ]
    if evaluate:
        record["eval_return"] = rng.normal(-10, 3, num).tolist()
        record["eval_success"] = [0.04 * (t % 2) for t in range(num)]  # at most 4%
    return record


def write_run(
    path: Path,
    seed: int,
    algo: str = "camrl",
    epochs: int = 8,
    names=NAMES,
    diagnostics=False,
    tasks="mt10",
) -> Path:
    """A run directory with `config.json` and `metrics.jsonl`; evaluation every 2nd epoch;
    with `diagnostics`, the actors' squared norms every epoch."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    settings = {"tasks": tasks, "algo": algo, "seed": seed, "epochs": epochs}
    settings |= {"steps_per_epoch": STEPS, "prefill": PREFILL, "camrl": {"warmup_epochs": 2}}
    config = {"config": settings}
    (path / "config.json").write_text(json.dumps({**config, "task_names": list(names)}))
    lines = []
    for epoch in range(epochs):
        record = camrl_record(rng, epoch, len(names), evaluate=epoch % 2 == 1)
        if algo == "sac":
            keep = (
                "epoch",
                "train_return",
                "actor_loss",
                "env_steps",
                "eval_return",
                "eval_success",
            )
            record = {k: v for k, v in record.items() if k in keep} | {"mode": "parallel"}
        if diagnostics:
            record["actor_sq_norm"] = rng.uniform(1, 2, len(names)).tolist()
        lines.append(json.dumps(record))
    (path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return path


def records(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def as_float(x) -> np.ndarray:
    return np.array(x, dtype=float)


@pytest.fixture
def seeds(tmp_path):
    return [write_run(tmp_path / f"seed{s}", s) for s in range(3)]


@pytest.fixture
def undrawn(monkeypatch):
    """The figure functions build their figures and return their arrays, but draw no PNG
    (drawing is most of a figure's time; the tests of `main` and `make_figures` draw every one)."""

    def close(fig, out, **options):
        camrl_figures.plt.close(fig)
        return Path(out)

    monkeypatch.setattr(figures, "save", close)
    monkeypatch.setattr(camrl_figures, "save", close)


@pytest.fixture
def drawn(monkeypatch):
    """As `undrawn`, keeping each figure built: `{file name without .png: Figure}`."""
    kept = {}

    def keep(fig, out, **options):
        kept[Path(out).stem] = fig
        camrl_figures.plt.close(fig)
        return Path(out)

    monkeypatch.setattr(figures, "save", keep)
    monkeypatch.setattr(camrl_figures, "save", keep)
    return kept


def suptitle(fig) -> str:
    return fig.get_suptitle()


def test_several_seeds_are_drawn_into_a_directory_of_their_own(seeds, tmp_path, capsys):
    """`main` draws every PNG of `make_figures` from the records of the first two seeds."""
    assert figures.main([str(s) for s in seeds[:2]]) == 0
    (group,) = [p for p in tmp_path.iterdir() if p.name.startswith("figures-2-runs-")]
    assert group == figures.group_figure_dir(seeds[:2])
    paths = dict(line.split(": ", 1) for line in capsys.readouterr().out.splitlines())
    assert set(paths) == {"curves", "rewards", "success", "transfer_rank", "i_mul", "frank_wolfe"}
    for name, path in paths.items():
        assert Path(path) == group / f"{name}.png" and Path(path).read_bytes()[:8] == PNG
    assert (group / "runs.txt").read_text().split() == [str(s) for s in seeds[:2]]
    assert not any((s / "figures").exists() for s in seeds)  # no run's own figures touched
    assert figures.group_figure_dir(seeds[1:]) != group  # another set of runs, another folder


def test_reward_curves_are_mean_and_standard_error_over_seeds(seeds, tmp_path, undrawn):
    curves = figures.reward_curves(seeds, tmp_path / "r.png")
    runs = [records(s) for s in seeds]
    evals = as_float([[r["eval_return"] for r in rs if "eval_return" in r] for rs in runs])
    np.testing.assert_array_equal(curves["eval_return"]["epochs"], [1, 3, 5, 7])
    np.testing.assert_allclose(curves["eval_return"]["mean"], evals.mean(axis=0))
    se = evals.std(axis=0, ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(curves["eval_return"]["se"], se)
    # training returns with nulls: each entry over the seeds that recorded it
    train = as_float([[r["train_return"] for r in rs] for rs in runs])  # [S, E, T], NaN = null
    assert np.isnan(train).any()
    for e, t in np.ndindex(train.shape[1:]):
        v = train[:, e, t][~np.isnan(train[:, e, t])]
        mean, se = curves["train_return"]["mean"][e, t], curves["train_return"]["se"][e, t]
        if len(v) == 0:
            assert np.isnan(mean)
            continue
        np.testing.assert_allclose(mean, v.mean())
        np.testing.assert_allclose(se, v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0)
    steps = figures.reward_curves(seeds, tmp_path / "s.png", x="env_steps")
    np.testing.assert_array_equal(steps["eval_return"]["x"], [10, 18, 26, 34])


def test_reward_curves_refuse_runs_of_different_tasks(tmp_path):
    a = write_run(tmp_path / "a", 0)
    b = write_run(tmp_path / "b", 1, names=("x", "y", "z", "w"))
    with pytest.raises(ValueError, match="tasks"):
        figures.reward_curves([a, b], tmp_path / "r.png")


def test_transfer_rank_is_b_minus_i_beside_column_ranks(seeds, tmp_path, undrawn):
    result = figures.transfer_rank(seeds[0], tmp_path / "b.png")
    last = records(seeds[0])[-1]
    assert result["epoch"] == last["epoch"] == 7
    np.testing.assert_allclose(result["b_minus_i"], as_float(last["transfer"]) - np.eye(4))
    perf = as_float(last["performance"])
    assert np.isnan(perf).any()
    np.testing.assert_array_equal(np.isnan(result["pr"]), np.isnan(perf))
    for t in range(4):  # ascending within each column (1 = worst) == exact rank of -p
        expected = np.asarray(hard_rank(-perf[:, t]))
        measured = ~np.isnan(perf[:, t])
        np.testing.assert_allclose(result["pr"][measured, t], expected[measured])
    chosen = figures.transfer_rank(seeds[0], tmp_path / "b3.png", epoch=3)
    np.testing.assert_allclose(
        chosen["b_minus_i"], as_float(records(seeds[0])[3]["transfer"]) - np.eye(4)
    )
    with pytest.raises(ValueError, match="epoch 99"):
        figures.transfer_rank(seeds[0], tmp_path / "b.png", epoch=99)


def test_performance_rank_shares_ties():
    p = np.array([[np.nan, 1.0], [2.0, 1.0], [3.0, np.nan]])
    np.testing.assert_array_equal(
        figures.performance_rank(p), [[np.nan, 1.5], [1, 1.5], [2, np.nan]]
    )


def test_i_mul_curves_are_the_recorded_terms_and_modes(seeds, tmp_path, undrawn):
    result = figures.i_mul_curves(seeds[0], tmp_path / "i.png")
    recs = records(seeds[0])
    np.testing.assert_array_equal(result["epochs"], range(8))
    np.testing.assert_allclose(result["i_mul"], [r["i_mul"] for r in recs])
    np.testing.assert_allclose(result["terms"], [r["i_mul_terms"] for r in recs])
    np.testing.assert_array_equal(np.flatnonzero(result["curriculum"]), CURRICULUM)
    assert camrl_figures._spans(np.arange(8), result["curriculum"]) == [(2.5, 1.0), (4.5, 2.0)]


def test_frank_wolfe_arrays_are_recorded_positions(seeds, tmp_path, undrawn):
    result = figures.frank_wolfe_convergence(seeds[0], tmp_path / "fw.png")
    found = [
        (r["epoch"], i, p) for r in records(seeds[0]) for i, p in enumerate(r.get("positions", []))
    ]
    assert len(found) == 12 and len(result["epochs"]) == 8
    assert (result["epochs"][0], result["positions"][0]) == (3, 0)  # first and last included
    assert (result["epochs"][-1], result["positions"][-1]) == (6, 3)
    lookup = {(e, i): p for e, i, p in found}
    for k, (e, i) in enumerate(zip(result["epochs"], result["positions"])):
        position = lookup[(int(e), int(i))]
        assert result["tasks"][k] == position["task"]
        np.testing.assert_allclose(result["gaps"][k], position["gaps"])
        np.testing.assert_allclose(result["values"][k], position["values"])
    few = figures.frank_wolfe_convergence(seeds[0], tmp_path / "fw3.png", max_positions=3)
    assert len(few["epochs"]) == 3


def test_frank_wolfe_progress_counts_every_position_of_every_seed(seeds, tmp_path):
    """Warm start `values[0]` against the returned row's `final_value`, position by position;
    `make_figures` writes the same numbers to `frank_wolfe_progress.json`."""
    found = [p for s in seeds[:2] for r in records(s) for p in r.get("positions", [])]
    start = [p["values"][0] for p in found]
    end = [p["final_value"] for p in found]
    best = [min([*p["values"], p["final_value"]]) for p in found]
    result = camrl_figures.frank_wolfe_progress(seeds[:2])
    assert result["positions"] == len(found) == 24 and result["without_final_value"] == 0
    assert result["ends_above_start"] == sum(e > s for s, e in zip(start, end))
    assert result["best_is_start"] == sum(b >= s for s, b in zip(start, best))
    assert result["first_step_up"] == sum(p["values"][1] > p["values"][0] for p in found)
    np.testing.assert_allclose(result["median_end_minus_start"], np.median(np.subtract(end, start)))
    figures.make_figures(seeds[:2], tmp_path / "figs")
    assert json.loads((tmp_path / "figs" / "frank_wolfe_progress.json").read_text()) == result
    lines = (seeds[0] / "metrics.jsonl").read_text().splitlines()  # recorded before the key
    older = [json.loads(x) for x in lines]
    for r in older:
        for p in r.get("positions", []):
            del p["final_value"]
    (seeds[0] / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in older))
    result = camrl_figures.frank_wolfe_progress(seeds[:1])
    assert (result["positions"], result["without_final_value"]) == (0, 12)
    assert result["ends_above_start_fraction"] is None


def test_sac_run_skips_the_camrl_figures(tmp_path, capsys):
    run = write_run(tmp_path / "sac", 0, algo="sac")
    paths = figures.make_figures([run], tmp_path / "figs")
    assert set(paths) == {"curves", "rewards", "success"}
    assert "sac run has no CAMRL records" in capsys.readouterr().out
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == ["curves.png", "rewards.png", "success.png"]


def test_soft_rank_curves_come_from_soft_rank(tmp_path, undrawn):
    result = figures.soft_rank_curves(tmp_path / "sr.png", ds=(1.0, 200.0), num=21)
    assert result["soft"].shape == (2, 21)
    for k in (0, 7, 20):
        vector = np.array([result["x"][k], *result["others"]], np.float32)
        for j, d in enumerate(result["ds"]):
            np.testing.assert_allclose(result["soft"][j, k], soft_rank(vector, d)[0], rtol=1e-6)
        assert result["hard"][k] == hard_rank(vector)[0]
    assert result["soft"][1, 0] == pytest.approx(5.0, abs=0.01)  # below every other entry


def test_cli_writes_to_the_first_run_by_default(tmp_path, capsys):
    run = write_run(tmp_path / "run", 0, epochs=2)  # warm-up only: no curriculum epoch
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"epoch": 2, "mo')  # a record cut off mid-write is dropped
    figures.main([str(run)])
    out = capsys.readouterr().out
    assert "no curriculum epoch" in out
    names = sorted(p.name for p in (run / "figures").iterdir())
    assert names == ["curves.png", "i_mul.png", "rewards.png", "success.png", "transfer_rank.png"]
    with pytest.raises(SystemExit):
        figures.main([str(tmp_path / "missing")])


def test_summary_curves_are_task_means_with_a_band_over_seeds(seeds, tmp_path, undrawn):
    curves = figures.summary_curves(seeds, tmp_path / "c.png")
    assert set(curves) == {"eval_success", "eval_return", "train_return"}
    runs = [records(s) for s in seeds]
    evals = as_float([[r["eval_return"] for r in rs if "eval_return" in r] for rs in runs])
    c = curves["eval_return"]
    np.testing.assert_array_equal(c["epochs"], [1, 3, 5, 7])
    np.testing.assert_allclose(c["mean"], evals.mean(axis=2).mean(axis=0))  # tasks, then seeds
    per_seed = evals.mean(axis=2)
    assert (c["low"] >= per_seed.min(axis=0) - 1e-9).all() and (c["low"] <= c["mean"]).all()
    assert (c["high"] <= per_seed.max(axis=0) + 1e-9).all() and (c["high"] >= c["mean"]).all()
    # training returns with nulls: each point's task mean over the tasks that have a value
    train = as_float([[r["train_return"] for r in rs] for rs in runs])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        per_seed = np.nanmean(train, axis=2)
    ok = np.isfinite(per_seed).all(axis=0)
    np.testing.assert_allclose(curves["train_return"]["mean"], per_seed[:, ok].mean(axis=0))


def test_runs_of_other_settings_are_refused_with_one_line(tmp_path, capsys):
    sac = write_run(tmp_path / "sac", 0, algo="sac")
    mtsac = write_run(tmp_path / "mtsac", 0, algo="mtsac")
    assert figures.main([str(sac), str(mtsac)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    assert "differ in algo: 'sac' against 'mtsac'" in err
    assert not (sac / "figures").exists() and not (mtsac / "figures").exists()
    with pytest.raises(figures.FigureError, match="algo"):
        figures.make_figures([sac, mtsac], tmp_path / "figs")


def test_comparison_figures(tmp_path):
    dirs = {
        "camrl": [write_run(tmp_path / "camrl" / f"seed{s}", s) for s in range(2)],
        "sac": [write_run(tmp_path / "sac" / f"seed{s}", s + 5, algo="sac") for s in range(2)],
    }
    paths = figures.comparison_figures(dirs, tmp_path / "figs", reps=50, band_reps=50)
    assert set(paths) == {"comparison_curves", "interval_estimates", "performance_profile"}
    for path in paths.values():
        assert path.parent == tmp_path / "figs" and path.read_bytes()[:8] == PNG


def test_comparison_figures_of_a_suite_scored_by_its_return(tmp_path):
    """Ravens' aggregates score the return (`registry.score_metric`): the interval estimates
    and profiles are drawn from the runs' returns."""
    ravens = TASK_SETS["ravens10"].tasks[:4]
    dirs = {
        algo: [
            write_run(tmp_path / algo / f"seed{s}", s, "sac", names=ravens, tasks=",".join(ravens))
            for s in range(2)
        ]
        for algo in ("sac", "mtsac")
    }
    paths = figures.comparison_figures(dirs, tmp_path / "figs", reps=20, band_reps=20)
    assert paths["interval_estimates"].read_bytes()[:8] == PNG
    runs = [plots.load_run(d) for d in dirs["sac"]]
    assert "(+ 2 prefill)" in plots.budget(runs)
    runs[0].config["config"]["demos"] = "runs/demos"  # an imitation phase instead
    assert "x 4 env steps per task (after imitation)" in plots.budget(runs)


def test_soft_rank_is_the_paper_figure_command(tmp_path, capsys):
    assert figures.main(["--soft-rank", "--out", str(tmp_path / "paper")]) == 0
    assert (tmp_path / "paper" / "soft_rank.png").read_bytes()[:8] == PNG


# --- issue 26: what each figure says it shows ----------------------------------------------
BUDGET = "mt10, 8 epochs x 4 env steps per task (+ 2 prefill)"


def test_a_seed_groups_camrl_figures_draw_every_seed_or_name_the_one(seeds, tmp_path, drawn):
    """I_mul: the mean over seeds and each seed faint; B - I / PR and Frank-Wolfe (one seed's
    matrices and positions) say which seed they show."""
    figures.make_figures(seeds, tmp_path / "figs")
    (ax,) = drawn["i_mul"].axes
    faint = [line for line in ax.lines if line.get_alpha() == 0.3]
    assert len(faint) == 3 * 4 and len(ax.lines) == 3 * 4 + 4 + 1  # + the means, the warm-up
    mean = np.mean([[r["i_mul"] for r in records(s)] for s in seeds], axis=0)
    np.testing.assert_allclose(ax.lines[-1].get_ydata(), mean)
    for name in ("transfer_rank", "frank_wolfe"):
        assert "seed 0 only (1 of 3 seeds)" in suptitle(drawn[name])
    assert "mean of 3 seeds" in suptitle(drawn["i_mul"])
    drawn.clear()
    figures.make_figures(seeds[:1], tmp_path / "one")
    assert len(drawn["i_mul"].axes[0].lines) == 4 + 1
    for name in ("transfer_rank", "frank_wolfe", "i_mul"):
        assert "seed 0" in suptitle(drawn[name]) and "of 3" not in suptitle(drawn[name])


def test_success_rate_axes_are_zero_to_one_and_return_axes_free(seeds, tmp_path, drawn):
    figures.make_figures(seeds[:1], tmp_path / "figs")  # success rates reach 0.04 at most
    panels = [ax for ax in drawn["success"].axes if ax.get_visible()]
    assert len(panels) == len(NAMES)

    def whole_range(ax) -> bool:
        low, high = ax.get_ylim()
        return -0.05 <= low <= 0 and 1 <= high <= 1.05

    for ax in panels:
        assert whole_range(ax)
        assert max(max(line.get_ydata()) for line in ax.lines) <= 0.04
    assert whole_range(drawn["curves"].axes[0])  # the task-mean evaluation success
    assert not any(whole_range(ax) for ax in drawn["rewards"].axes)


def test_a_columns_figures_are_titled_with_its_name(tmp_path, drawn):
    runs = [write_run(tmp_path / f"seed{s}", s, diagnostics=True) for s in range(2)]
    paths = figures.make_figures(runs, tmp_path / "figs", name="camrl-transfer")
    assert set(drawn) == set(paths) and "diagnostics" in drawn
    for fig in drawn.values():
        assert suptitle(fig).startswith("camrl-transfer")
    drawn.clear()
    figures.make_figures(runs, tmp_path / "default")
    assert suptitle(drawn["diagnostics"]).startswith("camrl: network diagnostics")


def test_one_seed_draws_no_band_and_promises_none(seeds, tmp_path, drawn):
    figures.make_figures(seeds[:1], tmp_path / "one")
    for name in ("curves", "rewards", "success"):
        fig = drawn[name]
        assert all(len(ax.collections) == 0 for ax in fig.axes), name  # no band
        assert "no band" in suptitle(fig) and "standard error" not in suptitle(fig)
        assert "bootstrap" not in suptitle(fig)
        labels = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
        assert not any("SE" in label or "mean" in label for label in labels)
    drawn.clear()
    figures.make_figures(seeds, tmp_path / "three")
    for name in ("curves", "rewards", "success"):
        assert any(len(ax.collections) for ax in drawn[name].axes)
        assert "no band" not in suptitle(drawn[name])


def test_every_figure_states_budget_and_seeds_and_counts_epochs_from_one(seeds, tmp_path, drawn):
    figures.make_figures(seeds, tmp_path / "figs")
    assert set(drawn) == {"curves", "rewards", "success", "transfer_rank", "i_mul", "frank_wolfe"}
    for fig in drawn.values():
        assert suptitle(fig).splitlines()[-1] == f"{BUDGET}, 3 seeds (0, 1, 2)"
    ax = drawn["curves"].axes[1]  # evaluation return, recorded after epochs 1, 3, 5, 7 (0-based)
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), [2, 4, 6, 8])
    assert ax.get_xlabel() == "epoch"
    np.testing.assert_array_equal(drawn["i_mul"].axes[0].lines[-1].get_xdata(), range(1, 9))
    assert "epoch 8," in suptitle(drawn["transfer_rank"])  # the last of 8 epochs
    assert drawn["frank_wolfe"].axes[0].get_title().startswith("epoch 4,")  # record epoch 3
    drawn.clear()
    figures.make_figures(seeds[:1], tmp_path / "steps", x="env_steps")
    ax = drawn["rewards"].axes[0]
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), [10, 18, 26, 34])  # prefill 2 + 4 e
    assert drawn["curves"].axes[0].get_xlabel() == "env steps per task, prefill included"
    assert suptitle(drawn["curves"]).splitlines()[-1] == f"{BUDGET}, 1 seed (0)"
    drawn.clear()
    dirs = {"a": seeds[:2], "b": seeds[2:]}
    figures.comparison_figures(dirs, tmp_path / "cmp", reps=20, band_reps=20)
    assert set(drawn) == {"comparison_curves", "interval_estimates", "performance_profile"}
    for fig in drawn.values():
        assert suptitle(fig).splitlines()[-1] == f"{BUDGET}, 1-2 seeds per column"
    assert "none for a column of one seed" in suptitle(drawn["comparison_curves"])
