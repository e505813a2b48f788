"""``gdm-sim`` end to end in a subprocess, plus the other links (TCP, several outputs, signing)."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from firmware_sim.mav import signing_key  # noqa: E402
from gdm_edge.errors import GdmError  # noqa: E402
from firmware_sim.testing import running_sim  # noqa: E402

mavutil.set_dialect("ardupilotmega")
SIM = [sys.executable, "-m", "firmware_sim.cli"]


def run_sim(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*SIM, *args], capture_output=True, text=True, timeout=timeout)


def listener() -> tuple[object, int]:
    c = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=245, source_component=190)
    return c, c.port.getsockname()[1]


def answers_an_unknown_command(c) -> None:
    """The sim on ``c``'s other end answers a command it does not know: COMMAND_ACK UNSUPPORTED."""
    c.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=30)
    assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_UNSUPPORTED


def test_max_time_json_summary_and_truth_file(tmp_path):
    out = tmp_path / "not" / "yet" / "truth.json"  # the folder is made, the truth is not lost
    r = run_sim("--connection", "udpin:127.0.0.1:0", "--autopilot", "px4", "--gas", "E", "--seed", "9", "--obstacle",
                "--speedup", "50", "--max-time", "6", "--json", "--truth-out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["autopilot"] == "px4" and summary["gas"] == "moderately_stable" and summary["sim_time_s"] == pytest.approx(6.0)
    truth = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert truth["format"] == "gdm-sim-truth/1"
    assert len(truth["field"]) == 16 and all(len(row) == 16 for row in truth["field"])
    assert truth["obstacle_cells"] == [[r, c] for r in (6, 7, 8) for c in (7, 8)]
    assert truth["mapping"]["cell_size_m"] == 2.0
    assert len(truth["trajectory"]) == 61  # 10 Hz for 6 s: due at 0, 0.1, ..., 6.0
    assert truth["home"] is not None  # position estimate after 2 s


def test_an_existing_truth_is_refused_before_flying_and_overwrite_replaces_it(tmp_path):
    out = tmp_path / "truth.json"
    base = ("--connection", "udpin:127.0.0.1:0", "--speedup", "50", "--max-time", "1", "--truth-out", str(out))
    assert run_sim(*base, "--seed", "1").returncode == 0
    first = out.read_text()
    r = run_sim(*base, "--seed", "2")
    assert r.returncode == 2 and "gdm-sim: flew" not in r.stdout
    lines = [x for x in r.stderr.splitlines() if "error" in x]
    assert len(lines) == 1 and "exists (the truth of a flight of 1.0 simulated s (ardupilot, seed 1, gas neutral))" \
        in lines[0] and "--overwrite" in lines[0], r.stderr
    assert out.read_text() == first  # untouched
    assert run_sim(*base, "--seed", "2", "--overwrite").returncode == 0
    assert json.loads(out.read_text())["seed"] == 2
    out.write_text("")  # an empty file holds nothing and is reused
    assert run_sim(*base, "--seed", "3").returncode == 0 and json.loads(out.read_text())["seed"] == 3


@pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: only the create is exclusive")
def test_a_second_run_on_the_truth_out_of_one_still_flying_is_refused_naming_its_pid(tmp_path):
    """Two runs given one --truth-out were both accepted (the second reused the first's claim, still empty),
    and whichever exited last replaced the other's truth."""
    out = tmp_path / "t.json"
    c, port = listener()
    first = subprocess.Popen([*SIM, "--connection", f"udpout:127.0.0.1:{port}", "--speedup", "5", "--seed", "1",
                              "--truth-out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None  # flying, its claim held
        for extra in ((), ("--overwrite",)):
            r = run_sim("--connection", "udpin:127.0.0.1:0", "--max-time", "1", "--seed", "2", "--truth-out", str(out), *extra)
            assert r.returncode == 2, r.stderr
            lines = [x for x in r.stderr.splitlines() if "error" in x]
            assert len(lines) == 1 and f"{out} is in use by another gdm-sim (pid {first.pid}); wait for it to finish, " \
                f"or stop it with `kill {first.pid}`" in lines[0], r.stderr
    finally:
        first.send_signal(signal.SIGTERM)
        _, stderr = first.communicate(timeout=30)
        c.close()
    assert first.returncode == 0, stderr
    assert json.loads(out.read_text())["seed"] == 1  # the first's truth, and nothing replaced it
    assert run_sim("--connection", "udpin:127.0.0.1:0", "--max-time", "1", "--truth-out", str(out)).returncode == 2  # a truth now


def test_without_flock_the_claim_is_the_exclusive_create_alone(tmp_path, monkeypatch):
    """Where the OS has no flock (Windows) the claim is what it was: the create is exclusive, an empty file is
    reused, and no file is held open (an open file could not be renamed over there)."""
    from firmware_sim import truth

    monkeypatch.setitem(sys.modules, "fcntl", None)  # import fcntl: ImportError, as on Windows
    out = tmp_path / "t.json"
    a = truth.reserve(out)
    b = truth.reserve(out)  # reused beside it, as before
    assert a.created and not b.created
    b.close()
    assert out.exists()  # not b's to remove
    a.close()
    assert not out.exists()  # a's, never written


@pytest.mark.parametrize("err", [errno.ENOLCK, errno.EOPNOTSUPP, errno.EBADF])
def test_a_filesystem_that_refuses_flock_is_no_lock_not_a_traceback(tmp_path, monkeypatch, err):
    """NFS (Linux makes a flock a POSIX lock there, which needs a file open for writing: EBADF on the claim's
    read-only open of an existing file), or one with no lock support: try_flock raised the OSError, a
    traceback at gdm-sim's start. Now it is taken as no lock at all, as on Windows."""
    import fcntl

    from firmware_sim import truth
    from gdm_edge import cli

    def refuse(f, how):
        raise OSError(err, os.strerror(err))

    monkeypatch.setattr(fcntl, "flock", refuse)
    out = tmp_path / "t.json"
    with open(out, "w") as f:
        assert cli.try_flock(f) is None
    out.unlink()
    a = truth.reserve(out)
    b = truth.reserve(out)  # an empty claim reused, as where the OS has no flock
    assert a.created and not b.created
    b.close()
    a.close()
    assert not out.exists()


def test_an_unusable_truth_path_is_exit_2_at_start_and_a_failed_start_leaves_no_file(tmp_path):
    (tmp_path / "plain").write_text("x")
    r = run_sim("--connection", "udpin:127.0.0.1:0", "--max-time", "1", "--truth-out", str(tmp_path / "plain" / "t.json"))
    assert r.returncode == 2 and "t.json" in r.stderr and "Traceback" not in r.stderr, r.stderr
    out = tmp_path / "t.json"
    r = run_sim("--connection", "udpin:203.0.113.7:1", "--max-time", "1", "--truth-out", str(out))
    assert r.returncode == 2 and "connection" in r.stderr, r.stderr
    assert not out.exists()  # the claim is given back when the links cannot be opened


@pytest.mark.parametrize("args, needle", [
    (["--speedup", "0"], "invalid speedup"),
    (["--speedup", "1e9"], "invalid speedup"),
    (["--obstacle", "--start=-14,14"], "invalid start"),  # in the obstacle block
    (["--connection", "serial-port-nonsense"], "invalid connection"),
])
def test_a_value_refused_as_the_vehicle_is_built_leaves_no_claimed_truth(args, needle, tmp_path):
    """Values the runner refuses (its speedup, the world's start, the links) came after the claim: exit 2,
    and the empty --truth-out left behind, which simulator.md says a failed start removes."""
    out = tmp_path / "t.json"
    r = run_sim("--connection", "udpin:127.0.0.1:0", "--max-time", "1", "--truth-out", str(out), *args)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()


def test_a_loop_failure_is_exit_1_with_the_truth_up_to_it_written(tmp_path, monkeypatch):
    """The loop failing mid-flight released the claimed --truth-out: the record of what the client had
    commanded, not reproducible from the seed, was lost with it."""
    from firmware_sim import cli, transport

    real = transport.SimRunner._service

    def failing(self, now):
        real(self, now)
        if now >= 1.0:
            raise RuntimeError("a bug in the loop")

    monkeypatch.setattr(transport.SimRunner, "_service", failing)
    out = tmp_path / "t.json"
    with pytest.raises(GdmError, match=f"simulator loop failed: a bug in the loop .the truth up to it: {out}"):
        cli.main(["--connection", "udpin:127.0.0.1:0", "--speedup", "50", "--max-time", "5", "--truth-out", str(out)])
    truth = json.loads(out.read_text())
    assert truth["events"][-1]["kind"] == "loop_failed" and truth["events"][-1]["error"] == "RuntimeError: a bug in the loop"
    assert 1.0 <= truth["trajectory"][-1]["t"] < 5.0


@pytest.mark.parametrize("args,needle", [
    (["--gas", "X"], "invalid gas 'X'"),
    (["--loss-in", "2"], "faults.loss_in"),
    (["--blackout", "5"], "invalid blackout '5'"),
    (["--param", "WPNAV_SPEED=1e9"], "invalid param"),
    (["--speedup", "0"], "invalid speedup"),
    (["--speedup", "1e9"], "invalid speedup"),  # was "invalid link_timeout_scale", a field nobody typed
    (["--gps-noise", "1e308"], "invalid gps_noise_m"),  # was a loop failure mid-run (a float MAVLink cannot pack)
    (["--range-max", "1e308"], "invalid range_max_m"),
    (["--range-max", "655.35"], "invalid range_max_m"),  # max + 1 cm past DISTANCE_SENSOR's uint16: a loop failure mid-run
    (["--stale-home", "1e308"], "invalid faults.stale_home_m"),  # HOME_POSITION's altitude: the same
    (["--config", "PHYSICS_DT"], "invalid physics_dt_s"),  # 1e-300 s: the loop never reached a telemetry tick
    (["--config", "SYSTEM_2", "--param", "SYSID_THISMAV=3"], "invalid system_id 2: expected the system id param "
                                                              "SYSID_THISMAV gives (3)"),
])
def test_bad_values_exit_2_with_one_line(args, needle, tmp_path):
    (tmp_path / "dt.toml").write_text("physics_dt_s = 1e-300\norigin_alt_m = nan\n")
    (tmp_path / "id.toml").write_text("system_id = 2\n")
    configs = {"PHYSICS_DT": str(tmp_path / "dt.toml"), "SYSTEM_2": str(tmp_path / "id.toml")}
    args = [configs.get(a, a) for a in args]
    r = run_sim("--connection", "udpin:127.0.0.1:0", "--max-time", "1", *args)
    assert r.returncode == 2
    lines = [x for x in r.stderr.splitlines() if "error" in x]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    r = run_sim("--connection", "serial-port-nonsense", "--max-time", "1")
    assert r.returncode == 2 and "invalid connection" in r.stderr


def test_a_param_flag_overrides_the_config_s_param_of_its_name_and_keeps_the_others(tmp_path):
    """One --param discarded every `params` entry of the --config TOML (the list was replaced whole)."""
    from firmware_sim import make_autopilot
    from firmware_sim.cli import build_parser, config_from

    toml = tmp_path / "c.toml"
    toml.write_text('params = [["FS_GCS_ENABLE", 1], ["FENCE_ENABLE", 1]]\n')
    args = build_parser().parse_args(["--connection", "udpin:127.0.0.1:0", "--config", str(toml),
                                      "--param", "fence_enable=0", "--param", "WPNAV_SPEED=500"])
    config = config_from(args)
    assert config.params == (("FS_GCS_ENABLE", 1.0), ("FENCE_ENABLE", 0.0), ("WPNAV_SPEED", 500.0))
    params = make_autopilot(config).params
    assert (params["FS_GCS_ENABLE"], params["FENCE_ENABLE"], params["WPNAV_SPEED"]) == (1, 0, 500)


def test_a_system_id_param_flag_is_the_vehicle_s_system_id():
    """--param SYSID_THISMAV=3 was accepted and gdm-sim still sent as system 1."""
    c, port = listener()
    proc = subprocess.Popen([*SIM, "--connection", f"udpout:127.0.0.1:{port}", "--param", "SYSID_THISMAV=3", "--speedup", "5",
                             "--max-time", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        assert hb is not None and hb.get_srcSystem() == 3
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
        c.close()
    assert proc.returncode == 0, stderr


def test_no_connection_is_named_as_required_not_an_invalid_none():
    r = run_sim("--max-time", "1")  # it said "invalid connection None"
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "gdm-sim: error: the following arguments are required: --connection URL (or --out URL; e.g. "
        "udpin:127.0.0.1:14550, which gdm-fly --connection udpout:127.0.0.1:14550 flies)"], r.stderr


def test_a_tcp_autopilot_refusing_keeps_json_stdout_clean():
    """pymavlink prints "[Errno 111] Connection refused sleeping" while it retries a TCP connect: on
    stdout, where --json's one object goes."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]  # given back: connecting is refused
    r = run_sim("--connection", f"tcp:127.0.0.1:{closed}", "--max-time", "1", "--json")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stdout == "" and "Connection refused" in r.stderr, (r.stdout, r.stderr)


def test_a_port_out_of_range_is_exit_2_with_one_line():
    for url in ("udpin:127.0.0.1:99999", "tcpin:127.0.0.1:70000"):  # the socket's OverflowError was a traceback
        r = run_sim("--connection", url, "--max-time", "1")
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert f"invalid connection '{url}'" in r.stderr and "port must be 0-65535" in r.stderr


@pytest.mark.parametrize("link, url", [("udp", "udpin:127.0.0.1:{}"), ("udp", "udpin:0.0.0.0:{}"),
                                       ("udp", "udp::{}"), ("tcp", "tcpin:127.0.0.1:{}")])
def test_a_second_sim_on_a_port_another_holds_is_exit_2_naming_it_and_the_first_flies_on(tmp_path, link, url):
    """A `gdm-sim &` still running from an earlier run held the udpin port, and a second one on the same
    port started without a word: both sockets had SO_REUSEADDR (pymavlink's), which on Linux lets UDP
    sockets share a port, and the flight went to the second (the first's truth said "commands 0").
    Now the second is refused, exit 2, one line naming the port, and writes no truth; the first still
    answers. (tcpin: refused before too, in the words of any URL that cannot be opened.)"""
    out = tmp_path / "second.json"
    with running_sim(autopilot="ardupilot", speedup=5, link=link) as sim:
        taken = url.format(sim.port)
        r = run_sim("--connection", taken, "--max-time", "1", "--truth-out", str(out))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.splitlines() == [f"gdm-sim: error: {taken} is in use by another process: "
                                         f"{link.upper()} port {sim.port} is bound already (a gdm-sim or gdm-fly "
                                         "still running?); stop it, or pick another port"], r.stderr
        assert not out.exists()
        c = mavutil.mavlink_connection(sim.url, source_system=245, source_component=190)
        try:  # the first one's port is still its own
            answers_an_unknown_command(c)
        finally:
            c.close()


def test_a_port_held_by_a_plain_pymavlink_listener_is_refused_and_a_later_one_cannot_share_the_sim_s():
    """Another program's udpin socket with SO_REUSEADDR (MAVProxy's, pymavlink's) holds the port:
    refused too. And the sim's own socket, once bound, takes no sharer, with SO_REUSEADDR or without."""
    import socket

    from firmware_sim.config import SimConfig
    from firmware_sim.transport import SimRunner
    from gdm_edge.errors import BusyError

    other, port = listener()
    try:
        with pytest.raises(BusyError, match=f"UDP port {port} is bound already"):
            SimRunner(SimConfig(), [f"udpin:127.0.0.1:{port}"])
    finally:
        other.close()
    runner = SimRunner(SimConfig(), ["udpin:127.0.0.1:0"])
    try:
        for reuse in (1, 0):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, reuse)
                with pytest.raises(OSError, match="in use"):
                    s.bind(("127.0.0.1", runner.local_port()))
    finally:
        runner.close()


@pytest.mark.skipif(not os.path.exists("/proc/net/udp"), reason="reads Linux's /proc/net/udp")
def test_a_ground_station_on_the_wildcard_address_does_not_refuse_a_sim_on_loopback():
    """A GCS listening on 0.0.0.0:PORT with SO_REUSEADDR (QGroundControl's bind) conflicts with a plain
    bind of 127.0.0.1:PORT, but what is sent to 127.0.0.1:PORT reaches the socket bound there, not it:
    no shared port, and the sim starts (it was refused). The same address, or the wildcard, still is."""
    import socket

    from firmware_sim.config import SimConfig
    from firmware_sim.transport import SimRunner
    from gdm_edge.errors import BusyError

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        gcs.bind(("0.0.0.0", 0))
        port = gcs.getsockname()[1]
        gcs.settimeout(0.5)
        runner = SimRunner(SimConfig(), [f"udpin:127.0.0.1:{port}"])
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
                client.sendto(b"hello", ("127.0.0.1", port))
                with pytest.raises(socket.timeout):  # the datagram went to the sim's socket
                    gcs.recvfrom(64)
            with pytest.raises(BusyError, match=f"UDP port {port} is bound already"):
                SimRunner(SimConfig(), [f"udpin:127.0.0.1:{port}"])
        finally:
            runner.close()
        with pytest.raises(BusyError, match=f"UDP port {port} is bound already"):
            SimRunner(SimConfig(), [f"udpin:0.0.0.0:{port}"])


@pytest.mark.parametrize("scheme", ["udpin", "tcpin"])
def test_a_sim_restarted_on_the_port_of_one_that_exited_binds_it_at_once(scheme):
    """The refusal of a held port is no refusal of a quick restart: UDP has no TIME_WAIT, and a tcpin
    listener keeps pymavlink's SO_REUSEADDR, which lets it bind over the last one's TIME_WAIT
    connection (here a client's, closed by the sim's side first)."""
    import socket
    import threading

    from firmware_sim.config import SimConfig
    from firmware_sim.transport import SimRunner

    port = 0
    for _ in range(2):
        runner = SimRunner(SimConfig(), [f"{scheme}:127.0.0.1:{port}"], speedup=5)
        port = runner.local_port()
        thread = threading.Thread(target=runner.run, daemon=True)
        thread.start()
        c = mavutil.mavlink_connection(f"{'tcp' if scheme == 'tcpin' else 'udpout'}:127.0.0.1:{port}",
                                       source_system=245, source_component=190)
        try:
            c.mav.heartbeat_send(6, 8, 0, 0, 0)  # a udpin sim answers whoever sent
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None
        finally:
            runner.stop()
            thread.join(timeout=10)
            runner.close()  # the sim's side closes first: its end of a TCP connection waits in TIME_WAIT
            if scheme == "tcpin":  # read to the end (a close with unread bytes resets, leaving no TIME_WAIT)
                c.port.settimeout(10)
                while c.port.recv(65536):
                    pass
            c.close()
        if scheme == "tcpin":  # the TIME_WAIT is there: a bind without SO_REUSEADDR is refused
            with socket.socket() as s, pytest.raises(OSError, match="in use"):
                s.bind(("127.0.0.1", port))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_two_outputs_and_sigterm_or_sighup_writes_the_truth(tmp_path, sig):
    a, pa = listener()
    b, pb = listener()
    out = tmp_path / "t.json"
    proc = subprocess.Popen([*SIM, "--connection", f"udpout:127.0.0.1:{pa}", "--out", f"udpout:127.0.0.1:{pb}",
                             "--autopilot", "px4", "--speedup", "5", "--truth-out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for c in (a, b):
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        # A command on link b is answered on link b.
        b.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
        assert b.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=10) is not None
    finally:
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
        a.close()
        b.close()
    assert proc.returncode == 0, stderr
    assert "gdm-sim: px4 flew" in stdout
    truth = json.loads(out.read_text())
    assert truth["counters"]["link1.messages"] >= 1 and truth["commands"][0]["name"] == "MAV_CMD_REQUEST_MESSAGE"


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="the serial pair is two ptys (POSIX)")
def test_a_serial_connection_serves_a_plain_client_on_the_other_end(tmp_path):
    """`gdm-sim --connection DEVICE,BAUD`: a flight controller's UART (hardware in the loop over a USB-serial
    cable). On one end of a serial pair, it heartbeats to a plain pymavlink client on the other and answers its
    command there; SIGTERM stops it with the truth written, the link counted as a byte stream."""
    from firmware_sim.testing import serial_pair

    out = tmp_path / "t.json"
    with serial_pair() as (sim_end, client_end):
        proc = subprocess.Popen([*SIM, "--connection", f"{sim_end},921600", "--speedup", "5", "--truth-out", str(out),
                                 "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        c = mavutil.mavlink_connection(client_end, baud=921600, source_system=245, source_component=190)
        try:
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            c.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE AUTOPILOT_VERSION
            assert c.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=10) is not None
        finally:
            proc.send_signal(signal.SIGTERM)
            stdout, stderr = proc.communicate(timeout=30)
            c.close()
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["connections"] == [f"{sim_end},921600"]
    truth = json.loads(out.read_text())
    assert truth["commands"][0]["name"] == "MAV_CMD_REQUEST_MESSAGE" and truth["counters"]["link0.chunks_in"] >= 1


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="the serial pair is two ptys (POSIX)")
def test_a_serial_device_unplugged_and_plugged_back_comes_back(tmp_path):
    """A USB-serial adapter pulled out and plugged back in, under its udev name (a symlink, as
    /dev/serial/by-id/... is): the sim says the link is lost, stops polling it (a failed device polls readable
    for ever: the loop span at full CPU on it), tries the name again every second, and serves the client on
    the new device."""
    from firmware_sim.testing import serial_pair

    dev = tmp_path / "ttyGDM"
    first = contextlib.ExitStack()  # the first pair, closed mid-test (unplugged)
    sim_end, client_end = first.enter_context(serial_pair())
    dev.symlink_to(sim_end)
    out = tmp_path / "t.json"
    proc = subprocess.Popen([*SIM, "--connection", f"{dev},921600", "--speedup", "5", "--truth-out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        c = mavutil.mavlink_connection(client_end, baud=921600, source_system=245, source_component=190)
        assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None
        c.close()
        first.close()  # unplugged
        time.sleep(1.5)
        with serial_pair() as (sim_end2, client_end2):
            (tmp_path / "new").symlink_to(sim_end2)
            os.replace(tmp_path / "new", dev)  # plugged back: the same name, another device
            c = mavutil.mavlink_connection(client_end2, baud=921600, source_system=245, source_component=190)
            try:
                assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=15) is not None
                c.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
                assert c.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=10) is not None
            finally:
                c.close()
                proc.send_signal(signal.SIGTERM)
                stdout, stderr = proc.communicate(timeout=30)
    finally:
        first.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "serial link lost" in stderr and "serial link back" in stderr, stderr
    assert json.loads(out.read_text())["counters"]["serial_lost"] == 1


def test_tcp_link():
    with running_sim(autopilot="ardupilot", speedup=5, link="tcp") as sim:
        assert sim.url.startswith("tcp:127.0.0.1:")
        c = mavutil.mavlink_connection(sim.url, source_system=245, source_component=190)
        try:
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            answers_an_unknown_command(c)
        finally:
            c.close()


def test_udpout_link_like_sitl():
    c, port = listener()
    try:
        with running_sim(autopilot="px4", speedup=5, link="udpout", client_port=port) as sim:
            assert sim.url == f"udpin:127.0.0.1:{port}"
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None
    finally:
        c.close()


def test_signed_link_ignores_unsigned_commands():
    with running_sim(autopilot="ardupilot", speedup=5, signing_key="gdm test key") as sim:
        good = mavutil.mavlink_connection(sim.url, source_system=245, source_component=190)
        bad = mavutil.mavlink_connection(sim.url, source_system=246, source_component=190)
        try:
            good.setup_signing(signing_key("gdm test key"), sign_outgoing=True)
            for c in (good, bad):
                c.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = good.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            assert hb is not None and hb._signed
            for _ in range(3):
                bad.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
            good.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
            ack = good.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack is not None and ack.target_system == 245
            deadline = time.monotonic() + 10
            while sim.counters().get("signature_rejected", 0) < 4 and time.monotonic() < deadline:
                time.sleep(0.05)
            # The unsigned heartbeat and the three unsigned commands, and nothing from system 246 acted.
            assert sim.counters()["signature_rejected"] == 4
            assert all(c["src"][0] == 245 for c in sim.truth()["commands"])
        finally:
            good.close()
            bad.close()


def test_running_sim_faults_live_and_state():
    with running_sim(autopilot="ardupilot", speedup=10, seed=3) as sim:
        c = mavutil.mavlink_connection(sim.url, source_system=245, source_component=190)
        try:
            c.mav.heartbeat_send(6, 8, 0, 0, 0)
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None
            sim.set_faults(loss_out=1.0)
            time.sleep(0.3)
            while c.recv_match(blocking=False) is not None:
                pass
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0) is None  # nothing gets out
            sim.set_faults(loss_out=0.0)
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None
            assert sim.counters()["out.dropped_loss"] > 0
            st = sim.state()
            assert st["estimate_ready"] and not st["armed"] and math.isfinite(st["t"])
        finally:
            c.close()


def test_firmware_sim_never_imports_torch_or_training():
    code = ("import sys, firmware_sim.cli, firmware_sim.testing, firmware_sim.transport; "
            "bad = [m for m in ('torch', 'train', 'export', 'onnxruntime') if m in sys.modules]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
