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

import numpy as np
import onnx
import torch

from gdm_edge import __version__
from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError
from gdm_edge.meta import ONNX_META_KEY, meta_to_json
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


def episode_states(net: QNet, env_config: EnvConfig, gases, n_states: int = 1000, seed: int = 0) -> np.ndarray:
    """At least ``n_states`` observations from real episodes: half of the episodes follow the
    network's own greedy (masked) choices, half a random walk, on seeded plumes."""
    per_ep = env_config.budget + 1
    n_eps = max(2, -(-n_states // per_ep))
    n_eps += n_eps % 2
    env = BatchedGDMEnv(env_config, tuple(gases), n_eps, dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    obs = env.reset([(seed, k) for k in range(n_eps)])
    states = [obs.clone()]
    half = torch.arange(n_eps) < n_eps // 2
    with torch.no_grad():
        done = False
        while not done:
            q = net(obs).masked_fill(~env.valid_actions(), -float("inf"))
            rnd = torch.argmax(torch.rand((n_eps, 4), generator=gen) * env.valid_actions(), dim=1)
            obs, _, done = env.step(torch.where(half, q.argmax(1), rnd))
            states.append(obs.clone())
    return torch.cat(states).numpy()


@dataclass
class Parity:
    states: int
    max_abs_diff: float
    argmax_agreement: float


def parity(net: QNet, policy: Policy, states: np.ndarray) -> Parity:
    """torch against the exported model on ``states``; ``max_abs_diff`` is inf where either side is not
    finite (a NaN difference would compare as within any tolerance)."""
    with torch.no_grad():
        q_t = net(torch.from_numpy(states)).numpy()
    q_o = policy.q_values(states)
    finite = bool(np.isfinite(q_t).all() and np.isfinite(q_o).all())
    diff = float(np.max(np.abs(q_t - q_o))) if finite else float("inf")
    return Parity(len(states), diff, float(np.mean(q_t.argmax(1) == q_o.argmax(1))))


def with_parity(src: Path, dst: Path, record: dict) -> Path:
    """``src`` with the parity proof stored under ``PARITY_KEY`` (the graph is untouched), as ``dst``."""
    model = onnx.load(str(src))
    for p in list(model.metadata_props):
        if p.key == PARITY_KEY:
            model.metadata_props.remove(p)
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
    model = onnx.load(str(tmp))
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
