"""The simulated autopilot: a MAVLink state machine with no sockets and an injected clock.

    ap = make_autopilot(SimConfig(autopilot="px4", seed=3))
    replies = ap.handle(msg, now)      # a decoded pymavlink message received at time `now`
    outgoing = ap.tick(now)            # advance to `now`; telemetry and STATUSTEXT due by then

``now`` is simulated seconds since boot and must not go backwards (an older
time is treated as the current one).  The physics runs in fixed steps of
``config.physics_dt_s``; ``handle`` first advances to ``now``, so the same
messages at the same times always give the same flight (the truth file is
byte-identical).  ``handle`` returns the direct replies to the sender
(COMMAND_ACK, PARAM_VALUE, TIMESYNC, PING, requested messages); ``tick``
returns what goes to every link (streams, STATUSTEXT, HOME_POSITION when home
changes).

This module holds the rules both autopilots share; ``ardupilot.py`` and
``px4.py`` hold what differs (mode numbers, which mode accepts what, result
codes, parameter names, failsafe actions).  The flight modes reduce to six
behaviours: ``manual`` and ``hold`` (hold position: there is no RC, see the
docs), ``guided`` (ArduPilot GUIDED, PX4 OFFBOARD: follow the setpoint),
``takeoff``, ``rtl`` (climb, return, hover, land) and ``land``.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import asdict, dataclass, replace
from typing import Any, Callable

import numpy as np

from firmware_sim import telemetry
from firmware_sim.config import SYSID_PARAMS, SimConfig
from firmware_sim.faults import Faults
from firmware_sim.mav import ENC, mavlink
from firmware_sim.params import ParamTable
from firmware_sim.physics import Demand, GaussMarkov, Kinematics, Limits
from firmware_sim.sensors import GasSensor
from firmware_sim.truth import TruthRecorder

log = logging.getLogger(__name__)

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
FAILED = M.MAV_RESULT_FAILED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
DENIED = M.MAV_RESULT_DENIED
TEMP_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED

FORCE_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces arming or disarming (both autopilots)."""
LAND_DETECT_S = 1.0
"""Time on the ground before the land detector declares 'landed'."""
MAX_TARGET_M = 1e5
"""Setpoints farther than this from the origin are rejected as absurd."""
MAX_SPEED_M_S = 50.0
MAX_STREAM_HZ = 50.0
MAX_INTERVAL_US = 2**31 - 1
"""The longest SET_MESSAGE_INTERVAL taken (about 36 min): MESSAGE_INTERVAL.interval_us is an int32."""

# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK).
POS_IGNORE = 0x007
VEL_IGNORE = 0x038
YAW_IGNORE = 0x400

GLOBAL_AMSL_FRAMES = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT})
GLOBAL_REL_FRAMES = frozenset(
    {M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
)


@dataclass(frozen=True)
class ModeSpec:
    name: str
    custom_mode: int
    behaviour: str
    needs_position: bool
    allows_arming: bool


@dataclass
class Setpoint:
    """A received position/velocity target, resolved to local NED."""

    t: float
    frame: int
    type_mask: int
    pos: tuple[float, float, float] | None
    vel: tuple[float, float, float] | None
    yaw_rad: float | None
    source: str


class Battery:
    """Coulomb counter with a linear 3S LiPo voltage curve (12.6 V full, 9.9 V empty)."""

    def __init__(self, capacity_mah: float) -> None:
        self.capacity_mah = capacity_mah
        self.consumed_mah = 0.0
        self.current_a = 0.0

    @property
    def remaining(self) -> float:
        if self.capacity_mah <= 0:
            return 1.0
        return min(1.0, max(0.0, 1.0 - self.consumed_mah / self.capacity_mah))

    @property
    def remaining_mah(self) -> float:
        return max(0.0, self.capacity_mah - self.consumed_mah)

    @property
    def voltage_v(self) -> float:
        return 3 * (3.3 + 0.9 * self.remaining)

    def step(self, dt: float, current_a: float) -> None:
        self.current_a = current_a
        self.consumed_mah += current_a * dt / 3.6


def _param_int(x: float, lo: int, hi: int) -> int | None:
    """An integer command parameter, or None if it is not finite, not integral or out of range."""
    if not isinstance(x, (int, float)) or not math.isfinite(x) or x != round(x) or not lo <= x <= hi:
        return None
    return int(x)


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


def point_in_polygon(n: float, e: float, poly: tuple[tuple[float, float], ...]) -> bool:
    """Even-odd rule (W. R. Franklin's PNPOLY)."""
    inside = False
    j = len(poly) - 1
    for i in range(len(poly)):
        ni, ei = poly[i]
        nj, ej = poly[j]
        if (ei > e) != (ej > e) and n < (nj - ni) * (e - ei) / (ej - ei) + ni:
            inside = not inside
        j = i
    return inside


class Autopilot:
    """Shared autopilot logic; subclass per autopilot (ArduPilotCopter, PX4)."""

    NAME = ""
    MAV_AUTOPILOT = 0
    PARAM_SPECS: tuple = ()
    MODES: tuple[ModeSpec, ...] = ()
    BOOT_MODE = ""
    REFUSED = FAILED
    """Result for a command refused in the current state."""
    VERSION = (0, 0, 0)
    SETPOINT_FRAMES: frozenset[int] = frozenset({M.MAV_FRAME_LOCAL_NED})
    FAILSAFE_MODES: dict[str, str] = {}
    """Failsafe action (RTL, LAND, HOLD) → mode name."""
    RATE_OVERRIDES: dict[str, float] = {}
    FAULT_ARM_TEXT = "PreArm: simulated refusal (fault)"  # the refuse_arm fault's reason
    STATUSTEXT_MAX = 50  # the longest text sent; a longer one is cut
    STATUSTEXT_CHUNKED = False  # sent in MAVLink 2 chunks (id, chunk_seq) rather than cut to one message

    # ------------------------------------------------------------------ setup
    def __init__(self, config: SimConfig | None = None, faults: Faults | None = None) -> None:
        config = config or SimConfig(autopilot=self.NAME)
        if config.autopilot != self.NAME:
            config = replace(config, autopilot=self.NAME)
        self.config = config
        self.sysid = config.sysid
        self.world = config.world()
        self.params = ParamTable(self.PARAM_SPECS, {**dict(config.params), SYSID_PARAMS[self.NAME]: self.sysid})
        self.modes = {m.name: m for m in self.MODES}
        streams = np.random.SeedSequence([config.seed, 0x67646D73]).spawn(4)
        gas_rng, gps_rng, wind_rng, fault_rng = (np.random.default_rng(s) for s in streams)
        self.gas_sensor = GasSensor(self.world, gas_rng, config.gas_noise_std, config.gas_lag_s)
        self._gps_err = GaussMarkov(gps_rng, config.gps_noise_m, 5.0, 3)
        self._gust = GaussMarkov(wind_rng, config.wind_gust_m_s, 2.0, 2)
        self._wind = np.array([config.wind_north_m_s, config.wind_east_m_s])
        self._fault_rng = fault_rng
        self.faults = faults or Faults()
        self._fault_used: Counter[str] = Counter()
        self.kin = Kinematics(config.start_north_m, config.start_east_m, 0.0)
        self.battery = Battery(self._battery_capacity_mah())

        self.t = 0.0
        self._steps = 0
        self.estimate_ready = False
        self.armed = False
        self.mode = self.BOOT_MODE
        self.landed = True
        self.took_off = False
        self.crashed = False
        self.armed_at = 0.0
        self.landed_since = 0.0
        self._ground_time = 0.0
        self.home: np.ndarray | None = None
        self.setpoint: Setpoint | None = None
        self.last_setpoint_t = -math.inf
        self._hold: np.ndarray | None = None
        self._takeoff: np.ndarray | None = None
        self._land_xy: np.ndarray | None = None
        self._rtl_phase: str | None = None
        self._rtl_target_d = 0.0
        self._rtl_until = 0.0
        self._yaw_hold: float | None = None
        self.fence_enabled = self._fence_enabled_default()
        self._gcs_seen = False
        self._last_gcs_hb = -math.inf
        self.fs_gcs = False
        self.fs_battery = False
        self.fs_fence = False
        self.fs_offboard = False
        self._speed_xy: float | None = None
        self._speed_up: float | None = None
        self._speed_dn: float | None = None

        self.rates: dict[str, float] = dict(telemetry.DEFAULT_RATES)
        self.rates["GAS"] = float(config.gas_rate_hz)
        self.rates.update(self.RATE_OVERRIDES)
        self._default_rates = dict(self.rates)
        self._next_due = {name: 0.0 for name in self.rates}
        self._outbox: list = []
        self._text_id = 0  # the next STATUSTEXT's id (PX4's chunked texts)
        self._next_traj = 0.0
        self._last_recorded_sp: tuple | None = None

        w = self.world
        self.truth = TruthRecorder(
            {
                "autopilot": self.NAME,
                "seed": config.seed,
                "gas": config.gas,
                "config": asdict(config),
                "grid_size": w.grid.size,
                "obstacle_cells": [[int(r), int(c)] for r, c in np.argwhere(w.grid.obstacle_mask())],
                "mapping": asdict(w.mapping),
                "plume": {"gas": w.plume.gas, "source_row": w.plume.source_row, "source_col": w.plume.source_col,
                          "wind_dir_rad": w.plume.wind_dir_rad},
                "field": w.field,
                "origin": asdict(w.origin),
                "faults": self.faults.as_dict(),
                "params": self.params.as_dict(),
            }
        )
        log.debug("%s autopilot ready (seed %d)", self.NAME, config.seed)

    # ------------------------------------------------------- flavour hooks
    def decode_mode(self, base_mode: int, custom_mode: int, sub_mode: int | None) -> str | None:
        raise NotImplementedError

    def custom_mode(self) -> int:
        return self.modes[self.mode].custom_mode

    def base_mode(self) -> int:
        spec = self.modes[self.mode]
        flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if spec.behaviour != "manual":
            flags |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def system_status(self) -> int:
        if self.critical_failsafe():
            return M.MAV_STATE_CRITICAL
        if self.crashed:
            return M.MAV_STATE_EMERGENCY
        return M.MAV_STATE_ACTIVE if self.is_active() else M.MAV_STATE_STANDBY

    def is_active(self) -> bool:
        """ACTIVE rather than STANDBY in HEARTBEAT.system_status."""
        raise NotImplementedError

    def limits(self) -> Limits:
        raise NotImplementedError

    def land_speed(self, altitude_m: float) -> float:
        raise NotImplementedError

    def rtl_altitude_m(self) -> float:
        raise NotImplementedError

    def rtl_hover_s(self) -> float:
        raise NotImplementedError

    def takeoff(self, rel_alt_m: float) -> int:
        raise NotImplementedError

    def wants_liftoff(self) -> bool:
        raise NotImplementedError

    def accept_setpoint(self, sp: Setpoint) -> bool:
        raise NotImplementedError

    def mode_allowed(self, name: str) -> bool:
        return True

    def disarm_delays(self) -> tuple[float, float]:
        """(no-takeoff delay, after-landing delay) in seconds; < 0 disables."""
        raise NotImplementedError

    def gcs_failsafe(self) -> tuple[str | None, float]:
        """(action or None when off, heartbeat timeout s)."""
        raise NotImplementedError

    def battery_failsafe(self) -> str | None:
        """The action due now (RTL, LAND, WARN) or None."""
        raise NotImplementedError

    def fence_limits(self) -> tuple[float | None, float | None, str] | None:
        """(max altitude, max radius, action) of the enabled fence, or None when off."""
        raise NotImplementedError

    def _fence_enabled_default(self) -> bool:
        return True

    def fence_uses_polygon(self) -> bool:
        return True

    def _battery_capacity_mah(self) -> float:
        raise NotImplementedError

    def on_takeoff_complete(self, target: np.ndarray) -> None:
        raise NotImplementedError

    def check_link_setpoints(self) -> None:
        """Per-step hook for setpoint-stream rules (PX4 offboard loss)."""

    def auto_yaw(self, sp: Setpoint) -> float | None:
        """Yaw to use when a setpoint ignores yaw (None: keep the current heading)."""
        return None

    SET_MODE_ACK_COMMAND = M.MAV_CMD_DO_SET_MODE
    """COMMAND_ACK.command answering a SET_MODE message."""
    GUIDED_ENTRY_HOLDS = False
    """Entering the guided mode forgets earlier setpoints and holds position (ArduPilot)."""

    # ------------------------------------------------------------- queries
    @property
    def mode_spec(self) -> ModeSpec:
        return self.modes[self.mode]

    def est_pos(self) -> tuple[float, float, float]:
        p = self.kin.pos + self._gps_err.x
        return float(p[0]), float(p[1]), float(p[2]) + self.config.estimate_offset_down_m

    @property
    def position_ned(self) -> tuple[float, float, float]:
        """True position (the world's, not the estimate)."""
        return tuple(float(x) for x in self.kin.pos)  # type: ignore[return-value]

    def prearm_ok(self) -> bool:
        return self.estimate_ready and not self.crashed

    def link_timeout(self, seconds: float) -> float:
        """A timeout that waits on the client (heartbeats, setpoint stream, takeoff after arming).

        The runner sets ``link_timeout_scale`` to the speedup, so these hold in the
        client's wall seconds; every other time in the sim is simulated seconds.
        """
        return seconds * self.config.link_timeout_scale

    def landed_state(self) -> int:
        if self.crashed:
            return M.MAV_LANDED_STATE_UNDEFINED
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self._takeoff is not None:
            return M.MAV_LANDED_STATE_TAKEOFF
        beh = self.mode_spec.behaviour
        if beh == "land" or (beh == "rtl" and self._rtl_phase == "land"):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def any_failsafe(self) -> bool:
        return self.fs_gcs or self.fs_battery or self.fs_fence or self.fs_offboard

    def critical_failsafe(self) -> bool:
        """A failsafe HEARTBEAT.system_status reports CRITICAL for (PX4: any)."""
        return self.any_failsafe()

    FENCE_TEXT: str | None = None
    """A STATUSTEXT the autopilot says on a new fence breach, before its failsafe's (None: that alone)."""

    def fence_active(self) -> bool:
        return self.fence_limits() is not None

    def position_target(self) -> tuple[float, float, float, float, int] | None:
        """(n, e, d, yaw, type_mask) of the guided target, for POSITION_TARGET_LOCAL_NED."""
        if self.mode_spec.behaviour not in ("guided", "takeoff"):
            return None
        if self._takeoff is not None:
            n, e, d = (float(x) for x in self._takeoff)
            return n, e, d, self.kin.yaw, 0x0DF8
        sp = self.setpoint
        if sp is not None and sp.pos is not None:
            yaw = sp.yaw_rad if sp.yaw_rad is not None else self.kin.yaw
            return sp.pos[0], sp.pos[1], sp.pos[2], yaw, sp.type_mask
        if self._hold is not None:
            return float(self._hold[0]), float(self._hold[1]), float(self._hold[2]), self.kin.yaw, 0x0DF8
        return None

    # ------------------------------------------------------- public driving
    def set_faults(self, faults: Faults) -> None:
        """Replace the faults; the count of a count-fault that changed starts again."""
        for name in ("refuse_arm", "ignore_mode_changes", "drop_acks", "lose_commands"):
            if getattr(faults, name) != getattr(self.faults, name):
                self._fault_used[name] = 0
        self.faults = faults
        self.truth.event(self.t, "faults", **faults.as_dict())

    def tick(self, now: float) -> list:
        self._advance(now)
        out, self._outbox = self._outbox, []
        return out

    def handle(self, msg: Any, now: float) -> list:
        self._advance(now)
        kind = msg.get_type()
        src = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        self.truth.counters[f"rx.{kind}"] += 1
        self.truth.counters[f"rx_from_system.{src[0]}"] += 1
        handler: Callable | None = getattr(self, "_on_" + kind.lower(), None)
        if handler is None:
            self.truth.counters["rx_ignored"] += 1
            return []
        try:
            return handler(msg, src) or []
        except Exception:  # a bug must not take the vehicle down; counted so tests see it
            log.exception("handler for %s failed", kind)
            self.truth.counters["handler_errors"] += 1
            return []

    def truth_dict(self, extra_counters: dict[str, int] | None = None) -> dict:
        return self.truth.to_dict(extra_counters)

    # ------------------------------------------------------------ stepping
    def _advance(self, now: float) -> None:
        dt = self.config.physics_dt_s
        if not (isinstance(now, (int, float)) and math.isfinite(now)):
            return
        while (self._steps + 1) * dt <= now + 1e-9:
            self._steps += 1
            self.t = self._steps * dt
            self._step(dt)

    def _step(self, dt: float) -> None:
        self._gps_err.step(dt)
        wind = self._wind + self._gust.step(dt)
        if not self.crashed:
            if self.armed:
                demand = self._demand()
                if demand is not None:
                    self.kin.step(dt, demand, self.limits(), np.array(self.est_pos()), wind)
            elif not self.kin.on_ground:
                impact = self.kin.fall(dt)
                if impact > 3.0:
                    self._crash("ground impact", impact)
            if not (self.landed and self.kin.on_ground):
                self._check_collision()
            self._update_landing(dt)
        self._battery_step(dt)
        n, e, _ = self.kin.pos
        self.gas_sensor.step(dt, float(n), float(e))
        if not self.estimate_ready and self.t >= self.config.estimate_ready_s:
            self._on_estimate_ready()
        if self.armed:
            self._failsafes()
        self._auto_disarm()
        self._streams()
        if self.t + 1e-9 >= self._next_traj:
            self._record_trajectory()
            self._next_traj += 1.0 / self.config.trajectory_hz

    def _streams(self) -> None:
        t = self.t
        for name, hz in self.rates.items():
            if hz <= 0 or t + 1e-9 < self._next_due[name]:
                continue
            self._outbox.extend(telemetry.STREAMS[name].build(self))
            nxt = self._next_due[name] + 1.0 / hz
            self._next_due[name] = nxt if nxt > t else t + 1.0 / hz

    def _record_trajectory(self) -> None:
        n, e, d = self.position_ned
        en, ee, ed = self.est_pos()
        self.truth.trajectory.append(
            {"t": self.t, "north": n, "east": e, "down": d, "est_north": en, "est_east": ee, "est_down": ed,
             "yaw_deg": math.degrees(self.kin.yaw), "armed": self.armed, "mode": self.mode,
             "landed_state": self.landed_state()}
        )

    def _on_estimate_ready(self) -> None:
        self.estimate_ready = True
        self._set_home()
        self._say(M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS" if self.NAME == "ardupilot" else "[ekf2] GPS checks passed")

    HOME_SENT_AT_ONCE = True
    """Whether a new home goes out as it is set (ArduPilot), or only on the HOME_POSITION stream (PX4)."""

    def _set_home(self) -> None:
        """Home where the estimate puts the vehicle, as a real autopilot sets it from its EKF (it was the true
        position: with --gps-noise the home a client read held none of the estimate's error)."""
        self.home = np.array(self.est_pos())
        if not self.armed:
            self.home[2] += self.faults.stale_home_m
        n, e, d = (float(x) for x in self.home)
        lat, lon, alt = self.world.origin.to_global(n, e, d)
        tn, te, td = self.position_ned
        self.truth.home = {"t": self.t, "north": n, "east": e, "down": d, "lat": lat, "lon": lon, "alt": alt,
                           "true_north": tn, "true_east": te, "true_down": td}
        if self.HOME_SENT_AT_ONCE:
            self._outbox.extend(telemetry.home_position(self))

    def _battery_step(self, dt: float) -> None:
        if not self.armed:
            current = 0.5
        elif self.landed:
            current = 2.0
        else:
            current = self.config.hover_current_a
        self.battery.capacity_mah = self._battery_capacity_mah()
        self.battery.step(dt, current)

    # ----------------------------------------------------------- behaviours
    def _demand(self) -> Demand | None:
        if self.landed:
            if not self.wants_liftoff():
                self.kin.stop()
                return None
            self.landed = False
            self.took_off = True
            self._ground_time = 0.0
            self.truth.event(self.t, "liftoff", mode=self.mode)
        beh = self.mode_spec.behaviour
        if beh in ("guided", "takeoff"):
            return self._guided_demand()
        if beh == "rtl":
            return self._rtl_demand()
        if beh == "land":
            return self._land_demand(self._land_xy)
        return self._hold_demand()

    def _hold_point(self) -> np.ndarray:
        if self._hold is None:
            self._hold = np.array(self.est_pos())
        return self._hold

    def _hold_demand(self) -> Demand:
        h = self._hold_point()
        return Demand(north=float(h[0]), east=float(h[1]), down=float(h[2]), yaw_rad=self._yaw_hold)

    def _guided_demand(self) -> Demand:
        if self._takeoff is not None:
            tk = self._takeoff
            if abs(self.est_pos()[2] - tk[2]) < 0.1:
                self._takeoff = None
                self.truth.event(self.t, "takeoff_complete", altitude_m=-float(tk[2]))
                self.on_takeoff_complete(tk)
                return self._demand_after_takeoff(tk)
            return Demand(north=float(tk[0]), east=float(tk[1]), down=float(tk[2]), yaw_rad=self._yaw_hold)
        sp = self.setpoint
        if sp is None or self.mode_spec.behaviour != "guided":
            return self._hold_demand()
        yaw = sp.yaw_rad if sp.yaw_rad is not None else self._yaw_hold
        if sp.pos is not None:
            return Demand(north=sp.pos[0], east=sp.pos[1], down=sp.pos[2], yaw_rad=yaw)
        if sp.vel is not None:
            if self.t - sp.t > 3.0:  # a velocity target expires: stop and hold (ArduPilot's 3 s guided timeout)
                self._hold = np.array(self.est_pos())
                self.setpoint = None
                return self._hold_demand()
            return Demand(vel_north=sp.vel[0], vel_east=sp.vel[1], vel_down=sp.vel[2], yaw_rad=yaw)
        return self._hold_demand()

    def _demand_after_takeoff(self, tk: np.ndarray) -> Demand:
        return Demand(north=float(tk[0]), east=float(tk[1]), down=float(tk[2]), yaw_rad=self._yaw_hold)

    def _land_demand(self, xy: np.ndarray | None) -> Demand:
        if xy is None:
            n, e, _ = self.est_pos()
            xy = self._land_xy = np.array([n, e])
        home_d = float(self.home[2]) if self.home is not None else self.config.estimate_offset_down_m
        altitude = home_d - self.est_pos()[2]
        return Demand(north=float(xy[0]), east=float(xy[1]), vel_down=self.land_speed(altitude), yaw_rad=self._yaw_hold)

    def _rtl_demand(self) -> Demand:
        home = self.home if self.home is not None else np.zeros(3)
        n, e, d = self.est_pos()
        if self._rtl_phase == "climb":
            h = self._hold_point()
            if abs(d - self._rtl_target_d) < 0.2:
                self._rtl_phase = "return"
            return Demand(north=float(h[0]), east=float(h[1]), down=self._rtl_target_d, yaw_rad=self._yaw_hold)
        if self._rtl_phase == "return":
            if math.hypot(n - home[0], e - home[1]) < 0.3 and math.hypot(*self.kin.vel[:2]) < 0.3:
                self._rtl_phase = "hover"
                self._rtl_until = self.t + self.rtl_hover_s()
            return Demand(north=float(home[0]), east=float(home[1]), down=self._rtl_target_d, yaw_rad=self._yaw_hold)
        if self._rtl_phase == "hover":
            if self.rtl_hover_s() >= 0 and self.t >= self._rtl_until:
                self._rtl_phase = "land"
            return Demand(north=float(home[0]), east=float(home[1]), down=self._rtl_target_d, yaw_rad=self._yaw_hold)
        return self._land_demand(np.array(home[:2]))

    # ------------------------------------------------- landing and crashing
    def _update_landing(self, dt: float) -> None:
        if self.landed or not self.armed:
            return
        if self.kin.on_ground:
            self._ground_time += dt
            if self._ground_time >= LAND_DETECT_S:
                self.landed = True
                self.landed_since = self.t
                self.kin.stop()
                self._takeoff = None
                self.truth.event(self.t, "landed", mode=self.mode)
                self._say(M.MAV_SEVERITY_INFO, "Landed")
        else:
            self._ground_time = 0.0

    def _check_collision(self) -> None:
        n, e, d = self.position_ned
        cell = self.world.solid_cell(n, e)
        if cell is not None:
            self._crash("obstacle", float(np.linalg.norm(self.kin.ground_vel)), cell)

    def _crash(self, kind: str, speed: float, cell: tuple[int, int] | None = None) -> None:
        n, e, d = self.position_ned
        self.truth.crashes.append({"t": self.t, "kind": kind, "north": n, "east": e, "down": d, "speed_m_s": speed,
                                   "cell": list(cell) if cell is not None else None})
        self.kin.stop()
        self.crashed = True
        if self.armed:
            self.armed = False
            self.truth.event(self.t, "disarm", reason="crash")
        where = f" in cell {cell[0]},{cell[1]}" if cell is not None else ""
        self._say(M.MAV_SEVERITY_EMERGENCY, f"Crash: {kind}{where}")
        log.warning("crash (%s) at t=%.2f s%s", kind, self.t, where)

    def _auto_disarm(self) -> None:
        if not self.armed or not self.landed:
            return
        no_takeoff, after_landing = self.disarm_delays()
        if not self.took_off:
            # Waiting on the client's takeoff command: stretched like the link timeouts.
            delay, since, why = self.link_timeout(no_takeoff) if no_takeoff >= 0 else -1.0, self.armed_at, "no takeoff"
        else:
            delay, since, why = after_landing, self.landed_since, "landed"
        if delay >= 0 and self.t - since + 1e-9 >= delay:
            self._do_disarm(f"auto-disarm ({why})")

    # ------------------------------------------------------------ failsafes
    def _failsafes(self) -> None:
        action, timeout = self.gcs_failsafe()
        if action and self._gcs_seen and not self.fs_gcs and self.t - self._last_gcs_hb > self.link_timeout(timeout):
            self.fs_gcs = True
            self._failsafe("gcs", action, silence_s=self.t - self._last_gcs_hb)
        self.check_link_setpoints()
        if not self.fs_battery:
            action = self.battery_failsafe()
            if action:
                self.fs_battery = True
                self._failsafe("battery", action, voltage_v=self.battery.voltage_v, remaining=self.battery.remaining)
        self._check_fence()

    def _check_fence(self) -> None:
        lim = self.fence_limits()
        if lim is None or self.home is None or self.landed:
            if self.fs_fence and (lim is None or self.landed):
                self.fs_fence = False
            return
        alt_max, radius, action = lim
        n, e, d = self.est_pos()
        alt = self.home[2] - d
        breach = None
        if alt_max is not None and alt > alt_max:
            breach = "altitude"
        elif radius is not None and math.hypot(n - self.home[0], e - self.home[1]) > radius:
            breach = "radius"
        elif (self.config.fence_polygon is not None and self.fence_uses_polygon()
              and not point_in_polygon(n, e, self.config.fence_polygon)):
            breach = "polygon"
        if breach and not self.fs_fence:
            self.fs_fence = True
            if self.FENCE_TEXT:
                self._say(M.MAV_SEVERITY_NOTICE, self.FENCE_TEXT)
            tn, te, td = self.position_ned
            self.truth.fence_breaches.append({"t": self.t, "kind": breach, "north": n, "east": e, "down": d,
                                              "true_north": tn, "true_east": te, "true_down": td, "action": action})
            self._failsafe("fence", action, breach=breach)
        elif not breach and self.fs_fence:
            self.fs_fence = False
            self.truth.event(self.t, "fence_cleared")

    def _failsafe(self, kind: str, action: str, **info: Any) -> None:
        before = self.mode
        if action in ("WARN", "NONE"):
            taken = action
        elif self.landed:
            taken = "DISARM"
            self._do_disarm(f"{kind} failsafe")
        else:
            target = self.FAILSAFE_MODES[action]
            if action == "RTL" and self.home is None:
                target = self.FAILSAFE_MODES["LAND"]
            self._enter_mode(target, reason=f"{kind} failsafe")
            taken = target
        self.truth.failsafes.append({"t": self.t, "kind": kind, "action": action, "taken": taken, "mode_before": before, **info})
        self._say(M.MAV_SEVERITY_CRITICAL, f"Failsafe: {kind} -> {taken}")
        log.info("failsafe %s at t=%.2f s: %s", kind, self.t, taken)

    # ------------------------------------------------------ modes and arming
    def _enter_mode(self, name: str, reason: str) -> None:
        if name == self.mode:
            return
        before = self.mode
        self.mode = name
        beh = self.modes[name].behaviour
        est = np.array(self.est_pos())
        self._hold = est.copy() if beh in ("hold", "manual", "guided", "rtl") else None
        if beh != "takeoff":
            self._takeoff = None  # a pending takeoff belongs to the mode that started it
        self._land_xy = est[:2].copy() if beh == "land" else None
        if beh == "rtl":
            home_d = self.home[2] if self.home is not None else 0.0
            self._rtl_target_d = min(est[2], home_d - self.rtl_altitude_m())
            self._rtl_phase = "climb"
        else:
            self._rtl_phase = None
        if beh == "guided" and self.GUIDED_ENTRY_HOLDS:
            self.setpoint = None
        self.truth.event(self.t, "mode", mode=name, before=before, reason=reason)

    def _set_mode_command(self, name: str | None) -> int:
        if name is None or name not in self.modes:
            return self.REFUSED
        spec = self.modes[name]
        if spec.needs_position and not self.estimate_ready:
            self._say(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position")
            return self.REFUSED
        if not self.mode_allowed(name):
            return self.REFUSED
        if self._fault_used["ignore_mode_changes"] < self.faults.ignore_mode_changes:
            self._fault_used["ignore_mode_changes"] += 1
            self.truth.counters["mode_changes_ignored"] += 1
            return ACCEPTED
        self._enter_mode(name, reason="command")
        return ACCEPTED

    def _arm(self, force: bool) -> int:
        if self.armed:
            return ACCEPTED
        if self.crashed:
            self._say(M.MAV_SEVERITY_CRITICAL, "Arm: vehicle crashed")
            return self.REFUSED
        if self._fault_used["refuse_arm"] < self.faults.refuse_arm:
            self._fault_used["refuse_arm"] += 1
            self.truth.counters["arms_refused_by_fault"] += 1
            self._say(M.MAV_SEVERITY_CRITICAL, self.FAULT_ARM_TEXT)
            return self.REFUSED
        if not force:
            if not self.estimate_ready:
                self._say(M.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate" if self.NAME == "ardupilot"
                          else "Arming denied: no position estimate")
                return self.REFUSED
            if not self.mode_spec.allows_arming:
                self._say(M.MAV_SEVERITY_CRITICAL, f"Arm: mode {self.mode} not armable")
                return self.REFUSED
        self.armed = True
        self.armed_at = self.t
        self.took_off = False
        self.landed = self.kin.on_ground
        self.landed_since = self.t
        self._yaw_hold = self.kin.yaw
        if self.estimate_ready:
            self._set_home()  # both autopilots reset home to where they arm
        self.truth.event(self.t, "arm", mode=self.mode, forced=force)
        return ACCEPTED

    def _disarm(self, force: bool) -> int:
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            self._say(M.MAV_SEVERITY_CRITICAL, "Disarm: not landed")
            return self.REFUSED
        self._do_disarm("command" + (" (forced)" if force else ""))
        return ACCEPTED

    def _do_disarm(self, reason: str) -> None:
        self.armed = False
        self._takeoff = None
        self.truth.event(self.t, "disarm", reason=reason)
        self._say(M.MAV_SEVERITY_INFO, f"Disarmed: {reason}")

    def _say(self, severity: int, text: str) -> None:
        """A STATUSTEXT as the autopilot sends it: ArduPilot cuts the text to the 50-character field;
        PX4 sends up to ``STATUSTEXT_MAX`` (its log message's 127) in 50-character chunks under one
        ``id``, counted up per text from 0, ``chunk_seq`` from 0 (PX4's STATUSTEXT stream)."""
        raw = text.encode("ascii", "replace")[:self.STATUSTEXT_MAX]
        if not self.STATUSTEXT_CHUNKED:
            self._outbox.append(ENC.statustext_encode(severity, raw[:50]))
            return
        for seq, at in enumerate(range(0, max(len(raw), 1), 50)):
            self._outbox.append(ENC.statustext_encode(severity, raw[at:at + 50], self._text_id, seq))
        self._text_id = (self._text_id + 1) & 0xFFFF

    # ------------------------------------------------------------- messages
    def _for_me(self, m: Any, component: bool = True) -> bool:
        ts = getattr(m, "target_system", 0)
        if ts not in (0, self.sysid):
            return False
        if component:
            tc = getattr(m, "target_component", 0)
            return tc in (0, M.MAV_COMP_ID_AUTOPILOT1)
        return True

    def _on_heartbeat(self, m: Any, src: tuple[int, int]) -> list:
        if src[0] != self.sysid:
            self._gcs_seen = True
            self._last_gcs_hb = self.t
            if self.fs_gcs:
                self.fs_gcs = False
                self.truth.event(self.t, "gcs_link_regained")
        return []

    def _on_timesync(self, m: Any, src: tuple[int, int]) -> list:
        if m.tc1 != 0:
            return []
        return [ENC.timesync_encode(int(round(self.t * 1e9)), m.ts1)]

    def _on_ping(self, m: Any, src: tuple[int, int]) -> list:
        if m.target_system != 0 or m.target_component != 0:
            return []
        return [ENC.ping_encode(m.time_usec, m.seq, src[0], src[1])]

    def _on_command_long(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        return self._command(int(m.command), p, src, "COMMAND_LONG", None)

    def _on_command_int(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        p = [m.param1, m.param2, m.param3, m.param4, m.x / 1e7, m.y / 1e7, m.z]
        return self._command(int(m.command), p, src, "COMMAND_INT", int(m.frame))

    def _command(self, command: int, p: list[float], src: tuple[int, int], kind: str, frame: int | None) -> list:
        f = self.faults
        if f.lose_commands_command in (0, command) and self._fault_used["lose_commands"] < f.lose_commands:
            self._fault_used["lose_commands"] += 1  # lost on the way in: as if never sent (not in truth.commands)
            self.truth.counters["commands_lost"] += 1
            return []
        handler = self._COMMANDS.get(command)
        extra: list = []
        if handler is None:
            result = UNSUPPORTED
        else:
            result, extra = handler(self, p, frame)
        name = M.enums["MAV_CMD"][command].name if command in M.enums["MAV_CMD"] else str(command)
        self.truth.commands.append({"t": self.t, "type": kind, "command": command, "name": name,
                                    "params": [float(x) for x in p], "frame": frame, "src": list(src), "result": result})
        return self._ack(command, result, src) + extra

    def _ack(self, command: int, result: int, src: tuple[int, int]) -> list:
        drop = self._fault_rng.random() < self.faults.ack_loss
        if self.faults.drop_acks_command in (0, command) and self._fault_used["drop_acks"] < self.faults.drop_acks:
            self._fault_used["drop_acks"] += 1
            drop = True
        if drop:
            self.truth.counters["acks_dropped"] += 1
            return []
        return [ENC.command_ack_encode(command, result, 0, 0, src[0], src[1])]

    # -- commands: each returns (result, extra messages)
    def _cmd_arm(self, p: list[float], frame: int | None) -> tuple[int, list]:
        force = _finite(p[1]) and round(p[1]) == FORCE_MAGIC
        if p[0] == 1.0:
            return self._arm(force), []
        if p[0] == 0.0:
            return self._disarm(force), []
        return self.REFUSED, []

    def _cmd_do_set_mode(self, p: list[float], frame: int | None) -> tuple[int, list]:
        base = _param_int(p[0], 0, 255)
        custom = _param_int(p[1], 0, 2**32 - 1)
        sub = _param_int(p[2], 0, 255) if _finite(p[2]) else 0
        if base is None or custom is None or sub is None:
            return self.REFUSED, []
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return UNSUPPORTED, []
        return self._set_mode_command(self.decode_mode(base, custom, sub)), []

    def _cmd_takeoff(self, p: list[float], frame: int | None) -> tuple[int, list]:
        alt = p[6]
        if frame in GLOBAL_AMSL_FRAMES or (frame is None and self.NAME == "px4"):
            home_alt = self.world.origin.alt_m - (float(self.home[2]) if self.home is not None else 0.0)
            alt = alt - home_alt if _finite(alt) else math.nan
        if _finite(alt) and not 0 < alt <= 1000:
            return self.REFUSED, []
        return self.takeoff(float(alt) if _finite(alt) else math.nan), []

    def _cmd_land(self, p: list[float], frame: int | None) -> tuple[int, list]:
        return self._set_mode_command(self.FAILSAFE_MODES["LAND"]), []

    def _cmd_rtl(self, p: list[float], frame: int | None) -> tuple[int, list]:
        if self.home is None:
            return self.REFUSED, []
        return self._set_mode_command(self.FAILSAFE_MODES["RTL"]), []

    def _cmd_fence_enable(self, p: list[float], frame: int | None) -> tuple[int, list]:
        v = _param_int(p[0], 0, 2)
        if v is None:
            return self.REFUSED, []
        self.set_fence_enabled(v == 1)
        self.truth.event(self.t, "fence_enable", enabled=v == 1)
        return ACCEPTED, []

    def set_fence_enabled(self, on: bool) -> None:
        self.fence_enabled = on

    def _cmd_change_speed(self, p: list[float], frame: int | None) -> tuple[int, list]:
        kind = _param_int(p[0], 0, 3)
        speed = p[1]
        if kind is None or not _finite(speed) or speed > MAX_SPEED_M_S or (speed <= 0 and speed not in (-1.0, -2.0)):
            return self.REFUSED, []
        attr = {0: "_speed_xy", 1: "_speed_xy", 2: "_speed_up", 3: "_speed_dn"}[kind]
        if speed == -2.0:  # back to the parameter's speed
            setattr(self, attr, None)
        elif speed > 0:
            setattr(self, attr, float(speed))
        return ACCEPTED, []

    def _stream_name(self, msg_id: float) -> str | None:
        i = _param_int(msg_id, 0, 2**24 - 1)
        return telemetry.STREAM_BY_ID.get(i) if i is not None else None

    def _cmd_set_interval(self, p: list[float], frame: int | None) -> tuple[int, list]:
        name = self._stream_name(p[0])
        interval = p[1]
        if name is None or not _finite(interval) or (interval < 0 and interval != -1):
            return FAILED, []
        if interval > MAX_INTERVAL_US:  # GET_MESSAGE_INTERVAL could not say it: MESSAGE_INTERVAL's is an int32
            return DENIED, []
        if interval == -1:
            hz = 0.0
        elif interval == 0:
            hz = self._default_rates[name]
        else:
            hz = min(MAX_STREAM_HZ, 1e6 / interval)
        self._set_rate(name, hz)
        return ACCEPTED, []

    def _set_rate(self, name: str, hz: float) -> None:
        self.rates[name] = hz
        self._next_due[name] = self.t

    def _cmd_get_interval(self, p: list[float], frame: int | None) -> tuple[int, list]:
        name = self._stream_name(p[0])
        if name is None:
            return FAILED, []
        hz = self.rates[name]
        interval = min(MAX_INTERVAL_US, int(round(1e6 / hz))) if hz > 0 else -1
        return ACCEPTED, [ENC.message_interval_encode(telemetry.STREAMS[name].msg_id, interval)]

    def _cmd_request_message(self, p: list[float], frame: int | None) -> tuple[int, list]:
        name = self._stream_name(p[0])
        if name is None:
            return FAILED, []
        msgs = telemetry.STREAMS[name].build(self)
        return (ACCEPTED, msgs) if msgs else (FAILED, [])

    def _cmd_get_home(self, p: list[float], frame: int | None) -> tuple[int, list]:
        msgs = telemetry.home_position(self)
        return (ACCEPTED, msgs) if msgs else (FAILED, [])

    def _cmd_capabilities(self, p: list[float], frame: int | None) -> tuple[int, list]:
        return ACCEPTED, telemetry.autopilot_version(self)

    _COMMANDS: dict[int, Callable] = {
        M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        M.MAV_CMD_DO_SET_MODE: _cmd_do_set_mode,
        M.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        M.MAV_CMD_NAV_LAND: _cmd_land,
        M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        M.MAV_CMD_DO_FENCE_ENABLE: _cmd_fence_enable,
        M.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        M.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
        M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        M.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
    }

    def _on_set_mode(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m, component=False):
            return []
        base = int(m.base_mode)
        custom = int(m.custom_mode)
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = UNSUPPORTED
        else:
            result = self._set_mode_command(self.decode_mode(base, custom, None))
        self.truth.commands.append({"t": self.t, "type": "SET_MODE", "base_mode": base, "custom_mode": custom,
                                    "src": list(src), "result": result})
        return self._ack(self.SET_MODE_ACK_COMMAND, result, src)

    def _on_request_data_stream(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        hz = min(MAX_STREAM_HZ, float(m.req_message_rate)) if m.start_stop else 0.0
        sid = int(m.req_stream_id)
        for name, s in telemetry.STREAMS.items():
            if s.group >= 0 and (sid == M.MAV_DATA_STREAM_ALL or sid == s.group):
                self._set_rate(name, hz)
        return []

    # -- parameters
    def _param_value(self, i: int) -> Any:
        s = self.params.spec(i)
        return ENC.param_value_encode(s.name.encode("ascii"), self.params.value(i), s.type, len(self.params), i)

    def _on_param_request_list(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        return [self._param_value(i) for i in range(len(self.params))]

    def _on_param_request_read(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        if m.param_index >= 0:
            i = m.param_index if m.param_index < len(self.params) else None
        else:
            i = self.params.index(str(m.param_id))
        return [] if i is None else [self._param_value(i)]

    READ_ONLY_PARAMS = frozenset({"SYSID_THISMAV", "MAV_SYS_ID"})

    def _on_param_set(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        name = str(m.param_id)
        i = self.params.index(name)
        if i is None:
            self.truth.counters["param_set_unknown"] += 1
            return []
        ok = name not in self.READ_ONLY_PARAMS and self.params.set(name, m.param_value)
        self.truth.commands.append({"t": self.t, "type": "PARAM_SET", "name": name, "value": float(m.param_value),
                                    "src": list(src), "accepted": bool(ok)})
        if ok and name == "FENCE_ENABLE":
            self.fence_enabled = self.params[name] == 1
        return [self._param_value(i)]

    # -- missions: none stored (fences come from the config)
    def _on_mission_request_list(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        return [ENC.mission_count_encode(src[0], src[1], 0, getattr(m, "mission_type", 0))]

    def _on_mission_count(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        return [ENC.mission_ack_encode(src[0], src[1], M.MAV_MISSION_UNSUPPORTED, getattr(m, "mission_type", 0))]

    # -- setpoints
    def _on_set_position_target_local_ned(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        frame = int(m.coordinate_frame)
        if frame not in self.SETPOINT_FRAMES:
            self.truth.counters["setpoints_rejected"] += 1
            return []
        pos = (m.x, m.y, m.z)
        if frame == M.MAV_FRAME_LOCAL_OFFSET_NED and _finite(*pos):
            est = self.est_pos()
            pos = (est[0] + m.x, est[1] + m.y, est[2] + m.z)
        self._setpoint(frame, int(m.type_mask), pos, (m.vx, m.vy, m.vz), m.yaw, "local")
        return []

    def _on_set_position_target_global_int(self, m: Any, src: tuple[int, int]) -> list:
        if not self._for_me(m):
            return []
        frame = int(m.coordinate_frame)
        lat, lon = m.lat_int / 1e7, m.lon_int / 1e7
        if frame not in GLOBAL_AMSL_FRAMES | GLOBAL_REL_FRAMES or not (-90 <= lat <= 90 and -180 <= lon <= 180 and _finite(m.alt)):
            self.truth.counters["setpoints_rejected"] += 1
            return []
        alt = m.alt
        if frame in GLOBAL_REL_FRAMES:
            home_d = float(self.home[2]) if self.home is not None else 0.0
            alt = self.world.origin.alt_m - home_d + m.alt
        pos = self.world.origin.to_ned(lat, lon, alt)
        self._setpoint(M.MAV_FRAME_LOCAL_NED, int(m.type_mask), pos, (m.vx, m.vy, m.vz), m.yaw, "global")
        return []

    def _setpoint(self, frame: int, mask: int, pos: tuple, vel: tuple, yaw: float, source: str) -> None:
        use_pos = not mask & POS_IGNORE
        use_vel = not mask & VEL_IGNORE
        use_yaw = not mask & YAW_IGNORE and _finite(yaw)  # a NaN yaw means 'keep the heading'
        ok = (
            (use_pos or use_vel or use_yaw)
            and (not use_pos or (_finite(*pos) and max(abs(x) for x in pos) <= MAX_TARGET_M))
            and (not use_vel or (_finite(*vel) and max(abs(x) for x in vel) <= MAX_SPEED_M_S))
            and (not use_yaw or (_finite(yaw) and abs(yaw) <= 100.0))
        )
        if not ok:
            self.truth.counters["setpoints_rejected"] += 1
            return
        sp = Setpoint(
            self.t, frame, mask,
            tuple(float(x) for x in pos) if use_pos else None,  # type: ignore[arg-type]
            tuple(float(x) for x in vel) if (use_vel and not use_pos) else None,  # type: ignore[arg-type]
            float(yaw) if use_yaw else None, source,
        )
        accepted = self.accept_setpoint(sp)
        if accepted:
            if sp.yaw_rad is None:
                auto = self.auto_yaw(sp)
                if auto is not None:
                    self._yaw_hold = auto
            else:
                self._yaw_hold = sp.yaw_rad
            self.last_setpoint_t = self.t
        else:
            self.truth.counters["setpoints_ignored"] += 1
        key = (sp.pos, sp.vel, sp.yaw_rad, mask, accepted)
        if key != self._last_recorded_sp:
            self._last_recorded_sp = key
            self.truth.commands.append({"t": self.t, "type": "SETPOINT", "source": source, "frame": frame, "type_mask": mask,
                                        "pos": sp.pos, "vel": sp.vel, "yaw": sp.yaw_rad, "accepted": accepted})
