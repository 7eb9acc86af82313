"""`camrl_jax.aggregate`: mean/SE over seeds against hand-computed values; every aggregate
across runs against rliable itself (point estimates exactly, CIs with a fixed seed) and against
hand-computed values."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import rliable.library as rly
import rliable.metrics as rl_metrics

from camrl_jax.aggregate import (
    AGGREGATES,
    compare_columns,
    interval_estimates,
    mean_curve,
    mean_se,
    paired_difference,
    performance_profiles,
    probability_of_improvement,
    summarize_over_tasks,
)

NAN = math.nan


def test_mean_se_against_hand_computed_values():
    mean, se = mean_se([1.0, 2.0, 3.0, 4.0])
    # deviations from 2.5: -1.5, -0.5, 0.5, 1.5 -> var (ddof=1) = 5 / 3; se = sqrt(5/3) / 2
    assert mean == 2.5
    assert se == pytest.approx(0.6454972, abs=1e-7)
    # [S=2, T=2]: column 0 = [10, 14] -> 12, std sqrt(8) / sqrt(2) = 2; column 1 = [1, 1] -> 0
    mean, se = mean_se([[10.0, 1.0], [14.0, 1.0]])
    np.testing.assert_allclose(mean, [12.0, 1.0])
    np.testing.assert_allclose(se, [2.0, 0.0])


def test_mean_se_with_one_seed_has_zero_error():
    mean, se = mean_se([[3.0, -1.0]])
    np.testing.assert_array_equal(mean, [3.0, -1.0])
    np.testing.assert_array_equal(se, [0.0, 0.0])


def test_mean_se_leaves_out_missing_seeds():
    values = [[1.0, NAN, NAN], [3.0, 4.0, NAN], [5.0, NAN, NAN]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "mean of empty slice" warnings
        mean, se = mean_se(values)
    # column 0: [1, 3, 5] -> 3, std 2, se 2 / sqrt(3); column 1: one seed -> se 0; column 2: none
    np.testing.assert_allclose(mean[:2], [3.0, 4.0])
    np.testing.assert_allclose(se[:2], [2 / math.sqrt(3), 0.0])
    assert np.isnan(mean[2]) and np.isnan(se[2])


def test_mean_se_refuses_no_seeds():
    with pytest.raises(ValueError, match=r"at least one seed; got shape \(0, 3\)"):
        mean_se(np.zeros((0, 3)))


def test_summarize_over_tasks():
    # per-seed means over T=2 tasks: [0.5, 1.0, 0.0, 0.5, NaN] (the last seed misses a task)
    success = [[1.0, 0.0], [1.0, 1.0], [0.0, 0.0], [0.0, 1.0], [1.0, NAN]]
    mean, se = summarize_over_tasks(success)
    # seeds with a mean: [0.5, 1, 0, 0.5] -> mean 0.5, var (ddof=1) = (0 + .25 + .25 + 0) / 3
    assert mean == pytest.approx(0.5)
    assert se == pytest.approx(math.sqrt(0.5 / 3) / 2)


def scores_5x10():
    """The issue's example: 5 seeds x 10 tasks of uniform scores."""
    return np.random.default_rng(0).uniform(size=(5, 10))


def test_point_estimates_are_rliables_exactly():
    x = scores_5x10()
    est = interval_estimates({"a": x}, reps=200)["a"]
    assert list(est) == ["IQM", "mean", "median", "optimality gap"]
    assert est["IQM"].point == rl_metrics.aggregate_iqm(x)  # 0.5455, the mean is 0.5268
    assert est["mean"].point == rl_metrics.aggregate_mean(x)
    assert est["median"].point == rl_metrics.aggregate_median(x)
    assert est["optimality gap"].point == rl_metrics.aggregate_optimality_gap(x)
    assert est["IQM"].point == pytest.approx(0.54546, abs=1e-5)


def test_confidence_intervals_are_rliables_with_a_fixed_seed():
    x = scores_5x10()
    ours = interval_estimates({"a": x}, reps=300, seed=7)["a"]
    np.random.seed(7)  # rliable resamples from numpy's global generator
    func = lambda s: np.array([f(s) for f in AGGREGATES.values()])
    _, theirs = rly.get_interval_estimates({"a": x}, func, reps=300)
    for k, name in enumerate(ours):
        assert (ours[name].low, ours[name].high) == (theirs["a"][0, k], theirs["a"][1, k])
        assert ours[name].low <= ours[name].point <= ours[name].high
    again = interval_estimates({"a": x}, reps=300, seed=7)["a"]
    assert again == ours  # reproducible
    assert interval_estimates({"a": x}, reps=300, seed=8)["a"] != ours


def test_the_global_numpy_generator_is_left_as_it_was():
    np.random.seed(123)
    expected = np.random.random()
    np.random.seed(123)
    interval_estimates({"a": scores_5x10()}, reps=50)
    assert np.random.random() == expected


def test_aggregates_against_hand_computed_values():
    # 2 runs x 4 tasks; sorted: 0, 0, .2, .4, .6, .8, 1.5, 2 -> IQM drops 2 each end: .5
    x = np.array([[0.0, 0.2, 0.6, 1.5], [0.0, 0.4, 0.8, 2.0]])
    est = interval_estimates({"a": x}, reps=50)["a"]
    assert est["IQM"].point == pytest.approx(0.5)
    assert est["mean"].point == pytest.approx(5.5 / 8)
    # task means: 0, .3, .7, 1.75 -> median (.3 + .7) / 2
    assert est["median"].point == pytest.approx(0.5)
    # clipped at 1: 0, .2, .6, 1, 0, .4, .8, 1 -> mean .5 -> gap .5
    assert est["optimality gap"].point == pytest.approx(0.5)
    assert list(interval_estimates({"a": x}, gap=False, reps=50)["a"]) == ["IQM", "mean", "median"]


def test_probability_of_improvement_against_hand_computed_values():
    # task 0: x runs (1, 2) vs y runs (0, 3): 1>0, 2>0 win, 1<3, 2<3 lose -> 2/4
    # task 1: x (5, 5) vs y (5, 4): 5=5 ties count 1/2 twice, 5>4 twice -> (1 + 2) / 4
    x = np.array([[1.0, 5.0], [2.0, 5.0]])
    y = np.array([[0.0, 5.0], [3.0, 4.0]])
    p = probability_of_improvement({"x": x, "y": y}, "y", reps=100)
    assert set(p) == {"x"}
    assert p["x"].point == pytest.approx((0.5 + 0.75) / 2)
    assert p["x"].point == rl_metrics.probability_of_improvement(x, y)
    with pytest.raises(ValueError, match="baseline 'z' is not among x, y"):
        probability_of_improvement({"x": x, "y": y}, "z")


def test_paired_difference_against_hand_computed_values():
    # per-seed task means: x [.5, 1, 0], y [0, .5, 0] -> differences [.5, .5, 0], mean 1/3.
    # A resample of three differences averages to 0 with probability 1/27 > 2.5% and to .5
    # with probability 8/27: the 95% percentile interval is exactly [0, .5].
    x = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    y = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    d = paired_difference(x, y, reps=2000)
    assert d.point == pytest.approx(1 / 3)
    assert (d.low, d.high) == (0.0, 0.5)
    with pytest.raises(ValueError, match="same"):
        paired_difference(x, y[:2])


def test_score_matrices_must_be_complete():
    with pytest.raises(ValueError, match="'b' hold NaN"):
        interval_estimates({"a": np.ones((2, 2)), "b": np.array([[1.0, NAN], [1.0, 1.0]])})
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        interval_estimates({"a": np.ones(3)})


def test_performance_profiles_against_hand_computed_values():
    x = np.array([[0.2, 0.8], [0.5, 1.0]])
    profile = performance_profiles({"a": x}, [0.0, 0.5, 0.9], reps=100)["a"]
    # fraction of the 4 scores above each threshold
    assert [e.point for e in profile] == [1.0, 0.5, 0.25]
    assert all(e.low <= e.point <= e.high for e in profile)


def test_mean_curve_is_the_mean_over_seeds_with_a_band():
    mean, low, high = mean_curve([[1.0, 2.0], [3.0, 4.0]], reps=200)
    np.testing.assert_allclose(mean, [2.0, 3.0])
    assert ((low >= [1.0, 2.0]) & (low <= mean) & (high >= mean) & (high <= [3.0, 4.0])).all()
    one = mean_curve([[1.0, 2.0]], reps=50)
    np.testing.assert_array_equal(one[1], one[2])  # one seed: no width


def test_compare_columns_pairs_the_seeds_both_columns_have():
    rng = np.random.default_rng(1)
    a = {"success": rng.uniform(size=(3, 4)), "return": rng.normal(size=(3, 4))}
    b = {"success": rng.uniform(size=(2, 4)), "return": rng.normal(size=(2, 4))}
    c = compare_columns({"a": a, "b": b}, {"a": [0, 1, 2], "b": [2, 1]}, "success", "b", reps=100)
    assert c.paired_seeds == {"a": [1, 2]}
    # seed 1 is row 1 of a and row 1 of b; seed 2 row 2 of a and row 0 of b
    expected = np.mean([a["return"][1].mean() - b["return"][1].mean(),
                        a["return"][2].mean() - b["return"][0].mean()])  # fmt: skip
    assert c.paired["a"]["return"].point == pytest.approx(expected)
    assert set(c.paired["a"]) == {"success", "return"} and "b" not in c.paired
    assert set(c.estimates["a"]) == {"IQM", "mean", "median", "optimality gap"}
    returns = compare_columns({"a": a, "b": b}, {"a": [0, 1, 2], "b": [2, 1]}, "return", reps=50)
    assert "optimality gap" not in returns.estimates["a"] and returns.paired == {}


def test_each_columns_interval_depends_on_its_own_scores_and_the_seed_only():
    # one bootstrap stream shared over the columns gave two identical matrices different CIs
    x, other = scores_5x10(), np.random.default_rng(3).uniform(size=(4, 10))
    both = interval_estimates({"a": x, "b": x.copy()}, reps=200, seed=5)
    assert both["a"] == both["b"]
    alone = interval_estimates({"a": x}, reps=200, seed=5)["a"]
    assert interval_estimates({"z": other, "a": x}, reps=200, seed=5)["a"] == alone
    profiles = performance_profiles({"z": other, "a": x}, [0.25, 0.5], reps=100, seed=5)
    assert profiles["a"] == performance_profiles({"a": x}, [0.25, 0.5], reps=100, seed=5)["a"]
    y = np.random.default_rng(4).uniform(size=(5, 10))
    p = probability_of_improvement({"a": x, "b": x.copy(), "y": y}, "y", reps=100, seed=5)
    assert p["a"] == p["b"]
