"""Model metadata: the one definition of what a model carries so that a
runtime can refuse a model made for another world.

Stored as ``meta`` in ``model.pt`` and as JSON under the ONNX
``metadata_props`` key ``gdm_edge``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from gdm_edge import __version__
from gdm_edge.errors import ModelMismatchError
from gdm_edge.grid import ACTION_NAMES, Obstacle
from gdm_edge.observation import CHANNELS, MIN_CONC_SCALE
from gdm_edge.plume import GAS_NAMES

FORMAT_VERSION = 1
ONNX_META_KEY = "gdm_edge"
REQUIRED = ("format_version", "grid_size", "action_names", "channels", "conc_scale", "gases")


def make_meta(env_config: Any, gases: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """Metadata for a model trained in ``env_config`` (a ``gdm_edge.env.EnvConfig``)."""
    return {
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "grid_size": int(env_config.grid_size),
        "action_names": list(ACTION_NAMES),
        "channels": list(CHANNELS),
        "conc_scale": float(env_config.conc_scale),
        "gases": list(gases),
        "budget": int(env_config.budget),
        "start_cell": [int(v) for v in env_config.start_cell],
        "obstacle": bool(env_config.obstacle),
        # the whole environment the model was trained in (plain data), so an
        # evaluation of the exported model runs in the same world
        "env": dataclasses.asdict(env_config),
    }


def validate_meta(meta: Any, grid_size: int | None = None) -> dict[str, Any]:
    """Check a model's metadata against this runtime (and a grid size, if given).

    Raises ModelMismatchError naming the first field that does not match.
    """
    if not isinstance(meta, dict):
        raise ModelMismatchError("metadata", "a JSON object", type(meta).__name__)
    for key in REQUIRED:
        if key not in meta:
            raise ModelMismatchError(key, "present", "missing")
    if meta["format_version"] != FORMAT_VERSION:
        raise ModelMismatchError("format_version", FORMAT_VERSION, meta["format_version"])
    if meta["action_names"] != list(ACTION_NAMES):
        raise ModelMismatchError("action_names", list(ACTION_NAMES), meta["action_names"])
    if meta["channels"] != list(CHANNELS):
        raise ModelMismatchError("channels", list(CHANNELS), meta["channels"])
    if not _is_int(meta["grid_size"]) or meta["grid_size"] < 2:
        raise ModelMismatchError("grid_size", "an integer >= 2", meta["grid_size"])
    cs = meta["conc_scale"]
    # the observation divides by it: 0 or NaN would only show as a NaN state after take-off, a
    # negative one would fly with the concentration channel inverted
    if not (_is_number(cs) and math.isfinite(cs) and cs >= MIN_CONC_SCALE):
        raise ModelMismatchError("conc_scale", f"a finite number >= {MIN_CONC_SCALE:g}", cs)
    gases = meta["gases"]
    if not (isinstance(gases, list) and gases and all(g in GAS_NAMES for g in gases)):
        raise ModelMismatchError("gases", "a list of gas names (" + ", ".join(GAS_NAMES) + ")", gases)
    # The optional fields are read by gdm-fly and gdm-eval: a hand-edited or damaged one must be refused
    # here in one line, not become a TypeError mid-load or (bool("false") is True) the wrong world.
    l = int(meta["grid_size"])
    if "budget" in meta and not (_is_int(meta["budget"]) and meta["budget"] >= 1):
        raise ModelMismatchError("budget", "an integer >= 1", meta["budget"])
    sc = meta.get("start_cell", [0, 0])
    if not (isinstance(sc, list) and len(sc) == 2 and all(_is_int(v) and 0 <= v < l for v in sc)):
        raise ModelMismatchError("start_cell", f"[row, col] inside the {l}x{l} grid", sc)
    if "obstacle" in meta and not isinstance(meta["obstacle"], bool):
        raise ModelMismatchError("obstacle", "true or false", meta["obstacle"])
    if "env" in meta:
        if not isinstance(meta["env"], dict):
            raise ModelMismatchError("env", "a JSON object", type(meta["env"]).__name__)
        check_env_copy(meta, meta["env"], "env")
    if grid_size is not None and int(meta["grid_size"]) != int(grid_size):
        raise ModelMismatchError("grid_size", int(grid_size), meta["grid_size"])
    return meta


ENV_COPIES = ("grid_size", "conc_scale", "budget", "start_cell", "obstacle")
"""The metadata fields that repeat the environment's: gdm-fly reads the top-level ones, gdm-eval (and a
training's checkpoint) the environment, so the two must agree."""


def check_env_copy(meta: dict[str, Any], env: dict[str, Any], where: str) -> None:
    """ModelMismatchError when ``env`` (the model's environment, as plain data) says otherwise than the
    metadata's top-level copy of one of ``ENV_COPIES``; a field either side lacks is not compared."""
    for k in ENV_COPIES:
        if k in meta and k in env:
            a, b = meta[k], env[k]
            same = list(a) == list(b) if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) else a == b
            if not same:
                raise ModelMismatchError(f"{where}.{k}", a, b)  # expected: the top-level copy


def meta_obstacle(meta: dict[str, Any]) -> Obstacle:
    """The obstacle block a model was trained with (its ``env`` layout); the default block for a model
    trained without one, or one whose metadata predates the layout fields."""
    from gdm_edge.config import build
    from gdm_edge.env import EnvConfig

    return build(EnvConfig, {**(meta.get("env") or {}), "obstacle": True}).grid.obstacle


def flight_differences(meta: dict[str, Any], obstacle: bool, start_cell: tuple[int, int], budget: int) -> list[str]:
    """How a flight's world differs from the one the model was trained in, one sentence each (empty:
    none). The policy acts on any of these, but on states it never saw in training."""
    out = []
    trained_with = bool(meta.get("obstacle", False))
    if trained_with and not obstacle:
        b = meta_obstacle(meta)
        out.append(f"the model was trained with an obstacle block ({b.height}x{b.width} at row {b.row}, col {b.col}); "
                   "without --obstacle it is not on the grid, and only the range sensors keep the vehicle out of it")
    elif obstacle and not trained_with:
        out.append("the model was trained without an obstacle; --obstacle places the default 3x2 block at row 6, "
                   "col 7, which the policy never saw")
    trained_start = meta.get("start_cell")
    if trained_start is not None and tuple(trained_start) != tuple(start_cell):
        out.append(f"the model was trained from start cell {tuple(trained_start)}; this flight starts at {tuple(start_cell)}")
    trained_budget = meta.get("budget")
    if trained_budget is not None and budget > int(trained_budget):
        out.append(f"the model was trained for {trained_budget} moves; moves after that are {budget - int(trained_budget)} "
                   "more than it ever made")
    return out


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def meta_to_json(meta: dict[str, Any]) -> str:
    return json.dumps(meta, sort_keys=True)


def meta_from_json(text: str) -> dict[str, Any]:
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelMismatchError("metadata", "valid JSON", f"unparseable ({e.msg})") from e
