"""A short fast.toml run learns: it beats random on unique cells and MSE (slow; CI's slow job)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from train.baselines import RandomPolicy
from train.evaluate import evaluate
from train.qpolicy import TorchQPolicy

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_fast_toml_on_neutral_beats_random(tmp_path):
    out = tmp_path / "fast"
    r = subprocess.run([sys.executable, "-c", "from train.train_cli import cli; cli()", "--config", "fast",
                        "--gas", "neutral", "--episodes", "480", "--seed", "0", "--out", str(out), "--json",
                        "--no-progress"], capture_output=True, text=True, cwd=ROOT, timeout=1800)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 480
    learnt = TorchQPolicy.load(out / "model.pt")
    cfg = learnt.env_config()
    mine = evaluate(learnt, cfg, "neutral", 200, seed=1, progress=False).summary()
    rand = evaluate(RandomPolicy(seed=1), cfg, "neutral", 200, seed=1, progress=False).summary()
    assert mine["unique_cells"]["mean"] > rand["unique_cells"]["mean"] + 10, (mine, rand)
    assert mine["mse"]["mean"] < rand["mse"]["mean"], (mine, rand)
