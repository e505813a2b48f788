"""One link, two vehicles: the runtime takes its vehicle's state from that vehicle only.

A MAVLink network often carries more than one autopilot (a router shared by a swarm, several SITL
instances behind one GCS port). The runtime flies the autopilot it picked (the first one heard, or
``--target-system``), so another system's position, clock, gas samples, landed state, home, ACKs
and texts must not enter its state: a second vehicle's LOCAL_POSITION_NED would otherwise move
"our" vehicle on the map, and its COMMAND_ACK would answer our command. The fake autopilots are
pymavlink connections on one loopback socket, so the messages reach the link in the order sent;
``Fleet``'s send from a socket each to a listening link, whose sends must reach its vehicle alone.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import Counter

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gdm_edge.mavlink_link import NO_ACK, MavLink, Sample  # noqa: E402

QUAD, ARDUPILOT, ACTIVE = 2, 3, 4
GUIDED, LOITER = 4, 5
ARMED = 128 | 1  # MAV_MODE_FLAG_SAFETY_ARMED | CUSTOM_MODE_ENABLED


class Vehicles:
    """Autopilot system 1 and, through the same socket, a second vehicle's autopilot (system 2), both
    sending heartbeats at 5 Hz (with ``tracker``, an ArduPilot antenna tracker, system 3, before them);
    ``link`` is the runtime's side, or with ``connect=False`` none: a peer (gdm-fly) connects to
    ``port`` and then ``start()`` runs."""

    def __init__(self, tracker: bool = False, connect: bool = True, **link_kwargs):
        # the link's log records from before it starts: caplog's phases leave a gap between setup and call,
        # where a warning of the reader thread's (the other vehicle heard) was lost under load
        self.records: list[logging.LogRecord] = []
        self._handler = logging.Handler()
        self._handler.emit = self.records.append
        logging.getLogger("gdm_edge.mavlink_link").addHandler(self._handler)
        self.ap = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1,
                                             dialect="ardupilotmega")
        self.port = self.ap.port.getsockname()[1]
        self.other = type(self.ap.mav)(self.ap, srcSystem=2, srcComponent=1)
        self.sensor = type(self.ap.mav)(self.ap, srcSystem=1, srcComponent=158)  # a gas sensor on our vehicle
        self.tracker = type(self.ap.mav)(self.ap, srcSystem=3, srcComponent=1) if tracker else None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._heartbeats, daemon=True)
        self.link = MavLink(f"udpout:127.0.0.1:{self.port}", **link_kwargs).start() if connect else None
        if connect:
            self.start()

    def start(self) -> None:
        assert self.ap.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None  # ap knows its peer
        self.thread.start()

    def _heartbeats(self) -> None:
        while not self.stop.is_set():
            if self.tracker is not None:
                self.tracker.heartbeat_send(5, ARDUPILOT, 0, 0, ACTIVE)  # MAV_TYPE_ANTENNA_TRACKER
            self.ap.mav.heartbeat_send(QUAD, ARDUPILOT, 1, GUIDED, ACTIVE)
            self.other.heartbeat_send(QUAD, ARDUPILOT, ARMED, LOITER, ACTIVE)
            self.stop.wait(0.2)

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(2.0)
        if self.link is not None:
            self.link.close()
        self.ap.close()
        logging.getLogger("gdm_edge.mavlink_link").removeHandler(self._handler)


@pytest.fixture
def vehicles(request):
    v = Vehicles(**getattr(request, "param", {}))
    yield v
    v.close()


def _send_state(mav, t_ms: int, x: float, landed: int) -> None:
    """One vehicle's telemetry: position and clock, global position, home, landed state, a downward range."""
    mav.local_position_ned_send(t_ms, x, 2 * x, -5.0, 0.1, 0.0, 0.0)
    mav.global_position_int_send(t_ms, 473_977_420, 85_455_940, int(500_000 + x * 1000), int(x * 1000), 0, 0, 0, 0)
    mav.home_position_send(473_977_420, 85_455_940, int(480_000 + x * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    mav.extended_sys_state_send(0, landed)
    mav.distance_sensor_send(t_ms, 20, 4000, int(100 * x), 0, 0, 25, 0)  # MAV_SENSOR_ROTATION_PITCH_270: down


def test_the_link_takes_its_vehicles_state_and_ignores_another_vehicles(vehicles):
    """Our telemetry, then the other vehicle's (clock far ahead), then our gas sensor's sample, which ends the
    wait: every field holds our vehicle's value although the other's came later."""
    link = vehicles.link
    assert link.wait_heartbeat(10.0) == "ardupilot"
    assert link.state.target == (1, 1)
    _send_state(vehicles.ap.mav, 1_000, 3.0, 2)  # in the air
    vehicles.ap.mav.named_value_float_send(1_000, b"GAS", 7.0)
    _send_state(vehicles.other, 900_000, 40.0, 1)  # on the ground
    vehicles.other.named_value_float_send(900_000, b"GAS", 99.0)
    vehicles.other.statustext_send(2, b"other vehicle: battery failsafe", 0, 0)
    # our gas sensor, another component of ours, on its own clock (booted long before): stamped on arrival
    vehicles.sensor.distance_sensor_send(5_000_000, 20, 4000, 150, 0, 0, 0, 0)  # forward, 1.5 m
    vehicles.sensor.named_value_float_send(5_000_000, b"GAS", 8.0)
    assert link.wait(lambda s: any(g.value == 8.0 for g in link.gas_since(0.0)), 10.0)
    # and the other's heartbeat (its thread can be descheduled between ours and the other's, so under
    # load the other's may come after our gas sample): the checks below then see it ignored too
    assert link.wait(lambda s: 2 in link._others_heard, 5.0)
    st = link.state
    assert st.position == pytest.approx((3.0, 6.0, -5.0))
    assert st.t_vehicle_s == pytest.approx(1.0)  # our autopilot's clock, not the other's 900 s
    assert st.custom_mode == GUIDED and not st.armed  # the other is armed in LOITER
    assert st.altitude_amsl_m == pytest.approx(503.0) and st.landed_state == 2
    assert st.distances[25] == pytest.approx((3.0, 1.0)) and st.distances[0] == pytest.approx((1.5, 1.0))
    assert link.gas_since(0.0) == [Sample(7.0, 1.0), Sample(8.0, 1.0)]
    assert all("other vehicle" not in t.text for t in link.take_texts())
    # its heartbeat is named once, with the flag that picks a vehicle
    records = vehicles.records  # heard as the fixture started, or since
    said = [r.getMessage() for r in records if "system 2" in r.getMessage()]
    assert len(said) == 1 and "--target-system" in said[0]
    assert link.other_autopilots() == [2]


def test_another_vehicles_ack_does_not_answer_our_command(vehicles):
    link = vehicles.link
    link.wait_heartbeat(10.0)
    got = []

    def ack_as_the_other() -> None:  # the other vehicle answers every COMMAND_LONG it sees, ours included
        m = vehicles.ap.recv_match(type="COMMAND_LONG", blocking=True, timeout=5)
        if m is not None:
            got.append(m)
            vehicles.other.command_ack_send(m.command, 0, 0, 0, link.conn.mav.srcSystem, link.conn.mav.srcComponent)

    th = threading.Thread(target=ack_as_the_other, daemon=True)
    th.start()
    res = link.command(400, 1.0, retries=0, ack_timeout_s=0.5)
    th.join(5)
    assert got and got[0].target_system == 1  # ours went to our vehicle
    assert res == NO_ACK


@pytest.mark.parametrize("to", [(255, 190), (1, 100)])
def test_our_vehicles_ack_to_someone_else_does_not_answer_our_command(vehicles, to):
    """Our autopilot's ACK of the same command for a GCS (255/190) or for another component of this system (a
    camera manager, 1/100) is not ours: its FAILED, sent first, does not end our wait; the ACCEPTED to us does."""
    link = vehicles.link
    link.wait_heartbeat(10.0)

    def ack() -> None:
        m = vehicles.ap.recv_match(type="COMMAND_LONG", blocking=True, timeout=5)
        if m is not None:
            vehicles.ap.mav.command_ack_send(m.command, 4, 0, 0, *to)  # MAV_RESULT_FAILED
            vehicles.ap.mav.command_ack_send(m.command, 0, 0, 0, link.conn.mav.srcSystem, link.conn.mav.srcComponent)

    th = threading.Thread(target=ack, daemon=True)
    th.start()
    assert link.command(400, 1.0, retries=0, ack_timeout_s=2.0) == 0  # MAV_RESULT_ACCEPTED
    th.join(5)


@pytest.mark.parametrize("vehicles", [{"target_system": 2}], indirect=True)
def test_target_system_picks_the_vehicle_even_when_another_is_heard_first(vehicles):
    link = vehicles.link
    link.wait_heartbeat(10.0)
    assert link.state.target == (2, 1) and link.state.custom_mode == LOITER and link.state.armed
    vehicles.other.local_position_ned_send(2_000, 9.0, 9.0, -5.0, 0.0, 0.0, 0.0)
    vehicles.ap.mav.local_position_ned_send(1_000, 1.0, 1.0, -5.0, 0.0, 0.0, 0.0)
    vehicles.other.named_value_float_send(2_000, b"GAS", 5.0)  # the last message
    assert link.wait(lambda s: bool(link.gas_since(0.0)), 10.0)
    assert link.state.position[0] == 9.0 and link.state.t_vehicle_s == pytest.approx(2.0)
    assert link.other_autopilots() == [1]


@pytest.mark.parametrize("vehicles", [{"tracker": True}], indirect=True)
def test_an_antenna_tracker_is_no_vehicle(vehicles):
    """ArduPilot's AntennaTracker heartbeats from component 1 with an autopilot id: heard first every round, it
    is neither picked nor counted as another vehicle."""
    link = vehicles.link
    assert link.wait_heartbeat(10.0) == "ardupilot" and link.state.target == (1, 1)
    assert link.other_autopilots() == [2]
    assert [r for r in vehicles.records if "system 2" in r.getMessage()]  # the records hold what the link says
    assert not [r for r in vehicles.records if "system 3" in r.getMessage()]


def test_a_target_system_out_of_range_is_refused():
    with pytest.raises(ValueError, match="target_system"):
        MavLink("udpout:127.0.0.1:9", target_system=0)


def test_before_a_vehicle_is_picked_no_message_is_taken_for_ours():
    """The link's target starts as system 1: an antenna tracker there (up an hour) set the vehicle clock
    to its uptime before the real vehicle, system 2, was heard, and the clock stayed there, so every
    gas reading the vehicle stamped was taken for an old one and each cell recorded missing."""
    ap = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=2, source_component=1, dialect="ardupilotmega")
    tracker = type(ap.mav)(ap, srcSystem=1, srcComponent=1)
    link = MavLink(f"udpout:127.0.0.1:{ap.port.getsockname()[1]}").start()
    try:
        assert ap.recv_match(type="HEARTBEAT", blocking=True, timeout=30) is not None
        tracker.heartbeat_send(5, ARDUPILOT, 0, 0, ACTIVE)  # MAV_TYPE_ANTENNA_TRACKER
        tracker.system_time_send(0, 3_600_000)
        tracker.named_value_float_send(3_600_000, b"GAS", 99.0)
        ap.mav.heartbeat_send(QUAD, ARDUPILOT, 1, GUIDED, ACTIVE)
        assert link.wait_heartbeat(10.0) == "ardupilot" and link.state.target == (2, 1)
        ap.mav.system_time_send(0, 3_000)
        ap.mav.named_value_float_send(3_000, b"GAS", 7.0)
        assert link.wait(lambda s: bool(link.gas_since(0.0)), 10.0)
        assert link.state.t_vehicle_s == 3.0 and link.gas_since(0.0) == [Sample(7.0, 3.0)]
        assert link.gas_since(link.state.t_vehicle_s) == [Sample(7.0, 3.0)]
    finally:
        link.close()
        ap.close()


def test_an_udpout_host_that_does_not_resolve_is_named_at_once():
    """pymavlink resolves a udpout host at every send and only logs the failure: a typo'd ground-station
    name gave "no autopilot heartbeat" after the wait, never "Name or service not known"."""
    from gdm_edge.errors import ConfigError

    with pytest.raises(ConfigError, match="a host this machine can resolve"):
        MavLink("udpout:no-such-host.invalid:14550")  # .invalid never resolves (RFC 2606)
    MavLink("udpout:localhost:9").close()


def test_no_setpoint_goes_out_after_stop_commanding(vehicles):
    """stop_commanding() (link lost, the pilot took over) must be the last word: the stream thread that
    had already read the setpoint and seen ``commanding`` sent one more after it returned. Its send
    (``_send_setpoint``) now checks under the lock stop_commanding takes."""
    link = vehicles.link
    assert link.wait_heartbeat(10.0) == "ardupilot"
    sent: list[float] = []
    real = link.conn.mav.set_position_target_local_ned_send

    def counting(*a, **k):
        sent.append(a[4])  # the north coordinate
        return real(*a, **k)

    link.conn.mav.set_position_target_local_ned_send = counting
    link.goto(1.0, 2.0, -5.0, 0.0)
    assert link.wait(lambda s: len(sent) >= 3, 10.0)  # the stream repeats it
    link.stop_commanding()
    n = len(sent)
    link._send_setpoint(3.0, 4.0, -5.0, 0.0)  # what the stream thread does once it has decided to send
    link.goto(5.0, 6.0, -5.0, 0.0)
    vehicles.stop.wait(0.5)  # several stream periods
    assert len(sent) == n and 3.0 not in sent and 5.0 not in sent
    assert link.setpoints_sent == n


class Fleet:
    """The runtime listening (``udpin:``, a free port, as gdm-fly waits for SITLs streaming to a GCS
    port) and two vehicles sending to it from their own sockets: autopilot system 1 and system 2, their
    heartbeats interleaved at 10 Hz, the second's followed by a position (it is the last sender most of
    the time; with ``beat=False``, the test sends). ``vehicles[i]`` may be replaced by a new socket of the
    same system (a vehicle moved)."""

    def __init__(self, beat: bool = True, **link_kwargs):
        from train.demo import _free_udp_port

        self.link = MavLink(f"udpin:127.0.0.1:{_free_udp_port()}", **link_kwargs).start()
        self.vehicles = [self.vehicle(1), self.vehicle(2)]
        self.old: list = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._heartbeats, daemon=True)
        if beat:
            self.thread.start()

    def vehicle(self, sysid: int):
        return mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.link.conn.port.getsockname()[1]}",
                                          source_system=sysid, source_component=1, dialect="ardupilotmega")

    def _heartbeats(self) -> None:
        while not self.stop.is_set():
            ours, other = self.vehicles
            ours.mav.heartbeat_send(QUAD, ARDUPILOT, 1, GUIDED, ACTIVE)
            other.mav.heartbeat_send(QUAD, ARDUPILOT, ARMED, LOITER, ACTIVE)
            other.mav.local_position_ned_send(1_000, 9.0, 9.0, -5.0, 0.0, 0.0, 0.0)
            self.stop.wait(0.1)

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(2.0)
        self.link.close()
        for v in self.vehicles + self.old:
            v.close()


@pytest.fixture
def fleet(request):
    f = Fleet(**getattr(request, "param", {}))
    yield f
    f.close()


def _received(conn, want: Counter | None = None, timeout_s: float = 10.0) -> Counter:
    """The link's messages that reached ``conn``, by type: until ``want``'s counts are all there (a hang
    guard of ``timeout_s``), or with no ``want`` those already queued at its socket."""
    got: Counter = Counter()
    while want is None or any(got[t] < n for t, n in want.items()):
        m = conn.recv_match(blocking=want is not None, timeout=timeout_s if want is not None else None)
        if m is None:
            break
        got[m.get_type()] += 1
    return got


def _command_and_stream(link, commands: int = 3) -> Counter:
    """Commands (no vehicle answers them) and a setpoint streamed, then stopped: what the link sent, by type."""
    for _ in range(commands):
        assert link.command(400, 1.0, retries=0, ack_timeout_s=0.05) == NO_ACK  # MAV_CMD_COMPONENT_ARM_DISARM
    n0 = link.setpoints_sent
    link.goto(1.0, 2.0, -5.0, 0.0)
    assert link.wait(lambda s: link.setpoints_sent >= n0 + 5, 10.0)
    link.stop_commanding()
    return Counter({"COMMAND_LONG": commands, "SET_POSITION_TARGET_LOCAL_NED": link.setpoints_sent - n0})


@pytest.mark.parametrize("fleet", [{}, {"target_system": 2}], indirect=True, ids=["first-heard", "target-system"])
def test_a_listening_link_sends_to_the_vehicle_it_flies_alone(fleet):
    """pymavlink's udpin sends every frame to each address that ever sent to it (before 2021, to the latest
    sender): with two vehicles streaming to our port, the one we do not fly got our commands and setpoints
    too. They go to the picked vehicle's address alone, the first heard's or ``--target-system``'s."""
    link = fleet.link
    picked = link.target_system or 1
    ours, other = fleet.vehicles if picked == 1 else fleet.vehicles[::-1]
    assert link.wait_heartbeat(10.0) == "ardupilot" and link.state.target == (picked, 1)
    _received(other)  # our heartbeats from before the pick, which went to every sender
    sent = _command_and_stream(link)
    got = _received(ours, sent)
    assert {t: got[t] for t in sent} == sent
    heard = _received(other)
    assert not heard["COMMAND_LONG"] and not heard["SET_POSITION_TARGET_LOCAL_NED"], heard


def test_the_link_follows_its_vehicle_to_a_new_address_and_never_another_vehicles(fleet):
    """Our vehicle sends from a new port (a SITL restarted): the sends follow its heartbeats there; the other
    vehicle, sending all along, never draws them."""
    link = fleet.link
    assert link.wait_heartbeat(10.0) == "ardupilot" and link.state.target == (1, 1)
    old = fleet.vehicles[0]
    fleet.old.append(old)
    fleet.vehicles[0] = fleet.vehicle(1)
    n0 = link.state.hb_count
    # the old socket's heartbeat the thread was sending as it moved is at most one: two later, one is the new one's
    assert link.wait(lambda s: s.hb_count >= n0 + 2, 10.0)
    _received(old), _received(fleet.vehicles[1])
    sent = _command_and_stream(link)
    got = _received(fleet.vehicles[0], sent)
    assert {t: got[t] for t in sent} == sent
    for stale in (_received(old), _received(fleet.vehicles[1])):
        assert not stale["COMMAND_LONG"] and not stale["SET_POSITION_TARGET_LOCAL_NED"], stale


@pytest.mark.parametrize("fleet", [{"beat": False}], indirect=True)
def test_each_frame_of_a_datagram_of_several_is_taken_as_its_senders(fleet):
    """pymavlink's parser returns one frame a call, and a datagram may hold several (SITLs pack them): our
    vehicle's heartbeat, second in a datagram from its new port, would be taken as sent from wherever the
    next datagram read came from (the other vehicle's, queued before the reader took the first frame in),
    and the sends would go there."""
    link = fleet.link
    ours, other = fleet.vehicles
    ours.mav.heartbeat_send(QUAD, ARDUPILOT, 1, GUIDED, ACTIVE)
    assert link.wait_heartbeat(10.0) == "ardupilot" and link.state.target == (1, 1)
    fleet.old.append(ours)
    moved = fleet.vehicles[0] = fleet.vehicle(1)
    frames = (moved.mav.local_position_ned_encode(1_000, 1.0, 1.0, -5.0, 0.0, 0.0, 0.0).pack(moved.mav)
              + moved.mav.heartbeat_encode(QUAD, ARDUPILOT, 1, GUIDED, ACTIVE).pack(moved.mav))
    with link._cv:  # the reader, given the first frame, waits to fold it in: the other's datagram is queued by then
        moved.port.sendto(frames, ("127.0.0.1", link.conn.port.getsockname()[1]))
        other.mav.heartbeat_send(QUAD, ARDUPILOT, ARMED, LOITER, ACTIVE)
    assert link.wait(lambda s: s.hb_count >= 2 and 2 in link._others_heard, 10.0)
    _received(ours), _received(other)
    sent = _command_and_stream(link, commands=1)
    got = _received(moved, sent)
    assert {t: got[t] for t in sent} == sent
    for stale in (_received(ours), _received(other)):
        assert not stale["COMMAND_LONG"] and not stale["SET_POSITION_TARGET_LOCAL_NED"], stale
