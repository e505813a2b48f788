"""Does a better optimiser of the paper's reward map better?

The paper's reward (Eq. 3) is the GP posterior variance of the cell entered.  Greedy takes the
best one-step reward; a receding-horizon planner looks ``depth`` moves ahead (every sequence of
4^depth actions, the variance of each fresh cell conditioned on the fresh cells before it on the
path — the variance does not depend on the values to be sensed — and −4β² for a revisit or a
blocked move), takes the first move of the best sequence and plans again.  Both run on the numpy
``GDMEnv`` (the environment's one definition; GP mode 'fit' as in training, or ``--gp-mode
fixed``) over the same episodes, seed ``(seed, k)`` as gdm-eval's.  If the planner earns more reward but does not lower the final MSE,
the reward, not the optimiser, bounds how well a reward-trained policy maps.

    python scripts/reward_alignment.py [--episodes 100] [--gas very_unstable,neutral] [--depths 2,3,4]
        [--gp-mode fit|fixed] [--report docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import itertools
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdm_edge import __version__  # noqa: E402
from gdm_edge.env import EnvConfig, GDMEnv  # noqa: E402
from gdm_edge.gp import GPConfig  # noqa: E402
from gdm_edge.plume import parse_gas_list  # noqa: E402

METRICS = ("mse", "reward", "unique_cells", "uncertainty")


def greedy_action(env: GDMEnv) -> int:
    """Eq. 3's best one-step reward (the first of equal ones)."""
    return int(np.argmax(env.action_rewards()))


def sequence_value(env: GDMEnv, seq, cov: np.ndarray) -> float:
    """Summed Eq. 3 reward of the moves ``seq`` from the current state, with the posterior
    covariance ``cov`` held (the length scale in use): each fresh cell's variance conditioned on
    the fresh cells before it on the path, −4β² for a revisit or a blocked move."""
    grid, noise, penalty = env.grid, env.gp.config.noise, env.gp.config.revisit_penalty
    cell, total, fresh, seen = env.cell, 0.0, [], set()
    for a in seq:
        t, blocked = grid.move(cell, a)
        if blocked or env.visited[t] or t in seen:
            total += penalty
        else:
            u = grid.index(t)
            v = cov[u, u]
            if fresh:
                s = cov[fresh, u]
                v -= s @ np.linalg.solve(cov[np.ix_(fresh, fresh)] + noise * np.eye(len(fresh)), s)
            total += max(float(v), 0.0)
            fresh.append(u)
            seen.add(t)
        cell = t
    return total


def lookahead_action(env: GDMEnv, depth: int) -> int:
    """First move of the action sequence of ``depth`` moves with the largest summed reward."""
    cov = env.gp.covariance()
    best, best_a = -np.inf, 0
    for seq in itertools.product(range(4), repeat=depth):
        total = sequence_value(env, seq, cov)
        if total > best + 1e-12:
            best, best_a = total, seq[0]
    return best_a


def episodes_of(act, gas: str, episodes: int, seed: int, gp_mode: str = "fit",
                mean_weight: float = 0.0) -> tuple[dict, float]:
    """``act(env, k) -> action`` over episodes ``(seed, k)``, k < ``episodes``: (mean, std) of each
    metric, and the wall time (the env's reward is σ² + ``mean_weight``·μ², Eq. 3 at 0)."""
    env = GDMEnv(EnvConfig(gp=GPConfig(mode=gp_mode, mean_weight=mean_weight)), gas)
    rows = []
    t0 = time.perf_counter()
    for k in range(episodes):
        env.reset(seed=(seed, k))
        done = False
        while not done:
            _, _, done, info = env.step(act(env, k))
        rows.append(info)
    return {m: (float(np.mean([r[m] for r in rows])), float(np.std([r[m] for r in rows]))) for m in METRICS}, \
        time.perf_counter() - t0


def run(gas: str, episodes: int, seed: int, depth: int, gp_mode: str = "fit") -> tuple[dict, float]:
    def act(env: GDMEnv, k: int) -> int:
        return greedy_action(env) if depth <= 1 else lookahead_action(env, depth)

    return episodes_of(act, gas, episodes, seed, gp_mode)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--gas", default="very_unstable,neutral")
    ap.add_argument("--depths", default="2,3,4", help="look-ahead depths besides greedy (depth 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gp-mode", choices=("fit", "fixed"), default="fit",
                    help="the GP's length scale: 'fit' (default, as training) or 'fixed' (ℓ = 2: variance blind to the values)")
    ap.add_argument("--report", help="write the table into this Markdown file (section reward-alignment[-fixed])")
    a = ap.parse_args(argv)
    if a.report:  # before the work, not at its end
        from train.docsection import check_script_report

        check_script_report("reward_alignment", a.report)
    depths = [1] + [int(d) for d in a.depths.split(",") if d.strip()]
    t_all = time.perf_counter()
    L = ["| gas | policy | final MSE | reward | unique cells | final uncertainty | wall |", "|---|---|---|---|---|---|---|"]
    for gas in parse_gas_list(a.gas):
        for d in depths:
            r, wall = run(gas, a.episodes, a.seed, d, a.gp_mode)
            name = "greedy (depth 1)" if d == 1 else f"look-ahead depth {d}"
            L.append(f"| {gas} | {name} | {r['mse'][0]:.3f} ± {r['mse'][1]:.3f} | {r['reward'][0]:.2f} | "
                     f"{r['unique_cells'][0]:.1f} | {r['uncertainty'][0]:.3f} | {wall:.0f} s |")
            print(L[-1], flush=True)
    if a.report:
        from train.docsection import replace_section

        cmd = " ".join(["python scripts/reward_alignment.py", *(argv if argv is not None else sys.argv[1:])])
        title = "## Does a better optimiser of the reward map better? (issues 3 and 7" + \
            (")" if a.gp_mode == "fit" else f"; GP mode '{a.gp_mode}')")
        body = [title, "",
                f"Command: `{cmd}`; gdm-edge {__version__}, Python {platform.python_version()}; {a.episodes} episodes "
                f"per row, seeds (seed {a.seed}, k) as gdm-eval's, numpy GDMEnv (GP mode '{a.gp_mode}', no obstacle); "
                f"greedy here breaks ties by the first action; total wall time {time.perf_counter() - t_all:.0f} s.",
                "", *L, ""]
        name = "reward-alignment" + ("" if a.gp_mode == "fit" else f"-{a.gp_mode}")
        replace_section(a.report, name, "\n".join(body), title="Results")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
