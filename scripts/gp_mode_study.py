"""Measure the GP length-scale modes (fixed ℓ vs per-episode 'fit') with the baselines.

Writes the table in docs/gp.md.

    python scripts/gp_mode_study.py --episodes 300 --seed 0
"""

from __future__ import annotations

import argparse
import sys
import time


from gdm_edge.env import EnvConfig
from gdm_edge.gp import GPConfig
from gdm_edge.plume import GAS_NAMES
from train.docsection import check_script_report, replace_section
from train.baselines import GreedyPolicy, LawnmowerPolicy, RandomPolicy
from train.evaluate import evaluate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/gp.md")
    a = ap.parse_args()
    check_script_report("gp_mode_study", a.out, "--out")  # before the work, not at its end
    modes = [GPConfig(mode="fixed", length_scale=1.0), GPConfig(mode="fixed", length_scale=2.0), GPConfig(mode="fit")]
    lines = ["| GP | gas | greedy MSE | random MSE | lawnmower MSE | greedy unique | greedy reward | eval wall s (3 policies) |",
             "|---|---|---|---|---|---|---|---|"]
    for gp in modes:
        cfg = EnvConfig(gp=gp)
        label = f"fixed ℓ={gp.length_scale:g}" if gp.mode == "fixed" else f"fit {list(gp.candidates)}"
        for gas in GAS_NAMES:
            t0 = time.perf_counter()
            s = {name: evaluate(p, cfg, gas, a.episodes, a.seed, progress=False).summary()
                 for name, p in (("greedy", GreedyPolicy(a.seed)), ("random", RandomPolicy(a.seed)), ("lawn", LawnmowerPolicy()))}
            wall = time.perf_counter() - t0
            lines.append(f"| {label} | {gas} | {s['greedy']['mse']['mean']:.3f} | {s['random']['mse']['mean']:.3f} | "
                         f"{s['lawn']['mse']['mean']:.3f} | {s['greedy']['unique_cells']['mean']:.1f} | "
                         f"{s['greedy']['reward']['mean']:.2f} | {wall:.1f} |")
            print(lines[-1], file=sys.stderr)
    head = (f"Command: `python scripts/gp_mode_study.py --episodes {a.episodes} --seed {a.seed}` "
            f"({a.episodes} episodes per cell, seed {a.seed}, no obstacle; means).\n\n")
    replace_section(a.out, "gp-mode-study", head + "\n".join(lines))


if __name__ == "__main__":
    main()
