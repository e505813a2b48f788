"""Cost of the Q-network sizes considered for Fig. 2 (whose layer sizes the paper lost).

For each size, one thread: the time of one Double-DQN update at batch 32 (the
trainer's own ``dqn_loss`` + Adam, Table II's batch) and at batch 64
(fast.toml), and the per-decision latency (batch 1) of torch eager and of the
exported ONNX model in onnxruntime through ``gdm_edge.policy`` (what the
vehicle runs).  Quality is not measured here (docs/training.md has the
seed study); latency does not depend on the weights.

    python benchmarks/net_sizes.py [--repeats 2000] [--compile]

``--compile`` adds the default network's update with the loss under
``torch.compile`` (inductor; needs a C++ compiler), timed beside eager.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from export.exporter import export_onnx  # noqa: E402
from gdm_edge.env import EnvConfig  # noqa: E402
from gdm_edge.policy import Policy  # noqa: E402
from train.checkpoint import load_model, save_model  # noqa: E402
from train.dqn import dqn_loss  # noqa: E402
from train.qnet import QNet  # noqa: E402
from train.train_config import QNetConfig  # noqa: E402

SIZES = {
    "A 8/16/64 pad 0": QNetConfig(8, 16, (64,), 0),
    "B 16/32/128 pad 2": QNetConfig(16, 32, (128,), 2),
    "C 8/16/64 pad 2": QNetConfig(8, 16, (64,), 2),
    "D 4/8/64 pad 2": QNetConfig(4, 8, (64,), 2),
    "E 4/8/32 pad 2 (default)": QNetConfig(4, 8, (32,), 2),
    "F 4/8/32 pad 0": QNetConfig(4, 8, (32,), 0),
}


def update_ms(cfg: QNetConfig, batch: int, n: int, compiled: bool = False) -> float:
    g = torch.Generator().manual_seed(0)
    online, target = QNet(16, cfg), QNet(16, cfg)
    target.requires_grad_(False)
    opt = torch.optim.Adam(online.parameters(), lr=2.5e-4, fused=True)
    b = {"obs": torch.rand(batch, 3, 16, 16, generator=g), "next_obs": torch.rand(batch, 3, 16, 16, generator=g),
         "action": torch.randint(0, 4, (batch,), generator=g), "reward": torch.rand(batch, generator=g),
         "bootstrap": torch.ones(batch)}
    w = torch.ones(batch)

    def loss_fn() -> torch.Tensor:
        return dqn_loss(online, target, b, w, 0.9)[0]

    loss_of = torch.compile(loss_fn) if compiled else loss_fn

    def step() -> None:
        loss = loss_of()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(max(10, n // 10)):
        step()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return (time.perf_counter() - t0) / n * 1e3


def p50_us(fn, n: int) -> float:
    for _ in range(200):
        fn()
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn()
        ts[i] = time.perf_counter_ns() - t0
    return float(np.median(ts) / 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2000, help="decisions per latency figure")
    ap.add_argument("--updates", type=int, default=200, help="updates per update-time figure")
    ap.add_argument("--compile", action="store_true", help="also time the default network's update under torch.compile")
    a = ap.parse_args()
    torch.set_num_threads(1)
    x = np.zeros((1, 3, 16, 16), np.float32)
    x[0, 0, 5, 5] = 1.0
    x[0, 1, 3:6, 3:9] = 0.3
    tx = torch.from_numpy(x)
    print(f"1 thread; update = Double-DQN loss + backward + Adam; latency = p50 of {a.repeats} decisions, batch 1")
    print(f"{'network':26s} {'params':>8s} {'upd@32 ms':>10s} {'upd@64 ms':>10s} {'torch us':>9s} "
          f"{'ORT us':>7s} {'ratio':>6s}")
    with tempfile.TemporaryDirectory() as td:
        for name, cfg in SIZES.items():
            torch.manual_seed(0)
            pt = Path(td) / "m.pt"
            save_model(pt, QNet(16, cfg), EnvConfig(), ["neutral"])
            net, _, ckpt = load_model(pt)
            pol = Policy.load(export_onnx(net, ckpt["meta"], Path(td) / "m.onnx"), threads=1)
            with torch.no_grad():
                t_torch = p50_us(lambda: net(tx), a.repeats)
            t_ort = p50_us(lambda: pol.q_values(x), a.repeats)
            u32, u64 = update_ms(cfg, 32, a.updates), update_ms(cfg, 64, a.updates)
            params = sum(p.numel() for p in net.parameters())
            print(f"{name:26s} {params:8d} {u32:10.2f} {u64:10.2f} {t_torch:9.1f} {t_ort:7.1f} "
                  f"{t_torch / t_ort:5.1f}x", flush=True)
    if a.compile:
        cfg = SIZES["E 4/8/32 pad 2 (default)"]
        rows = [(f"E {mode}", update_ms(cfg, 32, a.updates, mode == "compiled"), update_ms(cfg, 64, a.updates, mode == "compiled"))
                for mode in ("eager", "compiled", "eager", "compiled")]  # alternated: a busy machine drifts
        for name, u32, u64 in rows:
            print(f"{name:26s} {'':8s} {u32:10.2f} {u64:10.2f}", flush=True)


if __name__ == "__main__":
    main()
