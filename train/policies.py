"""Turn a ``--policy`` argument into a policy object and the environment it runs in."""

from __future__ import annotations

import argparse
from pathlib import Path

from gdm_edge.errors import ConfigError, InputFileError, ModelMismatchError
from train.baselines import BASELINES
from train.envconfig_cli import env_config_from


def load_policy(spec: str, args: argparse.Namespace, seed: int = 0, device: str = "cpu", mask: bool = True):
    """Returns ``(policy, env_config)``.

    Baselines run in the environment the flags describe; a learnt model runs
    in the environment stored with it (grid, budget, start, concentration
    scale), with the flags applied on top.
    """
    if spec in BASELINES:
        cls = BASELINES[spec]
        policy = cls(seed=seed) if spec in ("random", "greedy") else cls()
        return policy, env_config_from(args)
    path = Path(spec)
    if path.suffix not in (".pt", ".onnx"):
        raise ConfigError("--policy", spec, "random, greedy, lawnmower, limit, or a path ending in .pt or .onnx")
    if not path.is_file():
        raise InputFileError(path, "model file not found")
    if path.suffix == ".pt":
        from train.qpolicy import TorchQPolicy

        policy = TorchQPolicy.load(path, device=device, mask=mask)
    else:
        from train.onnx_qpolicy import OnnxQPolicy

        policy = OnnxQPolicy.load(path, mask=mask)
    model_cfg = policy.env_config()
    cfg = env_config_from(args, model_cfg)
    for name in ("grid_size", "conc_scale"):  # the model's input encoding: a --config may not change it
        if getattr(cfg, name) != getattr(model_cfg, name):
            raise ModelMismatchError(name, getattr(cfg, name), getattr(model_cfg, name), path)
    return policy, cfg
