"""Ground truth of a simulated flight, for scoring a flight against what really happened.

``gdm-sim --truth-out FILE.json`` and ``SimHandle.truth()`` give one JSON
object (format ``gdm-sim-truth/1``):

* ``config``, ``seed``, ``autopilot``, ``gas``, ``grid_size``,
  ``obstacle_cells`` ([[row, col], ...]), ``mapping`` (the GridMapping's
  fields), ``plume`` (source row/col, wind direction), ``field`` (the
  concentration at every cell centre, a list of rows), ``origin`` (lat, lon,
  alt of NED 0), ``home`` (NED and global as the vehicle set it, from its estimate, and the true
  ``true_north/east/down``; or null);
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
import os
from collections import Counter
from pathlib import Path
from typing import Any

from gdm_edge.cli import file_head, flock_holder, is_open_at, json_format, refuse_to_replace, try_flock
from gdm_edge.errors import BusyError, InputFileError

FORMAT = "gdm-sim-truth/1"


def describe(path: str | Path) -> str:
    """What an existing truth file holds, for a refusal: ``the truth of a flight of 61.2 simulated
    s (ardupilot, seed 1, gas neutral)``."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "not a readable gdm-sim truth file"
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        return "not a gdm-sim truth file"
    traj = d.get("trajectory") or [{}]
    t = traj[-1].get("t")
    span = f" of {t:.1f} simulated s" if isinstance(t, (int, float)) else ""
    return f"the truth of a flight{span} ({d.get('autopilot')}, seed {d.get('seed')}, gas {d.get('gas')})"


def is_truth(path: str | Path) -> bool:
    """Whether ``path`` begins as a truth file: a JSON object with this ``format`` first (``write`` replaces
    the file whole, so a truth is never cut short)."""
    return (json_format(file_head(path)) or "").startswith(FORMAT.rsplit("/", 1)[0] + "/")


class Claim:
    """A ``--truth-out`` claimed for a run (``reserve``), from start-up to exit. Where the OS has
    ``flock`` the run holds an exclusive one on the file all along, so a second run given the same path
    is refused (BusyError, exit 2, naming the holder's pid where the OS says it) instead of reusing the
    empty file and replacing the first's truth at its exit. The truth is written beside it and renamed
    over it (``TruthRecorder.write``), under the lock."""

    def __init__(self, path: Path, fh: Any, created: bool) -> None:
        self.path = path
        self.created = created
        """This claim created the file (it was empty, or not there, before)."""
        self._fh = fh  # the locked file; None where nothing is locked

    def close(self) -> None:
        """End the claim: the empty file it created goes if no truth replaced it (a run that failed to
        start, or whose truth could not be written), removed while still locked, so that no other run
        takes it meanwhile; then the lock is released."""
        try:
            if self.created and (self._fh is None or is_open_at(self._fh, self.path)) and self.path.stat().st_size == 0:
                self.path.unlink()
        except OSError:
            pass
        if self._fh is not None:
            self._fh.close()
            self._fh = None


_CLAIM_TRIES = 5


def reserve(path: str | Path, overwrite: bool = False) -> Claim:
    """Claim ``path`` at start-up for the truth written at exit, so that a bad path or another
    run's truth is found before the flight, not after it. The file is created exclusively
    (``O_EXCL``, empty) and locked (``Claim``); one another run holds is refused (BusyError); an
    existing non-empty one is another run's record and is refused (InputFileError, exit 2) unless
    ``overwrite``, and a file that is no truth file (``is_truth``: a model, a flight log) even then;
    an empty one is reused."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)  # a run's truth must not be lost to a missing folder
    except OSError as e:  # no permission, a file where a folder should be
        raise InputFileError(p, e.strerror or str(e)) from None
    for _ in range(_CLAIM_TRIES):
        try:
            fh, created = open(p, "xb"), True
        except FileExistsError:
            if not p.is_file():
                raise InputFileError(p, "is not a file that can be written") from None
            try:
                fh, created = open(p, "rb"), False  # a flock needs no write access (the truth is renamed in)
            except FileNotFoundError:  # the run that created it has released it since
                continue
            except OSError as e:
                raise InputFileError(p, f"exists and cannot be read ({e.strerror or e})") from None
        except OSError as e:  # no permission, a file where a folder should be
            raise InputFileError(p, e.strerror or str(e)) from None
        held = try_flock(fh)
        if held is False:  # not removed, even if created here: the run that holds it has it
            pid = flock_holder(fh)
            fh.close()
            raise BusyError(p, f"another gdm-sim (pid {pid})" if pid else "another gdm-sim", pid)
        if held and not is_open_at(fh, p):  # released, or its truth written, since it was opened
            fh.close()
            continue
        if not created and os.fstat(fh.fileno()).st_size > 0:  # another run's truth, or a file of another kind
            try:
                refuse_to_replace(p, "--truth-out", overwrite, "a gdm-sim truth file", is_truth, describe)
            except InputFileError:
                fh.close()
                raise
        if held is None:  # no flock (Windows): only the create is exclusive, and an open file could not be replaced
            fh.close()
            fh = None
        return Claim(p, fh, created)
    raise BusyError(p, "other gdm-sim runs, claiming and releasing it as this one claims it")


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
