"""A learnt Q-network as a policy for ``gdm-eval``: greedy on Q, no exploration.

Blocked and off-grid moves are masked by default (the best valid action is
taken): a deterministic policy that "stays" on a blocked move would repeat it
for the rest of the budget (the paper's Table V shows policies stuck at
18 ± 0 cells).  ``mask=False`` takes the plain argmax, reproducing the paper's
stay-and-penalise behaviour.
"""

from __future__ import annotations

from pathlib import Path

import torch

from gdm_edge.env import EnvConfig
from train.checkpoint import load_model
from train.qnet import QNet


class TorchQPolicy:
    def __init__(self, net: QNet, env_config: EnvConfig, name: str = "gdm-net", mask: bool = True,
                 device: str | torch.device = "cpu", meta: dict | None = None):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self._env_config = env_config
        self.name = name
        self.mask = bool(mask)
        self.meta = meta or {}

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu", mask: bool = True,
             grid_size: int | None = None) -> "TorchQPolicy":
        """From a ``model.pt`` (``torch.load(weights_only=True)``); its name is the path given."""
        net, env_config, ckpt = load_model(path, grid_size)
        return cls(net, env_config, name=str(path), mask=mask, device=device, meta=ckpt["meta"])

    def env_config(self) -> EnvConfig:
        """The environment the model was trained in (grid, budget, start, concentration scale, GP)."""
        return self._env_config

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.net(obs.to(self.device, torch.float32))

    def choice_q(self, env, obs: torch.Tensor) -> torch.Tensor:
        """The Q-values ``act`` chooses among: blocked and off-grid moves at −inf when masking."""
        q = self.q_values(obs)
        if self.mask:
            valid = env.valid_actions().to(q.device)
            q = torch.where(valid, q, torch.full_like(q, -torch.inf))
        return q

    def act(self, env, obs: torch.Tensor) -> torch.Tensor:
        """``argmax_a Q(obs, a)`` per episode, over valid moves only when masking."""
        return self.choice_q(env, obs).argmax(1).to(env.device)
