"""scripts/seed_selection.py: the best-of-K bookkeeping by hand, bad input, and a small run end to end."""

from __future__ import annotations

import json

import pytest

from scripts.seed_selection import main, parse_models, spread, subsets_kept


def test_best_of_k_over_every_subset_by_hand():
    scores = {"a": 0.5, "b": 0.3, "c": 0.5, "d": 0.9}
    assert subsets_kept(scores, 1) == ["a", "b", "c", "d"]
    # ab ac ad bc bd cd: b, a (tie: the earlier), a, b, b, c
    assert subsets_kept(scores, 2) == ["b", "a", "a", "b", "b", "c"]
    assert subsets_kept(scores, 4) == ["b"]


def test_spread_is_the_worst_over_the_best_ratio_to_greedy():
    assert spread([2.0, 3.0, 0.5], [1.0, 2.0, 0.5]) == pytest.approx(2.0 / 1.0)
    assert spread([0.9, 1.8], [1.0, 2.0]) == pytest.approx(1.0)


def test_bad_model_lists_exit_with_one_line(tmp_path):
    f = tmp_path / "m.pt"
    f.write_bytes(b"x")
    for items, msg in ((["m.pt"], "LABEL=MODEL.pt"), ([f"a={f}", f"a={f}"], "twice"),
                       ([f"a={tmp_path / 'none.pt'}"], "no such model file")):
        with pytest.raises(SystemExit, match=msg):
            parse_models(items)


def test_a_small_run_end_to_end(tmp_path, snapshot_run):
    snaps = sorted((snapshot_run / "snapshots").glob("*.pt"))
    assert len(snaps) == 2
    report = tmp_path / "R.md"
    args = [f"first={snaps[0]}", f"second={snaps[1]}", "--out", str(tmp_path / "s"), "--validate-episodes", "6",
            "--test-episodes", "2", "--workers", "1", "--report", str(report)]
    assert main(args) == 0
    res = json.loads((tmp_path / "s" / "results.json").read_text())
    assert len(res["validation"]) == 2 and len(res["test"]) == 3 * 6  # two models and greedy, six types
    text = report.read_text()
    assert "## Train several seeds, keep the best on validation? (no obstacle" in text
    assert "| 2 | 1 | mse |" in text and "| 1 | 2 | – |" in text
    kept = tmp_path / "best" / "model.pt"
    assert main(args + ["--no-eval", "--keep", str(kept)]) == 0
    lowest = min(("first", "second"), key=lambda lab: sum(res["validation"][f"{snaps[lab == 'second']}|99|6"]["mse"]))
    assert kept.read_bytes() == snaps[lowest == "second"].read_bytes()
    assert f"Lowest validation MSE: **{lowest}**" in text
    with pytest.raises(SystemExit, match="not cached"):
        main(args[:2] + ["--out", str(tmp_path / "empty"), "--no-eval"])
    # a model trained again at the same path: its cached results are of the old file, so they do not count
    moved = tmp_path / "m"
    moved.mkdir()
    a, b = moved / "a.pt", moved / "b.pt"
    a.write_bytes(snaps[0].read_bytes())
    b.write_bytes(snaps[1].read_bytes())
    args2 = [f"first={a}", f"second={b}"] + args[2:]
    assert main(args2) == 0
    a.write_bytes(snaps[1].read_bytes())
    # (the validation is looked up first: its one result is what --no-eval refuses on)
    with pytest.raises(SystemExit, match=r"1 results are not cached .*\(1 cached for another version of their model"):
        main(args2 + ["--no-eval"])
    assert main(args2) == 0  # evaluates a.pt's 7 again, and only those
    res2 = json.loads((tmp_path / "s" / "results.json").read_text())
    assert res2["invocations"][-1]["evaluations"] == 7
    assert res2["validation"][f"{a}|99|6"]["mse"] == res2["validation"][f"{b}|99|6"]["mse"]  # now the same model


def _experiment_with_own_type_mse(d, mse_by_gas, seed=0, episodes=2):
    tasks = {f"eval/plain/trained:{g}/{g}": {"result": {"metrics": {"mse": {"mean": m}}}} for g, m in mse_by_gas.items()}
    d.mkdir(parents=True, exist_ok=True)
    (d / "results.json").write_text(json.dumps({"config": {"seed": seed, "test_episodes": episodes}, "tasks": tasks}))
    return d


def test_type_specific_counts_the_types_within_5_percent_of_the_own_type_policy(tmp_path, snapshot_run):
    """Own-type MSE set to the model's own test MSE / 1.04 on three types and / 1.06 on the other three:
    within 5 % on exactly the first three."""
    from gdm_edge.plume import GAS_NAMES

    snaps = sorted((snapshot_run / "snapshots").glob("*.pt"))
    out = tmp_path / "s"
    base = [f"m={snaps[0]}", "--out", str(out), "--validate-episodes", "6", "--test-episodes", "2", "--workers", "1"]
    assert main(base) == 0
    res = json.loads((out / "results.json").read_text())
    mine = {g: res["test"][f"{snaps[0]}|0|{g}|2"]["mean"] for g in GAS_NAMES}
    own = {g: mine[g] / (1.04 if i < 3 else 1.06) for i, g in enumerate(GAS_NAMES)}
    exp = _experiment_with_own_type_mse(tmp_path / "exp", own)
    report = tmp_path / "R.md"
    assert main(base + ["--no-eval", "--type-specific", str(exp), "--report", str(report), "--section", "rn-plain",
                        "--heading", "Balanced rewards?"]) == 0
    text = report.read_text()
    assert "<!-- BEGIN rn-plain" in text and "## Balanced rewards? (no obstacle" in text
    row = next(line for line in text.splitlines() if line.startswith("| m |"))
    assert row.endswith("| 3/6 |")
    assert f"| own type ({exp}) |" in text
    assert main(base + ["--no-eval", "--type-specific", str(exp), "--report", str(report), "--section", "rn-plain",
                        "--group-by-prefix"]) == 0
    group = next(line for line in report.read_text().splitlines() if line.startswith("| m | 1 |"))
    assert group.endswith("| 3.00 |")  # the one model's count, as a mean
    bad_seed = _experiment_with_own_type_mse(tmp_path / "exp1", own, seed=1)
    with pytest.raises(SystemExit, match="tested on \\(seed 1, 2 episodes\\)"):
        main(base + ["--no-eval", "--type-specific", str(bad_seed)])
    partial = _experiment_with_own_type_mse(tmp_path / "exp2", {g: 1.0 for g in GAS_NAMES[:5]})
    with pytest.raises(SystemExit, match="no own-type evaluation"):
        main(base + ["--no-eval", "--type-specific", str(partial)])
