"""Generate the baseline table of docs/RESULTS.md from `gdm-eval` runs.

Six gas types × three baselines (random, greedy, lawnmower), with and without
the obstacle, each `gdm-eval --policy P --gas G --episodes N --seed S [--obstacle] --json`.

    python scripts/results_baselines.py --episodes 1000 --seed 0
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time


from gdm_edge import __version__
from gdm_edge.plume import GAS_NAMES
from train.docsection import check_script_report, replace_section

POLICIES = ("random", "greedy", "lawnmower")


def run_eval(policy: str, gas: str, episodes: int, seed: int, obstacle: bool) -> dict:
    cmd = ["gdm-eval", "--policy", policy, "--gas", gas, "--episodes", str(episodes), "--seed", str(seed),
           "--json", "--no-progress"] + (["--obstacle"] if obstacle else [])
    p = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(p.stdout)


def fmt(m: dict, k: str, digits: int) -> str:
    return f"{m[k]['mean']:.{digits}f} ± {m[k]['std']:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/RESULTS.md")
    a = ap.parse_args()
    check_script_report("results_baselines", a.out, "--out")  # before the work, not at its end
    t0 = time.perf_counter()
    rows, checks = [], []
    for obstacle in (False, True):
        rows.append(f"\n**{'With' if obstacle else 'Without'} obstacle**\n")
        rows.append("| gas | policy | reward | unique cells | final MSE | final uncertainty | wall s |")
        rows.append("|---|---|---|---|---|---|---|")
        for gas in GAS_NAMES:
            res = {}
            for pol in POLICIES:
                r = run_eval(pol, gas, a.episodes, a.seed, obstacle)
                res[pol] = r["metrics"]
                m = r["metrics"]
                rows.append(f"| {gas} | {pol} | {fmt(m, 'reward', 2)} | {fmt(m, 'unique_cells', 1)} | "
                            f"{fmt(m, 'mse', 3)} | {fmt(m, 'uncertainty', 3)} | {r['wall_s']:.1f} |")
                print(f"{gas} {pol} obstacle={obstacle}: mse {m['mse']['mean']:.3f}", file=sys.stderr)
            g, rnd = res["greedy"], res["random"]
            ok = g["unique_cells"]["mean"] > rnd["unique_cells"]["mean"] and g["mse"]["mean"] < rnd["mse"]["mean"]
            checks.append((gas, obstacle, ok))
    wall = time.perf_counter() - t0
    ok_all = all(c[2] for c in checks)
    head = [
        "## Baselines (issue 2)",
        "",
        f"Command: `python scripts/results_baselines.py --episodes {a.episodes} --seed {a.seed}` "
        f"(each cell is `gdm-eval --policy P --gas G --episodes {a.episodes} --seed {a.seed} [--obstacle] --json`).",
        f"Default environment (`EnvConfig()`: 16×16, budget 77, start (0, 0), GP mode `fit`), "
        f"gdm-edge {__version__}, Python {platform.python_version()}, total wall time {wall:.0f} s on this machine.",
        "Mean ± std over the episodes; unique cells include the start cell (at most 78); "
        "MSE and uncertainty are over the free cells.",
        "",
        f"Greedy beats random on unique cells **and** MSE for every gas type: "
        f"**{'yes' if ok_all else 'NO'}** ({sum(c[2] for c in checks)}/{len(checks)} gas × obstacle cases"
        + ("" if ok_all else "; failing: " + ", ".join(f"{g}{' +obstacle' if o else ''}" for g, o, k in checks if not k))
        + ").",
    ]
    replace_section(a.out, "baselines", "\n".join(head + rows), title="Results")
    print(f"wrote {a.out} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
