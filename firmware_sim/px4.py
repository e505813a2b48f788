"""PX4's rules (1.14): custom-mode encoding, OFFBOARD, AUTO.TAKEOFF, failsafe parameters.

* HEARTBEAT ``autopilot`` = MAV_AUTOPILOT_PX4 (12); ``custom_mode`` is
  ``(main << 16) | (sub << 24)`` (px4_custom_mode.h): MANUAL 1, ALTCTL 2,
  POSCTL 3, AUTO 4 (sub TAKEOFF 2, LOITER 3, RTL 5, LAND 6), OFFBOARD 6,
  STABILIZED 7; ``system_status`` STANDBY disarmed, ACTIVE armed, CRITICAL
  in a failsafe.
* Refusals are MAV_RESULT_TEMPORARILY_REJECTED (commander's "denied").
* No stick input (no RC, no joystick): the modes that need one (MANUAL,
  ALTCTL, POSCTL, STABILIZED: mode_requirements.cpp since PR #20695) are not
  armable, whatever COM_RC_IN_MODE; Hold, AUTO.TAKEOFF and OFFBOARD are.  The
  boot mode POSCTL is one of them: arm in Hold (or send NAV_TAKEOFF first).
* NAV_TAKEOFF: p7 is the altitude above mean sea level, NaN = MIS_TAKEOFF_ALT
  above home, and MIS_TAKEOFF_ALT is the least it climbs to (1.14's
  takeoff.cpp: "Using minimum takeoff altitude"); switches to AUTO.TAKEOFF
  (also when disarmed: arming then takes off) and to AUTO.LOITER at the altitude.
* OFFBOARD needs a setpoint stream younger than COM_OF_LOSS_T; when the stream
  stops for longer, the COM_OBL_RC_ACT failsafe takes over (hold, RTL, land).
  An armed vehicle on the ground in OFFBOARD lifts off toward a setpoint above it.
* Setpoints are stored in any mode (only OFFBOARD follows them); frame LOCAL_NED.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.autopilot import ACCEPTED, TEMP_REJECTED, Autopilot, ModeSpec, Setpoint
from firmware_sim.mav import mavlink as M
from firmware_sim.params import PX4_PARAMS
from firmware_sim.physics import Limits

MAIN_AUTO = 4
SUB_TAKEOFF, SUB_LOITER, SUB_RTL, SUB_LAND = 2, 3, 5, 6
NEEDS_MANUAL_CONTROL = frozenset({"MANUAL", "ALTCTL", "POSCTL", "STABILIZED"})
"""PX4's modes with ``mode_req_manual_control``: with no stick input, arming there is denied."""


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's 32-bit custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


class PX4(Autopilot):
    NAME = "px4"
    MAV_AUTOPILOT = M.MAV_AUTOPILOT_PX4
    PARAM_SPECS = PX4_PARAMS
    MODES = (
        ModeSpec("MANUAL", px4_custom_mode(1), "manual", False, True),
        ModeSpec("ALTCTL", px4_custom_mode(2), "manual", False, True),
        ModeSpec("POSCTL", px4_custom_mode(3), "hold", True, True),
        ModeSpec("AUTO.TAKEOFF", px4_custom_mode(MAIN_AUTO, SUB_TAKEOFF), "takeoff", True, True),
        ModeSpec("AUTO.LOITER", px4_custom_mode(MAIN_AUTO, SUB_LOITER), "hold", True, True),
        ModeSpec("AUTO.RTL", px4_custom_mode(MAIN_AUTO, SUB_RTL), "rtl", True, False),
        ModeSpec("AUTO.LAND", px4_custom_mode(MAIN_AUTO, SUB_LAND), "land", False, False),
        ModeSpec("OFFBOARD", px4_custom_mode(6), "guided", True, True),
        ModeSpec("STABILIZED", px4_custom_mode(7), "manual", False, True),
    )
    BOOT_MODE = "POSCTL"
    REFUSED = TEMP_REJECTED
    VERSION = (1, 14, 3)
    SETPOINT_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED})
    FAILSAFE_MODES = {"RTL": "AUTO.RTL", "LAND": "AUTO.LAND", "HOLD": "AUTO.LOITER"}
    RATE_OVERRIDES = {"HOME_POSITION": 0.5}
    HOME_SENT_AT_ONCE = False  # a home reset at arming reaches the link on that 0.5 Hz stream
    STATUSTEXT_MAX = 127  # mavlink_log_s text, sent in chunks
    STATUSTEXT_CHUNKED = True
    # PX4-worded and longer than one STATUSTEXT, so a refusal's reason arrives in two chunks
    FAULT_ARM_TEXT = "Arming denied: simulated refusal (fault injected by gdm-sim)"

    def __init__(self, *args, **kwargs) -> None:
        self._low_battery_warned = False
        super().__init__(*args, **kwargs)

    def decode_mode(self, base_mode: int, custom_mode: int, sub_mode: int | None) -> str | None:
        if sub_mode is None:  # a SET_MODE message carries the packed 32-bit custom_mode
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        else:
            main, sub = custom_mode, sub_mode
        if main > 255:
            return None
        want = px4_custom_mode(main, sub if main == MAIN_AUTO else 0)
        for m in self.MODES:
            if m.custom_mode == want:
                return m.name
        return None

    def base_mode(self) -> int:
        flags = super().base_mode()
        if self.mode.startswith("AUTO."):
            flags |= M.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    def is_active(self) -> bool:
        return self.armed

    def limits(self) -> Limits:
        p = self.params
        return Limits(
            speed_xy=self._speed_xy or p["MPC_XY_CRUISE"],
            speed_up=self._speed_up or p["MPC_Z_VEL_MAX_UP"],
            speed_dn=max(self._speed_dn or p["MPC_Z_VEL_MAX_DN"], p["MPC_LAND_SPEED"]),
            accel_xy=p["MPC_ACC_HOR"],
            accel_z=p["MPC_ACC_UP_MAX"],
        )

    def land_speed(self, altitude_m: float) -> float:
        p = self.params
        return p["MPC_Z_VEL_MAX_DN"] if altitude_m > p["MPC_LAND_ALT1"] else p["MPC_LAND_SPEED"]

    def rtl_altitude_m(self) -> float:
        return self.params["RTL_RETURN_ALT"]

    def rtl_hover_s(self) -> float:
        return self.params["RTL_LAND_DELAY"]

    def _stream_fresh(self) -> bool:
        return self.t - self.last_setpoint_t <= self.link_timeout(self.params["COM_OF_LOSS_T"])

    def mode_allowed(self, name: str) -> bool:
        if name == "OFFBOARD" and not self._stream_fresh():
            self._say(M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return False
        if name == "AUTO.RTL" and self.home is None:
            return False
        return True

    def _arm(self, force: bool) -> int:
        # PX4 1.14's ModeChecks: no manual control and the mode needs it clears its can-arm bit, and
        # Commander::arm denies with this text; the reason itself goes out as an event (MAVLink EVENT,
        # "No manual control input"), which the sim has not: it sends that as a STATUSTEXT before
        if force or self.armed or self.crashed or not self.estimate_ready or self.mode not in NEEDS_MANUAL_CONTROL:
            return super()._arm(force)
        self.truth.counters["arms_refused_no_manual_control"] += 1
        self._say(M.MAV_SEVERITY_WARNING, "Preflight Fail: No manual control input")
        self._say(M.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")
        return TEMP_REJECTED

    def takeoff(self, rel_alt_m: float) -> int:
        if not self.estimate_ready or self.home is None or not self.landed:
            return TEMP_REJECTED
        least = self.params["MIS_TAKEOFF_ALT"]
        alt = max(least, rel_alt_m) if not math.isnan(rel_alt_m) else least
        if not alt > 0:
            return TEMP_REJECTED
        if math.isnan(rel_alt_m) or rel_alt_m < least - 0.1:  # 1.14 says nothing within 10 cm of it
            self._say(M.MAV_SEVERITY_INFO if math.isnan(rel_alt_m) else M.MAV_SEVERITY_CRITICAL,
                      f"Using minimum takeoff altitude: {least:.2f} m")
        n, e, _ = self.est_pos()
        self._takeoff = np.array([n, e, float(self.home[2]) - alt])
        self._enter_mode("AUTO.TAKEOFF", reason="takeoff command")
        self.truth.event(self.t, "takeoff", altitude_m=alt)
        return ACCEPTED

    def wants_liftoff(self) -> bool:
        beh = self.mode_spec.behaviour
        if beh == "takeoff":
            return self._takeoff is not None
        if beh == "guided" and self.setpoint is not None and self._stream_fresh():
            sp = self.setpoint
            ground = float(self.home[2]) if self.home is not None else 0.0
            if sp.pos is not None:
                return sp.pos[2] < ground - 0.5
            return sp.vel is not None and sp.vel[2] < -0.1
        return False

    def accept_setpoint(self, sp: Setpoint) -> bool:
        self.setpoint = sp
        self.fs_offboard = False
        return True

    def check_link_setpoints(self) -> None:
        if self.mode != "OFFBOARD" or self.fs_offboard or self._stream_fresh():
            return
        self.fs_offboard = True
        act = int(self.params["COM_OBL_RC_ACT"])
        action = {3: "RTL", 4: "LAND"}.get(act, "HOLD")
        self._failsafe("offboard", action, silence_s=self.t - self.last_setpoint_t)

    def on_takeoff_complete(self, target: np.ndarray) -> None:
        self._enter_mode("AUTO.LOITER", reason="takeoff complete")
        self._hold = target.copy()

    def disarm_delays(self) -> tuple[float, float]:
        p = self.params
        prflt = p["COM_DISARM_PRFLT"]
        return (prflt if prflt > 0 else -1.0), p["COM_DISARM_LAND"]

    def gcs_failsafe(self) -> tuple[str | None, float]:
        action = {0: None, 1: "HOLD", 2: "RTL", 3: "LAND"}[int(self.params["NAV_DLL_ACT"])]
        return action, self.params["COM_DL_LOSS_T"]

    def battery_failsafe(self) -> str | None:
        p = self.params
        r = self.battery.remaining
        if r < p["BAT_LOW_THR"] and not self._low_battery_warned:
            self._low_battery_warned = True
            self._say(M.MAV_SEVERITY_WARNING, "Low battery level! Return advised")
        if r >= p["BAT_CRIT_THR"]:
            return None
        return {0: "WARN", 1: "RTL", 2: "LAND", 3: "RTL"}[int(p["COM_LOW_BAT_ACT"])]

    def fence_limits(self) -> tuple[float | None, float | None, str] | None:
        p = self.params
        hor, ver = p["GF_MAX_HOR_DIST"], p["GF_MAX_VER_DIST"]
        if not self.fence_enabled or (hor <= 0 and ver <= 0 and self.config.fence_polygon is None):
            return None
        action = {0: "NONE", 1: "WARN", 2: "HOLD", 3: "RTL", 4: "LAND", 5: "LAND"}[int(p["GF_ACTION"])]
        return (ver if ver > 0 else None), (hor if hor > 0 else None), action

    def _battery_capacity_mah(self) -> float:
        cap = self.params["BAT1_CAPACITY"]
        return cap if cap > 0 else 5000.0
