"""In-memory tests of the simulated autopilot state machine (no sockets, fake clock).

Each test drives ``firmware_sim`` through ``InMemoryLink``: a client codec and
the autopilot joined by bytes, so the messages are the ones a real client
would send and receive.  Expected numbers are written out from the
MAVLink/ArduPilot/PX4 definitions (mode encodings, result codes) or from
closed forms (distances, rates), not read back from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim import Faults, SimConfig, make_autopilot
from firmware_sim.mav import ENC, LinkCodec, mavlink as M, signing_key
from firmware_sim.testing import InMemoryLink
from gdm_edge.errors import ConfigError

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
REFUSED = {"ardupilot": FAILED, "px4": TEMP_REJECTED}
PX4_HOME_AMSL = 488.0
ARM, TAKEOFF, LAND, RTL, SET_MODE, FENCE = 400, 22, 21, 20, 176, 207
HOLD = (1, 4, 3)  # DO_SET_MODE to PX4's AUTO.LOITER: custom mode enabled, main AUTO, sub LOITER
BOTH = pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])


def make_link(autopilot: str, faults: Faults | None = None, **cfg) -> InMemoryLink:
    return InMemoryLink(make_autopilot(SimConfig(autopilot=autopilot, **cfg), faults))


def ready(L: InMemoryLink) -> None:
    assert L.run_until(lambda: L.ap.estimate_ready, 5.0)


def armable(L: InMemoryLink) -> None:
    """To a mode that arms with no RC: ArduPilot's GUIDED, PX4's Hold (its boot mode, POSCTL, needs sticks)."""
    assert L.command(SET_MODE, *((1, 4) if L.ap.NAME == "ardupilot" else HOLD)) == ACCEPTED


def fly_up(L: InMemoryLink, alt: float = 5.0, tol: float = 0.15) -> None:
    """Arm and take off with the autopilot's own sequence; return hovering at `alt`."""
    ready(L)
    armable(L)
    if L.ap.NAME == "ardupilot":
        assert L.command(ARM, 1) == ACCEPTED
        assert L.command(TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == ACCEPTED
    else:
        assert L.command(ARM, 1) == ACCEPTED
        assert L.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, PX4_HOME_AMSL + alt) == ACCEPTED
    assert L.run_until(lambda: not L.ap.landed and L.ap._takeoff is None, 30.0)
    assert abs(-L.ap.position_ned[2] - alt) < tol


def go_guided(L: InMemoryLink, n: float, e: float, d: float, max_s: float = 40.0, yaw_rad: float | None = None) -> bool:
    """Fly to a local NED point in GUIDED (ArduPilot) or OFFBOARD (PX4, with a 10 Hz setpoint stream)."""
    if L.ap.NAME == "ardupilot":
        if L.ap.mode != "GUIDED":
            assert L.command(SET_MODE, 1, 4) == ACCEPTED
        L.setpoint(n, e, d, yaw_rad)
        return L.run_until(lambda: math.dist(L.ap.position_ned, (n, e, d)) < 0.1, max_s)
    L.setpoint(n, e, d, yaw_rad)
    if L.ap.mode != "OFFBOARD":
        assert L.command(SET_MODE, 1, 6) == ACCEPTED
    end = L.now + max_s
    while L.now < end:
        L.setpoint(n, e, d, yaw_rad)
        L.advance(0.1)
        if math.dist(L.ap.position_ned, (n, e, d)) < 0.1:
            return True
    return False


# --------------------------------------------------------------- identity
@pytest.mark.parametrize("autopilot, name", [("ardupilot", "SYSID_THISMAV"), ("px4", "MAV_SYS_ID")])
def test_the_system_id_parameter_is_the_system_id(autopilot, name):
    """The id parameter was taken (--param SYSID_THISMAV=3) and the vehicle still sent as system 1, and with
    system_id = 2 the parameter read 1. Now either sets the other; both given must agree."""
    L = make_link(autopilot, params=((name, 3),))
    L.advance(1.05)
    assert {m.get_srcSystem() for m in L.received} == {3}
    assert L.command(520, target=(3, 1)) == ACCEPTED
    assert L.command(520) is None  # for system 1: not this vehicle
    L = make_link(autopilot, system_id=2)
    r = L.send(ENC.param_request_read_encode(2, 1, name.encode(), -1))
    assert [(m.param_id, m.param_value, m.get_srcSystem()) for m in r] == [(name, 2.0, 2)]
    assert make_link(autopilot, system_id=3, params=((name, 3),)).ap.sysid == 3
    with pytest.raises(ConfigError, match=f"invalid system_id 2: expected the system id param {name} gives .3."):
        SimConfig(autopilot=autopilot, system_id=2, params=((name, 3),))
    with pytest.raises(ConfigError, match=f"invalid param '{name}=2.5'"):
        SimConfig(autopilot=autopilot, params=((name, 2.5),))


@BOTH
def test_heartbeat_identity_and_mode_encoding(autopilot):
    L = make_link(autopilot)
    L.advance(1.05)
    hb = L.of_type("HEARTBEAT")
    assert len(hb) == 2  # 1 Hz: at t=0.02 and t=1.02
    h = hb[-1]
    assert (h.get_srcSystem(), h.get_srcComponent()) == (1, 1)
    assert h.type == M.MAV_TYPE_QUADROTOR == 2
    assert h.autopilot == (3 if autopilot == "ardupilot" else 12)
    assert h.base_mode & 1 and not h.base_mode & 128
    assert h.system_status == 3  # STANDBY
    # Boot modes: ArduPilot STABILIZE = 0; PX4 POSCTL = main 3 << 16.
    assert h.custom_mode == (0 if autopilot == "ardupilot" else 3 * 65536)
    fly_up(L)
    L.advance(1.0)
    h = L.of_type("HEARTBEAT")[-1]
    assert h.base_mode & 128
    assert h.system_status == 4  # ACTIVE
    if autopilot == "ardupilot":
        assert h.custom_mode == 4  # GUIDED
    else:
        assert h.custom_mode == 4 * 65536 + 3 * 16777216  # AUTO.LOITER after AUTO.TAKEOFF


def test_px4_custom_mode_values_match_px4_custom_mode_h():
    ap = make_autopilot(SimConfig(autopilot="px4"))
    expected = {"OFFBOARD": 6 << 16, "AUTO.TAKEOFF": (4 << 16) | (2 << 24), "AUTO.LOITER": (4 << 16) | (3 << 24),
                "AUTO.RTL": (4 << 16) | (5 << 24), "AUTO.LAND": (4 << 16) | (6 << 24)}
    for name, value in expected.items():
        assert ap.modes[name].custom_mode == value
    ardu = make_autopilot(SimConfig(autopilot="ardupilot"))
    assert {m.name: m.custom_mode for m in ardu.MODES if m.name in ("STABILIZE", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE")} == {
        "STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}


# ------------------------------------------------------------------ arming
@BOTH
def test_arm_refused_before_position_estimate_then_accepted(autopilot):
    L = make_link(autopilot, estimate_ready_s=2.0)
    L.advance(0.5)
    assert L.command(ARM, 1) == REFUSED[autopilot]
    assert not L.ap.armed
    st = L.of_type("SYS_STATUS")[-1]
    assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert L.of_type("GPS_RAW_INT")[-1].fix_type < 3
    assert not L.of_type("LOCAL_POSITION_NED")
    ready(L)
    L.advance(1.0)
    assert L.of_type("SYS_STATUS")[-1].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    armable(L)
    assert L.command(ARM, 1) == ACCEPTED
    assert L.ap.armed
    assert L.command(ARM, 1) == ACCEPTED  # already armed


def texts_since(L: InMemoryLink, n: int) -> list[tuple[int, str]]:
    """(severity, text) of the STATUSTEXTs after the first ``n``, PX4's chunks (one ``id`` a text) joined."""
    joined: dict[int, list] = {}
    for m in L.of_type("STATUSTEXT")[n:]:
        joined.setdefault(m.id, [m.severity, ""])[1] += m.text
    return [tuple(v) for v in joined.values()]


def test_px4_with_no_stick_input_arms_in_hold_and_takeoff_not_in_the_modes_that_need_sticks():
    """PX4 1.14 (PR #20695, mode_requirements.cpp): MANUAL, ALTCTL, POSCTL (the boot mode) and STABILIZED need
    manual control; with no RC or joystick an arm there is denied, TEMPORARILY_REJECTED, "Resolve system
    health failures first" (the reason, "No manual control input", is an event PX4 sends, here a STATUSTEXT
    before it). Hold and AUTO.TAKEOFF need none (PX4 issue #21732). (Before, the sim armed in all four.)"""
    L = make_link("px4")
    ready(L)
    assert L.ap.mode == "POSCTL"
    for main in (3, 1, 2, 7):  # POSCTL, MANUAL, ALTCTL, STABILIZED
        assert L.command(SET_MODE, 1, main) == ACCEPTED  # a disarmed vehicle changes to any mode
        n = len(L.of_type("STATUSTEXT"))
        assert L.command(ARM, 1) == TEMP_REJECTED and not L.ap.armed, L.ap.mode
        L.advance(0.1)
        assert texts_since(L, n) == [(M.MAV_SEVERITY_WARNING, "Preflight Fail: No manual control input"),
                                     (M.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")]
    assert L.ap.truth.counters["arms_refused_no_manual_control"] == 4
    for mode, name in ((HOLD, "AUTO.LOITER"), ((1, 4, 2), "AUTO.TAKEOFF")):
        assert L.command(SET_MODE, *mode) == ACCEPTED and L.ap.mode == name
        assert L.command(ARM, 1) == ACCEPTED and L.ap.armed
        assert L.command(ARM, 0) == ACCEPTED and not L.ap.armed
    assert L.command(SET_MODE, 1, 3) == ACCEPTED
    assert L.command(ARM, 1, 21196) == ACCEPTED and L.ap.armed  # forced: the sim skips its checks


@BOTH
def test_command_acks_carry_target_and_come_at_once(autopilot):
    L = make_link(autopilot)
    replies = L.send(ENC.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))  # not a command anyone handles
    ack = [m for m in replies if m.get_type() == "COMMAND_ACK"]
    assert len(ack) == 1  # answered in the same handle call: zero simulated delay < 0.5 s
    assert (ack[0].command, ack[0].result) == (31999, UNSUPPORTED)
    assert (ack[0].target_system, ack[0].target_component) == (255, 190)
    # COMMAND_INT is answered the same way.
    r = L.send(ENC.command_int_encode(1, 1, 0, 31999, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert [(m.command, m.result) for m in r if m.get_type() == "COMMAND_ACK"] == [(31999, UNSUPPORTED)]
    # Commands for another system are not ours to answer.
    assert L.send(ENC.command_long_encode(7, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)) == []


@BOTH
def test_disarm_in_air_refused_unless_forced_and_a_forced_disarm_falls(autopilot):
    L = make_link(autopilot)
    fly_up(L, 10.0)
    assert L.command(ARM, 0) == REFUSED[autopilot]
    assert L.ap.armed
    assert L.command(ARM, 0, 21196) == ACCEPTED
    assert L.run_until(lambda: L.ap.kin.on_ground, 5.0)
    # A free fall from 10 m hits at sqrt(2 g h) ~ 14 m/s: a crash.
    crash = L.ap.truth.crashes[-1]
    assert crash["kind"] == "ground impact" and crash["speed_m_s"] > 10


# ----------------------------------------------------------------- takeoff
def test_ardupilot_takeoff_only_in_guided_armed_landed():
    L = make_link("ardupilot")
    ready(L)
    assert L.command(ARM, 1) == ACCEPTED  # STABILIZE is armable
    assert L.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED  # not GUIDED
    assert L.command(ARM, 0) == ACCEPTED
    assert L.command(SET_MODE, 1, 4) == ACCEPTED
    assert L.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED  # disarmed
    assert L.command(ARM, 1) == ACCEPTED
    assert L.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 7) == ACCEPTED  # p7: metres above home
    L.advance(1.0)
    assert L.of_type("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_TAKEOFF
    assert L.run_until(lambda: L.ap._takeoff is None, 20)
    assert abs(L.ap.position_ned[2] + 7) < 0.15
    assert L.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 9) == FAILED  # not landed
    L.advance(1.5)
    assert L.of_type("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert L.ap.mode == "GUIDED"


def test_px4_takeoff_altitude_is_amsl_nan_uses_param_then_loiter():
    L = make_link("px4")
    ready(L)
    armable(L)
    assert L.command(ARM, 1) == ACCEPTED
    n = len(L.of_type("STATUSTEXT"))
    assert L.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == ACCEPTED
    assert L.ap.mode == "AUTO.TAKEOFF"
    L.advance(0.1)
    assert texts_since(L, n) == [(M.MAV_SEVERITY_INFO, "Using minimum takeoff altitude: 2.50 m")]
    assert L.run_until(lambda: L.ap.mode == "AUTO.LOITER", 20)
    assert abs(-L.ap.position_ned[2] - 2.5) < 0.15  # MIS_TAKEOFF_ALT default
    L2 = make_link("px4")
    ready(L2)
    assert L2.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, PX4_HOME_AMSL + 6.0) == ACCEPTED
    assert L2.ap.mode == "AUTO.TAKEOFF" and L2.ap.landed  # disarmed: waits for arming
    L2.advance(1.0)
    assert L2.ap.landed
    assert L2.command(ARM, 1) == ACCEPTED
    assert L2.run_until(lambda: L2.ap.mode == "AUTO.LOITER", 20)
    assert abs(-L2.ap.position_ned[2] - 6.0) < 0.15
    assert L2.of_type("HEARTBEAT") and L2.command(TAKEOFF, 0, 0, 0, 0, 0, 0, PX4_HOME_AMSL + 9) == TEMP_REJECTED


def test_px4_takeoff_climbs_to_mis_takeoff_alt_at_least():
    """PX4 1.14's Takeoff (takeoff.cpp, before PR #20908) raises a NAV_TAKEOFF altitude below home +
    MIS_TAKEOFF_ALT to that, and says so when it is over 10 cm below. (Before, the sim climbed to 1 m.)"""
    for least, climbs_to, said in ((2.5, 2.5, [(M.MAV_SEVERITY_CRITICAL, "Using minimum takeoff altitude: 2.50 m")]),
                                   (0.5, 1.0, [])):
        L = make_link("px4", params=(("MIS_TAKEOFF_ALT", least),))
        ready(L)
        armable(L)
        assert L.command(ARM, 1) == ACCEPTED
        n = len(L.of_type("STATUSTEXT"))
        assert L.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, PX4_HOME_AMSL + 1.0) == ACCEPTED
        assert L.run_until(lambda: L.ap.mode == "AUTO.LOITER", 20)
        assert abs(-L.ap.position_ned[2] - climbs_to) < 0.15 and texts_since(L, n) == said


@BOTH
def test_auto_disarm_when_armed_and_not_taking_off_within_10_s(autopilot):
    L = make_link(autopilot)
    ready(L)
    armable(L)
    assert L.command(ARM, 1) == ACCEPTED
    armed_at = L.now
    L.run_until(lambda: not L.ap.armed, 15.0, step_s=0.02)
    assert not L.ap.armed
    assert L.now - armed_at == pytest.approx(10.0, abs=0.05)
    assert L.ap.truth.events[-1]["kind"] == "disarm" and "no takeoff" in L.ap.truth.events[-1]["reason"]


# --------------------------------------------------------------- setpoints
def test_ardupilot_setpoints_only_in_guided_and_local_offset_frame():
    L = make_link("ardupilot")
    fly_up(L, 5.0)
    assert L.command(SET_MODE, 1, 5) == ACCEPTED  # LOITER
    L.setpoint(8.0, 0.0, -5.0)
    L.advance(5.0)
    assert math.dist(L.ap.position_ned[:2], (0.0, 0.0)) < 0.2  # ignored outside GUIDED
    assert L.ap.truth.counters["setpoints_ignored"] == 1
    assert go_guided(L, 8.0, -4.0, -6.0)
    # LOCAL_OFFSET_NED is relative to the current position.
    here = np.array(L.ap.est_pos())
    want = tuple(here + (-2.0, 3.0, 1.0))
    L.setpoint(-2.0, 3.0, 1.0, frame=M.MAV_FRAME_LOCAL_OFFSET_NED)
    assert L.run_until(lambda: math.dist(L.ap.position_ned, want) < 0.1, 20)
    L.advance(0.5)
    echo = L.of_type("POSITION_TARGET_LOCAL_NED")[-1]
    assert (echo.x, echo.y, echo.z) == pytest.approx(want, abs=1e-4)
    # Frames the sim does not take (BODY_NED) are ignored.
    L.setpoint(0.0, 0.0, -5.0, frame=M.MAV_FRAME_BODY_NED)
    L.advance(2.0)
    assert math.dist(L.ap.position_ned, want) < 0.1


def test_ardupilot_position_only_mask_turns_the_nose_position_yaw_mask_holds_it():
    L = make_link("ardupilot")
    fly_up(L)
    assert go_guided(L, 0.0, 4.0, -5.0)  # 4 m east, yaw ignored: nose east (WP_YAW_BEHAVIOR)
    assert math.degrees(L.ap.kin.yaw) == pytest.approx(90.0, abs=0.5)
    L.setpoint(4.0, 4.0, -5.0, yaw_rad=0.0)  # 0x09F8: yaw north
    assert L.run_until(lambda: math.dist(L.ap.position_ned, (4.0, 4.0, -5.0)) < 0.1, 20)
    L.advance(2)
    assert math.degrees(L.ap.kin.yaw) == pytest.approx(0.0, abs=0.5)


def test_global_int_setpoint_lands_where_the_flat_earth_math_says():
    L = make_link("ardupilot")
    fly_up(L)
    L.command(SET_MODE, 1, 4)
    lat0, lon0 = L.ap.world.origin.lat_deg, L.ap.world.origin.lon_deg
    # 10 m north and 5 m east, by hand: dlat = n / R, dlon = e / (R cos lat).
    R = 6378137.0
    lat = lat0 + math.degrees(10.0 / R)
    lon = lon0 + math.degrees(5.0 / (R * math.cos(math.radians(lat0))))
    L.send(ENC.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8,
                                                     int(round(lat * 1e7)), int(round(lon * 1e7)), 6.0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert L.run_until(lambda: math.dist(L.ap.position_ned, (10.0, 5.0, -6.0)) < 0.1, 30)


def test_px4_offboard_needs_a_fresh_stream_and_fails_safe_when_it_stops():
    L = make_link("px4")
    fly_up(L)
    assert L.command(SET_MODE, 1, 6) == TEMP_REJECTED  # no setpoints yet
    L.setpoint(0.0, 0.0, -5.0)
    L.advance(1.5)  # COM_OF_LOSS_T = 1 s: the stream is stale again
    assert L.command(SET_MODE, 1, 6) == TEMP_REJECTED
    for _ in range(5):
        L.setpoint(3.0, 0.0, -5.0)
        L.advance(0.1)
    assert L.command(SET_MODE, 1, 6) == ACCEPTED
    for _ in range(40):
        L.setpoint(3.0, 0.0, -5.0)
        L.advance(0.1)
    assert L.ap.mode == "OFFBOARD" and math.dist(L.ap.position_ned, (3.0, 0.0, -5.0)) < 0.15
    stopped = L.now
    assert L.run_until(lambda: L.ap.mode != "OFFBOARD", 3.0, step_s=0.02)
    assert L.now - stopped == pytest.approx(1.0, abs=0.1)
    assert L.ap.mode == "AUTO.LOITER"  # COM_OBL_RC_ACT = 0: hold
    fs = L.ap.truth.failsafes[-1]
    assert fs["kind"] == "offboard" and fs["taken"] == "AUTO.LOITER"
    L.advance(1.0)
    assert L.of_type("HEARTBEAT")[-1].system_status == 5  # CRITICAL


@pytest.mark.parametrize("action,mode", [(4, "AUTO.LAND"), (3, "AUTO.RTL")])
def test_px4_offboard_loss_action_follows_com_obl_rc_act(action, mode):
    L = make_link("px4", params=(("COM_OBL_RC_ACT", action),))
    fly_up(L)
    assert go_guided(L, 2.0, 2.0, -5.0)
    assert L.run_until(lambda: L.ap.mode != "OFFBOARD", 3.0)
    assert L.ap.mode == mode


def test_px4_offboard_from_the_ground_lifts_off_toward_the_setpoint():
    L = make_link("px4")
    ready(L)
    for _ in range(5):
        L.setpoint(0.0, 0.0, -4.0)
        L.advance(0.1)
    assert L.command(SET_MODE, 1, 6) == ACCEPTED
    assert L.command(ARM, 1) == ACCEPTED
    assert go_guided(L, 0.0, 0.0, -4.0, 20)


@BOTH
def test_absurd_setpoints_are_rejected(autopilot):
    L = make_link(autopilot)
    fly_up(L)
    assert go_guided(L, 1.0, 1.0, -5.0)
    before = L.ap.truth.counters["setpoints_rejected"]
    for bad in [(math.nan, 0, -5), (math.inf, 0, -5), (1e30, 0, -5), (0, -3.4e38, -5)]:
        L.setpoint(*bad)
    assert L.ap.truth.counters["setpoints_rejected"] - before == 4
    if autopilot == "px4":
        for _ in range(10):
            L.setpoint(1.0, 1.0, -5.0)
            L.advance(0.1)
    else:
        L.advance(1.0)
    assert math.dist(L.ap.position_ned, (1.0, 1.0, -5.0)) < 0.1


# --------------------------------------------------------- modes and land
@BOTH
def test_mode_changes_by_command_and_by_set_mode_message(autopilot):
    L = make_link(autopilot)
    ready(L)
    if autopilot == "ardupilot":
        assert L.command(SET_MODE, 1, 5) == ACCEPTED and L.ap.mode == "LOITER"
        assert L.command(SET_MODE, 1, 99) == FAILED  # no mode 99
        assert L.command(SET_MODE, 0, 5) == UNSUPPORTED  # base_mode without CUSTOM_MODE_ENABLED
        r = L.send(ENC.set_mode_encode(1, 1, 17))
        assert [(m.command, m.result) for m in r] == [(11, ACCEPTED)]  # ArduPilot ACKs SET_MODE with its msg id
        assert L.ap.mode == "BRAKE"
    else:
        assert L.command(SET_MODE, 1, 4, 3) == ACCEPTED and L.ap.mode == "AUTO.LOITER"
        assert L.command(SET_MODE, 1, 4, 0) == TEMP_REJECTED  # AUTO needs a sub mode
        assert L.command(SET_MODE, 1, math.nan) == TEMP_REJECTED
        r = L.send(ENC.set_mode_encode(1, 1, (4 << 16) | (6 << 24)))
        assert [(m.command, m.result) for m in r] == [(176, ACCEPTED)]
        assert L.ap.mode == "AUTO.LAND"


@BOTH
def test_modes_that_need_a_position_are_refused_before_the_estimate(autopilot):
    L = make_link(autopilot)
    L.advance(0.5)
    if autopilot == "ardupilot":
        assert L.command(SET_MODE, 1, 4) == FAILED
        assert L.command(SET_MODE, 1, 9) == ACCEPTED  # LAND needs none
    else:
        assert L.command(SET_MODE, 1, 4, 3) == TEMP_REJECTED
        assert L.command(SET_MODE, 1, 1) == ACCEPTED  # MANUAL


@BOTH
def test_land_then_disarm(autopilot):
    L = make_link(autopilot)
    fly_up(L, 4.0)
    assert L.command(LAND) == ACCEPTED
    assert L.ap.mode == ("LAND" if autopilot == "ardupilot" else "AUTO.LAND")
    L.advance(0.5)
    assert L.of_type("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_LANDING
    assert L.run_until(lambda: not L.ap.armed, 30)
    L.advance(1.1)
    landed = [e for e in L.ap.truth.events if e["kind"] == "landed"][-1]["t"]
    disarmed = [e for e in L.ap.truth.events if e["kind"] == "disarm"][-1]["t"]
    # ArduPilot disarms on land detection in LAND; PX4 after COM_DISARM_LAND = 2 s.
    assert disarmed - landed == pytest.approx(0.0 if autopilot == "ardupilot" else 2.0, abs=0.03)
    # 4 m at LAND_SPEED 0.5 m/s / MPC_LAND_SPEED 0.7 m/s, plus acceleration and land detection (1 s).
    assert L.of_type("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND


@BOTH
def test_rtl_returns_home_and_lands(autopilot):
    L = make_link(autopilot, params=(("RTL_ALT", 800),) if autopilot == "ardupilot" else (("RTL_RETURN_ALT", 8.0),))
    fly_up(L)
    assert go_guided(L, 12.0, -6.0, -5.0)
    assert L.command(RTL) == ACCEPTED
    top = 0.0
    while L.ap.armed and L.now < 120:
        L.advance(0.2)
        top = max(top, -L.ap.position_ned[2])
    assert not L.ap.armed
    assert top == pytest.approx(8.0, abs=0.25)  # climbed to the RTL altitude first
    assert math.dist(L.ap.position_ned, (0.0, 0.0, 0.0)) < 0.35


# --------------------------------------------------------------- failsafes
@BOTH
def test_gcs_heartbeat_loss_triggers_rtl(autopilot):
    params = (("FS_GCS_ENABLE", 1), ("FS_GCS_TIMEOUT", 3)) if autopilot == "ardupilot" else (("NAV_DLL_ACT", 2), ("COM_DL_LOSS_T", 5))
    L = make_link(autopilot)
    fly_up(L)
    for name, value in params:  # enabled in flight, as a ground station would
        assert L.send(ENC.param_set_encode(1, 1, name.encode(), value, 9))[0].param_value == value
    last_hb = L.now
    L.send(ENC.heartbeat_encode(6, 8, 0, 0, 0))
    assert L.run_until(lambda: L.ap.truth.failsafes, 10, step_s=0.02)
    fs = L.ap.truth.failsafes[0]
    assert fs["kind"] == "gcs" and fs["taken"] == ("RTL" if autopilot == "ardupilot" else "AUTO.RTL")
    # (takeoff took longer than the timeout, so the heartbeat sent after it is what counts)
    assert fs["t"] - last_hb == pytest.approx(3.0 if autopilot == "ardupilot" else 5.0, abs=0.03)


def test_gcs_failsafe_off_by_default_and_link_timeouts_scale():
    L = make_link("ardupilot")
    L.send(ENC.heartbeat_encode(6, 8, 0, 0, 0))
    fly_up(L)
    L.advance(20)
    assert not L.ap.truth.failsafes  # FS_GCS_ENABLE = 0, as in ArduPilot
    L2 = make_link("ardupilot", params=(("FS_GCS_ENABLE", 1),), link_timeout_scale=4.0)
    fly_up(L2)
    t0 = L2.now
    L2.send(ENC.heartbeat_encode(6, 8, 0, 0, 0))
    assert L2.run_until(lambda: L2.ap.truth.failsafes, 30, step_s=0.05)
    assert L2.ap.truth.failsafes[0]["t"] - t0 == pytest.approx(20.0, abs=0.1)  # 5 s x 4


@BOTH
@pytest.mark.parametrize("kind", ["radius", "altitude"])
def test_geofence_breach_triggers_rtl(autopilot, kind):
    if autopilot == "ardupilot":
        params = (("FENCE_ENABLE", 1), ("FENCE_TYPE", 3), ("FENCE_RADIUS", 30), ("FENCE_ALT_MAX", 10), ("FENCE_ACTION", 1))
    else:
        params = (("GF_MAX_HOR_DIST", 30), ("GF_MAX_VER_DIST", 10), ("GF_ACTION", 3))
    L = make_link(autopilot, params=params)
    fly_up(L)
    target = (40.0, 0.0, -5.0) if kind == "radius" else (0.0, 0.0, -14.0)
    go_guided(L, *target, max_s=20)
    br = L.ap.truth.fence_breaches
    assert len(br) == 1 and br[0]["kind"] == kind
    if kind == "radius":
        assert br[0]["north"] == pytest.approx(30.0, abs=0.3)
    else:
        assert -br[0]["down"] == pytest.approx(10.0, abs=0.1)
    assert L.ap.mode == ("RTL" if autopilot == "ardupilot" else "AUTO.RTL")


def test_polygon_fence_and_fence_enable_command():
    poly = ((-5.0, -5.0), (-5.0, 5.0), (5.0, 5.0), (5.0, -5.0))
    L = make_link("ardupilot", fence_polygon=poly, params=(("FENCE_TYPE", 4),))
    fly_up(L)
    assert go_guided(L, 0.0, 8.0, -5.0, 15)  # fence disabled (FENCE_ENABLE = 0): no breach
    assert not L.ap.truth.fence_breaches
    assert go_guided(L, 0.0, 0.0, -5.0, 15)
    assert L.command(FENCE, 1) == ACCEPTED
    go_guided(L, 0.0, 8.0, -5.0, 15)
    assert [b["kind"] for b in L.ap.truth.fence_breaches] == ["polygon"]
    assert L.ap.truth.fence_breaches[0]["east"] == pytest.approx(5.0, abs=0.3)
    assert L.ap.mode == "RTL"


@BOTH
def test_low_battery_triggers_the_configured_action(autopilot):
    # A 100 mAh pack at 15 A lasts 24 s; trigger after about 20 % is used.
    if autopilot == "ardupilot":
        params = (("BATT_CAPACITY", 100), ("BATT_LOW_MAH", 80), ("BATT_FS_LOW_ACT", 1), ("BATT_LOW_VOLT", 0))
        want = "LAND"
    else:
        params = (("BAT1_CAPACITY", 100), ("BAT_CRIT_THR", 0.5), ("BAT_LOW_THR", 0.5), ("COM_LOW_BAT_ACT", 1))
        want = "AUTO.RTL"
    L = make_link(autopilot, params=params)
    fly_up(L, 3.0)
    L.run_until(lambda: L.ap.truth.failsafes, 30)
    fs = L.ap.truth.failsafes[0]
    assert fs["kind"] == "battery" and fs["taken"] == want
    # Triggered on the step the threshold was crossed (15 A drains 0.083 mAh per 20 ms step).
    threshold = 0.8 if autopilot == "ardupilot" else 0.5
    assert threshold - 0.001 < fs["remaining"] < threshold


# ------------------------------------------------------------ obstacle, sensors
@BOTH
def test_flying_into_an_obstacle_cell_is_a_crash(autopilot):
    L = make_link(autopilot, obstacle=True)  # cells rows 6-8, cols 7-8; 2 m cells, heading 0
    fly_up(L)
    # Cell (6, 6): north = -12, east = 12.  Its east neighbour (6, 7) is solid.
    assert go_guided(L, -12.0, 12.0, -5.0, yaw_rad=0.0)  # nose north: beams N, E, S, W
    for _ in range(30):  # settle, keeping the setpoint stream alive (PX4)
        L.setpoint(-12.0, 12.0, -5.0, 0.0)
        L.advance(0.1)
    last = {m.orientation: m.current_distance for m in L.of_type("DISTANCE_SENSOR")[-4:]}
    # The solid cell's west edge (col 6.5) is 1 m east; north, south and west are clear within 10 m
    # (max + 1 = 1001 cm) except south: rows 7-8 of col 7 are solid, but not on the beam straight south.
    east = L.ap.position_ned[1]
    assert last == {M.MAV_SENSOR_ROTATION_YAW_90: round((13.0 - east) * 100), M.MAV_SENSOR_ROTATION_NONE: 1001,
                    M.MAV_SENSOR_ROTATION_YAW_180: 1001, M.MAV_SENSOR_ROTATION_YAW_270: 1001}
    for _ in range(50):  # a 10 Hz stream toward (row 6, col 8), through the solid cell (6, 7)
        L.setpoint(-12.0, 16.0, -5.0, 0.0)
        L.advance(0.1)
        if L.ap.crashed:
            break
    assert L.ap.crashed and not L.ap.armed
    c = L.ap.truth.crashes[0]
    assert c["kind"] == "obstacle" and c["cell"] == [6, 7]
    assert c["east"] == pytest.approx(13.0, abs=0.25)  # the cell boundary col 6.5 = 13 m
    stop = L.ap.position_ned
    L.advance(2.0)
    assert L.ap.position_ned == stop
    assert any(m.severity == 0 and "Crash" in m.text for m in L.of_type("STATUSTEXT"))
    assert L.command(ARM, 1) == REFUSED[autopilot]


@BOTH
def test_gas_readings_equal_the_field_at_cell_centres(autopilot):
    from gdm_edge.env import EnvConfig, episode_rng
    from gdm_edge.plume import sample_plume

    seed = 5
    L = make_link(autopilot, seed=seed, gas="B")
    grid = EnvConfig().grid
    field = sample_plume(episode_rng(seed), "moderately_unstable", grid).field(grid)  # independent of the sim
    fly_up(L)
    cells = [(int(i), int(j)) for i, j in zip(*np.unravel_index(np.argsort(field, axis=None)[-2:], field.shape))] + [(0, 3)]
    for i, j in cells:
        n, e = -2.0 * i, 2.0 * j  # heading 0, 2 m cells, origin at home
        assert go_guided(L, n, e, -5.0, 60)
        L.advance(1.0)
        gas = L.of_type("NAMED_VALUE_FLOAT")[-1]
        assert gas.name == "GAS"
        # The vehicle is within 0.1 m of the centre; bound the field's change over 0.1 m (0.05 cell).
        pts = np.array([[i + di, j + dj] for di in (-0.05, 0, 0.05) for dj in (-0.05, 0, 0.05)])
        slack = np.ptp(L.ap.world.plume.concentration(pts)) + 1e-9
        assert gas.value == pytest.approx(field[i, j], abs=slack)


def test_gas_noise_and_lag_are_what_was_configured():
    L = make_link("ardupilot", seed=1, gas_noise_std=0.5, gas_rate_hz=20.0)
    L.advance(30.0)
    r = L.ap.truth.gas
    err = np.array([x["value"] - x["true"] for x in r])
    assert len(err) == 601  # due at 0, 0.05, ..., 30.0 s
    assert abs(err.mean()) < 4 * 0.5 / math.sqrt(len(err))
    assert err.std() == pytest.approx(0.5, rel=0.1)
    # First-order lag: a step of the input reaches 1 - 1/e of it after one time constant.
    ap = make_autopilot(SimConfig(gas_lag_s=2.0))
    s = ap.gas_sensor
    c = ap.world.field
    hot = np.unravel_index(np.argmax(c), c.shape)
    s.step(0.02, 0.0, 0.0)  # starts at the value at home
    start = s._state
    n, e, _ = ap.world.mapping.cell_to_ned(*hot)
    for _ in range(100):  # 2 s
        s.step(0.02, n, e)
    target = ap.world.concentration(n, e)
    assert (s._state - start) / (target - start) == pytest.approx(1 - math.exp(-1), abs=1e-6)


# -------------------------------------------------------- params and streams
@BOTH
def test_parameter_protocol(autopilot):
    L = make_link(autopilot)
    values = L.send(ENC.param_request_list_encode(1, 1))
    assert len(values) == values[0].param_count == len(L.ap.params) >= 20
    assert [v.param_index for v in values] == list(range(len(values)))
    name = "WPNAV_SPEED" if autopilot == "ardupilot" else "MPC_XY_CRUISE"
    new = 300.0 if autopilot == "ardupilot" else 3.0
    r = L.send(ENC.param_set_encode(1, 1, name.encode(), new, M.MAV_PARAM_TYPE_REAL32))
    assert [(v.param_id, v.param_value) for v in r] == [(name, new)]
    old = new
    for bad in (math.nan, math.inf, -5.0, 1e9):
        r = L.send(ENC.param_set_encode(1, 1, name.encode(), bad, M.MAV_PARAM_TYPE_REAL32))
        assert [(v.param_id, v.param_value) for v in r] == [(name, old)]  # refused: the old value comes back
    assert L.send(ENC.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9)) == []
    r = L.send(ENC.param_request_read_encode(1, 1, name.encode(), -1))
    assert r[0].param_value == old
    r = L.send(ENC.param_request_read_encode(1, 1, b"", 0))
    assert r[0].param_index == 0
    # The speed parameter is what the vehicle flies at.
    fly_up(L)
    go_guided(L, 30.0, 0.0, -5.0, 5.0)
    assert max(math.hypot(*L.ap.kin.vel[:2]) for _ in [0]) <= 3.0 + 1e-9
    speeds = [math.hypot(m.vx, m.vy) for m in L.of_type("LOCAL_POSITION_NED")[-20:]]
    assert max(speeds) == pytest.approx(3.0, abs=0.01)


@BOTH
def test_the_longest_range_and_stalest_home_allowed_are_sent(autopilot):
    """The bounds SimConfig and Faults hold them to are what MAVLink carries: DISTANCE_SENSOR's uint16 of cm
    (65535 meaning unknown) with max + 1 cm for "nothing in range", and a home 1e6 m off the ground."""
    L = make_link(autopilot, Faults(stale_home_m=-1e6), range_max_m=655.33)
    ready(L)
    L.advance(2.5)
    assert {(m.max_distance, m.current_distance) for m in L.of_type("DISTANCE_SENSOR")} == {(65533, 65534)}
    assert L.of_type("HOME_POSITION")[-1].z == pytest.approx(-1e6)


@BOTH
def test_an_interval_message_interval_cannot_carry_is_denied(autopilot):
    """MESSAGE_INTERVAL.interval_us is an int32: SET_MESSAGE_INTERVAL of 3e9 us was ACCEPTED, and the
    GET_MESSAGE_INTERVAL after it built a reply that could not be packed (struct.error), which stopped gdm-sim."""
    L = make_link(autopilot)
    assert L.command(511, 33, 3e9) == DENIED  # invalid parameter (MAV_RESULT_DENIED); the rate is unchanged
    r = L.send(ENC.command_long_encode(1, 1, 510, 0, 33, 0, 0, 0, 0, 0, 0))
    assert [m.interval_us for m in r if m.get_type() == "MESSAGE_INTERVAL"] == [100_000]  # 10 Hz, as before
    assert L.command(511, 33, 2e9) == ACCEPTED  # 2000 s fits
    r = L.send(ENC.command_long_encode(1, 1, 510, 0, 33, 0, 0, 0, 0, 0, 0))
    assert [m.interval_us for m in r if m.get_type() == "MESSAGE_INTERVAL"] == [2_000_000_000]


@BOTH
def test_home_is_where_the_estimate_puts_the_vehicle(autopilot):
    """Home was set from the true position, so with --gps-noise the home a client read held none of the
    estimate it flies by; a real autopilot sets it from its EKF, at the first fix and at each arming."""
    L = make_link(autopilot, gps_noise_m=3.0, estimate_offset_down_m=-2.0, seed=4)
    L.advance(2.0)  # to the step the estimate becomes ready in, and home is set: nothing stepped since
    assert L.ap.estimate_ready
    est, true = np.array(L.ap.est_pos()), np.array(L.ap.position_ned)
    assert np.linalg.norm(est[:2] - true[:2]) > 0.1  # the error is there to see
    assert L.ap.home == pytest.approx(est)
    home = L.ap.truth.home
    assert (home["north"], home["east"], home["down"]) == pytest.approx(tuple(est))
    assert (home["true_north"], home["true_east"], home["true_down"]) == pytest.approx(tuple(true))
    L.advance(3.0)
    armable(L)
    assert L.command(ARM, 1) == ACCEPTED  # home again, from the estimate of now
    assert L.ap.home == pytest.approx(np.array(L.ap.est_pos()))
    r = L.send(ENC.command_long_encode(1, 1, 410, 0, 0, 0, 0, 0, 0, 0, 0))
    sent = [m for m in r if m.get_type() == "HOME_POSITION"][0]
    assert (sent.x, sent.y, sent.z) == pytest.approx(tuple(L.ap.est_pos()), abs=1e-5)  # float32


@BOTH
def test_message_intervals_and_requests(autopilot):
    L = make_link(autopilot)
    ready(L)

    def count(kind: str, seconds: float) -> int:
        n0 = len(L.of_type(kind))
        L.advance(seconds)
        return len(L.of_type(kind)) - n0

    # A window of T seconds holds T * rate messages, give or take the one on its edge.
    L.advance(0.1)
    assert count("LOCAL_POSITION_NED", 10.0) in (100, 101)  # 10 Hz default
    assert L.command(511, 32, 50_000) == ACCEPTED  # 20 Hz
    assert count("LOCAL_POSITION_NED", 10.0) in (200, 201)
    assert L.command(511, 32, -1) == ACCEPTED
    assert count("LOCAL_POSITION_NED", 5.0) == 0
    assert L.command(511, 32, 0) == ACCEPTED  # back to the default
    assert count("LOCAL_POSITION_NED", 5.0) in (50, 51)
    assert L.command(511, 999_999, 1000) == FAILED  # no such message
    r = L.send(ENC.command_long_encode(1, 1, 510, 0, 251, 0, 0, 0, 0, 0, 0))
    assert [m.interval_us for m in r if m.get_type() == "MESSAGE_INTERVAL"] == [200_000]  # GAS at 5 Hz
    # REQUEST_DATA_STREAM (legacy): the POSITION group at 2 Hz, then stop EXTRA1 (ATTITUDE).
    L.send(ENC.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 2, 1))
    L.send(ENC.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_EXTRA1, 10, 0))
    assert count("GLOBAL_POSITION_INT", 10.0) in (20, 21)
    assert count("ATTITUDE", 2.0) == 0
    r = L.send(ENC.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert r[1].capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    r = L.send(ENC.command_long_encode(1, 1, 410, 0, 0, 0, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "HOME_POSITION"]
    r = L.send(ENC.timesync_encode(0, 123456789))
    assert r[0].get_type() == "TIMESYNC" and r[0].ts1 == 123456789 and r[0].tc1 > 0
    r = L.send(ENC.ping_encode(42, 7, 0, 0))
    assert (r[0].time_usec, r[0].seq, r[0].target_system, r[0].target_component) == (42, 7, 255, 190)


# ----------------------------------------------------------- vehicle faults
@BOTH
def test_arm_refusal_ignored_mode_change_and_dropped_acks(autopilot):
    L = make_link(autopilot, Faults(refuse_arm=2, ignore_mode_changes=1, drop_acks=1))
    ready(L)
    assert L.command(31999) is None  # the first ACK is dropped
    loiter = (1, 5) if autopilot == "ardupilot" else HOLD
    mode0 = L.ap.mode
    assert L.command(SET_MODE, *loiter) == ACCEPTED and L.ap.mode == mode0  # ACKed, ignored
    assert L.command(SET_MODE, *loiter) == ACCEPTED and L.ap.mode != mode0
    assert L.command(ARM, 1) == REFUSED[autopilot]
    assert L.command(ARM, 1) == REFUSED[autopilot]
    assert L.command(ARM, 1) == ACCEPTED
    assert L.command(ARM, 0) == ACCEPTED
    L.ap.set_faults(Faults(ack_loss=1.0))
    assert L.command(ARM, 1) is None and L.ap.armed  # the command acts, its ACK is lost


@BOTH
def test_lost_commands_do_not_act_and_get_no_ack(autopilot):
    """`lose_commands` loses commands on the way in (of one MAV_CMD id, when given): no ACK and no
    effect, unlike `drop_acks`, whose command acts."""
    L = make_link(autopilot, Faults(lose_commands=2, lose_commands_command=ARM))
    ready(L)
    armable(L)
    assert L.command(ARM, 1) is None and not L.ap.armed  # lost: nothing happened
    assert L.command(31999) is not None  # another command is not counted
    assert L.command(ARM, 1) is None and not L.ap.armed
    assert L.command(ARM, 1) == ACCEPTED and L.ap.armed  # the third copy arrives
    assert L.ap.truth.counters["commands_lost"] == 2
    assert [c["command"] for c in L.ap.truth.commands] == [SET_MODE, 31999, ARM]


@BOTH
def test_no_home_fault(autopilot):
    L = make_link(autopilot, Faults(no_home=True))
    ready(L)
    L.advance(5)
    assert L.command(410) == FAILED
    assert not L.of_type("HOME_POSITION")
    assert L.ap.home is not None  # the autopilot still knows it: RTL works


@BOTH
def test_sensor_nan_and_dropout_windows(autopilot):
    f = Faults(gas_nan=(2.0, 4.0), gas_dropout=(6.0, 8.0), range_nan=(2.0, 4.0), range_dropout=(6.0, 8.0))
    L = make_link(autopilot, f, gas_rate_hz=10.0, obstacle=True)
    L.advance(10.0)
    gas = L.of_type("NAMED_VALUE_FLOAT")
    t = np.array([m.time_boot_ms / 1000 for m in gas])
    v = np.array([m.value for m in gas])
    assert np.isnan(v[(t >= 2.0) & (t < 4.0)]).all() and (np.isnan(v) == ((t >= 2.0) & (t < 4.0))).all()
    assert not ((t >= 6.0) & (t < 8.0)).any() and ((t >= 8.0) & (t < 10.0)).sum() == 20
    ds = L.of_type("DISTANCE_SENSOR")
    td = np.array([m.time_boot_ms / 1000 for m in ds])
    dist = np.array([m.current_distance for m in ds])
    assert (dist[(td >= 2.0) & (td < 4.0)] == 65535).all() and (dist[(td < 2.0)] == 1001).all()  # max + 1: nothing in range
    assert not ((td >= 6.0) & (td < 8.0)).any()


# ------------------------------------------------------------------ signing
def test_signing_rejects_unsigned_and_wrongly_signed_frames():
    key = signing_key("correct horse")
    ap = make_autopilot(SimConfig())
    good = InMemoryLink(ap, key=key, vehicle_key=key)
    ready(good)
    unsigned = LinkCodec(255, 190).encode(ENC.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    wrong = LinkCodec(255, 190, key=signing_key("wrong"), initial_timestamp=10**12).encode(
        ENC.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert good.send_raw(unsigned) == [] and good.send_raw(wrong) == []
    assert not ap.armed
    assert good.vehicle.counters["signature_rejected"] == 2
    assert good.command(ARM, 1) == ACCEPTED and ap.armed
    assert good.received[-1]._signed  # the vehicle signs its replies


# -------------------------------------------------------------- determinism
def _scripted_flight(seed: int, autopilot: str) -> str:
    L = make_link(autopilot, seed=seed, gas_noise_std=0.05, gps_noise_m=0.3, wind_north_m_s=0.5, wind_gust_m_s=0.3)
    fly_up(L, tol=1.5)
    go_guided(L, -4.0, 6.0, -5.0, 15)
    L.command(LAND)
    L.run_until(lambda: not L.ap.armed, 30)
    return L.ap.truth.dumps()


@BOTH
def test_same_seed_and_commands_give_the_same_truth_file(autopilot):
    a = _scripted_flight(11, autopilot)
    assert a == _scripted_flight(11, autopilot)
    import json

    other = json.loads(_scripted_flight(12, autopilot))
    mine = json.loads(a)
    assert other["field"] != mine["field"]
    assert mine["gas_readings"] and mine["trajectory"] and mine["events"]
