"""The gas-mapping episode (paper Sec. III–IV), one episode at a time, numpy only.

A robot starts at a fixed cell (observed at reset) and makes ``budget`` moves
on a 4-connected grid.  After each move it senses the concentration of the
cell it is in.  The reward (Eq. 3) is the GP posterior variance of the cell it
enters given the cells visited before, or ``-4β²`` for a revisit or a blocked
move (a blocked move leaves the robot where it is, so it is a revisit too).
Revisits add no observation to the GP: the cell's value is already known.

This is the reference semantics; ``train.batched_env`` is the batched torch
copy, held equal to this one by a test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gdm_edge.errors import ConfigError
from gdm_edge.gp import GPConfig, IncrementalGP
from gdm_edge.grid import MAX_GRID, Cell, Grid, Obstacle
from gdm_edge.observation import MIN_CONC_SCALE, encode_observation
from gdm_edge.plume import GAS_NAMES, Plume, PlumeConfig, parse_gas_list, sample_plume

Seed = int | tuple[int, ...] | list[int] | None


#: Largest budget, in moves per cell of the grid (a longer walk only revisits).
MAX_BUDGET_PER_CELL = 100


@dataclass(frozen=True)
class EnvConfig:
    grid_size: int = 16
    """l: the grid is l × l cells (paper: 16)."""
    budget: int = 77
    """Moves per episode, b (paper: 77 = 30 % of 16×16)."""
    start_cell: tuple[int, int] = (0, 0)
    """Fixed start cell (row, col), observed at reset."""
    obstacle: bool = False
    """Place the 3×2 obstacle block (paper Fig. 5, bottom row)."""
    obstacle_cell: tuple[int, int] = (6, 7)
    """Top-left (row, col) of the obstacle block."""
    obstacle_shape: tuple[int, int] = (3, 2)
    """(rows, cols) of the obstacle block."""
    conc_scale: float = 8.0
    """Observation channel 2 = concentration / conc_scale (stored with the model)."""
    plume: PlumeConfig = field(default_factory=PlumeConfig)
    gp: GPConfig = field(default_factory=GPConfig)

    def __post_init__(self) -> None:
        if isinstance(self.grid_size, bool) or int(self.grid_size) != self.grid_size or not 2 <= self.grid_size <= MAX_GRID:
            raise ConfigError("grid_size", self.grid_size, f"an integer in 2..{MAX_GRID} (the GP holds a cells × cells "
                              "matrix per episode)")
        max_budget = MAX_BUDGET_PER_CELL * self.grid_size ** 2
        if isinstance(self.budget, bool) or int(self.budget) != self.budget or not 0 < self.budget <= max_budget:
            raise ConfigError("budget", self.budget, f"an integer in 1..{max_budget} ({MAX_BUDGET_PER_CELL} moves per cell)")
        if not (math.isfinite(self.conc_scale) and self.conc_scale >= MIN_CONC_SCALE):
            raise ConfigError("conc_scale", self.conc_scale, f"a finite number >= {MIN_CONC_SCALE:g}")
        if self.obstacle:
            (r, c), (h, w) = self.obstacle_cell, self.obstacle_shape
            if not (h >= 1 and w >= 1 and 0 <= r and r + h <= self.grid_size and 0 <= c and c + w <= self.grid_size):
                raise ConfigError("obstacle_shape", list(self.obstacle_shape), f"(rows, cols) >= (1, 1), the block from "
                                  f"obstacle_cell {list(self.obstacle_cell)} inside the {self.grid_size}x{self.grid_size} grid")
        self.grid.check_start(self.start_cell)

    @property
    def grid(self) -> Grid:
        obs = None
        if self.obstacle:
            obs = Obstacle(self.obstacle_cell[0], self.obstacle_cell[1], self.obstacle_shape[0], self.obstacle_shape[1])
        return Grid(self.grid_size, obs)


def episode_rng(seed: Seed) -> np.random.Generator:
    """The Generator of one episode (``seed`` may be ``(base_seed, episode_index)``)."""
    if isinstance(seed, (tuple, list)):
        return np.random.default_rng([int(s) for s in seed])
    return np.random.default_rng(seed)


def draw_gas(rng: np.random.Generator, gases: tuple[str, ...]) -> str:
    """The episode's gas: the only one, or one drawn uniformly (always one draw when several)."""
    return gases[0] if len(gases) == 1 else gases[int(rng.integers(len(gases)))]


METRICS = ("reward", "unique_cells", "mse", "uncertainty")
"""The paper's four metrics of an episode, in the order gdm-eval reports them and writes its --per-episode columns."""


def final_metrics(gp_mean: np.ndarray, gp_var: np.ndarray, truth: np.ndarray, free: np.ndarray) -> tuple[float, float]:
    """(MSE of the posterior mean against the truth, mean posterior variance) over free cells."""
    free = free.ravel()
    err = (gp_mean.ravel() - truth.ravel())[free]
    return float(np.mean(err**2)), float(np.mean(gp_var.ravel()[free]))


class GDMEnv:
    """One episode at a time; owns a seeded ``numpy.random.Generator`` (seed 0 unless given: two
    environments made alike draw alike).

    ``reset(seed=...)`` reseeds it (Gymnasium semantics); the plume (and the
    gas, when several are configured) is drawn from it.
    """

    def __init__(self, config: EnvConfig = EnvConfig(), gas: str | tuple[str, ...] = "neutral", seed: Seed = 0):
        self.config = config
        self.grid = config.grid
        self.gases = parse_gas_list(gas) if isinstance(gas, str) else tuple(gas)
        self.rng = episode_rng(seed)
        self.gp = IncrementalGP(self.grid.coords(), config.gp, max_obs=config.budget + 1)
        self.free = self.grid.free_mask()
        self.plume: Plume | None = None

    # -- episode ----------------------------------------------------------
    def reset(self, seed: Seed = None, plume: Plume | None = None) -> np.ndarray:
        if seed is not None:
            self.rng = episode_rng(seed)
        if plume is None:
            gas = draw_gas(self.rng, self.gases)
            plume = sample_plume(self.rng, gas, self.grid, self.config.plume)
        self.plume = plume
        self.truth = plume.field(self.grid)
        self.gp.reset()
        self.cell: Cell = self.grid.check_start(self.config.start_cell)
        self.visited = np.zeros((self.grid.size, self.grid.size), dtype=bool)
        self.sensed = np.zeros((self.grid.size, self.grid.size))
        self.steps = 0
        self.total_reward = 0.0
        self.path: list[Cell] = [self.cell]
        self._sense(self.cell)
        return self.observation()

    def _sense(self, cell: Cell) -> None:
        self.visited[cell] = True
        self.sensed[cell] = self.truth[cell]
        self.gp.observe(self.grid.index(cell), self.truth[cell])

    def action_rewards(self) -> np.ndarray:
        """Eq. 3 reward each action would earn now, ``[4]`` (plus λ·μ² with ``gp.mean_weight``)."""
        out = np.full(4, self.config.gp.revisit_penalty)
        var, lam = self.gp.var, self.config.gp.mean_weight
        mean = self.gp.mean if lam else None
        for a in range(4):
            t, blocked = self.grid.move(self.cell, a)
            if not blocked and not self.visited[t]:
                i = self.grid.index(t)
                out[a] = var[i] + lam * mean[i] ** 2 if lam else var[i]
        return out

    def valid_actions(self) -> np.ndarray:
        return self.grid.valid_actions(self.cell)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, dict]:
        if self.steps >= self.config.budget:
            raise RuntimeError("episode is over; call reset()")
        action = int(action)
        if action not in range(4):
            raise ConfigError("action", action, "0..3 (UP, DOWN, LEFT, RIGHT)")
        reward = float(self.action_rewards()[action])
        new, _ = self.grid.move(self.cell, action)
        self.cell = new
        if not self.visited[new]:
            self._sense(new)
        self.steps += 1
        self.total_reward += reward
        self.path.append(new)
        done = self.steps >= self.config.budget
        info = self.metrics() if done else {}
        return self.observation(), reward, done, info

    def observation(self) -> np.ndarray:
        return encode_observation(self.grid.size, self.cell, self.visited, self.sensed, self.config.conc_scale)

    def metrics(self) -> dict[str, float]:
        mse, unc = final_metrics(self.gp.mean, self.gp.var, self.truth, self.free)
        return {
            "reward": self.total_reward,
            "unique_cells": int(self.visited.sum()),
            "mse": mse,
            "uncertainty": unc,
        }


__all__ = ["EnvConfig", "GDMEnv", "GAS_NAMES", "METRICS", "episode_rng", "final_metrics", "draw_gas"]
