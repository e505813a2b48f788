"""What a ``gdm-train`` run is configured by: ``TrainConfig`` (Table II's defaults), the Q-network's
``QNetConfig`` (Fig. 2's layer sizes), and the seed streams and column names a training's outputs
use.

Free of torch on purpose: ``gdm-experiment`` resolves every task's training config to plan a run and
to re-render a finished one, which then needs no torch import (about 2 s of a 2.5 s re-render).  The
trainer (``train.dqn``) and the network (``train.qnet``) import these from here.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gdm_edge.cli import MAX_SEED, MAX_THREADS
from gdm_edge.config import asdict, flat
from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError, InputFileError
from gdm_edge.plume import parse_gas_list

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""The shipped presets (package data: a pip install has them too, with no checkout)."""


def config_path(spec: str, prefix: str = "") -> Path:
    """``spec`` as given where that file exists or ``spec`` names a directory; else the shipped preset
    it names: ``fast`` or ``fast.toml`` (gdm-train), ``smoke`` or ``experiment_smoke.toml``
    (gdm-experiment, ``prefix`` "experiment_"); else InputFileError naming the shipped presets (a bare
    name is a typo'd preset as often as a missing file)."""
    p = Path(spec)
    if p.exists() or p.parent != Path("."):
        return p
    stem = p.name[:-len(".toml")] if p.name.endswith(".toml") else p.name
    for name in dict.fromkeys((stem, prefix + stem)):
        if (CONFIG_DIR / f"{name}.toml").is_file():
            return CONFIG_DIR / f"{name}.toml"
    names = sorted(f.stem[len(prefix):] for f in CONFIG_DIR.glob(f"{prefix}*.toml")
                   if prefix or not f.stem.startswith("experiment_"))
    raise InputFileError(p, f"config file not found, and no shipped preset of that name ({', '.join(names)}; "
                         f"{CONFIG_DIR / (prefix + 'NAME.toml')})")

@dataclass(frozen=True)
class QNetConfig:
    conv1_channels: int = 4
    """Output channels of the first 5×5 convolution."""
    conv2_channels: int = 8
    """Output channels of the second 5×5 convolution."""
    hidden: tuple[int, ...] = (32,)
    """Sizes of the hidden fully connected layers."""
    padding: int = 2
    """Zero padding of the convolutions (2 keeps the l×l size so edge cells keep their context)."""

    def __post_init__(self) -> None:
        for name in ("conv1_channels", "conv2_channels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 1024:
                raise ConfigError(f"qnet.{name}", v, "an integer in 1..1024")
        hidden = tuple(self.hidden)
        if any(isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= 65536 for h in hidden):
            raise ConfigError("qnet.hidden", list(hidden), "a list of layer sizes, each an integer in 1..65536")
        object.__setattr__(self, "hidden", hidden)
        if isinstance(self.padding, bool) or not isinstance(self.padding, int) or not 0 <= self.padding <= 4:
            raise ConfigError("qnet.padding", self.padding, "an integer in 0..4 (the 5×5 kernel's)")


#: Training episode ``k`` of a run with seed ``S`` draws its plume from
#: ``episode_rng((TRAIN_STREAM, S, k))``; evaluation uses ``(S, k)``, so a test
#: set never repeats a training field.
TRAIN_STREAM = 0x7EA1
#: Validation episodes (model selection, ``validate_every``) use
#: ``episode_rng((VALID_STREAM, S, k))``: disjoint from training's and from
#: ``gdm-eval``'s test fields, so choosing a snapshot never looks at the test set.
VALID_STREAM = 0x7A1D
#: ``gas_reward_norm = "greedy"`` measures each gas type's reward scale on greedy's episodes ``k`` of
#: ``episode_rng((NORM_STREAM, S, k))``: fields no training, validation or test episode uses.
NORM_STREAM = 0x5CA1
#: Greedy episodes per gas type that measure its reward scale (``gas_reward_norm = "greedy"``).
NORM_EPISODES = 100
#: What ``gas_reward_norm`` may be.
GAS_REWARD_NORMS = ("none", "greedy")
#: Metric names ``select_by`` may name, and whether lower is better.
#: ``mse_geomean``: the geometric mean over the gas types of each type's mean MSE (for one type, the
#: mean MSE), so that every type counts by its relative error (docs/training.md, "Which snapshot ...").
SELECT_LOWER_IS_BETTER = {"mse": True, "mse_geomean": True, "uncertainty": True, "reward": False,
                          "unique_cells": False}

#: What a ``gdm-train --resume`` may not change (a field, or a table's prefix): what the stored networks,
#: the replay's transitions and their rewards were made for, and the seed (the streams of the training
#: and validation fields, and gas_reward_norm's reward scales, come from it).  The rest, the schedule
#: (episodes, lr, ε and β, how often to validate, checkpoints, threads, ...), may change.
FIXED_ON_RESUME = ("seed", "gas", "gas_reward_norm", "buffer_capacity", "env.", "qnet.")
#: What a resume may not change either where it keeps the checkpoint's validation checks (they exist
#: and the resume validates, ``validate_every`` > 0): what the scores of the checks so far, and the
#: best snapshot's score that every later check is compared with, mean.  Where there are none, or
#: the resume drops them (validation off: model.pt is the last network), these are free.
FIXED_WITH_CHECKS = ("validate_episodes", "select_by")

METRIC_COLUMNS = ("episode", "gas", "reward", "unique_cells", "mse", "uncertainty", "epsilon", "loss",
                  "updates", "env_steps", "wall_s")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a ``gdm-train`` run depends on; defaults reproduce Table II."""

    gas: str = "neutral"
    """Gas type(s) trained on: a name, A–F, a comma list, or 'all' (each episode draws one)."""
    episodes: int = 5000
    """Training episodes in total (Table II: 5000)."""
    seed: int = 0
    """Seeds python, numpy, torch, the environment and the replay (one place: ``seed_everything``)."""
    device: str = "cpu"
    """'cpu' or 'cuda' (networks, replay and environment all live there)."""
    num_envs: int = 1
    """B: episodes stepped together (the paper: 1)."""
    gamma: float = 0.9
    """Discount factor γ (Table II: 0.90)."""
    lr: float = 0.00025
    """Adam learning rate (Table II: 0.00025)."""
    batch_size: int = 32
    """Mini-batch size k (Table II: 32)."""
    buffer_capacity: int = 20000
    """Prioritized replay memory size (Table II: 20,000)."""
    updates_per_step: float = 1.0
    """Gradient updates per stored transition (Algorithm 1: one per environment step)."""
    learning_starts: int = 32
    """Updates begin once the replay holds this many transitions (at least batch_size)."""
    target_update_episodes: int = 100
    """τ: hard copy of the online network into the target every τ episodes (Table II: 100)."""
    eps_start: float = 0.9
    """ε at the start (Table II: 0.9)."""
    eps_end: float = 0.01
    """ε floor (Table II: 0.01)."""
    eps_decay: float = 800.0
    """Exponential decay constant of ε (Table II: 800), in units of eps_decay_unit."""
    eps_decay_unit: str = "episode"
    """What ε's decay counts: 'episode' (default) or 'step' (environment steps)."""
    per_alpha: float = 0.6
    """Priority exponent α (Schaul et al.'s proportional variant: 0.6)."""
    per_beta_start: float = 0.4
    """IS-weight exponent β at the start, annealed linearly to per_beta_end over the run."""
    per_beta_end: float = 1.0
    """IS-weight exponent β at the last episode."""
    per_eps: float = 1e-5
    """Added to |δ| so that no transition's priority is zero."""
    bootstrap_last_step: bool = True
    """Bootstrap the budget's last transition (time-limit truncation); false: treat it as terminal."""
    grad_clip_norm: float = 0.0
    """Clip the gradient's global norm to this (0: no clipping, as the paper)."""
    threads: int = 1
    """torch CPU threads (1 leaves a core free for a second job; fast.toml sets 2: ~1.5x on a 2-core
    machine that the training has to itself)."""
    checkpoint_every: int = 500
    """Write DIR/checkpoint.pt every this many episodes (and at the end, and on Ctrl-C)."""
    rolling_window: int = 1000
    """Episodes in the rolling means of training.png (the paper's Fig. 3: 1000)."""
    validate_every: int = 0
    """Every this many episodes (and at the end) score the greedy policy on ``validate_episodes``
    held-out validation fields and keep the best snapshot as model.pt (0: off, the paper: the last
    network is the model)."""
    validate_episodes: int = 200
    """Validation episodes per check (fields of their own stream, never gdm-eval's)."""
    select_by: str = "mse"
    """Validation metric that picks the snapshot: 'mse', 'mse_geomean' (the geometric mean over the gas
    types of each type's mean MSE) or 'uncertainty' (lower is better), 'reward' or 'unique_cells'
    (higher is better)."""
    time_limit_s: float = 0.0
    """A wall-time budget in seconds for the training, resumes included (0: no limit): it stops (with a
    checkpoint; resumable) before the batch that, timed like the last one, together with the closing
    validation check (timed like the last check), would end past the budget; the network since the last check
    is validated first.  A run always plays at least one batch per invocation.  Where it stops depends on the
    machine's speed: the same seed ends at different episodes on different machines."""
    gas_reward_norm: str = "none"
    """With several gas types: 'none' (the reward as Eq. 3 gives it), or 'greedy': every reward of an
    episode of type g, revisit penalty included, is multiplied by ``w_g = mean_h R_h / R_g`` in the replay,
    where R_g is greedy's mean episodic reward on type g over NORM_EPISODES fields of their own stream.
    Within one type this only rescales the return, so each type's optimal policy is unchanged; across
    types it balances the TD errors (and so the prioritized replay's samples and the gradient) that
    the stable types' larger rewards would otherwise dominate.  The logged rewards stay Eq. 3's."""
    keep_snapshots: bool = False
    """Also write every validated network to DIR/snapshots/episode_NNNNNN.pt (model.pt's format, with
    its validation row): what the model was at each check, for time-to-quality studies."""
    env: EnvConfig = field(default_factory=EnvConfig)
    qnet: QNetConfig = field(default_factory=QNetConfig)

    def __post_init__(self) -> None:
        def need(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                raise ConfigError(name, getattr(self, name), allowed)

        parse_gas_list(self.gas)  # raises ConfigError naming the bad gas
        need("seed", isinstance(self.seed, int) and not isinstance(self.seed, bool) and 0 <= self.seed <= MAX_SEED,
             f"an integer in 0..{MAX_SEED}")
        need("threads", isinstance(self.threads, int) and self.threads <= MAX_THREADS, f"an integer in 1..{MAX_THREADS}")
        for name in ("episodes", "num_envs", "batch_size", "buffer_capacity", "target_update_episodes",
                     "threads", "checkpoint_every", "rolling_window", "validate_episodes"):
            v = getattr(self, name)
            need(name, isinstance(v, int) and not isinstance(v, bool) and v >= 1, "an integer >= 1")
        for name, most in (("buffer_capacity", 10 ** 7), ("rolling_window", 10 ** 7), ("validate_episodes", 10 ** 6),
                           ("num_envs", 10 ** 5), ("batch_size", 10 ** 5)):  # beyond: terabytes, or hours per check
            need(name, getattr(self, name) <= most, f"an integer in 1..{most}")
        need("updates_per_step", self.updates_per_step <= 1000, "a number in [0, 1000]")
        need("learning_starts", isinstance(self.learning_starts, int) and self.learning_starts >= 0, "an integer >= 0")
        need("buffer_capacity", self.buffer_capacity >= max(self.batch_size, self.num_envs),
             f"an integer >= batch_size ({self.batch_size}) and >= num_envs ({self.num_envs})")
        need("learning_starts", self.learning_starts <= self.buffer_capacity,
             f"an integer in 0..{self.buffer_capacity} (buffer_capacity: the replay holds no more, so updates would "
             "never begin)")
        need("gamma", 0.0 <= self.gamma < 1.0, "a number in [0, 1)")
        need("lr", math.isfinite(self.lr) and self.lr > 0, "a finite number > 0")
        need("updates_per_step", math.isfinite(self.updates_per_step) and self.updates_per_step >= 0,
             "a finite number >= 0")
        for name in ("eps_start", "eps_end", "per_beta_start", "per_beta_end"):
            need(name, 0.0 <= getattr(self, name) <= 1.0, "a number in [0, 1]")
        need("eps_decay", math.isfinite(self.eps_decay) and self.eps_decay > 0, "a finite number > 0")
        need("eps_decay_unit", self.eps_decay_unit in ("episode", "step"), "'episode' or 'step'")
        need("per_alpha", math.isfinite(self.per_alpha) and self.per_alpha >= 0, "a finite number >= 0")
        need("per_eps", math.isfinite(self.per_eps) and self.per_eps > 0, "a finite number > 0")
        need("grad_clip_norm", math.isfinite(self.grad_clip_norm) and self.grad_clip_norm >= 0, "a finite number >= 0")
        need("device", self.device == "cpu" or self.device.startswith("cuda"), "'cpu' or 'cuda'")
        need("validate_every", isinstance(self.validate_every, int) and not isinstance(self.validate_every, bool)
             and self.validate_every >= 0, "an integer >= 0 (0: no validation)")
        need("keep_snapshots", isinstance(self.keep_snapshots, bool), "true or false")
        need("time_limit_s", math.isfinite(self.time_limit_s) and self.time_limit_s >= 0,
             "a finite number of seconds >= 0 (0: no limit)")
        need("gas_reward_norm", self.gas_reward_norm in GAS_REWARD_NORMS,
             " or ".join(repr(k) for k in GAS_REWARD_NORMS))
        need("select_by", self.select_by in SELECT_LOWER_IS_BETTER,
             " or ".join(repr(k) for k in SELECT_LOWER_IS_BETTER))

    @property
    def gases(self) -> tuple[str, ...]:
        return parse_gas_list(self.gas)

    def flat_fields(self) -> dict[str, Any]:
        """The fields as one level of dotted keys (``env.gp.beta``), as plain JSON data (tuples as lists):
        how two configs are compared (a resume's with its checkpoint's, a task's with its training's)."""
        return flat(json.loads(json.dumps(asdict(self))))

    def trainer_fields(self) -> dict:
        """The fields other than the nested env and qnet tables (stored with the model)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in ("env", "qnet")}
