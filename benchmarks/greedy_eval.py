"""Benchmark: wall time of 1000 greedy episodes on the 16×16 grid (goal < 10 s on 2 cores).

Runs the same code path as ``gdm-eval --policy greedy`` (train.evaluate with
the batched environment) on the neutral gas type, in each GP mode ('fit', the
default, and 'fixed'), without and with the obstacle.  The goal is for 1000
episodes, judged only at that count (episodes run in batches: the time is not
linear in the count).

    python benchmarks/greedy_eval.py [--episodes 1000]
"""

from __future__ import annotations

import argparse
import time

import torch

from gdm_edge.env import EnvConfig
from gdm_edge.gp import GPConfig
from train.baselines import GreedyPolicy
from train.evaluate import evaluate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    for mode in ("fit", "fixed"):
        for obstacle in (False, True):
            cfg = EnvConfig(obstacle=obstacle, gp=GPConfig(mode=mode))
            t0 = time.perf_counter()
            res = evaluate(GreedyPolicy(0), cfg, "neutral", a.episodes, seed=0, progress=False)
            wall = time.perf_counter() - t0
            s = res.summary()
            # episodes run in batches, so the time does not scale linearly: judged at 1000 only
            goal = (f"goal < 10 s: {'met' if wall < 10 else 'MISSED'}" if a.episodes == 1000
                    else "goal (1000 episodes < 10 s) not judged at this count")
            print(f"greedy x{a.episodes} gp={mode:5s} obstacle={obstacle!s:5s}: {wall:6.2f} s "
                  f"({a.episodes / wall:7.1f} episodes/s; mse {s['mse']['mean']:.3f}, unique {s['unique_cells']['mean']:.1f})"
                  f"   {goal}")


if __name__ == "__main__":
    main()
