"""The 3-channel observation of DESIGN.md / paper Sec. IV.

float32 ``[3, l, l]``:

* channel 0 — the current cell, one-hot;
* channel 1 — visited cells, binary (the current cell included);
* channel 2 — the sensed concentration at visited cells divided by a
  concentration scale stored with the model; zero at unvisited cells.
"""

from __future__ import annotations

import numpy as np

CHANNELS: tuple[str, ...] = ("current", "visited", "concentration")

MIN_CONC_SCALE = 1e-6
"""The least concentration scale: below ~1e-38 a reading divided by it overflows float32 to inf, which
the policy refuses only at the first sample, mid-flight."""


def encode_observation(
    size: int,
    current: tuple[int, int],
    visited: np.ndarray,
    concentration: np.ndarray,
    conc_scale: float,
) -> np.ndarray:
    """Build one observation.

    ``visited`` is a boolean ``[l, l]`` mask; ``concentration`` a ``[l, l]``
    array of sensed values (only read where ``visited``; NaN there, e.g. a
    missing sample, is encoded as 0 so that it never reaches the policy as a
    number).
    """
    obs = np.zeros((3, size, size), dtype=np.float32)
    obs[0, current[0], current[1]] = 1.0
    visited = np.asarray(visited, dtype=bool).reshape(size, size)
    obs[1] = visited
    c = np.where(visited, np.asarray(concentration, dtype=np.float64).reshape(size, size), 0.0)
    c = np.nan_to_num(c, nan=0.0, posinf=0.0, neginf=0.0)
    obs[2] = (c / conc_scale).astype(np.float32)
    return obs
