"""Which validated snapshot should the all-types policy keep?  Model-selection criteria, scored on test.

A training with ``validate_every`` keeps the snapshot of the lowest mean validation MSE over its
validation episodes, whose gas types are mixed.  The stable types' MSE is about four times the
very unstable type's, so that mean mostly ranks snapshots by the stable types; the all-types
policy then loses to greedy on the unstable types (RESULTS.md, "Experiment `paper` across
seeds").  This study takes the snapshots of trainings run with ``--keep-snapshots`` and:

1. scores every snapshot on the validation fields (``(VALID_STREAM, seed, k)``, as the trainer;
   the first ``--trainer-episodes`` of them are the trainer's own), per gas type, and greedy on
   the same fields;
2. lets each criterion pick one snapshot (the earliest on a tie, as the trainer):
   ``mse`` (the trainer's default: mean MSE over the episodes), ``type-mean`` (mean over the types
   of each type's mean MSE), ``geomean`` (geometric mean over the types, the trainer's
   ``select_by = "mse_geomean"``: it ranks as the geometric mean of MSE / greedy's, with no greedy
   run needed), ``worst-ratio`` (the largest MSE / greedy's
   over the types), and ``last`` (no selection, the paper's);
3. scores each picked snapshot and greedy on the test fields ``(seed, k)`` of gdm-experiment,
   ``--test-episodes`` per type, and counts the types where the pick's MSE is at or under greedy's.

Results are cached in ``--out``/results.json (a rerun re-renders; ``--no-eval`` refuses to
evaluate anything missing).

    python scripts/selection_study.py RUN_DIR [RUN_DIR ...] --out DIR [--validate-episodes 1200]
        [--trainer-episodes 200] [--test-episodes 1000] [--workers 2] [--report docs/RESULTS.md]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from train.dqn import mse_geomean  # noqa: E402
from train.experiment import file_sha256  # noqa: E402

CRITERIA = ("mse", "type-mean", "geomean", "worst-ratio")


def criterion_score(name: str, per_episode_mse: np.ndarray, gas_of: list[str], greedy: dict[str, float]) -> float:
    """A snapshot's score under criterion ``name`` (lower is better) from its validation episodes'
    MSE and their gas types; ``greedy``: greedy's mean MSE per type on the same episodes."""
    mse = np.asarray(per_episode_mse, dtype=np.float64)
    types = sorted(set(gas_of), key=gas_of.index)
    by_type = {g: float(np.mean(mse[[x == g for x in gas_of]])) for g in types}
    if name == "mse":
        return float(np.mean(mse))
    if name == "type-mean":
        return float(np.mean(list(by_type.values())))
    if name == "geomean":  # the trainer's select_by = "mse_geomean"
        return mse_geomean(mse, gas_of)
    if name == "worst-ratio":
        return float(max(by_type[g] / greedy[g] for g in types))
    raise ValueError(f"unknown criterion {name!r}")


def pick(scores: dict[int, float]) -> int:
    """The episode of the lowest score; the earliest on a tie (the trainer keeps a snapshot only
    if it is strictly better)."""
    best = None
    for ep in sorted(scores):
        if best is None or scores[ep] < scores[best]:
            best = ep
    return best


def _validate(model: str | None, episodes: int, seed: int, batch: int, obstacle: bool = False) -> dict:
    """``episodes`` validation episodes of mixed types, ``(VALID_STREAM, seed, k)``, of a model (its own
    environment) or, with ``model=None``, of greedy in the environment ``obstacle`` says."""
    import torch

    from gdm_edge.plume import GAS_NAMES
    from train.experiment import run_validate

    torch.set_num_threads(1)
    res = run_validate({"policy": "greedy" if model is None else "trained:", "model": model, "obstacle": obstacle,
                        "gases": list(GAS_NAMES), "episodes": episodes, "seed": seed, "batch": batch})
    return {"mse": res.per_episode["mse"].tolist(), "gas": list(res.gas), "wall_s": res.wall_s}


def _test(policy: str, model: str | None, obstacle: bool, gas: str, episodes: int, seed: int) -> dict:
    """One gdm-experiment eval task (the same code, spec and seeds)."""
    import torch

    from train.experiment import run_eval

    torch.set_num_threads(1)
    spec = {"policy": policy, "model": model, "obstacle": obstacle, "test_gas": gas, "episodes": episodes,
            "seed": seed, "batch": 250}
    res = run_eval(spec)
    return {**res.summary()["mse"], "wall_s": res.wall_s}


def save_json(path: Path, data: dict) -> None:
    """Write the cache whole, through a temporary file (an interrupted write leaves the old one)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def short_gas_names() -> list[str]:
    """The six types' names as the tables' column heads."""
    from gdm_edge.plume import GAS_NAMES

    return [g.replace("moderately", "mod.").replace("slightly", "sl.").replace("_", " ") for g in GAS_NAMES]


def spent_text(cache: dict) -> str:
    """The evaluation wall time the cache's invocations recorded, for a report's header."""
    return " + ".join(f"{x['wall_s']:.0f} s ({x['evaluations']} evaluations, {x['workers']} workers)"
                      for x in cache.get("invocations", [])) or "none recorded"


def model_in_key(key: str) -> str | None:
    """The model file a cache key is of (its first field, where that is a ``.pt`` path); None for a
    baseline's."""
    head = key.split("|", 1)[0]
    return head if head.endswith(".pt") else None


def run_missing(jobs: dict[str, tuple], sink: dict, workers: int, save, no_eval: bool, cache_path: Path,
                t0: float) -> int:
    """Run each job ``key: (fn, *args)`` whose key is not in ``sink`` in a pool of ``workers``
    processes, storing its result under its key and saving the cache after each; returns how many
    ran.  A model's result carries the SHA-256 of the file it evaluated (``model_sha256``) and counts
    only while the file at its path is that one: a model trained again at the same path is evaluated
    again.  ``no_eval``: refuse (exit with one line) if any is missing."""
    digest = {m: file_sha256(m) for m in {model_in_key(k) for k in jobs} - {None}}

    def cached(k: str) -> bool:
        m = model_in_key(k)
        return k in sink and (m is None or sink[k].get("model_sha256") == digest[m])

    todo = {k: j for k, j in jobs.items() if not cached(k)}
    if not todo:
        return 0
    if no_eval:
        stale = sum(k in sink for k in todo)
        raise SystemExit(f"error: --no-eval, but {len(todo)} results are not cached in {cache_path}"
                         + (f" ({stale} cached for another version of their model file)" if stale else ""))
    with ProcessPoolExecutor(max_workers=workers) as ex:
        futs = {ex.submit(fn, *args): k for k, (fn, *args) in todo.items()}
        for n, f in enumerate(as_completed(futs), 1):
            k, res = futs[f], f.result()
            m = model_in_key(k)
            sink[k] = res if m is None else {**res, "model_sha256": digest[m]}
            save()
            print(f"[{n}/{len(todo)}] {futs[f]} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return len(todo)


def run_info(d: Path) -> dict:
    from gdm_edge.config import load_toml

    from gdm_edge.errors import InputFileError

    try:
        cfg = load_toml(d / "config.toml")
    except InputFileError as e:
        raise SystemExit(f"error: {e}") from None
    snaps = sorted((d / "snapshots").glob("episode_*.pt"))
    if not snaps:
        raise SystemExit(f"error: {d}: no snapshots (train with --keep-snapshots and --validate-every N)")
    env = cfg.get("env", {})
    wall = None
    if (d / "metrics.csv").is_file():
        with open(d / "metrics.csv", newline="") as fh:
            last = None
            for last in csv.DictReader(fh):
                pass
        wall = float(last["wall_s"]) if last else None
    return {"dir": str(d), "seed": int(cfg["seed"]), "obstacle": bool(env.get("obstacle", False)),
            "episodes": int(cfg["episodes"]), "threads": cfg.get("threads"), "wall_s": wall,
            "snapshots": {int(p.stem.split("_")[1]): str(p) for p in snaps}}


def plot_run(r: dict, cache: dict, picks: dict[str, int], V: int, B: int, out: Path) -> Path:
    """Each type's validation MSE / greedy's (all V episodes) against the episode, with the picks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gdm_edge.plume import GAS_NAMES

    g = cache["validation"][f"greedy|{r['obstacle']}|{r['seed']}|{V}"]
    eps = sorted(r["snapshots"])
    fig, ax = plt.subplots(figsize=(8, 4.2))
    for t in [t for t in GAS_NAMES if t in g["gas"]]:
        gt = np.mean([m for m, x in zip(g["mse"], g["gas"]) if x == t])
        ys = []
        for ep in eps:
            v = cache["validation"][f"{r['snapshots'][ep]}|{V}"]
            ys.append(np.mean([m for m, x in zip(v["mse"], v["gas"]) if x == t]) / gt)
        ax.plot(eps, ys, marker=".", label=t)
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    lo, hi = ax.get_ylim()
    if lo < 2.0 < hi:  # the first snapshots' ratios would flatten the ones that matter
        ax.set_ylim(lo, 2.0)
    for lab, style in ((f"mse@{B}", "--"), (f"geomean@{V}", "-.")):
        ax.axvline(picks[lab], color="grey", ls=style, lw=1, label=f"kept by {lab} ({picks[lab]})")
    ax.set_xlabel("training episode of the snapshot")
    ax.set_ylabel("validation MSE / greedy's")
    ax.set_title(f"{Path(r['dir']).name}: seed {r['seed']}, {'obstacle' if r['obstacle'] else 'no obstacle'}, "
                 f"{V} validation episodes", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = out / f"{Path(r['dir']).name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="training directories with snapshots/ (gdm-train --keep-snapshots)")
    ap.add_argument("--out", required=True, help="the study's cache directory (results.json)")
    ap.add_argument("--validate-episodes", type=int, default=1200)
    ap.add_argument("--trainer-episodes", type=int, default=200, help="the trainer's validate_episodes")
    ap.add_argument("--test-episodes", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--no-eval", action="store_true", help="only re-render from the cache")
    ap.add_argument("--report", help="write the section selection-study into this Markdown file")
    a = ap.parse_args(argv)
    if a.report:  # before the work, not at its end
        from train.docsection import check_script_report

        check_script_report("selection_study", a.report)
    if not (0 < a.trainer_episodes <= a.validate_episodes) or a.test_episodes <= 0:
        raise SystemExit("error: need 0 < --trainer-episodes <= --validate-episodes and --test-episodes > 0")
    from gdm_edge.plume import GAS_NAMES

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cache_path = out / "results.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    cache.setdefault("validation", {})
    cache.setdefault("test", {})
    t_all = time.perf_counter()
    runs = [run_info(Path(r)) for r in a.runs]
    V, B = a.validate_episodes, a.trainer_episodes

    evaluated = [0]

    def save() -> None:
        save_json(cache_path, cache)

    def run_jobs(jobs: dict[str, tuple], sink: dict) -> None:
        evaluated[0] += run_missing(jobs, sink, a.workers, save, a.no_eval, cache_path, t_all)

    # 1. validation: every snapshot and greedy, V episodes each, batch B (the trainer's)
    jobs: dict[str, tuple] = {}
    for r in runs:
        for ep, p in r["snapshots"].items():
            jobs[f"{p}|{V}"] = (_validate, p, V, r["seed"], B)
        jobs[f"greedy|{r['obstacle']}|{r['seed']}|{V}"] = (_validate, None, V, r["seed"], B, r["obstacle"])
    run_jobs(jobs, cache["validation"])

    # 2. picks
    picks: dict[str, dict[str, int]] = {}
    checks: list[str] = []
    for r in runs:
        g = cache["validation"][f"greedy|{r['obstacle']}|{r['seed']}|{V}"]
        rows = {ep: cache["validation"][f"{p}|{V}"] for ep, p in r["snapshots"].items()}
        rp = picks.setdefault(r["dir"], {})
        for n, label in ((B, f"{B}"), (V, f"{V}")):
            gg = {t: float(np.mean([m for m, x in zip(g["mse"][:n], g["gas"][:n]) if x == t]))
                  for t in set(g["gas"][:n])}
            for c in CRITERIA:
                if c == "mse" and n != B:
                    continue
                rp[f"{c}@{label}"] = pick({ep: criterion_score(c, np.array(v["mse"][:n]), v["gas"][:n], gg)
                                           for ep, v in rows.items()})
        rp["last"] = max(r["snapshots"])
        # the study's 'mse' on the trainer's episodes must be the trainer's own validation row
        with open(Path(r["dir"]) / "validation.csv", newline="") as fh:
            val = {int(row["episode"]): row for row in csv.DictReader(fh)}
        worst = max(abs(float(np.mean(v["mse"][:B])) - float(val[ep]["mse"])) for ep, v in rows.items())
        checks.append(f"{r['dir']}: the study's mean MSE on the first {B} validation episodes differs from the "
                      f"trainer's validation.csv by at most {worst:.1e} over {len(rows)} snapshots")
        if all(val[ep].get("mse_geomean") for ep in rows):  # a training of 2026-12-18 on records it too
            worst = max(abs(mse_geomean(v["mse"][:B], v["gas"][:B]) - float(val[ep]["mse_geomean"]))
                        for ep, v in rows.items())
            checks.append(f"its geomean@{B} differs from the trainer's mse_geomean by at most {worst:.1e}")

    # 3. test: each picked snapshot and greedy, every type
    jobs = {}
    T = a.test_episodes
    for r in runs:
        for ep in sorted(set(picks[r["dir"]].values())):
            for gas in GAS_NAMES:
                jobs[f"{r['snapshots'][ep]}|{gas}|{T}"] = (_test, "trained:all", r["snapshots"][ep], r["obstacle"], gas,
                                                          T, r["seed"])
        for gas in GAS_NAMES:
            jobs[f"greedy|{r['obstacle']}|{r['seed']}|{gas}|{T}"] = (_test, "greedy", None, r["obstacle"], gas, T,
                                                                     r["seed"])
    run_jobs(jobs, cache["test"])
    wall = time.perf_counter() - t_all
    if evaluated[0]:
        cache.setdefault("invocations", []).append({"evaluations": evaluated[0], "wall_s": round(wall, 1),
                                                    "workers": a.workers})
        save()

    # 4. report
    short = short_gas_names()
    labels = ["last", f"mse@{B}", f"type-mean@{B}", f"geomean@{B}", f"worst-ratio@{B}",
              f"type-mean@{V}", f"geomean@{V}", f"worst-ratio@{V}"]
    L: list[str] = []
    figs = {r["dir"]: plot_run(r, cache, picks[r["dir"]], V, B, out) for r in runs}
    totals = {lab: [0, 0, []] for lab in labels}
    for r in runs:
        env = "with obstacle" if r["obstacle"] else "no obstacle"
        greedy = [cache["test"][f"greedy|{r['obstacle']}|{r['seed']}|{g}|{T}"]["mean"] for g in GAS_NAMES]
        trained = (f"{r['episodes']} episodes, {r['threads']} thread(s), {r['wall_s']:.0f} s of training"
                   if r["wall_s"] is not None else f"{r['episodes']} episodes")
        L += [f"**`{r['dir']}`** (seed {r['seed']}, {env}, {trained}, {len(r['snapshots'])} snapshots): test MSE per type "
              f"({T} episodes each), bold where at or under greedy's", "",
              "| criterion | kept episode | " + " | ".join(short) + " | ≤ greedy | mean MSE / greedy's |",
              "|---" * (len(GAS_NAMES) + 4) + "|",
              "| greedy | – | " + " | ".join(f"{v:.3f}" for v in greedy) + " | – | 1 |"]
        for lab in labels:
            ep = picks[r["dir"]][lab]
            ms = [cache["test"][f"{r['snapshots'][ep]}|{g}|{T}"]["mean"] for g in GAS_NAMES]
            le = sum(m <= gr for m, gr in zip(ms, greedy))
            ratio = float(np.mean([m / gr for m, gr in zip(ms, greedy)]))
            totals[lab][0] += le
            totals[lab][1] += len(GAS_NAMES)
            totals[lab][2].append(ratio)
            cells = [f"**{m:.3f}**" if m <= gr else f"{m:.3f}" for m, gr in zip(ms, greedy)]
            L.append(f"| {lab} | {ep} | " + " | ".join(cells) + f" | {le}/{len(GAS_NAMES)} | {ratio:.3f} |")
        L.append("")
        if a.report:
            L += [f"![validation MSE / greedy's per type]({os.path.relpath(figs[r['dir']], Path(a.report).parent)})", ""]
    L += ["**Over the runs**: types at or under greedy's test MSE, and the mean of MSE / greedy's", "",
          "| criterion | ≤ greedy | mean MSE / greedy's |", "|---|---|---|"]
    for lab in labels:
        le, n, ratios = totals[lab]
        L.append(f"| {lab} | {le}/{n} | {np.mean(ratios):.3f} |")
    L += ["", "Checks: " + "; ".join(checks) + "."]
    text = "\n".join(L)
    print(text)
    if a.report:
        from gdm_edge import __version__
        from train.docsection import replace_section

        cmd = " ".join(["python scripts/selection_study.py", *(argv if argv is not None else sys.argv[1:])])
        head = ["## Which snapshot should the all-types policy keep? (issues 3 and 7)", "",
                f"Command: `{cmd}`; gdm-edge {__version__}, Python {platform.python_version()}; validation: "
                f"{V} episodes per snapshot on the trainer's validation stream (the first {B} are the trainer's own), "
                f"mixed types as in training; test: {T} episodes per type on gdm-experiment's fields (seed, k); "
                f"criteria as the script's docstring; `@N`: on the first N validation episodes; evaluation wall time "
                f"{spent_text(cache)}; this invocation {wall:.0f} s.", "", ""]
        replace_section(a.report, "selection-study", "\n".join(head) + text + "\n", title="Results")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
