"""Would a reward that values the gas itself map better?  Greedy on ``σ²(u) + λ·μ(u)²``.

Eq. 3 scores a move by the posterior variance σ² of the cell entered, which with the fitted
length scale barely depends on what was measured (scripts/reward_alignment.py: a better
optimiser of it does not map better).  ``σ² + λ·μ²`` adds the squared posterior mean — at
λ = 1 it is the expected squared concentration E[f(u)²] — so the robot is also drawn to where
the gas is.  One-step greedy on it (a revisit or a blocked move scores −4β², as Eq. 3; ties to
the first action) for each λ, beside a uniform random walk over the valid moves, on the same
episodes ``(seed, k)`` of the numpy ``GDMEnv`` (GP mode 'fit', no obstacle): the final MSE and
a third of the random walk's on those episodes (the issues' target).

    python scripts/reward_criteria.py [--episodes 200] [--lambdas 0,0.25,1,4] [--gas all]
        [--report docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdm_edge import __version__  # noqa: E402
from gdm_edge.env import GDMEnv  # noqa: E402
from gdm_edge.plume import parse_gas_list  # noqa: E402
from scripts.reward_alignment import episodes_of  # noqa: E402

RANDOM_STREAM = 0x4A9D  # the random walk's moves: episode_rng-style per-episode stream (seed, k, RANDOM_STREAM)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--gas", default="all")
    ap.add_argument("--lambdas", default="0,0.25,1,4")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", help="write the table into this Markdown file (section reward-criteria)")
    a = ap.parse_args(argv)
    if a.report:  # before the work, not at its end
        from train.docsection import check_script_report

        check_script_report("reward_criteria", a.report)
    lams = [float(x) for x in a.lambdas.split(",")]
    t_all = time.perf_counter()
    head = ["gas", "random walk", "random / 3"] + [f"λ = {lam:g}" + (" (Eq. 3 greedy)" if lam == 0 else "") for lam in lams]
    L = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    under = {lam: 0 for lam in lams}
    gases = parse_gas_list(a.gas)
    for gas in gases:
        rngs: dict[int, np.random.Generator] = {}

        def walk(env: GDMEnv, k: int) -> int:
            rng = rngs.setdefault(k, np.random.default_rng((a.seed, k, RANDOM_STREAM)))
            return int(rng.choice(np.flatnonzero(env.valid_actions())))

        rnd, _ = episodes_of(walk, gas, a.episodes, a.seed)
        third = rnd["mse"][0] / 3
        cells = [gas, f"{rnd['mse'][0]:.3f}", f"{third:.3f}"]
        for lam in lams:
            # GDMEnv's own reward with gp.mean_weight = λ (λ = 0: Eq. 3)
            r, _ = episodes_of(lambda env, k: int(np.argmax(env.action_rewards())), gas, a.episodes, a.seed,
                               mean_weight=lam)
            under[lam] += r["mse"][0] <= third
            mark = "**" if r["mse"][0] <= third else ""
            cells.append(f"{mark}{r['mse'][0]:.3f}{mark} ({r['unique_cells'][0]:.1f} cells)")
        L.append("| " + " | ".join(cells) + " |")
        print(L[-1], flush=True)
    L += ["", "Final MSE (mean over the episodes; in brackets the unique cells visited); bold: at or under a third of "
          "the random walk's. Under random / 3 on " + ", ".join(f"λ = {lam:g}: **{under[lam]}/{len(gases)}**"
                                                           for lam in lams) + "."]
    print(L[-1])
    if a.report:
        from train.docsection import replace_section

        cmd = " ".join(["python scripts/reward_criteria.py", *(argv if argv is not None else sys.argv[1:])])
        body = ["## Would a reward that values the gas map better? (issues 3 and 7)", "",
                f"Command: `{cmd}`; gdm-edge {__version__}, Python {platform.python_version()}; {a.episodes} episodes "
                f"per cell, seeds (seed {a.seed}, k) as gdm-eval's, numpy GDMEnv (GP mode 'fit', no obstacle); one-step "
                f"greedy on σ² + λ·μ² (ties to the first action); total wall time {time.perf_counter() - t_all:.0f} s.",
                "", *L, ""]
        replace_section(a.report, "reward-criteria", "\n".join(body), title="Results")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
