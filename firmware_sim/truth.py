"""Ground truth of a simulated flight, for scoring a flight against what really happened.

``gdm-sim --truth-out FILE.json`` and ``SimHandle.truth()`` give one JSON
object (format ``gdm-sim-truth/1``):

* ``config``, ``seed``, ``autopilot``, ``gas``, ``grid_size``,
  ``obstacle_cells`` ([[row, col], ...]), ``mapping`` (the GridMapping's
  fields), ``plume`` (source row/col, wind direction), ``field`` (the
  concentration at every cell centre, a list of rows), ``origin`` (lat, lon,
  alt of NED 0), ``home`` (NED and global, or null);
* ``trajectory``: ``{t, north, east, down, est_north, est_east, est_down,
  yaw_deg, armed, mode, landed_state}`` at ``trajectory_hz`` (true position and
  the estimate the vehicle reported);
* ``gas_readings``: every published GAS reading ``{t, value, true, north, east, row, col}``
  (``value`` null when the NaN fault was on);
* ``commands``: every command, mode change, parameter write and every
  *changed* setpoint received, with its result;
* ``crashes``, ``fence_breaches``, ``failsafes``, ``events`` (arm, disarm,
  mode changes, takeoff, landing);
* ``counters``: messages by type, rejected frames, link-shaper counts.

Times are simulated seconds since boot.  Floats are rounded to 1e-6; NaN and
infinities become null, so the file is strict JSON.  The same seed and the
same commands at the same simulated times give the same file byte for byte.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

FORMAT = "gdm-sim-truth/1"


def clean(x: Any) -> Any:
    """Plain JSON data: rounded floats, null for non-finite numbers, lists for tuples and arrays."""
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return round(x, 6) if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if hasattr(x, "tolist"):
        return clean(x.tolist())
    if hasattr(x, "item"):
        return clean(x.item())
    return str(x)


class TruthRecorder:
    def __init__(self, header: dict[str, Any]) -> None:
        self.header = header
        self.trajectory: list[dict[str, Any]] = []
        self.gas: list[dict[str, Any]] = []
        self.commands: list[dict[str, Any]] = []
        self.crashes: list[dict[str, Any]] = []
        self.fence_breaches: list[dict[str, Any]] = []
        self.failsafes: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.counters: Counter[str] = Counter()
        self.home: dict[str, Any] | None = None

    def event(self, t: float, kind: str, **info: Any) -> None:
        self.events.append({"t": t, "kind": kind, **info})

    def to_dict(self, extra_counters: dict[str, int] | None = None) -> dict[str, Any]:
        counters = Counter(self.counters)
        counters.update(extra_counters or {})
        out = {
            "format": FORMAT,
            **self.header,
            "home": self.home,
            "trajectory": self.trajectory,
            "gas_readings": self.gas,
            "commands": self.commands,
            "crashes": self.crashes,
            "fence_breaches": self.fence_breaches,
            "failsafes": self.failsafes,
            "events": self.events,
            "counters": dict(sorted(counters.items())),
        }
        return clean(out)

    def dumps(self, extra_counters: dict[str, int] | None = None) -> str:
        return json.dumps(self.to_dict(extra_counters), sort_keys=False, allow_nan=False)

    def write(self, path: str | Path, extra_counters: dict[str, int] | None = None) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)  # a run's truth must not be lost to a missing folder
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(self.dumps(extra_counters) + "\n", encoding="utf-8")
        tmp.replace(p)
        return p
