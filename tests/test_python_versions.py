"""The vehicle runtime installs and flies on the Pythons the package claims (``requires-python``), not
only on the one the suite runs on.  For each interpreter found on this machine, a fresh venv gets
``pip install .`` with no extras (numpy, onnxruntime, pymavlink and, before 3.11, tomli: what a
companion computer installs), then flies a simulated vehicle with ``gdm-fly`` (over UDP, then over a serial pair) and maps the log with
``gdm-map``.  Python 3.10 is Ubuntu 22.04's and JetPack 6's; the runtime once imported the 3.11-only
``tomllib`` there and could not start.  Slow-marked: each venv is a pip install."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim.testing import running_sim
from gdm_edge.config import load_toml

ROOT = Path(__file__).resolve().parents[1]
VERSIONS = ("3.10", "3.12", "3.13")


def interpreter(version: str) -> str | None:
    """``pythonX.Y`` on PATH, or one that pyenv installed but does not put there."""
    pyenv = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv")) / "versions"
    found = [shutil.which(f"python{version}"), *map(str, sorted(pyenv.glob(f"{version}.*/bin/python{version}")))]
    for exe in filter(None, found):
        p = subprocess.run([exe, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"], capture_output=True, text=True)
        if p.returncode == 0 and p.stdout.strip() == version:  # a pyenv shim of a version not selected fails
            return exe
    return None


def test_the_oldest_version_tested_is_the_oldest_claimed():
    claimed = load_toml(ROOT / "pyproject.toml")["project"]["requires-python"]
    assert claimed == f">={VERSIONS[0]}"


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
def test_the_runtime_installs_and_flies_on_python(version, tmp_path):
    if f"{sys.version_info[0]}.{sys.version_info[1]}" == version:
        pytest.skip("the suite itself runs on this Python")
    exe = interpreter(version)
    if exe is None:
        pytest.skip(f"no python{version} on this machine")
    venv = tmp_path / "venv"
    subprocess.run([exe, "-m", "venv", str(venv)], check=True, timeout=300)
    bin_ = venv / "bin"
    p = subprocess.run([str(bin_ / "pip"), "install", "-q", str(ROOT)], capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    p = subprocess.run([str(bin_ / "python"), "-c", "import sys, gdm_edge.fly_cli, gdm_edge.map_cli, firmware_sim.cli; "
                        "assert 'torch' not in sys.modules; print(sys.version_info[:2])"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    model = tmp_path / "model.onnx"  # exported here (torch, the suite's Python); flown there (no torch)
    p = subprocess.run([sys.executable, "-c", "from export.cli import cli; cli()", str(ROOT / "train" / "models" / "fast_all.pt"),
                        "-o", str(model)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=20, seed=1, gas="neutral") as sim:
        p = subprocess.run([str(bin_ / "gdm-fly"), "--connection", sim.url, "--model", str(model), "--log", str(log),
                            "--json"], capture_output=True, text=True, timeout=300)
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["aborted"] is None and res["landed"] and res["samples"] == 78 and res["missing"] == 0
    assert not truth["crashes"]
    (tmp_path / "truth.json").write_text(json.dumps(truth))
    p = subprocess.run([str(bin_ / "gdm-map"), str(log), "--truth", str(tmp_path / "truth.json"), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads(p.stdout)
    assert m["outcome"] == "completed" and m["samples"] == 78 and 0 <= m["mse"] < 10
    if hasattr(os, "openpty"):  # and over a UART, a companion computer's usual link: pymavlink needs pyserial
        with running_sim(autopilot="ardupilot", speedup=20, seed=1, gas="neutral", link="serial") as sim:
            p = subprocess.run([str(bin_ / "gdm-fly"), "--connection", sim.url, "--model", str(model), "--log",
                                str(tmp_path / "serial.jsonl"), "--budget", "3", "--json"], capture_output=True, text=True,
                               timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        assert json.loads(p.stdout.strip().splitlines()[-1])["samples"] == 4
