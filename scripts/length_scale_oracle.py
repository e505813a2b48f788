"""How much of each policy's final MSE is the map's choice of length scale?

The final map is the GP posterior mean with the candidate length scale of highest marginal
likelihood ('fit', docs/gp.md).  That choice is made from the samples alone.  This script reruns
the experiment's cached evaluations: the type-specific learnt policy, greedy, random and the
lawnmower, on the same test episodes.  It scores each episode's samples with four maps:
- **fit:** the one in use. This is the experiment's own metric; it is checked against the cache.
- **LOO ℓ:** each episode's candidate of least leave-one-out error on its samples. Like the fit, it
  sees the samples only, so a map could use it.
- **best ℓ per type:** the one candidate ℓ with the lowest mean MSE over this policy's episodes of
  this gas type, as if the map's ℓ had been tuned for the type.
- **best ℓ per episode:** each episode's best candidate, in hindsight (the truth in view). It is a
  bound on what any choice among the candidates gives.
The samples are the same in all three; only the map changes.  If random / 3 is met under one map and
not another, the issue 7 target depends on the map, not only on where the policy samples.

    python scripts/length_scale_oracle.py [EXPERIMENT] [--episodes 1000] [--gas all]
        [--env plain,obstacle] [--workers N] [--report docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from gdm_edge import __version__  # noqa: E402
from gdm_edge.plume import parse_gas_list  # noqa: E402
from path_oracle import cached_specs, experiment_args, policy_run  # noqa: E402

POLICIES = ("ours", "greedy", "random", "lawnmower")
MAPS = ("fit", "loo", "type", "episode")
VERDICT_MAPS = ("fit", "type", "episode")
"""The maps the random / 3 verdict is given under: not the leave-one-out one, which wrecks random's
clustered samples (so "under a third of random" there says nothing of the policy)."""


def loo_errors(K: np.ndarray, noise: float, idx: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``[C]``: the mean squared leave-one-out error of each candidate's GP at the sensed cells
    ``idx`` with values ``y`` (Rasmussen & Williams Eq. 5.12: r_i = [K⁻¹y]_i / [K⁻¹]_ii, K = K_VV + σn²I)."""
    out = np.empty(len(K))
    for c in range(len(K)):
        Kinv = np.linalg.inv(K[c][np.ix_(idx, idx)] + noise * np.eye(len(idx)))
        out[c] = np.mean((Kinv @ y / np.diag(Kinv)) ** 2)
    return out


def loo_choice(env) -> np.ndarray:
    """``[B]``: per finished episode of a ``BatchedGDMEnv``, the candidate of least leave-one-out error
    on its own samples (first on ties).  It uses the samples only, as the likelihood fit does."""
    K, vis, truth = env.K.cpu().numpy(), env.visited.cpu().numpy(), env.truth.cpu().numpy()
    return np.array([int(np.argmin(loo_errors(K, env.noise, np.flatnonzero(vis[b]), truth[b, vis[b]])))
                     for b in range(env.B)])


def maps_of(mse_fit: np.ndarray, by_ell: np.ndarray, loo: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode final MSE under each map: the fitted ℓ's (the metric), the leave-one-out choice's
    (``loo``, a candidate index per episode), the one ℓ best on average over these episodes, and
    each episode's own best ℓ."""
    return {"fit": mse_fit, "loo": by_ell[np.arange(len(by_ell)), loo],
            "type": by_ell[:, int(np.argmin(by_ell.mean(0)))], "episode": by_ell.min(1)}


def run_cell(args: tuple) -> dict:
    env_name, gas, episodes, specs = args
    out = {"env": env_name, "gas": gas}
    for name, spec in specs.items():
        by_ell: list[np.ndarray] = []
        loo: list[np.ndarray] = []
        cands: list[tuple[float, ...]] = []

        def read(env) -> None:  # each finished batch: every candidate's MSE, and the LOO choice
            by_ell.append(env.candidate_mse().cpu().numpy().astype(np.float64))
            loo.append(loo_choice(env))
            cands.append(env.config.gp.length_scales())  # the candidates of the policy's own environment

        r = policy_run(spec, episodes, on_batch=read)
        by = np.concatenate(by_ell)
        out[name] = {"maps": maps_of(r.per_episode["mse"], by, np.concatenate(loo)),
                     "type_ell_index": int(np.argmin(by.mean(0))), "ells": cands[0]}
    return out


def cell_text(r: dict) -> list[str]:
    """One table row per policy."""
    rnd = r["random"]["maps"]
    rows = []
    for name in POLICIES:
        m = r[name]["maps"]
        under = " · ".join("**≤**" if m[k].mean() <= rnd[k].mean() / 3 else "no" for k in VERDICT_MAPS)
        rows.append(f"| {r['gas']} | {name} | {m['fit'].mean():.3f} | {m['loo'].mean():.3f} | {m['type'].mean():.3f} "
                    f"(ℓ = {r[name]['ells'][r[name]['type_ell_index']]:g}) | {m['episode'].mean():.3f} | "
                    + (f"{under} |" if name == "ours" else "|"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", nargs="?", default="docs/experiments/paper_best")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--gas", default="all")
    ap.add_argument("--env", default="plain,obstacle")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--report", help="write the tables into this Markdown file (section length-scale-oracle)")
    a = ap.parse_args(argv)
    if a.report:  # before the work, not at its end
        from train.docsection import check_script_report

        check_script_report("length_scale_oracle", a.report)
    if a.episodes < 2:
        raise SystemExit("length_scale_oracle: --episodes must be >= 2")
    envs, results = experiment_args(a.experiment, a.env, "length_scale_oracle")
    gases = parse_gas_list(a.gas)
    jobs, cached = [], {}
    for e in envs:
        for g in gases:
            specs = cached_specs(results, e, g, POLICIES)
            for name, spec in specs.items():
                task = results["tasks"][f"eval/{e}/{'trained:' + g if name == 'ours' else name}/{g}"]
                if a.episodes == spec["episodes"]:  # the whole evaluation again: its mean must be the cached one
                    cached[e, g, name] = task["result"]["metrics"]["mse"]["mean"]
            jobs.append((e, g, a.episodes, specs))
    t0 = time.perf_counter()
    rows, equal, checked = [], 0, 0
    with ProcessPoolExecutor(max_workers=max(1, a.workers)) as pool:
        for r in pool.map(run_cell, jobs):
            for name in POLICIES:
                c = cached.get((r["env"], r["gas"], name))
                if c is None:
                    continue
                got, checked = float(r[name]["maps"]["fit"].mean()), checked + 1
                if abs(got - c) > 1e-2 * abs(c):  # as paired_compare: float32 near-ties may move a path, not more
                    raise SystemExit(f"length_scale_oracle: {r['env']}/{name}/{r['gas']}: rerun MSE {got:.6f} is not "
                                     f"the cached {c:.6f}")
                equal += abs(got - c) <= 1e-9 * abs(c)
            rows.append(r)
            print(r["env"], r["gas"], {n: round(float(r[n]["maps"]["fit"].mean()), 3) for n in POLICIES}, flush=True)
    wall = time.perf_counter() - t0
    ells = sorted({x for r in rows for name in POLICIES for x in r[name]["ells"]})
    cmd = " ".join(["python scripts/length_scale_oracle.py", *(argv if argv is not None else sys.argv[1:])])
    body = ["## How much of the MSE is the map's length scale? (issue 7)", "",
            f"Command: `{cmd}`. The experiment is `{a.experiment}`, and its cached evaluations are rerun on test "
            f"episodes 0 … {a.episodes - 1} of seed {results['config']['seed']}"
            + (f"; the rerun mean equals the cached one (relative 1e-9) in {equal} of {checked} evaluations, and "
               "the run is refused beyond a relative 0.01" if checked else "")
            + f". The candidate length scales are {', '.join(f'{x:g}' for x in ells)} cells. gdm-edge {__version__}, "
            f"Python {platform.python_version()}, {date.today()}; total wall time {wall:.0f} s ({a.workers} workers).",
            "",
            "Each row scores one policy's samples, the same in every column, with four maps:",
            "- **fit:** the map in use, the experiment's own metric.",
            "- **LOO ℓ:** each episode's candidate of least leave-one-out error on its own samples. Like the fit, it "
            "uses the samples alone.",
            "- **best ℓ for the type:** the one candidate with the lowest mean MSE over this policy's episodes.",
            "- **best ℓ per episode:** each episode's best candidate, chosen with the truth in view.",
            "",
            "The last column says, for the learnt policy, whether its mean is at most random's / 3 under each map "
            "(fit · type · episode), random's samples being scored with the same kind of map. It is not given for the "
            "leave-one-out map, which wrecks random's clustered samples.", ""]
    for e in envs:
        er = [r for r in rows if r["env"] == e]
        body += [f"**{'No obstacle' if e == 'plain' else 'With obstacle'}** (mean final MSE)", "",
                 "| gas | policy | fit | LOO ℓ | best ℓ for the type | best ℓ per episode | ours ≤ random / 3 (fit · type · episode) |",
                 "|---|---|---|---|---|---|---|"]
        for r in er:
            body += cell_text(r)
        counts = {k: sum(r["ours"]["maps"][k].mean() <= r["random"]["maps"][k].mean() / 3 for r in er) for k in VERDICT_MAPS}
        body += ["", f"{e}: ours ≤ random / 3 on **{counts['fit']}/{len(er)}** types with the fitted map, "
                 f"**{counts['type']}/{len(er)}** with each policy's best ℓ for the type, **{counts['episode']}/{len(er)}** "
                 "with each episode's best ℓ.", ""]
    print("\n".join(body))
    if a.report:
        from train.docsection import replace_section

        replace_section(a.report, "length-scale-oracle", "\n".join(body), title="Results")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
