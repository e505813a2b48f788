"""The command-line flags that shape the environment, shared by gdm-eval and gdm-train."""

from __future__ import annotations

import argparse
from typing import Any

from gdm_edge.config import asdict, build, load_toml, merge_tables, override
from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError
from gdm_edge.grid import parse_cell


def add_env_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("environment")
    g.add_argument("--obstacle", action="store_true", default=None, help="place the 3x2 obstacle block")
    g.add_argument("--grid-size", type=int, help="grid side l (default 16)")
    g.add_argument("--budget", type=int, help="moves per episode (default 77)")
    g.add_argument("--start-cell", help="start cell 'I,J' (default 0,0)")
    g.add_argument("--gp-mode", help="GP length scale: 'fixed' or 'fit'")
    g.add_argument("--length-scale", type=float, help="GP length scale in cells (mode 'fixed')")
    g.add_argument("--mean-weight", type=float, help="λ: a new cell earns σ² + λ·μ² (default 0 = Eq. 3, the paper; "
                   "a departure, docs/training.md)")


def env_overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "obstacle": args.obstacle,
        "grid_size": args.grid_size,
        "budget": args.budget,
        "start_cell": parse_cell(args.start_cell) if args.start_cell is not None else None,
        "gp.mode": args.gp_mode,
        "gp.length_scale": args.length_scale,
        "gp.mean_weight": args.mean_weight,
    }


def env_config_from(args: argparse.Namespace, base: EnvConfig | dict | None = None) -> EnvConfig:
    """EnvConfig from (in rising priority) ``base``, ``--config`` file's [env] table, flags."""
    if isinstance(base, dict):
        base = build(EnvConfig, base)
    cfg = base or EnvConfig()
    if getattr(args, "config", None):
        data = load_toml(args.config)
        # laid over the base (a model's own environment), field by field: a file that sets only the
        # obstacle must not put the budget, start cell, concentration scale or GP back to the defaults
        env = data["env"] if "env" in data else data
        if "env" in data and len(data) > 1:
            _check_training_config(data)
        if not isinstance(env, dict):
            raise ConfigError("env", env, "a table of EnvConfig fields ([env])")
        cfg = build(EnvConfig, merge_tables(asdict(cfg), env))
    return override(cfg, env_overrides(args))


def _check_training_config(data: dict[str, Any]) -> None:
    """A file with [env] beside other keys is read as a gdm-train config (its [env] is the one used):
    it must be one (build refuses a key a training config does not have: a typo, not silently ignored)."""
    from train.train_config import TrainConfig

    build(TrainConfig, data)
