"""MavVehicle's reading of command results, on a scripted link (the real link is in test_fly_e2e):
when a command that got no ACK, or a refusal of a retry, still counts as done."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M

from gdm_edge.mavlink_link import ACTED_NO_ACK, NO_ACK, CommandFailed, LinkState
from gdm_edge.vehicle import FlightConfig, MavVehicle


class ScriptedLink:
    """Answers every command with ``result`` after ``sends`` copies; ``effect`` is applied to the
    state when the command is sent (what the vehicle did, whatever the ACK said)."""

    def __init__(self, result: int, sends: int = 1, effect=None):
        self.state = LinkState(position=(0.0, 0.0, 0.0))
        self.result, self.sends, self.effect = result, sends, effect
        self.texts_received = 0
        self.last_command_sends = 0
        self.sent: list[str] = []

    def command(self, cmd, *params, name=None, acted=None, **_):
        self.sent.append(name)
        self.last_command_sends = self.sends
        if self.effect is not None:
            self.effect(self.state)
        return self.result

    def wait(self, pred, timeout_s):
        self.state.t_vehicle_s += timeout_s  # the vehicle's clock runs while we wait
        return bool(pred(self.state))

    def check_link(self):
        pass

    def mode_is(self, mode):
        return True

    def refusal(self, command, result, texts_before):
        return CommandFailed(command, result)


def climbing(s: LinkState) -> None:
    s.landed_state = M.MAV_LANDED_STATE_TAKEOFF


def armed(s: LinkState) -> None:
    s.armed = True


def vehicle(link: ScriptedLink) -> MavVehicle:
    return MavVehicle(link, FlightConfig(), gas_source=object())


@pytest.mark.parametrize("result,sends,effect,goes_on", [
    (M.MAV_RESULT_ACCEPTED, 1, climbing, True),
    (ACTED_NO_ACK, 1, climbing, True),  # the climb seen while waiting for an ACK that never came
    (M.MAV_RESULT_FAILED, 2, climbing, True),  # a retry refused because the first copy started the climb
    (M.MAV_RESULT_FAILED, 2, None, False),  # refused, and nothing happened: a real refusal
    (M.MAV_RESULT_FAILED, 1, climbing, False),  # refused at the first copy: never "accepted" by telemetry
    (NO_ACK, 4, None, False),
])
def test_takeoff_result_read_with_the_vehicles_state(result, sends, effect, goes_on):
    link = ScriptedLink(result, sends, effect)
    v = vehicle(link)
    if goes_on:
        v._takeoff(0, 0, 0, 0, 0, 0, 10)
    else:
        with pytest.raises(CommandFailed, match="takeoff refused"):
            v._takeoff(0, 0, 0, 0, 0, 0, 10)
    assert link.sent == ["takeoff"]


@pytest.mark.parametrize("result,effect,goes_on", [
    (M.MAV_RESULT_ACCEPTED, armed, True),
    (ACTED_NO_ACK, armed, True),
    (NO_ACK, None, False),
    (M.MAV_RESULT_FAILED, None, False),
    (M.MAV_RESULT_ACCEPTED, None, False),  # accepted, but the HEARTBEAT never shows it armed
])
def test_arm_result_read_with_the_heartbeat(result, effect, goes_on):
    v = vehicle(ScriptedLink(result, 1, effect))
    if goes_on:
        v._arm()
    else:
        with pytest.raises(CommandFailed, match="arm refused"):
            v._arm()
    # an arm the autopilot accepted (or was seen acting) may have armed it, HEARTBEAT or not
    assert v.flown is (result in (M.MAV_RESULT_ACCEPTED, ACTED_NO_ACK))


@pytest.mark.parametrize("how", ["land", "rtl"])
def test_the_setpoint_stream_holds_until_the_landing_command_is_answered(how):
    """PX4 in OFFBOARD counts a stream that stops for COM_OF_LOSS_T (1 s) as lost and acts on its own
    failsafe: while the LAND (RTL) command and its retries wait, the stream holds the vehicle where it
    is, heading along the grid; it stops once the command is answered. (Before, it stopped first.)"""
    streaming = []

    class Link(ScriptedLink):
        commanding = True
        setpoint = None

        def goto(self, n, e, d, yaw):
            self.setpoint = (n, e, d, yaw)

        def command(self, cmd, *params, name=None, acted=None, **_):
            streaming.append((name, self.setpoint))
            return super().command(cmd, *params, name=name, acted=acted)

    link = Link(M.MAV_RESULT_ACCEPTED)
    link.state.position = (3.0, -2.0, -5.0)
    v = MavVehicle(link, FlightConfig(yaw_deg=90.0), gas_source=object())
    v.in_control_mode = "OFFBOARD"
    v.finish(how)
    assert streaming == [(how, (3.0, -2.0, -5.0, pytest.approx(1.5707963)))]
    assert link.setpoint is None


@pytest.mark.parametrize("climbed, on_ground", [(0.0, True), (3.0, False)])
def test_a_disarm_while_in_control_is_told_apart_by_whether_the_vehicle_ever_left_the_ground(climbed, on_ground):
    """An auto-disarm before the climb began is no crash; a disarm after climbing is one, even when the
    position (or the landed state) already reads the ground by the time the disarm is heard."""
    from gdm_edge.vehicle import Disarmed

    link = ScriptedLink(M.MAV_RESULT_ACCEPTED)
    link.stop_commanding = lambda: None
    link.state.armed = True
    v = vehicle(link)
    v.ground_down_m, v.in_control_mode = 0.0, "GUIDED"
    link.state.position = (0.0, 0.0, -climbed)
    v.guard()  # armed: nothing; the climb is noted
    link.state.position, link.state.armed = (0.0, 0.0, 0.0), False
    with pytest.raises(Disarmed) as e:
        v.guard()
    assert e.value.on_ground is on_ground and ("on the ground" in str(e.value)) is on_ground
    assert v.in_control_mode is None and not v.armed  # nothing to land


class FlyingLink(ScriptedLink):
    """A link whose vehicle follows ``path(t)`` (NED position, or None once it disarmed) on the vehicle's
    clock, which runs in 0.1 s ticks while gdm-fly waits."""

    commanding, setpoint = False, None

    def __init__(self, path):
        super().__init__(M.MAV_RESULT_ACCEPTED)
        self.path, self.state.armed = path, True
        self.state.position = path(0.0)

    def wait(self, pred, timeout_s):
        for _ in range(max(1, round(timeout_s / 0.1))):
            s = self.state
            s.t_vehicle_s += 0.1
            p = self.path(s.t_vehicle_s)
            s.armed = p is not None
            if p is not None:  # a new position sample, and the velocity it implies
                s.velocity = tuple((b - a) / 0.1 for a, b in zip(s.position, p))
                s.position, s.position_t = p, s.t_vehicle_s
            if pred(s):
                return True
        return False

    def goto(self, *setpoint):
        pass


def _descent(rate, start=5.0, hover=0.0):
    """Hover ``hover`` s at ``start`` m, then descend at ``rate`` m/s; disarmed on the ground."""
    return lambda t: (0.0, 0.0, -start + rate * max(0.0, t - hover)) if start - rate * max(0.0, t - hover) > 0 else None


def _rtl(t, climb_s=8.0, ret_s=40.0, loiter_s=5.0):
    """ArduPilot-like RTL from 40 m east of home at 5 m: climb to 15 m, fly home at 1 m/s, hover, land at 0.5 m/s."""
    if t < climb_s:
        return (0.0, 40.0, -5.0 - 10.0 * t / climb_s)
    if t < climb_s + ret_s:
        return (0.0, 40.0 * (1 - (t - climb_s) / ret_s), -15.0)
    return _descent(0.5, 15.0, climb_s + ret_s + loiter_s)(t)


@pytest.mark.parametrize("how, path, landed, waited", [
    ("land", _descent(0.1), True, 50.0),  # 50 s of slow descent: waited for, although 5× the window
    ("land", _descent(0.0), False, 10.0),  # hovering: 10 s without progress, then no more waiting
    ("land", _descent(0.5, hover=9.0), True, 19.0),  # a pause shorter than the window, then down
    ("land", _descent(0.5, hover=11.0), False, 10.0),  # a pause longer than it
    ("land", lambda t: (0.0, 0.0, -5.0 + 0.3 * math.sin(7 * t)), False, 10.0),  # jitter is no progress
    ("rtl", _rtl, True, 83.0),  # climb 8 s, home 40 s, hover 5 s, down 30 s: each pause inside the window
    ("rtl", lambda t: _rtl(t, climb_s=30.0), False, 10.0),  # still climbing when the window runs out
    ("land", lambda t: _rtl(t, climb_s=0.01), False, 10.0),  # flying home is no progress of a LAND
])
def test_the_landing_is_waited_for_while_it_comes_lower_or_closer_to_home(how, path, landed, waited):
    """`land_timeout_s` (10 s here) bounds the time without progress, not the whole landing: a slow
    descent or a long RTL home is waited for to the disarm (before: given up at 10 s and called
    not landed); a vehicle that hovers or climbs, or only jitters, is given up on after the window."""
    link = FlyingLink(path)
    v = MavVehicle(link, FlightConfig(land_timeout_s=10.0, end_action=how), gas_source=object())
    v.takeoff_ne = (0.0, 0.0)
    assert v.finish(how) is landed
    assert v.landing_wait_s == pytest.approx(waited, abs=0.35)


@pytest.mark.parametrize("path, reached", [
    (lambda t: (0.0, 0.0, -min(100.0, 1.0 * t)), True),  # 100 s of climb at 1 m/s: waited for, although over the window
    (lambda t: (0.0, 0.0, -min(3.0, 1.0 * t)), False),  # stalled at 3 m
    (lambda t: (0.0, 0.0, -min(3.0, 1.0 * t) - 0.3 * math.sin(7 * t)), False),  # stalled, jittering
])
def test_the_climb_is_waited_for_while_it_climbs(path, reached):
    """`takeoff_timeout_s` (60 s) bounds the time without climbing 0.5 m higher, not the whole climb:
    a climb to 100 m at 1 m/s is waited for (before: "altitude not reached within 60 s", and a landing)."""
    link = FlyingLink(path)
    v = MavVehicle(link, FlightConfig(altitude_m=100.0), gas_source=object())
    if reached:
        v._wait_altitude(-100.0)
        assert link.state.t_vehicle_s == pytest.approx(99.5, abs=0.2)
    else:
        with pytest.raises(CommandFailed, match="60 s without climbing 0.5 m"):
            v._wait_altitude(-100.0)
        assert link.state.t_vehicle_s == pytest.approx(63.0, abs=0.5)


@pytest.mark.parametrize("path, reached, t_end", [
    (lambda t: (0.0, min(30.0, 0.5 * t), -5.0), True, 60.0),  # 30 m at 0.5 m/s: 60 s, waited for
    (lambda t: (0.0, min(10.0, 0.5 * t), -5.0), False, 40.0),  # stuck 20 m short from t = 20 s
    (lambda t: (0.0, 30.0 + 0.3 * math.sin(7 * t), -5.0), False, 20.0),  # there but never settles: jitter
])
def test_a_move_is_waited_for_while_it_closes_in(path, reached, t_end):
    """`arrival_timeout_s` (20 s) bounds the time without coming 0.5 m closer to the cell, not the whole
    move: a 30 m move at 0.5 m/s is waited for (before: not reached at 20 s, retried, then the mission
    held and landed); a vehicle stuck short of it, or one that never settles there, is given up on."""
    link = FlyingLink(path)
    v = MavVehicle(link, FlightConfig(), gas_source=object())
    assert v.goto(0.0, 30.0, -5.0, 0.0) is reached
    assert link.state.t_vehicle_s == pytest.approx(t_end, abs=0.5)


@pytest.mark.parametrize("refused", [False, True])
def test_px4_arms_in_hold_so_no_stick_input_is_needed(refused):
    """PX4 (1.14 on, PR #20695) denies an arm with no RC or joystick in Position, its boot mode, and the
    other modes that need sticks; Hold needs none. gdm-fly switches to Hold (AUTO.LOITER, confirmed by
    the HEARTBEAT in ``set_mode``) before the arm; a refused switch ends it with nothing armed.
    (Before, it armed in the boot mode.)"""
    calls = []

    class Link(ScriptedLink):
        def set_mode(self, mode):
            calls.append(f"mode {mode}")
            if refused:
                raise CommandFailed(f"mode {mode}", "refused by the autopilot: MAV_RESULT_TEMPORARILY_REJECTED")

        def command(self, cmd, *params, name=None, acted=None, **_):
            calls.append(name)
            return super().command(cmd, *params, name=name, acted=acted)

    link = Link(M.MAV_RESULT_ACCEPTED, effect=armed)
    link.state.altitude_amsl_m, link.state.autopilot = 488.0, "px4"
    v = vehicle(link)

    class Climbing(Exception):
        pass

    def climb(z_target):  # the climb and what follows are test_fly_e2e's
        raise Climbing

    v._wait_altitude = climb
    with pytest.raises(CommandFailed if refused else Climbing, match="mode LOITER" if refused else None):
        v._px4_takeoff()
    assert calls == (["mode LOITER"] if refused else ["mode LOITER", "arm", "takeoff"]), calls
    assert v.flown is not refused
