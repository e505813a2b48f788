"""Evaluate a policy over many episodes with the paper's four metrics.

Episode ``k`` of a run with seed ``S`` uses ``episode_rng((S, k))`` for its
plume, so every policy is scored on the same fields, whatever the batch size.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from gdm_edge.cli import progress_bar
from gdm_edge.env import METRICS, EnvConfig
from gdm_edge.errors import ConfigError
from gdm_edge.plume import GAS_NAMES
from train.batched_env import BatchedGDMEnv
from train.memory import gib, usable_bytes

log = logging.getLogger(__name__)


@dataclass
class EvalResult:
    per_episode: dict[str, np.ndarray]
    wall_s: float
    gas: tuple[str, ...] = ()
    """Each episode's gas type (the one given, or the one its field drew from a list)."""

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: {"mean": float(np.mean(v)), "std": float(np.std(v))} for k, v in self.per_episode.items()}


def batch_that_fits(config: EnvConfig, batch: int, dtype: torch.dtype, device) -> int:
    """``batch``, or the largest batch of episodes whose GP state fits in the memory usable on
    ``device`` now (the results do not depend on the batch size); ConfigError where not even one does."""
    fixed, per = BatchedGDMEnv.state_bytes(config, dtype)
    room = usable_bytes(device)
    if room is None or fixed + batch * per <= room:
        return batch
    if fixed + per > room:
        raise ConfigError("grid_size", config.grid_size, f"an environment that fits in memory: one episode's GP state "
                          f"needs about {gib(fixed + per)} and {gib(room)} can be used on {device} now "
                          "(a smaller grid or budget, or fewer candidate length scales)")
    fit = int((room - fixed) // per)
    log.info("evaluating %d episodes a batch: %d would need about %s and %s can be used on %s now",
             fit, batch, gib(fixed + batch * per), gib(room), device)
    return fit


class EvaluationAborted(Exception):
    """``evaluate``'s ``abort()`` said stop: nothing of the evaluation is kept."""


def evaluate(
    policy,
    config: EnvConfig,
    gas: str | tuple[str, ...],
    episodes: int,
    seed: int | tuple[int, ...] = 0,
    batch_size: int = 500,
    device: str = "cpu",
    dtype: torch.dtype = torch.float64,
    progress: bool = True,
    desc: str = "eval",
    on_batch: Callable[[BatchedGDMEnv], None] | None = None,
    abort: Callable[[], bool] | None = None,
) -> EvalResult:
    """Run ``episodes`` episodes of ``policy`` (``act(env, obs) -> [B]``); episode ``k`` draws its
    plume from ``episode_rng((seed, k))`` (``(*seed, k)`` for a tuple seed, e.g. training's
    validation stream).  ``on_batch(env)``, if given, sees each batch's finished episodes, in order
    (for a study that reads more of the final state than the metrics).  ``abort()``, if given, is asked
    before every move: True raises ``EvaluationAborted`` (a trainer's second Ctrl-C during a check)."""
    base = tuple(int(s) for s in seed) if isinstance(seed, (tuple, list)) else (int(seed),)
    t0 = time.perf_counter()
    out: dict[str, list[np.ndarray]] = {k: [] for k in METRICS}
    gas_of: list[str] = []
    bar = progress_bar(total=episodes, desc=desc, unit="ep", disable=not progress, leave=False)
    done_eps = 0
    env = None
    batch_size = batch_that_fits(config, min(batch_size, episodes), dtype, device)
    while done_eps < episodes:
        B = min(batch_size, episodes - done_eps)
        if env is None or env.B != B:
            env = BatchedGDMEnv(config, gas, B, device=device, dtype=dtype)
        obs = env.reset([(*base, k) for k in range(done_eps, done_eps + B)])
        with torch.no_grad():
            done = False
            move = env.step_to if getattr(policy, "teleports", False) else env.step
            while not done:
                if abort is not None and abort():
                    bar.close()
                    raise EvaluationAborted(f"{desc}: stopped after {done_eps} of {episodes} episodes")
                obs, _, done = move(policy.act(env, obs))
        m = env.metrics()
        for k in METRICS:
            out[k].append(m[k].detach().cpu().numpy().astype(np.float64))
        if on_batch is not None:
            on_batch(env)
        gas_of += [GAS_NAMES[i] for i in env.gas_index.tolist()]
        done_eps += B
        bar.update(B)
    bar.close()
    return EvalResult({k: np.concatenate(v) for k, v in out.items()}, time.perf_counter() - t0, tuple(gas_of))
