"""Train one policy of a gdm-experiment grid, exactly as the grid's own train task does, and cache it.

    python scripts/train_grid_task.py train/configs/experiment_paper.toml --out docs/experiments/paper --seed 2 --task plain/all

``--seed S`` is the replicate (its directory is ``DIR_seedS``, as with ``gdm-experiment --seeds``).  The
task is the grid's spec, run by the grid's own ``execute`` with the directory held: a cached training
is not run again, a checkpoint of the same training is resumed (of another one: trained again, with
gdm-experiment's warning), the policy's cached evaluations are dropped first, and the result goes
into the replicate's cache.  Then ``gdm-experiment ... --no-train``
evaluates and reports it.  This is for a replicate that needs one policy: ``gdm-experiment --seed S``
would train all of them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gdm_edge.cli import entry
from gdm_edge.errors import ConfigError
from train.experiment import Cache, execute, load_config, plan, replicate_dir, with_seed
from train.runlock import hold


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("config", help="experiment TOML")
    p.add_argument("--out", required=True, help="the grid's results directory (its seed's)")
    p.add_argument("--seed", type=int, help="the replicate (default: the config's seed)")
    p.add_argument("--task", required=True, help="ENV/GAS of the training, e.g. plain/all")
    a = p.parse_args(argv)
    base = load_config(a.config)
    seed = base.seed if a.seed is None else a.seed
    cfg, out = with_seed(base, seed), replicate_dir(Path(a.out), base, seed)
    trains, _ = plan(cfg, out, Path(a.config).resolve().parent)
    names = {f"{s['env']}/{s['gas']}": s for s in trains}
    if a.task not in names:
        raise ConfigError("--task", a.task, "one of " + ", ".join(names))
    spec = names[a.task]
    cache = Cache(out)
    with hold(out, "train_grid_task"):
        execute([spec], [], cache, "local", 1, None)
    res = cache.get(spec)
    print(json.dumps({"task": a.task, "dir": spec["dir"], **{k: v for k, v in res.items() if k != "metrics"}}))
    return 0


if __name__ == "__main__":
    entry(main, "train_grid_task")()
