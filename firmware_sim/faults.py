"""Fault injection: what the sim can do wrong, and the link shaper that does the link part.

``Faults`` is one frozen dataclass for every fault, settable from Python
(``running_sim(faults=Faults(...))``, ``handle.set_faults(...)``) and from the
command line (``gdm-sim --loss-in 0.2 --blackout 20,30 ...``).  Times are
simulated seconds since boot; a *window* is ``(start_s, end_s)``, active for
``start_s <= t < end_s`` (``ALWAYS`` is ``(0, inf)``).  Counts (``refuse_arm``,
``ignore_mode_changes``, ``drop_acks``, ``lose_commands``) are "the first N after the faults were
set".

Link faults (loss, latency, jitter, duplicates, reordering, blackout) act on
whole datagrams in :class:`LinkShaper`, one per direction of each link,
driven by an injected clock and its own seeded Generator.  Vehicle faults
(arming refused, mode change ignored, ACKs dropped, no home, sensor NaN or
dropout, commands lost on the way in) act inside the autopilot state machine.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from dataclasses import dataclass, fields

import numpy as np

from gdm_edge.errors import ConfigError

from firmware_sim.config import MAX_MAGNITUDE

Window = tuple[float, float]

#: A window that is always active.
ALWAYS: Window = (0.0, math.inf)


def in_window(window: Window | None, t: float) -> bool:
    return window is not None and window[0] <= t < window[1]


def parse_window(text: str, name: str) -> Window:
    """``"START,END"`` (seconds; END may be ``inf``) → a window; ConfigError otherwise."""
    parts = str(text).replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        w = (float(parts[0]), float(parts[1]))
    except ValueError:
        raise ConfigError(name, text, "'START,END' in seconds (END may be inf)") from None
    _check_window(name, w)
    return w


def _check_window(name: str, w: object) -> None:
    ok = (
        isinstance(w, tuple)
        and len(w) == 2
        and all(isinstance(x, (int, float)) and not math.isnan(x) for x in w)
        and 0 <= w[0] <= w[1]
    )
    if not ok:
        raise ConfigError(name, w, "a (start_s, end_s) pair with 0 <= start <= end")


@dataclass(frozen=True)
class Faults:
    """Every injectable fault.  The defaults inject nothing."""

    loss_in: float = 0.0
    """Probability that a datagram to the vehicle is lost."""
    loss_out: float = 0.0
    """Probability that a datagram from the vehicle is lost."""
    latency_s: float = 0.0
    """Added one-way delay, each direction (simulated seconds)."""
    jitter_s: float = 0.0
    """Extra delay drawn uniformly from [0, jitter_s] per datagram; large jitter reorders."""
    duplicate: float = 0.0
    """Probability that a datagram is delivered twice."""
    reorder: float = 0.0
    """Probability that a datagram is held back and delivered after the next one."""
    blackout: Window | None = None
    """Window in which nothing passes in either direction."""
    refuse_arm: int = 0
    """Refuse the first N arm commands (the autopilot's 'denied' result)."""
    ignore_mode_changes: int = 0
    """ACK the first N mode changes ACCEPTED but do not change mode."""
    drop_acks: int = 0
    """Do not send the first N COMMAND_ACKs (the command still acts)."""
    drop_acks_command: int = 0
    """With ``drop_acks``: count and drop only the ACKs of this MAV_CMD id (0: any command)."""
    lose_commands: int = 0
    """Lose the first N commands (COMMAND_LONG / COMMAND_INT) on the way in: they do not act and get no ACK."""
    lose_commands_command: int = 0
    """With ``lose_commands``: count and lose only the commands of this MAV_CMD id (0: any command)."""
    ack_loss: float = 0.0
    """Probability that a COMMAND_ACK is not sent (the command still acts)."""
    no_home: bool = False
    """Never send HOME_POSITION; MAV_CMD_GET_HOME_POSITION fails."""
    stale_home_m: float = 0.0
    """The home set before arming lies this many metres below the ground the vehicle arms on (up:
    negative): an estimate that drifted while disarmed (PX4 moves a disarmed home only past
    max(2·epv, 1.5 m)). Arming resets home to the ground, as both autopilots do."""
    gas_nan: Window | None = None
    """Window in which the gas sensor reads NaN."""
    gas_dropout: Window | None = None
    """Window in which NAMED_VALUE_FLOAT "GAS" is not sent."""
    range_nan: Window | None = None
    """Window in which the range sensors report 'unknown' (UINT16_MAX)."""
    range_dropout: Window | None = None
    """Window in which DISTANCE_SENSOR and OBSTACLE_DISTANCE are not sent."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("loss_in", "loss_out", "duplicate", "reorder", "ack_loss"):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                    raise ConfigError(f"faults.{f.name}", v, "a probability in [0, 1]")
            elif f.name == "stale_home_m":  # bounded as every SimConfig magnitude is: 1e308 failed the loop mid-run
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and abs(v) <= MAX_MAGNITUDE):
                    raise ConfigError("faults.stale_home_m", v, f"a number of metres of magnitude <= {MAX_MAGNITUDE:g}")
            elif f.name in ("latency_s", "jitter_s"):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                    raise ConfigError(f"faults.{f.name}", v, "a finite number of seconds >= 0")
            elif f.name in ("refuse_arm", "ignore_mode_changes", "drop_acks", "drop_acks_command", "lose_commands",
                            "lose_commands_command"):
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ConfigError(f"faults.{f.name}", v, "an integer >= 0")
            elif f.name == "no_home":
                if not isinstance(v, bool):
                    raise ConfigError("faults.no_home", v, "true or false")
            elif v is not None:
                _check_window(f"faults.{f.name}", v)

    def as_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple) else getattr(self, f.name)) for f in fields(self)}


class LinkShaper:
    """One direction of one link: applies the link faults to datagrams.

    ``push(data, now, faults)`` offers a datagram at time ``now``;
    ``pop_due(now)`` returns, in delivery order, the datagrams whose delay
    has passed.  A held-back (reordered) datagram is released right after
    the next datagram, or after ``max_hold_s`` if none comes.
    """

    def __init__(self, rng: np.random.Generator, direction: str, max_hold_s: float = 0.5) -> None:
        if direction not in ("in", "out"):
            raise ValueError("direction is 'in' or 'out'")
        self.rng = rng
        self.direction = direction
        self.max_hold_s = max_hold_s
        self.counters: Counter[str] = Counter()
        self._heap: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._held: tuple[float, bytes] | None = None

    def _schedule(self, due: float, data: bytes) -> None:
        heapq.heappush(self._heap, (due, self._seq, data))
        self._seq += 1

    def push(self, data: bytes, now: float, faults: Faults) -> None:
        self.counters["offered"] += 1
        if in_window(faults.blackout, now):
            self.counters["dropped_blackout"] += 1
            return
        loss = faults.loss_in if self.direction == "in" else faults.loss_out
        # Every draw is made whatever the outcome, so one fault's setting does not
        # shift the random stream another fault sees.
        u_loss, u_dup, u_reorder, u_jit1, u_jit2 = self.rng.random(5)
        if u_loss < loss:
            self.counters["dropped_loss"] += 1
            return
        copies = [faults.latency_s + faults.jitter_s * u_jit1]
        if u_dup < faults.duplicate:
            self.counters["duplicated"] += 1
            copies.append(faults.latency_s + faults.jitter_s * u_jit2)
        if self._held is not None:
            # The datagram held back goes right after this one.
            held_at, held = self._held
            self._held = None
            last = now + max(copies)
            for d in copies:
                self._schedule(now + d, data)
            self._schedule(max(last, held_at) + 1e-9, held)
            return
        if u_reorder < faults.reorder:
            self.counters["reordered"] += 1
            self._held = (now + copies[0], data)
            for d in copies[1:]:
                self._schedule(now + d, data)
            return
        for d in copies:
            self._schedule(now + d, data)

    def pop_due(self, now: float) -> list[bytes]:
        if self._held is not None and now - self._held[0] >= self.max_hold_s:
            self._schedule(self._held[0], self._held[1])
            self._held = None
        out: list[bytes] = []
        while self._heap and self._heap[0][0] <= now:
            out.append(heapq.heappop(self._heap)[2])
        self.counters["delivered"] += len(out)
        return out
