"""Non-learnt policies on the batched environment (paper Sec. V-A baselines).

* ``random``  — uniform among the in-grid, obstacle-free neighbours.
* ``greedy``  — the neighbour with the highest Eq. 3 reward (posterior
  variance of an unvisited cell, −4β² otherwise), ties broken uniformly by
  the policy's seeded per-episode stream (``BatchedGDMEnv.episode_uniforms``:
  the same choices in an episode whatever the batch).  It runs the GP online, as the paper's
  "adaptive greedy" does.
* ``lawnmower`` — a boustrophedon sweep from the start cell: lanes along the
  rows, ``spacing`` rows apart (default ``round(2ℓ)``, so neighbouring lanes
  are about two length scales apart), walking around the obstacle by
  shortest paths.  A stronger non-learnt reference than random.

A policy is an object with ``act(env, obs) -> LongTensor[B]``.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from gdm_edge.grid import Grid
from train.batched_env import BatchedGDMEnv


def _pick_uniform(mask: torch.Tensor, env: BatchedGDMEnv, stream: int) -> torch.Tensor:
    """One index per row, uniform among the True entries (rows must have one), drawn from
    each episode's own stream ``stream`` at the current step."""
    u = env.episode_uniforms(stream)[:, min(env.steps, env.config.budget - 1)].to(mask.device)
    return torch.argmax(torch.where(mask, u, torch.full_like(u, -1.0)), dim=1)


class RandomPolicy:
    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def act(self, env: BatchedGDMEnv, obs: torch.Tensor) -> torch.Tensor:
        return _pick_uniform(env.valid_actions(), env, self.seed)


class GreedyPolicy:
    name = "greedy"

    def __init__(self, seed: int = 0, tol: float = 1e-9):
        self.seed = int(seed)
        self.tol = tol

    def act(self, env: BatchedGDMEnv, obs: torch.Tensor) -> torch.Tensor:
        r = env.action_rewards()
        ties = r >= r.max(dim=1, keepdim=True).values - self.tol
        return _pick_uniform(ties, env, self.seed)


def bfs_next_hop(grid: Grid) -> np.ndarray:
    """``hop[src, dst]`` = first action of a shortest free path (−1 if unreachable or equal)."""
    n = grid.n_cells
    nxt, blocked = grid.transition_table()
    hop = np.full((n, n), -1, dtype=np.int64)
    free = grid.free_mask().ravel()
    for dst in range(n):
        if not free[dst]:
            continue
        # BFS backwards from dst: moves are symmetric on a 4-connected grid.
        dist = np.full(n, -1)
        dist[dst] = 0
        q = deque([dst])
        while q:
            c = q.popleft()
            for a in range(4):
                if blocked[c, a]:
                    continue
                p = nxt[c, a]
                if dist[p] < 0:
                    dist[p] = dist[c] + 1
                    q.append(p)
        for src in range(n):
            if src == dst or dist[src] < 0 or not free[src]:
                continue
            for a in range(4):
                if not blocked[src, a] and dist[nxt[src, a]] == dist[src] - 1:
                    hop[src, dst] = a
                    break
    return hop


def lawnmower_actions(grid: Grid, start: tuple[int, int], budget: int, spacing: int) -> np.ndarray:
    """The sweep's action sequence (length ``budget``) from ``start``."""
    l = grid.size
    spacing = max(1, int(spacing))
    rows = list(range(start[0], l, spacing)) + list(range(start[0] - spacing, -1, -spacing))
    waypoints: list[int] = []
    left_to_right = start[1] <= (l - 1) / 2
    for r in rows:
        cols = range(l) if left_to_right else range(l - 1, -1, -1)
        waypoints.extend(grid.index((r, c)) for c in cols if grid.is_free((r, c)))
        left_to_right = not left_to_right
    hop = bfs_next_hop(grid)
    nxt, _ = grid.transition_table()
    cur = grid.index(start)
    actions: list[int] = []
    wp = [w for w in waypoints if w != cur]
    i = 0
    while len(actions) < budget:
        while i < len(wp) and (wp[i] == cur or hop[cur, wp[i]] < 0):
            i += 1
        if i >= len(wp):  # sweep finished: keep sweeping back and forth along the last lane
            wp = wp[::-1]
            i = 0
            if all(w == cur or hop[cur, w] < 0 for w in wp):
                # nothing left to sweep to (a lane of one cell beside the start, e.g. on a 2x2 grid): go
                # back over every reachable free cell instead; this looped forever before
                wp = [w for w in waypoints if w != cur and hop[cur, w] >= 0] or \
                     [k for k in range(l * l) if k != cur and hop[cur, k] >= 0]
                if not wp:  # a single reachable cell: every move is blocked and stays
                    actions.extend([0] * (budget - len(actions)))
                    break
            continue
        a = int(hop[cur, wp[i]])
        actions.append(a)
        cur = int(nxt[cur, a])
    return np.array(actions, dtype=np.int64)


class LawnmowerPolicy:
    name = "lawnmower"

    def __init__(self, spacing: int | None = None):
        self.spacing = spacing
        self._plan: torch.Tensor | None = None

    def act(self, env: BatchedGDMEnv, obs: torch.Tensor) -> torch.Tensor:
        if env.steps == 0 or self._plan is None:
            cfg = env.config
            gp = cfg.gp
            ell = gp.length_scale if gp.mode == "fixed" else float(np.median(gp.candidates))
            spacing = self.spacing if self.spacing is not None else max(1, round(2 * ell))
            plan = lawnmower_actions(env.grid, cfg.start_cell, cfg.budget, spacing)
            self._plan = torch.as_tensor(plan, device=env.device)
        return self._plan[env.steps].expand(env.B)


BASELINES = {"random": RandomPolicy, "greedy": GreedyPolicy, "lawnmower": LawnmowerPolicy}


class LimitPolicy:
    """The quality limit (not a path policy): each step samples the unvisited free cell of
    highest posterior variance anywhere on the grid, teleporting there. No path-constrained
    policy can reasonably beat it; it says how close to the limit the others come."""

    name = "limit"
    teleports = True

    def act(self, env: BatchedGDMEnv, obs: torch.Tensor) -> torch.Tensor:
        _, var = env.best_mean_var()
        var = var.masked_fill(env.visited | ~env.free.unsqueeze(0), -torch.inf)
        return var.argmax(dim=1)


BASELINES["limit"] = LimitPolicy
