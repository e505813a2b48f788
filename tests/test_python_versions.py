"""The vehicle runtime installs and flies on the Pythons the package claims (``requires-python``), not
only on the one the suite runs on.  For each interpreter found on this machine, a fresh venv gets
``pip install .`` with no extras (numpy, onnxruntime, pymavlink and, before 3.11, tomli: what a
companion computer installs), then flies a simulated vehicle with ``gdm-fly`` (over UDP, then over a serial pair) and maps the log with
``gdm-map``.  Python 3.10 is Ubuntu 22.04's and JetPack 6's; the runtime once imported the 3.11-only
``tomllib`` there and could not start.  A last venv holds every runtime dependency at the lowest version
``pyproject.toml`` allows.  Slow-marked: each venv is a pip install."""

from __future__ import annotations

import json
import os
import re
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


def source_copy(tmp_path: Path) -> Path:
    """What ``pip install .`` builds from (pyproject, README, the four packages), copied under ``tmp_path``:
    setuptools writes its ``build/`` beside the source, which was the checkout (a stray folder there, and
    stale files a later build could pick up)."""
    import shutil

    dst = tmp_path / "src"
    dst.mkdir()
    for f in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / f, dst / f)
    for pkg in ("gdm_edge", "train", "export", "firmware_sim"):
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def runtime_venv(exe: str, tmp_path: Path, *installs: list[str]) -> Path:
    """A fresh venv of ``exe`` with ``pip install ARGS`` for each ``ARGS`` of ``installs`` in turn; its bin
    folder, once the runtime imports there without torch."""
    venv = tmp_path / "venv"
    subprocess.run([exe, "-m", "venv", str(venv)], check=True, timeout=300)
    bin_ = venv / "bin"
    for args in installs:
        p = subprocess.run([str(bin_ / "pip"), "install", "-q", *args], capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr[-3000:]
    p = subprocess.run([str(bin_ / "python"), "-c", "import sys, gdm_edge.fly_cli, gdm_edge.map_cli, firmware_sim.cli; "
                        "assert 'torch' not in sys.modules; print(sys.version_info[:2])"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    return bin_


def flies_and_maps(bin_: Path, tmp_path: Path) -> None:
    """That venv's gdm-fly flies a gdm-sim mission over UDP (and a short one over a serial pair, where the
    platform has ptys) and its gdm-map maps it against the truth."""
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


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
def test_the_runtime_installs_and_flies_on_python(version, tmp_path):
    if f"{sys.version_info[0]}.{sys.version_info[1]}" == version:
        pytest.skip("the suite itself runs on this Python")
    exe = interpreter(version)
    if exe is None:
        pytest.skip(f"no python{version} on this machine")
    flies_and_maps(runtime_venv(exe, tmp_path, [str(source_copy(tmp_path))]), tmp_path)


def lowest_pins(requirements: list[str], python: str) -> list[str]:
    """``name==X`` for each ``name>=X`` requirement that applies on ``python`` (its ``python_version`` marker)."""
    pins = []
    for req in requirements:
        spec, _, marker = req.partition(";")
        m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*>=\s*([0-9][0-9.]*)\s*", spec)
        assert m, f"a runtime requirement without a lower bound to test: {req!r}"
        if marker.strip():
            mm = re.fullmatch(r"\s*python_version\s*<\s*'([0-9.]+)'\s*", marker)
            assert mm, f"a marker this test cannot read: {req!r}"
            if tuple(map(int, python.split("."))) >= tuple(map(int, mm.group(1).split("."))):
                continue
        pins.append(f"{m.group(1)}=={m.group(2)}")
    return pins


def test_lowest_pins_reads_the_bounds_and_markers():
    reqs = ["numpy>=1.24", "tomli>=1.1; python_version < '3.11'", "pyserial >= 3.4"]
    assert lowest_pins(reqs, "3.10") == ["numpy==1.24", "tomli==1.1", "pyserial==3.4"]
    assert lowest_pins(reqs, "3.11") == ["numpy==1.24", "pyserial==3.4"]
    with pytest.raises(AssertionError, match="without a lower bound"):
        lowest_pins(["numpy"], "3.10")


@pytest.mark.slow
def test_the_runtime_flies_at_the_lowest_versions_it_claims(tmp_path):
    """Each runtime dependency at the lowest version ``pyproject.toml`` allows (numpy 1.24, onnxruntime 1.16,
    pymavlink 2.4.40, ...), on the oldest Python it claims: a lower bound is a promise that those versions work
    (an API used that they lack would fail here first). The package itself goes in with --no-deps."""
    exe = interpreter(VERSIONS[0])
    if exe is None:
        pytest.skip(f"no python{VERSIONS[0]} on this machine")
    pins = lowest_pins(load_toml(ROOT / "pyproject.toml")["project"]["dependencies"], VERSIONS[0])
    bin_ = runtime_venv(exe, tmp_path, pins, ["--no-deps", str(source_copy(tmp_path))])
    p = subprocess.run([str(bin_ / "pip"), "freeze"], capture_output=True, text=True, timeout=120)
    frozen = {ln.split("==")[0].lower().replace("_", "-"): ln for ln in p.stdout.splitlines() if "==" in ln}
    for pin in pins:  # what pip kept is the pin (an 1.24 pin is 1.24.0)
        name, version = pin.split("==")
        assert frozen[name.lower()].split("==")[1].startswith(version), (pin, frozen.get(name.lower()))
    flies_and_maps(bin_, tmp_path)
