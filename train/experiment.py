"""``gdm-experiment CONFIG.toml --out DIR [--engine local|ray]``: the paper's train × test grid.

Units of work (tasks), each cached as JSON under ``DIR/tasks/`` so an
interrupted run resumes where it stopped and a finished one re-renders at
once:

* ``train/<env>/<gas>`` — ``gdm-train`` of one policy per gas type (and one
  for ``all``, a policy for a gas of unknown type), per environment
  (``plain``, ``obstacle``), into ``DIR/train/<env>/<gas>/``;
* ``eval/<env>/<policy>/<test gas>`` — ``gdm-eval``'s metrics for every
  trained × tested pair and for every baseline (random, greedy, lawnmower and
  the unconstrained ``limit``) over the configured test episodes.

Engines: ``local`` runs the tasks in the standard library's process pool,
sized to the machine; ``ray`` runs the same task function on a Ray cluster
(``--address auto`` or an address; the ``[dist]`` extra). Baselines and trainings start at
once (the baselines first); a trained policy's evaluations start when its training is done (``Schedule``); a failed
task or Ctrl-C cancels the queued ones (a running training checkpoints); a SIGTERM (``kill``,
``timeout``), or a SIGHUP (its terminal or ssh session gone; unless ignored, as under ``nohup``),
does the same.  A signal to this process alone is passed on to the local workers as one Ctrl-C, one
to its whole process group (the terminal's Ctrl-C, ``kill -TERM -PGID``) is not: each running training
takes one stop (a second aborts its batch, two to this process alone included, however close). Both hand results
back to this process, which alone writes the cache, so both produce the same
files. Reports (``DIR/results.json``, Markdown tables, figures) come from the
cache: ``train.experiment_report``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import platform
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

from gdm_edge import __version__
from gdm_edge.cli import (STOP_SIGNALS, ArgumentParser, StopSignals, check_seed, emit, entry, not_ignored,
                          progress_bar, refuse_an_input_as_output, require_extra, signals_interrupt,
                          wait_for_a_new_parent)
from gdm_edge.config import build, load_toml
from gdm_edge.errors import ConfigError, InputFileError
from gdm_edge.plume import GAS_NAMES, parse_gas_list
from train.provenance import cpu_isa, cpu_name
from train.runlock import describe, hold, holder
from train.train_config import CONFIG_DIR, config_path

log = logging.getLogger("gdm-experiment")

BASELINE_POLICIES = ("random", "greedy", "lawnmower", "limit")
ENVS = {"plain": False, "obstacle": True}


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "experiment"
    """Name of the run (titles of the report)."""
    gases: tuple[str, ...] = GAS_NAMES
    """Gas types trained on and tested on."""
    train_all: bool = True
    """Also train one policy on all gas types (each episode draws one)."""
    environments: tuple[str, ...] = ("plain", "obstacle")
    """'plain' (no obstacle) and/or 'obstacle'."""
    train_config: str = "paper"
    """gdm-train preset name (train/configs/NAME.toml) or a TOML path, relative to this file."""
    train_episodes: int = 5000
    """Training episodes per policy."""
    train_overrides: dict = field(default_factory=dict)
    """TrainConfig fields set on top of the preset (a TOML table)."""
    all_types_overrides: dict = field(default_factory=dict)
    """TrainConfig fields set on top of those for the all-types policy only (e.g. ``gas_reward_norm =
    "greedy"``, docs/training.md); the type-specific trainings, and their cached tasks, are unchanged.
    Not the environment (``env``): the baselines run in the type-specific trainings' (refused by ``plan``)."""
    test_episodes: int = 1000
    """Test episodes per (policy, test gas) cell."""
    seed: int = 0
    """Training seed of every policy, and the test seed (episode k uses (seed, k))."""
    baselines: tuple[str, ...] = BASELINE_POLICIES
    """Baselines evaluated beside the learnt policies."""
    workers: int = 0
    """Local engine processes (0 = one per CPU core)."""
    eval_batch: int = 250
    """Episodes stepped together in evaluation."""
    validation_episodes: int = 1200
    """``--seeds … --keep-best``: validation episodes per trained policy and seed (of the policy's own
    gas type; the all-types policy's of mixed types), the one score the best seed is chosen by."""
    validation_seed: int = 99
    """``--keep-best``: validation episode k uses the field of ``(VALID_STREAM, validation_seed, k)``, one
    common set for every seed's policy, which no test uses (another stream) and no training's own
    snapshot selection uses (that is ``(VALID_STREAM, training seed, k)``: so not one of the seeds)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "gases", parse_gas_list(list(self.gases)))
        for e in self.environments:
            if e not in ENVS:
                raise ConfigError("environments", e, "'plain' or 'obstacle'")
        if len(set(self.environments)) != len(self.environments):  # two trainings of one policy, one lock
            raise ConfigError("environments", list(self.environments), "'plain' and/or 'obstacle', each once")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or not 0 <= self.workers <= 1024:
            raise ConfigError("workers", self.workers, "an integer in 0..1024 (0: one per CPU core)")
        for b in self.baselines:
            if b not in BASELINE_POLICIES:
                raise ConfigError("baselines", b, ", ".join(BASELINE_POLICIES))
        for k in ("train_episodes", "test_episodes", "eval_batch", "validation_episodes"):
            if getattr(self, k) <= 0:
                raise ConfigError(k, getattr(self, k), "an integer > 0")

    def overrides_for(self, gas: str) -> dict:
        """The TrainConfig overrides of the training of ``gas`` (a type, or 'all')."""
        return {**self.train_overrides, **(self.all_types_overrides if gas == "all" else {})}

    def trained(self) -> list[str]:
        return list(self.gases) + (["all"] if self.train_all else [])


# -- tasks ---------------------------------------------------------------------
def task_id(spec: dict) -> str:
    if spec["kind"] == "train":
        return f"train/{spec['env']}/{spec['gas']}"
    if spec["kind"] == "validate":
        return f"validate/{spec['env']}/{spec['gas']}/seed{spec['train_seed']}"
    return f"eval/{spec['env']}/{spec['policy']}/{spec['test_gas']}"


#: Where a task's files live, not what it computes: a cache moved to another folder or
#: machine (the committed docs/experiments/) still counts as made by the same task.
LOCATION_FIELDS = frozenset({"dir", "model", "preset"})

TASK_CODE = {"train": 1, "eval": 1, "validate": 1}
"""The version of what each kind of task computes.  It is part of every task's spec, so a result
cached by other code is made again rather than reused: bump a kind's number with any change that
alters its results for the same spec.  History — train 1, eval 1 (2026-12-15): the baselines'
random choices drawn per episode (``BatchedGDMEnv.episode_uniforms``); results cached before that
carry no version and are never reused."""


def task_key(spec: dict) -> dict:
    """What a task computes (JSON-normalised): a cached result counts only for an equal key.
    The preset enters by name (its file's stem), since its path differs between checkouts."""
    key = {k: v for k, v in spec.items() if k not in LOCATION_FIELDS}
    if "preset" in spec:
        key["preset_name"] = Path(spec["preset"]).stem
    return json.loads(json.dumps(key, sort_keys=True))


def plan(cfg: ExperimentConfig, out: Path, config_dir: Path) -> tuple[list[dict], list[dict]]:
    p = Path(cfg.train_config)
    if p.suffix != ".toml":
        p = CONFIG_DIR / f"{p.name}.toml"
    elif not p.is_absolute():
        p = config_dir / p
    if not p.is_file():
        raise ConfigError("train_config", cfg.train_config, "a preset name in train/configs/ or a TOML path")
    preset = str(p.resolve())
    trains, evals = [], []
    for env in cfg.environments:
        for gas in cfg.trained():
            trains.append({"kind": "train", "code": TASK_CODE["train"], "env": env, "gas": gas, "obstacle": ENVS[env],
                           "preset": preset, "episodes": cfg.train_episodes, "seed": cfg.seed, "overrides": cfg.overrides_for(gas),
                           "dir": str(out / "train" / env / gas)})
        # the baselines run in the environment the trainings do (the preset's [env], the overrides'):
        # recorded in their spec, and so in their cache key, where it is not the default one
        for t in trains:
            if t["env"] == env and t["gas"] == "all":  # a typo in its overrides is the command's one line, not a worker's
                task_train_resolved(t)
        base_env = baseline_env(next(t for t in trains if t["env"] == env and t["gas"] != "all"))
        if cfg.train_all and "env" in cfg.all_types_overrides and cfg.gases:
            all_env = baseline_env(next(t for t in trains if t["env"] == env and t["gas"] == "all"))
            if all_env != base_env:  # its cells would sit beside baselines, and a diagonal, of another world
                raise ConfigError("all_types_overrides.env", cfg.all_types_overrides["env"],
                                  "no change to the environment (the all-types policy is tested beside the "
                                  "type-specific ones and the baselines, in theirs: set it in [env] or [train_overrides.env])")
        for test in cfg.gases:
            common = {"kind": "eval", "code": TASK_CODE["eval"], "env": env, "obstacle": ENVS[env], "test_gas": test,
                      "episodes": cfg.test_episodes, "seed": cfg.seed, "batch": cfg.eval_batch}
            for gas in cfg.trained():
                evals.append({**common, "policy": f"trained:{gas}", "model": str(out / "train" / env / gas / "model.pt")})
            for b in cfg.baselines:
                evals.append({**common, "policy": b, **({"env_config": base_env} if base_env else {})})
    return trains, evals


def baseline_env(train_spec: dict) -> dict | None:
    """The environment (plain data) a train task trains in, for the baselines beside it; None where it
    is the default one of its ``obstacle`` flag (the specs, and cache keys, of such grids stay as they were)."""
    from gdm_edge.env import EnvConfig

    from gdm_edge.config import asdict as plain

    cfg = json.loads(json.dumps(plain(task_train_resolved(train_spec).env)))
    return None if cfg == json.loads(json.dumps(plain(EnvConfig(obstacle=train_spec["obstacle"])))) else cfg


def task_train_resolved(spec: dict):
    """The TrainConfig a train task trains with, resolved now: its preset file as it reads today, the
    overrides, the flags (what gdm-train makes of its command line)."""
    from train.train_cli import build_parser, resolve_config

    return resolve_config(build_parser().parse_args(train_flags(spec)), table=train_table(spec))


@contextlib.contextmanager
def _labelled(label: str):
    """The log lines this process writes while a task runs begin with the task's id: the trainings that
    run side by side share one stderr, and "validation at episode 32: ..." named none of them."""
    def label_it(record: logging.LogRecord) -> bool:
        if not getattr(record, "gdm_task", None):  # once, though two handlers see the record
            record.gdm_task = label
            record.msg = f"{label}: {record.msg}"
        return True

    handlers = list(logging.getLogger().handlers)
    for h in handlers:
        h.addFilter(label_it)
    try:
        yield
    finally:
        for h in handlers:
            h.removeFilter(label_it)


def run_task(spec: dict) -> dict:
    """One unit of work, in whatever process the engine picked. Returns plain JSON data."""
    with _labelled(task_id(spec)):
        return _run_task(spec)


def _run_task(spec: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if spec["kind"] == "train":
        from train.train_cli import main as train_main

        from gdm_edge.config import to_toml

        d = Path(spec["dir"])
        d.mkdir(parents=True, exist_ok=True)
        (d / "experiment_train.toml").write_text(to_toml(train_table(spec)))
        argv = ["--config", str(d / "experiment_train.toml"), *train_flags(spec), "--json", "--no-progress"]
        # its own directory: a checkpoint of this training is resumed; without one nothing can be (a
        # training killed before its first checkpoint), and what it left is started over, as is the
        # checkpoint of another training (the config changed since: resumed, it would go on as the old
        # one), which execute() warns of in the driver
        resumable = checkpoint_differences(spec) == []
        if resumable and model_differences(spec):  # a model.pt not of this training (placed by hand) beside its
            (d / "model.pt").unlink()  # checkpoint: the resume writes the training's own again (it trained on)
        argv.append("--resume" if resumable else "--overwrite")
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = train_main(argv, on_stop=_took_a_stop)
        if rc == 130:  # stopped by a Ctrl-C or SIGTERM (checkpointed): the run is interrupted, not failed
            raise KeyboardInterrupt(f"{task_id(spec)}: gdm-train was interrupted")
        if rc != 0:
            raise RuntimeError(f"gdm-train {' '.join(argv)} exited {rc}")
        res = json.loads(buf.getvalue().strip().splitlines()[-1])
    else:
        digest = file_sha256(spec["model"]) if "model" in spec else None  # the file this task evaluates
        res = {"metrics": (run_validate if spec["kind"] == "validate" else run_eval)(spec).summary()}
        if digest is not None:
            res[MODEL_DIGEST] = digest
    res["task_wall_s"] = round(time.perf_counter() - t0, 3)
    return res


def run_eval(spec: dict, progress: bool = False, wrap: Callable | None = None, on_batch: Callable | None = None):
    """An eval task's episodes: its policy (a trained model or a baseline) in its environment, episode
    k on the field of (seed, k); ``wrap(policy)``, if given, is what acts (an observer of the task's
    own policy), and ``on_batch`` is passed to ``evaluate``. Returns the ``EvalResult`` (per-episode metrics)."""
    from train.evaluate import evaluate

    policy, cfg = task_policy(spec)
    return evaluate(wrap(policy) if wrap else policy, cfg, spec["test_gas"], spec["episodes"], spec["seed"],
                    spec["batch"], progress=progress, desc=f"{spec['policy']}/{spec['test_gas']}", on_batch=on_batch)


def task_policy(spec: dict):
    """``(policy, EnvConfig)`` of a task: a trained model (``policy`` "trained:…", the default) in its
    own environment, or a baseline (seeded with the task's seed) in the one ``obstacle`` says."""
    from gdm_edge.env import EnvConfig
    from train.baselines import BASELINES

    name = spec.get("policy", "trained:")
    if name.startswith("trained:"):
        from train.qpolicy import TorchQPolicy

        policy = TorchQPolicy.load(spec["model"])
        return policy, policy.env_config()
    cls = BASELINES[name]
    env = build(EnvConfig, spec["env_config"]) if "env_config" in spec else EnvConfig(obstacle=spec["obstacle"])
    return (cls(seed=spec["seed"]) if name in ("random", "greedy") else cls()), env


def run_validate(spec: dict):
    """A validate task's episodes: its policy (a trained model; or a baseline, as
    ``scripts/selection_study.py`` asks) on the common validation fields, episode k on
    ``(VALID_STREAM, seed, k)`` (the trainer's own stream, with the experiment's validation seed in
    place of the training seed), each episode's gas type drawn from ``spec["gases"]`` as in training."""
    from train.train_config import VALID_STREAM
    from train.evaluate import evaluate

    policy, cfg = task_policy(spec)
    gases = spec["gases"][0] if len(spec["gases"]) == 1 else tuple(spec["gases"])
    return evaluate(policy, cfg, gases, spec["episodes"], seed=(VALID_STREAM, spec["seed"]),
                    batch_size=spec["batch"], progress=False)


def train_table(spec: dict) -> dict:
    """A train task's config table: its preset with the experiment's overrides (``experiment_train.toml``)."""
    from gdm_edge.config import merge_tables

    return merge_tables(load_toml(spec["preset"]), spec["overrides"])


def train_flags(spec: dict) -> list[str]:
    """The gdm-train flags of a train task, beside its ``--config``."""
    return ["--gas", spec["gas"], "--episodes", str(spec["episodes"]), "--seed", str(spec["seed"]),
            "--out", str(spec["dir"]), "--threads", "1"] + (["--obstacle"] if spec["obstacle"] else [])


#: TrainConfig fields a training's checkpoint may differ in from its task and still be the same
#: training: on how many threads it runs and what it writes beside the model.  ``episodes`` is not
#: one: a checkpoint of a longer training is no shorter one (resumed, it would train nothing), and
#: one of a shorter training extended is no fresh run of the longer one (the replay's β anneals
#: over the total), so another count is another training.
SAME_TRAINING_FREE = frozenset({"threads", "time_limit_s", "checkpoint_every", "keep_snapshots", "rolling_window"})


def checkpoint_differences(spec: dict, got: tuple[dict, dict] | None = None) -> list[str] | None:
    """The config fields (``"field: checkpoint's → task's"``) in which the checkpoint in a train
    task's directory (``got``: its ``training_progress``, if read already) was trained differently
    from the task; ``[]`` for the task's own training (to resume, or finished), None where there is
    no readable checkpoint."""
    from train.checkpoint import training_progress
    from train.train_config import TrainConfig

    from gdm_edge.errors import GdmError

    got = got or training_progress(spec["dir"])
    if got is None:
        return None
    try:
        had = build(TrainConfig, got[0]).flat_fields()
    except (GdmError, TypeError, ValueError):
        return ["config: unreadable"]
    want = task_train_config(spec)
    return [f"{k}: {had.get(k)!r} → {want.get(k)!r}" for k in sorted(set(had) | set(want))
            if k not in SAME_TRAINING_FREE and had.get(k) != want.get(k)]


def task_train_config(spec: dict) -> dict:
    """``task_train_resolved`` as flat plain data (JSON-normalised), to compare with a stored config."""
    return task_train_resolved(spec).flat_fields()


def model_differences(spec: dict) -> list[str] | None:
    """The config fields in which the ``model.pt`` in a train task's directory was trained differently
    from what the task trains with now (``[]``: the same training); None where there is no readable
    model.  The task's cache key names the preset file, not what it holds: an edited preset (lr, the
    network, [env]) shows here.  Fields the model does not record (older code) are not compared."""
    from train.model_file import NotPlain, read_model_config

    from gdm_edge.config import flat
    from gdm_edge.errors import GdmError

    p = Path(spec["dir"]) / "model.pt"
    if not p.is_file():
        return None
    try:
        try:
            c = read_model_config(p)[0]  # no torch: a re-render of a finished run imports none
        except NotPlain:
            from train.checkpoint import load_checkpoint

            c = load_checkpoint(p)["config"]
        had = flat(json.loads(json.dumps({**c.get("train", {}), "env": c["env"], "qnet": c["qnet"]})))
    except (GdmError, KeyError, TypeError, ValueError):
        return ["model.pt: unreadable"]
    want = task_train_config(spec)
    return [f"{k}: {had[k]!r} → {want.get(k)!r}" for k in sorted(had)
            if k not in SAME_TRAINING_FREE and had[k] != want.get(k)]


def training_finished(spec: dict) -> bool:
    """Whether a train task's directory holds its own training (a gdm-train run of the same
    command), finished: its task then only re-reads it."""
    from train.checkpoint import training_progress

    got = training_progress(spec["dir"])
    return (got is not None and int(got[1]["episodes_done"]) >= int(spec["episodes"])
            and checkpoint_differences(spec, got) == [])


MODEL_DIGEST = "model_sha256"
"""The result field of an evaluation (or validation) of a trained model: the SHA-256 of the model
file it loaded.  The cached result counts only while the file at the task's ``model`` path is that
one, so a ``model.pt`` trained again or replaced by hand is evaluated again (a training the grid
runs itself drops its policy's evaluations first, ``Cache.drop_evaluations``)."""


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Cache:
    def __init__(self, out: Path):
        self.root = out / "tasks"

    def path(self, spec: dict) -> Path:
        # no ':' in file names (a Windows checkout of the committed docs/experiments/ refuses them)
        return self.root / (task_id(spec).replace(":", "-") + ".json")

    def get(self, spec: dict) -> dict | None:
        """The cached result of ``spec``; None when absent, torn, or made by a different task
        (e.g. the config's episode counts changed since): such a task is run again."""
        p = self.path(spec)
        if not p.is_file():
            return None
        try:
            data = json.loads(p.read_text())
            made_by, result = data["task"], data["result"]
        except (ValueError, KeyError, TypeError):
            return None  # a torn write: redo the task
        if task_key(made_by) != task_key(spec):
            log.info("%s: cached for a different task, running it again", task_id(spec))
            return None
        if spec["kind"] == "train":
            diffs = model_differences(spec)
            if diffs:
                log.warning("%s: cached, but its model.pt was trained otherwise than the task trains now (%s): "
                            "training it again", task_id(spec), "; ".join(diffs[:4]) +
                            (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else ""))
                return None
        if not self.same_model(spec, result):
            log.info("%s: cached %s, running it again", task_id(spec),
                     f"for another version of {spec['model']}" if MODEL_DIGEST in result else
                     "without the digest of the model it evaluated (older code)")
            return None
        return result

    @staticmethod
    def same_model(spec: dict, result: dict) -> bool:
        """Whether a result of a task that loads a model (``spec["model"]``) is of the file there now
        (``MODEL_DIGEST``; a result without it, cached by older code, is not).  A missing file
        leaves the cached result standing: there is nothing to compare, nor to run again."""
        m = spec.get("model")
        if m is None or not Path(m).is_file():
            return True
        return result.get(MODEL_DIGEST) == file_sha256(m)

    def drop_evaluations(self, env: str, gas: str) -> None:
        """Remove the cached evaluations of the policy trained on ``gas`` in ``env`` (every test
        type, whatever config cached them: a sub-grid shares its superset's cache)."""
        d = self.path({"kind": "eval", "env": env, "policy": f"trained:{gas}", "test_gas": "x"}).parent
        for f in sorted(d.glob("*.json")) if d.is_dir() else []:
            f.unlink()

    def put(self, spec: dict, result: dict) -> None:
        p = self.path(spec)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp")
        tmp.write_text(json.dumps({"task": spec, "result": result}, indent=1, sort_keys=True))
        os.replace(tmp, p)


class _Taken:
    """How many stop signals each local-engine worker has taken since its task began, in memory its
    driver shares: a worker's own handlers count them (``_interrupt_if_busy``, and a training's, through
    gdm-train's ``on_stop``), and the driver passes a Ctrl-C on to those that have not taken as many as it
    wants them to (``_wind_down``).  So a signal that reached the workers too (a Ctrl-C at the terminal, a
    SIGTERM to the process group) is not passed on as a second one, which would abort a training mid-batch,
    and one that reached the driver alone (``kill -INT PID``, ``kill PID``) is."""

    def __init__(self, slots: int) -> None:
        self.pids = multiprocessing.Array("q", slots)  # slot -> its worker's pid (0: free); its lock hands them out
        self.counts = multiprocessing.RawArray("q", slots)  # slot -> stops taken (written by that worker alone)
        self.slot: int | None = None  # this process's (a worker's)

    def claim(self) -> None:
        """In a worker: take a free slot (none left: its stops go uncounted, and the driver passes every one on)."""
        with self.pids.get_lock():
            free = [i for i, pid in enumerate(self.pids) if pid == 0]
            if free:
                self.slot = free[0]
                self.pids[self.slot] = os.getpid()

    def took(self) -> None:
        """In a worker's signal handler: one stop more."""
        if self.slot is not None:
            self.counts[self.slot] += 1

    def restart(self) -> None:
        """In a worker, as a task begins: none taken yet (a stop taken while idle stopped nothing)."""
        if self.slot is not None:
            self.counts[self.slot] = 0

    def count(self, pid: int) -> int | None:
        """In the driver: the stops worker ``pid`` has taken (None for one without a slot)."""
        for i, p in enumerate(self.pids):
            if p == pid:
                return self.counts[i]
        return None


_TAKEN: _Taken | None = None
"""In a local-engine worker: its driver's ``_Taken``."""


def _took_a_stop(signum: int | None = None) -> None:
    """A stop signal this process took: counted where it is a local-engine worker."""
    if _TAKEN is not None:
        _TAKEN.took()


def _local_worker(workers: int, taken: _Taken) -> None:
    """A local-engine worker: it plans with its share of the memory, counts the stop signals it takes
    (``taken``), and it leaves a SIGHUP (the terminal gone, sent to every process of the group) to the
    driver, which passes one Ctrl-C on: a second signal would abort the running training mid-batch
    instead of at its end."""
    global _TAKEN
    from train.memory import share_between

    share_between(workers)
    _TAKEN = taken
    taken.claim()
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    # a training's own handler replaces it while it trains; SIGTERM as gdm-train takes it (unless ignored)
    for s in (signal.SIGINT, *not_ignored((signal.SIGTERM,))):
        signal.signal(s, _interrupt_if_busy)
    threading.Thread(target=_end_with_the_driver, args=(os.getppid(),), name="gdm-driver-watch", daemon=True).start()


_BUSY = threading.Event()
"""Set while this worker runs a task."""


def _end_with_the_driver(driver: int, poll_s: float = 0.5) -> None:
    """A worker whose driver is gone (``kill -9``): stop as one Ctrl-C stops it (a training finishes its
    batch and checkpoints), then exit. Left alone, the idle ones waited on the pool's queue for ever and
    the busy one trained on for hours, each holding ``DIR/run.lock`` (inherited at the fork), so the
    directory stayed "in use by" a process long dead; the same command now resumes it."""
    wait_for_a_new_parent(driver, poll_s)
    if _BUSY.is_set():
        os.kill(os.getpid(), signal.SIGINT)
        while _BUSY.is_set():
            time.sleep(0.1)
    os._exit(1)


def _interrupt_if_busy(signum, frame) -> None:
    """A worker's Ctrl-C (or SIGTERM), counted: it stops the task it runs; an idle worker, waiting on the
    pool's queue, leaves the pool's shutdown to end it (a KeyboardInterrupt there printed a traceback of
    the pool's internals)."""
    _took_a_stop(signum)
    if _BUSY.is_set():
        raise KeyboardInterrupt


def _pool_task(spec: dict) -> dict:
    """``run_task`` in a local-engine worker, marked busy while it runs."""
    _BUSY.set()
    try:
        if _TAKEN is not None:  # after the set: a stop from here on stops this task, and counts
            _TAKEN.restart()
        return run_task(spec)
    finally:
        _BUSY.clear()


#: How long the running tasks of a stopped run have to end (a training: its batch in flight, a check due
#: after it and the checkpoint), and then, told to stop at once, to end before they are killed.
STOP_WAIT_S = 600.0
ABORT_WAIT_S = 60.0
#: How often ``run_local`` looks at the stop signals it has had.
POLL_S = 0.25
#: How long after a stop (or a second one) the workers' handlers have to take the same signal (a Ctrl-C
#: at the terminal, a SIGTERM to the process group) before the driver passes one on to those that have not.
FORWARD_GRACE_S = 1.0


class _Stops(StopSignals):
    """The driver's Ctrl-C, SIGTERM and SIGHUP while ``run_local`` runs, counted in ``got`` (not raised).
    ``run_local`` looks at them between its own steps and raises KeyboardInterrupt there, so none lands
    inside the pool's code: one in the pool's shutdown, in its join of the pool's manager thread, made
    Python take that thread for ended, and the command went to its exit before the thread had told the
    workers to stop and waited there for ever on an idle worker (which held DIR/run.lock)."""

    def interrupt(self) -> KeyboardInterrupt:
        """The KeyboardInterrupt of the first signal, as ``signals_interrupt`` raises it: none named for a
        Ctrl-C, "SIGTERM" or "SIGHUP" for those."""
        first = self.got[0]
        return KeyboardInterrupt() if first == signal.SIGINT else KeyboardInterrupt(signal.Signals(first).name)


def _wind_down(pool: ProcessPoolExecutor, stops: _Stops, taken: _Taken, stopping: bool = True) -> None:
    """End ``pool`` and its workers, bounded.  Each running task is to take as many stops as this process
    has had, two at most (one after a failed task, with none had; none when nothing was left to run, not
    ``stopping``: the last task done).  A worker that has taken fewer since its task began (``taken``) is
    topped up from here (a signal that reached this process alone: ``kill -INT PID``, ``kill PID``, the
    group's SIGHUP, which the workers ignore; or a failed task), and one that took them itself (a Ctrl-C at
    the terminal or a SIGTERM to the process group reached it too, or its own stop ended the run) gets
    none: a stop too many would abort a training mid-batch.  The top-up begins ``FORWARD_GRACE_S`` after
    the last stop (the time the workers' own handlers have to take it; at once when ``STOP_WAIT_S`` runs
    out) and goes on at every poll, one Ctrl-C at a time: the next only once the worker's count has risen,
    or ``FORWARD_GRACE_S`` on, since two sent back to back can be taken as one.  So two stops to this
    process alone, however close, reach each training as two.  The running tasks have ``STOP_WAIT_S`` to
    end (a training finishes its batch and checkpoints); then, or at a second signal, they are to take a
    second stop, to stop at once (a training drops the partial batch, still checkpointing), with
    ``ABORT_WAIT_S`` to end; then, or at a third signal, they are killed."""
    known = getattr(pool, "_processes", None)  # the pool's own record of its workers (pid -> process)
    procs = list(known.values()) if isinstance(known, dict) else multiprocessing.active_children()
    sent: dict[int, tuple[float, int]] = {}  # pid -> when it was last sent a Ctrl-C from here, and its count then
    given: dict[int, int] = {}  # pid -> the Ctrl-Cs sent it from here (a worker without a slot: its count)

    def top_up(want: int, now: float) -> None:  # a Ctrl-C to each worker that has taken fewer than ``want`` stops
        for proc in procs:
            if not proc.is_alive():
                continue
            counted = taken.count(proc.pid)
            had = given.get(proc.pid, 0) if counted is None else counted
            last = sent.get(proc.pid)
            if had >= want or (last is not None and now < last[0] + FORWARD_GRACE_S
                               and (counted is None or counted <= last[1])):
                continue  # it has taken enough, or (as far as can be seen) not yet the last one sent
            with contextlib.suppress(OSError):
                os.kill(proc.pid, signal.SIGINT)
            sent[proc.pid], given[proc.pid] = (now, had), given.get(proc.pid, 0) + 1

    manager = getattr(pool, "_executor_manager_thread", None)  # None before the first task
    pool.shutdown(wait=False, cancel_futures=True)  # nothing queued starts; the workers end after their tasks
    stage, deadline = 0, time.monotonic() + STOP_WAIT_S
    due = time.monotonic() + FORWARD_GRACE_S  # when the workers are topped up (on every poll from then on)
    got = len(stops.got)
    while True:
        alive = [proc for proc in procs if proc.is_alive()]
        if not alive:
            break
        now = time.monotonic()
        if len(stops.got) > got:  # a stop more: the workers' own handlers have the grace to take it (a terminal's)
            got, due = len(stops.got), max(due, now + FORWARD_GRACE_S)
        late = now >= deadline
        if stage == 0 and (late or got >= 2):
            stage, deadline = 1, now + ABORT_WAIT_S
            if late:
                due = now
        elif stage == 1 and (late or got >= 3):
            for proc in alive:
                with contextlib.suppress(OSError):
                    proc.kill()
            stage, deadline = 2, time.monotonic() + ABORT_WAIT_S
        elif stage == 2 and late:
            break  # not even SIGKILL ended it (a process stuck in the kernel): exit without it
        want = 2 if stage >= 1 else 1 if stopping or got else 0
        if stage < 2 and want and now >= due:
            top_up(want, now)
        multiprocessing.connection.wait([proc.sentinel for proc in alive], timeout=POLL_S)
    if manager is not None:
        manager.join(ABORT_WAIT_S)  # its workers gone, it ends at once


def run_local(specs: list[dict], workers: int, on_done, on_tick=None, tick_s: float = 10.0) -> None:
    """Run ``specs`` in a process pool; ``on_done(spec, result)`` may return more specs to run;
    ``on_tick()`` is called every ``tick_s`` seconds that nothing finishes (progress).
    The tasks a finished one releases run before those still waiting (a finished training's short
    evaluations before the next hours-long training, so results are cached as the run goes).
    The pool holds only as many tasks as it has workers (the rest wait here, in order): on a
    failure or Ctrl-C nothing queued can start — the pool's own call queue would have started
    ``workers + 1`` more after the running ones stopped (a Ctrl-C'd paper run began four new
    trainings that way, and its shutdown would have waited hours for them); the running ones
    stop on the same Ctrl-C (a training checkpoints), in a bounded time (``_wind_down``).
    A stop signal, whenever it comes (a task's error before it included), ends the run in KeyboardInterrupt."""
    stops, taken = _Stops(), _Taken(workers)
    with stops.installed():
        pool = ProcessPoolExecutor(max_workers=workers, initializer=_local_worker, initargs=(workers, taken))
        backlog = list(specs)
        futs: dict = {}

        def feed() -> None:
            while backlog and len(futs) < workers:
                spec = backlog.pop(0)
                futs[pool.submit(_pool_task, spec)] = spec

        error: BaseException | None = None
        try:
            feed()
            ticked = time.monotonic()
            while futs and not stops.got:
                done, _ = wait(futs, timeout=min(tick_s, POLL_S), return_when=FIRST_COMPLETED)
                if done:
                    ticked = time.monotonic()
                elif on_tick is not None and time.monotonic() - ticked >= tick_s:
                    on_tick()
                    ticked = time.monotonic()
                for f in done:
                    spec = futs.pop(f)
                    backlog[:0] = on_done(spec, f.result()) or ()  # released tasks first (a training's evaluations)
                feed()
        except BaseException as e:  # a task's error (a training a Ctrl-C stopped: KeyboardInterrupt), on_done's
            error = e
        # after a failure or a stop, the running tasks stop as at one Ctrl-C (a training finishes its batch and
        # checkpoints): passed on to each worker that has not taken one itself
        _wind_down(pool, stops, taken, stopping=error is not None or bool(stops.got))
    if stops.got:  # stopped by a signal, or one came while the pool wound down (after a failure, or the last task)
        if error is not None and not isinstance(error, KeyboardInterrupt):
            log.warning("%s", error)
        raise stops.interrupt() from error
    if error is not None:
        raise error


def check_ray_address(address: str | None) -> None:
    """Before any work: that a ``HOST:PORT`` address has something listening (ray.init retries an address
    with nothing there for minutes, printing warnings); ``auto``, ``ray://`` and None are ray.init's to check."""
    import socket

    if address is None or address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError("--address", address, "auto, HOST:PORT of a Ray cluster's head (GCS), or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except OSError as e:
        raise ConfigError("--address", address, f"the address of a running Ray head (nothing answers there: "
                          f"{e.strerror or e})") from e


def located(spec: dict) -> dict:
    """``spec`` with its files' paths absolute: a Ray cluster's workers run in the cluster's working
    directory, not the driver's (a relative --out put the trainings there, out of the driver's sight)."""
    return {k: (str(Path(v).absolute()) if k in LOCATION_FIELDS and isinstance(v, str) else v) for k, v in spec.items()}


@contextlib.contextmanager
def _ray_started(address: str | None) -> Iterator[None]:
    """Ray for the block: ray.init, and ray.shutdown after the block however it ends, unless Ray is
    initialised already (the caller's, left as it is).  This process's Ctrl-C, SIGTERM and SIGHUP handlers
    are put back as they were after both: ray.init sets its own on SIGTERM (a ``sys.exit``, Ray's
    ``worker.py`` ``init``), kept after a failed ray.init and after ray.shutdown.  (Until 2026-12-22 only
    SIGTERM was put back, after a ray.init that succeeded, and the Ray started here ran on until the
    process's exit: a caller running the engine in-process, a test or a notebook, was left with both.)
    What ray.init starts (the GCS, the raylet, its workers) has SIGTERM and SIGHUP blocked, as Ray blocks
    SIGINT there, so a signal to this process's group (``kill -TERM -PGID``, a closed terminal's SIGHUP)
    reaches this process alone, which cancels the running tasks (one stop each, as the local engine's):
    the SIGHUP killed the GCS and the raylet, the SIGTERM shut them down, and the driver, its GCS gone, was
    ended by Ray 60 s on, exit 1, with a training not yet stopped killed, no checkpoint.  ray.shutdown takes
    some 4 s longer: it ends those processes with a SIGTERM, then a second on, a SIGKILL.  (A SIGTERM while
    ray.init runs is still Ray's: exit 15.)"""
    import ray

    if ray.is_initialized():
        yield
        return
    main = threading.current_thread() is threading.main_thread()
    found = {s: signal.getsignal(s) for s in (signal.SIGINT, *STOP_SIGNALS)} if main else {}

    def restore() -> None:
        for s, h in found.items():
            if h is not None:  # None: not set from Python, and not to be set back from it
                signal.signal(s, h)

    try:
        # this thread's mask, inherited by the processes ray.init starts from it
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _ray_blocks()) if found and hasattr(signal, "pthread_sigmask") \
            else None
        try:
            ray.init(address=address, log_to_driver=False, include_dashboard=False)
        except ConnectionError as e:  # --address auto with no cluster running here
            raise ConfigError("--address", address, "a running Ray cluster (`ray start --head`, or no --address to start "
                              f"one in this process): {str(e).splitlines()[0][:160]}") from e
        finally:
            restore()
            if blocked is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        yield
    finally:
        ray.shutdown()
        restore()


def _ray_blocks() -> tuple[int, ...]:
    """The stops ``_ray_started`` blocks in the processes ray.init starts: SIGTERM and SIGHUP where they die
    with the driver anyway (Linux: Ray's fate sharing, a PR_SET_PDEATHSIG SIGKILL); elsewhere SIGHUP alone,
    since there it is Ray's reaper process's SIGTERM to their group that ends them after a kill -9 of the
    driver, and blocked it would leave the GCS and the raylet running."""
    try:
        from ray._private.utils import detect_fate_sharing_support

        shares = bool(detect_fate_sharing_support())
    except ImportError:  # another Ray's layout
        shares = sys.platform.startswith("linux")
    return tuple(STOP_SIGNALS) if shares else tuple(s for s in STOP_SIGNALS if s != signal.SIGTERM)


def run_ray(specs: list[dict], address: str | None, on_done, on_tick=None, tick_s: float = 10.0,
            cancel_wait_s: float = 600.0) -> None:
    """The same on a Ray cluster (one CPU per task), with Ray as ``_ray_started`` has it. On a failure or
    Ctrl-C every task is cancelled and waited for (up to ``cancel_wait_s``), so the running trainings
    checkpoint before Ray shuts down."""
    require_extra("dist", "ray")
    import ray

    with _ray_started(address):
        remote = ray.remote(num_cpus=1)(run_task)
        pending = {remote.remote(located(s)): s for s in specs}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=tick_s)
                if not done and on_tick is not None:
                    on_tick()
                for ref in done:
                    spec = pending.pop(ref)
                    for more in on_done(spec, ray.get(ref)) or ():
                        pending[remote.remote(located(more))] = more
        except BaseException:
            for ref in pending:
                ray.cancel(ref)  # a KeyboardInterrupt in the task: a training finishes its batch and checkpoints
            # wait for them as the local pool does: the driver's exit would kill a training mid-checkpoint
            if pending:
                ray.wait(list(pending), num_returns=len(pending), timeout=cancel_wait_s)
            raise


def training_of(spec: dict) -> tuple[str, str] | None:
    """The (env, gas) of the training an evaluation needs; None for a baseline's (or a training)."""
    if spec["kind"] == "eval" and spec["policy"].startswith("trained:"):
        return spec["env"], spec["policy"].split(":", 1)[1]
    return None


class Schedule:
    """What may run now: trainings and baselines at once; a trained policy's evaluations as soon
    as its training is done (the local engine runs them before the trainings still waiting), so
    results arrive as the run goes instead of after every training, and evaluations fill the
    workers that trainings leave idle (the last round of trainings seldom uses every worker).
    The baselines go before the trainings: they take minutes (seconds each) and every comparison
    needs them, so ``--no-train`` or ``--status`` partway through an hours-long run already has
    something to set each finished policy against. (Until 2026-12-18 they went last, to fill the
    workers the last trainings leave idle; a seed-1 paper run then had no baseline for 3 hours.
    The cost is the same minutes moved from that idle tail to the start.)"""

    def __init__(self, trains: list[dict], evals: list[dict]):
        self.waiting: dict[tuple[str, str], list[dict]] = {}
        ready, baselines = [], []
        pending = {(t["env"], t["gas"]) for t in trains}
        for e in evals:
            dep = training_of(e)
            if dep in pending:
                self.waiting.setdefault(dep, []).append(e)
            else:
                (baselines if dep is None else ready).append(e)
        # in this order: the evaluations of policies trained already (a resumed run's results come
        # first), the baselines (what every comparison needs), the trainings
        self.first = ready + baselines + list(trains)

    def done(self, spec: dict) -> list[dict]:
        """The tasks that ``spec``'s completion releases."""
        if spec["kind"] != "train":
            return []
        return self.waiting.pop((spec["env"], spec["gas"]), [])


STALE_S = 300.0
"""A training whose metrics.csv has not been written for this long is not running (waiting, or stopped)."""


def _logged(spec: dict) -> tuple[int, float | None, float] | None:
    """(episodes in metrics.csv, seconds per episode over the last 100 (None without a wall_s column),
    the file's mtime) of a training that has started here, else None."""
    path = Path(spec["dir"]) / "metrics.csv"
    try:
        text, mtime = path.read_bytes(), path.stat().st_mtime
    except OSError:
        return None
    lines = text.splitlines()
    n = len(lines) - 1  # less the header
    if n <= 0:
        return None
    per_ep = None
    if n > 1 and lines[0].split(b",")[-1] == b"wall_s":
        k = min(n - 1, 100)
        with contextlib.suppress(ValueError, IndexError):
            per_ep = (float(lines[-1].split(b",")[-1]) - float(lines[-1 - k].split(b",")[-1])) / k
    if per_ep is not None and not per_ep > 0:  # the rows of one batch share its wall_s: no pace before a second
        per_ep = None  # (it was --status's ZeroDivisionError during a training's first batch)
    return n, per_ep, mtime


def _duration(seconds: float) -> str:
    return f"{seconds // 3600:.0f} h {seconds % 3600 // 60:.0f} min" if seconds >= 3600 else f"{seconds // 60:.0f} min"


def _running(log: tuple[int, float | None, float] | None, now: float) -> bool:
    """Wrote metrics.csv in the last STALE_S seconds, with a pace: training now."""
    return log is not None and log[1] is not None and now - log[2] <= STALE_S


def trainings_progress(trains: list[dict], now: float | None = None, stale: frozenset = frozenset()) -> str:
    """``plain/neutral 730/5000 ep ~1 h 5 min left; ...`` for the unfinished trainings that have
    started (episodes in their metrics.csv, where this machine sees it: a Ray cluster's remote
    directories show nothing). The time left is at the pace of the last 100 episodes (metrics.csv's
    training wall time), for a training that wrote in the last 5 minutes; the others are waiting.
    ``stale``: the task ids whose training on disk is of another config (trained afresh: not started)."""
    now = time.time() if now is None else now
    parts = []
    for s in trains:
        log = None if task_id(s) in stale else _logged(s)
        if log is None:
            continue
        n, per_ep, mtime = log
        part = f"{s['env']}/{s['gas']} {n}/{s['episodes']} ep"
        if now - mtime > STALE_S:
            part += " (waiting)"
        elif per_ep is not None:
            part += f" ~{_duration(max(int(s['episodes']) - n, 0) * per_ep)} left"
        parts.append(part)
    return "; ".join(parts)


def cpu_cores() -> int:
    """The cores this process may run on (its affinity where the OS says, else the CPU count)."""
    with contextlib.suppress(AttributeError, OSError):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


def trainings_time_left(trains: list[dict], workers: int, now: float | None = None,
                        cores: int | None = None, stale: frozenset = frozenset()) -> tuple[float, float] | None:
    """(seconds until the unfinished ``trains`` are all trained by ``workers`` processes on ``cores``
    cores, one training's pace on a core of its own in seconds per episode), or None when none is
    training now. That pace is the running trainings' measured throughput spread over the cores
    they had: ``min(running, cores) / sum(1 / pace_i)``. Then processor sharing: the running ones
    go on, the others start in the engine's order (``trains``' order) as workers free, and each of
    the ``a`` training at a time gets ``min(1, cores / a)`` of a core (equal shares: ``nice`` is not
    modelled). Evaluations are not counted."""
    now = time.time() if now is None else now
    cores = cpu_cores() if cores is None else cores
    logs = [None if task_id(s) in stale else _logged(s) for s in trains]
    paces = [log[1] for log in logs if _running(log, now)]
    if not paces:
        return None
    pace = min(len(paces), cores) / sum(1.0 / p for p in paces)
    left = [max(int(s["episodes"]) - (log[0] if log else 0), 0) for s, log in zip(trains, logs)]
    order = [i for i, log in enumerate(logs) if _running(log, now)] + \
            [i for i, log in enumerate(logs) if not _running(log, now)]
    active, queue, t = [], [i for i in order if left[i] > 0], 0.0
    while queue or active:
        while queue and len(active) < workers:
            active.append(queue.pop(0))
        rate = min(1.0, cores / len(active)) / pace  # episodes per second, each active training
        first = min(active, key=lambda i: left[i])
        dt = left[first] / rate
        t += dt
        for i in active:
            left[i] -= dt * rate
        active = [i for i in active if i != first and left[i] > 1e-9]
    return t, pace


def execute(trains: list[dict], evals: list[dict], cache: Cache, engine: str, workers: int, address: str | None,
            done: list | None = None) -> int:
    """Run the uncached ``trains`` and ``evals`` (an evaluation after the training it needs); each
    finished task's id is appended to ``done`` (which an interrupted run leaves filled so far)."""
    trains = [s for s in trains if cache.get(s) is None]
    # a policy trained (again) now is evaluated again: its evaluations' cached results are of the
    # model its directory held before (an evaluation's key names the policy, not its training).
    # Dropped before it trains, so that an interrupted run cannot leave them beside the new training.
    for s in trains:
        cache.drop_evaluations(s["env"], s["gas"])
        diffs = checkpoint_differences(s)
        if diffs:
            log.warning("%s: its checkpoint is of another training (%s): training it again", task_id(s),
                        "; ".join(diffs[:4]) + (f"; and {len(diffs) - 4} more" if len(diffs) > 4 else ""))
    evals = [s for s in evals if cache.get(s) is None]
    if not trains and not evals:
        return 0
    schedule = Schedule(trains, evals)
    bar = progress_bar(total=len(trains) + len(evals), desc="tasks", unit="task", leave=False)

    running = list(trains)

    def on_done(spec: dict, result: dict) -> list[dict]:
        cache.put(spec, result)
        if done is not None:
            done.append(task_id(spec))
        if spec in running:
            running.remove(spec)
        bar.update(1)
        bar.set_postfix_str(task_id(spec))
        return schedule.done(spec)

    def on_tick() -> None:
        text = trainings_progress(running)
        if text:
            bar.set_postfix_str(text)

    try:
        if engine == "ray":
            run_ray(schedule.first, address, on_done, on_tick)
        else:
            run_local(schedule.first, workers, on_done, on_tick)
    except KeyboardInterrupt:
        log.info("interrupted after %d of %d tasks: they are cached, and the same command resumes (a training "
                 "from its last checkpoint)", bar.n, bar.total)
        raise
    finally:
        bar.close()
    return len(trains) + len(evals)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="gdm-experiment", description=__doc__.split("\n\n")[0])
    p.add_argument("config", help="experiment TOML, or a shipped one's name: paper, paper_plain, fast_plain, "
                   "fast_obstacle, smoke (train/configs/experiment_NAME.toml)")
    p.add_argument("--out", required=True, help="results directory (task cache, models, figures)")
    p.add_argument("--engine", choices=["local", "ray"], default="local")
    p.add_argument("--address", default=None, help="ray: cluster address ('auto' for a running cluster)")
    p.add_argument("--workers", type=int, help="local engine processes (default: config, else CPU count)")
    p.add_argument("--report", metavar="FILE.md",
                   help="Markdown file to write the tables into, its other sections kept (default DIR/RESULTS.md)")
    p.add_argument("--no-train", action="store_true",
                   help="train nothing: take only finished trainings (cached, or a finished gdm-train run of the same "
                        "command in DIR/train/ENV/GAS), evaluate those and the baselines, report what there is")
    p.add_argument("--only", metavar="ENV/GAS,...",
                   help="train only these policies (e.g. plain/all,obstacle/neutral), the rest as with --no-train: a "
                        "finished training is used, an unfinished one is left out with its evaluations; then evaluate "
                        "and report as usual")
    p.add_argument("--seed", type=int,
                   help="a replicate: this seed for every training and for the test episodes instead of the config's; "
                        "the run is named NAME-seedS (its own report section), so use its own --out")
    p.add_argument("--seeds",
                   help="replicates, comma-separated (e.g. 0,1,2): each seed's run as with --seed (the config's own seed "
                        "in DIR, seed S in DIR_seedS beside it), then one more report section, NAME across seeds, with "
                        "every cell's mean and spread over the seeds and the targets checked on the seed means")
    p.add_argument("--keep-best", action="store_true",
                   help="with --seeds: then score every seed's policies on one common set of validation fields "
                        "(validation_episodes, validation_seed), keep per environment and policy the seed of the lowest "
                        "mean MSE, test the kept ones on the first seed's test fields, and report them as NAME-best "
                        "(in DIR_best)")
    p.add_argument("--status", action="store_true",
                   help="run nothing, write nothing: say what is cached, how far each started training is, and the "
                        "invocations recorded so far (safe beside a running command)")
    p.add_argument("--json", action="store_true")
    return p


def replicate_status(cfg: ExperimentConfig, config_path: str, out: Path, workers: int | None, default: int) -> dict:
    """What ``--status`` says of one replicate, its time left on ``workers`` processes (None: the
    running command's, else ``default``)."""
    trains, evals = plan(cfg, out, Path(config_path).resolve().parent)
    cache = Cache(out)
    res = current_results(trains, evals, cache)  # what the next run keeps: a retrained policy's evaluations not
    left = [s for s in trains if res[task_id(s)]["result"] is None]
    # a started training of another config (the config changed since) is trained afresh: not under way
    stale = frozenset(task_id(s) for s in left if _logged(s) is not None and checkpoint_differences(s))
    recs = invocations(out)
    who = holder(out)
    if workers is None:
        workers = int((who or {}).get("workers") or default)
    eta = trainings_time_left(left, workers, stale=stale)
    return {"out": str(out), "running": "no" if who is None else describe(who),
            "trainings_done": f"{len(trains) - len(left)}/{len(trains)}",
            "evaluations_done": f"{sum(res[task_id(s)]['result'] is not None for s in evals)}/{len(evals)}",
            "trainings_started": trainings_progress(left, stale=stale) or "none",
            "trainings_time_left": "unknown (none is training now)" if eta is None else
            f"~{_duration(eta[0])} on {workers} worker{'s' * (workers > 1)} sharing {cpu_cores()} core"
            f"{'s' * (cpu_cores() > 1)} at the running trainings' pace ({eta[1]:.2f} s per episode on a core of "
            f"its own; evaluations not counted)",
            "invocations": len(recs), "invocations_wall_s": round(sum(r["wall_s"] for r in recs), 1)}


def parse_only(text: str, trains: list[dict]) -> list[str]:
    """``--only plain/all,obstacle/neutral`` → the names, each one of the grid's trainings."""
    names = [f"{s['env']}/{s['gas']}" for s in trains]
    only = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in only if x not in names]
    if not only or bad:
        raise ConfigError("--only", text, "ENV/GAS of the grid's trainings, comma-separated: " + ", ".join(names))
    return list(dict.fromkeys(only))


def run_flags(a) -> str:
    """The flags that change what a run trains (for the command lines the reports quote)."""
    return (" --no-train" if a.no_train else "") + (f" --only {','.join(a.only)}" if a.only else "")


def parse_seeds(text: str) -> list[int]:
    """``--seeds 0,1,2`` → ``[0, 1, 2]``: two or more distinct integers >= 0."""
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        seeds = []
    if len(seeds) < 2 or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError("--seeds", text, "two or more distinct integers >= 0, comma-separated (e.g. 0,1,2)")
    return seeds


def replicate_dir(out: Path, cfg: ExperimentConfig, seed: int) -> Path:
    """Where seed ``seed``'s replicate of the run in ``out`` lives: ``out`` itself for the config's
    own seed, else ``out_seedS`` beside it."""
    return out if seed == cfg.seed else out.with_name(f"{out.name}_seed{seed}")


def with_seed(cfg: ExperimentConfig, seed: int | None) -> ExperimentConfig:
    """``cfg`` replicated with another seed, renamed ``NAME-seedS`` so its report section stands
    beside the original's instead of replacing it (the config's own seed: ``cfg`` unchanged)."""
    if seed is None or seed == cfg.seed:
        return cfg
    check_seed("--seed", seed)
    return replace(cfg, seed=seed, name=f"{cfg.name}-seed{seed}")


def worker_count(a, cfg: ExperimentConfig) -> int:
    """The local engine's processes: ``--workers``, else the config's, else the CPU count."""
    return a.workers or cfg.workers or os.cpu_count() or 1


def load_config(path: str) -> ExperimentConfig:
    data = load_toml(path)
    if not data:  # the defaults are the paper's protocol: hours of work that an empty file must not start
        raise ConfigError("experiment config", path, "at least one field (the defaults are the paper-scale run, "
                          "which train/configs/experiment_paper.toml names)")
    return build(ExperimentConfig, data)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    a.config = str(config_path(a.config, "experiment_"))  # a path, or a shipped one's name: smoke, paper
    require_extra("train", "torch", "tqdm", "matplotlib")
    if a.engine == "ray":
        require_extra("dist", "ray")
        check_ray_address(a.address)
    elif a.address is not None:
        raise ConfigError("--address", a.address, "--engine ray with it (the local engine takes no address)")
    if a.seeds is not None and a.seed is not None:
        raise ConfigError("--seeds", a.seeds, "either --seed or --seeds, not both")
    base = load_config(a.config)
    seeds = parse_seeds(a.seeds) if a.seeds is not None else [a.seed]
    if a.keep_best and a.seeds is None:
        raise ConfigError("--keep-best", True, "--seeds with it (the seeds to keep the best of)")
    if a.keep_best and base.validation_seed in seeds:
        raise ConfigError("validation_seed", base.validation_seed, "a seed not in --seeds (a training selects its own "
                          "snapshot on (VALID_STREAM, its seed, k), which would favour it)")
    out = Path(a.out)
    report = Path(a.report) if a.report else out / "RESULTS.md"
    if a.report:  # before hours of work, not at its end
        from train.docsection import check_report

        refuse_an_input_as_output([("--report", report)], [("CONFIG", a.config)])
        check_report(report)
    if a.workers is not None and not 1 <= a.workers <= 1024:
        raise ConfigError("--workers", a.workers, "an integer in 1..1024")
    dirs = {s: out if a.seeds is None else replicate_dir(out, base, s) for s in seeds}
    if a.only is not None:
        if a.no_train:
            raise ConfigError("--only", a.only, "either --only or --no-train, not both")
        a.only = parse_only(a.only, plan(with_seed(base, seeds[0]), dirs[seeds[0]], Path(a.config).resolve().parent)[0])
    if a.status:
        reps = [replicate_status(with_seed(base, s), a.config, dirs[s], a.workers, worker_count(a, base)) for s in seeds]
        res = reps[0] if len(reps) == 1 else {"replicates": reps}
        if a.keep_best:
            res["best"] = best_status(base, seeds, dirs, out)
        emit(res, a.json, lambda r: "\n\n".join("\n".join(f"{k}: {v}" for k, v in x.items())
                                                for x in r.get("replicates", [r]) + ([r["best"]] if "best" in r else [])))
        return 0
    for s in seeds:
        check_results_owner(with_seed(base, s), dirs[s], Path(a.config).resolve().parent)
    if a.keep_best:
        check_best_owner(base, best_dir(out))
    t0 = time.perf_counter()
    reps, summary, n_run = [], {}, 0
    for s in seeds:
        d = dirs[s]
        flag = None if a.seeds is not None and s == base.seed else s
        results, summary = run_replicate(with_seed(base, s), a, d, flag, report)
        reps.append((base.seed if s is None else s, results))
        n_run += summary["tasks_run"]
        if len(seeds) > 1:
            log.info("seed %d: %s", reps[-1][0], d)
    if len(seeds) > 1:
        from train.experiment_report import write_seed_report

        cmd = f"gdm-experiment {a.config} --out {out} --seeds {','.join(map(str, seeds))}" + run_flags(a)
        summary = {"seeds": seeds, **write_seed_report(reps, report, cmd, out)}
        if a.keep_best:
            summary["best"] = run_best(base, a, reps, dirs, report, cmd + " --keep-best")
            n_run += summary["best"]["tasks_run"]
    summary.update({"out": str(out), "tasks_run": n_run,
                    "wall_s": round(time.perf_counter() - t0, 1), "report": str(report)})
    emit(summary, a.json, lambda r: "\n".join(f"{k}: {v}" for k, v in r.items()))
    return 0


def trained_only(trains: list[dict], evals: list[dict], cache: Cache,
                 only: Iterable[str] = ()) -> tuple[list[dict], list[dict]]:
    """--no-train (``only`` empty) or --only: the trainings named in ``only`` and the finished ones
    (cached, or a finished run in their directory), and the evaluations that need no other (each
    policy per environment: plain/neutral may be trained while obstacle/neutral is not)."""
    only = set(only)
    trains_run = [s for s in trains if f"{s['env']}/{s['gas']}" in only or cache.get(s) is not None
                  or training_finished(s)]
    skipped = {(s["env"], s["gas"]) for s in trains if s not in trains_run}
    return trains_run, [s for s in evals if training_of(s) not in skipped]


def current_results(trains: list[dict], evals: list[dict], cache: Cache) -> dict:
    """``task id → {"task", "result"}`` of the grid as it stands: a trained policy's evaluations count
    only while its training does (an evaluation cached before the config changed its training is
    of a model that training no longer is)."""
    out = {task_id(s): {"task": s, "result": cache.get(s)} for s in trains}
    trained = {(s["env"], s["gas"]) for s in trains if out[task_id(s)]["result"] is not None}
    for s in evals:
        out[task_id(s)] = {"task": s, "result": cache.get(s) if training_of(s) in (None, *trained) else None}
    return out


INVOCATIONS = "invocations.jsonl"


def record_invocation(out: Path, rec: dict) -> None:
    """Append one run of the command (its start, wall time, outcome, tasks finished) to
    ``DIR/invocations.jsonl``: a run spread over several invocations (Ctrl-C, resume) keeps the
    wall time of every piece, interrupted ones included, where results.json has only finished runs."""
    with open(out / INVOCATIONS, "a") as f:
        f.write(json.dumps(rec, sort_keys=True) + "\n")


def invocations(out: Path) -> list[dict]:
    """The records of ``record_invocation`` (a torn last line, from a killed run, is skipped)."""
    try:
        lines = (out / INVOCATIONS).read_text().splitlines()
    except FileNotFoundError:
        return []
    recs = []
    for ln in lines:
        with contextlib.suppress(ValueError):
            recs.append(json.loads(ln))
    return recs


def results_owner(prev: Path) -> dict | None:
    """A ``results.json`` before a run writes over it (None where there is none), refused with one line
    where it is not a gdm-experiment results file."""
    if not prev.is_file():
        return None
    try:
        old = json.loads(prev.read_text())
        if isinstance(old["config"]["name"], str) and isinstance(old["tasks"], dict):
            return old
    except (ValueError, KeyError, TypeError):
        pass
    raise InputFileError(prev, "not a gdm-experiment results file (move it aside to run here)")


def check_results_owner(cfg: ExperimentConfig, out: Path, config_dir: Path) -> None:
    """Refuse, before any work, a run whose ``results.json`` would drop another experiment's results.

    A sub-grid config shares its superset's cache by running in the same directory
    (experiment_paper_plain.toml in the paper's), and a run writes ``DIR/results.json`` and its report
    section under its own name. Run after the superset, it would replace the superset's results
    with its own fewer tasks; a superset run after the sub-grid replaces nothing it lacks, so that
    order (the documented one) is allowed, as is any rerun of the same experiment."""
    prev = out / "results.json"
    old = results_owner(prev)
    if old is None or old["config"]["name"] == cfg.name:
        return
    old_name, old_ids = old["config"]["name"], set(old["tasks"])
    trains, evals = plan(cfg, out, config_dir)
    lost = old_ids - {task_id(s) for s in trains + evals}
    if lost:
        src = old.get("config_file", "its config")
        raise InputFileError(prev, f"holds experiment {old_name!r}, with {len(lost)} tasks that {cfg.name!r} does not "
                                   f"have: they would be dropped; run {src} here, or give another --out")


def run_replicate(cfg: ExperimentConfig, a, out: Path, seed_flag: int | None, report: Path) -> tuple[dict, dict]:
    """One run of the grid into ``out``: execute what is not cached, write ``results.json`` and the
    report section; returns ``(results, target summary)``."""
    workers = worker_count(a, cfg)
    with hold(out, "gdm-experiment", workers=workers, engine=a.engine):
        return _run_replicate(cfg, a, out, seed_flag, report, workers)


def _run_replicate(cfg: ExperimentConfig, a, out: Path, seed_flag: int | None, report: Path,
                   workers: int) -> tuple[dict, dict]:
    """run_replicate's body, with ``out`` held (train.runlock)."""
    trains, evals = plan(cfg, out, Path(a.config).resolve().parent)
    cache = Cache(out)
    t0 = time.perf_counter()
    if a.no_train or a.only:
        trains_run, evals_run = trained_only(trains, evals, cache, a.only or ())
        log.info("%s: %d of %d trainings finished or to run; %d evaluations of untrained policies left out",
                 run_flags(a).strip(), len(trains_run), len(trains), len(evals) - len(evals_run))
    else:
        trains_run, evals_run = trains, evals
    with recorded(out, a, workers) as finished:
        n_run = execute(trains_run, evals_run, cache, a.engine, workers, a.address, finished)
    wall = time.perf_counter() - t0
    from train.experiment_report import write_reports

    results = {"config": asdict(cfg), "config_file": str(a.config), "seed_flag": seed_flag, "package_version": __version__,
               "python": platform.python_version(),
               "engine": a.engine, "workers": workers, "tasks_run": n_run, "no_train": a.no_train,
               **({"only": a.only} if a.only else {}), "invocations": invocations(out),
               "tasks": current_results(trains, evals, cache)}
    save_results(out, results, wall, n_run)
    summary = write_reports(results, out, report)
    return results, {**summary, "tasks_run": n_run, "wall_s": round(wall, 1)}


@contextlib.contextmanager
def recorded(out: Path, a, workers: int):
    """Run the block (which appends the id of each task it finishes to the list it gets) as one
    invocation: SIGTERM and SIGHUP stop it as Ctrl-C does, and unless it did nothing and failed nothing it is
    appended to ``DIR/invocations.jsonl`` with its outcome."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # e.g. `cmd &` in a script: bash ignores SIGINT there
        log.warning("Ctrl-C (SIGINT) is ignored by this process (started in the background?); stop it with "
                    "`kill %d` (SIGTERM), which checkpoints the running trainings the same way", os.getpid())
    finished: list[str] = []
    outcome, started = "failed", time.time()
    try:
        # `kill`, `timeout`, systemd, a closed terminal or ssh session: the same clean stop as Ctrl-C
        with signals_interrupt(*STOP_SIGNALS):
            yield finished
        outcome = "completed"
    except KeyboardInterrupt:
        outcome = "interrupted"
        raise
    finally:
        if finished or outcome != "completed":  # a run that did work, or tried to
            record_invocation(out, {"start_unix_s": round(started, 1), "wall_s": round(time.time() - started, 1),
                                    "outcome": outcome, "tasks_done": len(finished), "no_train": a.no_train,
                                    **({"only": a.only} if a.only else {}),
                                    "engine": a.engine, "workers": workers, "package_version": __version__,
                                    "cpu": cpu_name(), "cpu_isa": cpu_isa(), "cores": os.cpu_count()})


def save_results(out: Path, results: dict, wall: float, n_run: int) -> None:
    """Write ``DIR/results.json``, its ``wall_s_total`` the sum over the runs that did work (a
    re-render that ran nothing keeps the command of the run that did)."""
    prev = out / "results.json"
    if prev.is_file():
        old = json.loads(prev.read_text())
        results["wall_s_total"] = old.get("wall_s_total", 0.0) + (wall if n_run else 0.0)
        if not n_run:  # the flags of the run that did the work, not of this re-render
            results.pop("only", None)
            results.update({k: old[k] for k in ("no_train", "only", "engine", "workers", "tasks_run", "package_version",
                                                "python") if k in old})
    else:
        results["wall_s_total"] = wall
    tmp = prev.with_name(prev.name + ".tmp")  # a kill mid-write leaves the old file, not a torn one
    tmp.write_text(json.dumps(results, indent=1))
    os.replace(tmp, prev)


# -- the best seed of each policy (--seeds ... --keep-best) ---------------------
def best_dir(out: Path) -> Path:
    """Where ``--keep-best`` puts the grid of the best seeds: ``DIR_best`` beside ``DIR``."""
    return out.with_name(f"{out.name}_best")


def validation_specs(cfg: ExperimentConfig, reps: list[tuple[int, dict]], dirs: dict[int, Path]) -> list[dict]:
    """One validate task per seed, environment and policy that the seed's replicate has trained:
    its model on the common validation fields. The training's key is part of the task's, so a
    retrained policy is validated again."""
    specs = []
    for s, res in reps:
        for env in cfg.environments:
            for gas in cfg.trained():
                t = res["tasks"].get(f"train/{env}/{gas}")
                if not t or not t["result"]:
                    continue
                specs.append({"kind": "validate", "code": TASK_CODE["validate"], "env": env, "obstacle": ENVS[env],
                              "gas": gas, "train_seed": s, "training": task_key(t["task"]),
                              "gases": list(cfg.gases) if gas == "all" else [gas],
                              "episodes": cfg.validation_episodes, "seed": cfg.validation_seed,
                              "batch": cfg.eval_batch, "model": str(dirs[s] / "train" / env / gas / "model.pt")})
    return specs


def choose_best(scores: list[tuple[dict, float]], seeds: list[int]) -> dict[tuple[str, str], int]:
    """``(env, gas)`` → the seed whose policy has the lowest validation MSE (``scores``: each validate
    spec with its mean MSE); on a tie the one earlier in ``seeds``."""
    best: dict[tuple[str, str], tuple[int, float]] = {}
    for spec, mse in sorted(scores, key=lambda x: seeds.index(x[0]["train_seed"])):
        k = (spec["env"], spec["gas"])
        if k not in best or mse < best[k][1]:
            best[k] = (spec["train_seed"], mse)
    return {k: s for k, (s, _) in best.items()}


def best_plan(cfg: ExperimentConfig, reps: list[tuple[int, dict]], chosen: dict[tuple[str, str], int],
              dirs: dict[int, Path], config_dir: Path) -> tuple[dict, list[dict]]:
    """The grid of the kept seeds on the test fields of the first replicate (``cfg``'s seed): the
    entries taken as they are from that replicate (its baselines; the evaluations of each policy
    whose kept seed is its own; each kept training's), and the evaluations to run (a policy kept
    from another seed, on those test fields, the kept training's key in its task's)."""
    by_seed = dict(reps)
    first = by_seed[cfg.seed]
    _, evals = plan(cfg, dirs[cfg.seed], config_dir)
    taken, todo = {}, []
    for e in evals:
        dep = training_of(e)
        if dep is None or chosen.get(dep) == cfg.seed:
            t = first["tasks"].get(task_id(e))
            if t and t["result"]:
                taken[task_id(e)] = t
        elif dep in chosen:
            c = chosen[dep]
            train = by_seed[c]["tasks"][f"train/{dep[0]}/{dep[1]}"]["task"]
            todo.append({**e, "train_seed": c, "training": task_key(train),
                         "model": str(dirs[c] / "train" / dep[0] / dep[1] / "model.pt")})
    for (env, gas), c in chosen.items():
        taken[f"train/{env}/{gas}"] = by_seed[c]["tasks"][f"train/{env}/{gas}"]
    return taken, todo


def best_status(base: ExperimentConfig, seeds: list[int], dirs: dict[int, Path], out: Path) -> dict:
    """What ``--status --keep-best`` says of ``DIR_best``: the validations cached, of the policies that
    the replicates' ``results.json`` have trained, and the seeds kept by the last run."""
    reps = [(s, json.loads((dirs[s] / "results.json").read_text())) for s in seeds if (dirs[s] / "results.json").is_file()]
    d = best_dir(out)
    specs = validation_specs(with_seed(base, seeds[0]), reps, dirs)
    cache = Cache(d)
    kept = "none yet"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        kept = ", ".join(f"{k} {v}" for k, v in json.loads((d / "results.json").read_text())["best_of"]["kept"].items())
    return {"out": str(d), "running": "no" if holder(d) is None else describe(holder(d)),
            "validations_done": f"{sum(cache.get(v) is not None for v in specs)}/{len(specs)}", "kept_seeds": kept}


def check_best_owner(base: ExperimentConfig, out: Path) -> None:
    """Refuse, before any work, a ``--keep-best`` whose ``DIR_best`` holds another experiment's grid."""
    prev = out / "results.json"
    old = results_owner(prev)
    name = None if old is None else old["config"]["name"]
    if name is not None and name != f"{base.name}-best":
        raise InputFileError(prev, f"holds experiment {name!r}, not {base.name + '-best'!r}: give another --out")


def run_best(base: ExperimentConfig, a, reps: list[tuple[int, dict]], dirs: dict[int, Path], report: Path,
             command: str) -> dict:
    """``--keep-best``: validate every replicate's policies on one common set of fields, keep per
    environment and policy the seed of the lowest mean MSE, test the kept ones on the first seed's
    test fields beside its baselines, and report that grid as experiment ``NAME-best`` (``DIR_best``)."""
    seeds = [s for s, _ in reps]
    cfg = replace(with_seed(base, seeds[0]), name=f"{base.name}-best")
    out = best_dir(Path(a.out))
    workers = worker_count(a, base)
    config_dir = Path(a.config).resolve().parent
    t0 = time.perf_counter()
    with hold(out, "gdm-experiment", workers=workers, engine=a.engine):
        cache = Cache(out)
        vspecs = validation_specs(cfg, reps, dirs)
        with recorded(out, a, workers) as finished:
            n_run = execute([], vspecs, cache, a.engine, workers, a.address, finished)
            scores = [(v, cache.get(v)["metrics"]["mse"]["mean"]) for v in vspecs]
            chosen = choose_best(scores, seeds)
            taken, todo = best_plan(cfg, reps, chosen, dirs, config_dir)
            n_run += execute([], todo, cache, a.engine, workers, a.address, finished)
        wall = time.perf_counter() - t0
        val: dict[str, dict[str, float]] = {}
        for v, m in scores:
            val.setdefault(f"{v['env']}/{v['gas']}", {})[str(v["train_seed"])] = m
        results = {"config": asdict(cfg), "config_file": str(a.config), "seed_flag": None, "command": command,
                   "package_version": __version__, "python": platform.python_version(), "engine": a.engine,
                   "workers": workers, "tasks_run": n_run, "no_train": a.no_train, "invocations": invocations(out),
                   "best_of": {"seeds": seeds, "validation_episodes": cfg.validation_episodes,
                               "validation_seed": cfg.validation_seed, "validation_mse": val,
                               "kept": {f"{e}/{g}": s for (e, g), s in chosen.items()},
                               "train_dirs": {f"{e}/{g}": str(dirs[s] / "train" / e / g) for (e, g), s in chosen.items()}},
                   "tasks": {**taken, **{task_id(s): {"task": s, "result": cache.get(s)} for s in vspecs + todo}}}
        save_results(out, results, wall, n_run)
        from train.experiment_report import write_reports

        summary = write_reports(results, out, report)
    return {**summary, "out": str(out), "kept": results["best_of"]["kept"], "tasks_run": n_run, "wall_s": round(wall, 1)}


cli = entry(main, "gdm-experiment")
