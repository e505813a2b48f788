"""Exact Gaussian-process regression over the grid, updated one observation at a time.

Kernel (paper Eq. 2), squared exponential::

    k(p, q) = β² · exp(-½ ‖p − q‖² / ℓ²)

Posterior (paper Eq. 1) over every cell given observations ``y_V`` at the
visited cells ``V`` with noise variance σn²::

    μ(x)  = K_xV (K_VV + σn² I)⁻¹ y_V
    σ²(x) = k(x, x) − K_xV (K_VV + σn² I)⁻¹ K_Vx

Incremental form (a Cholesky row append, O(k·n) per observation, no refit).
With ``L Lᵀ = K_VV + σn² I`` keep ``A = L⁻¹ K_V,:`` (``k × n``) and
``w = L⁻¹ y_V``; then ``μ = Aᵀ w`` and ``σ² = β² − Σ_rows A²``.  Observing
cell ``u`` appends one row to each::

    l  = A[:, u]                    (= L⁻¹ K_Vu, the new row of L)
    d  = k(u, u) + σn² − ‖l‖²       (one-step predictive variance)
    a  = (K_u,: − lᵀ A) / √d        (new row of A)
    ω  = (y_u − μ(u)) / √d          (new entry of w;  μ(u) = lᵀ w)
    μ += a ω,   σ² −= a²

The log marginal likelihood follows from the chain rule of one-step
predictive densities: ``log p(y_V) = Σ log N(y_u; μ(u), d)``, accumulated as
observations arrive.  ``mode = "fit"`` keeps one such GP per candidate length
scale and uses the one with the highest log marginal likelihood so far.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from gdm_edge.errors import ConfigError

LOG_2PI = math.log(2 * math.pi)


#: Bound on beta, noise and length scales: their squares (the kernel, -4β²) stay finite.
MAX_GP_VALUE = 1e6
#: Least beta and length scale: below about 1e-162 a square underflows to 0 and the kernel is 0/0, NaN.
MIN_GP_VALUE = 1e-6
#: Least noise relative to β²: at β²/noise near 1e16 the one-step variance rounds below the noise and
#: the Cholesky rows go wrong sample by sample (the long length scales' likelihoods turn to garbage, so
#: 'fit' picks the wrong one); up to 1e12 the incremental factor matches an exact one.
MIN_NOISE_TO_BETA2 = 1e-12


@dataclass(frozen=True)
class GPConfig:
    mode: str = "fit"
    """'fit' (per-episode max marginal likelihood over the candidates; default, see docs/gp.md) or 'fixed'."""
    length_scale: float = 2.0
    """ℓ of Eq. 2 in cells (mode 'fixed')."""
    candidates: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
    """Candidate ℓ values in cells (mode 'fit')."""
    beta: float = 1.0
    """β of Eq. 2, the local standard deviation (Table II: 1)."""
    noise: float = 1e-4
    """Observation noise variance σn² (keeps K_VV well conditioned)."""
    mean_weight: float = 0.0
    """λ ≥ 0: entering an unvisited cell earns σ²(t) + λ·μ(t)², μ the posterior mean there before
    it is sensed. 0 is Eq. 3 (the paper). A departure that values the gas as well as the
    uncertainty (docs/gp.md; results in docs/training.md, "Does a policy trained on that reward map
    better?")."""

    def __post_init__(self) -> None:
        if self.mode not in ("fixed", "fit"):
            raise ConfigError("gp.mode", self.mode, "'fixed' or 'fit'")
        span = f"[{MIN_GP_VALUE:g}, {MAX_GP_VALUE:g}]"
        if not (math.isfinite(self.length_scale) and MIN_GP_VALUE <= self.length_scale <= MAX_GP_VALUE):
            raise ConfigError("gp.length_scale", self.length_scale, f"a number in {span}")
        cands = tuple(float(c) for c in self.candidates)
        object.__setattr__(self, "candidates", cands)
        if not cands or any(not (math.isfinite(c) and MIN_GP_VALUE <= c <= MAX_GP_VALUE) for c in cands):
            raise ConfigError("gp.candidates", list(self.candidates), f"a non-empty list of numbers in {span}")
        if not (math.isfinite(self.beta) and MIN_GP_VALUE <= self.beta <= MAX_GP_VALUE):
            raise ConfigError("gp.beta", self.beta, f"a number in {span}")
        if not (math.isfinite(self.noise) and MIN_NOISE_TO_BETA2 * self.beta**2 <= self.noise <= MAX_GP_VALUE):
            raise ConfigError("gp.noise", self.noise, f"a number in [{MIN_NOISE_TO_BETA2:g}·beta², {MAX_GP_VALUE:g}] "
                                                      f"(beta {self.beta:g})")
        if not (math.isfinite(self.mean_weight) and self.mean_weight >= 0):
            raise ConfigError("gp.mean_weight", self.mean_weight, "a finite number >= 0")

    def length_scales(self) -> tuple[float, ...]:
        """The length scales kept in parallel: one for 'fixed', all candidates for 'fit'."""
        return (self.length_scale,) if self.mode == "fixed" else self.candidates

    @property
    def revisit_penalty(self) -> float:
        """Eq. 3's reward for a revisit or a blocked move: −4β²."""
        return -4.0 * self.beta**2


def se_kernel(p: np.ndarray, q: np.ndarray, length_scale: float, beta: float = 1.0) -> np.ndarray:
    """Eq. 2 between point sets ``[n, 2]`` and ``[m, 2]``."""
    d2 = ((p[:, None, :] - q[None, :, :]) ** 2).sum(-1)
    return beta**2 * np.exp(-0.5 * d2 / length_scale**2)


@dataclass
class IncrementalGP:
    """Exact GP posterior over fixed points, one length scale per row of state.

    ``coords`` are the ``[n, 2]`` cell centres.  All arrays carry a leading
    candidate axis ``C`` (1 in mode 'fixed').
    """

    coords: np.ndarray
    config: GPConfig = field(default_factory=GPConfig)
    max_obs: int = 256

    def __post_init__(self) -> None:
        self.coords = np.asarray(self.coords, dtype=np.float64)
        self.ells = np.array(self.config.length_scales())
        # the prior's rows are made when a cell is first observed and kept: an n x n kernel per length
        # scale was 805 MB, and 13 s to build, for a 64 x 64 grid's six candidates, where a flight
        # observes 78 cells; an environment run for many episodes fills it to the whole kernel
        self._rows: dict[int, np.ndarray] = {}
        self.reset()

    def kernel_rows(self, index: int) -> np.ndarray:
        """The prior covariance ``k(x_index, ·)`` for each length scale: ``[C, n]`` (read-only)."""
        rows = self._rows.get(index)
        if rows is None:  # Eq. 2's one definition: the rows of the n x n kernel, bit for bit
            p = self.coords[index : index + 1]
            rows = np.concatenate([se_kernel(p, self.coords, float(ell), self.config.beta) for ell in self.ells])
            rows.flags.writeable = False
            self._rows[index] = rows
        return rows

    def reset(self) -> None:
        C, n = len(self.ells), len(self.coords)
        self.A = np.zeros((C, self.max_obs, n))
        self.w = np.zeros((C, self.max_obs))
        self.mean_c = np.zeros((C, n))
        self.var_c = np.full((C, n), self.config.beta**2)  # k(x, x) = beta^2
        self.lml = np.zeros(C)
        self.count = 0
        self.observed: list[int] = []

    def copy(self) -> "IncrementalGP":
        """An independent copy of the posterior (the state ``reset`` makes); the coordinates and
        prior's kernel rows, never written, are shared.  For planners that branch."""
        g = copy.copy(self)
        g.A = np.zeros(self.A.shape)  # calloc: only the rows in use are written
        g.A[:, : self.count] = self.A[:, : self.count]
        g.w, g.mean_c, g.var_c, g.lml = self.w.copy(), self.mean_c.copy(), self.var_c.copy(), self.lml.copy()
        g.observed = list(self.observed)
        return g

    # -- the model in use -------------------------------------------------
    @property
    def best(self) -> int:
        """Index of the length scale in use (highest log marginal likelihood; first on ties)."""
        return int(np.argmax(self.lml))

    @property
    def length_scale(self) -> float:
        return float(self.ells[self.best])

    @property
    def mean(self) -> np.ndarray:
        return self.mean_c[self.best]

    @property
    def var(self) -> np.ndarray:
        return np.maximum(self.var_c[self.best], 0.0)

    def covariance(self) -> np.ndarray:
        """Posterior covariance ``[n, n]`` of the length scale in use: ``K − Aᵀ A`` (``var`` is its
        diagonal).  For planners that look several samples ahead: the variance does not depend on
        the values to be observed, only on where."""
        b, k = self.best, self.count
        A = self.A[b, :k, :]
        return se_kernel(self.coords, self.coords, float(self.ells[b]), self.config.beta) - A.T @ A

    @property
    def log_marginal_likelihood(self) -> float:
        return float(self.lml[self.best])

    # -- update -------------------------------------------------------------
    def observe(self, index: int, y: float) -> None:
        """Condition on ``y`` observed at point ``index`` (Cholesky row append)."""
        if self.count >= self.max_obs:
            raise ValueError(f"IncrementalGP holds at most {self.max_obs} observations")
        k, u = self.count, int(index)
        A = self.A[:, :k, :]
        l = A[:, :, u]  # [C, k]
        # d >= noise in exact arithmetic; the clamp only guards rounding
        Ku = self.kernel_rows(u)  # [C, n]
        d = np.maximum(Ku[:, u] + self.config.noise - (l * l).sum(1), self.config.noise)  # [C]
        sd = np.sqrt(d)
        a = (Ku - np.einsum("ck,ckn->cn", l, A)) / sd[:, None]
        mu_u = self.mean_c[:, u]
        omega = (float(y) - mu_u) / sd
        self.lml += -0.5 * (LOG_2PI + np.log(d) + (float(y) - mu_u) ** 2 / d)
        self.A[:, k, :] = a
        self.w[:, k] = omega
        self.mean_c += a * omega[:, None]
        self.var_c -= a * a
        self.count += 1
        self.observed.append(u)
