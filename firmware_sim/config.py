"""The simulator's configuration: one frozen dataclass, each field documented.

``SimConfig.world()`` builds the world the vehicle flies in from the
foundation's definitions: the grid from ``EnvConfig(grid_size, obstacle).grid``,
the plume from ``sample_plume(episode_rng(seed), gas, grid, plume)`` (so the
field equals the one ``GDMEnv.reset(seed)`` draws for the same gas and seed),
and the cell↔NED placement from ``GridMapping``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from gdm_edge.env import EnvConfig, episode_rng
from gdm_edge.errors import ConfigError
from gdm_edge.mapping import GridMapping
from gdm_edge.plume import PlumeConfig, parse_gas, sample_plume

from firmware_sim.mav import mavlink
from firmware_sim.world import GeoOrigin, World

AUTOPILOTS = ("ardupilot", "px4")

#: The vehicle types a HEARTBEAT can name (``SimConfig.mav_type``), without their MAV_TYPE_ prefix.
MAV_TYPES = frozenset(e.name.removeprefix("MAV_TYPE_") for k, e in mavlink.enums["MAV_TYPE"].items()
                      if not e.name.endswith("ENUM_END"))

#: The parameter that holds the vehicle's MAVLink system id, per autopilot (``SimConfig.system_id``).
SYSID_PARAMS = {"ardupilot": "SYSID_THISMAV", "px4": "MAV_SYS_ID"}

#: SITL default locations: ArduPilot's CMAC field (Canberra), PX4's Zurich Irchel park.
DEFAULT_ORIGIN = {
    "ardupilot": (-35.363262, 149.165237, 584.0),
    "px4": (47.397742, 8.545594, 488.0),
}


#: Bound on every physical setting (metres, m/s, seconds, Hz): beyond it the MAVLink float fields
#: overflow (1e308 m of GPS noise was a loop failure mid-run, not an error at start).
MAX_MAGNITUDE = 1e6
#: The longest rangefinder range: DISTANCE_SENSOR sends centimetres as a uint16 whose 65535 means
#: "unknown", and "nothing in range" is the maximum + 1 cm (655.35 m was a loop failure mid-run).
MAX_RANGE_M = 655.33


def _finite(name: str, v: float, positive: bool = False, nonneg: bool = False, bounded: bool = True) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(name, v, "a finite number")
    if bounded and abs(v) > MAX_MAGNITUDE:
        raise ConfigError(name, v, f"a number of magnitude <= {MAX_MAGNITUDE:g}")
    if positive and not v > 0:
        raise ConfigError(name, v, "a number > 0")
    if nonneg and v < 0:
        raise ConfigError(name, v, "a number >= 0")


@dataclass(frozen=True)
class SimConfig:
    autopilot: str = "ardupilot"
    """Which autopilot to behave like: ardupilot (Copter) or px4."""
    gas: str = "neutral"
    """Gas / stability class of the plume (a name or a Pasquill letter A-F)."""
    seed: int = 0
    """Seed of the plume and of every random stream of the sim."""
    grid_size: int = 16
    """l: the gas grid is l × l cells."""
    obstacle: bool = False
    """Place the 3×2 obstacle block (solid: entering it is a crash)."""
    cell_size_m: float = 2.0
    """Side of one grid cell in metres."""
    heading_deg: float = 0.0
    """Compass direction of the grid's UP axis."""
    origin_north_m: float = 0.0
    """NED north of cell (0, 0)'s centre (default: home)."""
    origin_east_m: float = 0.0
    """NED east of cell (0, 0)'s centre (default: home)."""
    altitude_m: float = 5.0
    """Flight altitude of the grid mapping (recorded in the truth; the field is 2-D)."""
    start_north_m: float = 0.0
    """Where the vehicle boots, NED north (the local origin is NED 0)."""
    start_east_m: float = 0.0
    """Where the vehicle boots, NED east."""
    origin_lat_deg: float | None = None
    """Latitude of NED 0; None: the autopilot's SITL default."""
    origin_lon_deg: float | None = None
    """Longitude of NED 0; None: the autopilot's SITL default."""
    origin_alt_m: float | None = None
    """Ground altitude above sea level at NED 0; None: the autopilot's SITL default."""
    estimate_ready_s: float = 2.0
    """Seconds after boot until GPS fix and position estimate (arming refused before)."""
    physics_dt_s: float = 0.02
    """Physics and telemetry step (streams cannot exceed 1/dt Hz)."""
    wind_north_m_s: float = 0.0
    """Steady wind drift, north component (m/s, the direction it blows towards)."""
    wind_east_m_s: float = 0.0
    """Steady wind drift, east component."""
    wind_gust_m_s: float = 0.0
    """Standard deviation of the gusts added to the drift (Gauss-Markov, 2 s correlation)."""
    gps_noise_m: float = 0.0
    """Standard deviation of the position-estimate error (Gauss-Markov, 5 s correlation)."""
    estimate_offset_down_m: float = 0.0
    """Constant error of the estimate's down axis (m): the local frame's origin is not on the take-off
    ground (set at a first GPS fix elsewhere, baro drift), so LOCAL_POSITION_NED z reads this on the
    ground; home is there too. Negative: the origin lies below the ground."""
    gas_rate_hz: float = 5.0
    """Default rate of NAMED_VALUE_FLOAT "GAS"."""
    gas_noise_std: float = 0.0
    """Standard deviation of the white noise on each GAS reading (concentration units)."""
    gas_lag_s: float = 0.0
    """Time constant of the gas sensor's first-order response (0: instantaneous)."""
    range_max_m: float = 10.0
    """Maximum range of the rangefinders, at most ``MAX_RANGE_M`` (655.33 m)."""
    hover_current_a: float = 15.0
    """Battery current while flying (A); 2 A armed on the ground, 0.5 A disarmed."""
    fence_polygon: tuple[tuple[float, float], ...] | None = None
    """Inclusion polygon of the geofence, NED (north, east) vertices; None: no polygon."""
    link_timeout_scale: float = 1.0
    """Multiplier on link-loss timeouts (heartbeat, offboard stream); the runner sets it to the speedup."""
    trajectory_hz: float = 10.0
    """Rate of the truth trajectory samples."""
    params: tuple[tuple[str, float], ...] = ()
    """Parameter overrides at boot, (NAME, value) pairs."""
    system_id: int | None = None
    """MAVLink system id of the vehicle (component 1), 1..250. None: the autopilot's own id parameter in
    ``params`` (SYSID_THISMAV, MAV_SYS_ID), as a real one takes it, else 1 (``sysid`` is the one in
    use); the parameter reads it either way. Both given must agree."""
    mav_type: str = "QUADROTOR"
    """The HEARTBEAT's vehicle type, a MAV_TYPE name without its prefix (HEXAROTOR, GROUND_ROVER ...);
    the physics stay a multicopter's whatever it says."""
    plume: PlumeConfig = field(default_factory=PlumeConfig)
    """Plume model settings (gdm_edge.plume)."""

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError("autopilot", self.autopilot, "ardupilot or px4")
        object.__setattr__(self, "gas", parse_gas(self.gas))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", self.seed, "an integer >= 0")
        for name in ("cell_size_m", "physics_dt_s", "gas_rate_hz", "range_max_m", "link_timeout_scale", "trajectory_hz"):
            _finite(name, getattr(self, name), positive=True)
        for name in ("estimate_ready_s", "wind_gust_m_s", "gps_noise_m", "gas_noise_std", "gas_lag_s", "hover_current_a"):
            # estimate_ready_s is only compared with the clock: 1e9 s is a position estimate never ready
            _finite(name, getattr(self, name), nonneg=True, bounded=name != "estimate_ready_s")
        for name in ("heading_deg", "origin_north_m", "origin_east_m", "altitude_m", "start_north_m", "start_east_m",
                     "wind_north_m_s", "wind_east_m_s", "estimate_offset_down_m"):
            _finite(name, getattr(self, name))
        if self.range_max_m > MAX_RANGE_M:
            raise ConfigError("range_max_m", self.range_max_m, f"a range in (0, {MAX_RANGE_M:g}] m (DISTANCE_SENSOR's "
                                                               "uint16 of cm, 65535 meaning unknown)")
        if not 1e-4 <= self.physics_dt_s <= 0.1:  # 1e-300 s never reached the next telemetry tick
            raise ConfigError("physics_dt_s", self.physics_dt_s, "a step in [0.0001, 0.1] s")
        if self.origin_alt_m is not None:
            _finite("origin_alt_m", self.origin_alt_m)
        if self.origin_lat_deg is not None and not -90 < self.origin_lat_deg < 90:
            raise ConfigError("origin_lat_deg", self.origin_lat_deg, "a latitude in (-90, 90)")
        if self.origin_lon_deg is not None and not -180 <= self.origin_lon_deg <= 180:
            raise ConfigError("origin_lon_deg", self.origin_lon_deg, "a longitude in [-180, 180]")
        if self.fence_polygon is not None:
            poly = tuple((float(n), float(e)) for n, e in self.fence_polygon)
            if len(poly) < 3 or not all(math.isfinite(v) for p in poly for v in p):
                raise ConfigError("fence_polygon", self.fence_polygon, "three or more finite (north, east) vertices")
            object.__setattr__(self, "fence_polygon", poly)
        if not (isinstance(self.mav_type, str) and self.mav_type.upper().removeprefix("MAV_TYPE_") in MAV_TYPES):
            raise ConfigError("mav_type", self.mav_type, "a MAV_TYPE name (QUADROTOR, HEXAROTOR, GROUND_ROVER ...)")
        object.__setattr__(self, "mav_type", self.mav_type.upper().removeprefix("MAV_TYPE_"))
        self._system_id()  # a system_id and an id parameter that disagree: refused here, not at the start

    @property
    def sysid(self) -> int:
        """The vehicle's system id: ``system_id``, else the autopilot's id parameter in ``params``
        (``SYSID_PARAMS``), else 1. --param SYSID_THISMAV=3 was taken and the vehicle still sent as
        system 1."""
        return self._system_id()

    def _system_id(self) -> int:
        name = SYSID_PARAMS[self.autopilot]
        sid = self.system_id
        if isinstance(sid, bool) or not (sid is None or isinstance(sid, int)) or (sid is not None and not 1 <= sid <= 250):
            raise ConfigError("system_id", sid, "an integer in 1..250")
        given = [v for k, v in self.params if k == name]
        if not given:
            return 1 if sid is None else sid
        v = given[-1]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v == round(v) and 1 <= v <= 250):
            raise ConfigError("param", f"{name}={v}", "a system id, an integer in 1..250")
        if sid is not None and sid != int(v):
            raise ConfigError("system_id", sid, f"the system id param {name} gives ({int(v)}), or one of the two alone")
        return int(v)

    def env_config(self) -> EnvConfig:
        return EnvConfig(grid_size=self.grid_size, obstacle=self.obstacle, plume=self.plume)

    def mapping(self) -> GridMapping:
        return GridMapping(
            origin_north_m=self.origin_north_m,
            origin_east_m=self.origin_east_m,
            cell_size_m=self.cell_size_m,
            heading_deg=self.heading_deg,
            altitude_m=self.altitude_m,
        )

    def geo_origin(self) -> GeoOrigin:
        lat, lon, alt = DEFAULT_ORIGIN[self.autopilot]
        return GeoOrigin(
            lat if self.origin_lat_deg is None else float(self.origin_lat_deg),
            lon if self.origin_lon_deg is None else float(self.origin_lon_deg),
            alt if self.origin_alt_m is None else float(self.origin_alt_m),
        )

    def world(self) -> World:
        env = self.env_config()
        grid = env.grid
        plume = sample_plume(episode_rng(self.seed), self.gas, grid, env.plume)
        w = World(grid, plume, self.mapping(), self.geo_origin())
        if w.solid_cell(self.start_north_m, self.start_east_m) is not None:
            raise ConfigError("start", f"{self.start_north_m},{self.start_east_m}", "a start position outside the obstacle cells")
        return w
