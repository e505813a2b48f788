"""Generate a learnt-policy section of docs/RESULTS.md: train with gdm-train on one or
more seeds, then score every model next to the baselines with gdm-eval on the same test
episodes (disjoint from training's and validation's fields).

    python scripts/results_training.py --config fast --gas neutral --seeds 0 1 2 --out runs/results_fast_neutral
    python scripts/results_training.py --config paper --gas neutral --seeds 0 --out runs/results_paper_neutral

``--episodes N`` overrides the config's episode count; ``--parallel 2`` trains two seeds
at once (the wall times are then those of a shared machine, and the section says so).
Each training is single-threaded unless ``--train-args '--threads 2'`` says otherwise.
Seed S's model is ``OUT/seedS/model.pt``.  ``--reuse`` takes a seed's finished training from ``OUT/seedS`` (made by the same gdm-train command; its
counters and wall time are read from its checkpoint) instead of training it again.

With ``--train-args '--keep-snapshots'`` every validated network is also scored on the test
episodes, and the section says how soon the kept model (the best validated so far: what a run
stopped at that check leaves) scores greedy's MSE, with a figure in ``img/`` beside the report.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdm_edge import __version__  # noqa: E402
from scripts.paired_compare import paired, verdict  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.docsection import check_script_report, replace_section  # noqa: E402
from train.evaluate import METRICS  # noqa: E402
from train.provenance import NOT_RECORDED, cpu_isa, cpu_name  # noqa: E402

BASELINES = ("greedy", "random", "lawnmower", "limit")


def run_json(cmd: list[str]) -> dict:
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"results_training: `{' '.join(cmd)}` failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def host_label(h: dict) -> str:
    """A host record's CPU, with its kernels' instruction set where the record has one (since 2026-12-20)."""
    return h["cpu"] + (f" ({h['cpu_isa']})" if h.get("cpu_isa") else "")


def trained_elsewhere(runs: list[dict], here: dict | None = None) -> str:
    """'; trained on CPU X' where a model.pt names a host other than this one (model.pt records the CPU since
    2026-12-17, its kernels' instruction set since 2026-12-20: one CPU name covers Zen 3 and Zen 4, whose
    AVX2 and AVX-512 kernels give different floats and different wall times).  An older record without the
    instruction set matches on the name alone."""
    if here is None:
        here = {"cpu": cpu_name(), "cpu_isa": cpu_isa()}
    hosts = [h for r in runs for h in r.get("hosts", []) if h["cpu"] != NOT_RECORDED]
    other = [h for h in hosts if h["cpu"] != here["cpu"] or h.get("cpu_isa", here["cpu_isa"]) != here["cpu_isa"]]
    return f"; trained on {' and '.join(dict.fromkeys(map(host_label, hosts)))}" if other else ""


def reused(d: Path) -> dict:
    """The gdm-train --json fields this script reads, from a finished (or time-limited) run's checkpoint and model."""
    from train.checkpoint import training_progress

    got = training_progress(d)
    if got is None:
        sys.exit(f"results_training: {d} holds no readable training checkpoint; train it without --reuse")
    cfg, c = got
    if c["episodes_done"] < cfg["episodes"] and not c.get("time_limited"):  # a --time-limit stop is a finished job
        sys.exit(f"results_training: {d} stopped at episode {c['episodes_done']} of {cfg['episodes']}; "
                 f"finish it with gdm-train --out {d} --resume")
    tr = {"episodes": c["episodes_done"], "updates": c["updates"], "env_steps": c["env_steps"], "wall_s": c["wall_s"],
          "time_limited": bool(c.get("time_limited")), "reused": True}
    sel = load_checkpoint(d / "model.pt")["config"].get("selected")
    if sel:
        tr["selected"] = {"episode": sel["episode"], "select_by": sel["select_by"]}
    return tr


def episode_mse(path: Path) -> list[float]:
    """The per-episode final MSE of a ``gdm-eval --per-episode`` file, in episode order."""
    with open(path, newline="") as fh:
        return [float(r["mse"]) for r in sorted(csv.DictReader(fh), key=lambda r: int(r["episode"]))]


def paired_vs_greedy(ours: list[float], greedy: list[float]) -> str:
    """The per-episode MSE difference ours − greedy over the same test episodes, with its 95 % interval."""
    import numpy as np

    if len(ours) != len(greedy):
        raise ValueError(f"{len(ours)} against {len(greedy)} test episodes: not paired")
    p = paired(np.asarray(ours) - np.asarray(greedy))
    return f"{p['mean']:+.4f} ± {p['half']:.4f} ({verdict(p, 'ours lower', 'greedy lower')})"


def kept_at(d: Path, tr: dict) -> float | None:
    """Training wall time at which the kept snapshot was validated (validation.csv), or None without
    selection: a run stopped there (Ctrl-C keeps model.pt = the best so far) would have it."""
    sel = tr.get("selected")
    if not sel or not (d / "validation.csv").is_file():
        return None
    rows = [r for r in read_validation(d) if r["episode"] == int(sel["episode"])]
    return rows[-1]["wall_s"] if rows else None


def cells(x: dict) -> str:
    return (f"{x['reward']['mean']:.2f} ± {x['reward']['std']:.2f} | {x['unique_cells']['mean']:.1f} ± "
            f"{x['unique_cells']['std']:.1f} | {x['mse']['mean']:.3f} ± {x['mse']['std']:.3f} | "
            f"{x['uncertainty']['mean']:.3f} ± {x['uncertainty']['std']:.3f}")


def read_validation(d: Path) -> list[dict]:
    if not (d / "validation.csv").is_file():
        sys.exit(f"results_training: {d} has no validation.csv: --keep-snapshots needs validation "
                 "(a preset with validate_every > 0, or --validate-every N in --train-args)")
    with open(d / "validation.csv", newline="") as fh:
        return [{"episode": int(r["episode"]), "wall_s": float(r["wall_s"]), "val_mse": float(r["mse"]),
                 "best_episode": int(r["best_episode"])} for r in csv.DictReader(fh)]


def held_curve(checks: list[dict], test_mse: dict[int, float]) -> list[dict]:
    """At each validation check, the model a run stopped there would keep (model.pt = the best
    validated snapshot so far) and its test MSE, beside the snapshot's own."""
    return [{**c, "test_mse": test_mse[c["episode"]], "held_test_mse": test_mse[c["best_episode"]]} for c in checks]


def time_to(curve: list[dict], goal: float, budget_s: float) -> dict:
    """When the kept model first scores ``goal`` or lower on the test episodes, and what is kept at
    the budget (the last check validated within it)."""
    first = next((c for c in curve if c["held_test_mse"] <= goal), None)
    at_budget = [c for c in curve if c["wall_s"] <= budget_s]
    return {"first": first, "stays": first is not None and all(c["held_test_mse"] <= goal
                                                                for c in curve[curve.index(first):]),
            "at_budget": at_budget[-1] if at_budget else None}


def plot_time_to_quality(runs: list[dict], greedy_mse: float, budget_s: float, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for r, colour in zip(runs, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        t = [c["wall_s"] for c in r["curve"]]
        ax.step(t, [c["held_test_mse"] for c in r["curve"]], where="post", color=colour,
                label=f"seed {r['seed']}: model kept so far")
        ax.plot(t, [c["test_mse"] for c in r["curve"]], "o", ms=3, color=colour, alpha=0.5)
    ax.axhline(greedy_mse, color="k", ls="--", lw=1, label=f"greedy ({greedy_mse:.3f})")
    ax.axvline(budget_s, color="grey", ls=":", lw=1, label=f"{budget_s / 60:.0f} min")
    ax.set_xlabel("training wall time at the validation check (s)")
    ax.set_ylabel("test MSE (1000 episodes)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def variant_flags(episodes: int | None, train_args: str) -> str:
    """The gdm-train flags that make this run differ from its preset (``--episodes`` first):
    they name the section, so two variants never overwrite each other's."""
    return " ".join(filter(None, [f"--episodes {episodes}" if episodes is not None else "", train_args.strip()]))


def section_key(config: str, variant: str, gas: str, seeds: list[int] | tuple[int, ...] = (0,)) -> str:
    """The section's marker: its preset, variant flags and gas, and its seeds where they are not the
    default (0), so a further seed's run stands beside the first one's instead of overwriting it."""
    more = [] if list(seeds) == [0] else ["seeds", *map(str, seeds)]
    return "-".join(["training", config, *re.findall(r"[a-z0-9]+", variant.lower()), *more, gas])


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="fast")
    ap.add_argument("--gas", default="neutral")
    ap.add_argument("--episodes", type=int, help="training episodes (default: the config's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--test-episodes", type=int, default=1000)
    ap.add_argument("--test-seed", type=int, default=0)
    ap.add_argument("--parallel", type=int, default=1)
    ap.add_argument("--out", default="runs/results_fast_neutral")
    ap.add_argument("--report", default="docs/RESULTS.md")
    ap.add_argument("--reuse", action="store_true", help="use a finished OUT/seedS training instead of training")
    ap.add_argument("--train-args", default="", help="more gdm-train flags, e.g. '--validate-every 200' "
                                                      "(they name the section too)")
    ap.add_argument("--eval-args", default="", help="more gdm-eval flags for every model and baseline, e.g. "
                                                     "'--mean-weight 0' (score all with Eq. 3's reward)")
    ap.add_argument("--extra-baseline", action="append", default=[], metavar="SPEC",
                    help="one more baseline row: gdm-eval's --policy and flags, e.g. 'greedy --mean-weight 0.25'")
    ap.add_argument("--note", default="", help="a sentence for the section (e.g. what else ran on the machine)")
    return ap


def main() -> None:
    a = parser().parse_args()
    check_script_report("results_training", a.report)  # before the work, not at its end
    out = Path(a.out)
    t0 = time.perf_counter()
    ev = ["--gas", a.gas, "--episodes", str(a.test_episodes), "--seed", str(a.test_seed), *shlex.split(a.eval_args),
          "--json", "--no-progress"]

    def eval_cmd(policy: str, *flags: str) -> list[str]:  # flags after --eval-args, so they win
        return ["gdm-eval", "--policy", policy, *ev[:-2], *flags, *ev[-2:]]

    def train_cmd(seed: int | str) -> list[str]:
        ep = [] if a.episodes is None else ["--episodes", str(a.episodes)]
        more = shlex.split(a.train_args)
        threads = [] if "--threads" in more else ["--threads", "1"]  # single-threaded unless told otherwise
        return ["gdm-train", "--config", a.config, "--gas", a.gas, *ep, *more, "--seed", str(seed), *threads,
                "--out", str(out / f"seed{seed}"), "--json", "--no-progress"]

    snapshots = "--keep-snapshots" in shlex.split(a.train_args)  # then: how soon is the kept model good?

    def one(seed: int) -> dict:
        d = out / f"seed{seed}"
        tr = reused(d) if a.reuse and (d / "checkpoint.pt").is_file() else run_json(train_cmd(seed))
        r = run_json(eval_cmd(str(d / "model.pt"), "--per-episode", str(d / "test_episodes.csv"), "--overwrite"))
        print(f"seed {seed}: trained in {tr['wall_s']:.0f} s, test MSE {r['metrics']['mse']['mean']:.3f}",
              file=sys.stderr, flush=True)
        run = {"seed": seed, "train": tr, "metrics": r["metrics"], "kept_at_s": kept_at(d, tr),
               "hosts": load_checkpoint(d / "model.pt")["config"].get("hosts", [])}
        if snapshots:
            checks = read_validation(d)
            test = {c["episode"]: run_json(eval_cmd(str(d / "snapshots" / f"episode_{c['episode']:06d}.pt"),
                                                    "--threads", "1"))["metrics"]["mse"]["mean"] for c in checks}
            run["curve"] = held_curve(checks, test)
        return run

    with ThreadPoolExecutor(max(1, a.parallel)) as pool:
        runs = list(pool.map(one, a.seeds))
    out.mkdir(parents=True, exist_ok=True)
    pairing = ["--per-episode", str(out / "greedy_test_episodes.csv"), "--overwrite"]
    base = {p: run_json(eval_cmd(p, *(pairing if p == "greedy" else [])))["metrics"] for p in BASELINES}
    greedy_mse = episode_mse(out / "greedy_test_episodes.csv")
    for r in runs:
        r["vs_greedy"] = paired_vs_greedy(episode_mse(out / f"seed{r['seed']}" / "test_episodes.csv"), greedy_mse)
    for spec in a.extra_baseline:
        pol, *flags = shlex.split(spec)
        base[f"{pol} ({' '.join(flags)})" if flags else pol] = run_json(eval_cmd(pol, *flags))["metrics"]
    wall = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps({"runs": runs, "baselines": base}, indent=1), encoding="utf-8")

    g, rnd = base["greedy"], base["random"]
    seeds = " ".join(map(str, a.seeds))
    ep_flag = "" if a.episodes is None else f" --episodes {a.episodes}"
    variant = variant_flags(a.episodes, a.train_args)
    extra = f" `{variant}`" if variant else ""
    targs = f" --train-args='{a.train_args}'" if a.train_args else ""  # '=': a lone '--flag' is a value too
    targs += f" --eval-args='{a.eval_args}'" if a.eval_args else ""
    targs += "".join(f" --extra-baseline '{x}'" for x in a.extra_baseline)
    budget_s = 1200 if a.config == "paper" else 300  # the issue's goals: paper protocol 20 min, fast.toml 5 min
    seed_title = "" if a.seeds == [0] else f", seed{'s' if len(a.seeds) > 1 else ''} {', '.join(map(str, a.seeds))}"
    L = [f"## Learnt policy: `{a.config}` preset{extra} on `{a.gas}`{seed_title} (issue 3)", "",
         f"Command: `python scripts/results_training.py --config {a.config} --gas {a.gas}{ep_flag}{targs} --seeds {seeds} "
         f"--parallel {a.parallel}`: for each seed S, `{' '.join(train_cmd('S'))}`, "
         f"then `gdm-eval --policy P --gas {a.gas} --episodes {a.test_episodes} --seed {a.test_seed}"
         f"{' ' + a.eval_args if a.eval_args else ''}` for every "
         f"model and baseline (the same test episodes; disjoint from the training and validation fields). "
         f"gdm-edge {__version__}, Python {platform.python_version()}, {cpu_name()} ({os.cpu_count()} CPU cores)"
         f"{trained_elsewhere(runs)}, "
         f"{a.parallel} training(s) at a time{' (a shared machine: wall times include the contention)' if a.parallel > 1 else ''}; "
         f"whole script {wall:.0f} s"
         f"{' (evaluations only: the trainings were reused, their own wall times are in the table)' if any(r['train'].get('reused') for r in runs) else ''}."
         f"{' ' + a.note if a.note else ''}", "",
         "| policy | training: episodes / updates / wall | reward | unique cells | final MSE | final uncertainty |",
         "|---|---|---|---|---|---|"]
    for r in runs:
        tr = r["train"]
        at = f", validated at {r['kept_at_s']:.0f} s" if r.get("kept_at_s") is not None else ""
        sel = f", model = episode {tr['selected']['episode']} (best validation {tr['selected']['select_by']}{at})" \
            if tr.get("selected") else ""
        sel += " (training reused from an earlier run of the same command)" if tr.get("reused") else ""
        L.append(f"| gdm-net, seed {r['seed']}{sel} | {tr['episodes']} / {tr['updates']} / **{tr['wall_s']:.0f} s** | "
                 f"{cells(r['metrics'])} |")
    if len(runs) > 1:
        mean = {k: statistics.mean(r["metrics"][k]["mean"] for r in runs) for k in METRICS}
        sd = {k: statistics.pstdev(r["metrics"][k]["mean"] for r in runs) for k in METRICS}
        L.append(f"| gdm-net, mean over {len(runs)} seeds (± std of the seeds' means) | "
                 f"{statistics.mean(r['train']['wall_s'] for r in runs):.0f} s mean | "
                 + " | ".join(f"{mean[k]:.3f} ± {sd[k]:.3f}" for k in METRICS) + " |")
    for name, x in base.items():
        L.append(f"| {name} | | {cells(x)} |")
    mses = [r["metrics"]["mse"]["mean"] for r in runs]
    m_mean = statistics.mean(mses)
    under_greedy = sum(m <= g["mse"]["mean"] for m in mses)
    beats_random = all(r["metrics"]["unique_cells"]["mean"] > rnd["unique_cells"]["mean"]
                       and r["metrics"]["mse"]["mean"] < rnd["mse"]["mean"] for r in runs)
    over_reward = sum(r["metrics"]["reward"]["mean"] > g["reward"]["mean"] for r in runs)
    walls = [r["train"]["wall_s"] for r in runs]
    kept = [r["kept_at_s"] for r in runs if r.get("kept_at_s") is not None]
    L += ["", f"Against the issue's targets: MSE ≤ greedy's ({g['mse']['mean']:.3f}): **{under_greedy} of {len(runs)}** "
          f"seeds (mean {m_mean:.3f}; per-episode ours − greedy, 95 % interval: "
          + "; ".join(f"seed {r['seed']} {r['vs_greedy']}" for r in runs) + f"); MSE ≤ random's / 3 ({rnd['mse']['mean'] / 3:.3f}): "
          f"**{sum(m <= rnd['mse']['mean'] / 3 for m in mses)} of {len(runs)}**; beats random on unique cells and MSE: "
          f"**{'yes' if beats_random else 'no'}** (every seed); reward above greedy's: **{over_reward} of {len(runs)}**; "
          f"training wall time ≤ {budget_s // 60} min: **{sum(w <= budget_s for w in walls)} of {len(runs)}** "
          f"({', '.join(f'{w:.0f} s' for w in walls)})"
          + (f"; kept model validated within {budget_s // 60} min: **{sum(k <= budget_s for k in kept)} of {len(runs)}**"
             if len(kept) == len(runs) else "") + "."]
    key = section_key(a.config, variant, a.gas, a.seeds)
    if snapshots:
        fig = Path(a.report).parent / "img" / f"{key}.png"
        plot_time_to_quality(runs, g["mse"]["mean"], budget_s, fig,
                             f"gdm-train --config {a.config} --gas {a.gas}{ep_flag}: the kept model's test MSE over time")
        L += ["", f"How soon is the kept model as good as greedy? Every validated network was kept "
              f"(`--keep-snapshots`) and scored on the same {a.test_episodes} test episodes; at each check, the model a "
              f"run stopped there keeps (model.pt = the best validated so far: what Ctrl-C leaves) is compared with "
              f"greedy's {g['mse']['mean']:.3f}. Curves: `{fig.relative_to(Path(a.report).parent)}`.", "",
              f"![time to quality]({fig.relative_to(Path(a.report).parent)})", "",
              f"| seed | checks | kept model first ≤ greedy's MSE | and from then on | kept at {budget_s // 60} min "
              f"(last check within it): episode, test MSE | best snapshot on the test episodes (not selectable) |",
              "|---|---|---|---|---|---|"]
        reach = []
        for r in runs:
            tt = time_to(r["curve"], g["mse"]["mean"], budget_s)
            f, b = tt["first"], tt["at_budget"]
            best = min(r["curve"], key=lambda c: c["test_mse"])
            reach.append(b is not None and b["held_test_mse"] <= g["mse"]["mean"])
            L.append(f"| {r['seed']} | {len(r['curve'])} | "
                     + (f"**{f['wall_s']:.0f} s** (check at episode {f['episode']}, keeps episode "
                        f"{f['best_episode']}: {f['held_test_mse']:.3f})" if f else "never") + " | "
                     + ("yes" if tt["stays"] else "no") + " | "
                     + (f"{b['best_episode']} (check at {b['wall_s']:.0f} s), **{b['held_test_mse']:.3f}**" if b else "none") + " | "
                     + f"{best['episode']}: {best['test_mse']:.3f} |")
        L += ["", f"Kept model at {budget_s // 60} min ≤ greedy's test MSE: **{sum(reach)} of {len(runs)}** seeds."]
    if a.extra_baseline:
        L += ["", "A row with flags in brackets ran in the environment those flags make (e.g. greedy on σ² + λ·μ²), "
              "so its reward column is the reward it was given, not comparable with the others'; its other columns are."]
    replace_section(a.report, key, "\n".join(L), title="Results")
    print(f"wrote {a.report} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
