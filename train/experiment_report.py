"""Reports of a ``gdm-experiment`` run, generated from its task cache only.

Tables in the paper's layout (train rows × test columns, mean ± std) for the
four metrics, each cell next to the paper's Table III–VI value; baselines;
the headline comparison with the paper's percentage formula; target checks;
and figures: training curves (Fig. 3/6), per-type bars (Fig. 4/7) and example
paths over the ground truth and the predicted maps (Fig. 5).
"""

from __future__ import annotations

import csv
import os
import platform
import time
from pathlib import Path

import numpy as np

from train.paper_tables import HEADLINE, TABLE_NAMES, TABLES, TYPES_BETTER_THAN_GREEDY

METRICS = ("reward", "uncertainty", "unique_cells", "mse")
LABEL = {"reward": "episodic reward", "uncertainty": "final uncertainty", "unique_cells": "unique cells",
         "mse": "final MSE"}
ENV_TITLE = {"plain": "no obstacle", "obstacle": "with obstacle"}


def cell_metrics(results: dict, env: str, policy: str, test: str) -> dict | None:
    """The metrics of one finished evaluation (policy on test gas, in env), or None."""
    t = results["tasks"].get(f"eval/{env}/{policy}/{test}")
    return None if not t or not t["result"] else t["result"]["metrics"]


def _fmt(x: dict, k: str) -> str:
    d = 1 if k == "unique_cells" else (2 if k == "reward" else 3)
    return f"{x[k]['mean']:.{d}f} ± {x[k]['std']:.{d}f}"


def improvement(ours: float, base: float, lower_is_better: bool) -> float:
    """The paper's percentage: how much better ours is than the baseline.
    Higher-is-better (reward): (ours − base) / |base| × 100.
    Lower-is-better (MSE, uncertainty): (base − ours) / ours × 100."""
    if lower_is_better:
        return (base - ours) / ours * 100.0 if ours else float("nan")
    return (ours - base) / abs(base) * 100.0 if base else float("nan")


def write_reports(results: dict, out: Path, report: Path) -> dict:
    cfg = results["config"]
    gases, trained = list(cfg["gases"]), list(cfg["gases"]) + (["all"] if cfg["train_all"] else [])
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    rel = lambda p: os.path.relpath(p, report.parent)  # noqa: E731
    L: list[str] = [f"## Experiment `{cfg['name']}`", ""]
    flags = (f" --seed {results['seed_flag']}" if results.get("seed_flag") is not None else "") + \
        (" --no-train" if results.get("no_train") else "") + \
        (f" --only {','.join(results['only'])}" if results.get("only") else "")
    command = results.get("command") or f"gdm-experiment {results['config_file']} --out {out}{flags}"
    L.append(f"Command: `{command}` (engine {results['engine']}, "
             f"{results['workers']} workers); gdm-edge {results['package_version']}, Python {results.get('python') or platform.python_version()}; "
             f"training preset `{Path(cfg['train_config']).name}`, {cfg['train_episodes']} training episodes per policy"
             f" (overrides {cfg['train_overrides'] or 'none'}"
             + (f"; the all-types policy's also {cfg['all_types_overrides']}" if cfg.get("all_types_overrides") else "")
             + f"), {cfg['test_episodes']} test episodes per cell, seed "
             f"{cfg['seed']} (test episode k uses (seed, k)); {_wall_label(results)} {results['wall_s_total']:.0f} s"
             + _training_walls(results) + ".")
    L += _invocations(results.get("invocations") or [], out)
    L.append("")
    if "best_of" in results:
        L += _best_of(results)
    summary: dict = {}
    for env in cfg["environments"]:
        L += [f"### {ENV_TITLE[env]}", ""]
        L += _trainings(results, env, trained)
        for k in METRICS:
            paper = env == "plain" and set(gases) <= set(TABLES[k])
            L.append(f"**{LABEL[k]}** (train rows × test columns" + (f"; in brackets the paper's Table {TABLE_NAMES[k]})" if paper else ")"))
            L.append("")
            L.append("| train \\ test | " + " | ".join(gases) + " |")
            L.append("|---" * (len(gases) + 1) + "|")
            for tr in trained:
                cells = []
                for te in gases:
                    m = cell_metrics(results, env, f"trained:{tr}", te)
                    c = _fmt(m, k) if m else "—"
                    if paper and tr in TABLES[k]:
                        pm, ps = TABLES[k][tr][te]
                        c += f" ({pm:g} ± {ps:g})"
                    cells.append(c)
                L.append(f"| {tr} | " + " | ".join(cells) + " |")
            L.append("")
        L += _baselines_and_headline(results, env, gases, trained, summary)
        L += _figures(results, out, env, gases, trained, figdir, rel)
    L += ["Where these differ from the paper the likely causes are the unstated parts of the setup: the plume",
          "geometry (source height, z levels, cell scale, source placement and wind; docs/plume.md), the GP's",
          "length-scale handling (docs/gp.md), the network's layer sizes (docs/training.md), and the masking of",
          "blocked moves in evaluation (the paper's policies that repeat a blocked move get stuck, e.g. 18 ± 0 cells).",
          ""]
    from train.docsection import replace_section

    replace_section(report, f"experiment-{cfg['name']}", "\n".join(L), title="Results")
    return summary


def _invocations(recs: list[dict], out: Path) -> list[str]:
    """One line on the runs of the command that did the work (``DIR/invocations.jsonl``)."""
    if not recs:
        return []
    stamp = lambda t: time.strftime("%Y-%m-%d %H:%M", time.gmtime(t))  # noqa: E731
    stopped = sum(r["outcome"] != "completed" for r in recs)
    end = max(r["start_unix_s"] + r["wall_s"] for r in recs)
    from train.experiment import INVOCATIONS

    return ["", f"Invocations recorded in `{out / INVOCATIONS}`: {len(recs)} ({stopped} interrupted or failed), "
            f"{sum(r['tasks_done'] for r in recs)} tasks finished, {sum(r['wall_s'] for r in recs):.0f} s of wall time "
            f"in all, {stamp(recs[0]['start_unix_s'])} – {stamp(end)} UTC{_hosts(recs)}."]


def _wall_label(results: dict) -> str:
    """What ``wall_s_total`` is: the wall time of the runs that wrote results.json. A run stopped by
    Ctrl-C or ``kill`` writes none, so where the invocation log has such a run the figure is only
    the completed runs' (the log's line, next, has them all)."""
    recs = results.get("invocations") or []
    return "wall time of the completed runs" if any(r["outcome"] != "completed" for r in recs) else "total wall time"


def _hosts(recs: list[dict]) -> str:
    """Where the invocations ran (recorded since 2026-12-17; the kernels' instruction set since 2026-12-20, as
    one CPU name covers AVX2 and AVX-512 machines): wall times are only comparable on one CPU."""
    hosts = list(dict.fromkeys(f"{r['cpu']} ({r['cores']} cores{', ' + r['cpu_isa'] if r.get('cpu_isa') else ''})"
                               for r in recs if r.get("cpu")))
    return f", on {' and '.join(hosts)}" if hosts else ""


def finished_trainings(results: dict) -> dict[str, dict]:
    """``{task id: result}`` of the grid's finished trainings (``train/ENV/GAS``)."""
    return {k: t["result"] for k, t in results["tasks"].items() if k.startswith("train/") and t["result"]}


def _training_walls(results: dict) -> str:
    walls = [r["wall_s"] for r in finished_trainings(results).values()]
    return f" (the trainings' own wall times: {sum(walls):.0f} s in all, the longest {max(walls):.0f} s)" if walls else ""


def threads_note(result: dict, sep: str = ", ") -> str:
    """``", 2 threads"`` for a training that ran on more than one torch thread; ``""`` for one thread
    and for results from before gdm-train reported it (the experiment's task runs ``--threads 1``)."""
    t = result.get("threads") or [1]
    return "" if t == [1] else f"{sep}{' and '.join(map(str, t))} threads"


def threads_head(results: dict) -> str:
    """``"single-threaded"``, or what says that some of the grid's trainings were not."""
    multi = any(threads_note(r) for r in finished_trainings(results).values())
    return "single-threaded unless said" if multi else "single-threaded"


def _trainings(results: dict, env: str, trained: list[str]) -> list[str]:
    """Each policy's training: episodes, updates, wall time (its own run's), threads, the kept snapshot."""
    parts = []
    for tr in trained:
        t = results["tasks"].get(f"train/{env}/{tr}")
        r = t and t["result"]
        if not r:
            parts.append(f"{tr}: not trained")
            continue
        sel = r.get("selected")
        kept = (results.get("best_of") or {}).get("kept", {}).get(f"{env}/{tr}")
        parts.append(f"{tr}{'' if kept is None else f' (seed {kept})'}: {r['episodes']} episodes, {r['updates']} updates, **{r['wall_s']:.0f} s**{threads_note(r)}"
                     + (f", model = episode {sel['episode']} (best validation {sel['select_by']})" if sel else ""))
    return [f"Trainings ({threads_head(results)}; each its own wall time): " + "; ".join(parts) + ".", ""]


def train_dir(results: dict, out: Path, env: str, gas: str) -> Path:
    """Where policy ``gas``'s training in ``env`` lives: ``DIR/train/ENV/GAS``, or for the grid of
    the best seeds (``--keep-best``) the kept seed's replicate's."""
    dirs = (results.get("best_of") or {}).get("train_dirs", {})
    return Path(dirs[f"{env}/{gas}"]) if f"{env}/{gas}" in dirs else out / "train" / env / gas


def _best_of(results: dict) -> list[str]:
    """How the grid of the best seeds was chosen: each policy's validation MSE per seed, and the kept seed."""
    b, cfg = results["best_of"], results["config"]
    seeds = b["seeds"]
    L = [f"Each policy here is the one of seeds {', '.join(map(str, seeds))} (each its own replicate's training, "
         f"in its own section) with the lowest mean MSE over {b['validation_episodes']} validation episodes, one common "
         f"set for every seed: episode k on the field of (VALID_STREAM, {b['validation_seed']}, k), which no training "
         "and no test uses; the type-specific policies' of their own type, the all-types policy's of mixed types. "
         f"The kept policies are tested on seed {cfg['seed']}'s test fields beside that seed's baselines (the same "
         "numbers as its section's); a policy kept from seed "
         f"{cfg['seed']} has that section's numbers. Selection uses validation only, never the test.", "",
         "| environment | policy | " + " | ".join(f"validation MSE, seed {s}" for s in seeds) + " | kept seed |",
         "|---" * (len(seeds) + 3) + "|"]
    for key, kept in b["kept"].items():
        env, gas = key.split("/")
        v = b["validation_mse"].get(key, {})
        cells = [(f"**{v[str(s)]:.4f}**" if s == kept else f"{v[str(s)]:.4f}") if str(s) in v else "—" for s in seeds]
        L.append(f"| {ENV_TITLE[env]} | {gas} | " + " | ".join(cells) + f" | {kept} |")
    return L + [""]


def _baselines_and_headline(results, env, gases, trained, summary) -> list[str]:
    cfg = results["config"]
    L = ["**baselines** (MSE · reward · unique cells · uncertainty)", "",
         "| policy | " + " | ".join(gases) + " |", "|---" * (len(gases) + 1) + "|"]
    for b in cfg["baselines"]:
        row = []
        for te in gases:
            m = cell_metrics(results, env, b, te)
            row.append(f"{m['mse']['mean']:.3f} · {m['reward']['mean']:.2f} · {m['unique_cells']['mean']:.1f} · "
                       f"{m['uncertainty']['mean']:.3f}" if m else "—")
        L.append(f"| {b} | " + " | ".join(row) + " |")
    rows = []
    for g in gases:
        o, gr, rn, lim = (cell_metrics(results, env, p, g) for p in (f"trained:{g}", "greedy", "random", "limit"))
        if not (o and gr and rn):
            continue
        om, gm, rm = o["mse"]["mean"], gr["mse"]["mean"], rn["mse"]["mean"]
        orw, grw, rrw = o["reward"]["mean"], gr["reward"]["mean"], rn["reward"]["mean"]
        rows.append(f"| {g} | {om:.3f} | {gm:.3f} | {rm:.3f} | {lim['mse']['mean']:.3f} | "
                    f"{improvement(om, gm, True):+.0f} % | {improvement(om, rm, True):+.0f} % | {orw:.2f} | {grw:.2f} | "
                    f"{rrw:.2f} | {improvement(orw, grw, False):+.0f} % | {improvement(orw, rrw, False):+.0f} % |"
                    if lim else f"| {g} | {om:.3f} | {gm:.3f} | {rm:.3f} | — | | | {orw:.2f} | {grw:.2f} | {rrw:.2f} | | |")
    if rows:
        L += ["", "**headline** (the type-specific policy on its own gas type). Percentages as the paper computes them: "
              "reward (ours − b)/|b| × 100; MSE (b − ours)/ours × 100 (positive = ours better).", "",
              "| gas | ours MSE | greedy | random | limit | vs greedy | vs random | ours reward | greedy | random | vs greedy | vs random |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|", *rows]
    else:  # e.g. a replicate of the all-types policy alone: no table of headers only
        L += ["", "**headline**: no type-specific policy was trained in this run."]
    if headline := against_paper(results, env):
        L += ["", *headline]
    t = targets(results, env)
    L += ["", targets_line(t, env, "all" in trained), ""]
    summary[env] = t
    return L


def against_paper(results: dict, env: str) -> list[str]:
    """The paper's aggregate claims over all gas types (``HEADLINE``) beside ours: each type-specific
    policy's percentage on its own type, by the paper's formula, then the mean over the types (the paper
    does not say how it aggregates; the range over the types is given too).  Nothing where no type has
    its own policy."""
    gases = list(results["config"]["gases"])
    pct = {(k, b): [improvement(o[k]["mean"], m[k]["mean"], k != "reward")
                    for g in gases
                    if (o := cell_metrics(results, env, f"trained:{g}", g)) and (m := cell_metrics(results, env, b, g))]
           for k in ("reward", "uncertainty", "mse") for b in ("greedy", "random")}
    if not any(pct.values()):
        return []
    n = max(len(v) for v in pct.values())
    L = ["**against the paper's headline** (\"in all gas types tested\", Sec. V): how much better each type's "
         "own policy is than each baseline on that type, by the paper's formula, "
         + (f"as the mean over the {n} gas types (in brackets the range over them)" if n > 1
            else "on the one gas type that has its own policy here")
         + ", beside the paper's figure", "",
         "| metric | vs greedy | vs random |", "|---|---|---|"]
    whole = lambda x: f"{int(round(x)):+d}"  # noqa: E731  (a whole per cent, no "-0")
    for k in ("reward", "uncertainty", "mse"):
        cells = []
        for b in ("greedy", "random"):
            v, paper = pct[k, b], HEADLINE[env].get(k, {}).get(b)
            ours = (f"{whole(np.mean(v))} %" + (f" ({whole(min(v))} to {whole(max(v))} %)" if len(v) > 1 else "")
                    if v else "—")
            cells.append(ours + (f" · paper {paper:+d} %" if paper is not None else " · paper: not given"))
        L.append(f"| {LABEL[k]} | " + " | ".join(cells) + " |")
    return L


#: Issue 7's target: the all-types policy's MSE within this fraction of each type-specific policy's.
ALL_TYPES_TOLERANCE = 0.05


def within_all_types_tolerance(all_types_mse: float, own_type_mse: float) -> bool:
    return all_types_mse <= (1 + ALL_TYPES_TOLERANCE) * own_type_mse


def targets(results: dict, env: str) -> dict:
    """The issues' mapping targets in one environment, counted over the gas types whose own policy
    and baselines are evaluated: MSE ≤ greedy's, ≤ random's / 3, reward > greedy's, the fewest
    unique cells in any train × test cell (≥ 70), and the all-types policy within 5 % of each
    type-specific policy's MSE on that type."""
    cfg = results["config"]
    gases = list(cfg["gases"])
    trained = gases + (["all"] if cfg["train_all"] else [])
    checks = {"mse_le_greedy": 0, "mse_le_random_third": 0, "reward_gt_greedy": 0, "n": 0}
    for g in gases:
        o, gr, rn = (cell_metrics(results, env, p, g) for p in (f"trained:{g}", "greedy", "random"))
        if not (o and gr and rn):
            continue
        checks["n"] += 1
        checks["mse_le_greedy"] += o["mse"]["mean"] <= gr["mse"]["mean"]
        checks["mse_le_random_third"] += o["mse"]["mean"] <= rn["mse"]["mean"] / 3
        checks["reward_gt_greedy"] += o["reward"]["mean"] > gr["reward"]["mean"]
    # None where no trained cell was evaluated (--no-train before any training finished): JSON has no inf
    min_unique = min((m["unique_cells"]["mean"] for tr in trained for te in gases
                      if (m := cell_metrics(results, env, f"trained:{tr}", te))), default=None)
    allw, all_le = [], []
    if "all" in trained:
        for g in gases:
            a, s, gr = (cell_metrics(results, env, p, g) for p in ("trained:all", f"trained:{g}", "greedy"))
            if a and s:
                allw.append(within_all_types_tolerance(a["mse"]["mean"], s["mse"]["mean"]))
            if a and gr:
                all_le.append(a["mse"]["mean"] <= gr["mse"]["mean"])
    return {**checks, "min_unique_cells": min_unique, "all_within_5pct": f"{sum(allw)}/{len(allw)}",
            "all_le_greedy": f"{sum(all_le)}/{len(all_le)}"}


def targets_line(t: dict, env: str, has_all: bool) -> str:
    n, mu = t["n"], t["min_unique_cells"]
    paper = TYPES_BETTER_THAN_GREEDY.get(env, {}) if n == 6 else {}  # the paper's count, where it is one of six
    said = lambda k: f" (the paper's policy: {paper[k]}/6)" if k in paper else ""  # noqa: E731
    unique = (f"**{mu:.1f}** " if mu is not None else "— (none trained) ") + "(target ≥ 70)"
    if n == 0:  # e.g. a replicate of the all-types policy alone: no per-type count to give (not "0/0")
        return (f"Targets ({ENV_TITLE[env]}): no type-specific policy was trained in this run, so the per-type "
                f"targets are not counted; fewest unique cells in any cross-test cell {unique}"
                + (f"; the all-types policy's MSE ≤ greedy's on **{t['all_le_greedy']}** types." if has_all
                   and "all_le_greedy" in t else "."))
    return (f"Targets ({ENV_TITLE[env]}): learnt MSE ≤ greedy's on **{t['mse_le_greedy']}/{n}** types{said('mse')}; "
            f"≤ random's / 3 on **{t['mse_le_random_third']}/{n}**; reward above greedy's on "
            f"**{t['reward_gt_greedy']}/{n}**{said('reward')}; fewest unique cells in any cross-test cell {unique}; "
            + (f"all-types policy within 5 % of the type-specific MSE on **{t['all_within_5pct']}** types."
                                   if has_all else "no all-types policy in this run."))


def glance(results: dict, env: str) -> list[str]:
    """Final MSE on each gas type, side by side: the type-specific and the all-types policy, the
    baselines, random's third (the issues' target) and the unconstrained limit; the best
    path-constrained policy in bold."""
    gases = list(results["config"]["gases"])
    cols = [("ours (own type)", None), ("ours (all types)", "trained:all"), ("greedy", "greedy"),
            ("random", "random"), ("lawnmower", "lawnmower")]
    L = ["| gas | " + " | ".join(c for c, _ in cols) + " | random / 3 | limit (teleport) | ours vs greedy |",
         "|---" * (len(cols) + 4) + "|"]
    for g in gases:
        vals = [cell_metrics(results, env, p or f"trained:{g}", g) for _, p in cols]
        means = [v["mse"]["mean"] if v else None for v in vals]
        best = min((m for m in means if m is not None), default=None)
        cells = ["—" if m is None else (f"**{m:.3f}**" if m == best else f"{m:.3f}") for m in means]
        rn, lim = cell_metrics(results, env, "random", g), cell_metrics(results, env, "limit", g)
        cells.append(f"{rn['mse']['mean'] / 3:.3f}" if rn else "—")
        cells.append(f"{lim['mse']['mean']:.3f}" if lim else "—")
        ok = means[0] is not None and means[2] is not None
        cells.append(f"{improvement(means[0], means[2], True):+.0f} %" if ok else "—")
        L.append(f"| {g} | " + " | ".join(cells) + " |")
    return L


FIGURES_CODE = 1
"""Bump when a figure's drawing changes, so that a re-render draws it again (``figures_digest``)."""


def figures_digest(results: dict, out: Path, env: str, gases: list[str], trained: list[str]) -> str:
    """SHA-256 of everything one environment's figures are drawn from: the config, the results of its
    trainings and evaluations, each training's ``metrics.csv``, the model the paths figure flies, the
    drawing code's version and matplotlib's.  Equal digests draw equal figures, so a re-render skips them."""
    import hashlib
    import json
    from importlib.metadata import version

    from train.experiment import file_sha256

    def digest(path: Path) -> str | None:
        return file_sha256(path) if path.is_file() else None

    tasks = {k: v.get("result") for k, v in sorted(results["tasks"].items())
             if k.startswith((f"train/{env}/", f"eval/{env}/"))}
    files = {tr: digest(train_dir(results, out, env, tr) / "metrics.csv") for tr in trained}
    files["paths_model"] = digest(train_dir(results, out, env, gases[0]) / "model.pt")
    blob = json.dumps({"code": FIGURES_CODE, "matplotlib": version("matplotlib"), "config": results["config"],
                       "gases": gases, "trained": trained, "tasks": tasks, "files": files}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _figures(results, out, env, gases, trained, figdir, rel) -> list[str]:
    """The figures' Markdown lines; drawn again only when ``figures_digest`` changed or a file is gone
    (a re-render of a finished run, with nothing new, takes no drawing)."""
    import json

    stamp = figdir / f".figures_{env}.json"
    digest = figures_digest(results, out, env, gases, trained)
    try:
        was = json.loads(stamp.read_text())
    except (OSError, ValueError):
        was = None
    if not (isinstance(was, dict) and was.get("digest") == digest
            and all((figdir / n).is_file() for n in was.get("files", []))):
        files = _draw_figures(results, out, env, gases, trained, figdir)
        stamp.write_text(json.dumps({"digest": digest, "files": [p.name for p in files if p]}))
    else:
        names = was["files"]
        files = [figdir / f"training_{env}.png", figdir / f"bars_{env}.png",
                 figdir / f"paths_{env}.png" if f"paths_{env}.png" in names else None]
    p1, p2, p3 = files
    L = [f"![training curves]({rel(p1)})", "", f"![test metrics]({rel(p2)})", ""]
    if p3:
        L += [f"![example paths]({rel(p3)})", ""]
    return L


def _draw_figures(results, out, env, gases, trained, figdir) -> tuple[Path, Path, Path | None]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from train.train_cli import rolling_mean

    # Fig. 3 / 6: training curves
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    for tr in trained:
        path = train_dir(results, out, env, tr) / "metrics.csv"
        if not path.is_file() or not (results["tasks"].get(f"train/{env}/{tr}") or {}).get("result"):
            continue  # not trained (or not finished: --no-train)
        with open(path) as f:
            rows = list(csv.DictReader(f))
        w = max(1, min(int(results["config"]["train_episodes"]) // 10, 1000))
        for ax, k in zip(axes, METRICS):
            x = np.array([float(r[k]) for r in rows])
            if len(x) >= w:
                # full windows only; rolling_mean's cumulative sum, not np.convolve: convolve's dot
                # product goes through the BLAS kernel of the CPU at hand, so the same data drew a
                # few pixels differently on another machine
                ax.plot(np.arange(w, len(x) + 1), rolling_mean(x, w)[w - 1:], label=tr)
    for ax, k in zip(axes, METRICS):
        ax.set_title(LABEL[k])
        ax.set_xlabel("episode")
    if axes[0].get_legend_handles_labels()[1]:
        axes[0].legend(fontsize=7)
    else:  # --no-train before any training finished: an empty figure says why (matplotlib warned "No artists")
        axes[0].text(0.5, 0.5, "no training finished", transform=axes[0].transAxes, ha="center", va="center")
    fig.suptitle(f"training, {ENV_TITLE[env]} (rolling mean)")
    fig.tight_layout()
    p1 = figdir / f"training_{env}.png"
    fig.savefig(p1, dpi=70)
    plt.close(fig)
    # Fig. 4 / 7: bars
    pols = [("ours", None)] + [(b, b) for b in results["config"]["baselines"]]
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    x = np.arange(len(gases))
    wdt = 0.8 / len(pols)
    for i, (name, key) in enumerate(pols):
        for ax, k in zip(axes, METRICS):
            vals = []
            for g in gases:
                m = cell_metrics(results, env, f"trained:{g}" if key is None else key, g)
                vals.append(m[k]["mean"] if m else np.nan)
            ax.bar(x + i * wdt, vals, wdt, label=name)
    for ax, k in zip(axes, METRICS):
        ax.set_xticks(x + 0.4 - wdt / 2, [g.replace("_", "\n") for g in gases], fontsize=7)
        ax.set_title(LABEL[k])
    axes[0].legend(fontsize=7)
    fig.suptitle(f"test metrics per gas type, {ENV_TITLE[env]}")
    fig.tight_layout()
    p2 = figdir / f"bars_{env}.png"
    fig.savefig(p2, dpi=70)
    plt.close(fig)
    p3 = _paths_figure(train_dir(results, out, env, gases[0]) / "model.pt", env, gases, figdir)
    return p1, p2, p3


def _paths_figure(model: Path, env, gases, figdir):
    """Fig. 5: one test episode of the first gas type: truth, and each policy's path over its predicted map."""
    import matplotlib.pyplot as plt
    import torch

    from gdm_edge.env import EnvConfig
    from train.baselines import GreedyPolicy, RandomPolicy
    from train.batched_env import BatchedGDMEnv

    gas = gases[0]
    if not model.is_file():
        return None
    from train.qpolicy import TorchQPolicy

    ours = TorchQPolicy.load(model)
    cfg = ours.env_config() if env == "plain" else ours.env_config()
    runs = []
    for name, pol in (("ours", ours), ("random", RandomPolicy(0)), ("greedy", GreedyPolicy(0))):
        e = BatchedGDMEnv(cfg, gas, 1, dtype=torch.float64)
        obs = e.reset([(0, 0)])
        path = [int(e.pos[0])]
        done = False
        while not done:
            obs, _, done = e.step(pol.act(e, obs))
            path.append(int(e.pos[0]))
        mean, _ = e.best_mean_var()
        m = e.metrics()
        runs.append((name, path, mean[0].numpy().reshape(cfg.grid_size, -1), float(m["mse"][0])))
        truth = e.truth[0].numpy().reshape(cfg.grid_size, -1)
    fig, axes = plt.subplots(1, 4, figsize=(16, 4))
    vmax = truth.max()
    axes[0].imshow(truth, vmin=0, vmax=vmax)
    axes[0].set_title(f"ground truth ({gas})")
    grid = EnvConfig(grid_size=cfg.grid_size, obstacle=cfg.obstacle).grid
    for ax, (name, path, mean, mse) in zip(axes[1:], runs):
        ax.imshow(mean, vmin=0, vmax=vmax)
        rc = np.array([grid.cell(k) for k in path])
        ax.plot(rc[:, 1], rc[:, 0], "-o", color="tab:blue", ms=2, lw=1)
        ax.plot(rc[0, 1], rc[0, 0], "s", color="lime", ms=8)
        ax.set_title(f"{name}: MSE {mse:.2f}")
    for ax in axes:
        if cfg.obstacle:
            ax.imshow(np.ma.masked_where(~grid.obstacle_mask(), np.ones_like(truth)), cmap="cool", alpha=0.9)
        ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    p = figdir / f"paths_{env}.png"
    fig.savefig(p, dpi=70)
    plt.close(fig)
    return p


def seed_spread(reps: list[tuple[int, dict]], env: str, policy: str, test: str, k: str,
                seeds: list[int] | None = None) -> list[float]:
    """The per-seed means of metric ``k`` in one cell, over the replicates that have it
    (or only over ``seeds``)."""
    vals = []
    for s, res in reps:
        m = cell_metrics(res, env, policy, test)
        if m and (seeds is None or s in seeds):
            vals.append(float(m[k]["mean"]))
    return vals


def _seeds_with(reps, env, policy, test) -> list[int]:
    return [s for s, res in reps if cell_metrics(res, env, policy, test)]


def _spread_cell(vals: list[float], digits: int) -> str:
    if not vals:
        return "—"
    if len(vals) == 1:
        return f"{vals[0]:.{digits}f} (1)"
    return f"{np.mean(vals):.{digits}f} ± {np.std(vals, ddof=1):.{digits}f} ({len(vals)})"


def write_seed_report(reps: list[tuple[int, dict]], report: Path, command: str, out: Path) -> dict:
    """The replicates ``[(seed, results)]`` of one experiment side by side: each cell's mean over the
    seeds of its per-seed mean, ± the sample standard deviation across seeds, (the number of seeds
    that have it); then the targets on the seed means, every comparison paired (over the seeds both
    sides have), and per seed."""
    cfg = reps[0][1]["config"]
    name = cfg["name"]
    gases = list(cfg["gases"])
    trained = gases + (["all"] if cfg["train_all"] else [])
    seeds = [s for s, _ in reps]
    L = [f"## Experiment `{name}` across seeds {', '.join(map(str, seeds))}", "",
         f"Command: `{command}`: each seed's run as in its own section (seed {seeds[0]}: `{name}`; the others "
         f"`{name}-seedS`), here side by side. A cell is the mean over the seeds of that seed's mean over "
         f"{cfg['test_episodes']} test episodes, ± the standard deviation across seeds (ddof 1), and in brackets "
         "how many seeds have it (each seed trains its own policies and draws its own test episodes). "
         "Comparisons are paired: over the seeds both sides have.", ""]
    summary: dict = {}
    for env in cfg["environments"]:
        L += [f"### {ENV_TITLE[env]}", ""]
        for k in ("mse", "reward"):
            L += [f"**{LABEL[k]}** across seeds (train rows × test columns, then the baselines)", "",
                  "| policy \\ test | " + " | ".join(gases) + " |", "|---" * (len(gases) + 1) + "|"]
            for pol in [f"trained:{t}" for t in trained] + list(cfg["baselines"]):
                cells = [_spread_cell(seed_spread(reps, env, pol, te, k), 3 if k == "mse" else 2) for te in gases]
                L.append(f"| {pol.removeprefix('trained:')} | " + " | ".join(cells) + " |")
            L.append("")
        L += _seed_targets(reps, env, gases, trained, summary)
        fig = _seed_figure(reps, env, gases, trained, out / "figures" / f"seeds_{env}.png")
        L += [f"![final MSE across seeds]({os.path.relpath(fig, report.parent)})", ""]
    from train.docsection import replace_section

    replace_section(report, f"experiment-{name}-seeds", "\n".join(L), title="Results")
    return summary


def _seed_targets(reps, env, gases, trained, summary) -> list[str]:
    def paired(a: str, b: str, test: str) -> tuple[float, float] | None:
        both = sorted(set(_seeds_with(reps, env, a, test)) & set(_seeds_with(reps, env, b, test)))
        if not both:
            return None
        return (float(np.mean(seed_spread(reps, env, a, test, "mse", both))),
                float(np.mean(seed_spread(reps, env, b, test, "mse", both))))

    def count(policy_of, base: str, factor: float = 1.0) -> tuple[int, int]:
        pairs = [paired(policy_of(g), base, g) for g in gases]
        pairs = [p for p in pairs if p]
        return sum(o <= factor * b for o, b in pairs), len(pairs)

    own = lambda g: f"trained:{g}"  # noqa: E731
    out = {"mse_le_greedy": count(own, "greedy"), "mse_le_random_third": count(own, "random", 1 / 3)}
    def le_greedy(res: dict, policy_of) -> str:
        pairs = [(cell_metrics(res, env, policy_of(g), g), cell_metrics(res, env, "greedy", g)) for g in gases]
        pairs = [(o, b) for o, b in pairs if o and b]
        if not pairs:  # a replicate that trained only the all-types policy
            return "not trained"
        return f"{sum(o['mse']['mean'] <= b['mse']['mean'] for o, b in pairs)}/{len(pairs)}"

    per_seed = [f"seed {s}: type-specific {le_greedy(res, own)}"
                + (f", all-types {le_greedy(res, lambda g: 'trained:all')}" if "all" in trained else "")
                for s, res in reps]
    text = (f"Targets on the seed means ({ENV_TITLE[env]}): type-specific MSE ≤ greedy's on "
            f"**{out['mse_le_greedy'][0]}/{out['mse_le_greedy'][1]}** types; ≤ random's / 3 on "
            f"**{out['mse_le_random_third'][0]}/{out['mse_le_random_third'][1]}**")
    if "all" in trained:
        out["all_le_greedy"] = count(lambda g: "trained:all", "greedy")
        within = [p for p in (paired("trained:all", own(g), g) for g in gases) if p]
        out["all_within_5pct"] = (sum(within_all_types_tolerance(a, s) for a, s in within), len(within))
        text += (f"; all-types MSE ≤ greedy's on **{out['all_le_greedy'][0]}/{out['all_le_greedy'][1]}**, within 5 % "
                 f"of the type-specific policy's on **{out['all_within_5pct'][0]}/{out['all_within_5pct'][1]}**")
    L = [text + ". Per seed, MSE ≤ greedy's: " + "; ".join(per_seed) + ".", ""]
    summary[env] = {k: f"{a}/{b}" for k, (a, b) in out.items()}
    return L


def _seed_figure(reps, env, gases, trained, path: Path) -> Path:
    """Final MSE per test gas: a bar per policy at its mean over the seeds, the spread across seeds
    (± 1 std) as an error bar, each seed's own mean as a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pols = [("type-specific", lambda g: f"trained:{g}")] + ([("all-types", lambda g: "trained:all")] if "all" in trained else [])
    pols += [(b, lambda g, b=b: b) for b in reps[0][1]["config"]["baselines"] if b != "random"]
    x = np.arange(len(gases))
    wdt = 0.8 / len(pols)
    fig, ax = plt.subplots(figsize=(12, 4))
    for i, (name, pol) in enumerate(pols):
        vals = [seed_spread(reps, env, pol(g), g, "mse") for g in gases]
        mean = [np.mean(v) if v else np.nan for v in vals]
        std = [np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in vals]
        ax.bar(x + i * wdt, mean, wdt, yerr=std, capsize=2, label=name)
        for j, v in enumerate(vals):
            ax.plot([x[j] + i * wdt] * len(v), v, ".", color="k", ms=3, zorder=3)
    ax.set_xticks(x + 0.4 - wdt / 2, [g.replace("_", "\n") for g in gases], fontsize=8)
    ax.set_ylabel("final MSE (lower is better)")
    ax.legend(fontsize=8)
    ax.set_title(f"final MSE across seeds {', '.join(str(s) for s, _ in reps)}, {ENV_TITLE[env]} "
                 "(bar: mean over seeds; line: ± 1 std; dots: each seed)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return path
