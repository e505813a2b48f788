"""What the mission asks of a vehicle, for a real autopilot over MAVLink and for a dry run.

``MavVehicle`` drives ArduPilot Copter (GUIDED → arm → NAV_TAKEOFF → position
setpoints → LAND) or PX4 (Hold → arm → NAV_TAKEOFF → a continuous setpoint
stream → OFFBOARD → LAND) through ``gdm_edge.mavlink_link.MavLink``. ``DryRunVehicle``
teleports on the simulated grid with no MAVLink at all, for rehearsal.

Timeouts of flight phases are measured on the vehicle's clock (the
``time_boot_ms`` of its messages), so a simulator running faster than real
time and a real vehicle are judged alike; link loss is measured in wall time.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from gdm_edge.errors import GdmError
from gdm_edge.mavlink_link import (ACTED_NO_ACK, PX4, SIGNING_HINT, CommandFailed, LinkLost, LinkState, MavLink, mavlink,
                                    mode_name, result_name)

log = logging.getLogger(__name__)

# DISTANCE_SENSOR orientation (MAV_SENSOR_ROTATION) of each grid action when the
# vehicle's nose points along the grid's UP axis: UP forward, DOWN back, LEFT left, RIGHT right.
ACTION_SENSOR_ORIENTATION = (
    mavlink.MAV_SENSOR_ROTATION_NONE,
    mavlink.MAV_SENSOR_ROTATION_YAW_180,
    mavlink.MAV_SENSOR_ROTATION_YAW_270,
    mavlink.MAV_SENSOR_ROTATION_YAW_90,
)


class PilotTakeover(GdmError):
    """The flight mode left GUIDED/OFFBOARD: someone else has control."""


class AutopilotFailsafe(PilotTakeover):
    """The flight mode left GUIDED/OFFBOARD while the autopilot reports a failsafe (HEARTBEAT
    ``system_status`` CRITICAL or EMERGENCY: ArduPilot while any failsafe is triggered, PX4 while
    ``vehicle_status.failsafe``): the autopilot took control itself (battery, fence, link ...)."""


FAILSAFE_STATES = (mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY)
FENCE_TEXT_S = 5.0
"""A mode change within this many vehicle-seconds of a "Fence Breached" STATUSTEXT is the fence's action."""


class Disarmed(GdmError):
    """The vehicle disarmed while gdm-fly had it (a kill switch, a ground station's force-disarm, a
    crash; on the ground, an auto-disarm before the climb began): nothing is left to command or to land."""

    def __init__(self, message: str, on_ground: bool):
        super().__init__(message)
        self.on_ground = on_ground

    def __reduce__(self):
        return type(self), (str(self), self.on_ground)


class NotFlown(GdmError):
    """A vehicle gdm-fly must not arm: the mission ends before anything is armed, with ``outcome``."""

    outcome = "not_flown"


class AlreadyArmed(NotFlown):
    """The vehicle was armed before gdm-fly sent anything (a pilot flying it, or armed on the ground):
    gdm-fly arms and takes off itself, from the ground, and does not take a vehicle over."""

    outcome = "already_armed"


class UnsupportedVehicle(NotFlown):
    """The HEARTBEAT names a vehicle that is no multirotor or helicopter (a plane, a rover, a boat, a
    VTOL ...): ArduPilot's Copter mode numbers mean other modes on its other firmwares (Copter's
    GUIDED, 4, is Rover's HOLD and Plane's ACRO), and a position-setpoint hover is a rotorcraft's."""

    outcome = "unsupported_vehicle"


class NoGasReadings(NotFlown):
    """No gas reading of the configured name (NAMED_VALUE_FLOAT ``--gas-name``, or the serial sensor's
    key) came before arming: the whole mission would log nothing but missing samples."""

    outcome = "no_gas_readings"


ROTORCRAFT = frozenset(getattr(mavlink, f"MAV_TYPE_{n}") for n in (
    "QUADROTOR", "COAXIAL", "HELICOPTER", "HEXAROTOR", "OCTOROTOR", "TRICOPTER", "DODECAROTOR", "DECAROTOR",
    "GENERIC_MULTIROTOR") if hasattr(mavlink, f"MAV_TYPE_{n}"))
"""HEARTBEAT types gdm-fly flies: the multirotors and helicopters of ArduCopter and PX4's multicopter."""


def mav_type_name(mav_type: int | None) -> str:
    e = mavlink.enums["MAV_TYPE"].get(mav_type) if mav_type is not None else None
    return e.name if e is not None else f"MAV_TYPE {mav_type}"


class BatteryLow(GdmError):
    """The reported battery charge is below the reserve (before take-off, or in flight)."""


@dataclass(frozen=True)
class FlightConfig:
    altitude_m: float = 5.0
    """Flight altitude above the take-off point."""
    arrival_tolerance_m: float = 0.4
    """Arrived when closer than this to the setpoint ..."""
    arrival_speed_m_s: float = 0.3
    """... and slower than this ..."""
    arrival_samples: int = 3
    """... for this many consecutive position samples."""
    arrival_yaw_tolerance_deg: float = 10.0
    """... and heading within this of the grid's (when the autopilot reports its heading), so the
    sample and the range sensors' directions are taken with the nose along the grid's UP axis."""
    arrival_timeout_s: float = 20.0
    """Vehicle-clock seconds the flight to a cell may go without coming ``PROGRESS_M`` closer to it
    than ever before the cell counts as not reached (a long move at a slow speed is waited for)."""
    dwell_s: float = 1.0
    """Vehicle-clock seconds of gas sampling per cell (readings averaged)."""
    gas_retries: int = 2
    """Extra dwells when no finite gas reading arrived; then the sample is missing."""
    gas_max: float = 1e6
    """Readings above this (or negative) are invalid."""
    gas_wait_s: float = 5.0
    """Vehicle-clock seconds to wait before arming for a first gas reading of the configured name;
    with none, nothing is armed (``NoGasReadings``). 0: no check (a sensor powered only once armed)."""
    yaw_deg: float = 0.0
    """The heading the mission flies: the grid's UP axis (``GridMapping.yaw_deg``)."""
    takeoff_timeout_s: float = 60.0
    """Vehicle-clock seconds the climb to altitude may go without coming ``PROGRESS_M`` higher
    than ever before gdm-fly calls the take-off failed (and lands)."""
    land_timeout_s: float = 90.0
    """Vehicle-clock seconds the landing (or RTL) at the end may go without progress before gdm-fly
    stops waiting for the disarm: progress is coming ``PROGRESS_M`` closer to the take-off point
    (RTL) than ever since the command, or that much lower than ever since then (``_wait_landed``).  A
    slow descent, or a long RTL home, is waited for as long as it goes on; a vehicle hovering where
    it is, or climbing, is given up on after this long."""
    obstacle_range_m: float | None = None
    """A range reading below this blocks that direction (default 1.5 × cell size)."""
    end_action: str = "land"
    """'land' or 'rtl' at the end of the mission (and on Ctrl-C)."""
    battery_reserve_pct: float = 25.0
    """No take-off below this battery charge (SYS_STATUS battery_remaining), and the mission ends
    (land or RTL) when the charge falls below it; 0 turns the check off."""


PROGRESS_M = 0.5
"""How much closer to the take-off point horizontally (RTL), or lower, than before the vehicle must
come for its landing to count as under way (``FlightConfig.land_timeout_s``); how much higher than
ever for its climb to (``FlightConfig.takeoff_timeout_s``); and how much closer to a cell's setpoint
for its move to (``FlightConfig.arrival_timeout_s``)."""


def _new_low(measure):
    """A ``progressed(state)`` for ``MavVehicle._wait_progressing``: True when ``measure(position)``
    comes ``PROGRESS_M`` below its lowest value so far (the first position only sets it)."""
    low = [math.inf]

    def progressed(st: LinkState) -> bool:
        if st.position is None:
            return False
        m = measure(st.position)
        if low[0] == math.inf or m < low[0] - PROGRESS_M:
            first, low[0] = low[0] == math.inf, m
            return not first
        return False

    return progressed


def _angle_deg(a: float, b: float) -> float:
    """The smaller angle between two compass directions, degrees."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


class MavVehicle:
    def __init__(self, link: MavLink, cfg: FlightConfig, gas_source=None):
        from gdm_edge.gas_source import MavlinkGasSource

        self.link, self.cfg = link, cfg
        self.gas = gas_source or MavlinkGasSource(link)
        self.in_control_mode: str | tuple[str, ...] | None = None
        """The flight mode(s) gdm-fly holds the vehicle in; any other is someone else's (None: not guarded)."""
        self.autopilot = link.state.autopilot
        self.took_off = False
        self.ground_down_m: float | None = None
        """NED down of the vehicle on the ground when it took off: the mission's altitude is above it."""
        self.takeoff_ne: tuple[float, float] | None = None
        """NED north, east of the take-off point: where an RTL flies home to (the arming point)."""
        self.landing_wait_s = 0.0
        """Vehicle seconds ``finish`` waited for the disarm."""
        self.flown = False
        """gdm-fly armed the vehicle, or may have: the autopilot accepted our arm command (or telemetry
        showed it acted), whether or not a HEARTBEAT then said armed (it stays True once landed). False
        until then: whatever the mission ends with, nothing of ours has it armed or airborne."""
        self.arm_unseen = False
        """The autopilot accepted our arm command (or telemetry showed it acting) and no HEARTBEAT has said
        armed since: it may sit armed on the ground, props spinning, with nothing to land (``disarm_unseen``)."""
        self._max_height = 0.0  # the most it has climbed above that, while guarded

    @property
    def armed(self) -> bool:
        """Whether the mission must land the vehicle before it ends: it took off, or the
        autopilot's HEARTBEAT says armed (a take-off that failed or was interrupted after arming)."""
        return self.took_off or self.link.state.armed

    # -- guards -------------------------------------------------------------
    def guard(self) -> None:
        """Raise LinkLost, Disarmed or PilotTakeover; called on every wait tick."""
        self.link.check_link()
        if not self.in_control_mode:
            return
        st = self.link.state
        if self.ground_down_m is not None and st.position is not None:
            self._max_height = max(self._max_height, self.ground_down_m - st.position[2])
        if not st.armed:  # in control means armed: only the landing at the end (out of control) disarms
            self.link.stop_commanding()
            self.in_control_mode = None
            self.took_off = False  # nothing to land: no LAND goes to a disarmed vehicle
            # never off the ground (a crash reads on-ground by the time its disarm is heard: not that)
            if self._max_height < 0.5:
                raise Disarmed("the vehicle disarmed on the ground (an auto-disarm before the climb began, or a "
                               "ground station's disarm); no more commands", on_ground=True)
            what = "in an emergency (system status EMERGENCY)" if st.system_status == mavlink.MAV_STATE_EMERGENCY else \
                "(a kill switch, a ground station's force-disarm, or a crash)"
            raise Disarmed(f"the vehicle disarmed in flight {what}; no more commands", on_ground=False)
        modes = (self.in_control_mode,) if isinstance(self.in_control_mode, str) else self.in_control_mode
        if not any(self.link.mode_is(m) for m in modes):
            self.link.stop_commanding()
            self.in_control_mode = None
            # ArduCopter's fence breach leaves the status ACTIVE: its "Fence Breached" text, just before, says it
            fence = next((m.text for m in reversed(st.statustext) if "fence breach" in m.text.lower()
                          and st.t_vehicle_s - m.t_vehicle_s <= FENCE_TEXT_S), None)
            if st.system_status in FAILSAFE_STATES or fence:
                said = fence or next((m.text for m in reversed(st.statustext) if "failsafe" in m.text.lower()), None)
                raise AutopilotFailsafe(
                    f"the autopilot changed the flight mode to {mode_name(self.autopilot, st.custom_mode)} in a failsafe "
                    f"(system status {st.system_status}{f': {said!r}' if said else ''}); yielding control")
            raise PilotTakeover(f"flight mode changed to {mode_name(self.autopilot, st.custom_mode)} by someone else; "
                                "yielding control")

    def _wait_vehicle(self, pred, timeout_vehicle_s: float) -> bool:
        """Wait on the vehicle's clock (wall time bounds it too, at 1:1, for a stalled clock)."""
        return self._wait_progressing(pred, timeout_vehicle_s, lambda st: False)

    def _wait_progressing(self, pred, window_s: float, progressed) -> bool:
        """Wait until ``pred(state)``, for as long as ``progressed(state)`` (called on every state update;
        True when the vehicle has made progress towards it) keeps saying so at least every
        ``window_s`` vehicle seconds (never: ``window_s`` in all).  Wall time bounds each such window
        too, at 1:1, for a stalled clock."""
        s = self.link.state
        mark = {"t": s.t_vehicle_s, "wall": time.monotonic()}

        def done(st: LinkState) -> bool:
            if progressed(st):
                mark["t"], mark["wall"] = st.t_vehicle_s, time.monotonic()
            return pred(st) or st.t_vehicle_s - mark["t"] > window_s

        while time.monotonic() < mark["wall"] + max(window_s, 1.0) * 2 + 5:
            self.guard()
            if self.link.wait(done, 0.1):
                break
        return pred(s)

    def _wait_landed(self, home: tuple[float, float] | None) -> bool:
        """Wait for the disarm after a LAND or RTL while the landing makes progress (coming
        ``PROGRESS_M`` closer to ``home`` horizontally than ever since the call, or lower than ever
        since the call or since it last came closer); False once ``land_timeout_s`` vehicle seconds pass
        without any.  ``landing_wait_s`` is set to the vehicle seconds waited."""
        s = self.link.state
        t0 = s.t_vehicle_s
        mark = {"down": -math.inf, "dist": math.inf}

        def progressed(st: LinkState) -> bool:
            if st.position is None:
                return False
            n, e, d = st.position
            dist = math.hypot(n - home[0], e - home[1]) if home is not None else math.inf
            if mark["down"] == -math.inf:  # where the landing starts from: no progress yet
                mark["down"], mark["dist"] = d, dist
                return False
            # Closer to home than ever, or lower than ever since then: an RTL climbs to its return altitude
            # (no progress), flies home (progress, each step resetting the height to beat: the return
            # altitude), then descends (progress).  The distance to beat only ratchets down, and the height
            # only down between two such steps, so hovering with position noise a fraction of the 0.5 m
            # makes a few progress events at most: the wait ends.
            closer = dist < mark["dist"] - PROGRESS_M
            if closer or d > mark["down"] + PROGRESS_M:
                mark["down"] = d
                mark["dist"] = dist if closer else mark["dist"]
                return True
            return False

        try:
            return self._wait_progressing(lambda st: not st.armed, self.cfg.land_timeout_s, progressed)
        finally:
            self.landing_wait_s = s.t_vehicle_s - t0

    def position(self) -> tuple[float, float, float]:
        p = self.link.state.position
        return (math.nan, math.nan, math.nan) if p is None else p

    def battery_pct(self) -> int | None:
        return self.link.state.battery_pct

    def battery_low(self) -> bool:
        """The reported charge is below the reserve (never when unreported or the check is off)."""
        pct = self.link.state.battery_pct
        return pct is not None and pct < self.cfg.battery_reserve_pct

    def battery_message(self) -> str:
        return f"battery at {self.link.state.battery_pct} %, below the {self.cfg.battery_reserve_pct:g} % reserve"

    def vehicle_time(self) -> float:
        return self.link.state.t_vehicle_s

    def take_messages(self) -> list:
        """The autopilot's STATUSTEXTs since the last call."""
        return self.link.take_texts()

    # -- phases ---------------------------------------------------------------
    def prepare(self) -> tuple[float, float, float]:
        """Streams, mode, arm, take off. Returns the NED position after take-off. A failure on a link
        that sends unsigned frames to a signing autopilot says so (the likely cause)."""
        try:
            return self._prepare()
        except CommandFailed as e:
            if not self.link.unsigned_to_a_signer:
                raise
            raise CommandFailed(e.command, f"{e.result}; {SIGNING_HINT}") from e

    def _prepare(self) -> tuple[float, float, float]:
        L = self.link
        if L.state.mav_type is not None and L.state.mav_type not in ROTORCRAFT | {mavlink.MAV_TYPE_GENERIC}:
            raise UnsupportedVehicle(
                f"the vehicle is a {mav_type_name(L.state.mav_type)} (its HEARTBEAT's type): gdm-fly flies multirotors "
                "and helicopters (ArduCopter, PX4 multicopter) only; nothing was commanded")
        if L.state.armed:  # the HEARTBEAT's: someone else's flight (its mode, its altitude) is not ours to take
            where = {mavlink.MAV_LANDED_STATE_ON_GROUND: "on the ground", mavlink.MAV_LANDED_STATE_IN_AIR: "in the air",
                     mavlink.MAV_LANDED_STATE_TAKEOFF: "taking off", mavlink.MAV_LANDED_STATE_LANDING: "landing"
                     }.get(L.state.landed_state)
            raise AlreadyArmed(f"the vehicle is already armed{f' ({where})' if where else ''}, in "
                               f"{mode_name(self.autopilot, L.state.custom_mode)}: "
                               "gdm-fly arms and takes off from the ground itself and does not take over a flight; "
                               f"{'disarm' if where == 'on the ground' else 'land and disarm'} it, then start gdm-fly. "
                               "Nothing was commanded")
        streams = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20), (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2),
                   (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5), (mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, 10),
                   (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2))
        answered = [L.request_interval(msg_id, hz) >= 0 for msg_id, hz in streams]
        if not any(answered) and L.unsigned_to_a_signer:
            # a signing autopilot that ignores this unsigned link answers nothing: stop here rather than
            # wait out every retry of the mode change and the arm (prepare() adds the cause)
            raise CommandFailed("stream request", f"no COMMAND_ACK to any of the {len(streams)} SET_MESSAGE_INTERVAL "
                                "requests")
        if not L.wait(lambda s: s.position is not None, 10.0):
            raise CommandFailed("stream request", "no LOCAL_POSITION_NED received")
        if self.cfg.battery_reserve_pct > 0:
            if not L.wait(lambda s: s.battery_pct is not None, 3.0):
                log.warning("no battery charge reported (SYS_STATUS): the %.0f %% reserve is not enforced",
                            self.cfg.battery_reserve_pct)
            elif self.battery_low():
                raise BatteryLow(self.battery_message())
        self._check_gas()
        if self.autopilot == PX4:
            self._px4_takeoff()
        else:
            self._ardupilot_takeoff()
        self.took_off = True
        return self.position()

    def _check_gas(self) -> None:
        """Refuse to arm when no gas reading of the configured name comes within ``gas_wait_s``."""
        if self.cfg.gas_wait_s <= 0:
            return
        # a number: a sensor sending only its error value (or a wrong baud rate's garbage) maps nothing
        if self._wait_vehicle(lambda st: any(math.isfinite(r.value) for r in self.gas.readings_since(-math.inf)),
                              self.cfg.gas_wait_s):
            return
        raise NoGasReadings(f"no gas reading that is a number in {self.cfg.gas_wait_s:g} s before arming: {self.gas.describe_silence()}; "
                            "nothing was armed (--gas-wait 0 flies without this check)")

    def _arm(self) -> None:
        n0 = self.link.texts_received
        res = self.link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, name="arm", acted=lambda s: s.armed)
        if res not in (mavlink.MAV_RESULT_ACCEPTED, ACTED_NO_ACK):
            raise self.link.refusal("arm", result_name(res), n0)
        # accepted (or seen acting): it may be armed now even if no HEARTBEAT says so (a lossy link)
        self.flown = self.arm_unseen = True
        if not self.link.wait(lambda s: s.armed, 5.0):
            how = "accepted" if res == mavlink.MAV_RESULT_ACCEPTED else "seen acting with no COMMAND_ACK"
            raise CommandFailed("arm", f"{how}, but not armed according to the HEARTBEAT within 5 s "
                                       "(it may be armed all the same: watch the vehicle)")
        self.arm_unseen = False

    def disarm_unseen(self) -> str:
        """A disarm, not forced, of a vehicle whose arm was accepted but never seen (``arm_unseen``): it may
        be armed on the ground. Both autopilots refuse a disarm that is not forced in the air, so it cannot
        drop a flying vehicle. One retry: a few seconds at most. What came of it, in words (raises nothing
        but KeyboardInterrupt)."""
        what = "a disarm (not forced) was sent"
        try:
            res = self.link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, name="disarm", retries=1)
        except LinkLost as e:
            return f"{what}, but the link was lost before any answer ({e}): watch the vehicle"
        self.arm_unseen = res != mavlink.MAV_RESULT_ACCEPTED
        return f"{what} and accepted" if not self.arm_unseen else f"{what}: {result_name(res)}; watch the vehicle"

    def _takeoff(self, *params: float) -> None:
        """NAV_TAKEOFF.  On a lossy link the first copy can start the climb while its ACK is lost;
        the retry then meets a vehicle no longer on the ground and is refused, or every ACK is lost.
        The take-off under way (EXTENDED_SYS_STATE says taking off or in the air, or the vehicle has
        climbed 0.3 m) counts as accepted: seen while waiting for an ACK, or after a retry's refusal."""
        L = self.link
        z0 = self.position()[2]
        n0 = L.texts_received

        def under_way(s: LinkState) -> bool:
            return s.landed_state in (mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_IN_AIR) or (
                s.position is not None and s.position[2] < z0 - 0.3)

        res = L.command(mavlink.MAV_CMD_NAV_TAKEOFF, *params, name="takeoff", acted=under_way)
        if res in (mavlink.MAV_RESULT_ACCEPTED, ACTED_NO_ACK):
            return
        if res >= 0 and L.last_command_sends > 1:
            if self._wait_vehicle(under_way, 2.0):
                log.info("takeoff: %s to a retried command, but the vehicle is taking off (the first ACK was lost)",
                         result_name(res))
                return
        raise L.refusal("takeoff", result_name(res), n0)

    def _wait_altitude(self, z_target: float) -> None:
        """Wait for the take-off's altitude while the climb goes on: ``takeoff_timeout_s`` bounds the time
        without climbing ``PROGRESS_M`` higher than ever, not the whole climb (a slow climb to a
        high altitude is waited for; a stalled one is not)."""
        climbed = _new_low(lambda pos: pos[2])  # NED down: higher is lower
        if not self._wait_progressing(lambda s: s.position is not None and abs(s.position[2] - z_target) < 0.5,
                                      self.cfg.takeoff_timeout_s, climbed):
            raise CommandFailed("takeoff", f"altitude not reached: {self.cfg.takeoff_timeout_s:.0f} s without "
                                f"climbing {PROGRESS_M:g} m")

    def _ardupilot_takeoff(self) -> None:
        L = self.link
        L.set_mode("GUIDED")
        self._arm()
        z0 = self.ground_down_m = self.position()[2]
        self.takeoff_ne = self.position()[:2]
        self._takeoff(0, 0, 0, math.nan, 0, 0, self.cfg.altitude_m)
        self.in_control_mode = "GUIDED"
        self._wait_altitude(z0 - self.cfg.altitude_m)

    def _px4_takeoff(self) -> None:
        # PX4's NAV_TAKEOFF altitude is above mean sea level. It is the ground's altitude by the estimator
        # that gives LOCAL_POSITION_NED (GLOBAL_POSITION_INT's, read beside z0), not HOME_POSITION's: a
        # home set before arming can be metres off (PX4 moves a disarmed home only when the estimate drifts
        # past max(2·epv, 1.5 m)), and the one reset at arming comes on its 0.5 Hz stream. A climb to a
        # height off by more than the 0.5 m tolerance is never "reached": a take-off failed after 60 s.
        L = self.link
        if not L.wait(lambda s: s.altitude_amsl_m is not None, 5.0):
            raise CommandFailed("takeoff", "no GLOBAL_POSITION_INT received: PX4's take-off altitude is above mean "
                                "sea level, from the ground's; nothing was armed")
        # Arm in Hold: PX4 (1.14 on, PR #20695) denies an arm with no RC or joystick in the modes that need
        # sticks, its boot mode (Position) among them; Hold needs none. The HEARTBEAT confirms the mode.
        L.set_mode("LOITER")
        self._arm()
        n_global = L.state.global_count
        z0 = self.ground_down_m = self.position()[2]
        self.takeoff_ne = self.position()[:2]
        L.wait(lambda s: s.global_count > n_global, 3.0)  # one after the arm, on the ground still (else the last)
        ground_amsl = L.state.altitude_amsl_m
        self._takeoff(0, 0, 0, math.nan, math.nan, math.nan, ground_amsl + self.cfg.altitude_m)
        # PX4 climbs in AUTO.TAKEOFF and holds in AUTO.LOITER: any other mode is a pilot's (or a
        # failsafe's), whom gdm-fly must not override by switching to OFFBOARD at the top of the climb,
        # nor by landing after the climb "stalls". PX4 enters AUTO.TAKEOFF as it accepts the command,
        # so the second HEARTBEAT after the ACK (the first may have been on its way) shows it, unless
        # someone switched already: that is a takeover too.
        climb = ("TAKEOFF", "LOITER")
        n_hb = L.state.hb_count
        L.wait(lambda st: any(self.link.mode_is(m) for m in climb) or st.hb_count >= n_hb + 2, 5.0)
        self.in_control_mode = climb
        self.guard()
        self._wait_altitude(z0 - self.cfg.altitude_m)
        n, e, d = self.position()
        # PX4 only enters OFFBOARD with a fresh setpoint stream: start it, hold position, then switch.
        # Hold the heading the mission flies (the nose along the grid's UP axis), not north.
        L.goto(n, e, z0 - self.cfg.altitude_m, math.radians(self.cfg.yaw_deg))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            self.guard()
            L.wait(lambda st: False, 0.1)
        log.debug("setpoint stream ran %.1f s before OFFBOARD", time.monotonic() - t0)
        self.guard()
        L.set_mode("OFFBOARD")
        self.in_control_mode = "OFFBOARD"

    def goto(self, n: float, e: float, d: float, yaw_rad: float) -> bool:
        """Fly to a setpoint; True once arrived (tolerance, speed, consecutive samples).  False once
        ``arrival_timeout_s`` pass without coming ``PROGRESS_M`` closer to it than ever: a long or slow
        move is waited for as long as it closes in, a vehicle that cannot get there is not."""
        cfg, L = self.cfg, self.link
        L.goto(n, e, d, yaw_rad)
        streak = {"k": 0, "t": -1.0}
        closer = _new_low(lambda pos: math.dist(pos, (n, e, d)))

        def arrived(s: LinkState) -> bool:
            if s.position is None or s.position_t == streak["t"]:
                return streak["k"] >= cfg.arrival_samples
            streak["t"] = s.position_t
            dist = math.dist(s.position, (n, e, d))
            speed = math.hypot(*s.velocity)
            aligned = s.heading_deg is None or _angle_deg(s.heading_deg, math.degrees(yaw_rad)) < cfg.arrival_yaw_tolerance_deg
            ok = dist < cfg.arrival_tolerance_m and speed < cfg.arrival_speed_m_s and aligned
            streak["k"] = streak["k"] + 1 if ok else 0
            return streak["k"] >= cfg.arrival_samples

        return self._wait_progressing(arrived, cfg.arrival_timeout_s, closer)

    def hold(self) -> None:
        n, e, d = self.position()
        if self.link.commanding and math.isfinite(n):
            self.link.goto(n, e, d, self.link.setpoint[3] if self.link.setpoint else math.radians(self.cfg.yaw_deg))

    def sample_gas(self) -> tuple[float | None, int]:
        """Mean of the finite readings over the dwell; (None, n) when none arrived after the retries."""
        cfg = self.cfg
        for _ in range(cfg.gas_retries + 1):
            t0 = self.vehicle_time()
            self._wait_vehicle(lambda s: False, cfg.dwell_s)
            vals = [g.value for g in self.gas.readings_since(t0)]
            good = [v for v in vals if math.isfinite(v) and 0.0 <= v <= cfg.gas_max]
            if good:
                return float(np.mean(good)), len(good)
            log.warning("no valid gas reading in %.1f s (%d readings, none finite); retrying", cfg.dwell_s, len(vals))
        return None, 0

    def blocked_by_obstacle(self, cell_size_m: float) -> np.ndarray:
        """[4] bool: a fresh range reading one cell ahead in that action's direction."""
        limit = self.cfg.obstacle_range_m or 1.5 * cell_size_m
        now = self.vehicle_time()
        out = np.zeros(4, dtype=bool)
        for a, orient in enumerate(ACTION_SENSOR_ORIENTATION):
            r = self.link.state.distances.get(int(orient))
            if r is not None and now - r[1] < 2.0 and r[0] < limit:
                out[a] = True
        return out

    def finish(self, how: str | None = None) -> bool:
        """Land (or RTL) and wait for disarm; True if disarmed."""
        L = self.link
        how = how or self.cfg.end_action
        self.in_control_mode = None
        # The setpoint stream (a hold where the vehicle is) goes on until the command is answered: PX4
        # in OFFBOARD takes a stream that stops for COM_OF_LOSS_T (1 s) as lost and acts on its own
        # failsafe first, which a lossy link's retried LAND could well outlast.
        self.hold()
        try:
            if how == "rtl":
                res = L.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, name="rtl")
            else:
                res = L.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, name="land")
        finally:
            L.setpoint = None
        if res != mavlink.MAV_RESULT_ACCEPTED:
            log.warning("%s: %s; switching mode instead", how, result_name(res))
            try:
                L.set_mode("RTL" if how == "rtl" else "LAND")
            except CommandFailed as e:
                log.error("%s", e)
        disarmed = self._wait_landed(home=self.takeoff_ne if how == "rtl" else None)
        if disarmed:
            self.took_off = False  # landed: nothing is left to land
        return disarmed


class DryRunVehicle:
    """Rehearsal: the same mission on a simulated grid, no MAVLink. Moves are instant;
    the gas is the plume field at the cell centre (with the mapping's inverse)."""

    autopilot = "dry-run"

    def __init__(self, plume, grid, mapping, cfg: FlightConfig):
        self.plume, self.grid, self.mapping, self.cfg = plume, grid, mapping, cfg
        self.pos = (0.0, 0.0, -cfg.altitude_m)
        self.t = 0.0
        self.armed = False
        self.flown = False
        self.ground_down_m = 0.0

    def guard(self) -> None:
        pass

    def prepare(self) -> tuple[float, float, float]:
        self.armed = self.flown = True
        return self.pos

    def position(self) -> tuple[float, float, float]:
        return self.pos

    def battery_pct(self) -> int | None:
        return None

    def battery_low(self) -> bool:
        return False

    def vehicle_time(self) -> float:
        return self.t

    def take_messages(self) -> list:
        return []

    def goto(self, n: float, e: float, d: float, yaw_rad: float) -> bool:
        self.pos = (n, e, d)
        self.t += 1.0
        return True

    def hold(self) -> None:
        pass

    def sample_gas(self) -> tuple[float | None, int]:
        r, c = self.mapping.ned_to_rowcol(self.pos[0], self.pos[1])
        return float(self.plume.concentration(np.array([[r, c]]))[0]), 1

    def blocked_by_obstacle(self, cell_size_m: float) -> np.ndarray:
        r, c = self.mapping.ned_to_cell(self.pos[0], self.pos[1])
        return np.array([not self.grid.is_free(self.grid.target((r, c), a)) and self.grid.in_bounds(self.grid.target((r, c), a))
                         for a in range(4)])

    def finish(self, how: str | None = None) -> bool:
        self.armed = False
        return True
