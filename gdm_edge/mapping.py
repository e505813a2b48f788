"""Cell ↔ local-NED mapping: the only place where cells become metres.

A grid is placed in the vehicle's local NED frame by

* ``origin_north_m, origin_east_m`` — the NED position of cell (0, 0)'s centre,
* ``cell_size_m`` — the side of one cell,
* ``heading_deg`` — the rotation of the grid's axes from north (clockwise,
  as a compass heading): ``Action.UP`` (row − 1) points along ``heading_deg``
  and ``Action.RIGHT`` (column + 1) points along ``heading_deg + 90``,
* ``altitude_m`` — flight altitude above the ground, whose NED down is
  ``ground_down_m`` (so ``down = ground_down_m - altitude_m``).  The local
  frame's origin is where the autopilot's estimator set it (ArduPilot: the first
  GPS fix; PX4: when the estimator started), not necessarily on the ground the
  vehicle takes off from: gdm-fly sets ``ground_down_m`` to the vehicle's NED
  down at take-off.

So with heading 0, UP is north, RIGHT is east, DOWN south, LEFT west:

    north = origin_north - i·s·cos(h) - j·s·sin(h)
    east  = origin_east  - i·s·sin(h) + j·s·cos(h)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gdm_edge.errors import ConfigError


#: Highest flight altitude above take-off gdm-fly takes, m: MAVLink carries setpoints as float32, so
#: 1e300 m passed a finiteness check and raised OverflowError in the take-off command, airborne.
MAX_ALTITUDE_M = 1000.0
#: Largest |north| or |east| of a given grid origin in the local NED frame, m: a flat tangent plane,
#: where float32 still resolves a centimetre.
MAX_ORIGIN_M = 100_000.0


@dataclass(frozen=True)
class GridMapping:
    origin_north_m: float = 0.0
    """NED north of cell (0, 0)'s centre."""
    origin_east_m: float = 0.0
    """NED east of cell (0, 0)'s centre."""
    cell_size_m: float = 2.0
    """Side length of one cell in metres."""
    heading_deg: float = 0.0
    """Compass direction of the grid's UP axis (row − 1)."""
    altitude_m: float = 5.0
    """Flight altitude above the ground (the take-off point)."""
    ground_down_m: float = 0.0
    """NED down of the ground the altitude is measured from (the vehicle's down at take-off)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell_size_m) and 0 < self.cell_size_m <= 1000):  # 1e308 m: an infinite setpoint
            raise ConfigError("cell_size_m", self.cell_size_m, "a number of metres in (0, 1000]")
        if not math.isfinite(self.altitude_m):
            raise ConfigError("altitude_m", self.altitude_m, "a finite number")
        for name in ("origin_north_m", "origin_east_m", "heading_deg", "ground_down_m"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(name, getattr(self, name), "a finite number")

    @property
    def _axes(self) -> tuple[np.ndarray, np.ndarray]:
        h = math.radians(self.heading_deg)
        up = np.array([math.cos(h), math.sin(h)])  # (north, east) of UP
        right = np.array([-math.sin(h), math.cos(h)])  # (north, east) of RIGHT
        return up, right

    def cell_to_ned(self, row: float, col: float) -> tuple[float, float, float]:
        """NED position (north, east, down) of a (possibly fractional) cell centre."""
        up, right = self._axes
        ne = np.array([self.origin_north_m, self.origin_east_m]) + self.cell_size_m * (-row * up + col * right)
        return float(ne[0]), float(ne[1]), float(self.ground_down_m) - float(self.altitude_m)

    def ned_to_rowcol(self, north: float, east: float) -> tuple[float, float]:
        """Continuous (row, col) of a NED position (inverse of :meth:`cell_to_ned`)."""
        up, right = self._axes
        d = np.array([north - self.origin_north_m, east - self.origin_east_m]) / self.cell_size_m
        return float(-d @ up), float(d @ right)

    def ned_to_cell(self, north: float, east: float) -> tuple[int, int]:
        """The cell containing a NED position (may lie outside the grid)."""
        r, c = self.ned_to_rowcol(north, east)
        return int(math.floor(r + 0.5)), int(math.floor(c + 0.5))

    def yaw_deg(self) -> float:
        """Vehicle yaw that aligns its body axes with the grid (nose along UP)."""
        return float(self.heading_deg % 360.0)

    def with_origin(self, north_m: float, east_m: float) -> "GridMapping":
        from dataclasses import replace

        return replace(self, origin_north_m=float(north_m), origin_east_m=float(east_m))
