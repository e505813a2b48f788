"""How low can any 77-move path take the final MSE?  A hindsight oracle, against random's / 3.

Issue 7 asks the learnt policy for a final MSE at most a third of the random walk's.  No learnt or
greedy policy here has reached it on more than 1 of 6 types (docs/training.md).  To tell "the
policies fall short" from "no path of this budget gets there", this searches the paths directly.
The planner is given the ground-truth field, which no robot has.

The oracle is a beam search over paths from the start cell.  A state is (cell, visited cells, GP):
the same GP as the environment's map (``IncrementalGP``, GP mode as configured, 'fit' by
default).  Each of the ``width`` kept states is expanded by its 4 moves.  A move into a fresh cell
senses the true concentration there, and a blocked move or a revisit stays unsensed.  The children
are ranked by the MSE of their map against the truth (``final_metrics``, free cells), equal states
are merged, and the ``width`` best are kept.  After ``budget`` moves, the best final MSE is the
episode's oracle value.

It is a heuristic search, not an exact optimum.  Its MSE is therefore an achieved value, an upper
bound on the best path's: a path this good exists.  The tests hold it equal to exhaustive search
on small grids.  Where even this oracle stays above random / 3, that is strong evidence that the
target is out of reach for any policy that, unlike the oracle, cannot see the field.  Where it is
far below, the target is reachable in principle, and the gap is what a policy does not know.

The oracle runs on episode k = 0 … n−1, on the field of (seed, k), which is the one gdm-eval's
test episode k draws; the script checks this against the batched environment.  On the same
episodes, the experiment's own evaluation tasks are run again: the type-specific learnt policy,
greedy and random, as cached in ``EXPERIMENT/results.json`` but with n episodes.  So every column
is paired.

    python scripts/path_oracle.py [EXPERIMENT] [--episodes 30] [--width 32] [--gas all]
        [--env plain,obstacle] [--workers N] [--report docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdm_edge import __version__  # noqa: E402
from gdm_edge.env import EnvConfig, GDMEnv, final_metrics  # noqa: E402
from gdm_edge.gp import GPConfig, IncrementalGP  # noqa: E402
from gdm_edge.grid import Cell, Grid  # noqa: E402
from gdm_edge.plume import parse_gas_list  # noqa: E402
from train.experiment import ENVS  # noqa: E402  ('plain' / 'obstacle', as the experiment names them)

def beam_search(grid: Grid, gp_config: GPConfig, truth: np.ndarray, start: Cell, budget: int,
                width: int) -> tuple[float, list[int]]:
    """``(final MSE, actions)`` of the best path found by a beam of ``width`` states ranked by the
    map's MSE against ``truth`` (see the module docstring)."""
    free = grid.free_mask()
    gp = IncrementalGP(grid.coords(), gp_config, max_obs=budget + 1)
    gp.observe(grid.index(start), truth[start])
    visited = frozenset([start])
    mse0 = final_metrics(gp.mean, gp.var, truth, free)[0]
    beam = [(mse0, start, visited, gp, [])]
    for _ in range(budget):
        children: dict[tuple, tuple] = {}
        for mse, cell, seen, g, acts in beam:
            moves = [(a, grid.move(cell, a)[0]) for a in range(4)]
            fresh = [(a, t) for a, t in moves if t not in seen]
            for a, t in fresh or moves:  # a revisit or a blocked move only where no fresh cell is next
                if t in seen:
                    key = (t, seen)
                    if key not in children or mse < children[key][0]:
                        children[key] = (mse, t, seen, g, acts + [a])
                    continue
                s2 = seen | {t}
                key = (t, s2)
                if key in children:
                    continue  # same cell set, same map: the first found is as good
                g2 = g.copy()
                g2.observe(grid.index(t), truth[t])
                children[key] = (final_metrics(g2.mean, g2.var, truth, free)[0], t, s2, g2, acts + [a])
        ranked = sorted(children.values(), key=lambda c: c[0])  # stable: ties keep expansion order
        beam = ranked[:width]
    best = beam[0]
    return float(best[0]), best[4]


def oracle_episodes(env_name: str, gas: str, episodes: int, seed: int, width: int) -> dict:
    """The oracle on episodes (seed, k), k < ``episodes``, in the default environment (``env_name``
    says whether the obstacle is in it): per-episode MSE and unique cells, and the wall time."""
    cfg = EnvConfig(obstacle=ENVS[env_name])
    env = GDMEnv(cfg, gas)
    t0 = time.perf_counter()
    mse, cells, fields = [], [], []
    for k in range(episodes):
        env.reset(seed=(seed, k))
        m, acts = beam_search(env.grid, cfg.gp, env.truth, env.cell, cfg.budget, width)
        for a in acts:  # replay in the environment itself: the oracle's path, scored by its metrics
            _, _, done, info = env.step(a)
        if not done or abs(info["mse"] - m) > 1e-9 * max(1.0, m):  # not an assert: python -O strips those
            raise RuntimeError(f"episode {k}: the beam's MSE {m!r} is not the environment's {info['mse']!r}")
        mse.append(info["mse"])
        cells.append(info["unique_cells"])
        fields.append(env.truth.ravel().copy())
    return {"env": env_name, "gas": gas, "mse": mse, "unique_cells": cells,
            "fields": np.stack(fields), "wall_s": time.perf_counter() - t0}


def cached_specs(results: dict, env_name: str, gas: str,
                 policies: tuple[str, ...] = ("ours", "greedy", "random")) -> dict[str, dict]:
    """The experiment's evaluation specs on ``gas`` of ``policies``: 'ours' is the type-specific
    learnt policy, the others baselines by name."""
    tasks = results["tasks"]
    out = {}
    for name in policies:
        pol = f"trained:{gas}" if name == "ours" else name
        key = f"eval/{env_name}/{pol}/{gas}"
        if key not in tasks:
            raise SystemExit(f"path_oracle: {key} is not in the experiment's results")
        out[name] = tasks[key]["task"]
    return out


def policy_run(spec: dict, episodes: int, on_batch=None):
    """A cached evaluation task run again over its first ``episodes`` episodes: its ``EvalResult``
    (``on_batch`` as ``evaluate``'s)."""
    import torch

    from train.experiment import run_eval

    torch.set_num_threads(1)  # as the experiment's tasks ran, so the float64 GP rounds the same
    return run_eval({**spec, "episodes": episodes, "batch": min(episodes, int(spec.get("batch", 250)))},
                    on_batch=on_batch)


def policy_episodes(spec: dict, episodes: int) -> np.ndarray:
    """Per-episode final MSE of ``policy_run``."""
    return policy_run(spec, episodes).per_episode["mse"]


def batched_fields(env_name: str, gas: str, episodes: int, seed: int) -> np.ndarray:
    """Test episode k's ground truth as gdm-eval's batched environment draws it."""
    import torch

    from train.batched_env import BatchedGDMEnv

    env = BatchedGDMEnv(EnvConfig(obstacle=ENVS[env_name]), gas, episodes, dtype=torch.float64)  # as gdm-eval
    env.reset([(seed, k) for k in range(episodes)])
    return env.truth.cpu().numpy().reshape(episodes, -1)


def experiment_args(experiment: str, env_list: str, prog: str) -> tuple[list[str], dict]:
    """``(environments, results)`` of the command line's experiment folder and ``--env`` list; a bad
    one ends the command with one line."""
    envs = [e.strip() for e in env_list.split(",") if e.strip()]
    bad = [e for e in envs if e not in ENVS]
    if bad or not envs:
        raise SystemExit(f"{prog}: unknown --env {(bad or [env_list])[0]!r} (plain, obstacle)")
    res_path = Path(experiment) / "results.json"
    if not res_path.is_file():
        raise SystemExit(f"{prog}: no {res_path}")
    return envs, json.loads(res_path.read_text())


def paired(d: np.ndarray) -> str:
    half = 1.96 * float(np.std(d, ddof=1)) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    return f"{float(np.mean(d)):+.3f} ± {half:.3f}"


def run_cell(args: tuple) -> dict:
    env_name, gas, episodes, seed, width, specs = args
    import torch

    torch.set_num_threads(1)
    o = oracle_episodes(env_name, gas, episodes, seed, width)
    if not np.allclose(o["fields"], batched_fields(env_name, gas, episodes, seed), rtol=1e-12, atol=1e-12):
        raise SystemExit(f"path_oracle: {env_name}/{gas}: the numpy and batched environments drew other fields")
    t0 = time.perf_counter()
    pol = {name: policy_episodes(spec, episodes) for name, spec in specs.items()}
    return {"env": env_name, "gas": gas, "oracle": np.array(o["mse"]), "oracle_cells": float(np.mean(o["unique_cells"])),
            "oracle_wall_s": o["wall_s"], "policies_wall_s": time.perf_counter() - t0, **pol}


def table(rows: list[dict]) -> list[str]:
    L = ["| gas | oracle path (cells) | ours | greedy | random | random / 3 | oracle − random / 3 (95 %) | ours − oracle (95 %) | oracle wall |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        o, ours, g, rnd = r["oracle"], r["ours"], r["greedy"], r["random"]
        L.append(f"| {r['gas']} | {o.mean():.3f} ({r['oracle_cells']:.1f}) | {ours.mean():.3f} | {g.mean():.3f} | "
                 f"{rnd.mean():.3f} | {rnd.mean() / 3:.3f} | {paired(o - rnd / 3)} | {paired(ours - o)} | "
                 f"{r['oracle_wall_s']:.0f} s |")
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", nargs="?", default="docs/experiments/paper_best",
                    help="experiment folder whose cached evaluations give the policies' columns")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--width", type=int, default=32, help="beam width (states kept per move)")
    ap.add_argument("--gas", default="all")
    ap.add_argument("--env", default="plain,obstacle")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--report", help="write the tables into this Markdown file (section path-oracle)")
    a = ap.parse_args(argv)
    if a.report:  # before the work, not at its end
        from train.docsection import check_script_report

        check_script_report("path_oracle", a.report)
    if a.episodes < 2 or a.width < 1:
        raise SystemExit("path_oracle: --episodes must be >= 2 and --width >= 1")
    envs, results = experiment_args(a.experiment, a.env, "path_oracle")
    seed = int(results["config"]["seed"])
    gases = parse_gas_list(a.gas)
    jobs = [(e, g, a.episodes, seed, a.width, cached_specs(results, e, g)) for e in envs for g in gases]
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, a.workers)) as pool:
        for r in pool.map(run_cell, jobs):
            rows.append(r)
            print(table([r])[-1], flush=True)
    wall = time.perf_counter() - t0
    cmd = " ".join(["python scripts/path_oracle.py", *(argv if argv is not None else sys.argv[1:])])
    body = ["## How low can any path take the MSE? A hindsight oracle (issue 7)", "",
            f"Command: `{cmd}`. The experiment is `{a.experiment}`, with seed {seed} and test episodes k = 0 … {a.episodes - 1} "
            f"on the fields of (seed, k); the script checks that they match gdm-eval's. The beam width is {a.width}, and "
            f"GP mode 'fit' as in training. gdm-edge {__version__}, Python {platform.python_version()}, {date.today()}; "
            f"total wall time {wall:.0f} s ({a.workers} workers).",
            "",
            "What the columns are:",
            "- **Oracle path:** a beam search over 77-move paths that sees the true field and keeps the paths whose GP "
            "map has the lowest MSE (`scripts/path_oracle.py`). No policy can see the field, so this is a bound on how "
            "far any path gets, not a policy. Its search is heuristic: a path this good exists, and a better one may.",
            "- **ours, greedy, random:** the experiment's cached evaluations of the type-specific learnt policy and "
            "the baselines, rerun on the same episodes.",
            "- The differences are paired per episode: mean ± 1.96·sd/√n.",
            ""]
    for e in envs:
        body += [f"**{'No obstacle' if e == 'plain' else 'With obstacle'}** (mean final MSE over {a.episodes} episodes)", "",
                 *table([r for r in rows if r["env"] == e]), ""]
    for e in envs:
        er = [r for r in rows if r["env"] == e]
        under = sum(r["oracle"].mean() <= r["random"].mean() / 3 for r in er)
        body.append(f"{e}: the oracle's mean MSE is at most random / 3 on **{under}/{len(er)}** types; "
                    f"the learnt policy's on {sum(r['ours'].mean() <= r['random'].mean() / 3 for r in er)}/{len(er)}.")
    print("\n".join(body))
    if a.report:
        from train.docsection import replace_section

        replace_section(a.report, "path-oracle", "\n".join(body), title="Results")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
