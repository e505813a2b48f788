"""Telemetry: the messages the vehicle streams, and their default rates.

Each stream is a builder ``f(ap) -> list[message]`` of the autopilot's
current state, keyed by name, with the MAVLink message id that
SET_MESSAGE_INTERVAL / REQUEST_MESSAGE address it by and the legacy
REQUEST_DATA_STREAM group it belongs to (ArduPilot's grouping).  A builder
returns ``[]`` when it has nothing to say (no position estimate yet, no
home, a sensor dropout fault).  Units follow the MAVLink common message set
(https://mavlink.io/en/messages/common.html).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from firmware_sim.faults import in_window
from firmware_sim.mav import ENC, mavlink
from firmware_sim.sensors import RANGE_BEAMS, SCAN_BEAMS, SCAN_INCREMENT_DEG, beam_ranges

if TYPE_CHECKING:  # pragma: no cover
    from firmware_sim.autopilot import Autopilot

UINT16_MAX = 65535
INT16_MAX = 32767

# Sensors the vehicle has (SYS_STATUS bits).
_S = mavlink
SENSORS_PRESENT = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_BATTERY
    | _S.MAV_SYS_STATUS_PREARM_CHECK
)


def boot_ms(ap: "Autopilot") -> int:
    return int(round(ap.t * 1000.0)) & 0xFFFFFFFF


def boot_us(ap: "Autopilot") -> int:
    return int(round(ap.t * 1e6))


def _i32(x: float) -> int:
    return int(max(-(2**31), min(2**31 - 1, round(x))))


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _u16(x: float) -> int:
    return int(max(0, min(UINT16_MAX, round(x))))


def heartbeat(ap: "Autopilot") -> list:
    return [ENC.heartbeat_encode(getattr(mavlink, f"MAV_TYPE_{ap.config.mav_type}"), ap.MAV_AUTOPILOT, ap.base_mode(), ap.custom_mode(), ap.system_status(), 3)]


def sys_status(ap: "Autopilot") -> list:
    health = SENSORS_PRESENT
    if not ap.estimate_ready:
        health &= ~(mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
    if not ap.prearm_ok():
        health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
    if in_window(ap.faults.range_nan, ap.t) or in_window(ap.faults.range_dropout, ap.t):
        health &= ~mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    # The fence is always present, enabled when active, healthy unless breached (as ArduPilot reports it).
    present = SENSORS_PRESENT | mavlink.MAV_SYS_STATUS_GEOFENCE
    enabled = SENSORS_PRESENT | (mavlink.MAV_SYS_STATUS_GEOFENCE if ap.fence_active() else 0)
    if not ap.fs_fence:
        health |= mavlink.MAV_SYS_STATUS_GEOFENCE
    b = ap.battery
    return [
        ENC.sys_status_encode(
            present, enabled, health, 250,
            _u16(b.voltage_v * 1000), _i16(b.current_a * 100), int(round(b.remaining * 100)),
            0, 0, 0, 0, 0, 0,
        )
    ]


def gps_raw_int(ap: "Autopilot") -> list:
    if not ap.estimate_ready:
        return [ENC.gps_raw_int_encode(boot_us(ap), mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, UINT16_MAX, UINT16_MAX, 0, 0, 0)]
    n, e, d = ap.est_pos()
    lat, lon, alt = ap.world.origin.to_global(n, e, d)
    v = ap.kin.ground_vel
    speed = math.hypot(v[0], v[1])
    cog = (math.degrees(math.atan2(v[1], v[0])) % 360.0) * 100 if speed > 0.2 else 0
    return [
        ENC.gps_raw_int_encode(
            boot_us(ap), mavlink.GPS_FIX_TYPE_3D_FIX, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000),
            80, 120, _u16(speed * 100), _u16(cog), 14,
        )
    ]


def global_position_int(ap: "Autopilot") -> list:
    if not ap.estimate_ready:
        return []
    n, e, d = ap.est_pos()
    lat, lon, alt = ap.world.origin.to_global(n, e, d)
    home_d = ap.home[2] if ap.home is not None else 0.0
    v = ap.kin.ground_vel
    hdg = (math.degrees(ap.kin.yaw) % 360.0) * 100
    return [
        ENC.global_position_int_encode(
            boot_ms(ap), _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), _i32((home_d - d) * 1000),
            _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), _u16(hdg),
        )
    ]


def local_position_ned(ap: "Autopilot") -> list:
    if not ap.estimate_ready:
        return []
    n, e, d = ap.est_pos()
    v = ap.kin.ground_vel
    return [ENC.local_position_ned_encode(boot_ms(ap), n, e, d, float(v[0]), float(v[1]), float(v[2]))]


def attitude(ap: "Autopilot") -> list:
    k = ap.kin
    c, s = math.cos(k.yaw), math.sin(k.yaw)
    a_fwd = c * k.accel[0] + s * k.accel[1]
    a_right = -s * k.accel[0] + c * k.accel[1]
    g = 9.80665
    pitch = -math.atan2(a_fwd, g) if ap.armed else 0.0
    roll = math.atan2(a_right, g) if ap.armed else 0.0
    return [ENC.attitude_encode(boot_ms(ap), roll, pitch, k.yaw, 0.0, 0.0, k.yaw_rate)]


def vfr_hud(ap: "Autopilot") -> list:
    n, e, d = ap.est_pos()
    v = ap.kin.ground_vel
    sp = math.hypot(v[0], v[1])
    _lat, _lon, alt = ap.world.origin.to_global(n, e, d)
    thr = 50 if (ap.armed and not ap.landed) else 0
    return [ENC.vfr_hud_encode(sp, sp, int(math.degrees(ap.kin.yaw) % 360), thr, alt, -float(v[2]))]


def extended_sys_state(ap: "Autopilot") -> list:
    return [ENC.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, ap.landed_state())]


def battery_status(ap: "Autopilot") -> list:
    b = ap.battery
    cells = [_u16(b.voltage_v * 1000)] + [UINT16_MAX] * 9
    return [
        ENC.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX, cells,
            _i16(b.current_a * 100), _i32(b.consumed_mah), -1, int(round(b.remaining * 100)),
        )
    ]


def home_position(ap: "Autopilot") -> list:
    if ap.home is None or ap.faults.no_home:
        return []
    n, e, d = (float(x) for x in ap.home)
    lat, lon, alt = ap.world.origin.to_global(n, e, d)
    return [ENC.home_position_encode(_i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), n, e, d, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, boot_us(ap))]


def autopilot_version(ap: "Autopilot") -> list:
    caps = (
        mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    )
    major, minor, patch = ap.VERSION
    sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
    custom = list(b"gdmsim01")
    return [ENC.autopilot_version_encode(caps, sw, 0, 0, 0, custom, custom, custom, 0, 0, 0x6764_0000 + ap.config.seed % 65536)]


def gas(ap: "Autopilot") -> list:
    f = ap.faults
    if in_window(f.gas_dropout, ap.t):
        ap.truth.counters["gas_dropped"] += 1
        return []
    n, e, _d = (float(x) for x in ap.kin.pos)
    value, truth = ap.gas_sensor.reading(n, e)
    if in_window(f.gas_nan, ap.t):
        value = math.nan
    r, c = ap.world.rowcol(n, e)
    ap.truth.gas.append({"t": ap.t, "value": value, "true": truth, "north": n, "east": e, "row": r, "col": c})
    return [ENC.named_value_float_encode(boot_ms(ap), b"GAS", float(value))]


def _range_cm(ap: "Autopilot", dist_m: np.ndarray) -> list[int]:
    max_cm = _u16(ap.config.range_max_m * 100)
    if in_window(ap.faults.range_nan, ap.t):
        return [UINT16_MAX] * len(dist_m)
    return [min(max_cm + 1, _u16(x * 100)) if math.isfinite(x) else max_cm + 1 for x in dist_m]


def distance_sensor(ap: "Autopilot") -> list:
    if in_window(ap.faults.range_dropout, ap.t):
        return []
    n, e, _d = (float(x) for x in ap.kin.pos)
    yaw = math.degrees(ap.kin.yaw)
    cm = _range_cm(ap, beam_ranges(ap.world, n, e, yaw, np.array([b[1] for b in RANGE_BEAMS])))
    max_cm = _u16(ap.config.range_max_m * 100)
    return [
        ENC.distance_sensor_encode(boot_ms(ap), 20, max_cm, cm[i], mavlink.MAV_DISTANCE_SENSOR_LASER, i, orient, 0)
        for i, (orient, _angle) in enumerate(RANGE_BEAMS)
    ]


def obstacle_distance(ap: "Autopilot") -> list:
    if in_window(ap.faults.range_dropout, ap.t):
        return []
    n, e, _d = (float(x) for x in ap.kin.pos)
    yaw = math.degrees(ap.kin.yaw)
    cm = _range_cm(ap, beam_ranges(ap.world, n, e, yaw, np.arange(SCAN_BEAMS) * float(SCAN_INCREMENT_DEG)))
    max_cm = _u16(ap.config.range_max_m * 100)
    return [
        ENC.obstacle_distance_encode(
            boot_us(ap), mavlink.MAV_DISTANCE_SENSOR_LASER, cm, SCAN_INCREMENT_DEG, 20, max_cm,
            float(SCAN_INCREMENT_DEG), 0.0, mavlink.MAV_FRAME_BODY_FRD,
        )
    ]


def position_target_local_ned(ap: "Autopilot") -> list:
    tgt = ap.position_target()
    if tgt is None:
        return []
    n, e, d, yaw, mask = tgt
    return [ENC.position_target_local_ned_encode(boot_ms(ap), mavlink.MAV_FRAME_LOCAL_NED, mask, n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0)]


@dataclass(frozen=True)
class Stream:
    msg_id: int
    build: Callable[["Autopilot"], list]
    group: int
    """REQUEST_DATA_STREAM group (MAV_DATA_STREAM_*); -1: not in any group."""


_D = mavlink
STREAMS: dict[str, Stream] = {
    "HEARTBEAT": Stream(_D.MAVLINK_MSG_ID_HEARTBEAT, heartbeat, -1),
    "SYS_STATUS": Stream(_D.MAVLINK_MSG_ID_SYS_STATUS, sys_status, _D.MAV_DATA_STREAM_EXTENDED_STATUS),
    "GPS_RAW_INT": Stream(_D.MAVLINK_MSG_ID_GPS_RAW_INT, gps_raw_int, _D.MAV_DATA_STREAM_EXTENDED_STATUS),
    "EXTENDED_SYS_STATE": Stream(_D.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, extended_sys_state, _D.MAV_DATA_STREAM_EXTENDED_STATUS),
    "POSITION_TARGET_LOCAL_NED": Stream(_D.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, position_target_local_ned, _D.MAV_DATA_STREAM_EXTENDED_STATUS),
    "GLOBAL_POSITION_INT": Stream(_D.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, global_position_int, _D.MAV_DATA_STREAM_POSITION),
    "LOCAL_POSITION_NED": Stream(_D.MAVLINK_MSG_ID_LOCAL_POSITION_NED, local_position_ned, _D.MAV_DATA_STREAM_POSITION),
    "ATTITUDE": Stream(_D.MAVLINK_MSG_ID_ATTITUDE, attitude, _D.MAV_DATA_STREAM_EXTRA1),
    "VFR_HUD": Stream(_D.MAVLINK_MSG_ID_VFR_HUD, vfr_hud, _D.MAV_DATA_STREAM_EXTRA2),
    "BATTERY_STATUS": Stream(_D.MAVLINK_MSG_ID_BATTERY_STATUS, battery_status, _D.MAV_DATA_STREAM_EXTRA3),
    "DISTANCE_SENSOR": Stream(_D.MAVLINK_MSG_ID_DISTANCE_SENSOR, distance_sensor, _D.MAV_DATA_STREAM_EXTRA3),
    "OBSTACLE_DISTANCE": Stream(_D.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, obstacle_distance, _D.MAV_DATA_STREAM_EXTRA3),
    "GAS": Stream(_D.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, gas, _D.MAV_DATA_STREAM_EXTRA3),
    "HOME_POSITION": Stream(_D.MAVLINK_MSG_ID_HOME_POSITION, home_position, -1),
    "AUTOPILOT_VERSION": Stream(_D.MAVLINK_MSG_ID_AUTOPILOT_VERSION, autopilot_version, -1),
}
STREAM_BY_ID: dict[int, str] = {s.msg_id: name for name, s in STREAMS.items()}

#: Default rates (Hz) common to both autopilots; each may override some.
DEFAULT_RATES: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 5.0,
    "EXTENDED_SYS_STATE": 1.0,
    "POSITION_TARGET_LOCAL_NED": 4.0,
    "GLOBAL_POSITION_INT": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "ATTITUDE": 10.0,
    "VFR_HUD": 4.0,
    "BATTERY_STATUS": 1.0,
    "DISTANCE_SENSOR": 5.0,
    "OBSTACLE_DISTANCE": 2.0,
    "GAS": 5.0,
    "HOME_POSITION": 0.0,
    "AUTOPILOT_VERSION": 0.0,
}
