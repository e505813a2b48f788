"""Proportional prioritized replay (Schaul et al. 2016, "Prioritized Experience
Replay", Sec. 3.3) on a sum-tree, all in torch on the training device.

Transition ``i`` is drawn with probability

    P(i) = p_i^α / Σ_k p_k^α,      p_i = |δ_i| + ε

(δ the TD error of its last update; a new transition gets the largest
priority seen so far, so it is replayed at least once soon), and its loss is
scaled by the importance-sampling weight

    w_i = (N · P(i))^(−β) / max_j w_j

with the maximum taken over the sampled batch (weights only scale updates
down) and β annealed towards 1 by the trainer.

The sum-tree has fan-out ``F`` (default 32): level 0 holds the leaves
``p_i^α``, each level above holds sums of ``F`` consecutive entries of the
level below, up to the root (the total).  A batch of ``k`` draws descends it
in ``log_F(capacity)`` vectorised steps (3 for 20,000 slots), and a priority
update recomputes only the touched parents from their children (no
accumulated round-off from add/subtract deltas).  Sampling is stratified:
draw ``j`` of ``k`` is uniform in the ``j``-th of ``k`` equal slices of the
total.

Storage is a ring of preallocated tensors on the device; ``add`` writes a
whole batch of transitions from the batched environment without leaving the
device.
"""

from __future__ import annotations

import math

import torch


class SumTree:
    """Sums of non-negative leaf values in a fan-out-``F`` tree of torch tensors."""

    def __init__(self, capacity: int, fanout: int = 32, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float64):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if fanout < 2:
            raise ValueError(f"fanout must be >= 2, got {fanout}")
        self.capacity, self.F = int(capacity), int(fanout)
        depth = self.depth_for(self.capacity, self.F)
        self.device = torch.device(device)
        # levels[0] = leaves (F**depth entries, the tail beyond capacity stays 0) ... levels[-1] = root
        self.levels = [torch.zeros(self.F ** (depth - d), device=self.device, dtype=dtype) for d in range(depth + 1)]
        self._cols = torch.arange(self.F, device=self.device)

    @staticmethod
    def depth_for(capacity: int, fanout: int) -> int:
        depth = max(1, math.ceil(math.log(capacity, fanout) - 1e-12))
        while fanout**depth < capacity:  # guard the float log
            depth += 1
        return depth

    @staticmethod
    def bytes_for(capacity: int, fanout: int = 32, itemsize: int = 8) -> int:
        """What the levels take, ``fanout**depth`` leaves (the first power at or above capacity) up to
        the root, and the column index."""
        depth = SumTree.depth_for(int(capacity), int(fanout))
        return itemsize * sum(fanout ** (depth - d) for d in range(depth + 1)) + 8 * fanout

    @property
    def total(self) -> torch.Tensor:
        return self.levels[-1][0]

    @property
    def leaves(self) -> torch.Tensor:
        return self.levels[0][: self.capacity]

    def set(self, idx: torch.Tensor, values: torch.Tensor) -> None:
        """Set leaves ``idx`` to ``values`` (duplicates: the last write wins) and refresh their ancestors."""
        self.levels[0][idx] = values.to(self.levels[0].dtype)
        node = idx
        for d in range(1, len(self.levels)):
            node = node // self.F
            self.levels[d][node] = self.levels[d - 1].view(-1, self.F)[node].sum(1)

    def rebuild(self) -> None:
        for d in range(1, len(self.levels)):
            self.levels[d].copy_(self.levels[d - 1].view(-1, self.F).sum(1))

    def find(self, u: torch.Tensor) -> torch.Tensor:
        """Leaf index per prefix-sum query ``u`` in ``[0, total)``: the leaf ``i`` with
        ``Σ_{j<i} p_j <= u < Σ_{j<=i} p_j``.  Always lands on a positive leaf."""
        u = u.to(self.levels[0].dtype).clone()
        node = torch.zeros(u.shape, dtype=torch.long, device=self.device)
        for d in range(len(self.levels) - 2, -1, -1):
            children = self.levels[d].view(-1, self.F)[node]  # [k, F]
            cs = torch.cumsum(children, dim=1)
            j = (cs <= u.unsqueeze(1)).sum(1)
            # round-off can push u past the last positive child: step back onto it
            last_pos = (self.F - 1) - torch.argmax(torch.flip(children > 0, dims=(1,)).to(torch.uint8), dim=1)
            j = torch.minimum(j, last_pos)
            before = cs.gather(1, j.unsqueeze(1)).squeeze(1) - children.gather(1, j.unsqueeze(1)).squeeze(1)
            u = u - before
            node = node * self.F + j
        return node


class PrioritizedReplay:
    """Ring buffer of ``(s, a, r, s', bootstrap)`` with proportional prioritized sampling."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], alpha: float = 0.6, eps: float = 1e-5,
                 device: str | torch.device = "cpu", fanout: int = 32):
        self.capacity = int(capacity)
        self.alpha, self.eps = float(alpha), float(eps)
        self.device = torch.device(device)
        self.obs_shape = tuple(obs_shape)
        dev = self.device
        self.obs = torch.zeros((self.capacity, *self.obs_shape), dtype=torch.float32, device=dev)
        self.next_obs = torch.zeros_like(self.obs)
        self.action = torch.zeros(self.capacity, dtype=torch.long, device=dev)
        self.reward = torch.zeros(self.capacity, dtype=torch.float32, device=dev)
        self.bootstrap = torch.zeros(self.capacity, dtype=torch.float32, device=dev)
        self.tree = SumTree(self.capacity, fanout, dev)
        self.pos = 0
        self.size = 0
        # largest p^α so far, kept on the device (no host sync per update); the first transitions enter at 1
        self.max_priority = torch.ones((), dtype=torch.float64, device=dev)

    @staticmethod
    def bytes_for(capacity: int, obs_shape: tuple[int, ...], fanout: int = 32) -> int:
        """What ``__init__`` allocates: two float32 observations, the action, reward and bootstrap
        flag per transition, the sum tree and the largest priority."""
        per = 2 * 4 * math.prod(obs_shape) + 8 + 4 + 4
        return int(capacity) * per + SumTree.bytes_for(capacity, fanout) + 8

    def __len__(self) -> int:
        return self.size

    def add(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor,
            bootstrap: torch.Tensor) -> torch.Tensor:
        """Append a batch of ``n`` transitions (overwriting the oldest); returns their slots."""
        n = obs.shape[0]
        if n > self.capacity:
            raise ValueError(f"cannot add {n} transitions to a buffer of capacity {self.capacity}")
        idx = (self.pos + torch.arange(n, device=self.device)) % self.capacity
        self.obs[idx] = obs.to(self.device, torch.float32)
        self.next_obs[idx] = next_obs.to(self.device, torch.float32)
        self.action[idx] = action.to(self.device, torch.long)
        self.reward[idx] = reward.to(self.device, torch.float32)
        self.bootstrap[idx] = bootstrap.to(self.device, torch.float32)
        self.tree.set(idx, self.max_priority.expand(n))
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        return idx

    def probabilities(self) -> torch.Tensor:
        """P(i) of every stored slot (``[size]``)."""
        return self.tree.leaves[: self.size] / self.tree.total

    def sample(self, k: int, beta: float, generator: torch.Generator | None = None):
        """Draw ``k`` transitions (stratified); returns ``(idx, batch dict, IS weights [k] float32)``."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        total = self.tree.total
        u = (torch.arange(k, device=self.device, dtype=torch.float64)
             + torch.rand(k, generator=generator, device=self.device, dtype=torch.float64)) * (total / k)
        idx = self.tree.find(u)
        p = self.tree.levels[0][idx] / total
        w = (self.size * p) ** (-float(beta))
        w = (w / w.max()).to(torch.float32)
        batch = {
            "obs": self.obs[idx],
            "action": self.action[idx],
            "reward": self.reward[idx],
            "next_obs": self.next_obs[idx],
            "bootstrap": self.bootstrap[idx],
        }
        return idx, batch, w

    def update_priorities(self, idx: torch.Tensor, td_error: torch.Tensor) -> None:
        """p_i = (|δ_i| + ε)^α for the sampled slots."""
        pa = (td_error.detach().abs().to(torch.float64) + self.eps) ** self.alpha
        self.tree.set(idx, pa)
        self.max_priority = torch.maximum(self.max_priority, pa.max())

    # -- checkpointing ------------------------------------------------------
    def state_dict(self) -> dict:
        """The filled part only, as compact copies (a view would save the whole preallocated ring)."""
        n = self.size
        return {
            "capacity": self.capacity,
            "obs_shape": list(self.obs_shape),
            "alpha": self.alpha,
            "eps": self.eps,
            "pos": self.pos,
            "size": n,
            "max_priority": self.max_priority.cpu(),
            "obs": self.obs[:n].cpu().clone(),
            "next_obs": self.next_obs[:n].cpu().clone(),
            "action": self.action[:n].cpu().clone(),
            "reward": self.reward[:n].cpu().clone(),
            "bootstrap": self.bootstrap[:n].cpu().clone(),
            "priorities": self.tree.leaves[:n].cpu().clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity or tuple(state["obs_shape"]) != self.obs_shape:
            raise ValueError(
                f"replay buffer of capacity {state['capacity']} and observation shape {tuple(state['obs_shape'])} "
                f"does not fit capacity {self.capacity}, shape {self.obs_shape}")
        n = int(state["size"])
        for name in ("obs", "next_obs", "action", "reward", "bootstrap"):
            getattr(self, name)[:n] = state[name].to(self.device)
        self.tree.levels[0].zero_()
        self.tree.levels[0][:n] = state["priorities"].to(self.device, self.tree.levels[0].dtype)
        self.tree.rebuild()
        self.pos, self.size = int(state["pos"]), n
        self.max_priority = torch.as_tensor(state["max_priority"], dtype=torch.float64).to(self.device).reshape(())
