"""The world the simulated vehicle flies in: the gas field, the obstacle cells, the map datum.

The plume lives in grid (row, col) coordinates (``gdm_edge.plume``); the
vehicle lives in local NED metres.  ``gdm_edge.mapping.GridMapping`` is the
only conversion between the two: the sensor samples
``plume.concentration(mapping.ned_to_rowcol(north, east))`` and an obstacle
cell is the set of NED points whose ``mapping.ned_to_cell`` is that cell.
Obstacle cells are solid columns of unlimited height; outside the grid is
open air.

Global coordinates use a flat-earth (equirectangular) projection around the
local origin, which is exact to centimetres over the few hundred metres a
mapping flight covers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gdm_edge.grid import Grid
from gdm_edge.mapping import GridMapping
from gdm_edge.plume import Plume

EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class GeoOrigin:
    """The global position of the local NED origin (the EKF origin, here the boot position)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    """Altitude above mean sea level of NED down = 0 (the ground)."""

    def to_global(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        lat = self.lat_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m - down

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        north = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return north, east, self.alt_m - alt_m


class World:
    """Field, obstacles and datum; pure queries, no state."""

    def __init__(self, grid: Grid, plume: Plume, mapping: GridMapping, origin: GeoOrigin) -> None:
        self.grid = grid
        self.plume = plume
        self.mapping = mapping
        self.origin = origin
        self.field = plume.field(grid)
        self._solid = grid.obstacle_mask()
        cells = np.argwhere(self._solid).astype(np.float64)
        self._box_lo = cells - 0.5
        self._box_hi = cells + 0.5
        # The mapping is affine: (row, col) per metre of north and of east.
        r0 = np.array(mapping.ned_to_rowcol(0.0, 0.0))
        self._per_north = np.array(mapping.ned_to_rowcol(1.0, 0.0)) - r0
        self._per_east = np.array(mapping.ned_to_rowcol(0.0, 1.0)) - r0

    def rowcol(self, north: float, east: float) -> tuple[float, float]:
        return self.mapping.ned_to_rowcol(north, east)

    def concentration(self, north: float, east: float) -> float:
        """The true concentration at a NED position (the 2-D field; altitude does not enter)."""
        return float(self.plume.concentration(np.array([self.rowcol(north, east)]))[0])

    def solid_cell(self, north: float, east: float) -> tuple[int, int] | None:
        """The obstacle cell containing a NED position, or None."""
        cell = self.mapping.ned_to_cell(north, east)
        if self.grid.in_bounds(cell) and self._solid[cell]:
            return cell
        return None

    def ranges(self, north: float, east: float, bearings_deg: np.ndarray) -> np.ndarray:
        """Distance (m) along each compass bearing to the first obstacle cell; inf where none.

        A ray/box slab test against every obstacle cell, in grid coordinates,
        with the ray parameter in metres (the direction is per metre).
        """
        b = np.radians(np.asarray(bearings_deg, dtype=np.float64)).reshape(-1, 1)
        if len(self._box_lo) == 0:
            return np.full(b.shape[0], np.inf)
        p = np.array(self.rowcol(north, east))
        d = np.cos(b) * self._per_north + np.sin(b) * self._per_east  # [k, 2] cells per metre
        lo = self._box_lo[None, :, :] - p  # [1, m, 2]
        hi = self._box_hi[None, :, :] - p
        dd = d[:, None, :]  # [k, 1, 2]
        small = np.abs(dd) < 1e-12
        # A ray parallel to a slab: no constraint inside it, never a hit outside it.
        inside = (lo <= 0) & (hi >= 0)
        safe = np.where(small, 1.0, dd)
        t1 = np.where(small, np.where(inside, -np.inf, np.inf), lo / safe)
        t2 = np.where(small, np.inf, hi / safe)
        t_enter = np.max(np.minimum(t1, t2), axis=2)  # [k, m]
        t_exit = np.min(np.maximum(t1, t2), axis=2)
        hit = t_exit >= np.maximum(t_enter, 0.0)
        dist = np.where(hit, np.maximum(t_enter, 0.0), np.inf)
        return dist.min(axis=1)
