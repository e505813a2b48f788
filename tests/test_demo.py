"""gdm-demo, the README's main job: the shipped policy exported, flown against gdm-sim, mapped."""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import pytest

from gdm_edge.plume import GAS_NAMES
from train.demo import SHIPPED

DEMO = [sys.executable, "-c", "from train.demo import cli; cli()"]
ROOT = Path(__file__).resolve().parents[1]


def demo_with(extra: dict[str, list[str]], *args: str, ports: Sequence[int] = ()) -> subprocess.CompletedProcess:
    """gdm-demo in a child process, with ``extra`` flags appended to the command line of the steps it
    names by module (``{"gdm_edge.fly_cli": [...]}``): a fault for the simulator, a flag that makes a
    step fail as it could in the field; with ``ports``, the sim's UDP ports gdm-demo picks are those, in
    turn, then free ones."""
    code = ("import json, sys; import train.demo as d; extra = json.loads(sys.argv.pop(1)); cmd = d._cmd; "
            "d._cmd = lambda m, *a: cmd(m, *a, *extra.get(m, ())); ports = json.loads(sys.argv.pop(1)); "
            "pick = d._free_udp_port; d._free_udp_port = lambda: ports.pop(0) if ports else pick(); d.cli()")
    return subprocess.run([sys.executable, "-c", code, json.dumps(extra), json.dumps(list(ports)), *args],
                          capture_output=True, text=True, timeout=600)


def demo_lines(stderr: str) -> list[str]:
    """gdm-demo's own error lines (its progress lines name a step and its command)."""
    return [ln for ln in stderr.splitlines() if ln.startswith(("gdm-demo: error:", "gdm-demo: failed:"))]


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


@pytest.fixture(scope="module")
def grid8_model(tmp_path_factory):
    """A gdm-edge checkpoint, valid, for an 8 x 8 grid (the demo flies 16 x 16)."""
    import torch

    from gdm_edge.env import EnvConfig
    from train.checkpoint import save_model
    from train.qnet import QNet
    from train.train_config import QNetConfig

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("grid8") / "model.pt"
    save_model(path, QNet(8, QNetConfig()), EnvConfig(grid_size=8), ("neutral",))
    return path


@pytest.mark.parametrize("model, reason", [
    ("junk.pt", "not a torch checkpoint"),
    ("ONNX", "an ONNX model"),
    ("GRID8", "model grid_size mismatch: runtime expects 16, model has 8"),
    ("GRID8DIR", "is a folder, not a checkpoint file"),
])
def test_a_model_the_demo_cannot_fly_is_one_line_exit_2_and_nothing_is_made(tmp_path, tiny_onnx, grid8_model,
                                                                             model, reason):
    """A text file, an .onnx or a folder as --model was gdm-export's refusal: three lines, exit 1, an empty
    --out left behind; a model for another grid was flown (gdm-fly's refusal, after the export)."""
    (tmp_path / "junk.pt").write_text("not a checkpoint\n")
    path = {"ONNX": tiny_onnx, "GRID8": grid8_model, "GRID8DIR": grid8_model.parent}.get(model, tmp_path / model)
    out = tmp_path / "out"
    p = subprocess.run([*DEMO, "--out", str(out), "--model", str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and str(path) in p.stderr and reason in p.stderr, p.stderr
    assert not out.exists()


def test_a_step_s_refused_input_is_the_demo_s_exit_2_in_one_line(tmp_path):
    """A step's usage error (exit 2) was the demo's "failed", exit 1; the steps after it are not run."""
    out = tmp_path / "out"
    p = demo_with({"export.cli": ["--states", "5"]}, "--out", str(out))
    assert p.returncode == 2, p.stderr
    assert "gdm-export: error: invalid --states 5" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert demo_lines(p.stderr) == ["gdm-demo: error: export: gdm-export refused its input (exit 2; its own line "
                                    "above says why)"], p.stderr
    assert not out.exists()  # no sim started (no truth), nothing flown: the --out it made (its run.lock) removed


@pytest.mark.parametrize("held", ["flight.jsonl", "train"])
def test_an_out_holding_a_demo_is_refused_without_overwrite(tmp_path, held):
    """Each step was given --overwrite: a second demo into the same --out replaced the first's files (and its
    training, with --train), silently."""
    out = tmp_path / "out"
    (out / "train").mkdir(parents=True) if held == "train" else out.mkdir()
    kept = ["train/config.toml", "train/model.pt"] if held == "train" else [held]
    for name in kept:
        (out / name).write_text("the first demo's\n")
    train = ["--train", "--episodes", "1"] if held == "train" else []
    p = subprocess.run([*DEMO, "--out", str(out), *train], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    rerun = shlex.join(["gdm-demo", "--out", str(out), *train, "--overwrite"])
    assert p.stderr.strip().splitlines() == [f"gdm-demo: error: {out}: holds a demo's {held}; to replace them, run "
                                             f"`{rerun}`, or pass another --out"], p.stderr
    assert sorted(f.relative_to(out).as_posix() for f in out.rglob("*")) == sorted({held, *kept})
    assert all((out / name).read_text() == "the first demo's\n" for name in kept)


def test_a_rerun_of_the_readme_s_gdm_demo_is_told_the_command_to_type(tmp_path):
    """.ci/run's (and the README's) plain `gdm-demo` run a second time in the same checkout: ./demo/ holds
    the first run's demo. The refusal said "replace them with --overwrite"; it now gives the command, the
    one the README gives for a rerun."""
    (tmp_path / "demo").mkdir()
    for name in ("model.onnx", "truth.json", "flight.jsonl", "map.png"):
        (tmp_path / "demo" / name).write_text("the first demo's\n")
    p = subprocess.run(DEMO, capture_output=True, text=True, timeout=600, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])})
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == ["gdm-demo: error: demo: holds a demo's model.onnx, truth.json, "
                                             "flight.jsonl, map.png; to replace them, run `gdm-demo --overwrite`, "
                                             "or pass another --out"], p.stderr


def test_a_train_folder_that_is_no_training_is_never_removed(tmp_path):
    """--overwrite removed any train/ in --out: `gdm-demo --out . --train --overwrite` at the repository's
    root took the train package's source with it. Only a gdm-train folder (config.toml and a checkpoint)
    is a demo's training."""
    out = tmp_path / "out"
    (out / "train").mkdir(parents=True)
    (out / "train" / "dqn.py").write_text("# source\n")
    p = subprocess.run([*DEMO, "--out", str(out), "--train", "--episodes", "1", "--overwrite"], capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [f"gdm-demo: error: {out / 'train'}: is no gdm-train folder (no "
                                             "config.toml and checkpoint): gdm-demo --train will not replace it; "
                                             "pass another --out"], p.stderr
    assert [f.relative_to(out).as_posix() for f in out.rglob("*")] == ["train", "train/dqn.py"]


@pytest.mark.parametrize("args, flag", [
    (["--model", str(SHIPPED), "--train", "--episodes", "1"], "--model"),   # the trained policy was flown
    (["--episodes", "5"], "--episodes"),                                     # no training to give them to
])
def test_a_flag_the_demo_would_ignore_is_one_line_exit_2(tmp_path, args, flag):
    out = tmp_path / "out"
    p = subprocess.run([*DEMO, "--out", str(out), *args], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and f"invalid {flag} " in p.stderr, p.stderr
    assert not out.exists()


def a_previous_demo_in(out, model):
    """``out`` as a demo left it: a real flight log (gdm-fly's dry run of ``model``); each other file's
    content stands for that demo's."""
    (out / "train").mkdir(parents=True)
    for name in ("model.onnx", "truth.json", "map.png", "train/config.toml"):
        (out / name).write_text("the first demo's\n")
    (out / "train" / "model.pt").write_bytes(SHIPPED.read_bytes())  # its training's model, flown again below
    subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--dry-run", "--model", str(model),
                    "--log", str(out / "flight.jsonl")], check=True, capture_output=True, timeout=120)


def test_a_flight_gdm_fly_refused_is_not_mapped_and_its_exit_2_is_the_demo_s(tmp_path, tiny_onnx):
    """gdm-fly refusing its input (here a --grid-size the model is not for) was "fly: exit 2", then the
    previous demo's flight, which it had kept, mapped against this run's new truth, and exit 0."""
    out = tmp_path / "out"
    a_previous_demo_in(out, tiny_onnx)
    model = out / "train" / "model.pt"  # the previous demo's training: kept by a run without --train (it was
    # removed by --overwrite before the export read it: "gdm-export: ... file not found")
    p = demo_with({"gdm_edge.fly_cli": ["--grid-size", "8"]}, "--out", str(out), "--overwrite", "--speedup", "20",
                  "--model", str(model))
    assert p.returncode == 2, p.stderr
    assert (f"gdm-fly: error: {out / 'model.onnx'}: model grid_size mismatch: runtime expects 8, model has 16"
            in p.stderr), p.stderr
    assert demo_lines(p.stderr) == ["gdm-demo: error: fly: gdm-fly refused its input (exit 2; its own line above says "
                                    "why): no flight to map"], p.stderr
    assert "gdm-demo: map:" not in p.stderr and p.stdout == ""
    # this run's model and truth, and nothing of the previous demo's: no flight to take for this one's
    assert sorted(f.name for f in out.iterdir()) == ["model.onnx", "run.lock", "train", "truth.json"]
    assert model.read_bytes() == SHIPPED.read_bytes()
    assert json.loads((out / "truth.json").read_text())["seed"] == 1
    assert (out / "model.onnx").read_bytes()[:4] != b"the "


def test_an_aborted_mission_is_mapped_and_is_the_demo_s_exit_1(tmp_path, tiny_onnx):
    """gdm-fly's exit 1 with a flight (here the sim's fence, about the first cells, breached: its RTL
    ends the mission) is mapped, replacing the previous demo (--overwrite), and is the demo's exit 1."""
    out = tmp_path / "out"
    a_previous_demo_in(out, tiny_onnx)
    fence = ["--fence-polygon", "4,-4;4,8;-8,8;-8,-4", "--param", "FENCE_ENABLE=1", "--param", "FENCE_TYPE=4",
             "--param", "FENCE_ACTION=1"]
    p = demo_with({"firmware_sim.cli": fence}, "--out", str(out), "--overwrite", "--speedup", "20", "--json")
    assert p.returncode == 1, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    fly, m = res["fly"], res["map"]
    assert fly["aborted"] == "autopilot_failsafe" and m["outcome"] == "aborted", res
    assert 0 < m["samples"] == fly["samples"] < 78 and demo_lines(p.stderr) == []
    assert sorted(f.name for f in out.iterdir()) == ["flight.jsonl", "map.png", "model.onnx", "run.lock", "train",
                                                     "truth.json"]
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = json.loads((out / "flight.jsonl").read_text().splitlines()[0])
    assert header["kind"] == "header" and header["model"] == str((out / "model.onnx").resolve())


def test_a_mission_aborted_before_its_first_sample_is_not_mapped(tmp_path):
    """gdm-fly's exit 1 with no sample (here every arm refused) was mapped: gdm-map's refusal of a log with
    no gas sample, then "map failed"."""
    out = tmp_path / "out"
    p = demo_with({"firmware_sim.cli": ["--refuse-arm", "100"]}, "--out", str(out), "--speedup", "20")
    assert p.returncode == 1, p.stderr
    assert demo_lines(p.stderr) == ["gdm-demo: failed: fly: gdm-fly exited 1: the mission was aborted (arm_refused) "
                                    "before its first gas sample: no flight to map"], p.stderr
    assert "gdm-demo: map:" not in p.stderr and not (out / "map.png").exists()


def test_a_step_past_its_time_is_stopped_with_sigterm_and_named_in_one_line(tmp_path):
    """subprocess.run's timeout raised TimeoutExpired, a traceback, and SIGKILLed the step (gdm-fly
    could not land what it flew). Now the step gets SIGTERM, which each gdm command stops on."""
    from train.demo import StepTimedOut, _run

    flag = tmp_path / "stopped"
    code = ("import signal, sys, time\n"
            f"def bye(*_): open({str(flag)!r}, 'w').write('TERM'); sys.exit(130)\n"
            "signal.signal(signal.SIGTERM, bye)\n"
            "time.sleep(60)\n")
    with pytest.raises(StepTimedOut, match=r"^fly: gdm-fly did not end within 3 s, and was stopped$"):
        _run("fly", [sys.executable, "-c", code], 3)  # time for the child to set its handler
    assert flag.read_text() == "TERM"  # it was asked to stop, and had the time to


def test_a_sim_that_refuses_its_input_is_named_in_one_line_before_gdm_fly_starts(tmp_path):
    """A gdm-sim that exited at once (here a --param it refuses) was seen only as gdm-fly's, after its
    15 s heartbeat wait: "fly: gdm-fly exited 1: no flight to map". Now the sim is named, with its exit
    code and its last line, and gdm-fly is never started."""
    out = tmp_path / "out"
    p = demo_with({"firmware_sim.cli": ["--param", "BAD"]}, "--out", str(out))
    assert p.returncode == 2, p.stderr
    assert demo_lines(p.stderr) == ["gdm-demo: error: sim: gdm-sim exited 2 before gdm-fly started: no flight to map; "
                                    "its stderr ended: gdm-sim: error: invalid param 'BAD': expected NAME=VALUE"], p.stderr
    assert "gdm-fly:" not in p.stderr and "Traceback" not in p.stderr, p.stderr  # gdm-fly never started
    assert sorted(f.name for f in out.iterdir()) == ["model.onnx", "run.lock"]


def held_udp_ports(n: int) -> contextlib.ExitStack:
    """``n`` loopback UDP ports held by sockets of this process (``.ports``) until the block ends."""
    stack = contextlib.ExitStack()
    stack.ports = []
    for _ in range(n):
        s = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
        s.bind(("127.0.0.1", 0))
        stack.ports.append(s.getsockname()[1])
    return stack


def test_a_sim_port_taken_since_it_was_picked_is_picked_again(tmp_path):
    """The port gdm-demo gives the sim taken by another process by the time the sim binds it: gdm-sim's
    refusal (exit 2) was gdm-demo's, although gdm-demo had chosen the port. Now it picks another, and
    gdm-fly is started against the sim there (here to refuse its --grid-size, so as to end quickly)."""
    out = tmp_path / "out"
    with held_udp_ports(1) as held:
        (port,) = held.ports
        p = demo_with({"gdm_edge.fly_cli": ["--grid-size", "8"]}, "--out", str(out), ports=[port])
    assert p.returncode == 2, p.stderr
    assert f"gdm-sim: error: udpin:127.0.0.1:{port} is in use by another process" in p.stderr, p.stderr
    assert f"gdm-demo: sim: UDP port {port} was taken since gdm-demo picked it; trying another" in p.stderr, p.stderr
    assert int(port_of(p.stderr)) != port, p.stderr  # the sim's vehicle on the second port
    assert demo_lines(p.stderr) == ["gdm-demo: error: fly: gdm-fly refused its input (exit 2; its own line above says "
                                    "why): no flight to map"], p.stderr


def test_a_sim_whose_ports_are_all_taken_is_named_in_one_line_before_gdm_fly_starts(tmp_path):
    """Each of the ports gdm-demo picks in turn taken by another process by the time the sim binds it."""
    from train.demo import PORT_TRIES

    out = tmp_path / "out"
    with held_udp_ports(PORT_TRIES) as held:
        p = demo_with({}, "--out", str(out), ports=held.ports)
    assert p.returncode == 2, p.stderr
    (line,) = demo_lines(p.stderr)
    last = held.ports[-1]
    assert line == (f"gdm-demo: error: sim: gdm-sim exited 2 before gdm-fly started (UDP ports "
                    f"{', '.join(map(str, held.ports))} tried, each taken by another process before gdm-sim bound "
                    f"it): no flight to map; its stderr ended: gdm-sim: error: udpin:127.0.0.1:{last} is in use by "
                    f"another process: UDP port {last} is bound already (a gdm-sim or gdm-fly still running?); stop "
                    "it, or pick another port"), p.stderr
    assert sum(ln.startswith("gdm-sim: error: ") for ln in p.stderr.splitlines()) == PORT_TRIES, p.stderr
    assert "gdm-fly:" not in p.stderr and "Traceback" not in p.stderr, p.stderr  # gdm-fly never started
    assert sorted(f.name for f in out.iterdir()) == ["model.onnx", "run.lock"]


def test_a_sim_that_ends_during_the_flight_stops_it_and_nothing_is_mapped(tmp_path):
    """The sim gone mid-flight (here its --max-time of 120 simulated s, a few moves in): gdm-fly flew on
    into a lost link, its partial flight was mapped and the demo said only that gdm-fly aborted. Now
    gdm-fly is stopped and the sim's end is the demo's failure, with nothing mapped."""
    out = tmp_path / "out"
    p = demo_with({"firmware_sim.cli": ["--max-time", "120"]}, "--out", str(out), "--speedup", "20")
    assert p.returncode == 1, p.stderr
    assert demo_lines(p.stderr) == ["gdm-demo: failed: sim: gdm-sim ended on its own (exit 0) while gdm-fly ran "
                                    "(gdm-fly was stopped): no flight to map; its stderr ended: gdm-sim: ardupilot "
                                    f"vehicle on udpin:127.0.0.1:{port_of(p.stderr)} (speedup 20, seed 1)"], p.stderr
    assert "gdm-fly: flight log:" in p.stderr  # it was flying
    assert "gdm-demo: map:" not in p.stderr and not (out / "map.png").exists() and "Traceback" not in p.stderr


def port_of(stderr: str) -> str:
    """The sim's port, from its "vehicle on udpin:127.0.0.1:PORT" line."""
    return stderr.split("vehicle on udpin:127.0.0.1:")[1].split()[0]


HOLD = ("import sys, time; from pathlib import Path; from train.runlock import hold; "
        "cm = hold(Path(sys.argv[1]), 'gdm-train'); cm.__enter__(); print('held', flush=True); time.sleep(600)")


def a_training_in(out):
    """``out`` as a `gdm-demo --train` left it (each file's content stands for that demo's)."""
    (out / "train").mkdir(parents=True)
    for name in ("model.onnx", "truth.json", "flight.jsonl", "map.png", "train/config.toml", "train/model.pt"):
        (out / name).write_text("the first demo's\n")


def snapshot(d):
    return sorted((p.relative_to(d).as_posix(), p.stat().st_mtime_ns, p.stat().st_size) for p in d.rglob("*"))


@pytest.fixture
def training_in_use(tmp_path):
    """``tmp_path/out`` holding a demo whose train/ a running gdm-train holds (its run.lock); the holder
    killed at the end."""
    out = tmp_path / "out"
    a_training_in(out)
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out / "train")], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    yield out, p
    p.kill()
    p.wait()


@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")
@pytest.mark.parametrize("overwrite", [["--overwrite"], []])
def test_a_train_folder_a_training_is_running_on_is_refused_and_nothing_is_touched(training_in_use, overwrite):
    """`gdm-demo --overwrite --train` removed a train/ while a gdm-train (another gdm-demo's) trained in it,
    holding its run.lock; without --overwrite the refusal sent the user to --overwrite."""
    out, holder = training_in_use
    before = snapshot(out)
    p = subprocess.run([*DEMO, "--out", str(out), "--train", "--episodes", "1", *overwrite], capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith(f"gdm-demo: error: {out / 'train'} is in use by gdm-train (pid {holder.pid}) since "), line
    assert line.endswith(f"; wait for it to finish, or stop it with `kill {holder.pid}`"), line
    assert snapshot(out) == before


@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")
def test_a_train_folder_taken_between_the_check_and_its_removal_is_not_removed(training_in_use):
    """The removal holds the run.lock too: a gdm-train started after the refusal's check keeps its folder,
    and nothing else of the demo is removed either (train/ goes first)."""
    from gdm_edge.errors import BusyError
    from train.demo import clear_a_demo_in

    out, holder = training_in_use
    before = snapshot(out)
    with pytest.raises(BusyError, match=rf"is in use by gdm-train \(pid {holder.pid}\)"):
        clear_a_demo_in(out, train=True)
    assert snapshot(out) == before


@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")
def test_a_run_lock_its_dead_holder_left_does_not_refuse_the_overwrite(tmp_path):
    """A run.lock whose gdm-train was killed -9 still names it, but holds nothing: --overwrite goes on and
    removes the old training (here the new gdm-train is then given a flag it refuses, to stop there)."""
    out = tmp_path / "out"
    a_training_in(out)
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out / "train")], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    p.kill()
    p.wait()
    assert json.loads((out / "train" / "run.lock").read_text())["pid"] == p.pid  # its record left
    r = demo_with({"train.train_cli": ["--no-such-flag"]}, "--out", str(out), "--train", "--episodes", "1",
                  "--overwrite")
    assert r.returncode == 2, r.stderr
    assert demo_lines(r.stderr) == ["gdm-demo: error: train: gdm-train refused its input (exit 2; its own line "
                                    "above says why)"], r.stderr
    assert sorted(f.name for f in out.iterdir()) == ["run.lock"]  # the previous demo removed, its train/ with it


def children_of(pid: int) -> set[int]:
    """The live processes whose parent is ``pid`` (Linux's /proc)."""
    return {int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit() and _live(_stat(int(d.name)), pid)}


def _stat(pid: int) -> list[str]:
    """/proc/PID/stat's fields after the command's name (its state, its parent ...); [] once it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return []


def _live(stat: list[str], parent: int | None = None) -> bool:
    """The process of ``stat`` is there (a zombie has ended), and a child of ``parent`` where one is given."""
    return stat[:1] not in ([], ["Z"], ["X"]) and (parent is None or stat[1] == str(parent))


def alive(pid: int) -> bool:
    return _live(_stat(pid))


class Demo:
    """gdm-demo started in a session of its own (as a shell starts a foreground job in a group of its own),
    so that a signal can be sent to its whole group as a terminal's Ctrl-C is; its stdout and stderr in
    files, the processes it started recorded as they are seen, and each of those killed at the end."""

    def __init__(self, tmp_path, *args: str):
        self.err_path, self.out_path = tmp_path / "demo.err", tmp_path / "demo.out"
        with open(self.err_path, "w") as err, open(self.out_path, "w") as out:
            self.proc = subprocess.Popen([*DEMO, *args], stdout=out, stderr=err, text=True, start_new_session=True)
        self.seen: set[int] = set()

    @property
    def stderr(self) -> str:
        return self.err_path.read_text()

    def wait_for(self, ready, what: str, timeout: float = 300) -> None:
        """Until ``ready()``, noting the processes gdm-demo started; fails if gdm-demo ends first or after ``timeout``."""
        deadline = time.monotonic() + timeout
        while not ready():
            self.seen |= children_of(self.proc.pid)
            assert self.proc.poll() is None, f"gdm-demo ended (exit {self.proc.returncode}) before {what}: {self.stderr}"
            assert time.monotonic() < deadline, f"no {what} within {timeout} s: {self.stderr}"
            time.sleep(0.05)
        self.seen |= children_of(self.proc.pid)

    def signal(self, how: str, signum: int) -> None:
        """``signum`` to gdm-demo alone (``pid``), or to its process group (``group``: a terminal's Ctrl-C)."""
        os.killpg(self.proc.pid, signum) if how == "group" else os.kill(self.proc.pid, signum)

    def end(self, timeout: float = 300) -> int:
        return self.proc.wait(timeout=timeout)

    def left(self) -> list[int]:
        """Those of the processes gdm-demo started that are still there."""
        return sorted(p for p in self.seen if alive(p))

    def close(self) -> None:
        for pid in [self.proc.pid, *self.seen]:
            if alive(pid):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
        self.proc.wait(timeout=60)


@pytest.fixture
def demo(tmp_path):
    """``demo(*args)``: a Demo; every process it started killed at the end."""
    started: list[Demo] = []

    def start(*args: str) -> Demo:
        started.append(Demo(tmp_path, *args))
        return started[-1]

    yield start
    for d in started:
        d.close()


def footer(log: Path) -> dict:
    last = json.loads(log.read_text().splitlines()[-1])
    assert last["kind"] == "footer", last
    return last


needs_signals = pytest.mark.skipif(sys.platform == "win32", reason="process groups and SIGTERM/SIGHUP: POSIX")


@needs_signals
# 12 s each: the terminal's Ctrl-C and a SIGTERM stay in the default run; a SIGINT or SIGHUP to the pid
# (the same forwarding path) run with -m slow
@pytest.mark.parametrize("how, signum", [("group", signal.SIGINT),
                                         pytest.param("pid", signal.SIGINT, marks=pytest.mark.slow),
                                         ("pid", signal.SIGTERM),
                                         pytest.param("pid", signal.SIGHUP, marks=pytest.mark.slow)])
def test_a_stop_mid_flight_lands_the_vehicle_before_the_sim_stops_and_the_flight_is_mapped(tmp_path, demo, how,
                                                                                           signum):
    """A terminal's Ctrl-C (to the whole group) reached gdm-sim too, which stopped at once: gdm-fly's landing
    had no ACK ("no autopilot heartbeat", landed false). A SIGINT to gdm-demo alone was not passed on:
    gdm-fly flew its 77 moves, then exit 130 and no map. A SIGTERM or SIGHUP killed gdm-demo, and gdm-sim
    and gdm-fly flew on. Now gdm-demo alone gets the signal; it passes one stop on to gdm-fly, which lands
    against a sim still running, then stops the sim (the truth written), maps the flight, exit 130."""
    out = tmp_path / "out"
    d = demo("--out", str(out), "--speedup", "20", "--json")
    d.wait_for(lambda: "gdm-fly: move 10 of 77" in d.stderr, "gdm-fly's 10th move")
    d.signal(how, signum)
    assert d.end() == 130, d.stderr[-3000:]
    err = d.stderr
    assert "gdm-sim: interrupted" not in err, err  # it had none of the terminal's signal
    name = "" if signum == signal.SIGINT else f" by {signal.Signals(signum).name}"
    assert err.count("ending the mission") == 1 and f"gdm-fly: interrupted{name}: ending the mission" in err, err
    assert "interrupted again" not in err, err  # one stop, not two: gdm-fly waited for its landing
    end = footer(out / "flight.jsonl")
    assert end["aborted"] == "interrupted" and end["landed"] is True, end
    assert end["detail"] == (None if signum == signal.SIGINT else signal.Signals(signum).name), end
    assert 10 <= end["steps"] < 77, end
    assert json.loads((out / "truth.json").read_text())["seed"] == 1  # the sim stopped cleanly, after the landing
    res = json.loads(d.out_path.read_text().strip().splitlines()[-1])  # mapped, as an aborted flight is
    assert res["fly"]["aborted"] == "interrupted" and res["map"]["samples"] == end["samples"], res
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert err.strip().splitlines()[-1] == "gdm-demo: interrupted", err
    assert len(d.seen) >= 2 and d.left() == [], d.seen  # gdm-sim and gdm-fly (and the export) ended with it


@needs_signals
@pytest.mark.parametrize("how, signum", [pytest.param("group", signal.SIGINT, marks=pytest.mark.slow),
                                         ("pid", signal.SIGTERM)])
def test_a_stop_during_the_export_stops_it_and_nothing_after_it_starts(tmp_path, demo, how, signum):
    """A SIGTERM killed gdm-demo alone: its gdm-export ran on (then nothing). Now the export is stopped with
    it, no sim is started and gdm-demo exits 130 in one line."""
    out = tmp_path / "out"
    d = demo("--out", str(out))
    d.wait_for(lambda: d.seen, "gdm-export's process")
    d.signal(how, signum)
    assert d.end() == 130, d.stderr[-3000:]
    err = d.stderr
    assert [ln for ln in err.splitlines() if ln.startswith("gdm-demo:")][-1] == "gdm-demo: interrupted", err
    assert "gdm-sim" not in err and "gdm-fly" not in err, err
    assert d.left() == [], d.seen
    # no model.onnx, no truth (a gdm-export a SIGTERM ends mid-export, as a `kill` of it alone does, leaves
    # its staging folder: it has no handler of SIGTERM); the --out gdm-demo made is removed where left empty
    left = [f.name for f in out.iterdir()] if out.exists() else []
    assert [n for n in left if not n.startswith(".model.onnx.")] in ([], ["run.lock"]), left


@needs_signals
def test_a_stop_during_the_training_checkpoints_it_and_nothing_after_it_starts(tmp_path, demo):
    """``--train``: a SIGTERM killed gdm-demo alone, and its gdm-train trained on. Now gdm-train gets the stop:
    it finishes the episodes in flight and checkpoints (its `--resume` goes on), and gdm-demo exits 130."""
    out = tmp_path / "out"
    d = demo("--out", str(out), "--train", "--episodes", "100000")
    d.wait_for(lambda: (out / "train" / "metrics.csv").is_file(), "gdm-train's first episodes")
    d.signal("pid", signal.SIGTERM)
    assert d.end() == 130, d.stderr[-3000:]
    err = d.stderr
    assert "gdm-train: stopping after the " in err and "continue with: gdm-train --out" in err, err
    assert (out / "train" / "checkpoint.pt").is_file()
    assert "gdm-demo: export:" not in err and not (out / "model.onnx").exists(), err
    assert err.strip().splitlines()[-1] == "gdm-demo: interrupted", err
    assert d.left() == [], d.seen


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def flying(demo, out: Path) -> tuple[Demo, int, int]:
    """A gdm-demo into ``out`` at gdm-fly's 10th move, and the pids of its gdm-sim and its gdm-fly."""
    d = demo("--out", str(out), "--speedup", "20")
    d.wait_for(lambda: "gdm-fly: move 10 of 77" in d.stderr, "gdm-fly's 10th move")
    steps = {pid: cmdline(pid) for pid in d.left()}
    sim = [pid for pid, cmd in steps.items() if "firmware_sim.cli" in cmd]
    fly = [pid for pid, cmd in steps.items() if "gdm_edge.fly_cli" in cmd]
    assert len(sim) == len(fly) == 1, steps
    return d, sim[0], fly[0]


def until_gone(pids, what: str) -> None:
    """Until none of ``pids`` is there; a hang guard, not a speed bound (gdm-fly waits 3 s for a lost link)."""
    deadline = time.monotonic() + 120
    while [p for p in pids if alive(p)] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in pids if alive(p)], (what, {p: cmdline(p) for p in pids if alive(p)})


@pytest.mark.slow  # 15-30 s: a flight under way
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the steps' watchdog is Linux's PR_SET_PDEATHSIG")
def test_a_demo_killed_mid_flight_takes_its_sim_and_flight_with_it(tmp_path, demo):
    """A SIGKILL of gdm-demo runs none of its handlers, and its steps, each in a session of its own, ran on
    forever: gdm-sim listening on its port, gdm-fly flying. Now each gets one SIGTERM as gdm-demo dies:
    gdm-fly ends the mission (its landing's ACK lost with the sim), gdm-sim writes its truth, the port is free."""
    out = tmp_path / "out"
    d, _, _ = flying(demo, out)
    port = int(port_of(d.stderr))
    d.signal("pid", signal.SIGKILL)
    assert d.end() == -signal.SIGKILL
    until_gone(d.seen, "gdm-demo's steps")
    err = d.stderr
    # one stop, not one for each of gdm-demo's threads (a second is gdm-fly's "stop waiting for the landing")
    assert err.count("ending the mission") == 1 and "gdm-fly: interrupted by SIGTERM: ending the mission" in err, err
    assert "interrupted again" not in err, err
    # gdm-demo read the steps' piped stdout: their last --json write went into a pipe with no reader, a
    # BrokenPipeError traceback on the terminal; a step whose parent is gone writes to /dev/null
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    end = footer(out / "flight.jsonl")
    assert end["aborted"] == "interrupted" and 10 <= end["steps"] < 77, end
    assert json.loads((out / "truth.json").read_text())["seed"] == 1  # the sim stopped cleanly
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # nothing holds the sim's port


@pytest.mark.slow  # 25-40 s: a flight under way, two gdm-demo more
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the steps' watchdog is Linux's PR_SET_PDEATHSIG")
def test_the_steps_of_a_demo_killed_mid_flight_hold_its_out_until_the_last_has_ended(tmp_path, demo):
    """gdm-demo's run.lock died with it: while its steps wound down after its kill -9 (gdm-fly landing, gdm-sim
    writing its truth), a second gdm-demo --overwrite was let in, and removed the files they were writing. Now
    each step shares the lock: here gdm-fly and gdm-sim are held stopped (SIGSTOP) through the kill, so that
    they are still there when the second comes; it is refused, saying that the first has ended and what it
    started is finishing, until the last of them has ended; then it is let in (and refused by its export,
    given a flag it refuses, so as to end there)."""
    from train.runlock import holder

    out = tmp_path / "out"
    d, sim, fly = flying(demo, out)
    for pid in (fly, sim):  # gdm-fly first: it never sees its sim stop
        os.kill(pid, signal.SIGSTOP)
    d.signal("pid", signal.SIGKILL)
    assert d.end() == -signal.SIGKILL
    before = snapshot(out)
    second = ({"export.cli": ["--states", "5"]}, "--out", str(out), "--overwrite")
    p = demo_with(*second)
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith(f"gdm-demo: error: {out} is in use by gdm-demo (pid {d.proc.pid}, ended; the processes "
                           "it started still finishing) since "), p.stderr
    assert line.endswith("; wait for them to finish") and p.stderr.strip() == line, p.stderr
    assert snapshot(out) == before
    os.kill(fly, signal.SIGCONT)  # its parent-death signal, pending, comes now: it ends the mission
    until_gone([fly], "gdm-fly")
    assert footer(out / "flight.jsonl")["aborted"] == "interrupted"  # its log, finished
    assert holder(out)["pid"] == d.proc.pid  # the sim holds it still
    os.kill(sim, signal.SIGCONT)
    until_gone([sim], "gdm-sim")
    assert json.loads((out / "truth.json").read_text())["seed"] == 1  # its truth, written
    assert holder(out) is None and d.left() == []
    p = demo_with(*second)
    assert p.returncode == 2, p.stderr
    assert demo_lines(p.stderr) == ["gdm-demo: error: export: gdm-export refused its input (exit 2; its own line "
                                    "above says why)"], p.stderr
    assert sorted(f.name for f in out.iterdir()) == ["run.lock"]  # the first demo's outputs removed (--overwrite)


@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")
def test_the_run_lock_a_step_is_given_goes_to_no_program_the_step_runs(tmp_path):
    """Each step is given the --out's run.lock (pass_fds), inheritable in it: a program it ran without closing
    its descriptors (os.system's shell, a tool a library starts) would hold the lock on after the step. The
    step's command keeps it to itself (its first lines, _cmd), open: it shares the lock."""
    from train.demo import Stops, _cmd
    from train.runlock import LOCK, hold

    (tmp_path / "probe.py").write_text(
        "import os, subprocess, sys\n"
        "def cli():\n"
        "    fd = int(sys.argv[1])\n"
        "    r = subprocess.run([sys.executable, '-c', f'import os; os.fstat({fd})'], close_fds=False,\n"
        "                       stderr=subprocess.DEVNULL)\n"
        "    print(os.fstat(fd).st_ino, r.returncode)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with hold(tmp_path / "out", "gdm-demo") as fd:
        step = Stops((fd,)).start(_cmd("probe", str(fd)), stdout=subprocess.PIPE, text=True, env=env)
        said = step.communicate(timeout=60)[0].split()
    assert step.returncode == 0 and said[0] == str((tmp_path / "out" / LOCK).stat().st_ino), said  # the step has it
    assert said[1] != "0", said  # the program it ran has not


@pytest.fixture
def demo_running_in(tmp_path):
    """``tmp_path/out`` holding a demo, its run.lock held as a running gdm-demo holds it; the holder killed
    at the end."""
    out = tmp_path / "out"
    a_training_in(out)
    code = HOLD.replace("'gdm-train'", "'gdm-demo'")
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    yield out, p
    p.kill()
    p.wait()


@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")
@pytest.mark.parametrize("args", [[], ["--overwrite"], ["--train", "--episodes", "1", "--overwrite"]])
def test_a_demo_on_an_out_another_demo_runs_in_is_refused_and_nothing_is_touched(demo_running_in, args):
    """Two gdm-demo on one --out wrote the same files, each over the other's; with --overwrite the second
    removed the first's outputs under it; without, its refusal sent the user to --overwrite. Now the
    second is refused while the first holds the --out's run.lock, naming it."""
    out, holder = demo_running_in
    before = snapshot(out)
    p = subprocess.run([*DEMO, "--out", str(out), *args], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith(f"gdm-demo: error: {out} is in use by gdm-demo (pid {holder.pid}) since "), line
    assert line.endswith(f"; wait for it to finish, or stop it with `kill {holder.pid}`"), line
    assert snapshot(out) == before


@pytest.mark.slow  # 20-40 s: a whole demo
@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")
def test_a_demo_holds_its_out_to_the_end_and_a_second_one_takes_nothing_of_it(tmp_path, demo):
    """The lock is gdm-demo's own, held from before the first step to the last: a second gdm-demo
    --overwrite during the flight is refused naming the first, which maps its flight, then lets go."""
    from train.runlock import holder

    out = tmp_path / "out"
    d = demo("--out", str(out), "--speedup", "20", "--json")
    d.wait_for(lambda: "gdm-fly: move 10 of 77" in d.stderr, "gdm-fly's 10th move")
    assert holder(out)["pid"] == d.proc.pid and holder(out)["command"] == "gdm-demo"
    p = subprocess.run([*DEMO, "--out", str(out), "--overwrite"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith(f"gdm-demo: error: {out} is in use by gdm-demo (pid {d.proc.pid}) since "), line
    assert d.end() == 0, d.stderr[-3000:]
    res = json.loads(d.out_path.read_text().strip().splitlines()[-1])
    assert res["map"]["samples"] == footer(out / "flight.jsonl")["samples"] == 78, res
    assert holder(out) is None
