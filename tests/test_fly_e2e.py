"""gdm-fly end to end against gdm-sim over real UDP on loopback (issue 6)."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from firmware_sim.ardupilot import ArduPilotCopter
from firmware_sim.faults import Faults
from firmware_sim.px4 import PX4
from conftest import export_proven
from firmware_sim.testing import running_sim
from gdm_edge.env import EnvConfig
from gdm_edge.flightlog import load, read_records
from train.qnet import QNet
from train.train_config import QNetConfig

SPEEDUP = 20
FLY = "import sys; from gdm_edge.cli import run; from gdm_edge.fly_cli import main; rc = run(main, sys.argv[1:], 'gdm-fly'); " \
      "assert 'torch' not in sys.modules, 'torch imported'; sys.exit(rc)"


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    d = tmp_path_factory.mktemp("fly")
    torch.manual_seed(1)
    net = QNet(16, QNetConfig(conv1_channels=8, conv2_channels=8, hidden=(32,), padding=0))
    for cfg, name in ((EnvConfig(), "model.onnx"), (EnvConfig(obstacle=True), "model_obstacle.onnx")):
        export_proven(net, cfg, d / name)
    return d


def fly(url, model_path, log, *extra, timeout=240):
    args = ["--connection", url, "--model", str(model_path), "--log", str(log), "--json", *extra]
    return subprocess.run([sys.executable, "-c", FLY, *args], capture_output=True, text=True, timeout=timeout)


def _default_sighup() -> None:
    signal.signal(signal.SIGHUP, signal.SIG_DFL)  # as from a terminal, even if the tests run under nohup


def fly_bg(url, model_path, log, *extra):
    args = ["--connection", url, "--model", str(model_path), "--log", str(log), "--json", *extra]
    return subprocess.Popen([sys.executable, "-c", FLY, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sighup)


def wait_steps(log, n, proc, timeout=120):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if log.exists() and sum('"kind": "step"' in ln for ln in log.read_text().splitlines()) >= n:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def check_flight(truth, steps, obstacle_cells=()):
    field = np.array(truth["field"])
    for s in steps:
        i, j = s["cell"]
        assert s["concentration"] is not None
        assert s["concentration"] == pytest.approx(field[i, j], abs=0.02 + 0.02 * field[i, j]), s
        assert (i, j) not in obstacle_cells
    assert not truth["crashes"] and not truth["fence_breaches"]
    last = truth["trajectory"][-1]
    assert last["armed"] is False


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_full_mission_completes_and_matches_truth(model, tmp_path, autopilot):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=5, gas="very_unstable") as sim:
        p = fly(sim.url, model / "model.onnx", log)
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["aborted"] is None and out["landed"] and out["steps"] == 77
    header, steps, footer = load(log)
    assert len(steps) == 78 and [s["step"] for s in steps] == list(range(78))  # start sample + 77 moves
    assert footer["outcome"] == "completed" and footer["landed"]
    check_flight(truth, steps)
    for a, b in zip(steps, steps[1:]):  # 4-connected moves
        assert abs(a["cell"][0] - b["cell"][0]) + abs(a["cell"][1] - b["cell"][1]) == 1


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="the serial pair is two ptys (POSIX)")
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_mission_over_a_serial_link(model, tmp_path, autopilot):
    """A companion computer's usual link to its flight controller is a UART, not UDP: gdm-fly on one end of a
    serial pair at 921600 baud (pyserial, termios, pymavlink's mavserial: a byte stream), the sim on the other
    (its serial link). A short mission: PX4's offboard stream and every command's ACK cross the stream."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=5, gas="very_unstable", link="serial") as sim:
        assert sim.url.startswith("/dev/") and sim.url.endswith(",921600")
        url = sim.url
        if autopilot == "px4":  # by the name udev gives a USB adapter, with ':'s, which pymavlink's
            # mavlink_connection took for a UDP address: a traceback, "UDP ports must be specified as host:port"
            by_path = tmp_path / "pci-0000:00:14.0-usb-0:1.3:1.0-port0"
            by_path.symlink_to(sim.url.partition(",")[0])
            url = f"{by_path},921600"
        p = fly(url, model / "model.onnx", log, "--budget", "12")
        truth = sim.truth()
        counters = sim.counters()
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["aborted"] is None and out["landed"] and out["steps"] == 12 and out["missing"] == 0
    header, steps, footer = load(log)
    assert header["vehicle"]["connection"] == url and len(steps) == 13 and footer["outcome"] == "completed"
    check_flight(truth, steps)
    assert counters["chunks_in"] > 0 and "datagrams_in" not in counters  # a stream link, read as one
    assert counters.get("serial_bytes_dropped", 0) == 0 and counters.get("socket_errors", 0) == 0


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="the serial pair is two ptys (POSIX)")
def test_an_unplugged_serial_link_is_link_lost_and_the_json_stays_one_object(model, tmp_path):
    """The UART pulled out mid-flight (a loose connector, a USB-serial adapter reset): reads and writes fail
    with EIO. gdm-fly stops commanding at the heartbeat timeout (link_lost: the autopilot's own failsafe has
    the vehicle) and closes the log; --json's stdout stays one object (pymavlink's serial write printed
    "Device ... is dead" there)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, gas="neutral", link="serial") as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        try:
            assert wait_steps(log, 5, proc), proc.stderr.read() if proc.poll() is not None else "no steps"
            sim.unplug()
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 1, err[-2000:]
    res = json.loads(out)
    assert res["aborted"] == "link_lost" and not res["landed"] and 5 <= res["samples"] < 78
    _, steps, footer = load(log)
    assert footer["aborted"] == "link_lost" and len(steps) == res["samples"]
    assert "Traceback" not in err and "link lost" in err


def test_a_serial_device_is_a_path_under_dev_or_a_link_to_a_character_device(tmp_path):
    """socat's `pty,link=/tmp/ttyV0` (a usual HIL set-up) names a serial device outside /dev: a link to a
    character device is one; a regular file, or a typo such as a URL without its scheme, is not."""
    from gdm_edge.errors import ConfigError
    from gdm_edge.mavlink_link import parse_connection

    assert parse_connection("/dev/ttyAMA0,921600") == ("/dev/ttyAMA0", 921600)
    assert parse_connection("udpout:127.0.0.1:14550") == ("udpout:127.0.0.1:14550", None)
    (tmp_path / "ttyV0").symlink_to("/dev/null")  # a character device
    assert parse_connection(f"{tmp_path / 'ttyV0'},115200") == (str(tmp_path / "ttyV0"), 115200)
    (tmp_path / "notes.txt").write_text("x")
    for bad in (f"{tmp_path / 'notes.txt'},57600", f"{tmp_path / 'missing'},57600", "127.0.0.1:14550",
                "/dev/ttyAMA0,99999999999999"):  # the last was pyserial's OverflowError, a traceback
        with pytest.raises(ConfigError, match="DEVICE,BAUD"):
            parse_connection(bad)
    assert parse_connection("udpin::14550") == ("udpin::14550", None)  # every interface, as pymavlink binds it
    with pytest.raises(ConfigError, match="a host to send to"):
        parse_connection("udpout::14550")


def test_a_serial_link_without_pyserial_is_one_line(monkeypatch):
    """pymavlink imports pyserial only when a serial link opens: a runtime installed with --no-deps (or before
    pyserial was a dependency) failed there with a ModuleNotFoundError traceback."""
    from gdm_edge.errors import ConfigError
    from gdm_edge.mavlink_link import MavLink

    monkeypatch.setitem(sys.modules, "serial", None)  # import serial: ImportError
    with pytest.raises(ConfigError, match=r"a serial one needs pyserial \(pip install pyserial"):
        MavLink("/dev/ttyS0,921600")


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_target_system_flies_that_vehicle_and_waits_for_no_other(model, tmp_path, autopilot):
    """A vehicle of system id 7: `--target-system 8` ignores it (named once) and stops at the heartbeat wait,
    with no log left; `--target-system 7` flies it, and the log's header names it."""
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=3, gas="neutral", system_id=7) as sim:
        p = fly(sim.url, model / "model.onnx", tmp_path / "none.jsonl", "--budget", "3", "--target-system", "8",
                "--heartbeat-wait", "3")
        assert p.returncode == 1 and "no autopilot heartbeat" in p.stderr, p.stderr[-2000:]
        assert p.stderr.count("another autopilot, system 7") == 1 and not (tmp_path / "none.jsonl").exists()
        log = tmp_path / "flight.jsonl"
        p = fly(sim.url, model / "model.onnx", log, "--budget", "3", "--target-system", "7")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    header, steps, footer = load(log)
    assert header["vehicle"]["target"] == [7, 1] and footer["outcome"] == "completed" and len(steps) == 4
    check_flight(truth, steps)


def test_two_vehicles_on_one_link_and_no_target_system_exit_2_before_any_command(model, tmp_path):
    """Two autopilots heartbeat on the link (systems 1 and 2): gdm-fly names both, sends no command and leaves
    no log; which one it would fly depends on whose heartbeat came first."""
    from test_link_target import Vehicles

    v = Vehicles(connect=False)
    log = tmp_path / "f.jsonl"
    try:
        p = subprocess.Popen([sys.executable, "-c", FLY, "--connection", f"udpout:127.0.0.1:{v.port}", "--model",
                              str(model / "model.onnx"), "--log", str(log), "--budget", "3"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        v.start()
        _, err = p.communicate(timeout=60)
        sent = []
        while (m := v.ap.recv_match(blocking=False)) is not None:
            sent.append(m.get_type())
    finally:
        v.close()
    assert p.returncode == 2, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert "--target-system" in last and "systems 1, 2" in last and "Traceback" not in err
    assert not log.exists() and "COMMAND_LONG" not in sent


@pytest.mark.parametrize("autopilot, offset", [("ardupilot", -3.0), ("px4", -3.0), ("ardupilot", 6.0)])
def test_altitude_is_above_the_take_off_ground_not_the_local_origin(model, tmp_path, autopilot, offset):
    """The local frame's origin is not on the ground (the estimator set it elsewhere): LOCAL_POSITION_NED
    reads z = offset on the ground.  Every cell is flown 5 m above the ground.  (Before, the cells were
    at down = -5 in the local frame: 2 m above the ground at offset -3, and at +6 the first cell lay
    1 m underground and the mission ended setpoint_unreachable.)"""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1, estimate_offset_down_m=offset) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "4")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 5 and footer["outcome"] == "completed" and footer["landed"]
    for s in steps:  # the estimate's frame, as logged: 5 m above the ground at z = offset
        assert s["ned"][2] == pytest.approx(offset - 5.0, abs=0.4), s
    # the truth's frame (ground at down 0): the height above the ground at every recorded sample
    traj = truth["trajectory"]
    for s in steps:
        pt = min(traj, key=lambda q: abs(q["t"] - s["t_vehicle_s"]))
        assert -pt["down"] == pytest.approx(5.0, abs=0.5), (s, pt)
    check_flight(truth, steps)


def _fly_where_two_simulated_vehicles_send(model, log, *extra, timeout=240):
    """gdm-fly listening on a free port that two gdm-sim vehicles (systems 1 and 2, PX4 and ArduPilot) send to,
    each from its own socket, as several SITL instances behind one router do: its exit code and stderr, and
    the messages each vehicle received and its truth. System 2, the one ``--target-system 2`` flies, is the
    ArduPilot: its GUIDED needs no setpoint stream, where PX4's OFFBOARD, at 20 times real time, failed safe
    on a 50-ms stall of gdm-fly on a loaded machine (seen with six of these tests at once)."""
    from train.demo import _free_udp_port

    port = _free_udp_port()
    p = subprocess.Popen([sys.executable, "-c", FLY, "--connection", f"udpin:127.0.0.1:{port}", "--model",
                          str(model / "model.onnx"), "--log", str(log), "--budget", "3", *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with running_sim(autopilot="px4", speedup=SPEEDUP, seed=1, link="udpout", client_port=port) as a, \
            running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, link="udpout", client_port=port, system_id=2) as b:
        try:
            _, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            raise
        received = [a.counters().get("messages", 0), b.counters().get("messages", 0)]
        return p.returncode, err, received, [a.truth(), b.truth()]


def test_two_simulated_vehicles_sending_to_one_port_exit_2_before_any_command(model, tmp_path):
    """Two gdm-sim vehicles send to the one port gdm-fly listens on: gdm-fly names both and commands neither."""
    log = tmp_path / "f.jsonl"
    returncode, err, received, truths = _fly_where_two_simulated_vehicles_send(model, log, timeout=60)
    assert returncode == 2, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert "--target-system" in last and "systems 1, 2" in last and "Traceback" not in err
    assert not log.exists()
    # gdm-fly's own 1 Hz HEARTBEATs over its ~1.5 s listen, and nothing else: no stream request, no
    # TIMESYNC, no arm, mode or take-off (each of those would come with retries)
    assert sum(received) <= 4, received
    assert all(_commanded_after(t, -1.0) == [] for t in truths)


def test_target_system_on_a_port_two_simulated_vehicles_send_to_commands_that_one_alone(model, tmp_path):
    """The same two vehicles, each from its own socket, and `--target-system 2`: gdm-fly flies system 2 and none
    of its commands or setpoints reaches system 1. pymavlink's udpin sent every frame to each address that had
    sent to it, so system 1 got the whole flight's too; the link now sends to its vehicle's address alone."""
    log = tmp_path / "f.jsonl"
    returncode, err, _, truths = _fly_where_two_simulated_vehicles_send(model, log, "--target-system", "2")
    assert returncode == 0, err[-2000:]
    header, steps, footer = load(log)
    assert header["vehicle"]["target"] == [2, 1] and footer["outcome"] == "completed"
    check_flight(truths[1], steps)
    heard = truths[0]["counters"]
    assert not any(heard.get(f"rx.{t}") for t in ("COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED", "TIMESYNC")), heard
    assert _commanded_after(truths[0], -1.0) == []


@pytest.mark.parametrize("scheme", ["udpin", "udp"])
def test_a_listening_port_another_process_holds_is_exit_2_naming_it(model, tmp_path, scheme):
    """gdm-fly listening on a UDP port that another process's socket holds with SO_REUSEADDR (a
    gdm-fly still running, MAVProxy): pymavlink's own SO_REUSEADDR let it bind beside it, and each of
    the vehicle's datagrams went to one of the two, both commanding it. Now it is refused before
    connecting, one line naming the port, and no log is left."""
    from pymavlink import mavutil

    holder = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=250)
    port = holder.port.getsockname()[1]
    url, log = f"{scheme}:127.0.0.1:{port}", tmp_path / "f.jsonl"
    try:
        p = fly(url, model / "model.onnx", log, "--heartbeat-wait", "1", timeout=60)
    finally:
        holder.close()
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.strip().splitlines()[-1] == (f"gdm-fly: error: {url} is in use by another process: UDP port {port} "
                                                 "is bound already (a gdm-sim or gdm-fly still running?); stop it, or "
                                                 "pick another port"), p.stderr
    assert not log.exists() and p.stdout == ""


def test_obstacle_never_entered_ardupilot(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, gas="neutral", obstacle=True) as sim:
        p = fly(sim.url, model / "model_obstacle.onnx", log, "--obstacle", "--budget", "40")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, _ = load(log)
    check_flight(truth, steps, {tuple(c) for c in truth["obstacle_cells"]})


def test_mission_completes_under_loss_and_latency(model, tmp_path):
    """20 % loss each way and 0.2 s of real delay each way, as over a telemetry radio (fault times
    are simulated seconds: at speedup 10, 2 s of them; before, 0.2 of them, 20 ms of wall time)."""
    log = tmp_path / "flight.jsonl"
    faults = Faults(loss_in=0.2, loss_out=0.2, latency_s=0.2 * 10)
    with running_sim(autopilot="ardupilot", speedup=10, seed=7, gas="neutral", faults=faults) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "20", timeout=400)
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    header, steps, footer = load(log)
    assert len(steps) == 21 and footer["outcome"] == "completed"
    check_flight(truth, steps)


@pytest.mark.parametrize("command", ["arm", "takeoff", "mode"])
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_every_ack_lost_but_command_acted_still_flies(model, tmp_path, autopilot, command):
    """Every ACK of the arm (the take-off, the mode changes) is lost, though the first copy acted: the
    HEARTBEAT's armed flag (the climb, the HEARTBEAT's mode) shows it, and gdm-fly goes on at once
    instead of calling it refused or sending more copies. (A CI run lost four arm ACKs in a row at
    20 % loss each way; the old code aborted there with arm_refused.) Nor is a take-off retried once
    the climb shows: ArduPilot refuses a NAV_TAKEOFF in the air."""
    from pymavlink.dialects.v20 import common as M

    cmd = {"arm": M.MAV_CMD_COMPONENT_ARM_DISARM, "takeoff": M.MAV_CMD_NAV_TAKEOFF,
           "mode": M.MAV_CMD_DO_SET_MODE}[command]
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=3, faults=Faults(drop_acks=4, drop_acks_command=cmd)) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "5")
        truth = sim.truth()
    sent = [c for c in truth["commands"] if c.get("command") == cmd]
    assert sent and sent[0]["result"] == M.MAV_RESULT_ACCEPTED  # the first copy acted ...
    assert truth["counters"]["acks_dropped"] == len(sent) <= 4  # ... and no ACK of any copy came back
    assert all(c["result"] == M.MAV_RESULT_ACCEPTED for c in sent)  # no copy met a vehicle already climbing
    assert len({tuple(c["params"]) for c in sent}) == len(sent)  # one copy of each: telemetry ended the wait
    assert p.returncode == 0, p.stderr[-2000:]
    assert re.search(rf"{command}[ A-Z]*: no COMMAND_ACK \(try \d of 4\), but telemetry shows it acted", p.stderr)
    _, steps, footer = load(log)
    assert len(steps) == 6 and footer["outcome"] == "completed"


def test_link_blackout_stops_commanding_and_exits_nonzero(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        assert wait_steps(log, 5, proc)
        t = sim.state()["t"]
        sim.set_faults(blackout=(t, t + 1e6))
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "link_lost" and json.loads(out)["aborted"] == "link_lost"


def test_pilot_mode_change_yields_at_once(model, tmp_path):
    from pymavlink import mavutil

    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        assert wait_steps(log, 5, proc)
        gcs = mavutil.mavlink_connection(sim.url, source_system=255, source_component=190, dialect="ardupilotmega")
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # a ground station
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 5, 0, 0, 0, 0, 0)  # DO_SET_MODE LOITER, as a pilot would
        out, err = proc.communicate(timeout=120)
        time.sleep(0.5)
        truth = sim.truth()
        gcs.close()
    assert proc.returncode == 1, err[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "pilot_takeover"
    # no setpoint accepted after the pilot's mode change: the vehicle stays in LOITER
    assert truth["trajectory"][-1]["mode"] in ("LOITER", 5)


def _gcs(sim):
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection(sim.url, source_system=255, source_component=190, dialect="ardupilotmega")
    gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # a ground station
    return gcs


def _commanded_after(truth, t):
    """What the vehicle was told after ``t``: mode changes by command, arms and disarms."""
    return [e for e in truth["events"] if e["t"] > t and (
        (e["kind"] == "mode" and "command" in str(e.get("reason"))) or e["kind"] in ("arm", "takeoff"))]


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_disarm_in_flight_stops_commanding_and_is_not_called_a_landing(model, tmp_path, autopilot):
    """A ground station force-disarms the vehicle mid-mission (an emergency stop); the mode stays
    GUIDED / OFFBOARD.  gdm-fly stops at once: no LAND, no more setpoints, footer `disarmed`, not
    landed.  (Before, it streamed setpoints for the arrival timeout and its retry, then sent LAND and
    wrote `setpoint_unreachable`, `landed: true`.)"""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        assert wait_steps(log, 3, proc)
        gcs = _gcs(sim)
        gcs.mav.command_long_send(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)  # ARM_DISARM: disarm, forced
        t_kill = sim.state()["t"]
        out, err = proc.communicate(timeout=120)
        t_exit = sim.state()["t"]
        truth = sim.truth()
        gcs.close()
    assert proc.returncode == 1, err[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "disarmed" and footer["landed"] is False, footer
    assert "disarmed in flight" in footer["detail"]
    assert _commanded_after(truth, t_kill) == []
    # when gdm-fly stopped, in vehicle seconds (its footer's): within the guard's tick, not after the
    # arrival timeouts. Not the process's exit, whose teardown a loaded machine stretches (a full run
    # under load took 10.6 vehicle s to exit, at speedup 20)
    assert footer["t_vehicle_s"] - t_kill < 10.0 and footer["t_vehicle_s"] <= t_exit


def test_px4_pilot_mode_change_during_the_climb_is_a_takeover(model, tmp_path):
    """The pilot switches PX4 to POSCTL while it climbs in AUTO.TAKEOFF.  gdm-fly yields: it neither
    switches to OFFBOARD at the top of the climb nor lands the vehicle after waiting for an altitude
    the pilot now holds.  (Before, PX4's climb was not guarded: both happened.)"""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="px4", speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        end = time.monotonic() + 60
        while time.monotonic() < end and not (sim.state()["mode"] == "AUTO.TAKEOFF" and sim.state()["down"] < -1.5):
            time.sleep(0.02)
        gcs = _gcs(sim)
        gcs.mav.command_long_send(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)  # DO_SET_MODE POSCTL, as a pilot would
        t_switch = sim.state()["t"]
        out, err = proc.communicate(timeout=120)
        truth = sim.truth()
        gcs.close()
    assert proc.returncode == 1, err[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "pilot_takeover" and steps == [], footer
    later = _commanded_after(truth, t_switch + 0.01)
    assert [e["mode"] for e in later if e["kind"] == "mode"] == ["POSCTL"][:len(later)], later
    assert truth["trajectory"][-1]["mode"] == "POSCTL"


@pytest.mark.parametrize("autopilot, end, params, window", [
    # the whole descent from 5 m at LAND_SPEED 0.3 m/s: about 17 s, with a 6 s window
    ("ardupilot", "land", (("LAND_SPEED", 30.0), ("LAND_ALT_LOW", 10000.0)), "6"),
    # PX4's default RTL_RETURN_ALT 60 m: an 18 s climb, then home and 55 m down, over 60 s in all
    ("px4", "rtl", (), "30"),
])
def test_a_long_landing_that_makes_progress_is_waited_for(model, tmp_path, autopilot, end, params, window):
    """`--land-timeout` bounds the time the landing goes without coming lower or (RTL) closer to home,
    not the whole landing: a slow descent, or PX4's RTL by its default 60 m return altitude, takes
    longer than the window and is waited for to the disarm (before: "not landed", exit 1)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1, params=params) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "2", "--end", end, "--land-timeout", window)
        state, truth = sim.state(), sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 3 and footer["aborted"] is None and footer["landed"] is True, footer
    assert not state["armed"]
    disarm = next(e["t"] for e in truth["events"] if e["kind"] == "disarm")
    land_cmd = next(e["t"] for e in truth["events"] if e["kind"] == "mode" and e["mode"] in ("LAND", "RTL", "AUTO.RTL"))
    assert disarm - land_cmd > 2 * float(window)  # longer than the window, several times over


def test_px4_is_held_in_offboard_while_a_lost_land_command_is_retried(model, tmp_path):
    """The first two LAND commands are lost on the way in (no effect, no ACK): while gdm-fly waits
    for their ACKs and retries, over COM_OF_LOSS_T (1 s) in all, the setpoint stream holds PX4 where
    it is in OFFBOARD, so its offboard-loss failsafe never fires, and the third LAND lands it
    (before 2026-12-19 the stream stopped first; tests/test_vehicle.py has it on a scripted link)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="px4", speedup=SPEEDUP, seed=2,
                     faults=Faults(lose_commands=2, lose_commands_command=21)) as sim:  # MAV_CMD_NAV_LAND
        p = fly(sim.url, model / "model.onnx", log, "--budget", "2")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 3 and footer["aborted"] is None and footer["landed"] is True, footer
    assert truth["counters"]["commands_lost"] == 2
    assert truth["failsafes"] == []
    modes = [e["mode"] for e in truth["events"] if e["kind"] == "mode"]
    assert modes[-2:] == ["OFFBOARD", "AUTO.LAND"], modes
    lands = [c for c in truth["commands"] if c.get("command") == 21]
    assert len(lands) == 1 and lands[0]["result"] == 0  # the one that arrived was accepted


def test_a_slow_climb_to_altitude_is_waited_for(model, tmp_path):
    """A climb to 20 m at WPNAV_SPEED_UP 0.25 m/s takes 80 s, over the 60 s take-off timeout, which bounds
    the time without climbing, not the climb (before: "altitude not reached within 60 s", and a landing)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, params=(("WPNAV_SPEED_UP", 25.0),)) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "1", "--altitude", "20")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 2 and footer["aborted"] is None and footer["landed"] is True, footer
    assert max(-s["ned"][2] for s in steps) == pytest.approx(20.0, abs=0.6)
    arm = next(e["t"] for e in truth["events"] if e["kind"] == "arm")
    first_step = min(s["t_vehicle_s"] for s in steps)
    assert first_step - arm > 70.0


def test_a_landing_not_confirmed_within_the_land_timeout_exits_1(model, tmp_path):
    """`--end rtl` with RTL_ALT 80 m: the vehicle is still climbing for home when the land timeout
    runs out.  gdm-fly says so and exits 1 (before: exit 0, "completed", the vehicle in the air)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, params=(("RTL_ALT", 8000.0),)) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "2", "--end", "rtl", "--land-timeout", "8")
        state = sim.state()
    assert p.returncode == 1, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 3 and footer["aborted"] == "not_landed" and footer["landed"] is False, footer
    assert "--land-timeout" in footer["detail"] and "watch the vehicle" in p.stderr
    assert state["armed"] and state["mode"] == "RTL"


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_samples_are_taken_with_the_nose_along_the_grid(model, tmp_path, autopilot):
    """`--heading 180`: the vehicle boots facing north.  Every sample, the first one included, is
    taken once the nose points along the grid's UP axis, so the range sensors look where the mask
    assumes.  (Before, step 0 was recorded mid-turn: 36 degrees off on ArduPilot, 85 on PX4, whose
    pre-OFFBOARD hold also commanded north.)"""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1, heading_deg=180.0) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "3", "--heading", "180")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, _ = load(log)
    traj = truth["trajectory"]
    for s in steps:
        pt = min(traj, key=lambda q: abs(q["t"] - s["t_vehicle_s"]))
        assert abs((pt["yaw_deg"] - 180.0 + 180.0) % 360.0 - 180.0) < 12.0, (s["step"], pt["yaw_deg"])


def test_a_long_slow_move_is_waited_for_not_called_unreachable(model, tmp_path):
    """10 m cells at WPNAV_SPEED 0.2 m/s: each move takes about 50 s, more than the 20 s arrival timeout
    and its one retry together.  The timeout bounds the time without closing in, so every cell is
    reached with no retry (before: "not reached; retrying once", then `setpoint_unreachable`)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, cell_size_m=10.0,
                     params=(("WPNAV_SPEED", 20.0),)) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "2", "--cell-size", "10")
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 3 and footer["aborted"] is None and footer["landed"] is True, footer
    assert "retrying" not in p.stderr
    gaps = [b["t_vehicle_s"] - a["t_vehicle_s"] for a, b in zip(steps, steps[1:]) if b["cell"] != a["cell"]]
    assert gaps and min(gaps) > 40.0, gaps  # each move outlasted the timeout and its retry


def test_unreachable_setpoint_retries_once_then_holds_and_aborts(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, gps_noise_m=3.0) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--arrival-timeout", "5")
        truth = sim.truth()
    assert p.returncode == 1
    _, steps, footer = load(log)
    assert footer["aborted"] == "setpoint_unreachable" and footer["landed"]
    assert "not reached; retrying once" in p.stderr
    assert not truth["crashes"]


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_arm_refusal_is_a_clear_error_before_takeoff(model, tmp_path, autopilot):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1, faults=Faults(refuse_arm=100)) as sim:
        p = fly(sim.url, model / "model.onnx", log)
        truth = sim.truth()
    assert p.returncode == 1
    _, steps, footer = load(log)
    assert footer["aborted"] == "arm_refused" and not steps and footer["flown"] is False and footer["landed"] is True
    assert "arm refused by the autopilot" in p.stderr
    # the autopilot's reason, from its STATUSTEXT: on the console, in the footer and as a log event;
    # PX4's is 60 characters, sent as two chunks, and must arrive whole
    reason = {"ardupilot": ArduPilotCopter, "px4": PX4}[autopilot].FAULT_ARM_TEXT
    assert (len(reason) > 50) == (autopilot == "px4")
    assert f"({reason})" in footer["detail"], footer["detail"]
    assert f"autopilot critical: {reason}\n" in p.stderr
    said = [r for r in read_records(log) if r.get("event") == "autopilot_text"]
    assert {"severity": "critical", "text": reason}.items() <= said[-1].items(), said
    assert all(not pt["armed"] for pt in truth["trajectory"])


def test_an_arm_accepted_but_never_seen_armed_is_disarmed_not_forced(model, tmp_path, monkeypatch):
    """The autopilot accepts the arm and arms, but no HEARTBEAT that comes says so (the sim's made never to,
    as a lossy link could lose exactly those): after 5 s gdm-fly ends arm_refused, "flown": true. It
    sent nothing more (v.armed was false: nothing to land), and the vehicle sat armed on the ground,
    props spinning (DISARM_DELAY 0: no auto-disarm). Now it sends a disarm, not forced (refused in the
    air), which disarms it; the footer and stderr say so."""
    from pymavlink.dialects.v20 import common as M

    base_mode = ArduPilotCopter.base_mode
    monkeypatch.setattr(ArduPilotCopter, "base_mode", lambda ap: base_mode(ap) & ~M.MAV_MODE_FLAG_SAFETY_ARMED)
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, params=(("DISARM_DELAY", 0),)) as sim:
        p = fly(sim.url, model / "model.onnx", log)
        state, truth = sim.state(), sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "arm_refused" and not steps and footer["flown"] is True, footer
    assert footer["detail"].endswith("; a disarm (not forced) was sent and accepted"), footer["detail"]
    assert "the arm was accepted but never seen in a HEARTBEAT: a disarm (not forced) was sent and accepted" in p.stderr
    arms = [c["params"][:2] for c in truth["commands"] if c["command"] == M.MAV_CMD_COMPONENT_ARM_DISARM]
    assert arms == [[1.0, 0.0], [0.0, 0.0]], arms  # armed, then disarmed, not forced (21196 would force it)
    assert [(e["kind"], e.get("reason")) for e in truth["events"] if e["kind"] in ("arm", "disarm")] == [
        ("arm", None), ("disarm", "command")]
    assert not state["armed"] and not any(e["kind"] == "takeoff" for e in truth["events"])


def test_nan_gas_is_retried_then_recorded_missing(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    # NaN from the start: the check before arming would refuse it (a sensor that never gives a number);
    # --gas-wait 0 flies it, to show the in-flight rule
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, faults=Faults(gas_nan=(0.0, math.inf))) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "5", "--gas-wait", "0")
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["samples"] == 0 and out["missing"] == 6
    _, steps, footer = load(log)
    assert all(s["concentration"] is None for s in steps)
    assert "retrying" in p.stderr


def test_sigkill_mid_mission_leaves_a_readable_log(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        assert wait_steps(log, 6, proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    header, steps, footer = load(log)
    assert header is not None and footer is None and len(steps) >= 6
    assert [s["step"] for s in steps] == list(range(len(steps)))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_ctrl_c_sigterm_and_sighup_land_the_vehicle(model, tmp_path, sig):
    """Ctrl-C, a service manager's SIGTERM and a dropped ssh session's SIGHUP all end the mission
    the same way: land, disarm, close the log with the reason."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        assert wait_steps(log, 3, proc)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
        truth = sim.truth()
    assert proc.returncode == 1, stderr[-2000:]
    out = json.loads(stdout)
    assert out["aborted"] == "interrupted" and out["landed"] is True and 2 <= out["steps"] < 77
    _, steps, footer = load(log)
    assert footer["aborted"] == "interrupted" and footer["landed"] is True
    assert footer["detail"] == (None if sig == signal.SIGINT else signal.Signals(sig).name)
    assert len(steps) == out["steps"] + 1
    assert truth["trajectory"][-1]["armed"] is False and not truth["crashes"]
    assert "Traceback" not in stderr


def test_interrupt_during_the_climb_lands_the_vehicle(model, tmp_path):
    """Armed and climbing when Ctrl-C comes: landed, not left to finish the take-off and hover."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=2, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        try:
            assert sim.wait_until(lambda st: st["armed"] and st["down"] < -0.5, 60), "never climbed"
            assert sim.state()["down"] > -4.0  # still below the 5 m flight altitude
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
        truth = sim.truth()
    assert proc.returncode == 1, stderr[-2000:]
    out = json.loads(stdout)
    assert out["aborted"] == "interrupted" and out["landed"] is True and out["samples"] == 0
    assert truth["trajectory"][-1]["armed"] is False and not truth["crashes"]
    assert max(-pt["down"] for pt in truth["trajectory"]) < 4.5  # it never reached the flight altitude


def test_offboard_refused_at_altitude_lands_the_vehicle(model, tmp_path):
    """PX4 took off, then refused OFFBOARD: gdm-fly took it up, so gdm-fly brings it down. The fault from the
    climb on: the switch to Hold before arming comes first."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="px4", speedup=SPEEDUP, seed=1) as sim:
        proc = fly_bg(sim.url, model / "model.onnx", log)
        try:
            assert sim.wait_until(lambda st: st["mode"] == "AUTO.TAKEOFF", 60), "never took off"
            sim.set_faults(ignore_mode_changes=3)  # OFFBOARD's three tries, a second of setpoints after the climb
            out, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
        truth = sim.truth()
    assert proc.returncode == 1, err[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "mode_refused" and footer["landed"] is True and not steps
    assert "during take-off" in err and "OFFBOARD" in err
    assert max(-pt["down"] for pt in truth["trajectory"]) > 4.0  # it was at altitude
    assert truth["trajectory"][-1]["armed"] is False and not truth["crashes"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--connection", "bogus://x"], "--connection"),
        (["--connection", "udpout:127.0.0.1:99999"], "port"),
        (["--start-cell", "16,3"], "start_cell"),
        (["--cell-size", "0"], "cell_size_m"),
        (["--cell-size", "-2"], "cell_size_m"),
        (["--grid-size", "12"], "grid_size"),
        (["--battery-reserve", "100"], "--battery-reserve"),
        (["--battery-reserve", "nan"], "--battery-reserve"),
        (["--target-system", "0"], "--target-system"),
        (["--target-system", "256"], "--target-system"),
        (["--source-system", "0"], "--source-system"),
        # a NaN dwell took no reading at all (every sample missing); a NaN or negative fence margin
        # was found at the first setpoint, after take-off (FenceViolation: land, traceback)
        (["--dwell", "nan"], "--dwell"),
        (["--dwell", "0"], "--dwell"),
        (["--fence-margin", "nan"], "--fence-margin"),
        (["--fence-margin", "-1"], "--fence-margin"),
        (["--link-timeout", "0"], "--link-timeout"),
        (["--heartbeat-wait", "nan"], "--heartbeat-wait"),
        (["--arrival-tolerance", "0"], "--arrival-tolerance"),
        (["--arrival-tolerance", "nan"], "--arrival-tolerance"),
        (["--arrival-tolerance", "1.0"], "--arrival-tolerance"),  # half of the 2 m cell: the neighbour's ground
        # MAVLink's float32: 1e300 passed "finite and > 0" and raised OverflowError in the take-off
        # command (--altitude) or the first setpoint, airborne (--origin): a traceback, not landed
        (["--altitude", "1e300"], "--altitude"),
        (["--altitude", "1001"], "--altitude"),
        (["--altitude", "nan"], "--altitude"),
        (["--origin", "1e300,0"], "--origin"),
        (["--origin", "0,-100001"], "--origin"),
        (["--origin", "0,nan"], "--origin"),
        (["--origin", "3"], "--origin"),
        # links that cannot be opened: a serial device not there (the usual wrong /dev/tty...), a TCP
        # autopilot refusing (CLOSED: a loopback port just given back); both were tracebacks
        (["--connection", "/dev/gdm-edge-no-such-tty,57600"], "a link this machine can open (could not open port"),
        (["--connection", "tcp:127.0.0.1:CLOSED"], "a link this machine can open (Connection refused)"),
    ],
)
def test_bad_input_exits_2_before_any_command(model, tmp_path, args, needle):
    base = {"--connection": "udpout:127.0.0.1:9", "--model": str(model / "model.onnx"), "--log": str(tmp_path / "f.jsonl")}
    for i in range(0, len(args), 2):
        base[args[i]] = args[i + 1]
    if base["--connection"].endswith(":CLOSED"):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            closed = s.getsockname()[1]
        base["--connection"] = base["--connection"].replace("CLOSED", str(closed))
    argv = [x for kv in base.items() for x in kv]
    p = subprocess.run([sys.executable, "-c", FLY, *argv, "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert p.stdout == ""  # --json's stdout: nothing (pymavlink's retry lines go to stderr)
    assert not (tmp_path / "f.jsonl").exists() and "flight log:" not in p.stderr  # nothing started, no log named


def test_signed_link_flies_and_unsigned_cannot_command(model, tmp_path):
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, signing_key="field-team-7") as sim:
        p = fly(sim.url, model / "model.onnx", tmp_path / "signed.jsonl", "--budget", "4", "--signing-key", "field-team-7")
        assert p.returncode == 0, p.stderr[-2000:]
        q = fly(sim.url, model / "model.onnx", tmp_path / "unsigned.jsonl", "--budget", "4")
        counters = sim.counters()
    assert q.returncode == 1  # its commands are ignored: nothing it asks for is acknowledged
    _, _, footer = load(tmp_path / "unsigned.jsonl")
    assert footer["aborted"] == "no_telemetry", footer
    # and it says why: at the first heartbeat, and in the error and the footer
    hint = "the autopilot signs its MAVLink 2 frames and this link does not"
    assert f"gdm-fly: {hint}" in q.stderr and hint in footer["detail"] and "--signing-key" in footer["detail"]
    # it stops at the first phase that nobody answers (the stream requests), not after every retry of mode and arm
    assert "no COMMAND_ACK to any of the 5 SET_MESSAGE_INTERVAL requests" in footer["detail"], footer
    assert hint not in p.stderr  # the signed flight is not warned
    assert any("signature" in k and v > 0 for k, v in counters.items()), counters


@pytest.mark.slow  # 15 s; the never-flown log's replacement is held in the default run by tests/test_flightlog.py
def test_the_retry_with_the_key_after_an_unsigned_abort_flies_onto_the_same_log(model, tmp_path):
    """gdm-fly without the --signing-key of a signing autopilot ends no_telemetry before arming; its
    log (0 steps, footer "landed": false) refused the same command with the key: "exists (a flight
    log of 0 steps ...) ... or --overwrite". Now that footer says nothing was armed ("flown": false,
    "landed": true), and the retry replaces the log."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, signing_key="field-team-7") as sim:
        q = fly(sim.url, model / "model.onnx", log, "--budget", "2")
        assert q.returncode == 1, q.stderr[-2000:]
        _, steps, footer = load(log)
        assert footer["aborted"] == "no_telemetry" and not steps, footer
        assert footer["flown"] is False and footer["landed"] is True, footer
        p = fly(sim.url, model / "model.onnx", log, "--budget", "2", "--signing-key", "field-team-7")
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert len(steps) == 3 and footer["outcome"] == "completed" and footer["flown"] is True, footer


def test_no_position_stream_is_no_telemetry_before_anything_is_armed(model, tmp_path):
    """A vehicle whose position estimate never comes up sends no LOCAL_POSITION_NED: gdm-fly waits
    10 s for it after the stream requests, then stops before the mode change and the arm."""
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, estimate_ready_s=1e9) as sim:
        p = fly(sim.url, model / "model.onnx", tmp_path / "f.jsonl", "--budget", "4")
        truth = sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    _, steps, footer = load(tmp_path / "f.jsonl")
    assert footer["aborted"] == "no_telemetry" and "no LOCAL_POSITION_NED received" in footer["detail"], footer
    assert footer["flown"] is False and footer["landed"] is True, footer  # it never left the ground
    assert not steps and not any(e["kind"] in ("arm", "mode") for e in truth["events"]), truth["events"]


def test_serial_gas_source_line_protocol(model, tmp_path):
    import threading

    master, slave = os.openpty()
    dev = os.ttyname(slave)
    stop = threading.Event()

    def sensor():
        k = 0
        while not stop.is_set():
            line = [b"GAS,2.5\n", b"TEMP,20.1\n", b"GAS,nan\n", b"GAS,3.5\r\n", b"garbage\n"][k % 5]
            os.write(master, line)
            k += 1
            time.sleep(0.002)  # ~200 finite GAS lines per wall second: a dwell sees several even on a busy machine

    th = threading.Thread(target=sensor, daemon=True)
    th.start()
    try:
        # speedup 10: the 1 s dwell (vehicle clock) lasts 0.1 s of wall time, 0.05 s at the default 20
        with running_sim(autopilot="ardupilot", speedup=10, seed=1) as sim:
            p = fly(sim.url, model / "model.onnx", tmp_path / "f.jsonl", "--budget", "3", "--gas-source", f"serial:{dev},115200")
    finally:
        stop.set()
        th.join()
        os.close(master)
        os.close(slave)
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, _ = load(tmp_path / "f.jsonl")
    assert len(steps) == 4
    for s in steps:  # finite GAS lines alternate 2.5 / 3.5; TEMP lines ignored, nan and garbage rejected
        assert 2.5 <= s["concentration"] <= 3.5 and s["readings"] >= 2


def test_range_sensor_masks_an_unknown_obstacle(model, tmp_path):
    """No --obstacle flag: gdm-fly does not know the block; only DISTANCE_SENSOR one cell ahead keeps it out."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, gas="neutral", obstacle=True) as sim:
        # start just left of the block (rows 6-8, cols 7-8), where this policy prefers RIGHT; cell (0, 0) at home
        p = fly(sim.url, model / "model.onnx", log, "--origin", "0,0", "--start-cell", "7,6", "--budget", "30")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, _ = load(log)
    blocked = {tuple(c) for c in truth["obstacle_cells"]}
    assert blocked and not truth["crashes"]
    assert all(tuple(s["cell"]) not in blocked for s in steps)
    # the mask mattered: replaying the log, at some step the policy's choice without the range
    # sensor (grid bounds only) was the move into the block
    from gdm_edge.grid import Grid
    from gdm_edge.observation import encode_observation
    from gdm_edge.policy import Policy

    pol, grid = Policy.load(model / "model.onnx"), Grid(16)
    visited, sensed = np.zeros((16, 16), bool), np.zeros((16, 16))
    wanted_block = 0
    for s, nxt in zip(steps, steps[1:]):
        cell = tuple(s["cell"])
        visited[cell], sensed[cell] = True, s["concentration"]
        a = pol.act(encode_observation(16, cell, visited, sensed, pol.conc_scale), grid.valid_actions(cell))
        wanted_block += grid.target(cell, a) in blocked
    assert wanted_block > 0


def test_forged_far_future_frame_does_not_lock_the_autopilot_out():
    """gdm-fly's signed link checks a frame's signature before recording its timestamp
    (plain pymavlink records it first: one forged frame then blocks every genuine one)."""
    import socket

    from pymavlink import mavutil

    from firmware_sim.mav import ENC, SIGNING_EPOCH_UNIX_S, LinkCodec
    from gdm_edge.mavlink_link import MavLink
    from gdm_edge.signing import signing_key

    now = int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)
    autopilot = LinkCodec(1, 1, key=signing_key("field-team-7"), initial_timestamp=now)
    forged = LinkCodec(1, 1, key=signing_key("guess"), initial_timestamp=now + 10**10)
    hb = ENC.heartbeat_encode(2, 3, 0, 0, 0)

    def heartbeats(mav, frame: bytes) -> int:
        return sum(m.get_type() == "HEARTBEAT" for m in (mav.parse_buffer(frame) or []))

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:  # somewhere for udpout to point
        sink.bind(("127.0.0.1", 0))
        url = f"udpout:127.0.0.1:{sink.getsockname()[1]}"
        link = MavLink(url, signing="field-team-7")
        plain = mavutil.mavlink_connection(url, dialect="ardupilotmega")
        plain.setup_signing(signing_key("field-team-7"), sign_outgoing=True)
        try:
            for mav in (link.conn.mav, plain.mav):
                assert heartbeats(mav, autopilot.encode(hb)) == 1
                assert heartbeats(mav, forged.encode(hb)) == 0
            frame = autopilot.encode(hb)
            assert heartbeats(link.conn.mav, frame) == 1  # still hears the autopilot
            assert heartbeats(plain.mav, frame) == 0  # the flaw the fix removes
        finally:
            link.close()
            plain.close()


@pytest.mark.parametrize("autopilot", ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)])  # 27 s each
def test_slow_link_is_waited_for_not_retried(model, tmp_path, autopilot):
    """A 0.7 s one-way delay (a round trip of 1.4 s, beyond the fixed 0.5 s / 1 s ACK timeouts) and
    no loss: gdm-fly measures the round trip (TIMESYNC) before its first command, waits long
    enough for every ACK, and so sends each command once (a retried NAV_TAKEOFF is refused)."""
    speedup = 10
    log = tmp_path / "flight.jsonl"
    faults = Faults(latency_s=0.7 * speedup)  # simulated seconds: 0.7 s of wall time
    with running_sim(autopilot=autopilot, speedup=speedup, seed=4, faults=faults) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "3", timeout=300)
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    header, steps, footer = load(log)
    assert len(steps) == 4 and footer["outcome"] == "completed"
    assert 1200 <= header["vehicle"]["rtt_ms"] <= 3000
    sent = [(c["command"], tuple(c["params"])) for c in truth["commands"] if c["type"] in ("COMMAND_LONG", "COMMAND_INT")]
    assert sent and len(sent) == len(set(sent)), sent  # every command (with its parameters) arrived once


def test_round_trip_estimate_is_rfc6298():
    from gdm_edge.mavlink_link import ACK_TIMEOUT_CAP_S, RoundTrip

    rt = RoundTrip()
    assert rt.timeout(1.0) == 1.0  # nothing measured: the fixed timeout
    rt.add(1.0)  # first sample: srtt = R, rttvar = R / 2
    assert (rt.srtt, rt.rttvar) == (1.0, 0.5) and rt.timeout(0.5) == 3.0
    rt.add(2.0)  # rttvar = 3/4 * 0.5 + 1/4 * |1 - 2|, srtt = 7/8 * 1 + 1/8 * 2
    assert rt.rttvar == pytest.approx(0.625) and rt.srtt == pytest.approx(1.125)
    assert rt.timeout(0.5) == pytest.approx(1.125 + 4 * 0.625)
    assert rt.timeout(4.0) == 4.0  # never below the fixed timeout
    fast = RoundTrip()
    for _ in range(50):
        fast.add(0.002)
    assert fast.timeout(1.0) == 1.0  # a quick link keeps the fixed timeouts
    rt.add(30.0)
    assert rt.timeout(1.0) == ACK_TIMEOUT_CAP_S and rt.timeout(30.0) == 30.0  # capped, but not below the base


def test_vehicle_is_not_armed_after_it_lands():
    """MavVehicle.armed (what the mission lands on) is True from take-off until finish() sees the
    disarm, and False after: a landed vehicle is not landed again."""
    from gdm_edge.mavlink_link import MavLink
    from gdm_edge.vehicle import FlightConfig, MavVehicle

    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=5) as sim:
        link = MavLink(sim.url).start()
        try:
            link.wait_heartbeat(10.0)
            v = MavVehicle(link, FlightConfig())
            assert not v.armed
            v.prepare()
            assert v.armed and link.state.armed
            assert v.finish()
            assert not link.state.armed and not v.armed
        finally:
            link.close()


def test_battery_below_the_reserve_in_flight_lands_the_vehicle(model, tmp_path):
    """A 600 mAh battery at the sim's 15 A hover: the charge crosses the 25 % reserve mid-mission,
    with the autopilot's own battery failsafe off (BATT_FS_LOW_ACT 0, ArduPilot's default): gdm-fly
    ends the mission and lands, every step logging the charge it flew on."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, params=(("BATT_CAPACITY", 600),)) as sim:
        p = fly(sim.url, model / "model.onnx", log)
        truth = sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "battery_low" and footer["landed"] is True, footer
    assert "below the 25 % reserve" in footer["detail"]
    assert 5 < len(steps) < 78  # it flew, and stopped short of the budget
    charge = [s["battery_pct"] for s in steps]
    assert all(c >= 25 for c in charge[:-1]) and charge == sorted(charge, reverse=True), charge
    assert truth["trajectory"][-1]["armed"] is False and not truth["crashes"]


def test_battery_below_the_reserve_refuses_the_take_off(model, tmp_path):
    """A 1 mAh battery is flat before gdm-fly connects: no arm command is sent."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, params=(("BATT_CAPACITY", 1),)) as sim:
        time.sleep(1.0)  # 20 s of the sim's clock at 0.5 A idle: 2.8 mAh
        p = fly(sim.url, model / "model.onnx", log)
        truth = sim.truth()
    assert p.returncode == 1
    _, steps, footer = load(log)
    assert footer["aborted"] == "battery_low" and not steps and "battery at 0 %" in footer["detail"]
    assert "before take-off" in p.stderr
    sent = {c.get("command") for c in truth["commands"]}
    assert 511 in sent and 400 not in sent  # streams requested (SET_MESSAGE_INTERVAL), never armed (ARM_DISARM)
    assert all(not pt["armed"] for pt in truth["trajectory"])


@pytest.mark.parametrize("autopilot,params", [
    ("ardupilot", (("BATT_CAPACITY", 600), ("BATT_LOW_MAH", 300), ("BATT_FS_LOW_ACT", 1))),  # LAND at 50 %
    ("px4", (("BAT1_CAPACITY", 600), ("BAT_CRIT_THR", 0.5), ("COM_LOW_BAT_ACT", 2))),
])
def test_autopilot_battery_failsafe_is_named_not_taken_for_a_pilot(model, tmp_path, autopilot, params):
    """The autopilot's own battery failsafe acts first (gdm-fly's reserve off): its switch to LAND
    comes with HEARTBEAT system_status CRITICAL, so the footer says autopilot_failsafe, not
    pilot_takeover (test_pilot_mode_change_yields_at_once is the same mode change without a failsafe)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=2, params=params) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--battery-reserve", "0")
        time.sleep(0.5)
        truth = sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert footer["aborted"] == "autopilot_failsafe" and footer["landed"] is False, footer
    assert "Failsafe: battery" in footer["detail"], footer["detail"]
    said = [r["text"] for r in read_records(log) if r.get("event") == "autopilot_text" and r["severity"] == "critical"]
    assert any(t.startswith("Failsafe: battery") for t in said), said
    assert 3 < len(steps) < 78
    assert [f["kind"] for f in truth["failsafes"]] == ["battery"]
    assert truth["trajectory"][-1]["mode"] in ("LAND", "AUTO.LAND", 9), truth["trajectory"][-1]


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_vehicle_already_armed_is_refused_and_left_alone(model, tmp_path, autopilot):
    """A pilot (here a ground station) has the vehicle armed and in the air before gdm-fly starts.
    gdm-fly takes off from the ground itself: it refuses before any command (no mode change, no arm,
    no take-off, no landing), footer `already_armed`, exit 1, and the vehicle stays as the pilot has it."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1) as sim:
        gcs = _gcs(sim)

        def until(pred, *command, timeout_s=30.0):  # a ground station's command, repeated until it shows
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                gcs.mav.command_long_send(1, 1, *command)
                if sim.wait_until(pred, 1.0):
                    return True
            return False

        # DO_SET_MODE GUIDED; PX4's Hold, as a ground station with no sticks must (PX4 arms in Position with sticks only)
        sub, armable = (0, "GUIDED") if autopilot == "ardupilot" else (3, "AUTO.LOITER")
        assert until(lambda s: s["mode"] == armable, 176, 0, 1, 4, sub, 0, 0, 0, 0)
        assert until(lambda s: s["armed"], 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
        assert until(lambda s: s["down"] < -2.0, 22, 0, 0, 0, 0, math.nan, 0, 0,  # take off
                     8.0 if autopilot == "ardupilot" else math.nan)
        if autopilot == "px4":  # its climb ends in AUTO.LOITER, by itself
            assert sim.wait_until(lambda s: s["mode"] == "AUTO.LOITER", 30)
        mode = sim.state()["mode"]
        t0 = sim.state()["t"]
        p = fly(sim.url, model / "model.onnx", log)
        time.sleep(0.5)
        state, truth = sim.state(), sim.truth()
        gcs.close()
    assert p.returncode == 1, p.stderr[-2000:]
    assert "already armed" in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]
    _, steps, footer = load(log)
    # not armed by gdm-fly, and not said to be landed either: the pilot's vehicle may be in the air
    assert footer["aborted"] == "already_armed" and footer["landed"] is False and not steps, footer
    assert footer["flown"] is False, footer
    assert _commanded_after(truth, t0) == []  # no mode change, arm or take-off
    assert not [c for c in truth["commands"] if c["t"] > t0 and c.get("command") in (21, 20, 22, 400, 176)], \
        [c for c in truth["commands"] if c["t"] > t0][:10]
    assert state["armed"] and state["mode"] == mode and state["down"] < -2.0  # as the pilot left it


@pytest.mark.parametrize("autopilot", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])  # p7 above home
def test_the_climb_is_to_the_ground_it_arms_on_not_a_home_set_before_arming(model, tmp_path, autopilot):
    """The home set before arming lies 1 m below the ground (an estimate that drifted while disarmed;
    PX4 moves a disarmed home only past 1.5 m), and PX4's home reset at arming comes only on its 0.5 Hz
    stream. PX4's NAV_TAKEOFF altitude is above sea level: from that stale home it climbed to 4 m, never
    within 0.5 m of the 5 m gdm-fly waited for, and the flight ended takeoff_failed after 60 s."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1, faults=Faults(stale_home_m=1.0)) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "3")
        truth = sim.truth()
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert footer["outcome"] == "completed" and footer["landed"] and len(steps) == 4, footer
    takeoff = next(e for e in truth["events"] if e["kind"] == "takeoff")
    assert takeoff["altitude_m"] == pytest.approx(5.0, abs=0.05), takeoff
    for s in steps:
        pt = min(truth["trajectory"], key=lambda q: abs(q["t"] - s["t_vehicle_s"]))
        assert -pt["down"] == pytest.approx(5.0, abs=0.5), (s, pt)


@pytest.mark.parametrize("mav_type", ["GROUND_ROVER", "FIXED_WING", "VTOL_QUADROTOR"])
def test_a_vehicle_that_is_no_rotorcraft_is_refused_before_any_command(model, tmp_path, mav_type):
    """ArduPilot Rover, Plane or a VTOL: Copter's mode numbers are other modes there (GUIDED, 4, is
    Rover's HOLD; LAND, 9, Rover's CIRCLE). Before, gdm-fly set mode 4, armed, and on the refused take-off
    'landed' with mode 9: a rover left circling. Now it names the type and sends no command."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, mav_type=mav_type) as sim:
        p = fly(sim.url, model / "model.onnx", log)
        truth = sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    assert f"MAV_TYPE_{mav_type}" in p.stderr and "multirotors and helicopters" in p.stderr, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    _, steps, footer = load(log)
    assert footer["aborted"] == "unsupported_vehicle" and not steps, footer
    assert footer["flown"] is False and footer["landed"] is True, footer  # disarmed, nothing commanded
    assert not [c for c in truth["commands"] if c.get("command") in (176, 400, 22, 21, 20, 511)], truth["commands"][:10]
    assert not any(e["kind"] in ("arm", "mode") for e in truth["events"]), truth["events"]


@pytest.mark.parametrize("autopilot", [pytest.param("ardupilot", marks=pytest.mark.slow), "px4"])
def test_a_hexarotor_flies(model, tmp_path, autopilot):
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=1, mav_type="HEXAROTOR") as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    assert load(log)[2]["outcome"] == "completed"


def test_a_gas_name_the_vehicle_never_sends_is_refused_before_arming_naming_what_it_sends(model, tmp_path):
    """Before, a --gas-name that matched nothing flew the whole mission, every sample null, and exited 0
    'completed'. Now nothing is armed: the refusal names the NAMED_VALUE_FLOATs the vehicle does send."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--gas-name", "CH4")
        truth = sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    assert "no NAMED_VALUE_FLOAT named 'CH4'" in p.stderr and "it sends 'GAS'" in p.stderr, p.stderr[-2000:]
    _, steps, footer = load(log)
    # before, "landed": false, as if the vehicle could be up; nothing was armed
    assert footer["aborted"] == "no_gas_readings" and footer["landed"] is True and not steps, footer
    assert footer["flown"] is False and json.loads(p.stdout)["flown"] is False, footer
    assert not any(e["kind"] == "arm" for e in truth["events"]), truth["events"]


def test_a_sensor_sending_only_unreadable_values_is_refused_before_arming(model, tmp_path):
    """A serial sensor that sends only its error value (GAS,ERR): its NaN readings passed the check
    before arming, and the flight recorded every cell missing."""
    import threading

    master, slave = os.openpty()
    stop = threading.Event()

    def sensor():
        while not stop.is_set():
            os.write(master, b"GAS,ERR\r\n")
            time.sleep(0.01)

    th = threading.Thread(target=sensor, daemon=True)
    th.start()
    try:
        with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:
            p = fly(sim.url, model / "model.onnx", tmp_path / "f.jsonl", "--gas-source",
                    f"serial:{os.ttyname(slave)},115200")
            truth = sim.truth()
    finally:
        stop.set()
        th.join()
        os.close(master)
        os.close(slave)
    assert p.returncode == 1 and "'GAS' readings were all unreadable" in p.stderr, p.stderr[-2000:]
    assert load(tmp_path / "f.jsonl")[2]["aborted"] == "no_gas_readings"
    assert not any(e["kind"] == "arm" for e in truth["events"]), truth["events"]


def test_the_gas_name_matches_in_either_case_and_a_silent_sensor_may_be_flown_with_gas_wait_0(model, tmp_path):
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1) as sim:  # "gas" is the sensor's GAS
        p = fly(sim.url, model / "model.onnx", tmp_path / "a.jsonl", "--gas-name", "gas", "--budget", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    _, steps, footer = load(tmp_path / "a.jsonl")
    assert footer["outcome"] == "completed" and all(s["concentration"] is not None for s in steps), steps
    # no GAS until 40 simulated s, well after the arm: flown with the check off, the first cells miss
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=1, faults=Faults(gas_dropout=(0.0, 40.0))) as sim:
        p = fly(sim.url, model / "model.onnx", tmp_path / "b.jsonl", "--gas-wait", "0", "--budget", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    assert load(tmp_path / "b.jsonl")[2]["outcome"] == "completed"


@pytest.mark.parametrize("flags, flag", [(["--gas-name", "CH4_PPM_RAW"], "--gas-name"), (["--gas-name", ""], "--gas-name"),
                                         (["--gas-wait", "-1"], "--gas-wait"), (["--gas-wait", "nan"], "--gas-wait")])
def test_a_gas_name_longer_than_named_value_float_holds_is_exit_2(model, tmp_path, flags, flag):
    """NAMED_VALUE_FLOAT's name is 10 characters: CH4_PPM_RAW arrives as CH4_PPM_RA and could never match."""
    p = subprocess.run([sys.executable, "-c", FLY, "--connection", "udpin:127.0.0.1:9", "--model",
                        str(model / "model.onnx"), "--log", str(tmp_path / "f.jsonl"), *flags],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and flag in p.stderr.strip().splitlines()[-1] and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "f.jsonl").exists()


@pytest.mark.parametrize("flags, flag", [(["--gas", "B"], "--gas"), (["--gas", "neutrall"], "--gas"),
                                         (["--seed", "3"], "--seed"), (["--seed", "-1"], "--seed")])
def test_a_dry_run_option_without_dry_run_is_exit_2_not_ignored(model, tmp_path, flags, flag):
    """--gas and --seed are the dry run's simulated plume: a flight took `--gas B` (or a typo) without a
    word and sampled the real gas. Now they are refused without --dry-run, before connecting."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody there: the old code waited the heartbeat out and exited 1
    p = subprocess.run([sys.executable, "-c", FLY, "--connection", f"udpout:127.0.0.1:{port}", "--model",
                        str(model / "model.onnx"), "--log", str(tmp_path / "f.jsonl"), "--heartbeat-wait", "1", *flags],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert line == (f"gdm-fly: error: argument {flag}: only with --dry-run (the simulated "
                    f"{'gas type' if flag == '--gas' else 'plume' + chr(39) + 's seed'}; a flight samples the real gas)")
    assert not (tmp_path / "f.jsonl").exists()


@pytest.mark.parametrize("flags, named", [
    (["--connection", "udpout:127.0.0.1:9"], "--connection"),
    (["--conn", "udpout:127.0.0.1:9"], "--connection"),  # argparse's abbreviation: the flag all the same
    (["--autopilot", "px4"], "--autopilot"),
    (["--signing-key", "secret"], "--signing-key"),
    (["--source-system", "1"], "--source-system"),  # its default value, given: refused too
    (["--target-system", "2"], "--target-system"),
    (["--link-timeout", "3"], "--link-timeout"),
    (["--heartbeat-wait", "5"], "--heartbeat-wait"),
    (["--end", "land"], "--end"),
    (["--battery-reserve", "0"], "--battery-reserve"),
    (["--dwell", "2"], "--dwell"),
    (["--arrival-tolerance", "0.9"], "--arrival-tolerance"),
    (["--arrival-timeout", "30"], "--arrival-timeout"),
    (["--land-timeout", "120"], "--land-timeout"),
    (["--gas-source", "serial:/dev/ttyUSB0,9600"], "--gas-source"),  # a sensor's baud rate
    (["--gas-name", "CH4"], "--gas-name"),
    (["--gas-wait", "0"], "--gas-wait"),
])
def test_a_flight_option_with_dry_run_is_exit_2_not_ignored(model, tmp_path, capsys, flags, named):
    """The reverse of --gas and --seed without --dry-run: a dry run took a flight's flag (a --connection,
    --end rtl, a --land-timeout ...) without a word and rehearsed without it. Now each is refused, given
    however (a default value, an abbreviation), before anything is written."""
    from gdm_edge.fly_cli import main

    with pytest.raises(SystemExit) as e:
        main(["--dry-run", "--model", str(model / "model.onnx"), "--log", str(tmp_path / "f.jsonl"), *flags])
    assert e.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        f"gdm-fly: error: argument {named}: not with --dry-run (a flight setting: a dry run flies no vehicle and "
        "would ignore it)"]
    assert not (tmp_path / "f.jsonl").exists()


def test_every_gdm_fly_option_is_a_flight_s_or_a_dry_run_s_too():
    """A new flag must be put on one side: a flight's alone (refused with --dry-run, FLIGHT_ONLY) or a dry
    run's too (the model, the grid and its placement, the log, the simulated plume); else a dry run would
    take it without a word, as it took --connection before."""
    from gdm_edge.fly_cli import FLIGHT_ONLY, build_parser

    dry_run_too = {"--help", "--version", "--model", "--budget", "--grid-size", "--cell-size", "--altitude",
                   "--heading", "--origin", "--start-cell", "--obstacle", "--fence-margin", "--log", "--overwrite",
                   "--dry-run", "--gas", "--seed", "--json"}
    options = {o for action in build_parser()._actions for o in action.option_strings if o.startswith("--")}
    assert options - dry_run_too == set(FLIGHT_ONLY), options ^ (dry_run_too | set(FLIGHT_ONLY))
    assert not dry_run_too & set(FLIGHT_ONLY)


def test_a_dry_run_names_every_flight_option_and_flies_with_its_own(model, tmp_path, capsys):
    from gdm_edge.fly_cli import main

    log = tmp_path / "f.jsonl"
    with pytest.raises(SystemExit):
        main(["--dry-run", "--model", str(model / "model.onnx"), "--log", str(log), "--end", "rtl", "--dwell", "2"])
    assert capsys.readouterr().err.splitlines() == [
        "gdm-fly: error: arguments --end, --dwell: not with --dry-run (flight settings: a dry run flies no vehicle "
        "and would ignore them)"]
    # the dry run's own flags, given (defaults too), fly: the grid, its placement, the plume, the log. A cell of
    # 0.5 m: the default --arrival-tolerance (0.4 m, a flight's, refused here) was still held to half of it
    p = subprocess.run([sys.executable, "-c", FLY, "--dry-run", "--model", str(model / "model.onnx"), "--log", str(log),
                        "--json", "--budget", "3", "--grid-size", "16", "--cell-size", "0.5", "--altitude", "5",
                        "--heading", "30", "--origin", "1,2", "--start-cell", "2,2", "--fence-margin", "0.5",
                        "--gas", "neutral", "--seed", "1", "--overwrite"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    header, steps, footer = load(log)
    assert footer["outcome"] == "completed" and len(steps) == 4 and header["mapping"]["cell_size_m"] == 0.5


def test_no_connection_and_no_dry_run_says_connection_is_required(model, tmp_path):
    """It said `invalid --connection None: expected a pymavlink URL (or --dry-run)`, as if None had been typed."""
    p = subprocess.run([sys.executable, "-c", FLY, "--model", str(model / "model.onnx")], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.splitlines() == [
        "gdm-fly: error: the following arguments are required: --connection (a pymavlink URL or a serial "
        "DEVICE,BAUD), or --dry-run"], p.stderr
    assert not (tmp_path / "flight.jsonl").exists()


def test_an_ardupilot_fence_breach_is_the_autopilot_s_failsafe_not_a_pilot_s(model, tmp_path):
    """ArduCopter's fence breach leaves HEARTBEAT system_status ACTIVE (CRITICAL is its radio, battery,
    GCS, EKF ... failsafes only) and says "Fence Breached" before its RTL: gdm-fly names the RTL the
    autopilot's (the sim had reported CRITICAL, which real Copter does not; gdm-fly would have said
    pilot_takeover)."""
    log = tmp_path / "flight.jsonl"
    fence = ((4.0, -4.0), (4.0, 8.0), (-8.0, 8.0), (-8.0, -4.0))  # a 12 m square about the first cells
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, fence_polygon=fence,
                     params=(("FENCE_ENABLE", 1), ("FENCE_TYPE", 4), ("FENCE_ACTION", 1))) as sim:
        p = fly(sim.url, model / "model.onnx", log)
        time.sleep(0.5)
        truth = sim.truth()
    assert p.returncode == 1, p.stderr[-2000:]
    _, steps, footer = load(log)
    assert [f["kind"] for f in truth["failsafes"]] == ["fence"] and truth["fence_breaches"], truth["failsafes"]
    assert footer["aborted"] == "autopilot_failsafe" and "Fence Breached" in footer["detail"], footer
    assert all(pt["mode"] != "GUIDED" for pt in truth["trajectory"] if pt["t"] > truth["failsafes"][0]["t"] + 0.5)


def test_a_wandering_estimate_is_flown_with_a_wider_arrival_tolerance(model, tmp_path):
    """With a plain GPS the estimate wanders (gdm-sim --gps-noise 1: a metre, 5 s correlation): the fixed
    0.4 m tolerance ended such a flight setpoint_unreachable within a few cells (a 30-move flight, seed 2,
    after 4). --arrival-tolerance 0.9 flies it; the log's header records the tolerance flown. At 0.8 m,
    flown here: at 1 m, 0.9 is near the wander's own size, and one such flight in a loaded full run
    lost a cell (2 x 20 s without a calm arrival)."""
    log = tmp_path / "flight.jsonl"
    with running_sim(autopilot="ardupilot", speedup=SPEEDUP, seed=2, gps_noise_m=0.8) as sim:
        p = fly(sim.url, model / "model.onnx", log, "--budget", "12", "--arrival-tolerance", "0.9")
    assert p.returncode == 0, p.stderr[-2000:]
    header, steps, footer = load(log)
    assert footer["outcome"] == "completed" and len(steps) == 13 and header["flight"]["arrival_tolerance_m"] == 0.9
