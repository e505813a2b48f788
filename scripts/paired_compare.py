"""Paired comparison of a finished gdm-experiment: is "ours vs greedy" a real difference?

The experiment's cache keeps only each cell's mean and std; the targets compare
means.  Every policy is scored on the same fields (test episode k uses the plume
of (seed, k)), so the per-episode differences are paired: their mean and a 95 %
interval (mean ± 1.96·sd/√n, normal approximation, n = the test episodes) say
whether a gap between two means is larger than the episode-to-episode spread.

For every environment and gas this re-runs the cached evaluation tasks of the
type-specific policy, the all-types policy, greedy and random (``run_eval``, the
experiment's own code), checks that each re-run reproduces the cached mean MSE,
and reports per-episode MSE differences: ours − greedy, all-types − greedy, and
ours − random / 3 (the issues' second target).  Nothing is trained.

    python scripts/paired_compare.py docs/experiments/paper [--report docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import json
import math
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
from train.docsection import check_script_report, replace_section  # noqa: E402
from train.experiment import cpu_cores, run_eval  # noqa: E402
from train.experiment_report import ENV_TITLE  # noqa: E402

SECTION = "paired"
WITHIN = 1.05
"""Issue 7's target for the all-types policy: its MSE at most this times the type-specific one's."""
Z95 = 1.959963984540054


def paired(d: np.ndarray) -> dict:
    """Mean of the paired differences ``d``, its 95 % half-width, and the share of episodes below 0."""
    n = d.size
    return {"mean": float(d.mean()), "half": float(Z95 * d.std(ddof=1) / math.sqrt(n)),
            "below": float(np.mean(d < 0)), "n": int(n)}


def verdict(p: dict, lower: str, higher: str) -> str:
    if p["mean"] + p["half"] < 0:
        return lower
    if p["mean"] - p["half"] > 0:
        return higher
    return "not distinguishable"


def counts_line(rows: list[dict]) -> str:
    """One sentence of how many types each comparison's interval excludes a tie on (for "At a glance")."""
    n = len(rows)

    def count(key: str, sign: int) -> int:
        return sum(1 for r in rows if key in r and sign * r[key]["mean"] - r[key]["half"] > 0)

    s = (f"Paired per-episode MSE differences (`scripts/paired_compare.py`, 95 % interval): ours lower than greedy "
         f"on **{count('ours_greedy', -1)}/{n}** types, greedy lower on **{count('ours_greedy', 1)}/{n}**, the rest ties")
    if "all_greedy" in rows[0]:
        s += f"; all-types lower than greedy on **{count('all_greedy', -1)}/{n}**, greedy lower on {count('all_greedy', 1)}/{n}"
    if "all_within" in rows[0]:  # paired.json written since 2026-12-20
        s += (f"; all-types within 5 % of the type-specific policy on **{count('all_within', -1)}/{n}**, "
              f"over it on {count('all_within', 1)}/{n}")
    return s + (f"; random / 3 lower than ours on **{count('ours_random3', 1)}/{n}**, "
                f"ours lower on {count('ours_random3', -1)}/{n}.")


def cell(p: dict) -> str:
    return f"{p['mean']:+.4f} ± {p['half']:.4f}"


class TieWatch:
    """Acts as the wrapped learnt policy and counts its near-tied decisions: where the two best valid
    Q-values differ by less than ``rel`` of the best, float32 round-off (another CPU's kernels) can
    pick the other move, and the episode takes another path."""

    def __init__(self, policy, rel: float = 1e-6):
        self.policy, self.rel, self.decisions, self.near_ties = policy, rel, 0, 0
        self.name = policy.name

    def act(self, env, obs):
        q = self.policy.choice_q(env, obs)  # what the policy's act takes the argmax of
        top = q.topk(2, dim=1).values
        self.near_ties += int(((top[:, 0] - top[:, 1]) <= self.rel * top[:, 0].abs()).sum())
        self.decisions += q.shape[0]
        return q.argmax(1).to(env.device)


def rerun(spec: dict) -> tuple[np.ndarray, dict]:
    """One cached evaluation task run again (in whichever process): its per-episode final MSE, and for
    a learnt policy the count of its near-tied decisions."""
    import torch

    torch.set_num_threads(1)  # as the experiment's tasks ran (run_task), so the float64 GP rounds the same
    watches: list[TieWatch] = []

    def wrap(policy):
        watches.append(TieWatch(policy))
        return watches[-1]

    trained = spec.get("policy", "").startswith("trained:")
    mse = run_eval(spec, wrap=wrap if trained else None).per_episode["mse"]
    return mse, ({"near_ties": watches[0].near_ties, "decisions": watches[0].decisions} if watches else {})


def compare(results: dict, env: str, rtol: float, fail_rtol: float, pool=None) -> tuple[list[dict], float]:
    """The rows of one environment; the evaluations run in ``pool`` (an executor) where given, else here."""
    cfg = results["config"]
    tasks = results["tasks"]
    t0 = time.perf_counter()
    jobs = []  # (gas, key, task id, cached entry, spec), in the report's order
    for gas in cfg["gases"]:
        names = {"ours": f"trained:{gas}", "greedy": "greedy", "random": "random"}
        if cfg["train_all"]:
            names["all"] = "trained:all"
        for key, pol in names.items():
            tid = f"eval/{env}/{pol}/{gas}"
            entry = tasks.get(tid)
            if not entry or not entry.get("result"):
                raise SystemExit(f"paired_compare: error: {tid}: not in the experiment's finished tasks "
                                 "(run gdm-experiment on it first)")
            spec = dict(entry["task"])
            if "model" in spec and not Path(spec["model"]).is_absolute():
                spec["model"] = str(ROOT / spec["model"])
            jobs.append((gas, key, tid, entry, spec))
    # all of them before any check: a refusal then leaves nothing running in the pool
    runs = list((pool.map if pool is not None else map)(rerun, [j[4] for j in jobs]))
    per_gas: dict[str, tuple[dict, dict]] = {}
    for (gas, key, tid, entry, _), (m, ties) in zip(jobs, runs):
        mse, check = per_gas.setdefault(gas, ({}, {}))
        mse[key] = m
        got, cached = float(m.mean()), entry["result"]["metrics"]["mse"]["mean"]
        rel = abs(got - cached) / abs(cached)
        if rel > fail_rtol:
            raise SystemExit(f"paired_compare: error: {tid}: re-run mean MSE {got:.9g} is not the cached {cached:.9g} "
                             f"(relative {rel:.2g} > {fail_rtol:g}); the code or the model changed since it ran")
        check[key] = {"task": tid, "rerun": got, "cached": cached, "exact": rel <= rtol, **ties}
        print(f"{tid}: {time.perf_counter() - t0:.1f} s in, mean MSE {got:.6f} (cached {cached:.6f})", file=sys.stderr)
    rows = []
    for gas, (mse, check) in per_gas.items():
        row = {"gas": gas, "means": {k: float(v.mean()) for k, v in mse.items()}, "check": check,
               "ours_greedy": paired(mse["ours"] - mse["greedy"]),
               "ours_random3": paired(mse["ours"] - mse["random"] / 3)}
        if "all" in mse:
            row["all_greedy"] = paired(mse["all"] - mse["greedy"])
            # within 5 % of the type-specific MSE: mean(all) <= 1.05 mean(ours), i.e. mean(all - 1.05 ours) <= 0
            row["all_within"] = paired(mse["all"] - WITHIN * mse["ours"])
        rows.append(row)
    return rows, time.perf_counter() - t0


def reproduction(rows: list[dict], rtol: float) -> str:
    checks = [c for r in rows for c in r["check"].values()]
    off = [c for c in checks if not c["exact"]]
    s = f"Re-run mean MSE equal to the cached one (relative {rtol:g}) in {len(checks) - len(off)} of {len(checks)} evaluations"
    if off:
        s += "; not in " + "; ".join(
            f"`{c['task']}` ({c['rerun']:.6f} against {c['cached']:.6f}"
            + (f", {c['near_ties']} of {c['decisions']} decisions near-tied" if "near_ties" in c else "") + ")"
            for c in off)
    ties = [c for c in checks if c.get("near_ties")]
    s += ". Learnt-policy decisions whose two best valid Q-values are within 1e-6 (relative): "
    if not ties:
        return s + "none."
    return s + (", ".join(f"`{c['task']}` {c['near_ties']}" for c in ties) +
                "; float32 round-off on another CPU can pick the other move there, so such a cell may differ "
                "slightly from a run on another machine (greedy and random use the float64 GP and reproduce).")


def table(rows: list[dict]) -> list[str]:
    has_all = "all_greedy" in rows[0]
    head = "| gas | ours − greedy | ours lower in | verdict |"
    sep = "|---|---|---|---|"
    if has_all:
        head += " all-types − greedy | verdict |"
        sep += "---|---|"
    has_within = "all_within" in rows[0]
    if has_within:
        head += f" all-types − {WITHIN:g} × ours | verdict |"
        sep += "---|---|"
    head += " ours − random / 3 | verdict |"
    sep += "---|---|"
    L = [head, sep]
    for r in rows:
        og = r["ours_greedy"]
        line = (f"| {r['gas']} | {cell(og)} | {100 * og['below']:.0f} % of episodes | "
                f"{verdict(og, '**ours lower**', 'greedy lower')} |")
        if has_all:
            ag = r["all_greedy"]
            line += f" {cell(ag)} | {verdict(ag, '**all-types lower**', 'greedy lower')} |"
        if has_within:
            aw = r["all_within"]
            line += f" {cell(aw)} | {verdict(aw, '**within 5 %**', 'over 5 %')} |"
        o3 = r["ours_random3"]
        line += f" {cell(o3)} | {verdict(o3, '**ours lower**', 'random / 3 lower')} |"
        L.append(line)
    return L


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", metavar="DIR", help="a finished gdm-experiment --out directory")
    ap.add_argument("--report", default=str(ROOT / "docs" / "RESULTS.md"), help="Markdown file to write the section to")
    ap.add_argument("--rtol", type=float, default=1e-9, help="re-run mean MSE vs cached: reported as equal within this")
    ap.add_argument("--fail-rtol", type=float, default=0.01, help="re-run mean MSE vs cached: refused beyond this")
    ap.add_argument("--workers", type=int, default=cpu_cores(),
                    help="processes to re-run the evaluations in (default: this machine's cores; 1: in this one)")
    a = ap.parse_args(argv)
    check_script_report("paired_compare", a.report)  # before the work, not at its end
    exp = Path(a.experiment)
    if not (exp / "results.json").is_file():
        raise SystemExit(f"paired_compare: error: {exp / 'results.json'}: not found (a gdm-experiment --out directory?)")
    results = json.loads((exp / "results.json").read_text())
    cfg = results["config"]
    t0 = time.perf_counter()
    out, L = {}, []
    pool = ProcessPoolExecutor(max_workers=a.workers) if a.workers > 1 else None
    try:
        envs = {env: compare(results, env, a.rtol, a.fail_rtol, pool) for env in cfg["environments"]}
    finally:
        if pool is not None:
            pool.shutdown()
    for env, (rows, wall) in envs.items():
        out[env] = {"rows": rows, "wall_s": round(wall, 1)}
        L += [f"### {ENV_TITLE[env]}", "",
              f"Final MSE, per-episode differences (mean ± 95 % half-width over {rows[0]['ours_greedy']['n']} "
              f"paired test episodes; negative: the first policy maps better); re-run wall time {wall:.0f} s.", ""]
        L += table(rows) + ["", reproduction(rows, a.rtol), ""]
    wall = time.perf_counter() - t0
    (exp / "paired.json").write_text(json.dumps({"experiment": str(a.experiment), "wall_s": round(wall, 1),
                                                 "environments": out}, indent=1) + "\n")
    cmd = f"python scripts/paired_compare.py {a.experiment}"
    head = [f"## Paired comparison: experiment `{cfg['name']}` (issues 3 and 7)", "",
            f"Command: `{cmd}` (writes `{a.experiment}/paired.json`); it re-runs the cached evaluations of "
            f"`{a.experiment}/results.json` (type-specific, all-types, greedy, random; seed {cfg['seed']}, "
            f"{cfg['test_episodes']} test episodes, test episode k on the field of (seed, k)), checks each mean MSE "
            f"against the cache (refused beyond a relative {a.fail_rtol:g}), and compares the policies episode by episode: "
            "mean difference ± 1.96·sd/√n. A verdict names the lower policy where the interval excludes 0. "
            f"The all-types column tests issue 7's target (its mean MSE at most {WITHIN:g}× the type-specific "
            f"policy's) on the paired differences all − {WITHIN:g} · ours. "
            f"gdm-edge {__version__}, Python {platform.python_version()}, {date.today().isoformat()}; "
            f"total wall time {wall:.0f} s ({a.workers} worker{'s' if a.workers > 1 else ''}).", ""]
    replace_section(a.report, f"{SECTION}-{cfg['name']}", "\n".join(head + L))
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
