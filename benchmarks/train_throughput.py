"""Training throughput: ``gdm-train`` against a straightforward reference, in one run.

* ``gdm-train`` (subprocess, ``--json``) with the paper's ratio (train/configs/paper.toml:
  one environment, one gradient update per step), the same ratio with 8 batched
  environments, and ``fast.toml`` (GP mode 'fit', the default, and 'fixed', to show what
  the length-scale fit costs);
* the reference, in this process: one numpy environment, a scikit-learn GP refitted
  on all visited cells at every step (length scale by maximum marginal likelihood
  within the candidates' range), a Python-list replay sampled uniformly, one
  update per step, the same Q-network and optimizer.

Prints env-steps/s of each, the ratio gdm-train/reference at the paper's ratio,
and the projected wall time of a paper-scale run (5000 x 77 steps).  Figures only:
this machine is shared, so read ratios from the same run.  ``--device cuda`` runs
gdm-train and the components on the GPU; the reference stays what it is, a CPU program.

    python benchmarks/train_throughput.py [--episodes 6] [--ref-episodes 2] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import math
import random
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
PAPER_STEPS = 5000 * 77


def gdm_train(args: list[str], out: Path) -> dict:
    cmd = [sys.executable, "-c", "from train.train_cli import cli; cli()", "--out", str(out), "--json",
           "--no-progress", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"gdm-train failed: {r.stderr.strip()[-400:]}")
    return json.loads(r.stdout)


def reference(episodes: int, threads: int, seed: int = 0) -> dict:
    """One environment, sklearn GP refit per step, one DDQN update per step."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from gdm_edge.env import episode_rng
    from gdm_edge.observation import encode_observation
    from gdm_edge.plume import sample_plume
    from train.dqn import double_dqn_target
    from train.train_config import TrainConfig
    from train.qnet import QNet

    torch.set_num_threads(threads)
    cfg = TrainConfig()
    env = cfg.env
    grid = env.grid
    coords = grid.coords()
    gp_cfg = env.gp
    lo, hi = min(gp_cfg.candidates), max(gp_cfg.candidates)
    kernel = (ConstantKernel(gp_cfg.beta**2, "fixed") * RBF(2.0, (lo, hi))
              + WhiteKernel(gp_cfg.noise, "fixed"))
    online, target = QNet(env.grid_size, cfg.qnet), QNet(env.grid_size, cfg.qnet)
    target.load_state_dict(online.state_dict())
    opt = torch.optim.Adam(online.parameters(), lr=cfg.lr)
    rng = random.Random(seed)
    memory: list = []
    steps, t0 = 0, time.perf_counter()
    warnings.filterwarnings("ignore", category=ConvergenceWarning)
    for ep in range(episodes):
        erng = episode_rng((seed, ep))
        truth = sample_plume(erng, "neutral", grid, env.plume).field(grid)
        cell = env.start_cell
        visited = np.zeros(truth.shape, bool)
        visited[cell] = True
        xs, ys = [coords[grid.index(cell)]], [truth[cell]]
        obs = encode_observation(env.grid_size, cell, visited, np.where(visited, truth, 0), env.conc_scale)
        for t in range(env.budget):
            eps = cfg.eps_end + (cfg.eps_start - cfg.eps_end) * np.exp(-ep / cfg.eps_decay)
            if rng.random() < eps:
                a = rng.randrange(4)
            else:
                with torch.no_grad():
                    a = int(online(torch.tensor(obs).unsqueeze(0)).argmax())
            new, blocked = grid.move(cell, a)
            if blocked or visited[new]:
                r = gp_cfg.revisit_penalty
            else:
                gp = GaussianProcessRegressor(kernel, optimizer="fmin_l_bfgs_b", normalize_y=False)
                gp.fit(np.array(xs), np.array(ys))
                _, sd = gp.predict(coords[grid.index(new)][None], return_std=True)
                r = float(sd[0] ** 2)
                xs.append(coords[grid.index(new)])
                ys.append(truth[new])
            cell = new
            visited[cell] = True
            nobs = encode_observation(env.grid_size, cell, visited, np.where(visited, truth, 0), env.conc_scale)
            memory.append((obs, a, r, nobs))
            if len(memory) > cfg.buffer_capacity:
                memory.pop(0)
            obs = nobs
            steps += 1
            if len(memory) >= cfg.batch_size:
                batch = rng.sample(memory, cfg.batch_size)
                s = torch.tensor(np.stack([b[0] for b in batch]))
                act = torch.tensor([b[1] for b in batch])
                rew = torch.tensor([b[2] for b in batch], dtype=torch.float32)
                s2 = torch.tensor(np.stack([b[3] for b in batch]))
                with torch.no_grad():
                    y = double_dqn_target(online(s2), target(s2), rew, torch.ones_like(rew), cfg.gamma)
                q = online(s).gather(1, act.view(-1, 1)).squeeze(1)
                loss = ((y - q) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
    wall = time.perf_counter() - t0
    return {"env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall}


def component_times(threads: int, steps: int = 77, device: str = "cpu") -> dict:
    """ms per call of the pieces: sklearn GP refit+predict (CPU), batched-env step and one DDQN
    update (on ``device``)."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from gdm_edge.env import EnvConfig
    from train.batched_env import BatchedGDMEnv
    from train.dqn import dqn_loss
    from train.train_config import TrainConfig
    from train.qnet import QNet

    torch.set_num_threads(threads)
    warnings.filterwarnings("ignore", category=ConvergenceWarning)
    dev = torch.device(device)

    def sync() -> None:  # a GPU runs asynchronously: time its finished work
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    env_cfg = EnvConfig()
    coords = env_cfg.grid.coords()
    g = np.random.default_rng(0)
    idx = g.choice(len(coords), steps + 1, replace=False)
    y = g.random(steps + 1)
    gp = env_cfg.gp
    kernel = (ConstantKernel(gp.beta**2, "fixed") * RBF(2.0, (min(gp.candidates), max(gp.candidates)))
              + WhiteKernel(gp.noise, "fixed"))
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        m = GaussianProcessRegressor(kernel).fit(coords[idx[:k]], y[:k])
        m.predict(coords[idx[k]][None], return_std=True)
    sk = (time.perf_counter() - t0) / steps
    out = {"sklearn_gp_ms": sk * 1e3}
    for B in (1, 32):
        env = BatchedGDMEnv(env_cfg, "neutral", B, device=dev, dtype=torch.float64, seed=0)
        acts = torch.randint(0, 4, (env_cfg.budget, B), device=dev)
        best = math.inf
        for _ in range(3):  # the first episode is cold (allocator, kernels' first calls): best of 3 episodes
            env.reset()
            sync()
            t0 = time.perf_counter()
            for t in range(env_cfg.budget):
                env.step(acts[t])
            sync()
            best = min(best, time.perf_counter() - t0)
        out[f"env_step_B{B}_ms_per_transition"] = best / env_cfg.budget / B * 1e3
    cfg = TrainConfig()
    net, tgt = QNet(16, cfg.qnet).to(dev), QNet(16, cfg.qnet).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)
    batch = {"obs": torch.rand(32, 3, 16, 16), "next_obs": torch.rand(32, 3, 16, 16),
             "action": torch.randint(0, 4, (32,)), "reward": torch.rand(32), "bootstrap": torch.ones(32)}
    batch = {k: v.to(dev) for k, v in batch.items()}
    w = torch.ones(32, device=dev)
    for i in range(60):
        if i == 10:
            sync()
            t0 = time.perf_counter()
        loss, _ = dqn_loss(net, tgt, batch, w, cfg.gamma)
        opt.zero_grad()
        loss.backward()
        opt.step()
    sync()
    out["ddqn_update_ms"] = (time.perf_counter() - t0) / 50 * 1e3
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4, help="episodes of gdm-train at the paper's ratio")
    p.add_argument("--fast-episodes", type=int, default=128, help="episodes of gdm-train with fast.toml")
    p.add_argument("--ref-episodes", type=int, default=2, help="episodes of the reference")
    p.add_argument("--rounds", type=int, default=2, help="alternate reference and gdm-train this often; best of each")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="where gdm-train and the components run (cpu or cuda)")
    a = p.parse_args()
    th = ["--threads", str(a.threads), "--device", a.device]
    best: dict[str, float] = {}

    def keep(name: str, sps: float) -> None:
        best[name] = max(best.get(name, 0.0), sps)

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for r in range(a.rounds):  # alternate, so a neighbour's load hits both alike
            keep("ref", reference(a.ref_episodes, a.threads)["env_steps_per_s"])
            keep("paper", gdm_train(["--config", "paper", "--episodes", str(a.episodes), *th], d / f"p{r}")["env_steps_per_s"])
            keep("paper8", gdm_train(["--config", "paper", "--episodes", "8", "--num-envs", "8", *th],
                                     d / f"p8{r}")["env_steps_per_s"])
        # training throughput only: fast.toml's validation checks (every 200 episodes) are left out here
        fast = gdm_train(["--config", "fast", "--episodes", str(a.fast_episodes), "--validate-every", "0", *th],
                         d / "fast")
        fast_fixed = gdm_train(["--config", "fast", "--episodes", str(a.fast_episodes), "--gp-mode", "fixed",
                                "--validate-every", "0", *th], d / "fast_fixed")
    comp = component_times(a.threads, device=a.device)
    rows = [
        ("reference (1 env, sklearn GP refit, 1 update/step)", best["ref"]),
        ("gdm-train paper.toml (1 env, 1 update/step)", best["paper"]),
        ("gdm-train paper.toml --num-envs 8 (1 update/step)", best["paper8"]),
        ("gdm-train fast.toml (32 envs, 1 update/8 steps, GP fit)*", fast["env_steps_per_s"]),
        ("gdm-train fast.toml --gp-mode fixed*", fast_fixed["env_steps_per_s"]),
    ]
    where = a.device if a.device == "cpu" else f"{a.device} ({torch.cuda.get_device_name(a.device)})"
    print(f"gdm-train on {where}, the reference on the cpu; torch threads {a.threads}; best of {a.rounds} "
          f"alternating rounds; 5000 x 77 = {PAPER_STEPS} env steps")
    print(f"{'':58s} {'env-steps/s':>12s} {'5000x77 steps':>14s}")
    for name, sps in rows:
        print(f"{name:58s} {sps:12.1f} {PAPER_STEPS / sps / 60:10.1f} min")
    from gdm_edge.config import load_toml

    fast_eps = int(load_toml(ROOT / "train" / "configs" / "fast.toml")["episodes"])
    print(f"* training only (--validate-every 0); fast.toml's own {fast_eps} episodes: "
          f"{fast_eps * 77 / fast['env_steps_per_s'] / 60:.1f} min of training plus its validation checks")
    print(f"ratio gdm-train / reference at the paper's ratio, 1 env:  {best['paper'] / best['ref']:.2f}x")
    print(f"ratio gdm-train / reference at the paper's ratio, 8 envs: {best['paper8'] / best['ref']:.2f}x")
    print(f"ratio gdm-train fast.toml / reference:                    {fast['env_steps_per_s'] / best['ref']:.2f}x")
    print(f"GP 'fit' vs 'fixed' under fast.toml: fixed is {fast_fixed['env_steps_per_s'] / fast['env_steps_per_s']:.2f}x "
          f"the throughput of fit")
    print("components (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in comp.items()))
    # The measured reference is flattered: its first episodes (ε ≈ 0.9) revisit often and refit on few
    # points.  A trained policy enters ~76 fresh cells per episode: one refit on up to 77 points per step.
    ref_trained = 1e3 / (comp["sklearn_gp_ms"] + comp["ddqn_update_ms"])
    ours_trained = 1e3 / (comp["env_step_B1_ms_per_transition"] + comp["ddqn_update_ms"])
    print(f"per step with a trained policy's fresh cells, from the components: reference {ref_trained:.1f}/s, "
          f"gdm-train {ours_trained:.1f}/s, ratio {ours_trained / ref_trained:.2f}x")


if __name__ == "__main__":
    main()
