"""``model.pt``: the trained policy as plain data (DESIGN.md).

A dict loadable with ``torch.load(path, weights_only=True)``:
``state_dict``, ``config`` (plain data: ``env``, ``qnet`` and the trainer's
fields) and ``meta`` (``gdm_edge.meta.make_meta``).
"""

from __future__ import annotations

import dataclasses
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from gdm_edge.config import build
from gdm_edge.env import EnvConfig
from gdm_edge.errors import InputFileError, ModelMismatchError, naming
from gdm_edge.meta import check_env_copy, make_meta, validate_meta
from train.qnet import QNet
from train.train_config import QNetConfig


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _safe_load(path: Path, missing: str) -> Any:
    """``torch.load(weights_only=True)`` on the CPU; InputFileError (``missing`` as the reason) if absent or unreadable."""
    if path.is_dir():
        model = " (a gdm-train --out folder? name its model.pt)" if (path / "model.pt").is_file() else ""
        raise InputFileError(path, f"is a folder, not a checkpoint file{model}")
    if not path.is_file():
        raise InputFileError(path, missing)
    if not zipfile.is_zipfile(path):  # torch would try its pre-1.6 pickle format and say weights_only failed
        onnx = " (an ONNX model: gdm-export makes those from a model.pt)" if path.suffix.lower() == ".onnx" else ""
        raise InputFileError(path, f"not a torch checkpoint: not a zip archive, torch.save's format{onnx}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, EOFError, ValueError, OSError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputFileError(path, f"not a readable torch checkpoint ({msg[:120]})") from e


def save_model(path: str | Path, net: QNet, env_config: EnvConfig, gases, extra_config: dict | None = None) -> dict:
    ckpt = {
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "config": {"env": _plain(env_config), "qnet": _plain(net.config), **_plain(extra_config or {})},
        "meta": make_meta(env_config, tuple(gases)),
    }
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)
    return ckpt


def load_checkpoint(path: str | Path) -> dict:
    """Read a model.pt safely (``weights_only=True``); InputFileError if it is not one."""
    path = Path(path)
    ckpt = _safe_load(path, "file not found")
    if isinstance(ckpt, dict) and ckpt.get("format") == TRAINING_FORMAT:  # gdm-train's resume state
        raise InputFileError(path, "a gdm-train training state (for --resume), not a model: use the model.pt "
                             f"beside it ({path.with_name('model.pt')})")
    if not isinstance(ckpt, dict) or not {"state_dict", "config", "meta"} <= set(ckpt):
        raise InputFileError(path, "not a gdm-edge checkpoint (needs state_dict, config and meta)")
    try:
        validate_meta(ckpt["meta"])
    except ModelMismatchError as e:
        raise InputFileError(path, f"not a gdm-edge checkpoint ({e})") from e
    return ckpt


def load_model(path: str | Path, grid_size: int | None = None) -> tuple[QNet, EnvConfig, dict]:
    """Rebuild the network from a checkpoint; returns ``(net, env_config, checkpoint)``."""
    ckpt = load_checkpoint(path)
    cfg = ckpt["config"]
    with naming(path):  # which of a user's models it is
        validate_meta(ckpt["meta"], grid_size)
        if isinstance(cfg, dict) and isinstance(cfg.get("env"), dict):  # what gdm-eval runs in, what gdm-fly reads
            check_env_copy(ckpt["meta"], cfg["env"], "config.env")
    try:
        env_config = build(EnvConfig, cfg["env"])
        qcfg = build(QNetConfig, cfg["qnet"])
        net = QNet(env_config.grid_size, qcfg)
        net.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise InputFileError(path, f"checkpoint does not match its stored network config ({str(e)[:120]})") from e
    bad = [k for k, v in ckpt["state_dict"].items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:  # a diverged training saves NaN weights; its greedy policy would pick the first action forever
        raise InputFileError(path, f"weights hold NaN or inf ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}): "
                                   "a diverged training?")
    net.eval()
    return net, env_config, ckpt


# -- training checkpoints (DIR/checkpoint.pt, for ``gdm-train --resume``) ------
TRAINING_FORMAT = "gdm-train-checkpoint"
TRAINING_VERSION = 1


def save_training_state(path: str | Path, config: dict, state: dict) -> None:
    """Write a resumable training state (networks, optimizer, replay, RNG states,
    counters) and the plain-data config it belongs to; atomic (tmp + rename)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": TRAINING_FORMAT, "version": TRAINING_VERSION, "config": _plain(config), "state": state}, tmp)
    tmp.replace(path)


def load_training_state(path: str | Path) -> tuple[dict, dict]:
    """Read ``(config, state)`` with ``weights_only=True``; InputFileError if missing or not one."""
    path = Path(path)
    ckpt = _safe_load(path, "no training checkpoint to resume from")
    if not isinstance(ckpt, dict) or ckpt.get("format") != TRAINING_FORMAT:
        raise InputFileError(path, f"not a {TRAINING_FORMAT} file")
    if ckpt.get("version") != TRAINING_VERSION:
        raise InputFileError(path, f"training checkpoint version {ckpt.get('version')!r}, this gdm-train reads {TRAINING_VERSION}")
    return ckpt["config"], ckpt["state"]


def training_progress(run_dir: str | Path) -> tuple[dict, dict] | None:
    """``(config, counters)`` of the gdm-train run in ``run_dir`` from its checkpoint (episodes_done,
    updates, env_steps, wall_s), or None where there is no readable checkpoint (missing, torn,
    foreign): how gdm-experiment and the results scripts tell a finished training from one to run."""
    from gdm_edge.errors import GdmError

    p = Path(run_dir) / "checkpoint.pt"
    if not p.is_file():
        return None
    try:
        cfg, state = load_training_state(p)
        return cfg, dict(state["counters"])
    except (GdmError, OSError, KeyError, TypeError):
        return None
