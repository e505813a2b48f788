"""GDM-Net's Q-network (paper Fig. 2): two 5×5 stride-1 convolutions with ReLU,
then fully connected layers to the four Q-values.

Fig. 2's layer sizes were lost from the paper's text; they are config fields
(stored in the checkpoint) and the defaults (4 and 8 channels, one hidden
layer of 32, padding 2) are a measured choice (docs/training.md): padding 2
learns far faster per episode than padding 0; 4/8/32 maps as well as 8/16/64
over three seeds at 0.6x the update cost and 0.6x the on-board latency.
"""

from __future__ import annotations

import torch
from torch import nn

from gdm_edge.errors import ConfigError
from train.train_config import QNetConfig


class QNet(nn.Module):
    def __init__(self, grid_size: int = 16, config: QNetConfig = QNetConfig()):
        super().__init__()
        self.grid_size, self.config = grid_size, config
        k, p = 5, config.padding
        s1 = grid_size + 2 * p - k + 1
        s2 = s1 + 2 * p - k + 1
        if s2 < 1:
            raise ConfigError("qnet.padding", p, f"a padding that leaves the {grid_size}x{grid_size} grid at least 1x1 "
                              "after two 5x5 convolutions (grid >= 9 for padding 0)")
        layers: list[nn.Module] = [
            nn.Conv2d(3, config.conv1_channels, k, stride=1, padding=p),
            nn.ReLU(),
            nn.Conv2d(config.conv1_channels, config.conv2_channels, k, stride=1, padding=p),
            nn.ReLU(),
            nn.Flatten(),
        ]
        width = config.conv2_channels * s2 * s2
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, 4))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
