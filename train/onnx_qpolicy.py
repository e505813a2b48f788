"""An exported model (``gdm_edge.policy.Policy``) as a policy for the batched evaluator,
so ``gdm-eval --policy model.onnx`` scores it with the same metrics as the torch model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gdm_edge.config import build
from gdm_edge.env import EnvConfig
from gdm_edge.policy import Policy


class OnnxQPolicy:
    def __init__(self, policy: Policy, mask: bool = True):
        self.policy, self.mask = policy, mask
        self.name = policy.path.name

    @classmethod
    def load(cls, path: str | Path, mask: bool = True, backend: str = "auto") -> "OnnxQPolicy":
        return cls(Policy.load(path, backend=backend), mask)

    def env_config(self) -> EnvConfig:
        meta = self.policy.meta
        if "env" in meta:
            return build(EnvConfig, meta["env"])
        return EnvConfig(grid_size=meta["grid_size"], conc_scale=meta["conc_scale"])

    def act(self, env, obs: torch.Tensor) -> torch.Tensor:
        valid = env.valid_actions().cpu().numpy() if self.mask else None
        a = self.policy.act_batch(np.ascontiguousarray(obs.cpu().numpy(), dtype=np.float32), valid)
        return torch.as_tensor(a, device=env.device)
