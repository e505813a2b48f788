"""B gas-mapping episodes stepped at once in torch (cpu or cuda).

The batched copy of ``gdm_edge.env.GDMEnv`` for speed: the grid's move table,
the plume draw and the observation layout come from ``gdm_edge``; the GP is
the same Cholesky row append as ``gdm_edge.gp`` (see its docstring for the
algebra), vectorised over the batch and the candidate length scales.  A test
holds observations, rewards and final metrics equal to the numpy core.

All B episodes start and end together (they share the budget), so a reset
is always a reset of the whole batch.  Nothing in ``step`` leaves the device.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from gdm_edge.env import EnvConfig, Seed, draw_gas, episode_rng
from gdm_edge.gp import LOG_2PI, se_kernel
from gdm_edge.plume import GAS_NAMES, parse_gas_list, sample_plume


#: Entropy tag of the policies' per-episode streams (``episode_uniforms``), apart from the plume's.
POLICY_STREAM = 0x9011


class BatchedGDMEnv:
    def __init__(
        self,
        config: EnvConfig = EnvConfig(),
        gas: str | Sequence[str] = "neutral",
        batch_size: int = 64,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        seed: Seed = 0,  # the env's own Generator, for reset() without seeds: seeded, as every env is
    ):
        self.config = config
        self.grid = config.grid
        self.gases = parse_gas_list(gas) if isinstance(gas, str) else tuple(gas)
        self.B = int(batch_size)
        self.device = torch.device(device)
        self.dtype = dtype
        self.rng = episode_rng(seed)
        n, l = self.grid.n_cells, self.grid.size
        self.n, self.l = n, l
        nxt, blocked = self.grid.transition_table()
        self.next_idx = torch.as_tensor(nxt, device=self.device)
        self.blocked_tab = torch.as_tensor(blocked, device=self.device)
        self.free = torch.as_tensor(self.grid.free_mask().ravel(), device=self.device)
        coords = self.grid.coords()
        ells = config.gp.length_scales()
        K = np.stack([se_kernel(coords, coords, e, config.gp.beta) for e in ells])
        self.K = torch.as_tensor(K, device=self.device, dtype=dtype)  # [C, n, n]
        self.C = len(ells)
        self.k_max = config.budget + 1
        self.penalty = config.gp.revisit_penalty
        self.mean_weight = config.gp.mean_weight
        self.noise = config.gp.noise
        self.start = self.grid.index(self.grid.check_start(config.start_cell))
        self._ar = torch.arange(self.B, device=self.device)
        self.gas_index = torch.zeros(self.B, dtype=torch.long, device=self.device)
        self.plumes: list = []
        self.seeds: list[Seed] = []
        self._uniforms: dict[int, torch.Tensor] = {}

    @staticmethod
    def state_bytes(config: EnvConfig, dtype: torch.dtype = torch.float64) -> tuple[int, int]:
        """``(fixed, per episode)``: about what the tensors of ``__init__``, ``reset`` and a step take
        (train/memory.py checks a batch against the free memory with it).  The Cholesky rows
        ``A [B, C, budget + 1, n]`` dominate; ``K [C, n, n]`` is shared."""
        n, C = config.grid.n_cells, len(config.gp.length_scales())
        it = torch.empty((), dtype=dtype).element_size()
        fixed = C * n * n * it + 2 * 4 * n * 8
        per = C * (config.budget + 1) * n * it  # A
        per += 10 * C * n * it  # mean, var and a step's [C, n] temporaries
        per += n * (8 + it + 1 + 3 * 4 * 2)  # the plume's field, truth, visited, two observations
        per += 2 * config.budget * 4 * 8  # the policies' uniforms
        return fixed, per

    # -- episode ----------------------------------------------------------
    def episode_uniforms(self, stream: int) -> torch.Tensor:
        """``[B, budget, 4]`` U(0, 1) numbers for a policy's own random choices (a random
        move, a greedy tie-break) at each step and action: episode b's come from a
        Generator of its own, seeded by ``(POLICY_STREAM, stream, *seed b)``, so what a
        policy does in an episode does not depend on which episodes share its batch, or
        on the batch size. Drawn once per reset and stream."""
        u = self._uniforms.get(stream)
        if u is None:
            flat = [list(s) if isinstance(s, (tuple, list)) else [s] for s in self.seeds]
            rows = [np.random.default_rng([POLICY_STREAM, int(stream), *map(int, f)]).random((self.config.budget, 4))
                    for f in flat]
            u = self._uniforms[stream] = torch.as_tensor(np.stack(rows), device=self.device)
        return u

    def draw_seeds(self) -> list[int]:
        """Per-episode seeds drawn from the env's own Generator."""
        return [int(s) for s in self.rng.integers(0, 2**63 - 1, size=self.B)]

    def reset(self, seeds: Sequence[Seed] | None = None) -> torch.Tensor:
        """Start B new episodes; episode b's plume is drawn from ``episode_rng(seeds[b])``
        exactly as ``GDMEnv.reset(seed=seeds[b])`` draws it."""
        if seeds is None:
            seeds = self.draw_seeds()
        if len(seeds) != self.B:
            raise ValueError(f"reset needs {self.B} seeds, got {len(seeds)}")
        fields, gidx, plumes = [], [], []
        for s in seeds:
            rng = episode_rng(s)
            gas = draw_gas(rng, self.gases)
            p = sample_plume(rng, gas, self.grid, self.config.plume)
            plumes.append(p)
            fields.append(p.field(self.grid).ravel())
            gidx.append(GAS_NAMES.index(gas))
        self.plumes = plumes
        self.seeds, self._uniforms = list(seeds), {}
        dev, dt, B, C, n = self.device, self.dtype, self.B, self.C, self.n
        self.truth = torch.as_tensor(np.stack(fields), device=dev, dtype=dt)
        self.gas_index = torch.as_tensor(gidx, device=dev)
        self.pos = torch.full((B,), self.start, dtype=torch.long, device=dev)
        self.visited = torch.zeros((B, n), dtype=torch.bool, device=dev)
        self.A = torch.zeros((B, C, self.k_max, n), device=dev, dtype=dt)
        self.mean = torch.zeros((B, C, n), device=dev, dtype=dt)
        self.var = torch.diagonal(self.K, dim1=1, dim2=2).unsqueeze(0).repeat(B, 1, 1).contiguous()
        self.lml = torch.zeros((B, C), device=dev, dtype=dt)
        self.count = torch.zeros(B, dtype=torch.long, device=dev)
        self.steps = 0
        self.total_reward = torch.zeros(B, device=dev, dtype=dt)
        self._observe(torch.ones(B, dtype=torch.bool, device=dev), self.pos)
        return self.observation()

    def _observe(self, mask: torch.Tensor, idx: torch.Tensor) -> None:
        """Condition episode b's GP on the truth at ``idx[b]`` where ``mask[b]`` (Cholesky row append)."""
        B, C, K = self.B, self.C, self.k_max
        ar = self._ar
        # Rows past the number of observations are zero; all episodes step
        # together, so at most ``steps + 1`` rows are in use (a host-side bound,
        # no device sync).
        k = min(self.steps + 1, K)
        A = self.A[:, :, :k]
        y = self.truth[ar, idx]  # [B]
        l = A.gather(3, idx.view(B, 1, 1, 1).expand(B, C, k, 1)).squeeze(-1)  # [B, C, k]
        Kuu = self.K[:, idx, idx].T  # [B, C]
        # d >= noise in exact arithmetic (noise + posterior variance); the clamp keeps float32 from rounding below
        d = torch.clamp(Kuu + self.noise - (l * l).sum(-1), min=self.noise)
        sd = torch.sqrt(d)
        Ku = self.K[:, idx, :].permute(1, 0, 2)  # [B, C, n]
        a = (Ku - torch.einsum("bck,bckn->bcn", l, A)) / sd.unsqueeze(-1)
        mu_u = self.mean.gather(2, idx.view(B, 1, 1).expand(B, C, 1)).squeeze(-1)  # [B, C]
        resid = y.unsqueeze(1) - mu_u
        m = mask.to(self.dtype)
        self.lml += m.unsqueeze(1) * (-0.5 * (LOG_2PI + torch.log(d) + resid * resid / d))
        a = a * m.view(B, 1, 1)
        slot = torch.clamp(self.count, max=K - 1)
        self.A[ar, :, slot] = torch.where(mask.view(B, 1, 1), a, self.A[ar, :, slot])
        self.mean += a * (resid / sd).unsqueeze(-1)
        self.var -= a * a
        self.count += mask.long()
        self.visited[ar, idx] |= mask

    # -- model in use -----------------------------------------------------
    def best(self) -> torch.Tensor:
        """Index of the length scale in use per episode (first on ties, as numpy)."""
        return torch.argmax(self.lml, dim=1)

    def best_mean_var(self) -> tuple[torch.Tensor, torch.Tensor]:
        b = self.best()
        return self.mean[self._ar, b], torch.clamp(self.var[self._ar, b], min=0.0)

    def valid_actions(self) -> torch.Tensor:
        """``[B, 4]`` bool: the move leads to a free in-grid cell."""
        return ~self.blocked_tab[self.pos]

    def cell_rewards(self) -> torch.Tensor:
        """``[B, n]``: what entering each cell would earn if unvisited, σ² (+ λ·μ², ``gp.mean_weight``)."""
        mean, var = self.best_mean_var()
        return var + self.mean_weight * mean**2 if self.mean_weight else var

    def action_rewards(self) -> torch.Tensor:
        """Eq. 3 reward each action would earn now, ``[B, 4]``."""
        targets = self.next_idx[self.pos]  # [B, 4]
        r = self.cell_rewards().gather(1, targets)
        revisit = self.visited.gather(1, targets) | self.blocked_tab[self.pos]
        return torch.where(revisit, torch.full_like(r, self.penalty), r)

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """Apply ``actions [B]``; returns (observation, reward [B], done)."""
        if self.steps >= self.config.budget:
            raise RuntimeError("episode is over; call reset()")
        actions = actions.to(self.device).long().view(self.B, 1)
        reward = self.action_rewards().gather(1, actions).squeeze(1)
        new = self.next_idx[self.pos].gather(1, actions).squeeze(1)
        fresh = ~self.visited[self._ar, new]
        self.pos = new
        self._observe(fresh, new)
        self.steps += 1
        self.total_reward += reward
        return self.observation(), reward, self.steps >= self.config.budget

    def step_to(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """Move each episode to an arbitrary cell (no path constraint: the quality limit's
        teleporting sampler); the reward is Eq. 3 for that cell."""
        cells = cells.to(self.device).long()
        r = self.cell_rewards()
        fresh = ~self.visited[self._ar, cells]
        reward = torch.where(fresh, r[self._ar, cells], torch.full_like(r[:, 0], self.penalty))
        self.pos = cells
        self._observe(fresh, cells)
        self.steps += 1
        self.total_reward += reward
        return self.observation(), reward, self.steps >= self.config.budget

    def observation(self) -> torch.Tensor:
        """``[B, 3, l, l]`` float32, the layout of ``gdm_edge.observation``."""
        B, n, l = self.B, self.n, self.l
        obs = torch.zeros((B, 3, n), device=self.device, dtype=torch.float32)
        obs[self._ar, 0, self.pos] = 1.0
        vis = self.visited.to(torch.float32)
        obs[:, 1] = vis
        obs[:, 2] = ((self.truth * self.visited) / self.config.conc_scale).to(torch.float32)
        return obs.view(B, 3, l, l)

    def candidate_mse(self) -> torch.Tensor:
        """``[B, C]``: the MSE over free cells of each candidate length scale's posterior mean against
        the truth (``metrics``' final MSE is the entry of the one in use)."""
        f = self.free.to(self.dtype)
        return (((self.mean - self.truth[:, None, :]) ** 2) * f).sum(2) / f.sum()

    def metrics(self) -> dict[str, torch.Tensor]:
        """Per-episode reward, unique cells, final MSE and uncertainty over free cells."""
        b = self.best()
        f = self.free.to(self.dtype)
        var = torch.clamp(self.var[self._ar, b], min=0.0)
        return {
            "reward": self.total_reward.clone(),
            "unique_cells": self.visited.sum(1),
            "mse": self.candidate_mse()[self._ar, b],
            "uncertainty": (var * f).sum(1) / f.sum(),
        }
