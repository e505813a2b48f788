"""Generate the learnt-policy section of docs/RESULTS.md: train with gdm-train, then score the
model next to greedy and random with gdm-eval on the same test episodes.

    python scripts/results_training.py --config fast --gas neutral --episodes 1000 --seed 0 --out runs/results_fast_neutral
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path

from gdm_edge import __version__
from train.docsection import replace_section


def run_json(cmd: list[str]) -> dict:
    p = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="fast")
    ap.add_argument("--gas", default="neutral")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--test-episodes", type=int, default=1000)
    ap.add_argument("--out", default="runs/results_fast_neutral")
    ap.add_argument("--report", default="docs/RESULTS.md")
    a = ap.parse_args()
    t0 = time.perf_counter()
    train_cmd = ["gdm-train", "--config", a.config, "--gas", a.gas, "--episodes", str(a.episodes), "--seed", str(a.seed),
                 "--out", a.out, "--json", "--no-progress"]
    tr = run_json(train_cmd)
    model = str(Path(a.out) / "model.pt")
    rows = []
    for pol in (model, "greedy", "random", "lawnmower", "limit"):
        r = run_json(["gdm-eval", "--policy", pol, "--gas", a.gas, "--episodes", str(a.test_episodes), "--seed",
                      str(a.seed), "--json", "--no-progress"])
        rows.append(("gdm-net (learnt)" if pol == model else pol, r))
    wall = time.perf_counter() - t0
    m = {name: r["metrics"] for name, r in rows}
    ours, greedy, rnd = m["gdm-net (learnt)"], m["greedy"], m["random"]
    L = [f"## Learnt policy: `{a.config}` preset on `{a.gas}` (issue 3)", "",
         f"Command: `python scripts/results_training.py --config {a.config} --gas {a.gas} --episodes {a.episodes} "
         f"--seed {a.seed}` = `{' '.join(train_cmd)}`, then `gdm-eval --policy P --gas {a.gas} --episodes "
         f"{a.test_episodes} --seed {a.seed}` for each row (same test episodes; disjoint from the training plumes). "
         f"gdm-edge {__version__}, Python {platform.python_version()}.",
         f"Training: {tr['episodes']} episodes, {tr['env_steps']} env steps, {tr['updates']} updates, "
         f"**{tr['wall_s']:.0f} s** ({tr['env_steps_per_s']} env-steps/s); whole script {wall:.0f} s.", "",
         "| policy | reward | unique cells | final MSE | final uncertainty |", "|---|---|---|---|---|"]
    for name, r in rows:
        x = r["metrics"]
        L.append(f"| {name} | {x['reward']['mean']:.2f} ± {x['reward']['std']:.2f} | {x['unique_cells']['mean']:.1f} ± "
                 f"{x['unique_cells']['std']:.1f} | {x['mse']['mean']:.3f} ± {x['mse']['std']:.3f} | "
                 f"{x['uncertainty']['mean']:.3f} ± {x['uncertainty']['std']:.3f} |")
    o, g, rr = ours["mse"]["mean"], greedy["mse"]["mean"], rnd["mse"]["mean"]
    L += ["", f"Against the issue's targets: MSE ≤ greedy's: **{'yes' if o <= g else 'no'}** ({o:.3f} vs {g:.3f}); "
          f"MSE ≤ random's / 3: **{'yes' if o <= rr / 3 else 'no'}** ({o:.3f} vs {rr / 3:.3f}); beats random on unique "
          f"cells and MSE: **{'yes' if ours['unique_cells']['mean'] > rnd['unique_cells']['mean'] and o < rr else 'no'}**; "
          f"reward above greedy's: **{'yes' if ours['reward']['mean'] > greedy['reward']['mean'] else 'no'}**."]
    replace_section(a.report, f"training-{a.config}-{a.gas}", "\n".join(L), title="Results")
    print(f"wrote {a.report} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
