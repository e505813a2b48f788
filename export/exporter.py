"""model.pt → model.onnx with metadata, checked, and proven equal to the torch network."""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
import torch

from gdm_edge import __version__
from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError
from gdm_edge.meta import ONNX_META_KEY, meta_to_json
from gdm_edge.onnx_lite import content_digest
from gdm_edge.policy import INPUT_NAME, OUTPUT_NAME, PARITY_KEY, Policy
from train.batched_env import BatchedGDMEnv
from train.qnet import QNet


def opset_range() -> tuple[int, int]:
    """The opsets torch's TorchScript exporter writes (it warns above its maximum, then fails or writes
    a graph onnxruntime may refuse)."""
    try:
        from torch.onnx import _constants as c

        return int(c.ONNX_MIN_OPSET), int(c.ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET)
    except (ImportError, AttributeError):  # a torch that moved them: its own errors say
        return 7, 10**6


def export_onnx(net: QNet, meta: dict, out: str | Path, opset: int = 17) -> Path:
    """Write a single self-contained ONNX file: input ``state [N,3,l,l]``, output ``q_values [N,4]``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)  # -o into a folder that does not exist yet
    l = net.grid_size
    net = net.eval().cpu()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td) / "raw.onnx"
        # The TorchScript exporter gives the plain Conv/Relu/Flatten/Gemm graph the numpy executor
        # runs; the dynamo exporter needs onnxscript. Its deprecation notice is not for our users.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            try:
                torch.onnx.export(
                    net, (torch.zeros(1, 3, l, l),), str(tmp), dynamo=False, opset_version=opset,
                    input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                    dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}},
                )
            except (RuntimeError, ValueError) as e:
                if "opset" not in str(e).lower():
                    raise
                raise ConfigError("opset", opset, f"one torch's ONNX exporter writes ({str(e).strip()[:100]})") from e
        model = onnx.load(str(tmp))
    full = dict(meta, package_version=__version__)
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = ONNX_META_KEY, meta_to_json(full)
    model.producer_name, model.producer_version = "gdm-edge", __version__
    onnx.checker.check_model(model, full_check=True)
    tmp_out = out.with_name(out.name + ".tmp")
    onnx.save_model(model, str(tmp_out), save_as_external_data=False)
    os.replace(tmp_out, out)
    return out


EPISODES_PER_BATCH = 64
"""Episodes run side by side while collecting parity states: the batched environment's GP holds
kernel matrices per episode, so one batch of every episode ran out of memory near 10^5 states."""


def state_episodes(env_config: EnvConfig, n_states: int) -> int:
    """How many episodes ``episode_states`` runs for ``n_states`` (an even number: half greedy, half random)."""
    n_eps = max(2, -(-n_states // (env_config.budget + 1)))
    return n_eps + n_eps % 2


def episode_states(net: QNet, env_config: EnvConfig, gases, n_states: int = 1000, seed: int = 0) -> np.ndarray:
    """At least ``n_states`` observations from real episodes: half of the episodes follow the
    network's own greedy (masked) choices, half a random walk, on seeded plumes (episode k on plume
    ``(seed, k)``), run ``EPISODES_PER_BATCH`` at a time."""
    per_ep = env_config.budget + 1
    n_eps = state_episodes(env_config, n_states)
    gen = torch.Generator().manual_seed(seed)
    out = np.empty((n_eps * per_ep, 3, env_config.grid_size, env_config.grid_size), np.float32)
    row = 0
    for first in range(0, n_eps, EPISODES_PER_BATCH):
        ks = torch.arange(first, min(n_eps, first + EPISODES_PER_BATCH))
        env = BatchedGDMEnv(env_config, tuple(gases), len(ks), dtype=torch.float32)
        obs = env.reset([(seed, int(k)) for k in ks])
        greedy = ks < n_eps // 2
        with torch.no_grad():
            done = False
            while True:
                out[row : row + len(ks)] = obs.numpy()
                row += len(ks)
                if done:
                    break
                q = net(obs).masked_fill(~env.valid_actions(), -float("inf"))
                rnd = torch.argmax(torch.rand((len(ks), 4), generator=gen) * env.valid_actions(), dim=1)
                obs, _, done = env.step(torch.where(greedy, q.argmax(1), rnd))
    return out[:row]


@dataclass
class Parity:
    states: int
    max_abs_diff: float
    argmax_agreement: float


CHUNK = 1024
"""States per call where Q-values of the parity states are computed (``in_chunks``: parity, and gdm-export's
check of the file it installs). All at once, the convolutions' activations took about 35 KB a state
(gdm-export --states 20000 peaked at 1.07 GB); 4096 a call took 190 MB more than 1024, at about the same
speed."""


def in_chunks(q_values: Callable[[np.ndarray], np.ndarray], states: np.ndarray, chunk: int = CHUNK) -> np.ndarray:
    """``q_values(states)``, computed ``chunk`` states a call."""
    return np.concatenate([q_values(states[i : i + chunk]) for i in range(0, len(states), chunk)])


def parity(net: QNet, policy: Policy, states: np.ndarray, chunk: int = CHUNK) -> Parity:
    """torch against the exported model on ``states`` (``in_chunks``); ``max_abs_diff`` is inf where either
    side is not finite (a NaN difference would compare as within any tolerance)."""
    with torch.no_grad():
        q_t = in_chunks(lambda s: net(torch.from_numpy(s)).numpy(), states, chunk)
    q_o = in_chunks(policy.q_values, states, chunk)
    finite = bool(np.isfinite(q_t).all() and np.isfinite(q_o).all())
    diff = float(np.max(np.abs(q_t - q_o))) if finite else float("inf")
    return Parity(len(states), diff, float(np.mean(q_t.argmax(1) == q_o.argmax(1))))


def drop_parity(model: onnx.ModelProto) -> onnx.ModelProto:
    """``model`` without a parity proof (``PARITY_KEY``): one about to be replaced, or not of this file."""
    for p in [p for p in model.metadata_props if p.key == PARITY_KEY]:
        model.metadata_props.remove(p)
    return model


def with_parity(src: Path, dst: Path, record: dict) -> Path:
    """``src`` with the parity proof stored under ``PARITY_KEY`` (the graph is untouched), as ``dst``; the
    record gets ``sha256``, the digest of everything else in the file, which every load checks."""
    record = dict(record, sha256=content_digest(src.read_bytes(), PARITY_KEY))
    model = drop_parity(onnx.load(str(src)))
    entry = model.metadata_props.add()
    entry.key, entry.value = PARITY_KEY, json.dumps(record, sort_keys=True)
    onnx.save_model(model, str(dst), save_as_external_data=False)
    return dst


def quantize_int8(src: Path, dst: Path) -> Path:
    """Dynamic int8 quantisation of MatMul/Gemm only (quantising the convolutions was slower here)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    tmp = dst.with_name(dst.name + ".tmp")
    logging.disable(logging.WARNING)  # its advice on pre-processing and per-tensor notes go to the root logger
    try:
        quantize_dynamic(str(src), str(tmp), op_types_to_quantize=["MatMul", "Gemm"], weight_type=QuantType.QInt8)
    finally:
        logging.disable(logging.NOTSET)
    model = drop_parity(onnx.load(str(tmp)))  # the fp32 model's proof, which is not of this file
    onnx.save_model(model, str(tmp), save_as_external_data=False)
    os.replace(tmp, dst)
    return dst


def latency_us(policy: Policy, state: np.ndarray, repeats: int = 2000) -> dict[str, float]:
    """Per-decision latency (batch of one), after a warm-up."""
    x = state[None].astype(np.float32)
    for _ in range(50):
        policy.q_values(x)
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        policy.q_values(x)
        ts[i] = time.perf_counter_ns() - t0
    return {"p50": float(np.percentile(ts, 50) / 1e3), "p99": float(np.percentile(ts, 99) / 1e3)}
