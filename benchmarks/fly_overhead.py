"""Benchmark: gdm-fly's peak RSS (goal <= 90 MB) and per-step overhead excluding flight time (goal <= 5 ms).

Two runs of the real command in child processes, one model:

* a 77-step mission against gdm-sim (ArduPilot, UDP on loopback, speed-up 20):
  the child's peak RSS (VmHWM at exit) and its decision overhead per step
  (observation + masks + policy + setpoint checks, timed inside the mission);
* the same mission as ``--dry-run`` (no flight time at all): wall time per step
  from the log's timestamps, which adds the fsynced log write and sampling.

    python benchmarks/fly_overhead.py [--model model.onnx]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

WRAP = (
    "import atexit, sys\n"
    "def _hwm():\n"
    "    l = [x for x in open('/proc/self/status') if x.startswith('VmHWM:')][0]\n"
    "    sys.stderr.write('VMHWM_KB %s\\n' % l.split()[1])\n"
    "atexit.register(_hwm)\n"
    "from gdm_edge.cli import run\n"
    "from gdm_edge.fly_cli import main\n"
    "rc = run(main, sys.argv[1:], 'gdm-fly')\n"
    "assert 'torch' not in sys.modules\n"
    "sys.exit(rc)\n"
)


def run_fly(args: list[str]) -> tuple[dict, float]:
    p = subprocess.run([sys.executable, "-c", WRAP, *args, "--json"], capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        raise SystemExit(f"gdm-fly failed ({p.returncode}): {p.stderr[-2000:]}")
    hwm = [ln for ln in p.stderr.splitlines() if ln.startswith("VMHWM_KB")][-1]
    return json.loads(p.stdout), int(hwm.split()[1]) / 1024.0


def default_model(d: Path) -> Path:
    import torch

    from export.exporter import export_onnx
    from gdm_edge.env import EnvConfig
    from gdm_edge.meta import make_meta
    from train.qnet import QNet

    torch.manual_seed(0)
    return export_onnx(QNet(16), make_meta(EnvConfig(), ["neutral"]), d / "model.onnx")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", help="model.onnx (default: a fresh default-size network)")
    a = ap.parse_args()
    from firmware_sim.testing import running_sim
    from gdm_edge.flightlog import load

    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        model = Path(a.model) if a.model else default_model(td)
        with running_sim(autopilot="ardupilot", speedup=20, seed=0) as sim:
            out, rss = run_fly(["--connection", sim.url, "--model", str(model), "--log", str(td / "sim.jsonl")])
        out_dry, rss_dry = run_fly(["--dry-run", "--model", str(model), "--log", str(td / "dry.jsonl")])
        _, steps, _ = load(td / "dry.jsonl")
        t = np.array([s["t_unix_s"] for s in steps])
        per_step_ms = np.diff(t) * 1e3
    print(f"model {model.name}: 77-step mission against gdm-sim (ardupilot, x20): aborted={out['aborted']}")
    print(f"  peak RSS of the gdm-fly process: {rss:.1f} MB (goal <= 90 MB: {'met' if rss <= 90 else 'MISSED'})")
    print(f"  decision overhead per step (obs + masks + policy + fence): p50 {out['step_overhead_ms_p50']:.3f} ms")
    print(f"  dry run (no flight time): wall per step p50 {np.median(per_step_ms):.3f} ms, "
          f"max {per_step_ms.max():.3f} ms, incl. fsynced log write (goal <= 5 ms: "
          f"{'met' if np.median(per_step_ms) <= 5 else 'MISSED'}); peak RSS {rss_dry:.1f} MB")


if __name__ == "__main__":
    main()
