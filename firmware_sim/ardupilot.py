"""ArduPilot Copter's rules (4.5): mode numbers, GUIDED, failsafe parameters.

* HEARTBEAT ``autopilot`` = MAV_AUTOPILOT_ARDUPILOTMEGA (3); ``custom_mode``
  is the Copter mode number; ``system_status`` STANDBY on the ground,
  ACTIVE in the air, CRITICAL while a failsafe is active.
* Refusals are MAV_RESULT_FAILED (arming checks, takeoff outside GUIDED, ...).
* NAV_TAKEOFF only in GUIDED, armed and landed; p7 is the altitude above home.
* SET_POSITION_TARGET_* act only in GUIDED (ignored otherwise); frames
  LOCAL_NED and LOCAL_OFFSET_NED; with yaw ignored the nose turns toward a
  target at least 2 m away (WP_YAW_BEHAVIOR = 2).
* The SET_MODE message is acknowledged with ``command`` = 11 (its message id),
  as ArduPilot does.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.autopilot import ACCEPTED, FAILED, Autopilot, ModeSpec, Setpoint
from firmware_sim.mav import mavlink as M
from firmware_sim.params import ARDUPILOT_PARAMS
from firmware_sim.physics import Limits

YAW_DIST_MIN_M = 2.0


class ArduPilotCopter(Autopilot):
    NAME = "ardupilot"
    MAV_AUTOPILOT = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    PARAM_SPECS = ARDUPILOT_PARAMS
    # Copter's any_failsafe_triggered() (radio, battery, GCS, EKF, terrain, ADS-B, dead reckoning) makes
    # HEARTBEAT CRITICAL; a fence breach does not: it says "Fence Breached" and takes its action
    FENCE_TEXT = "Fence Breached"

    def critical_failsafe(self) -> bool:
        return self.fs_gcs or self.fs_battery

    MODES = (
        ModeSpec("STABILIZE", 0, "manual", False, True),
        ModeSpec("ALT_HOLD", 2, "manual", False, True),
        ModeSpec("GUIDED", 4, "guided", True, True),
        ModeSpec("LOITER", 5, "hold", True, True),
        ModeSpec("RTL", 6, "rtl", True, False),
        ModeSpec("LAND", 9, "land", False, False),
        ModeSpec("POSHOLD", 16, "hold", True, True),
        ModeSpec("BRAKE", 17, "hold", True, False),
    )
    BOOT_MODE = "STABILIZE"
    REFUSED = FAILED
    VERSION = (4, 5, 7)
    SETPOINT_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED})
    FAILSAFE_MODES = {"RTL": "RTL", "LAND": "LAND", "HOLD": "LOITER"}
    SET_MODE_ACK_COMMAND = M.MAVLINK_MSG_ID_SET_MODE
    GUIDED_ENTRY_HOLDS = True

    def decode_mode(self, base_mode: int, custom_mode: int, sub_mode: int | None) -> str | None:
        for m in self.MODES:
            if m.custom_mode == custom_mode:
                return m.name
        return None

    def is_active(self) -> bool:
        return not self.landed  # ArduPilot: STANDBY on the ground, armed or not

    def limits(self) -> Limits:
        p = self.params
        return Limits(
            speed_xy=self._speed_xy or p["WPNAV_SPEED"] / 100.0,
            speed_up=self._speed_up or p["WPNAV_SPEED_UP"] / 100.0,
            speed_dn=max(self._speed_dn or p["WPNAV_SPEED_DN"] / 100.0, p["LAND_SPEED"] / 100.0),
            accel_xy=p["WPNAV_ACCEL"] / 100.0,
            accel_z=p["PILOT_ACCEL_Z"] / 100.0,
        )

    def land_speed(self, altitude_m: float) -> float:
        p = self.params
        if altitude_m > p["LAND_ALT_LOW"] / 100.0:
            return p["WPNAV_SPEED_DN"] / 100.0
        return p["LAND_SPEED"] / 100.0

    def rtl_altitude_m(self) -> float:
        return self.params["RTL_ALT"] / 100.0

    def rtl_hover_s(self) -> float:
        return self.params["RTL_LOIT_TIME"] / 1000.0

    def takeoff(self, rel_alt_m: float) -> int:
        if self.mode != "GUIDED" or not self.armed or not self.landed or not math.isfinite(rel_alt_m):
            return FAILED
        n, e, _ = self.est_pos()
        home_d = float(self.home[2]) if self.home is not None else 0.0
        self._takeoff = np.array([n, e, home_d - rel_alt_m])
        self.truth.event(self.t, "takeoff", altitude_m=rel_alt_m)
        return ACCEPTED

    def wants_liftoff(self) -> bool:
        return self.mode == "GUIDED" and self._takeoff is not None

    def accept_setpoint(self, sp: Setpoint) -> bool:
        if self.mode != "GUIDED":
            return False
        self.setpoint = sp
        if not self.landed:
            self._takeoff = None  # a target during the climb replaces the takeoff
        return True

    def auto_yaw(self, sp: Setpoint) -> float | None:
        if sp.pos is None:
            return None
        n, e, _ = self.est_pos()
        dn, de = sp.pos[0] - n, sp.pos[1] - e
        if math.hypot(dn, de) >= YAW_DIST_MIN_M - 1e-6:
            return math.atan2(de, dn)
        return None

    def on_takeoff_complete(self, target: np.ndarray) -> None:
        self._hold = target.copy()
        self.setpoint = None

    def disarm_delays(self) -> tuple[float, float]:
        d = self.params["DISARM_DELAY"]
        delay = d if d > 0 else -1.0
        after = 0.0 if self.mode_spec.behaviour in ("land", "rtl") else delay
        return delay, after

    def gcs_failsafe(self) -> tuple[str | None, float]:
        v = int(self.params["FS_GCS_ENABLE"])
        action = None if v == 0 else ("LAND" if v == 5 else "RTL")
        return action, self.params["FS_GCS_TIMEOUT"]

    def battery_failsafe(self) -> str | None:
        p = self.params
        b = self.battery
        low = (p["BATT_LOW_VOLT"] > 0 and b.voltage_v < p["BATT_LOW_VOLT"]) or (
            p["BATT_LOW_MAH"] > 0 and b.remaining_mah < p["BATT_LOW_MAH"]
        )
        if not low:
            return None
        return {0: "WARN", 1: "LAND", 2: "RTL"}[int(p["BATT_FS_LOW_ACT"])]

    def fence_limits(self) -> tuple[float | None, float | None, str] | None:
        p = self.params
        if not self.fence_enabled:
            return None
        kinds = int(p["FENCE_TYPE"])
        alt = p["FENCE_ALT_MAX"] if kinds & 1 else None
        radius = p["FENCE_RADIUS"] if kinds & 2 else None
        action = {0: "WARN", 1: "RTL", 2: "LAND"}[int(p["FENCE_ACTION"])]
        return alt, radius, action

    def _fence_enabled_default(self) -> bool:
        return self.params["FENCE_ENABLE"] == 1

    def set_fence_enabled(self, on: bool) -> None:
        self.fence_enabled = on
        self.params.set("FENCE_ENABLE", 1 if on else 0)

    def fence_uses_polygon(self) -> bool:
        return bool(int(self.params["FENCE_TYPE"]) & 4)

    def _battery_capacity_mah(self) -> float:
        return self.params["BATT_CAPACITY"]
