"""Fixtures shared by several test modules."""

import pytest
import torch

from gdm_edge.env import EnvConfig
from gdm_edge.meta import make_meta
from train.qnet import QNet, QNetConfig


@pytest.fixture(scope="session")
def tiny_onnx(tmp_path_factory):
    """A small untrained Q-network for the default 16×16 grid, exported with its metadata
    (seeded: the same weights every run). For flights whose policy quality does not matter."""
    from export.exporter import export_onnx

    path = tmp_path_factory.mktemp("tiny_onnx") / "m.onnx"
    torch.manual_seed(4)
    net = QNet(16, QNetConfig(conv1_channels=8, conv2_channels=8, hidden=(32,), padding=0))
    export_onnx(net, make_meta(EnvConfig(), ["neutral"]), path)
    return path
