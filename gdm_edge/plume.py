"""Gaussian plume fields (paper Eq. 6, Table I) and the obstacle shadow.

Eq. 6 gives the concentration at crosswind offset ``y`` and height ``z``:

    c(y, z) = G / (2π σy σz W) · exp(-y² / 2σy²)
              · [exp(-(z-h)² / 2σz²) + exp(-(z+h)² / 2σz²)]

with release rate ``G`` (g/s), wind speed ``W`` (m/s), source height ``h`` and
the spreads σy, σz of the stability class (Table I).  The paper maps in 2-D, so
the concentration of a cell is the sum of Eq. 6 over a fixed set of z levels.
Eq. 6 has no downwind dependence: the plume is a Gaussian ridge that starts at
the source and runs downwind; upwind of the source (downwind distance ≤ 0) the
concentration is 0.

Geometry is in *plume metres*; ``PlumeConfig.cell_m`` says how many plume
metres one grid cell spans.  Positions are (row, col) in cell units, the
wind direction ``θ`` is the direction the wind blows *towards*, measured from
the +row axis ("top to bottom" in a figure) towards the +col axis.

Choices the paper leaves unsaid (h, z range, source placement, wind, cell
scale, obstacle shadow) are fields here; ``docs/plume.md`` gives the reasons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gdm_edge.errors import ConfigError
from gdm_edge.grid import Grid, Obstacle

#: Pasquill stability classes A–F with Table I's (σy, σz).
STABILITY: dict[str, tuple[float, float]] = {
    "very_unstable": (2.92206, 1.38403),
    "moderately_unstable": (2.03447, 1.08212),
    "slightly_unstable": (1.32307, 0.81559),
    "neutral": (0.93636, 0.60371),
    "moderately_stable": (0.96506, 0.65967),
    "very_stable": (0.83042, 0.56893),
}
GAS_NAMES: tuple[str, ...] = tuple(STABILITY)
PASQUILL_LETTERS: dict[str, str] = dict(zip("ABCDEF", GAS_NAMES))


def parse_gas(name: str) -> str:
    """Canonical gas name from a name or a Pasquill letter (A–F)."""
    key = str(name).strip()
    if key.upper() in PASQUILL_LETTERS:
        return PASQUILL_LETTERS[key.upper()]
    key = key.lower().replace("-", "_").replace(" ", "_")
    if key in STABILITY:
        return key
    raise ConfigError("gas", name, "one of " + ", ".join(GAS_NAMES) + " (or A-F)")


def parse_gas_list(text: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """``"all"``, one name, or a comma list → tuple of canonical names."""
    items = text.split(",") if isinstance(text, str) else list(text)
    items = [s.strip() for s in items if str(s).strip()]
    if not items:
        raise ConfigError("gas", text, "a gas name, a comma list, or 'all'")
    if len(items) == 1 and items[0].lower() == "all":
        return GAS_NAMES
    out: list[str] = []
    for s in items:
        g = parse_gas(s)
        if g not in out:
            out.append(g)
    return tuple(out)


#: Most z levels Eq. 6 is summed over (z_min_m to z_max_m by z_step_m).
MAX_Z_LEVELS = 1000


@dataclass(frozen=True)
class PlumeConfig:
    release_rate_g_s: float = 40.0
    """G of Eq. 6 (the paper fixes 40)."""
    wind_speed_m_s: float = 5.0
    """W of Eq. 6 (the paper fixes 5)."""
    source_height_m: float = 1.0
    """h of Eq. 6: a leak near the ground."""
    z_min_m: float = 0.0
    """Lowest z level summed over."""
    z_max_m: float = 4.0
    """Highest z level summed over."""
    z_step_m: float = 0.5
    """Spacing of the z levels summed over."""
    cell_m: float = 1.0
    """Plume metres per grid cell (Table I's spreads are in these metres)."""
    source_margin_cells: float = 2.0
    """The source is drawn uniformly at least this far inside the grid edge."""
    wind_dir_deg: float | None = None
    """Fixed wind direction (towards, from +row towards +col); None draws it uniformly per episode."""
    shadow_floor: float = 0.25
    """Obstacle shadow: fraction of the concentration left just behind the block."""
    shadow_recovery_cells: float = 3.0
    """Obstacle shadow: e-folding distance (cells) over which the deficit recovers downwind."""

    def __post_init__(self) -> None:
        for name in ("release_rate_g_s", "wind_speed_m_s", "z_step_m", "cell_m", "shadow_recovery_cells"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"plume.{name}", v, "a finite number > 0")
        for name in ("z_min_m", "z_max_m", "source_height_m", "source_margin_cells"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"plume.{name}", getattr(self, name), "a finite number")
        if not self.z_max_m >= self.z_min_m:
            raise ConfigError("plume.z_max_m", self.z_max_m, f"a number >= z_min_m ({self.z_min_m})")
        if (self.z_max_m - self.z_min_m) / self.z_step_m > MAX_Z_LEVELS:
            raise ConfigError("plume.z_step_m", self.z_step_m, f"a step giving at most {MAX_Z_LEVELS} levels from z_min_m "
                              f"to z_max_m")
        if self.source_margin_cells < 0:
            raise ConfigError("plume.source_margin_cells", self.source_margin_cells, "a number of cells >= 0")
        if self.wind_dir_deg is not None and not math.isfinite(self.wind_dir_deg):
            raise ConfigError("plume.wind_dir_deg", self.wind_dir_deg, "a finite number of degrees, or unset")
        if not 0.0 <= self.shadow_floor <= 1.0:
            raise ConfigError("plume.shadow_floor", self.shadow_floor, "a number in [0, 1]")

    def z_levels(self) -> np.ndarray:
        n = int(math.floor((self.z_max_m - self.z_min_m) / self.z_step_m + 1e-9)) + 1
        return self.z_min_m + self.z_step_m * np.arange(n)


def eq6_column(y_m: np.ndarray, sigma_y: float, sigma_z: float, cfg: PlumeConfig) -> np.ndarray:
    """Eq. 6 summed over the configured z levels, as a function of crosswind offset (m)."""
    z = cfg.z_levels()
    h = cfg.source_height_m
    zterm = np.exp(-((z - h) ** 2) / (2 * sigma_z**2)) + np.exp(-((z + h) ** 2) / (2 * sigma_z**2))
    pre = cfg.release_rate_g_s / (2 * math.pi * sigma_y * sigma_z * cfg.wind_speed_m_s)
    return pre * np.exp(-(np.asarray(y_m) ** 2) / (2 * sigma_y**2)) * zterm.sum()


@dataclass(frozen=True)
class Plume:
    """One plume instance: gas class, source position, wind direction."""

    gas: str
    source_row: float
    source_col: float
    wind_dir_rad: float
    config: PlumeConfig = PlumeConfig()
    obstacle: Obstacle | None = None

    @property
    def wind_unit(self) -> np.ndarray:
        """Downwind unit vector in (row, col)."""
        return np.array([math.cos(self.wind_dir_rad), math.sin(self.wind_dir_rad)])

    def _frame(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.asarray(points, dtype=np.float64).reshape(-1, 2) - np.array([self.source_row, self.source_col])
        w = self.wind_unit
        x = d @ w  # downwind, cells
        y = d @ np.array([-w[1], w[0]])  # crosswind, cells
        return x, y

    def concentration(self, points: np.ndarray) -> np.ndarray:
        """Concentration at ``[N, 2]`` (row, col) points (fractional allowed)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        sy, sz = STABILITY[self.gas]
        x, y = self._frame(pts)
        c = np.where(x > 0, eq6_column(y * self.config.cell_m, sy, sz, self.config), 0.0)
        if self.obstacle is not None:
            c = c * self.shadow_factor(pts, x)
        return c

    def shadow_factor(self, points: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """Attenuation from the obstacle: 0 inside it, reduced in its downwind shadow.

        A point is shadowed when the straight upwind line from it back to the
        source's crosswind line crosses the block; the gas arriving there has
        passed the block.  Just behind the block the concentration keeps
        ``shadow_floor`` of its value; the deficit recovers exponentially with
        the distance ``d`` behind the block's downwind face:
        ``factor = 1 - (1 - floor) · exp(-d / recovery)``.
        """
        o = self.obstacle
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if o is None:
            return np.ones(len(pts))
        if x is None:
            x, _ = self._frame(pts)
        lo = np.array([o.row - 0.5, o.col - 0.5])
        hi = np.array([o.row + o.height - 0.5, o.col + o.width - 0.5])
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        w = self.wind_unit
        # Slab intersection of the upwind ray p - t·w, t in [0, x], with the block.
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(np.abs(w) > 1e-12, -1.0 / np.where(np.abs(w) > 1e-12, w, 1.0), np.inf)
            t1 = (lo - pts) * inv
            t2 = (hi - pts) * inv
        tmin = np.where(np.abs(w) > 1e-12, np.minimum(t1, t2), np.where((pts >= lo) & (pts <= hi), -np.inf, np.inf))
        tmax = np.where(np.abs(w) > 1e-12, np.maximum(t1, t2), np.where((pts >= lo) & (pts <= hi), np.inf, -np.inf))
        t_enter = np.max(tmin, axis=1)
        t_exit = np.min(tmax, axis=1)
        hit = (t_exit >= np.maximum(t_enter, 0.0)) & (t_enter <= np.maximum(x, 0.0)) & ~inside
        d = np.maximum(t_enter, 0.0)
        cfg = self.config
        factor = 1.0 - (1.0 - cfg.shadow_floor) * np.exp(-d / cfg.shadow_recovery_cells)
        out = np.where(hit, factor, 1.0)
        return np.where(inside, 0.0, out)

    def field(self, grid: Grid) -> np.ndarray:
        """Concentration at every cell centre, ``[size, size]`` float64."""
        return self.concentration(grid.coords()).reshape(grid.size, grid.size)


def sample_plume(
    rng: np.random.Generator,
    gas: str,
    grid: Grid,
    config: PlumeConfig = PlumeConfig(),
) -> Plume:
    """Draw a plume: source uniform in the grid (inside the margin, outside the
    obstacle), wind direction uniform on the circle unless fixed.

    Draw order (source row, source col, wind) is part of the determinism
    contract: the batched training environment draws the same way.
    """
    gas = parse_gas(gas)
    m = min(config.source_margin_cells, (grid.size - 1) / 2)
    lo, hi = m, grid.size - 1 - m
    obs_mask = grid.obstacle_mask()
    for _ in range(1000):
        r = float(rng.uniform(lo, hi))
        c = float(rng.uniform(lo, hi))
        if not obs_mask[int(round(r)), int(round(c))]:
            break
    theta = float(rng.uniform(0.0, 2 * math.pi))
    if config.wind_dir_deg is not None:
        theta = math.radians(config.wind_dir_deg)
    return Plume(gas, r, c, theta, config, grid.obstacle)
