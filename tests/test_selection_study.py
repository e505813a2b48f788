"""scripts/selection_study.py: its criteria against hand computations, and one small study end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from scripts.selection_study import criterion_score, main, pick

MSE = np.array([0.2, 0.4, 1.0, 3.0, 0.6])
GAS = ["very_unstable", "very_unstable", "neutral", "neutral", "very_stable"]
GREEDY = {"very_unstable": 0.25, "neutral": 2.5, "very_stable": 0.5}


def test_criteria_by_hand():
    # per type: very_unstable 0.3, neutral 2.0, very_stable 0.6
    assert criterion_score("mse", MSE, GAS, GREEDY) == pytest.approx(5.2 / 5)
    assert criterion_score("type-mean", MSE, GAS, GREEDY) == pytest.approx(2.9 / 3)
    assert criterion_score("geomean", MSE, GAS, GREEDY) == pytest.approx((0.3 * 2.0 * 0.6) ** (1 / 3))
    # ratios 1.2, 0.8, 1.2
    assert criterion_score("worst-ratio", MSE, GAS, GREEDY) == pytest.approx(1.2)
    with pytest.raises(ValueError):
        criterion_score("median", MSE, GAS, GREEDY)


def test_geomean_is_the_geometric_mean_of_ratios_to_greedy_times_a_constant():
    # so it ranks snapshots as the geometric mean of MSE / greedy's does, with no greedy run
    types = list(GREEDY)
    const = math.exp(np.mean(np.log(list(GREEDY.values()))))
    for x in np.random.default_rng(5).uniform(0.1, 2.0, (3, len(types))):
        ratio_gm = math.exp(np.mean([math.log(v / GREEDY[t]) for v, t in zip(x, types)]))
        assert criterion_score("geomean", x, types, GREEDY) == pytest.approx(ratio_gm * const)


def test_pick_takes_the_earliest_of_equal_scores():
    assert pick({600: 0.5, 200: 0.7, 400: 0.5, 800: 0.9}) == 400
    assert pick({200: 1.0}) == 200


def test_a_small_study_end_to_end(tmp_path, snapshot_run):
    run = snapshot_run
    out = tmp_path / "study"
    report = tmp_path / "R.md"
    args = [str(run), "--out", str(out), "--validate-episodes", "8", "--trainer-episodes", "6",
            "--test-episodes", "3", "--workers", "1", "--report", str(report)]
    assert main(args) == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["validation"]) == 3  # two snapshots and greedy
    text = report.read_text()
    assert "## Which snapshot should the all-types policy keep?" in text
    # the study's 'mse' on the trainer's six episodes is the trainer's own validation row
    assert "differs from the trainer's validation.csv by at most 0.0e+00" in text
    assert "geomean@6 differs from the trainer's mse_geomean by at most 0.0e+00" in text
    # a re-render from the cache evaluates nothing
    assert main(args + ["--no-eval"]) == 0
    with pytest.raises(SystemExit, match="not cached"):
        main([str(run), "--out", str(tmp_path / "empty"), "--no-eval"])
