"""The parameter tables: a small subset of each autopilot's real parameters.

Names, units and defaults follow ArduPilot Copter 4.5 and PX4 1.14 (the
defaults of a stock SITL build where they differ from a board default only
where noted in ``docs/simulator.md``).  The simulator reads its behaviour
from these tables, so PARAM_SET changes the flight: speeds, takeoff and RTL
altitudes, failsafe actions and timeouts, fence limits, battery thresholds.

Values are sent with the C-cast encoding (an integer parameter's value is the
float of the integer), which both MAVProxy and QGroundControl accept for
ArduPilot; real PX4 uses the byte-wise encoding (see the docs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_sim.mav import mavlink
from gdm_edge.errors import ConfigError

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
INT8 = mavlink.MAV_PARAM_TYPE_INT8


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    type: int
    lo: float
    hi: float
    doc: str


def _p(name: str, default: float, ptype: int, lo: float, hi: float, doc: str) -> ParamSpec:
    return ParamSpec(name, float(default), ptype, float(lo), float(hi), doc)


ARDUPILOT_PARAMS: tuple[ParamSpec, ...] = (
    _p("WPNAV_SPEED", 1000, REAL32, 20, 2000, "horizontal speed in GUIDED/RTL, cm/s"),
    _p("WPNAV_SPEED_UP", 250, REAL32, 10, 1000, "climb speed, cm/s"),
    _p("WPNAV_SPEED_DN", 150, REAL32, 10, 500, "descent speed, cm/s"),
    _p("WPNAV_ACCEL", 250, REAL32, 50, 500, "horizontal acceleration, cm/s/s"),
    _p("PILOT_ACCEL_Z", 250, INT32, 50, 500, "vertical acceleration, cm/s/s"),
    _p("LAND_SPEED", 50, INT32, 30, 200, "final descent speed, cm/s"),
    _p("LAND_ALT_LOW", 1000, INT32, 100, 10000, "altitude below which LAND_SPEED applies, cm"),
    _p("PILOT_TKOFF_ALT", 0, REAL32, 0, 1000, "pilot takeoff altitude, cm (unused by GUIDED takeoff, which takes p7)"),
    _p("RTL_ALT", 1500, INT32, 200, 300000, "RTL return altitude, cm"),
    _p("RTL_LOIT_TIME", 5000, INT32, 0, 60000, "hover time over home before landing, ms"),
    _p("DISARM_DELAY", 10, INT8, 0, 127, "auto-disarm delay when landed, s"),
    _p("FS_GCS_ENABLE", 0, INT8, 0, 5, "GCS failsafe: 0 off, 1 RTL, 5 LAND"),
    _p("FS_GCS_TIMEOUT", 5, REAL32, 2, 120, "GCS heartbeat timeout, s"),
    _p("BATT_CAPACITY", 3300, INT32, 0, 1e6, "battery capacity, mAh"),
    _p("BATT_LOW_VOLT", 10.5, REAL32, 0, 100, "low-battery voltage, V (0 off)"),
    _p("BATT_LOW_MAH", 0, REAL32, 0, 1e6, "low-battery remaining capacity, mAh (0 off)"),
    _p("BATT_FS_LOW_ACT", 0, INT8, 0, 2, "low-battery action: 0 none, 1 LAND, 2 RTL"),
    _p("FENCE_ENABLE", 0, INT8, 0, 1, "geofence on"),
    _p("FENCE_TYPE", 7, INT8, 0, 7, "fence bitmask: 1 max altitude, 2 circle, 4 polygon"),
    _p("FENCE_ACTION", 1, INT8, 0, 2, "fence breach action: 0 report, 1 RTL, 2 LAND"),
    _p("FENCE_ALT_MAX", 100, REAL32, 10, 1000, "fence maximum altitude, m"),
    _p("FENCE_RADIUS", 300, REAL32, 30, 10000, "fence circle radius around home, m"),
    _p("SYSID_THISMAV", 1, INT32, 1, 255, "this vehicle's system id (read-only here)"),
    _p("SYSID_MYGCS", 255, INT32, 1, 255, "the ground station's system id (informational)"),
)

PX4_PARAMS: tuple[ParamSpec, ...] = (
    _p("MIS_TAKEOFF_ALT", 2.5, REAL32, 0, 80, "takeoff altitude above home when NAV_TAKEOFF p7 is NaN, m"),
    _p("MPC_XY_CRUISE", 5.0, REAL32, 0.5, 20, "horizontal speed in offboard/auto, m/s"),
    _p("MPC_Z_VEL_MAX_UP", 3.0, REAL32, 0.5, 8, "climb speed, m/s"),
    _p("MPC_Z_VEL_MAX_DN", 1.5, REAL32, 0.5, 4, "descent speed, m/s"),
    _p("MPC_ACC_HOR", 3.0, REAL32, 2, 15, "horizontal acceleration, m/s/s"),
    _p("MPC_ACC_UP_MAX", 4.0, REAL32, 2, 15, "vertical acceleration, m/s/s"),
    _p("MPC_LAND_SPEED", 0.7, REAL32, 0.6, 3, "final descent speed, m/s"),
    _p("MPC_LAND_ALT1", 10.0, REAL32, 0, 122, "altitude below which MPC_LAND_SPEED applies, m"),
    _p("RTL_RETURN_ALT", 60.0, REAL32, 0, 150, "RTL return altitude, m"),
    _p("RTL_LAND_DELAY", 0.0, REAL32, -1, 300, "hover time over home before landing, s"),
    _p("COM_DISARM_PRFLT", 10.0, REAL32, -1, 20, "auto-disarm if no takeoff after arming, s"),
    _p("COM_DISARM_LAND", 2.0, REAL32, -1, 20, "auto-disarm after landing, s"),
    _p("COM_OF_LOSS_T", 1.0, REAL32, 0, 60, "offboard setpoint stream timeout, s"),
    _p("COM_OBL_RC_ACT", 0, INT32, 0, 7, "offboard loss action: 0-2,5 hold, 3 RTL, 4 LAND"),
    _p("COM_DL_LOSS_T", 10, INT32, 5, 300, "data-link (heartbeat) loss timeout, s"),
    _p("NAV_DLL_ACT", 0, INT32, 0, 3, "data-link loss action: 0 off, 1 hold, 2 RTL, 3 LAND"),
    _p("BAT1_CAPACITY", 5000, REAL32, -1, 100000, "battery capacity, mAh"),
    _p("BAT_LOW_THR", 0.15, REAL32, 0.12, 0.5, "low battery, fraction remaining"),
    _p("BAT_CRIT_THR", 0.07, REAL32, 0.05, 0.5, "critical battery, fraction remaining"),
    _p("COM_LOW_BAT_ACT", 0, INT32, 0, 3, "critical-battery action: 0 warn, 1 RTL, 2 LAND, 3 RTL"),
    _p("GF_ACTION", 2, INT32, 0, 5, "geofence action: 0 none, 1 warn, 2 hold, 3 RTL, 5 LAND"),
    _p("GF_MAX_HOR_DIST", 0.0, REAL32, 0, 10000, "fence horizontal radius from home, m (0 off)"),
    _p("GF_MAX_VER_DIST", 0.0, REAL32, 0, 10000, "fence maximum altitude, m (0 off)"),
    _p("MAV_SYS_ID", 1, INT32, 1, 250, "this vehicle's system id (read-only here)"),
)


class ParamTable:
    """Values of one autopilot's parameters, in a fixed index order."""

    def __init__(self, specs: tuple[ParamSpec, ...], overrides: dict[str, float] | None = None) -> None:
        self.specs = specs
        self._index = {s.name: i for i, s in enumerate(specs)}
        self._values = [s.default for s in specs]
        for name, value in (overrides or {}).items():
            if not self.set(name, value):
                raise ConfigError("param", f"{name}={value}", "a known parameter with a value in its range")

    def __len__(self) -> int:
        return len(self.specs)

    def __getitem__(self, name: str) -> float:
        return self._values[self._index[name]]

    def index(self, name: str) -> int | None:
        return self._index.get(name)

    def spec(self, index: int) -> ParamSpec:
        return self.specs[index]

    def value(self, index: int) -> float:
        return self._values[index]

    def set(self, name: str, value: float) -> bool:
        """Set a parameter; False (unchanged) for an unknown name or a value that is not finite or out of range."""
        i = self._index.get(name)
        if i is None:
            return False
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False
        s = self.specs[i]
        if not math.isfinite(v) or not s.lo <= v <= s.hi:
            return False
        if s.type != REAL32:
            v = float(round(v))
        self._values[i] = v
        return True

    def as_dict(self) -> dict[str, float]:
        return {s.name: self._values[i] for i, s in enumerate(self.specs)}
