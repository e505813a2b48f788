"""Benchmark: per-decision latency of the exported policy, model size, and process memory.

In one run, single thread, batch of one: torch eager, onnxruntime fp32,
onnxruntime int8 (MatMul/Gemm dynamic quantisation) and the numpy reference
executor; model bytes; and the peak RSS of a process that only uses the
runtime (gdm_edge.policy) against one that uses torch. Goals: onnxruntime fp32
p50 <= 40 us and >= 5x faster than torch eager; runtime peak RSS <= 90 MB.

    python benchmarks/inference.py [--model model.pt] [--repeats 3000]

Without --model, a network of the default QNetConfig is built (latency does
not depend on the weights).
"""

from __future__ import annotations

import os

# one thread everywhere, numpy's BLAS included (a small board has one core to give)
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import textwrap  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from export.exporter import episode_states, export_onnx, quantize_int8  # noqa: E402
from gdm_edge.env import EnvConfig  # noqa: E402
from gdm_edge.policy import Policy  # noqa: E402
from train.checkpoint import load_model, save_model  # noqa: E402
from train.qnet import QNet  # noqa: E402

RSS = textwrap.dedent("""
    import sys, numpy as np
    kind, path = sys.argv[1], sys.argv[2]
    x = np.zeros((1, 3, 16, 16), np.float32); x[0, 0, 0, 0] = x[0, 1, 0, 0] = 1
    if kind == "runtime":
        from gdm_edge.policy import Policy
        p = Policy.load(path)
        for _ in range(1000): p.act_batch(x)
        assert "torch" not in sys.modules
    else:
        import torch
        torch.set_num_threads(1)
        from train.checkpoint import load_model
        net, _, _ = load_model(path)
        t = torch.from_numpy(x)
        with torch.no_grad():
            for _ in range(1000): net(t).argmax(1)
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the parent across fork + exec
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
    print(int(hwm.split()[1]) / 1024.0)
""")


def numpy_repeats(repeats: int) -> int:
    """Decisions timed for the numpy reference executor (a tenth, at least 200: it is the slow fallback)."""
    return max(200, repeats // 10)


def timed(fn, x, repeats: int) -> dict[str, float]:
    for _ in range(100):
        fn(x)
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        fn(x)
        ts[i] = time.perf_counter_ns() - t0
    return {"p50": float(np.percentile(ts, 50) / 1e3), "p99": float(np.percentile(ts, 99) / 1e3)}


def peak_rss_mb(kind: str, path: Path) -> float:
    out = subprocess.run([sys.executable, "-c", RSS, kind, str(path)], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", help="model.pt (default: a fresh default-size network)")
    ap.add_argument("--repeats", type=int, default=3000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        if a.model:
            pt = Path(a.model)
        else:
            torch.manual_seed(0)
            pt = td / "model.pt"
            save_model(pt, QNet(16), EnvConfig(), ["neutral"])
        net, env_config, ckpt = load_model(pt)
        onnx_path = export_onnx(net, ckpt["meta"], td / "model.onnx")
        int8_path = quantize_int8(onnx_path, td / "model.int8.onnx")
        states = episode_states(net, env_config, ckpt["meta"]["gases"], 200)
        x = states[len(states) // 2][None]
        fp32 = Policy.load(onnx_path, threads=1)
        int8 = Policy.load(int8_path, threads=1)
        npx = Policy.load(onnx_path, backend="numpy")
        tx = torch.from_numpy(x)

        def torch_eager(_):
            with torch.no_grad():
                return net(tx)

        res = {
            "qnet": ckpt["config"]["qnet"],
            "params": sum(p.numel() for p in net.parameters()),
            "latency_us": {
                "torch_eager": timed(torch_eager, x, a.repeats),
                "onnxruntime_fp32": timed(fp32.q_values, x, a.repeats),
                "onnxruntime_int8": timed(int8.q_values, x, a.repeats),
                "numpy_executor": timed(npx.q_values, x, numpy_repeats(a.repeats)),
            },
            "bytes": {"fp32": onnx_path.stat().st_size, "int8": int8_path.stat().st_size},
            "peak_rss_mb": {"runtime": peak_rss_mb("runtime", onnx_path), "torch": peak_rss_mb("torch", pt)},
        }
    lat = res["latency_us"]
    res["speedup_fp32_vs_torch"] = lat["torch_eager"]["p50"] / lat["onnxruntime_fp32"]["p50"]
    res["goals"] = {
        "fp32_p50_le_40us": lat["onnxruntime_fp32"]["p50"] <= 40,
        "fp32_ge_5x_torch": res["speedup_fp32_vs_torch"] >= 5,
        "runtime_rss_le_90mb": res["peak_rss_mb"]["runtime"] <= 90,
    }
    if a.json:
        print(json.dumps(res, indent=1))
        return
    print(f"network {res['qnet']} ({res['params']} parameters); 1 thread, batch 1, {a.repeats} decisions "
          f"({numpy_repeats(a.repeats)} for the numpy executor, ~100x slower)")
    for k, v in lat.items():
        print(f"  {k:18s} p50 {v['p50']:8.1f} us   p99 {v['p99']:8.1f} us")
    print(f"  onnxruntime fp32 vs torch eager (p50): {res['speedup_fp32_vs_torch']:.1f}x")
    print(f"  model bytes: fp32 {res['bytes']['fp32']}, int8 {res['bytes']['int8']}")
    print(f"  peak RSS: runtime-only process {res['peak_rss_mb']['runtime']:.1f} MB, torch process {res['peak_rss_mb']['torch']:.1f} MB")
    print("  goals: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in res["goals"].items()))


if __name__ == "__main__":
    main()
