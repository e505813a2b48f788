"""The experiment report's target counts and its at-a-glance table, on a results.json built by hand
(expected values worked out from the numbers in it), and the script that writes RESULTS.md's summary."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
from pathlib import Path

from train.experiment_report import against_paper, glance, improvement, targets, targets_line

ROOT = Path(__file__).resolve().parents[1]


def _metrics(mse: float, reward: float = 0.0, unique: float = 77.0) -> dict:
    return {"metrics": {"mse": {"mean": mse, "std": 0.0}, "reward": {"mean": reward, "std": 0.0},
                        "unique_cells": {"mean": unique, "std": 0.0}, "uncertainty": {"mean": 0.1, "std": 0.0}}}


def _results() -> dict:
    V, N = "very_unstable", "neutral"
    cells = {
        # very_unstable: ours 0.19 <= greedy 0.25 and <= random/3 = 0.2; reward 10 > 8; all 0.199 <= 1.05 * 0.19
        ("trained:" + V, V): _metrics(0.19, 10.0), ("greedy", V): _metrics(0.25, 8.0), ("random", V): _metrics(0.60, -170),
        ("trained:all", V): _metrics(0.199), ("lawnmower", V): _metrics(0.30), ("limit", V): _metrics(0.04),
        # neutral: ours 0.95 > greedy 0.90, > random/3 = 0.8; reward 17 < 18; all 1.0 > 1.05 * 0.95 = 0.9975
        ("trained:" + N, N): _metrics(0.95, 17.0), ("greedy", N): _metrics(0.90, 18.0), ("random", N): _metrics(2.40, -170),
        ("trained:all", N): _metrics(1.0), ("limit", N): _metrics(0.2),  # no lawnmower cell
        # cross-test cells: the fewest unique cells, 69.5
        ("trained:" + V, N): _metrics(1.2, unique=69.5), ("trained:" + N, V): _metrics(0.3, unique=76.0),
    }
    tasks = {f"eval/plain/{p}/{g}": {"result": r} for (p, g), r in cells.items()}
    tasks["train/plain/" + V] = {"result": {"wall_s": 100.0}}
    tasks["train/plain/" + N] = {"result": {"wall_s": 300.0}}
    return {"config": {"name": "hand", "gases": [V, N], "train_all": True, "environments": ["plain"],
                       "train_config": "train/configs/fast.toml", "train_episodes": 10, "test_episodes": 5, "seed": 0},
            "package_version": "0.0.test", "tasks": tasks}


def _script(name: str):
    """A module of scripts/ (not a package), loaded from its file."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_targets_count_what_the_numbers_say():
    t = targets(_results(), "plain")
    # all-types against greedy: 0.199 <= 0.25 on very_unstable, 1.0 > 0.90 on neutral
    assert t == {"mse_le_greedy": 1, "mse_le_random_third": 1, "reward_gt_greedy": 1, "n": 2,
                 "min_unique_cells": 69.5, "all_within_5pct": "1/2", "all_le_greedy": "1/2"}


def test_a_run_with_no_trained_cell_has_no_fewest_unique_cells_and_strict_json():
    """--no-train before any training finished: no trained policy was evaluated, so there is no fewest
    unique cells (it was inf, which --json printed as Infinity, no JSON) and the line says none."""
    res = _results()
    res["tasks"] = {k: v for k, v in res["tasks"].items() if not k.startswith("eval/plain/trained:")}
    t = targets(res, "plain")
    assert t["n"] == 0 and t["min_unique_cells"] is None
    json.dumps(t, allow_nan=False)
    assert "fewest unique cells in any cross-test cell — (none trained) (target ≥ 70)" in targets_line(t, "plain", True)


def test_a_run_of_the_all_types_policy_alone_says_so_not_zero_of_zero():
    from train.experiment_report import _baselines_and_headline

    res = _results()
    res["config"]["baselines"] = ["random", "greedy"]
    res["tasks"] = {k: v for k, v in res["tasks"].items() if not k.startswith("eval/plain/trained:")
                    or k.startswith("eval/plain/trained:all/")}
    t = targets(res, "plain")
    assert (t["n"], t["all_le_greedy"], t["all_within_5pct"], t["min_unique_cells"]) == (0, "1/2", "0/0", 77.0)
    line = targets_line(t, "plain", True)
    assert "0/0" not in line and "no type-specific policy was trained in this run" in line
    assert "fewest unique cells in any cross-test cell **77.0** (target ≥ 70)" in line
    assert line.endswith("the all-types policy's MSE ≤ greedy's on **1/2** types.")
    summary: dict = {}
    text = "\n".join(_baselines_and_headline(res, "plain", res["config"]["gases"], ["very_unstable", "neutral", "all"],
                                             summary))
    assert "**headline**: no type-specific policy was trained in this run." in text
    assert "| gas | ours MSE |" not in text  # no table of headers alone
    full = "\n".join(_baselines_and_headline({**_results(), "config": res["config"]}, "plain", ["very_unstable", "neutral"],
                                             ["very_unstable", "neutral", "all"], {}))
    assert "| very_unstable | 0.190 | 0.250 | 0.600 | 0.040 |" in full


def test_glance_bolds_the_best_policy_and_computes_the_papers_percentage():
    rows = glance(_results(), "plain")
    assert rows[0].startswith("| gas | ours (own type) | ours (all types) | greedy | random | lawnmower | random / 3 |")
    vu, ne = rows[2], rows[3]
    assert vu == "| very_unstable | **0.190** | 0.199 | 0.250 | 0.600 | 0.300 | 0.200 | 0.040 | +32 % |"
    assert ne == "| neutral | 0.950 | 1.000 | **0.900** | 2.400 | — | 0.800 | 0.200 | -5 % |"
    assert improvement(0.19, 0.25, True) == (0.25 - 0.19) / 0.19 * 100


def test_targets_line_quotes_the_papers_own_count_only_for_all_six_types_without_the_obstacle():
    t = {"mse_le_greedy": 3, "mse_le_random_third": 1, "reward_gt_greedy": 5, "n": 6, "min_unique_cells": 75.2,
         "all_within_5pct": "5/6"}
    line = targets_line(t, "plain", True)
    assert "learnt MSE ≤ greedy's on **3/6** types (the paper's policy: 4/6); ≤ random's / 3 on **1/6**;" in line
    assert "reward above greedy's on **5/6** (the paper's policy: 5/6);" in line
    assert "the paper's" not in targets_line(t, "obstacle", True)  # Sec. V counts types only without it
    assert "the paper's" not in targets_line({**t, "n": 2}, "plain", True)  # a subset of the types


def test_against_paper_averages_each_types_percentage_and_quotes_the_papers_claim():
    rows = against_paper(_results(), "plain")
    table = {r.split(" | ")[0].lstrip("| "): r for r in rows if r.startswith("| ") and "metric" not in r}
    # MSE vs greedy: very_unstable (0.25 - 0.19) / 0.19 = +31.6 %, neutral (0.90 - 0.95) / 0.95 = -5.3 %: mean +13 %
    # MSE vs random: (0.60 - 0.19) / 0.19 = +215.8 %, (2.40 - 0.95) / 0.95 = +152.6 %: mean +184 %
    assert table["final MSE"] == "| final MSE | +13 % (-5 to +32 %) · paper +47 % | +184 % (+153 to +216 %) · paper +345 % |"
    # reward vs greedy: (10 - 8) / 8 = +25 %, (17 - 18) / 18 = -5.6 %: mean +10 %; vs random (10 + 170) / 170 = +105.9 %,
    # (17 + 170) / 170 = +110 %: mean +108 %
    assert table["episodic reward"] == ("| episodic reward | +10 % (-6 to +25 %) · paper +62 % | "
                                        "+108 % (+106 to +110 %) · paper +151 % |")
    # every uncertainty is 0.1: 0 %; the paper gives no figure without the obstacle
    assert table["final uncertainty"] == ("| final uncertainty | +0 % (+0 to +0 %) · paper: not given | "
                                          "+0 % (+0 to +0 %) · paper: not given |")
    assert "as the mean over the 2 gas types (in brackets the range over them)" in rows[0]
    # with obstacle figures; only very_unstable has its own policy: no range; without one, no block at all
    r = _results()
    r["tasks"] = {k.replace("/plain/", "/obstacle/"): v for k, v in r["tasks"].items()
                  if "trained:neutral" not in k}
    rows = against_paper(r, "obstacle")
    assert "on the one gas type that has its own policy here" in rows[0]
    assert "| final MSE | +32 % · paper +14 % | +216 % · paper +171 % |" in rows
    assert "| final uncertainty | +0 % · paper +8 % | +0 % · paper +61 % |" in rows
    r["tasks"] = {k: v for k, v in r["tasks"].items() if "trained:very_unstable" not in k}
    assert against_paper(r, "obstacle") == []


def test_summary_script_writes_its_section_and_keeps_the_rest(tmp_path):
    mod = _script("results_summary")
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_results()))
    report = tmp_path / "RESULTS.md"
    report.write_text("# Results\n\nhand-written note\n")
    assert mod.main([str(run), "--report", str(report)]) == 0
    text = report.read_text()
    assert "hand-written note" in text and "## At a glance" in text and "### Experiment `hand`" in text
    assert "2 trainings of 100–300 s each (single-threaded)." in text and "| very_unstable | **0.190** |" in text
    assert "learnt MSE ≤ greedy's on **1/2** types" in text and "**69.5**" in text
    assert "| final MSE | +13 % (-5 to +32 %) · paper +47 % |" in text
    assert "Paired per-episode" not in text
    # with scripts/paired_compare.py's output beside it: how many differences are more than a tie
    d = {"mean": 0.0, "half": 0.01}
    rows = [{"gas": "very_unstable", "ours_greedy": {**d, "mean": -0.06}, "all_greedy": d,
             "ours_random3": {**d, "mean": -0.005}},
            {"gas": "neutral", "ours_greedy": {**d, "mean": 0.05}, "all_greedy": {**d, "mean": -0.02},
             "ours_random3": {**d, "mean": 0.15}}]
    (run / "paired.json").write_text(json.dumps({"environments": {"plain": {"rows": rows}}}))
    assert mod.main([str(run), "--report", str(report)]) == 0
    assert ("ours lower than greedy on **1/2** types, greedy lower on **1/2**, the rest ties; all-types lower than "
            "greedy on **1/2**, greedy lower on 0/2; random / 3 lower than ours on **1/2**, ours lower on 0/2.") \
        in report.read_text()


def test_a_training_on_more_than_one_thread_is_named_so_in_the_reports(tmp_path):
    """The experiment's own trainings run ``--threads 1``; one it adopted (``--no-train``) may not have:
    the grid's section and the summary then say which ran on how many threads."""
    from train.experiment_report import _trainings, threads_head, threads_note

    r = _results()
    assert threads_note(r["tasks"]["train/plain/neutral"]["result"]) == ""  # before gdm-train reported threads
    assert threads_head(r) == "single-threaded"
    r["tasks"]["train/plain/neutral"]["result"].update(episodes=10, updates=7)
    assert _trainings(r, "plain", ["neutral"])[0] == (
        "Trainings (single-threaded; each its own wall time): neutral: 10 episodes, 7 updates, **300 s**.")
    r["tasks"]["train/plain/very_unstable"]["result"].update(threads=[1])
    r["tasks"]["train/plain/neutral"]["result"].update(threads=[2])
    assert threads_head(r) == "single-threaded unless said"
    assert _trainings(r, "plain", ["neutral"]) == [
        "Trainings (single-threaded unless said; each its own wall time): neutral: 10 episodes, 7 updates, "
        "**300 s**, 2 threads.", ""]
    assert threads_note({"threads": [1, 2]}) == ", 1 and 2 threads"
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(r))
    report = tmp_path / "RESULTS.md"
    assert _script("results_summary").main([str(run), "--report", str(report)]) == 0
    assert "2 trainings of 100–300 s each (single-threaded but plain/neutral: 2 threads)." in report.read_text()


def test_every_training_section_is_named_by_its_own_command():
    """A results_training.py section's marker comes from its command's variant flags (--episodes and
    --train-args) and its seeds where not the default: a variant run, or a further seed's, must never
    overwrite the preset's own section."""
    rt = _script("results_training")
    assert rt.section_key("fast", rt.variant_flags(None, ""), "neutral") == "training-fast-neutral"
    assert rt.section_key("fast", rt.variant_flags(2000, ""), "neutral") == "training-fast-episodes-2000-neutral"
    assert rt.variant_flags(2000, " --threads 2 ") == "--episodes 2000 --threads 2"
    assert rt.section_key("paper", "", "neutral", [0]) == "training-paper-neutral"
    assert rt.section_key("paper", "", "neutral", [1]) == "training-paper-seeds-1-neutral"
    assert rt.section_key("fast", "", "neutral", [0, 1, 2]) == "training-fast-seeds-0-1-2-neutral"
    text = (ROOT / "docs" / "RESULTS.md").read_text(encoding="utf-8")
    sections = re.findall(r"<!-- BEGIN (training-[^ ]+) .*?-->\n## [^\n]*\n\nCommand: `python scripts/results_training.py "
                          r"([^`]*)`", text)
    assert len(sections) >= 10
    for key, args in sections:
        a = rt.parser().parse_args(shlex.split(args))
        assert rt.section_key(a.config, rt.variant_flags(a.episodes, a.train_args), a.gas, a.seeds) == key, args


def test_time_to_quality_follows_the_kept_model_not_the_best_snapshot():
    """At each check the run holds the best *validated* snapshot so far; a snapshot that is better on the
    test episodes but was not picked does not count (it cannot be selected without the test fields)."""
    rt = _script("results_training")
    checks = [{"episode": 200, "wall_s": 30.0, "val_mse": 1.1, "best_episode": 200},
              {"episode": 400, "wall_s": 60.0, "val_mse": 1.2, "best_episode": 200},
              {"episode": 600, "wall_s": 90.0, "val_mse": 0.9, "best_episode": 600}]
    curve = rt.held_curve(checks, {200: 1.0, 400: 0.5, 600: 0.8})
    assert [c["held_test_mse"] for c in curve] == [1.0, 1.0, 0.8]
    assert [c["test_mse"] for c in curve] == [1.0, 0.5, 0.8]
    t = rt.time_to(curve, goal=0.9, budget_s=70.0)
    assert t["first"]["episode"] == 600 and t["stays"] is True
    assert t["at_budget"]["episode"] == 400 and t["at_budget"]["held_test_mse"] == 1.0
    assert rt.time_to(curve, goal=0.7, budget_s=10.0) == {"first": None, "stays": False, "at_budget": None}
    back = rt.held_curve(checks[:2] + [{**checks[2], "best_episode": 200}], {200: 0.85, 400: 0.5, 600: 0.8})
    assert rt.time_to(back, goal=0.9, budget_s=100.0)["stays"] is True
    worse = [{**c, "held_test_mse": h} for c, h in zip(curve, [0.8, 1.0, 0.8])]
    assert rt.time_to(worse, goal=0.9, budget_s=100.0)["stays"] is False


def test_a_training_section_names_the_cpu_its_models_were_trained_on():
    """results_training.py: a model.pt trained on another CPU is named (wall times are per CPU); models trained
    here, or from before model.pt recorded its hosts, add nothing."""
    from train.provenance import cpu_name

    rt = _script("results_training")
    here = {"cpu": cpu_name(), "cores": 2}
    assert rt.trained_elsewhere([{"hosts": [here]}, {"hosts": [here]}]) == ""
    assert rt.trained_elsewhere([{"hosts": []}, {}]) == ""
    assert rt.trained_elsewhere([{"hosts": [{"cpu": "not recorded"}, here]}]) == ""
    other = {"cpu": "Other CPU 9000", "cores": 64}
    assert rt.trained_elsewhere([{"hosts": [other]}, {"hosts": [other]}]) == "; trained on Other CPU 9000"
    assert rt.trained_elsewhere([{"hosts": [other, here]}]) == f"; trained on Other CPU 9000 and {cpu_name()}"
    # one CPU name, two instruction sets (Zen 3 and Zen 4 both say "AMD EPYC"): named with the set; a record
    # from before cpu_isa was kept matches on the name
    zen3 = {"cpu": "AMD EPYC", "cpu_isa": "AVX2"}
    zen4 = {"cpu": "AMD EPYC", "cpu_isa": "AVX512"}
    assert rt.trained_elsewhere([{"hosts": [zen3]}], here=zen4) == "; trained on AMD EPYC (AVX2)"
    assert rt.trained_elsewhere([{"hosts": [zen4]}, {"hosts": [{"cpu": "AMD EPYC"}]}], here=zen4) == ""
    assert rt.trained_elsewhere([{"hosts": [{"cpu": "AMD EPYC"}, zen3]}], here=zen4) == \
        "; trained on AMD EPYC and AMD EPYC (AVX2)"
    pinned = {"cpu": "AMD EPYC", "cpu_isa": "AVX2 (MKL_ENABLE_INSTRUCTIONS=AVX2)"}
    assert rt.trained_elsewhere([{"hosts": [pinned]}], here=zen4) == f"; trained on AMD EPYC ({pinned['cpu_isa']})"


def test_a_training_section_pairs_each_model_with_greedy_episode_by_episode(tmp_path):
    """results_training.py reads gdm-eval's --per-episode files in episode order and gives ours − greedy with a
    95 % interval: differences -0.1, -0.2, -0.3 have mean -0.2, sd 0.1, half-width 1.96 · 0.1 / √3 = 0.1132."""
    import pytest

    rt = _script("results_training")

    def write(name, mses):
        rows = ["episode,seed,gas,reward,unique_cells,mse,uncertainty"]
        rows += [f"{k},0,neutral,1.0,77,{m},0.3" for k, m in reversed(list(enumerate(mses)))]  # any row order
        (tmp_path / name).write_text("\n".join(rows) + "\n")
        return tmp_path / name

    ours, greedy = rt.episode_mse(write("ours.csv", [0.9, 0.8, 0.7])), rt.episode_mse(write("g.csv", [1.0, 1.0, 1.0]))
    assert ours == [0.9, 0.8, 0.7]
    assert rt.paired_vs_greedy(ours, greedy) == "-0.2000 ± 0.1132 (ours lower)"
    assert rt.paired_vs_greedy(greedy, ours) == "+0.2000 ± 0.1132 (greedy lower)"
    assert rt.paired_vs_greedy([1.0, 0.9, 1.2], greedy).endswith("(not distinguishable)")
    with pytest.raises(ValueError, match="not paired"):
        rt.paired_vs_greedy(ours[:2], greedy)


def test_reuse_takes_a_time_limited_training_as_finished_but_not_a_stopped_one(tmp_path):
    """results_training.py --reuse: a run that ended at its --time-limit is a finished job (its checkpoint says
    so); a run stopped early otherwise (--stop-after, Ctrl-C) is refused with the command that finishes it."""
    import pytest

    from gdm_edge.cli import run
    from train.train_cli import main

    rt = _script("results_training")
    tiny = ["--grid-size", "8", "--budget", "6", "--episodes", "4", "--no-progress", "--threads", "1", "--json"]
    assert run(main, ["--out", str(tmp_path / "tl"), "--time-limit", "1e-6", *tiny], "gdm-train") == 0
    tr = rt.reused(tmp_path / "tl")
    assert (tr["episodes"], tr["time_limited"], tr["reused"]) == (1, True, True)
    assert run(main, ["--out", str(tmp_path / "cut"), "--stop-after", "1", *tiny], "gdm-train") == 0
    with pytest.raises(SystemExit, match="stopped at episode 1 of 4; finish it with gdm-train"):
        rt.reused(tmp_path / "cut")


def test_seeds_section_sets_further_seeds_beside_the_experiments_own_and_refuses_unlike_runs(tmp_path, capsys):
    """scripts/results_seeds.py on a hand-built experiment and a seed-1 run of neutral: its per-episode
    MSE 0.8, 0.7, 0.6 against greedy's 0.9 each gives -0.2000 ± 0.1132 (1.96 · 0.1 / √3), and the
    mean over seeds is (0.95 + 0.7) / 2 = 0.825, under greedy's 0.90.  A run on other test episodes, with
    another training config or with the experiment's own seed is refused with exit 2."""
    import pytest
    import torch

    from gdm_edge.env import EnvConfig
    from gdm_edge.meta import make_meta

    mod = _script("results_seeds")
    V, N = "very_unstable", "neutral"
    exp = tmp_path / "exp"
    res = _results()
    res["tasks"][f"train/plain/{N}"]["result"]["selected"] = {"episode": 4}
    (exp / "train" / "plain" / N).mkdir(parents=True)
    (exp / "results.json").write_text(json.dumps(res))
    d = {"half": 0.01, "below": 0.5, "n": 3}
    (exp / "paired.json").write_text(json.dumps({"environments": {"plain": {"rows": [
        {"gas": V, "ours_greedy": {**d, "mean": -0.06}}, {"gas": N, "ours_greedy": {**d, "mean": 0.05}}]}}}))

    def model(path, seed, lr=0.00025, **more):
        cfg = {"train": {"seed": seed, "lr": lr, "threads": 1, **more}, "env": {"grid_size": 16}, "hosts": []}
        torch.save({"state_dict": {}, "config": cfg, "meta": make_meta(EnvConfig(), [N])}, path)

    model(exp / "train" / "plain" / N / "model.pt", 0)

    def episodes(path, mses):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("episode,seed,gas,reward,unique_cells,mse,uncertainty\n"
                        + "".join(f"{k},0,{N},1.0,77,{m},0.3\n" for k, m in enumerate(mses)))

    def run(name, seed=1, greedy=0.90, **train):
        r = tmp_path / name
        episodes(r / "greedy_test_episodes.csv", [greedy] * 3)
        episodes(r / f"seed{seed}" / "test_episodes.csv", [0.8, 0.7, 0.6])
        model(r / f"seed{seed}" / "model.pt", seed, **train)
        base = {"greedy": _metrics(greedy, 18.0)["metrics"], "random": _metrics(2.40)["metrics"]}
        (r / "results.json").write_text(json.dumps({"baselines": base, "runs": [
            {"seed": seed, "train": {"wall_s": 50.0, "selected": {"episode": 6}}, **_metrics(0.7, 19.0, 77.5)}]}))
        return str(r)

    report = tmp_path / "RESULTS.md"
    good = run("good", time_limit_s=0.0)  # a field the experiment's older config lacks is not compared
    assert mod.main([str(exp), good, "--report", str(report)]) == 0
    text = report.read_text()
    assert "| neutral | 0.900 | 0.800 | 0.950 | +0.0500 ± 0.0100 | 0.700 | **-0.2000 ± 0.1132** | 0.825 (2) |" in text
    assert "| very_unstable | 0.250 | 0.200 | 0.190 | **-0.0600 ± 0.0100** | — | — | 0.190 (1) |" in text
    assert "| neutral | 18.00 | 17.00 / 77.0 / 4 / 300 s | 19.00 / 77.5 / 6 / 50 s |" in text
    assert "- seed 0: MSE ≤ greedy's **1 of 2** (lower beyond the interval 1, higher beyond it 1)" in text
    assert "- seed 1: MSE ≤ greedy's **1 of 1** (lower beyond the interval 1, higher beyond it 0); MSE ≤ " \
           "random's / 3 **1 of 1**; reward above greedy's **1 of 1**." in text
    assert "- mean over seeds 0, 1: MSE ≤ greedy's **1 of 1**" in text
    for bad, why in ((run("other_episodes", greedy=0.91), "not the same test episodes"),
                     (run("other_lr", lr=0.001), "train.lr differ"),
                     (run("same_seed", seed=0), "seed 0 on neutral is given twice")):
        with pytest.raises(SystemExit) as e:
            mod.main([str(exp), bad, "--report", str(report)])
        assert e.value.code == 2 and why in capsys.readouterr().err
    assert report.read_text() == text  # a refused run leaves the report as it was
    import subprocess
    import sys
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "results_seeds.py"), str(exp), run("lr2", lr=0.1),
                        "--report", str(report)], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.strip().endswith("train.lr differ") and len(p.stderr.splitlines()) == 1
    (exp / "paired.json").write_text(json.dumps({"environments": {"plain": {"rows": [
        {"gas": V, "ours_greedy": {**d, "mean": -0.06}}]}}}))
    with pytest.raises(SystemExit) as e:
        mod.main([str(exp), good, "--report", str(report)])
    assert e.value.code == 2 and "no paired comparison of neutral" in capsys.readouterr().err


def test_the_wall_time_says_it_leaves_out_interrupted_runs():
    """results.json's wall_s_total counts the runs that wrote it; a stopped run writes none, so where the
    invocation log has one the report must not call the figure the total (the log's line has them all)."""
    from train.experiment_report import _invocations, _wall_label

    run = {"start_unix_s": 0.0, "tasks_done": 3, "cpu": "X", "cores": 2}
    done, stopped = {**run, "outcome": "completed", "wall_s": 40.0}, {**run, "outcome": "interrupted", "wall_s": 9000.0}
    assert _wall_label({}) == "total wall time"
    assert _wall_label({"invocations": [done]}) == "total wall time"
    assert _wall_label({"invocations": [stopped, done]}) == "wall time of the completed runs"
    line = _invocations([stopped, done], Path("out"))[1]
    assert "2 (1 interrupted or failed), 6 tasks finished, 9040 s of wall time in all" in line
