"""Train K seeds and keep the one best on validation: does it pick a policy that is better on test?

The all-types policy's test MSE swings widely with the training seed (RESULTS.md, "Experiment
`paper` across seeds"; "Which snapshot should the all-types policy keep?").  This study takes
trained models of one environment and:

1. scores each on one common set of validation fields, ``(VALID_STREAM, --validation-seed, k)``
   (a stream no training and no test uses), ``--validate-episodes`` episodes of mixed types;
2. scores each, and greedy, on one common test set, gdm-experiment's fields ``(--test-seed, k)``,
   ``--test-episodes`` per gas type;
3. for every K and every K-subset of the models, keeps the one of the lowest validation MSE (or
   ``mse_geomean``) and reports, over the subsets, the kept model's mean count of types at or under
   greedy's test MSE, how often it is at or under greedy on every type, and its mean MSE / greedy's.

With ``--type-specific EXPERIMENT_DIR`` (a gdm-experiment output tested on the same fields) each model
also counts the types where its MSE is within 5 % of that experiment's own-type policy: issue 7's
target for the all-types policy.  ``--section`` and ``--heading`` name the report's section, for a
study of its own (e.g. ``gas_reward_norm``, docs/training.md).

Cached in ``--out``/results.json (a rerun re-renders; ``--no-eval`` refuses to evaluate); a model's
results carry its file's SHA-256 and count only while the file at that path is the same.

    python scripts/seed_selection.py LABEL=MODEL.pt [LABEL=MODEL.pt ...] --out DIR [--validation-seed 99]
        [--validate-episodes 1200] [--test-seed 0] [--test-episodes 1000] [--workers 2] [--report FILE]
        [--keep BEST.pt] [--type-specific EXPERIMENT_DIR] [--group-by-prefix] [--section NAME] [--heading TEXT]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scripts.selection_study import _test, _validate, run_missing, save_json, short_gas_names, spent_text  # noqa: E402
from train.dqn import mse_geomean  # noqa: E402
from train.experiment_report import cell_metrics, within_all_types_tolerance  # noqa: E402

SECTION = "seed-selection"


def subsets_kept(scores: dict[str, float], k: int) -> list[str]:
    """For every k-subset of the labels (in the order given), the label of the lowest score in it;
    the earlier label on a tie."""
    labels = list(scores)
    kept = []
    for sub in itertools.combinations(labels, k):
        best = sub[0]
        for lab in sub[1:]:
            if scores[lab] < scores[best]:
                best = lab
        kept.append(best)
    return kept


def parse_models(items: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for it in items:
        lab, sep, path = it.partition("=")
        if not sep or not lab or not path:
            raise SystemExit(f"error: {it!r}: give LABEL=MODEL.pt")
        if lab in out:
            raise SystemExit(f"error: label {lab!r} given twice")
        if not Path(path).is_file():
            raise SystemExit(f"error: {path}: no such model file")
        out[lab] = path
    return out


def spread(mse: list[float], greedy: list[float]) -> float:
    """How unevenly a policy maps the gas types: its largest MSE / greedy's over the types divided by its
    smallest (1: the same standing against greedy on every type)."""
    r = [m / g for m, g in zip(mse, greedy)]
    return max(r) / min(r)


def own_type_mse(exp_dir: Path, obstacle: bool, test_seed: int, test_episodes: int) -> list[float]:
    """Each gas type's own policy's test MSE in gdm-experiment output ``exp_dir``, which must have been
    tested on the same fields, ``(test_seed, k)`` for k < test_episodes."""
    from gdm_edge.plume import GAS_NAMES

    path = exp_dir / "results.json"
    try:
        res = json.loads(path.read_text())
        cfg, ok = res["config"], isinstance(res["tasks"], dict)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"error: {path}: not a gdm-experiment results.json ({type(e).__name__})")
    if not ok:
        raise SystemExit(f"error: {path}: not a gdm-experiment results.json (its tasks are not a table)")
    if (int(cfg["seed"]), int(cfg["test_episodes"])) != (test_seed, test_episodes):
        raise SystemExit(f"error: {exp_dir} was tested on (seed {cfg['seed']}, {cfg['test_episodes']} episodes), "
                         f"not on (seed {test_seed}, {test_episodes} episodes)")
    env = "obstacle" if obstacle else "plain"
    cells = {g: cell_metrics(res, env, f"trained:{g}", g) for g in GAS_NAMES}
    missing = [g for g, m in cells.items() if m is None]
    if missing:
        raise SystemExit(f"error: {exp_dir} has no own-type evaluation of {', '.join(missing)} ({env})")
    return [float(cells[g]["mse"]["mean"]) for g in GAS_NAMES]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="LABEL=MODEL.pt, all of one environment (obstacle or not)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--validation-seed", type=int, default=99)
    ap.add_argument("--validate-episodes", type=int, default=1200)
    ap.add_argument("--test-seed", type=int, default=0)
    ap.add_argument("--test-episodes", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--no-eval", action="store_true")
    ap.add_argument("--title", default="", help="a name for this set of models (the report's heading)")
    ap.add_argument("--report")
    ap.add_argument("--keep", metavar="MODEL.pt", help="copy the model of the lowest validation MSE here")
    ap.add_argument("--type-specific", metavar="EXPERIMENT_DIR",
                    help="a gdm-experiment output tested on the same fields: count, per model, the types where it is "
                         "within 5 %% of that experiment's own-type policy (issue 7's target)")
    ap.add_argument("--group-by-prefix", action="store_true",
                    help="also average the models by their label's prefix (up to its first '-'), e.g. none-seed0 "
                         "and none-seed1 against greedy-seed0 and greedy-seed1")
    ap.add_argument("--section", help="the report's section (default seed-selection-plain or -obstacle)")
    ap.add_argument("--heading", help="the report section's heading (default: the seed-selection question)")
    a = ap.parse_args(argv)
    if a.report:  # before the work, not at its end
        from train.docsection import check_script_report

        check_script_report("seed_selection", a.report)
    if a.validate_episodes <= 0 or a.test_episodes <= 0:
        raise SystemExit("error: --validate-episodes and --test-episodes must be > 0")
    from gdm_edge.plume import GAS_NAMES
    from train.qpolicy import TorchQPolicy

    models = parse_models(a.models)
    envs = {lab: TorchQPolicy.load(p).env_config() for lab, p in models.items()}
    obstacles = {e.obstacle for e in envs.values()}
    if len(obstacles) != 1 or len({e.grid_size for e in envs.values()}) != 1:
        raise SystemExit("error: the models are of different environments (obstacle or grid): compare like with like")
    obstacle = obstacles.pop()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cache_path = out / "results.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    for k in ("validation", "test"):
        cache.setdefault(k, {})
    t0 = time.perf_counter()

    def save() -> None:
        save_json(cache_path, cache)

    V, T, VS, TS = a.validate_episodes, a.test_episodes, a.validation_seed, a.test_seed
    n = run_missing({f"{p}|{VS}|{V}": (_validate, p, V, VS, 200) for p in models.values()},
                    cache["validation"], a.workers, save, a.no_eval, cache_path, t0)
    jobs = {f"{p}|{TS}|{g}|{T}": (_test, "trained:all", p, obstacle, g, T, TS) for p in models.values() for g in GAS_NAMES}
    jobs.update({f"greedy|{obstacle}|{TS}|{g}|{T}": (_test, "greedy", None, obstacle, g, T, TS) for g in GAS_NAMES})
    n += run_missing(jobs, cache["test"], a.workers, save, a.no_eval, cache_path, t0)
    wall = time.perf_counter() - t0
    if n:
        cache.setdefault("invocations", []).append({"evaluations": n, "wall_s": round(wall, 1), "workers": a.workers})
        save()

    own = own_type_mse(Path(a.type_specific), obstacle, TS, T) if a.type_specific else None
    greedy = [cache["test"][f"greedy|{obstacle}|{TS}|{g}|{T}"]["mean"] for g in GAS_NAMES]
    val, test, le, ratio = {}, {}, {}, {}
    for lab, p in models.items():
        v = cache["validation"][f"{p}|{VS}|{V}"]
        val[lab] = {"mse": float(np.mean(v["mse"])), "mse_geomean": mse_geomean(v["mse"], v["gas"])}
        test[lab] = [cache["test"][f"{p}|{TS}|{g}|{T}"]["mean"] for g in GAS_NAMES]
        le[lab] = sum(m <= gr for m, gr in zip(test[lab], greedy))
        ratio[lab] = float(np.mean([m / gr for m, gr in zip(test[lab], greedy)]))
    short = short_gas_names()
    env = "with obstacle" if obstacle else "no obstacle"
    L = [f"**{a.title or 'models'}** ({env}): validation on {V} common fields (VALID_STREAM, {VS}, k); test MSE "
         f"per type on (seed {TS}, k), {T} episodes each; bold where at or under greedy's; "
         "its spread: the largest MSE / greedy's over the types divided by the smallest", "",
         "| model | validation MSE | validation mse_geomean | " + " | ".join(short) + " | ≤ greedy | MSE / greedy's | its spread |"
         + (" within 5 % of own type |" if own else ""),
         "|---" * (len(GAS_NAMES) + 6 + bool(own)) + "|",
         "| greedy | – | – | " + " | ".join(f"{x:.3f}" for x in greedy) + " | – | 1 | 1 |" + (" – |" if own else "")]
    if own:
        L.append(f"| own type ({a.type_specific}) | – | – | " + " | ".join(f"{x:.3f}" for x in own)
                 + f" | {sum(m <= gr for m, gr in zip(own, greedy))}/{len(GAS_NAMES)} | "
                 f"{np.mean([m / gr for m, gr in zip(own, greedy)]):.3f} | {spread(own, greedy):.3f} | – |")
    for lab in models:
        cells = [f"**{m:.3f}**" if m <= gr else f"{m:.3f}" for m, gr in zip(test[lab], greedy)]
        within = (f" {sum(within_all_types_tolerance(m, o) for m, o in zip(test[lab], own))}/{len(GAS_NAMES)} |"
                  if own else "")
        L.append(f"| {lab} | {val[lab]['mse']:.3f} | {val[lab]['mse_geomean']:.3f} | " + " | ".join(cells)
                 + f" | {le[lab]}/{len(GAS_NAMES)} | {ratio[lab]:.3f} | {spread(test[lab], greedy):.3f} |" + within)
    rho = float(np.corrcoef([val[x]["mse"] for x in models], [ratio[x] for x in models])[0, 1]) if len(models) > 2 else float("nan")
    if a.group_by_prefix:
        groups: dict[str, list[str]] = {}
        for lab in models:
            groups.setdefault(lab.split("-", 1)[0], []).append(lab)
        L += ["", "Means over the models of each label prefix:", "",
              "| prefix | models | validation MSE | types ≤ greedy | MSE / greedy's | its spread |"
              + (" types within 5 % of own type |" if own else ""), "|---" * (6 + bool(own)) + "|"]
        for pre, labs in groups.items():
            m = lambda f: float(np.mean([f(x) for x in labs]))  # noqa: E731
            L.append(f"| {pre} | {len(labs)} | {m(lambda x: val[x]['mse']):.3f} | {m(lambda x: le[x]):.2f} | "
                     f"{m(lambda x: ratio[x]):.3f} | {m(lambda x: spread(test[x], greedy)):.3f} |"
                     + (f" {m(lambda x: sum(within_all_types_tolerance(t, o) for t, o in zip(test[x], own))):.2f} |"
                        if own else ""))
    L += ["", f"Validation MSE against test MSE / greedy's over the {len(models)} models: Pearson r = {rho:.2f}.", "",
          "Keeping the best of K on validation, over every K-subset of the models:", "",
          "| K | subsets | by | kept: mean types ≤ greedy | kept: ≤ greedy on all 6 | kept: mean MSE / greedy's |",
          "|---|---|---|---|---|---|"]
    for k in range(1, len(models) + 1):
        for by in ("mse", "mse_geomean") if k > 1 else ("mse",):
            kept = subsets_kept({x: val[x][by] for x in models}, k)
            L.append(f"| {k} | {len(kept)} | {by if k > 1 else '–'} | {np.mean([le[x] for x in kept]):.2f} | "
                     f"{sum(le[x] == len(GAS_NAMES) for x in kept)}/{len(kept)} | "
                     f"{np.mean([ratio[x] for x in kept]):.3f} |")
    best = subsets_kept({x: val[x]["mse"] for x in models}, len(models))[0]
    L += ["", f"Lowest validation MSE: **{best}** ({val[best]['mse']:.3f})."]
    text = "\n".join(L)
    print(text)
    if a.keep:
        import shutil

        Path(a.keep).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(models[best], a.keep)
        print(f"kept {best}: {models[best]} -> {a.keep}")
    if a.report:
        from gdm_edge import __version__
        from train.docsection import replace_section

        cmd = shlex.join(["python", "scripts/seed_selection.py", *(argv if argv is not None else sys.argv[1:])])
        tag = "obstacle" if obstacle else "plain"
        heading = a.heading or "Train several seeds, keep the best on validation?"
        head = [f"## {heading} ({env}; issues 3 and 7)", "",
                f"Command: `{cmd}`; gdm-edge {__version__}, Python {platform.python_version()}; models as listed "
                f"(each its own training; RESULTS.md's sections say how); evaluation wall time "
                f"{spent_text(cache)}; this invocation {wall:.0f} s.", "", ""]
        replace_section(a.report, a.section or f"{SECTION}-{tag}", "\n".join(head) + text + "\n", title="Results")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
