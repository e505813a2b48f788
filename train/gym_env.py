"""A Gymnasium ``Env`` for one episode, so SB3 or CleanRL can be pointed at GDM.

It wraps the numpy reference episode ``gdm_edge.env.GDMEnv``; observations are
the shared ``[3, l, l]`` float32 encoding, actions ``Discrete(4)`` in the
``gdm_edge.grid.Action`` order.  The episode ends after ``budget`` moves as a time limit: ``truncated``,
not ``terminated``, so a learner bootstraps the last move's target, as gdm-train does by default
(``bootstrap_last_step``; docs/training.md, "The last step of an episode").
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from gdm_edge.env import EnvConfig, GDMEnv


class GDMGymEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig = EnvConfig(), gas: str = "neutral"):
        super().__init__()
        self.core = GDMEnv(config, gas)
        l = config.grid_size
        self.observation_space = gym.spaces.Box(0.0, np.inf, shape=(3, l, l), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(4)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            # Gymnasium seeds np_random on first reset; draw the episode from it.
            seed = int(self.np_random.integers(0, 2**63 - 1))
        obs = self.core.reset(seed=seed)
        return obs, {"valid_actions": self.core.valid_actions()}

    def step(self, action):
        obs, reward, done, info = self.core.step(int(action))
        info = dict(info, valid_actions=self.core.valid_actions())
        return obs, float(reward), False, bool(done), info
