"""Write the docs/RESULTS.md section that sets an experiment's type-specific policies (its own
training seed, no obstacle) beside the same trainings with other seeds, made by
``scripts/results_training.py`` on the same test episodes.

Nothing is trained or evaluated.  The experiment side is read from ``EXP/results.json``
(the diagonal cells: trained on a type, tested on it) and ``EXP/paired.json``
(``scripts/paired_compare.py``: per-episode ours − greedy with its 95 % interval).  Each
``RUN`` directory gives ``results.json``, the per-episode files of its models and of greedy,
and its models' resolved training configs.  A run is refused (one line, exit 2) unless its
greedy and random means equal the experiment's for that type (so its test episodes are
the experiment's) and its training config equals the experiment's, field by field, except
the seed.

    python scripts/results_seeds.py docs/experiments/paper runs/paper_seed1_very_unstable ...
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scripts.paired_compare import paired, verdict  # noqa: E402
from scripts.results_training import episode_mse  # noqa: E402
from gdm_edge.config import flat  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.docsection import check_script_report, replace_section  # noqa: E402
from train.experiment_report import cell_metrics  # noqa: E402

ENV = "plain"
# differ between two trainings of one protocol: the seed, and what says where and when it ran
IGNORED = ("train.seed", "train.threads", "train.device", "hosts", "selected", "episodes_done")


class RunError(Exception):
    """A run that cannot stand beside the experiment (the message says why)."""


def config_differences(a: dict, b: dict) -> list[str]:
    """Fields set in both resolved configs whose values differ (a field that one of them
    predates is not compared), less IGNORED."""
    fa, fb = flat(a), flat(b)
    return [k for k in sorted(set(fa) & set(fb))
            if not k.startswith(IGNORED) and fa[k] != fb[k]]


def run_gas(d: Path) -> str:
    with open(d / "greedy_test_episodes.csv", newline="") as fh:
        gases = {r["gas"] for r in csv.DictReader(fh)}
    if len(gases) != 1:
        raise RunError(f"{d}: greedy's test episodes cover {sorted(gases) or 'no'} gas types, not one")
    return gases.pop()


def seed_row(exp: Path, results: dict, gas: str) -> dict:
    """The experiment's own training seed on ``gas``."""
    m = cell_metrics(results, ENV, f"trained:{gas}", gas)
    if m is None:
        raise RunError(f"{exp}: no finished evaluation of trained:{gas} on {gas}")
    rows = json.loads((exp / "paired.json").read_text())["environments"].get(ENV, {}).get("rows", [])
    p = next((r["ours_greedy"] for r in rows if r["gas"] == gas), None)
    tr = (results["tasks"].get(f"train/{ENV}/{gas}") or {}).get("result")
    if p is None or tr is None:
        raise RunError(f"{exp}: no {'paired comparison' if p is None else 'finished training'} of {gas} "
                       f"({'run scripts/paired_compare.py ' + str(exp) if p is None else 'run gdm-experiment'})")
    return {"seed": int(results["config"]["seed"]), "metrics": m, "paired": p, "wall_s": tr["wall_s"],
            "kept": (tr.get("selected") or {}).get("episode")}


def load_run(d: Path, exp: Path, results: dict) -> tuple[str, list[dict]]:
    gas = run_gas(d)
    if gas not in results["config"]["gases"]:
        raise RunError(f"{d}: gas {gas} is not one of {exp}'s")
    res = json.loads((d / "results.json").read_text())
    for b in ("greedy", "random"):
        theirs, ours = cell_metrics(results, ENV, b, gas)["mse"]["mean"], res["baselines"][b]["mse"]["mean"]
        if not math.isclose(theirs, ours, rel_tol=1e-9):
            raise RunError(f"{d}: {b}'s MSE {ours:.6f} is not the experiment's {theirs:.6f} on {gas}: "
                           "not the same test episodes")
    reference = load_checkpoint(exp / "train" / ENV / gas / "model.pt")["config"]
    greedy = np.asarray(episode_mse(d / "greedy_test_episodes.csv"))
    seeds = []
    for r in res["runs"]:
        sd = d / f"seed{r['seed']}"
        if diff := config_differences(load_checkpoint(sd / "model.pt")["config"], reference):
            raise RunError(f"{sd}: trained unlike {exp}'s {gas} policy: {', '.join(diff)} differ")
        ours = np.asarray(episode_mse(sd / "test_episodes.csv"))
        if ours.size != greedy.size:
            raise RunError(f"{sd}: {ours.size} test episodes against greedy's {greedy.size}: not paired")
        seeds.append({"seed": int(r["seed"]), "metrics": r["metrics"], "paired": paired(ours - greedy),
                      "wall_s": r["train"]["wall_s"], "kept": (r["train"].get("selected") or {}).get("episode")})
    return gas, seeds


def section(exp: Path, results: dict, runs: list[Path], note: str) -> list[str]:
    gases = list(results["config"]["gases"])
    by_gas: dict[str, dict[int, dict]] = {g: {} for g in gases}
    for g in gases:
        s = seed_row(exp, results, g)
        by_gas[g][s["seed"]] = s
    for d in runs:
        gas, seeds = load_run(d, exp, results)
        for s in seeds:
            if s["seed"] in by_gas[gas]:
                raise RunError(f"{d}: seed {s['seed']} on {gas} is given twice")
            by_gas[gas][s["seed"]] = s
    all_seeds = sorted({s for v in by_gas.values() for s in v})
    base = {g: {b: cell_metrics(results, ENV, b, g) for b in ("greedy", "random")} for g in gases}
    cmd = " ".join(["python scripts/results_seeds.py", str(exp), *map(str, runs)])
    L = [f"## Experiment `{results['config']['name']}`'s type-specific policies across training seeds "
         "(issues 3 and 7)", "",
         f"Command: `{cmd}` (reads the runs' cached results; nothing trained or evaluated). Seed "
         f"{results['config']['seed']} is the experiment's own training ({exp}, no obstacle); the others are "
         "`scripts/results_training.py` runs (their sections above give each command and machine), checked by "
         "this script to have the experiment's training config but for the seed and its test episodes "
         f"(`gdm-eval --seed {results['config']['seed']}`, {results['config']['test_episodes']} episodes). "
         "ours − greedy: the mean per-episode difference in final MSE with its 95 % interval; bold: lower than "
         "greedy beyond it." + (f" {note}" if note else ""), "",
         "| gas | greedy | random / 3 | " + " | ".join(f"seed {s}: MSE | seed {s}: ours − greedy" for s in all_seeds)
         + " | mean over seeds |",
         "|---" * (3 + 2 * len(all_seeds) + 1) + "|"]
    for g in gases:
        cells = [g, f"{base[g]['greedy']['mse']['mean']:.3f}", f"{base[g]['random']['mse']['mean'] / 3:.3f}"]
        for s in all_seeds:
            r = by_gas[g].get(s)
            if r is None:
                cells += ["—", "—"]
                continue
            p = r["paired"]
            diff = f"{p['mean']:+.4f} ± {p['half']:.4f}"
            cells += [f"{r['metrics']['mse']['mean']:.3f}",
                      f"**{diff}**" if verdict(p, "lower", "higher") == "lower" else diff]
        have = [r["metrics"]["mse"]["mean"] for r in by_gas[g].values()]
        cells.append(f"{np.mean(have):.3f} ({len(have)})")
        L.append("| " + " | ".join(cells) + " |")
    L += ["", "| gas | greedy reward | " + " | ".join(f"seed {s}: reward / unique cells / kept episode / "
                                                        "training wall" for s in all_seeds) + " |",
          "|---" * (2 + len(all_seeds)) + "|"]
    for g in gases:
        cells = [g, f"{base[g]['greedy']['reward']['mean']:.2f}"]
        for s in all_seeds:
            r = by_gas[g].get(s)
            cells.append("—" if r is None else
                         f"{r['metrics']['reward']['mean']:.2f} / {r['metrics']['unique_cells']['mean']:.1f} / "
                         f"{r['kept'] if r['kept'] is not None else 'last'} / {r['wall_s']:.0f} s")
        L.append("| " + " | ".join(cells) + " |")
    L += ["", "Per seed, over the gas types it has (the issues' targets):", ""]
    for s in all_seeds:
        rows = [(g, by_gas[g][s]) for g in gases if s in by_gas[g]]
        n = len(rows)
        le = sum(r["metrics"]["mse"]["mean"] <= base[g]["greedy"]["mse"]["mean"] for g, r in rows)
        lower = sum(verdict(r["paired"], "l", "h") == "l" for _, r in rows)
        higher = sum(verdict(r["paired"], "l", "h") == "h" for _, r in rows)
        third = sum(r["metrics"]["mse"]["mean"] <= base[g]["random"]["mse"]["mean"] / 3 for g, r in rows)
        rew = sum(r["metrics"]["reward"]["mean"] > base[g]["greedy"]["reward"]["mean"] for g, r in rows)
        L.append(f"- seed {s}: MSE ≤ greedy's **{le} of {n}** (lower beyond the interval {lower}, higher beyond "
                 f"it {higher}); MSE ≤ random's / 3 **{third} of {n}**; reward above greedy's **{rew} of {n}**.")
    full = [g for g in gases if len(by_gas[g]) == len(all_seeds)]
    if len(all_seeds) > 1 and full:
        le = sum(np.mean([r["metrics"]["mse"]["mean"] for r in by_gas[g].values()])
                 <= base[g]["greedy"]["mse"]["mean"] for g in full)
        L.append(f"- mean over seeds {', '.join(map(str, all_seeds))}: MSE ≤ greedy's **{le} of {len(full)}** "
                 "(the types that have every seed).")
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", metavar="EXP", help="a finished gdm-experiment --out directory")
    ap.add_argument("runs", nargs="*", metavar="RUN", help="scripts/results_training.py --out directories")
    ap.add_argument("--note", default="", help="a sentence for the section (how the runs were made)")
    ap.add_argument("--report", default=str(ROOT / "docs" / "RESULTS.md"))
    a = ap.parse_args(argv)
    check_script_report("results_seeds", a.report)  # before the work, not at its end
    exp = Path(a.experiment)
    for need in (exp / "results.json", exp / "paired.json", *(Path(d) / "results.json" for d in a.runs)):
        if not need.is_file():
            ap.exit(2, f"results_seeds: error: {need}: not found\n")
    results = json.loads((exp / "results.json").read_text())
    try:
        L = section(exp, results, [Path(d) for d in a.runs], a.note)
    except RunError as e:
        ap.exit(2, f"results_seeds: error: {e}\n")
    name = f"seeds-{results['config']['name']}"
    replace_section(a.report, name, "\n".join(L), title="Results")
    print(f"wrote section {name!r} of {a.report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
