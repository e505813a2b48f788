"""``gdm-train``: learn a GDM-Net policy (Double DQN + GP reward, paper Algorithm 1).

Writes ``DIR/model.pt``, ``DIR/config.toml`` (the resolved config),
``DIR/metrics.csv`` (one row per episode), ``DIR/training.png`` (rolling
means, the paper's Fig. 3) and ``DIR/checkpoint.pt`` (every
``checkpoint_every`` episodes, at the end and on Ctrl-C; ``--resume``
continues from it).  With ``validate_every`` > 0 (fast.toml) the greedy policy
is scored on held-out validation fields every so many episodes
(``DIR/validation.csv``) and model.pt is the best snapshot, not the last.

Config precedence: TrainConfig defaults (= Table II = train/configs/paper.toml)
< ``--config FILE.toml`` < flags.  With ``--resume`` the base is the config
stored in the checkpoint instead of the defaults.
"""

from __future__ import annotations

import csv
import logging
import signal
import threading
from pathlib import Path
from typing import Any, Callable

from gdm_edge.cli import (STOP_SIGNALS, ArgumentParser, emit, entry, not_ignored, progress_bar, refuse_an_input_as_output,
                          remove_output, require_extra)
from gdm_edge.config import asdict, build, load_toml, merge_tables, override, to_toml
from gdm_edge.env import METRICS
from gdm_edge.errors import ConfigError, InputFileError
from gdm_edge.plume import parse_gas_list

log = logging.getLogger(__name__)

SUMMARY_METRICS = METRICS  # the summary, validation and --json report the episode metrics gdm-eval does


def build_parser() -> ArgumentParser:
    from train.envconfig_cli import add_env_flags

    p = ArgumentParser(prog="gdm-train", description=__doc__.splitlines()[0])
    p.add_argument("--gas", help="gas name, A-F, a comma list, or 'all' (each episode draws one); default neutral")
    p.add_argument("--episodes", type=int, help="training episodes in total (default 5000)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--config", help="TOML with TrainConfig fields ([env] and [qnet] tables nest), e.g. "
                                    "train/configs/fast.toml; a bare name looks in train/configs/")
    p.add_argument("--device", help="cpu or cuda")
    p.add_argument("--num-envs", type=int, help="episodes stepped together")
    p.add_argument("--updates-per-step", type=float, help="gradient updates per environment transition")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--checkpoint-every", type=int, help="episodes between checkpoints")
    p.add_argument("--rolling-window", type=int, help="episodes in training.png's rolling means")
    p.add_argument("--validate-every", type=int, help="episodes between validation checks; model.pt = the best "
                                                      "validated snapshot (0: off, model.pt = the last network)")
    p.add_argument("--time-limit", type=float, metavar="SECONDS",
                   help="a wall-time budget (resumes included): stop (resumable) before a batch and the closing "
                        "validation would pass it; model.pt = the best validated so far (0: no limit)")
    p.add_argument("--keep-snapshots", action="store_true", default=None,
                   help="with validation: also write each validated network to DIR/snapshots/episode_NNNNNN.pt")
    p.add_argument("--gas-reward-norm", metavar="none|greedy",
                   help="with several gas types: 'greedy' scales each type's rewards in the replay by mean/greedy's "
                        "mean reward on that type (default none: Eq. 3 as is)")
    start = p.add_mutually_exclusive_group()  # a resume keeps the training that --overwrite would start over
    start.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pt")
    start.add_argument("--overwrite", action="store_true",
                       help="start over in a DIR that holds a training, removing its outputs first (without it, "
                            "and without --resume, that is refused)")
    p.add_argument("--stop-after", type=int, help="stop (with a checkpoint) after this many episodes of this invocation, "
                                                  "rounded up to whole batches of --num-envs")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_env_flags(p)
    return p


def flag_overrides(args) -> dict[str, Any]:
    from train.envconfig_cli import env_overrides

    out = {f"env.{k}": v for k, v in env_overrides(args).items()}
    out.update({
        "gas": args.gas,
        "episodes": args.episodes,
        "seed": args.seed,
        "device": args.device,
        "num_envs": args.num_envs,
        "updates_per_step": args.updates_per_step,
        "threads": args.threads,
        "checkpoint_every": args.checkpoint_every,
        "rolling_window": args.rolling_window,
        "validate_every": args.validate_every,
        "keep_snapshots": args.keep_snapshots,
        "gas_reward_norm": args.gas_reward_norm,
        "time_limit_s": args.time_limit,
    })
    return out


def resolve_config(args, base: dict | None = None, table: dict | None = None):
    """TrainConfig from (rising priority) ``base`` (or the defaults), ``--config`` (or, given, its
    parsed ``table``), flags."""
    from train.train_config import TrainConfig, config_path

    if args.episodes is not None and args.episodes < 1:
        raise ConfigError("--episodes", args.episodes, "an integer >= 1")
    if args.stop_after is not None and args.stop_after < 1:
        raise ConfigError("--stop-after", args.stop_after, "an integer >= 1")
    cfg = build(TrainConfig, base) if base is not None else TrainConfig()
    if table is not None or args.config:
        data = table if table is not None else load_toml(config_path(args.config))
        cfg = build(TrainConfig, merge_tables(asdict(cfg), data))
    return override(cfg, flag_overrides(args))




def check_resumable(saved: dict, cfg, ckpt: Path, checks: bool = False) -> None:
    """A resume must keep what the stored networks and replay were made for and the seed
    (``FIXED_ON_RESUME``: the seed, the gas, the environment and its GP and plume, the network, the
    replay's size and reward scale), and, where it keeps the checkpoint's validation checks (``checks``:
    it has some and the resume validates), what their scores mean (``FIXED_WITH_CHECKS``: the validation
    episodes and ``select_by``): InputFileError naming each field that differs, and how to train anew."""
    import json

    from train.train_config import FIXED_ON_RESUME, FIXED_WITH_CHECKS, TrainConfig

    had, want = build(TrainConfig, saved).flat_fields(), cfg.flat_fields()
    fixed = FIXED_ON_RESUME + (FIXED_WITH_CHECKS if checks else ())
    tables = tuple(f for f in fixed if f.endswith("."))

    def differs(k: str) -> bool:
        a, b = had.get(k), want.get(k)
        return parse_gas_list(a) != parse_gas_list(b) if k == "gas" else a != b  # "D" is "neutral"; order counts

    diffs = [f"{k} {json.dumps(had.get(k))} -> {json.dumps(want.get(k))}" for k in sorted(set(had) | set(want))
             if (k in fixed or k.startswith(tables)) and differs(k)]
    if diffs:
        raise InputFileError(ckpt, "a resume keeps the gas, seed, environment, GP, network and replay of the training "
                                   "it continues (and, with its validation checks, their episodes and metric), and "
                                   f"these differ: {', '.join(diffs)}; start a new training there with --overwrite "
                                   "(or pass another --out)")


# -- outputs ------------------------------------------------------------------
def read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def write_metrics(path: Path, rows: list[dict], mode: str) -> None:
    from train.train_config import METRIC_COLUMNS

    new = mode == "w" or not path.is_file()
    with path.open(mode, newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        if new:
            w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in METRIC_COLUMNS})


VALIDATION_COLUMNS = ("episode", "reward", "unique_cells", "mse", "uncertainty", "mse_geomean", "best_episode",
                      "wall_s")


def write_validation(path: Path, rows: list[dict]) -> None:
    """DIR/validation.csv: one row per validation check (rewritten whole; a few rows)."""
    if not rows:
        if path.exists():
            path.unlink()
        return
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=VALIDATION_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def rolling_mean(x, window: int):
    """Trailing mean over up to ``window`` values (shorter at the start)."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(0, i - window)
    return (c[i] - c[lo]) / (i - lo)


def plot_training(rows: list[dict], path: Path, window: int, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ep = np.array([int(r["episode"]) for r in rows])
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    labels = {"reward": "episodic reward", "unique_cells": "unique cells visited", "mse": "final MSE",
              "uncertainty": "final uncertainty"}
    for ax, key in zip(axes.ravel(), SUMMARY_METRICS):
        ax.plot(ep, rolling_mean([float(r[key]) for r in rows], window), lw=1.2)
        ax.set_title(labels[key], fontsize=10)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("episode")
    fig.suptitle(f"{title} ({window}-episode rolling mean)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summarize(rows: list[dict], trainer, interrupted: bool, out: Path, hosts: list[dict] | None = None) -> dict:
    """The run's summary (``--json``).  ``threads``: the torch thread counts of the stretches that
    trained it (``hosts``, default the trainer's; where a checkpoint predates them, none)."""
    import numpy as np

    last = rows[-100:]
    res: dict[str, Any] = {
        "episodes": trainer.episodes_done,
        "env_steps": trainer.env_steps,
        "env_steps_per_s": round(trainer.env_steps / trainer.wall_s, 1) if trainer.wall_s > 0 else None,
        "wall_s": round(trainer.wall_s, 3),
        "updates": trainer.updates,
        "threads": sorted({int(h["threads"]) for h in (trainer.hosts if hosts is None else hosts) if "threads" in h}),
        "interrupted": interrupted,
        "time_limited": trainer.time_limited,
        "out": str(out),
        "summary_episodes": len(last),  # the episodes the reward, unique_cells, mse and uncertainty average
    }
    for k in SUMMARY_METRICS:
        res[k] = float(np.mean([float(r[k]) for r in last])) if last else None
    if trainer.best is not None:
        best = next(r for r in trainer.validation_rows if r["episode"] == trainer.best["episode"])
        res["selected"] = {"episode": trainer.best["episode"], "select_by": trainer.cfg.select_by,
                           "validation": {k: best[k] for k in SUMMARY_METRICS}}
    return res


def human(r: dict) -> str:
    head = "interrupted" if r["interrupted"] else "stopped at the time limit" if r.get("time_limited") else "trained"
    lines = [f"{head}: {r['episodes']} episodes, {r['env_steps']} env steps, {r['updates']} updates in "
             f"{r['wall_s']:.1f} s ({r['env_steps_per_s']} env-steps/s) -> {r['out']}"]
    if r["reward"] is not None:
        lines.append(f"last {r.get('summary_episodes', 100)} episodes: " + ", ".join(f"{k} {r[k]:.3f}" for k in SUMMARY_METRICS))
    if r.get("selected"):
        sel = r["selected"]
        lines.append(f"model.pt = snapshot of episode {sel['episode']} (best validation {sel['select_by']}): "
                     + ", ".join(f"{k} {v:.3f}" for k, v in sel["validation"].items()))
    return "\n".join(lines)


TRAINING_FILES = ("checkpoint.pt", "model.pt", "metrics.csv")


def refuse_a_training_in(out: Path) -> None:
    """A fresh run would rewrite the metrics and model of the training already in ``out`` (hours of
    work, for a paper-scale one, lost to a forgotten ``--resume``): InputFileError, saying how far it got."""
    kept = [n for n in TRAINING_FILES if (out / n).is_file()]
    if not kept:
        return
    from train.checkpoint import training_progress

    got = training_progress(out)
    what = (f"a training checkpointed at episode {got[1]['episodes_done']} of {got[0].get('episodes', '?')}"
            if got else "a training's " + ", ".join(kept))
    raise InputFileError(out, f"holds {what}; continue it with --resume, start over with --overwrite, "
                              "or pass another --out")


WRITTEN = (*TRAINING_FILES, "config.toml", "validation.csv", "training.png")
"""The files a run writes in its --out (beside SNAPSHOTS and run.lock)."""
SNAPSHOTS = "snapshots"
"""The folder of ``keep_snapshots``' validated networks, in the --out."""


def clear_a_training_in(out: Path) -> None:
    """--overwrite: remove the outputs of the training in ``out`` (WRITTEN, the checkpoint first, and
    SNAPSHOTS) before this run writes its own. They stayed until this run's first checkpoint, and a
    --resume in between (this run killed early) went on from the old checkpoint under the new config.toml."""
    for name in WRITTEN:
        remove_output(out / name, "the previous training's")
    remove_output(out / SNAPSHOTS, "the previous training's", folder=True)


def main(argv: list[str] | None = None, on_stop: Callable[[int], None] | None = None) -> int:
    """gdm-train; ``on_stop(signum)``, given, is called by the stop handler at each stop signal
    (Ctrl-C, SIGTERM, SIGHUP) the training takes: how gdm-experiment's local workers tell their driver
    that a signal to the process group reached them."""
    args = build_parser().parse_args(argv)
    require_extra("train", "torch", "tqdm", "matplotlib")
    if args.config:  # DIR/config.toml as --config: the run would write its own over it
        from train.train_config import config_path

        refuse_an_input_as_output([("--out", Path(args.out) / n) for n in WRITTEN], [("--config", config_path(args.config))])
    from train.runlock import hold

    with hold(Path(args.out), "gdm-train"):
        return _train(args, on_stop)


def _train(args, on_stop: Callable[[int], None] | None = None) -> int:
    """gdm-train's body, with ``--out`` held (train.runlock)."""
    out = Path(args.out)
    ckpt_path = out / "checkpoint.pt"
    saved_state = None
    if args.resume:
        from train.checkpoint import load_training_state

        saved_cfg, saved_state = load_training_state(ckpt_path)
        cfg = resolve_config(args, base=saved_cfg)
        checks = cfg.validate_every > 0 and bool((saved_state.get("validation") or {}).get("rows"))
        check_resumable(saved_cfg, cfg, ckpt_path, checks)
    else:
        cfg = resolve_config(args)  # torch-free: a bad flag or config is refused at once, not after torch's import
        if not args.overwrite:
            refuse_a_training_in(out)
    from train.checkpoint import save_model, save_training_state
    from train.dqn import Trainer, TrainingDiverged
    from train.qnet import QNet

    if cfg.keep_snapshots and cfg.validate_every <= 0:
        log.warning("keep_snapshots: no snapshots will be written, validation is off (set --validate-every N)")
    # before anything is written: the device ('cuda' where torch has none), the memory and the gas
    # reward norm are refused here, and a refused run leaves nothing (a resume: its files as they were)
    trainer = Trainer(cfg)
    if saved_state is not None:
        trainer.load_state_dict(saved_state)
    out.mkdir(parents=True, exist_ok=True)
    if args.overwrite:  # the start-up checks passed: nothing of the old training is left to be taken for this one
        clear_a_training_in(out)
    # a resume of a finished run (how gdm-experiment --no-train re-reads one) trains nothing: its
    # config.toml, its hosts and the summary's threads stay those that trained it, whatever the flags
    idle = saved_state is not None and int(saved_state["counters"]["episodes_done"]) >= cfg.episodes
    if not idle:
        (out / "config.toml").write_text(to_toml(cfg), encoding="utf-8")

    metrics_path = out / "metrics.csv"
    if saved_state is not None:
        rows = read_metrics(metrics_path)[: trainer.episodes_done]  # drop rows past the checkpoint
        if not idle:  # a finished run's are its checkpoint's
            write_metrics(metrics_path, rows, "w")
        log.info("resumed at episode %d of %d", trainer.episodes_done, cfg.episodes)
        if trainer.host_change and not idle:
            log.warning("resumed with a different %s: the run goes on, but not bit for bit as an uncut run would "
                        "(model.pt lists both under config.hosts)", ", ".join(trainer.host_change))
    else:
        rows = []
        write_metrics(metrics_path, [], "w")

    def model_extra() -> dict:
        extra = {"train": trainer.cfg.trainer_fields(), "episodes_done": trainer.episodes_done,
                 "hosts": [dict(h) for h in trainer.hosts]}
        if trainer.cfg.gas_reward_norm != "none":
            extra["gas_reward_weights"] = dict(trainer.reward_weights)
        return extra

    saved_at = [trainer.episodes_done if saved_state is not None else None]  # the checkpoint on disk

    def checkpoint() -> None:
        save_training_state(ckpt_path, asdict(cfg), trainer.state_dict())
        saved_at[0] = trainer.episodes_done
        extra = model_extra()
        net = trainer.online
        if trainer.best is not None:  # validation on: the model is the best validated snapshot
            net = QNet(cfg.env.grid_size, cfg.qnet)
            net.load_state_dict(trainer.selected_weights())
            extra["selected"] = {"episode": trainer.best["episode"], "select_by": cfg.select_by,
                                 "validation_score": trainer.best["score"]}
        save_model(out / "model.pt", net, cfg.env, cfg.gases, extra)

    validation_path = out / "validation.csv"
    if not idle:  # the checks kept (rows past the checkpoint dropped; none with validation off now)
        write_validation(validation_path, trainer.validation_rows)

    def on_validate(row: dict) -> None:
        write_validation(validation_path, trainer.validation_rows)
        if cfg.keep_snapshots:  # the network just validated (no update since)
            (out / SNAPSHOTS).mkdir(exist_ok=True)
            save_model(out / SNAPSHOTS / f"episode_{row['episode']:06d}.pt", trainer.online, cfg.env, cfg.gases,
                       {**model_extra(), "validation": {k: v for k, v in row.items() if k != "best_episode"}})
        log.info("validation at episode %d: %s; best so far: episode %d", row["episode"],
                 ", ".join(f"{k} {row[k]:.3f}" for k in SUMMARY_METRICS), row["best_episode"])

    stopping = trainer.stop_at(args.stop_after) - trainer.episodes_done
    if args.stop_after is not None and stopping > args.stop_after:
        log.info("--stop-after %d: stopping after %d episodes, the whole batches of %d (num_envs) that hold them "
                 "(a batch cut short could not be resumed bit for bit)", args.stop_after, stopping, cfg.num_envs)
    bar = progress_bar(total=cfg.episodes, initial=trainer.episodes_done, desc="train", unit="ep",
                       disable=args.no_progress, dynamic_ncols=True)
    last_ckpt = [trainer.episodes_done // cfg.checkpoint_every]
    # what the checkpoint on disk holds: a resumed, finished run changes nothing unless its closing check runs
    # (one a second Ctrl-C stopped, made now and saved: it was made at every resume and never kept)
    loaded_at = (trainer.episodes_done, trainer.env_steps, len(trainer.validation_rows)) \
        if saved_state is not None else None

    def on_batch(new_rows: list[dict]) -> None:
        rows.extend(new_rows)
        write_metrics(metrics_path, new_rows, "a")
        recent = rows[-100:]
        bar.update(len(new_rows))
        bar.set_postfix(eps=f"{new_rows[-1]['epsilon']:.3f}",
                        R=f"{sum(float(r['reward']) for r in recent) / len(recent):.2f}",
                        steps_s=f"{trainer.env_steps / max(trainer.wall_s, 1e-9):.0f}", refresh=False)
        if trainer.episodes_done // cfg.checkpoint_every > last_ckpt[0]:
            last_ckpt[0] = trainer.episodes_done // cfg.checkpoint_every
            checkpoint()

    def on_sigint(signum, frame) -> None:
        if on_stop is not None:
            on_stop(signum)
        if trainer.stop_requested:  # a second Ctrl-C: stop in the middle of the batch
            trainer.abort_requested = True
            for s in previous:  # a third aborts at once
                signal.signal(s, signal.default_int_handler)
            return
        trainer.stop_requested = True
        left = cfg.episodes - trainer.episodes_done
        if left <= 0:  # nothing left to stop: the run ends as it would have (exit 0)
            log.info("the last episode is done: finishing the run (Ctrl-C again: stop now)")
        else:
            log.info("stopping after the %d episode(s) in flight, then writing a checkpoint (Ctrl-C again: stop now)",
                     min(cfg.num_envs, left))

    # signal handlers can only be set from the main thread (gdm-experiment may call main() from a worker);
    # SIGTERM (a scheduler's pre-emption: SLURM, docker stop, systemd) and SIGHUP (the terminal or ssh
    # session gone; unless ignored, as under nohup) count as a Ctrl-C
    in_main = threading.current_thread() is threading.main_thread()
    stops = (signal.SIGINT, *not_ignored(STOP_SIGNALS))
    # kept until the outputs are written: a Ctrl-C after the last batch (or during the closing check) ends
    # nothing early, and the checkpoint and model.pt are written whole
    previous = {s: signal.signal(s, on_sigint) for s in stops} if in_main else {}
    try:
        try:
            finished = trainer.train(on_batch=on_batch, stop_after=args.stop_after, on_validate=on_validate)
        except TrainingDiverged as e:
            kept = "no checkpoint was written" if saved_at[0] is None else \
                f"the checkpoint of episode {saved_at[0]} in {out} is kept"
            raise TrainingDiverged(f"{e}; {kept}; train again with a lower lr or with grad_clip_norm > 0 "
                                   "(--config)") from e
        finally:
            bar.close()
        changed = (trainer.episodes_done, trainer.env_steps, len(trainer.validation_rows)) != loaded_at
        if changed or not (out / "model.pt").is_file():
            # a resumed, finished run is not re-saved, unless its model.pt is gone (gdm-experiment removes one
            # that another training made)
            checkpoint()
        if rows and (changed or not idle):
            plot_training(rows, out / "training.png", cfg.rolling_window, f"gdm-train {cfg.gas}")
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    # a stop that came once the last episode (and its closing check) was done stopped nothing: exit 0, as
    # an undisturbed run (it was 130, and gdm-experiment took the finished training for an interrupted one)
    interrupted = trainer.stop_requested and not finished
    res = summarize(rows, trainer, interrupted, out, saved_state.get("hosts", []) if idle else None)
    emit(res, args.json, human)
    if not finished:
        more = " --time-limit 0 (or a longer limit)" if trainer.time_limited else ""
        log.info("stopped at episode %d of %d; continue with: gdm-train --out %s --resume%s",
                 trainer.episodes_done, cfg.episodes, out, more)
    return 130 if interrupted else 0


cli = entry(main, "gdm-train")
