"""Onboard sensors: the gas sensor and the four horizontal rangefinders.

Gas sensor: the true field at the vehicle's true position, through a
first-order lag ``y' = (c - y)/τ`` (exact discretisation per physics step,
τ = ``lag_s``; none when 0), plus white Gaussian noise of standard deviation
``noise_std`` at each published reading.  Readings are not clipped at 0, so
the noise stays unbiased.

Rangefinders: four body-fixed beams (forward, right, back, left = MAVLink
``MAV_SENSOR_ROTATION_NONE, YAW_90, YAW_180, YAW_270``), each the distance to
the first obstacle cell along the beam, up to ``max_m``; with the nose
north they point N, E, S, W.  OBSTACLE_DISTANCE scans 72 beams at 5°.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.mav import mavlink
from firmware_sim.world import World

#: (MAVLink orientation, beam angle from the nose in degrees) of the four rangefinders.
RANGE_BEAMS: tuple[tuple[int, float], ...] = (
    (mavlink.MAV_SENSOR_ROTATION_NONE, 0.0),
    (mavlink.MAV_SENSOR_ROTATION_YAW_90, 90.0),
    (mavlink.MAV_SENSOR_ROTATION_YAW_180, 180.0),
    (mavlink.MAV_SENSOR_ROTATION_YAW_270, 270.0),
)
SCAN_INCREMENT_DEG = 5
SCAN_BEAMS = 360 // SCAN_INCREMENT_DEG


class GasSensor:
    def __init__(self, world: World, rng: np.random.Generator, noise_std: float, lag_s: float) -> None:
        self.world = world
        self.rng = rng
        self.noise_std = float(noise_std)
        self.lag_s = float(lag_s)
        self._state: float | None = None

    def step(self, dt: float, north: float, east: float) -> None:
        """Advance the lag filter; a no-op without lag (the reading is then instantaneous)."""
        if self.lag_s <= 0:
            return
        c = self.world.concentration(north, east)
        if self._state is None:
            self._state = c
        else:
            self._state += (c - self._state) * (1.0 - math.exp(-dt / self.lag_s))

    def reading(self, north: float, east: float) -> tuple[float, float]:
        """``(measured, true)`` at the vehicle's true position."""
        truth = self.world.concentration(north, east)
        base = truth if (self.lag_s <= 0 or self._state is None) else self._state
        noise = self.noise_std * float(self.rng.standard_normal()) if self.noise_std > 0 else 0.0
        return base + noise, truth


def beam_ranges(world: World, north: float, east: float, yaw_deg: float, offsets_deg: np.ndarray) -> np.ndarray:
    """Distances (m, inf where nothing) along body-fixed beams at ``offsets_deg`` from the nose."""
    return world.ranges(north, east, (yaw_deg + np.asarray(offsets_deg, dtype=np.float64)) % 360.0)
