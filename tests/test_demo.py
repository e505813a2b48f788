"""gdm-demo, the README's main job: the shipped policy exported, flown against gdm-sim, mapped."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np

from gdm_edge.plume import GAS_NAMES
from train.demo import SHIPPED

DEMO = [sys.executable, "-c", "from train.demo import cli; cli()"]


def test_demo_flies_the_shipped_policy_and_maps_the_plume(tmp_path):
    """Started with SIGINT ignored, as `gdm-demo &` in a script is (its sim inherits that): the demo
    once stopped the sim with a SIGINT, which left it running and the truth unwritten there."""
    out = tmp_path / "demo"
    p = subprocess.run([*DEMO, "--out", str(out), "--speedup", "20", "--json"], capture_output=True, text=True, timeout=600,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["export"]["parity"]["argmax_agreement"] == 1.0
    fly, m = res["fly"], res["map"]
    assert fly["aborted"] is None and m["outcome"] == "completed"
    assert m["steps"] == 77 and m["samples"] == 78          # a budget of 77 moves; the start cell and each move sampled
    # a trained policy barely revisits (76.5 unique cells on average over 1000 test episodes)
    assert m["unique_cells"] >= 70
    # the GP map of the flight is far better than the GP's prior (zero everywhere) against the truth
    truth = np.array(json.loads((out / "truth.json").read_text())["field"])
    assert m["mse"] < 0.5 * float(np.mean(truth ** 2))
    for f in ("model.onnx", "flight.jsonl", "map.png"):
        assert (out / f).stat().st_size > 0


def test_demo_default_model_is_the_shipped_all_types_policy():
    import torch

    meta = torch.load(SHIPPED, weights_only=True)["meta"]
    assert sorted(meta["gases"]) == sorted(GAS_NAMES)
    assert meta["obstacle"] is False and meta["grid_size"] == 16 and meta["budget"] == 77


def test_demo_missing_model_is_one_line_exit_2(tmp_path):
    p = subprocess.run([*DEMO, "--out", str(tmp_path), "--model", str(tmp_path / "nope.pt")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "nope.pt" in p.stderr
