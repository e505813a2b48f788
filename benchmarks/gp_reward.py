"""Benchmark: the batched incremental GP reward vs scikit-learn refit per step.

Prints the cost per env-step of ``train.batched_env.BatchedGDMEnv`` (B = 64,
77-step episodes, random actions, reward + GP update + observation) and of a
straightforward reference that refits ``sklearn.GaussianProcessRegressor`` on
all visited cells at every step and predicts the entered cell's variance —
once for a fixed kernel, and once per candidate length scale for mode 'fit'
(the sklearn reference fits each candidate, as the incremental GP keeps each
candidate).  Both in one run, with the ratio.

    python benchmarks/gp_reward.py [--batch 64] [--ref-episodes 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from gdm_edge.env import EnvConfig, GDMEnv
from gdm_edge.gp import GPConfig
from train.batched_env import BatchedGDMEnv


def batched_cost(cfg: EnvConfig, B: int, episodes: int, dtype) -> float:
    env = BatchedGDMEnv(cfg, "all", B, dtype=dtype, seed=0)
    gen = torch.Generator().manual_seed(0)
    steps, t = 0, 0.0
    for _ in range(episodes):
        env.reset()
        t0 = time.perf_counter()
        done = False
        while not done:
            _, _, done = env.step(torch.randint(0, 4, (B,), generator=gen))
            steps += B
        t += time.perf_counter() - t0
    return t / steps


def sklearn_cost(cfg: EnvConfig, episodes: int) -> float:
    env = GDMEnv(cfg, "all", seed=0)  # used only for the plume and the moves
    X = env.grid.coords()
    rng = np.random.default_rng(0)
    steps, t = 0, 0.0
    for _ in range(episodes):
        env.reset()
        obs_idx = [env.grid.index(env.cell)]
        t0 = time.perf_counter()
        for _ in range(cfg.budget):
            a = int(rng.integers(4))
            new, blocked = env.grid.move(env.cell, a)
            k = env.grid.index(new)
            for ell in cfg.gp.length_scales():
                kern = ConstantKernel(cfg.gp.beta**2, "fixed") * RBF(ell, "fixed")
                gp = GaussianProcessRegressor(kern, alpha=cfg.gp.noise, optimizer=None)
                gp.fit(X[obs_idx], env.truth.ravel()[obs_idx])
                _, std = gp.predict(X[[k]], return_std=True)
            env.cell = new
            if k not in obs_idx:
                obs_idx.append(k)
            steps += 1
        t += time.perf_counter() - t0
    return t / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=20, help="batched episodes timed")
    ap.add_argument("--ref-episodes", type=int, default=3, help="sklearn reference episodes timed")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, threads {a.threads}, B = {a.batch}, 16x16 grid, budget 77")
    for mode in ("fixed", "fit"):
        cfg = EnvConfig(gp=GPConfig(mode=mode))
        C = len(cfg.gp.length_scales())
        for dtype in (torch.float32, torch.float64):
            ours = batched_cost(cfg, a.batch, a.episodes, dtype)
            ref = sklearn_cost(cfg, a.ref_episodes)
            print(
                f"mode={mode:5s} (C={C}) {str(dtype).split('.')[-1]:7s}  batched: {ours * 1e6:8.2f} us/env-step"
                f"   sklearn refit: {ref * 1e6:10.1f} us/env-step   ratio {ref / ours:8.1f}x"
            )


if __name__ == "__main__":
    main()
