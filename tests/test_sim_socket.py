"""Real-socket tests: a plain pymavlink client (written here, not the project's runtime) flies the sim.

The client connects over UDP on 127.0.0.1 (ephemeral ports), requests
streams, arms, takes off, flies to three setpoints, reads GAS equal to the
field at those points (within the configured noise), lands and sees the
disarm, for both autopilots; then the same through MAVProxy used as a router.
The sim runs at a speedup so each flight takes a few seconds of wall time;
the waits below are generous wall-clock *timeouts* of a test client, never
assertions about how long something took.
"""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gdm_edge.env import EnvConfig, episode_rng  # noqa: E402
from gdm_edge.plume import sample_plume  # noqa: E402

from firmware_sim.testing import running_sim  # noqa: E402

mavutil.set_dialect("ardupilotmega")  # MAVLink 2 codec for the client (MAVLINK20 is set above)
MAV = mavutil.mavlink

SPEEDUP = 20.0
GAS_NOISE = 0.02
SEED = 4
GAS = "slightly_unstable"
PX4_HOME_AMSL = 488.0


class Client:
    """A bare pymavlink client: heartbeats, commands with retries, the latest of each message."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=190)
        self.latest: dict[str, object] = {}
        self.gas: list[float] = []
        self.acks: list = []
        self._hb = 0.0
        self.stream: tuple[float, float, float] | None = None  # the setpoint re-sent at 20 Hz while set
        self._sp = 0.0

    def pump(self, seconds: float = 0.0) -> None:
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now - self._hb > 0.5:
                self.conn.mav.heartbeat_send(MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self._hb = now
            if self.stream is not None and now - self._sp > 0.05:
                # as an offboard client must: PX4 leaves OFFBOARD when the setpoints stop, waits on ACKs included
                self._send_setpoint(*self.stream)
            m = self.conn.recv_match(blocking=True, timeout=0.005)
            while m is not None:
                if m.get_srcSystem() == 1:
                    kind = m.get_type()
                    self.latest[kind] = m
                    if kind == "NAMED_VALUE_FLOAT" and m.name == "GAS":
                        self.gas.append(m.value)
                    elif kind == "COMMAND_ACK":
                        self.acks.append(m)
                m = self.conn.recv_match(blocking=False)
            if time.monotonic() >= end:
                return

    def wait(self, predicate, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.01)
            if predicate():
                return
        raise AssertionError(f"timed out waiting for {what}")

    def command(self, command: int, *params: float, retries: int = 5) -> int:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for k in range(retries):
            n = len(self.acks)
            self.conn.mav.command_long_send(1, 1, command, 0, *p)
            self.last_sends = k + 1
            # generous: a loaded machine can stall MAVProxy for seconds, and a retry after a late ACK
            # meets a command that already acted (a second NAV_TAKEOFF is refused once climbing)
            end = time.monotonic() + 10.0
            while time.monotonic() < end:
                self.pump(0.01)
                for a in self.acks[n:]:
                    if a.command == command:
                        assert (a.target_system, a.target_component) == (245, 190)
                        return a.result
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def setpoint(self, n: float, e: float, d: float) -> None:
        self.stream = (n, e, d)
        self._send_setpoint(n, e, d)

    def _send_setpoint(self, n: float, e: float, d: float) -> None:
        self._sp = time.monotonic()
        self.conn.mav.set_position_target_local_ned_send(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, 0x09F8, n, e, d,
                                                         0, 0, 0, 0, 0, 0, 0.0, 0)

    def position(self) -> tuple[float, float, float] | None:
        m = self.latest.get("LOCAL_POSITION_NED")
        return (m.x, m.y, m.z) if m is not None else None

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)

    def close(self) -> None:
        self.conn.close()


def expected_field() -> np.ndarray:
    grid = EnvConfig().grid
    return sample_plume(episode_rng(SEED), GAS, grid).field(grid)


def takeoff(c: Client, *params: float) -> None:
    """NAV_TAKEOFF, accepted; or refused to a retry whose first copy (ACK lost on the way through
    MAVProxy) already started the climb — both autopilots refuse a take-off once off the ground."""
    res = c.command(MAV.MAV_CMD_NAV_TAKEOFF, *params)
    if res != 0:
        assert c.last_sends > 1, f"NAV_TAKEOFF refused: {res}"
        c.wait(lambda: c.position() is not None and c.position()[2] < -0.3, 30, "the climb of the first take-off")


def fly_mission(c: Client, autopilot: str, plume) -> list[tuple[float, float]]:
    """The whole flight; returns (mean GAS read, expected field value) per setpoint."""
    c.wait(lambda: "HEARTBEAT" in c.latest, 30, "a HEARTBEAT from the vehicle")
    hb = c.latest["HEARTBEAT"]
    assert hb.type == MAV.MAV_TYPE_QUADROTOR
    assert hb.autopilot == (MAV.MAV_AUTOPILOT_ARDUPILOTMEGA if autopilot == "ardupilot" else MAV.MAV_AUTOPILOT_PX4)
    # Streams: LOCAL_POSITION_NED at 20 Hz, GAS at 10 Hz.
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000) == 0
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, 100_000) == 0
    c.wait(lambda: c.latest.get("GPS_RAW_INT") is not None and c.latest["GPS_RAW_INT"].fix_type >= 3, 30, "a GPS fix")
    if autopilot == "ardupilot":
        assert c.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0  # GUIDED
        assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        takeoff(c, 0, 0, 0, 0, 0, 0, 5.0)
    else:  # Hold: PX4 arms in its boot mode, POSCTL, only with stick input
        assert c.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3) == 0
        assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        takeoff(c, 0, 0, 0, math.nan, math.nan, math.nan, PX4_HOME_AMSL + 5.0)
    c.wait(lambda: c.position() is not None and c.position()[2] < -4.85, 60, "the takeoff altitude")
    c.wait(lambda: "HEARTBEAT" in c.latest and c.armed(), 10, "armed in the heartbeat")

    field = expected_field()
    order = np.argsort(field, axis=None)[::-1]
    cells = [tuple(int(x) for x in np.unravel_index(k, field.shape)) for k in order[:2]] + [(2, 1)]
    results = []
    offboard = False
    for i, j in cells:
        n, e, d = -2.0 * i, 2.0 * j, -5.0  # the sim's default mapping: cell (0,0) at home, 2 m cells, heading 0

        def near() -> bool:
            p = c.position()
            return p is not None and math.dist(p, (n, e, d)) < 0.05

        end = time.monotonic() + 60
        while not near():
            if time.monotonic() > end:  # a hang guard, not a speed bound
                pytest.fail(f"did not reach cell {(i, j)}")
            c.setpoint(n, e, d)
            if autopilot == "px4" and not offboard:
                c.pump(0.05)
                offboard = c.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6) == 0
            c.pump(0.02)
        start = len(c.gas)
        end = time.monotonic() + 0.5
        while time.monotonic() < end or len(c.gas) - start < 10:
            c.setpoint(n, e, d)
            c.pump(0.02)
        got = np.array(c.gas[start + 2:])  # skip readings from before the vehicle settled
        # Slack: the noise of the mean, plus the field's change over the 5 cm the vehicle may be off.
        pts = np.array([[i + di, j + dj] for di in (-0.025, 0, 0.025) for dj in (-0.025, 0, 0.025)])
        slack = 5 * GAS_NOISE / math.sqrt(len(got)) + np.ptp(plume.concentration(pts))
        assert got.mean() == pytest.approx(field[i, j], abs=slack)
        results.append((float(got.mean()), float(field[i, j])))

    c.stream = None
    assert c.command(MAV.MAV_CMD_NAV_LAND) == 0
    c.wait(lambda: not c.armed(), 120, "the disarm after landing")
    c.wait(lambda: c.latest["EXTENDED_SYS_STATE"].landed_state == MAV.MAV_LANDED_STATE_ON_GROUND, 10, "ON_GROUND")
    return results


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_plain_pymavlink_client_flies_a_mission(autopilot):
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=SEED, gas=GAS, gas_noise_std=GAS_NOISE) as sim:
        c = Client(sim.url)
        try:
            from firmware_sim import make_autopilot, SimConfig

            plume = make_autopilot(SimConfig(seed=SEED, gas=GAS)).world.plume
            results = fly_mission(c, autopilot, plume)
        finally:
            c.close()
        truth = sim.truth()
    assert len(results) == 3 and max(r[1] for r in results) > 0.5  # the hot cells really are hot
    assert not truth["crashes"] and not truth["failsafes"]
    np.testing.assert_allclose(np.array(truth["field"]), expected_field(), rtol=0, atol=5e-7)  # the file rounds to 1e-6
    kinds = [e["kind"] for e in truth["events"]]
    assert kinds.index("arm") < kinds.index("liftoff") < kinds.index("landed") < len(kinds) - 1
    assert truth["events"][-1]["kind"] == "disarm"


@pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy is not installed (pip install mavproxy)")
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_same_mission_through_mavproxy_as_a_router(autopilot, tmp_path):
    with running_sim(autopilot=autopilot, speedup=SPEEDUP, seed=SEED, gas=GAS, gas_noise_std=GAS_NOISE) as sim:
        c = Client("udpin:127.0.0.1:0")  # the client listens first; MAVProxy sends to its port
        port = c.conn.port.getsockname()[1]
        proxy = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={sim.url}", f"--out=udpout:127.0.0.1:{port}",
             "--daemon", "--no-state", "--source-system=255"],
            cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )
        try:
            from firmware_sim import make_autopilot, SimConfig

            plume = make_autopilot(SimConfig(seed=SEED, gas=GAS)).world.plume
            fly_mission(c, autopilot, plume)
        finally:
            proxy.terminate()
            try:
                out = proxy.communicate(timeout=20)[0].decode(errors="replace")
            except subprocess.TimeoutExpired:
                proxy.kill()
                out = proxy.communicate()[0].decode(errors="replace")
            c.close()
        truth = sim.truth()
    assert "Detected vehicle 1:1" in out
    assert not truth["crashes"]
    # Both the client (system 245, through the router) and MAVProxy itself (system 255) talked to the vehicle.
    assert truth["counters"]["rx_from_system.245"] > 0 and truth["counters"]["rx_from_system.255"] > 0


def test_a_tcp_client_cut_off_mid_frame_leaves_nothing_for_the_next_one():
    """A TCP client gone mid-frame (a Wi-Fi drop, a killed ground station) left half a frame in the
    sim's parser, which swallowed the next client's first bytes: its first stream requests went
    unanswered. The parser starts afresh with each client."""
    import socket

    from gdm_edge.mavlink_link import MavLink, mavlink

    with running_sim("ardupilot", speedup=1.0, link="tcp") as sim:
        s = socket.create_connection(("127.0.0.1", sim.port))
        time.sleep(0.3)
        s.sendall(bytes([0xFD, 0xFF, 0, 0, 0, 1, 191, 76, 0, 0]) + b"\x00" * 20)  # a v2 header, 255 bytes promised
        time.sleep(0.3)
        s.close()
        time.sleep(0.5)
        link = MavLink(sim.url).start()
        try:
            link.wait_heartbeat(5.0)
            results = [link.request_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) for _ in range(2)]
        finally:
            link.close()
    assert results == [mavlink.MAV_RESULT_ACCEPTED] * 2


@pytest.mark.parametrize("sim_key, says", [(None, "unsigned heartbeats refused: an autopilot that does not sign"),
                                           ("other", "refused by the signature check: another --signing-key")])
def test_a_signing_mismatch_is_named_not_taken_for_no_vehicle(sim_key, says):
    """gdm-fly with --signing-key and an autopilot that does not sign, or signs with another key: every
    frame is refused, and all it said was "no autopilot heartbeat"."""
    from gdm_edge.mavlink_link import LinkLost, MavLink

    with running_sim("ardupilot", speedup=1.0, signing_key=sim_key) as sim:
        link = MavLink(sim.url, signing="secret").start()
        try:
            with pytest.raises(LinkLost, match=says):
                link.wait_heartbeat(2.0)
        finally:
            link.close()
