"""A kinematic multicopter: position and velocity under speed and acceleration limits.

No rotor dynamics: the vehicle's air-relative velocity ``v`` follows a
demanded velocity ``v*`` with ``|dv/dt| <= a_max`` (horizontal and vertical
separately), and the ground velocity is ``v + wind``.  A position demand is
turned into ``v*`` by ArduPilot's square-root controller (AC_PosControl):

    v*(e) = k·e                          for e <= a/k²
    v*(e) = sqrt(2·a·(e - a/(2k²)))      beyond,

capped at the speed limit, with ``e`` the distance to the target, so the
vehicle brakes at ``a_max`` and settles exponentially (time constant 1/k)
in the last metres.  A disarmed vehicle above the ground falls at g.

Disturbances are first-order Gauss–Markov processes (``GaussMarkov``): the
wind gust added to the ground velocity, and the position-estimate error
(GPS noise) that the controller and the telemetry see but the world does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class Limits:
    speed_xy: float
    """Maximum horizontal speed, m/s."""
    speed_up: float
    """Maximum climb rate, m/s."""
    speed_dn: float
    """Maximum descent rate, m/s."""
    accel_xy: float
    """Maximum horizontal acceleration, m/s²."""
    accel_z: float
    """Maximum vertical acceleration, m/s²."""
    kp_xy: float = 2.0
    """Position gain of the square-root controller near the target, 1/s."""
    kp_z: float = 2.0
    yaw_rate_deg_s: float = 90.0


@dataclass
class Demand:
    """What the flight mode asks of the vehicle this step (None: hold velocity at zero on that axis)."""

    north: float | None = None
    east: float | None = None
    down: float | None = None
    vel_north: float | None = None
    vel_east: float | None = None
    vel_down: float | None = None
    yaw_rad: float | None = None


def sqrt_controller(error: float, kp: float, accel: float) -> float:
    """Demanded speed toward a target ``error`` metres away (ArduPilot's sqrt_controller)."""
    linear = accel / (kp * kp)
    if error <= linear:
        return kp * error
    return math.sqrt(2.0 * accel * (error - linear / 2.0))


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class GaussMarkov:
    """``x' = -x/τ + σ·sqrt(2/τ)·w``: stationary standard deviation σ, correlation time τ.

    Stepped by its exact discretisation, ``x ← a·x + σ·sqrt(1 − a²)·w`` with ``a = exp(−dt/τ)``, so
    its statistics do not depend on the physics step: from rest, ``Var x(t) = σ²(1 − exp(−2t/τ))``
    and the correlation over a lag ``s`` is ``exp(−s/τ)``, for any ``dt`` (an Euler step would
    settle at ``σ²/(1 − dt/2τ)`` and diverge past ``dt = 2τ``)."""

    def __init__(self, rng: np.random.Generator, sigma: float, tau_s: float, dims: int) -> None:
        self.rng = rng
        self.sigma = float(sigma)
        self.tau = float(tau_s)
        self.x = np.zeros(dims)

    def step(self, dt: float) -> np.ndarray:
        if self.sigma > 0:
            w = self.rng.standard_normal(self.x.shape)
            a = math.exp(-dt / self.tau)
            self.x = self.x * a + self.sigma * math.sqrt(1.0 - a * a) * w
        return self.x


class Kinematics:
    """True state of the airframe in local NED."""

    def __init__(self, north: float = 0.0, east: float = 0.0, down: float = 0.0, yaw_rad: float = 0.0) -> None:
        self.pos = np.array([north, east, min(down, 0.0)], dtype=np.float64)
        self.vel = np.zeros(3)  # air-relative
        self.ground_vel = np.zeros(3)
        self.accel = np.zeros(3)
        self.yaw = float(yaw_rad)
        self.yaw_rate = 0.0

    @property
    def on_ground(self) -> bool:
        return self.pos[2] >= -1e-3

    def stop(self) -> None:
        self.vel[:] = 0.0
        self.ground_vel[:] = 0.0
        self.accel[:] = 0.0
        self.yaw_rate = 0.0

    def step(self, dt: float, demand: Demand, limits: Limits, est_pos: np.ndarray, wind: np.ndarray) -> None:
        """Advance ``dt`` seconds toward ``demand``; the controller sees ``est_pos``, the world moves ``pos``."""
        want = np.zeros(3)
        if demand.north is not None and demand.east is not None:
            err = np.array([demand.north - est_pos[0], demand.east - est_pos[1]])
            dist = math.hypot(err[0], err[1])
            if dist > 1e-9:
                want[:2] = err / dist * min(limits.speed_xy, sqrt_controller(dist, limits.kp_xy, limits.accel_xy))
        else:
            want[0] = demand.vel_north or 0.0
            want[1] = demand.vel_east or 0.0
            sp = math.hypot(want[0], want[1])
            if sp > limits.speed_xy:
                want[:2] *= limits.speed_xy / sp
        if demand.down is not None:
            err_d = demand.down - est_pos[2]
            cap = limits.speed_dn if err_d > 0 else limits.speed_up
            want[2] = math.copysign(min(cap, sqrt_controller(abs(err_d), limits.kp_z, limits.accel_z)), err_d)
        else:
            vd = demand.vel_down or 0.0
            want[2] = min(max(vd, -limits.speed_up), limits.speed_dn)

        dv = want - self.vel
        dvh = math.hypot(dv[0], dv[1])
        max_h = limits.accel_xy * dt
        if dvh > max_h:
            dv[:2] *= max_h / dvh
        dv[2] = min(max(dv[2], -limits.accel_z * dt), limits.accel_z * dt)
        self.accel = dv / dt
        self.vel = self.vel + dv

        self.ground_vel = self.vel.copy()
        if not self.on_ground:  # on the ground, friction holds it against the wind
            self.ground_vel[:2] += wind
        self.pos = self.pos + self.ground_vel * dt
        if self.pos[2] > 0.0:
            self.pos[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
            self.ground_vel[2] = 0.0

        if demand.yaw_rad is not None:
            err_y = wrap_pi(demand.yaw_rad - self.yaw)
            step = min(abs(err_y), math.radians(limits.yaw_rate_deg_s) * dt)
            self.yaw_rate = math.copysign(step, err_y) / dt
            self.yaw = wrap_pi(self.yaw + math.copysign(step, err_y))
        else:
            self.yaw_rate = 0.0

    def fall(self, dt: float) -> float:
        """Unpowered: fall at g, horizontal speed decaying. Returns the impact speed (m/s) on touching the ground, else 0."""
        self.vel[:2] *= math.exp(-dt)
        self.vel[2] += GRAVITY_M_S2 * dt
        self.ground_vel = self.vel.copy()
        self.accel = np.array([0.0, 0.0, GRAVITY_M_S2])
        self.pos = self.pos + self.vel * dt
        if self.pos[2] >= 0.0:
            impact = float(np.linalg.norm(self.vel))
            self.pos[2] = 0.0
            self.stop()
            return impact
        return 0.0
