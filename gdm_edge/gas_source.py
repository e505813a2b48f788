"""Where gas readings come from: the autopilot's NAMED_VALUE_FLOAT, or a sensor on the companion's serial port.

A source gives the readings stamped with the vehicle's clock since a time:
``readings_since(t_vehicle_s) -> list[Sample]``.

Serial line protocol (one reading per line, ASCII, ``\\n`` or ``\\r\\n``):
``GAS,<value>`` or ``<value>``; a value that does not parse (``nan``, ``ERR``,
garbage) is kept as NaN, so the mission's retry-then-missing rule applies.
Readings are stamped on arrival with the latest vehicle time the link has seen.
"""

from __future__ import annotations

import logging
import math
import os
import re
import threading
from collections import deque
from typing import Callable

from gdm_edge.errors import ConfigError
from gdm_edge.mavlink_link import Sample

log = logging.getLogger(__name__)

_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
"""A decimal reading, as a sensor prints one (``nan``, ``inf`` and Python's ``1_5`` are none)."""


def parse_line(line: str, name: str = "GAS") -> float | None:
    """One line → a reading (NaN when unreadable), or None for a line about another quantity."""
    text = line.strip()
    if not text:
        return None
    if "," in text:
        key, _, val = text.partition(",")
        if key.strip().upper() != name.upper():
            return None
        text = val.strip()
    if not _NUMBER.fullmatch(text):  # float() also takes '1_5' (15.0) and ' inf': a garbled line is no reading
        return math.nan
    return float(text)


class MavlinkGasSource:
    """NAMED_VALUE_FLOAT readings collected by the link (the default)."""

    def __init__(self, link):
        self.link = link

    def readings_since(self, t_vehicle_s: float) -> list[Sample]:
        return self.link.gas_since(t_vehicle_s)

    def describe_silence(self) -> str:
        """Why no reading came, for the refusal to arm: the names the vehicle does send."""
        heard = sorted(self.link.gas_names_heard)
        what = f"NAMED_VALUE_FLOAT named {self.link.gas_name!r} from system {self.link.state.target[0]}"
        nan = unreadable(self.readings_since(-math.inf), self.link.gas_name)
        if nan:  # they came, and none is a number: not "none named so"
            return f"no readable {what} ({nan})"
        return (f"no {what} ("
                f"{'it sends ' + ', '.join(map(repr, heard)) + ': name one with --gas-name' if heard else 'it sends none'})")

    def close(self) -> None:
        pass


MAX_LINE = 1024
"""Bytes a serial gas line may hold; more without a line end is garbage, counted as a line but not read."""


def unreadable(readings: list[Sample], name: str) -> str | None:
    """The refusal's words when readings came but none is a number (a sensor's error value, a garbled
    line), else None."""
    if readings and not any(math.isfinite(r.value) for r in readings):
        return f"its {len(readings)} {name!r} readings were all unreadable (NaN: not a plain number)"
    return None


def termios_speed(baud: int):
    """termios' speed constant for ``baud``, or None where the serial driver has none (Linux has no
    B14400 nor B250000; macOS none above B230400); also None without termios (Windows)."""
    try:
        import termios
    except ImportError:
        return None
    return getattr(termios, f"B{baud}", None)


def check_baud(value: str, baud: int):
    """termios' speed constant for ``baud``; ConfigError (naming ``value``) where this system's serial
    driver has none: the port would keep its old speed and every line arrive garbled. None without
    termios (Windows), where nothing is set."""
    try:
        import termios
    except ImportError:
        return None
    speed = termios_speed(baud)
    if speed is None:
        rates = sorted(int(k[1:]) for k in dir(termios) if k[:1] == "B" and k[1:].isdigit() and int(k[1:]) >= 1200)
        raise ConfigError("--gas-source", value, f"a baud rate this system's serial driver sets "
                          f"({', '.join(map(str, rates))})")
    return speed


class SerialGasSource:
    """A line-protocol gas sensor on a serial device (or any readable file descriptor)."""

    def __init__(self, device: str, baud: int, clock: Callable[[], float], name: str = "GAS"):
        self.name, self.clock, self.device = name, clock, device
        self.closed_reason: str | None = None
        """Why the device stopped giving readings (end of file, an I/O error); None while it reads."""
        self._buf: deque[Sample] = deque(maxlen=4096)
        self._lock = threading.Lock()
        self.lines = 0
        """Lines read so far, readings of other quantities included."""
        self.keys_heard: set[str] = set()
        """The keys of the ``KEY,value`` lines read so far (a few; for the refusal to arm)."""
        self._stop = threading.Event()
        self._fd = self._open(device, baud)
        self._thread = threading.Thread(target=self._loop, name="gdm-gas-serial", daemon=True)
        self._thread.start()

    @staticmethod
    def _open(device: str, baud: int) -> int:
        try:
            fd = os.open(device, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as e:
            raise ConfigError("--gas-source", device, f"a readable serial device ({e.strerror})") from e
        try:
            import termios
            import tty

            if os.isatty(fd):
                tty.setraw(fd)
                attrs = termios.tcgetattr(fd)
                try:
                    speed = check_baud(f"{device},{baud}", baud)
                except ConfigError:
                    os.close(fd)
                    raise
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (ImportError, OSError) as e:  # not a tty (a pipe, a file): read it as it is
            log.debug("serial setup skipped: %s", e)
        return fd

    def _loop(self) -> None:
        import select

        pending = b""
        discarding = False  # in an over-long line, dropped: up to its end nothing is a line
        while not self._stop.is_set():
            r, _, _ = select.select([self._fd], [], [], 0.05)
            if not r:
                continue
            try:
                chunk = os.read(self._fd, 4096)
            except BlockingIOError:
                continue
            except OSError as e:  # EIO: a USB adapter unplugged, a pty whose other end closed
                chunk, why = b"", e.strerror or str(e)
            else:
                why = "end of file"
            if not chunk:
                # a hang-up stays readable and reads nothing: the loop would spin a core for the rest of
                # the flight (competing with the MAVLink thread), silently; say so once and stop
                if not discarding:
                    self._add(pending)
                self.closed_reason = why
                log.warning("serial gas sensor %s: %s; no more readings (the cells from here are missing)",
                            self.device, why)
                break
            # a CR alone ends a line too (many instruments send no LF); a line that never ends (a wrong
            # baud rate's garbage) is dropped at MAX_LINE, not grown for the rest of the flight
            pending += chunk.replace(b"\r", b"\n")
            *lines, pending = pending.split(b"\n")
            if discarding:  # the rest of a dropped line, read in a later chunk, is no line of its own
                if lines:
                    lines, discarding = lines[1:], False
                else:
                    pending = b""
            if not discarding and len(pending) > MAX_LINE:  # counted as a line, never a reading (nor one
                self.lines += 1  # that passes the arm check)
                pending, discarding = b"", True
            for raw in lines:
                if len(raw) > MAX_LINE:  # ended, but no reading either
                    self.lines += 1
                else:
                    self._add(raw)

    def _add(self, raw: bytes) -> None:
        text = raw.decode("ascii", errors="replace")
        if text.strip():
            self.lines += 1
            if "," in text and len(self.keys_heard) < 64:
                self.keys_heard.add(text.partition(",")[0].strip())
        v = parse_line(text, self.name)
        if v is not None:
            with self._lock:
                self._buf.append(Sample(v, self.clock()))

    def readings_since(self, t_vehicle_s: float) -> list[Sample]:
        with self._lock:
            return [s for s in self._buf if s.t_vehicle_s >= t_vehicle_s]

    def describe_silence(self) -> str:
        """Why no reading came, for the refusal to arm: what the device did send."""
        what = (unreadable(self.readings_since(-math.inf), self.name) or
                (f"it closed: {self.closed_reason}" if self.closed_reason else
                 f"it sent {self.lines} lines keyed {', '.join(map(repr, sorted(self.keys_heard)))}: name one with "
                 "--gas-name" if self.keys_heard else
                 f"it sent {self.lines} lines, none readable: the wrong baud rate?" if self.lines else "it sent nothing"))
        return f"no {self.name!r} line on {self.device} ({what})"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        try:
            os.close(self._fd)
        except OSError:
            pass


def parse_gas_source(text: str) -> tuple[str, str | None, int | None]:
    """``mavlink`` or ``serial:DEVICE[,BAUD]`` → (kind, device, baud)."""
    if text == "mavlink":
        return "mavlink", None, None
    if text.startswith("serial:"):
        dev, _, baud = text[len("serial:"):].partition(",")
        try:
            b = int(baud) if baud else 9600
            if b <= 0:
                raise ValueError
        except ValueError:
            raise ConfigError("--gas-source", text, "serial:DEVICE,BAUD with an integer baud > 0") from None
        check_baud(text, b)  # said before connecting
        if dev:
            return "serial", dev, b
    raise ConfigError("--gas-source", text, "'mavlink' or 'serial:DEVICE[,BAUD]'")
