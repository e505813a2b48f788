"""The thin transport: sockets picked by pymavlink URL, and the real-time loop.

Every URL pymavlink's ``mavutil.mavlink_connection`` accepts for a network
link works: ``udpin:HOST:PORT`` (listen; reply to whoever sent),
``udpout:HOST:PORT`` (send there, as ArduPilot SITL sends to 14550),
``tcpin:HOST:PORT`` (accept one client at a time), ``tcp:HOST:PORT``.  Port 0
binds an ephemeral port (``SimRunner.local_port``).  A serial ``DEVICE,BAUD``
(``/dev/ttyUSB0,921600``) is a flight controller's UART: the companion computer
on the other end of a USB-serial cable (hardware in the loop), or one end of a
pty pair (``firmware_sim.testing.serial_pair``, or socat).  Several URLs at once give
several links (a companion and a ground station); telemetry goes to all of
them, replies to the link the request came on.

mavutil only opens the sockets and moves bytes; each link has its own
``LinkCodec`` (sequence numbers, signing, frame checks) and two
``LinkShaper``s (the link faults, per direction).  The autopilot sees
decoded messages and the simulated clock only.

The clock: simulated time advances ``speedup`` times as fast as the wall
clock, at most ``MAX_CATCHUP_S`` per loop iteration, so a stalled process
slows the simulation down instead of making it jump.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import sys
import threading
import time
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np

from gdm_edge.errors import ConfigError

from firmware_sim import make_autopilot
from firmware_sim.config import MAX_MAGNITUDE, SimConfig
from firmware_sim.faults import Faults, LinkShaper
from firmware_sim.mav import SIGNING_EPOCH_UNIX_S, LinkCodec

log = logging.getLogger(__name__)

MAX_CATCHUP_S = 0.5
MAX_READS_PER_LINK = 5000
REOPEN_S = 1.0
"""A serial link whose device failed (unplugged) is tried again this often (wall seconds): a USB-serial
adapter plugged back in comes back under its name."""

_NETWORK_PREFIXES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcpin:", "tcp:")


class Link:
    """One MAVLink link: a mavutil connection, its codec and its shapers."""

    def __init__(self, url: str, sysid: int, key: bytes | None, link_id: int, rngs: tuple, initial_timestamp: int) -> None:
        self.url = url
        self.tcp_server = url.startswith("tcpin:")
        self.serial = not url.startswith(_NETWORK_PREFIXES)
        self.stream = self.serial or url.startswith(("tcpin:", "tcp:"))
        if self.serial:
            from gdm_edge.mavlink_link import parse_connection  # the one reading of DEVICE,BAUD, gdm-fly's

            try:
                device, baud = parse_connection(url)
            except ConfigError as e:  # named as gdm-sim's other connection errors are
                raise ConfigError("connection", url, e.allowed) from None
            from gdm_edge.mavlink_link import open_serial  # a by-path device name has ':'s

            self.conn = open_serial(device, baud, sysid, 1)
        else:
            from gdm_edge.mavlink_link import open_network  # a listening port held alone, as gdm-fly's

            with contextlib.redirect_stdout(sys.stderr):  # pymavlink prints its TCP retries: not on --json's stdout
                self.conn = open_network(url, source_system=sysid, source_component=1)
        self.codec = LinkCodec(sysid, 1, key=key, link_id=link_id, initial_timestamp=initial_timestamp,
                               datagram=not self.stream, clock=time.time)
        self.lost_at: float | None = None  # a serial link whose device failed: since when (wall clock)
        self._tried_at = 0.0
        self.shape_in = LinkShaper(rngs[0], "in")
        self.shape_out = LinkShaper(rngs[1], "out")
        self.counters: Counter[str] = Counter()

    def local_port(self) -> int:
        if self.serial:
            raise ValueError(f"{self.url} is a serial link: it has no port")
        sock = self.conn.listen if self.tcp_server else self.conn.port
        return int(sock.getsockname()[1])

    def fileno(self) -> int | None:
        if self.lost_at is not None:  # a failed device polls readable for ever (the loop span on it)
            return None
        try:
            if self.tcp_server:
                return (self.conn.port or self.conn.listen).fileno()
            return self.conn.port.fileno()
        except (OSError, AttributeError, ValueError):
            return None

    def read_all(self) -> list[bytes]:
        out: list[bytes] = []
        if self.lost_at is not None and not self._reopen():
            return out
        try:
            if self.tcp_server:
                if self.conn.port is None:
                    self.conn.recv(0)  # accepts a waiting client
                    if self.conn.port is None:
                        return out
                    self.codec.reset_parser()  # a frame the last client left half-sent is not this one's
                    log.info("%s: client connected", self.url)
                while len(out) < MAX_READS_PER_LINK:
                    try:
                        data = self.conn.port.recv(65536)
                    except BlockingIOError:
                        break
                    if not data:  # the client closed: listen again
                        self.conn.port.close()
                        self.conn.port = None
                        self.conn.fd = self.conn.listen.fileno()
                        self.codec.reset_parser()
                        log.info("%s: client disconnected", self.url)
                        break
                    out.append(data)
            else:
                while len(out) < MAX_READS_PER_LINK:
                    data = self.conn.recv(65536)
                    if not data:
                        break
                    out.append(bytes(data))
        except OSError as e:
            self.counters["socket_errors"] += 1
            log.debug("%s: %s", self.url, e)
            if self.serial:
                self._lose(e)
        self.counters["datagrams_in" if not self.stream else "chunks_in"] += len(out)
        return out

    def _lose(self, e: OSError) -> None:
        """A serial device that failed (EIO: unplugged): closed, and tried again every REOPEN_S."""
        if self.lost_at is not None:
            return
        self.lost_at = self._tried_at = time.monotonic()
        self.counters["serial_lost"] += 1
        log.warning("%s: serial link lost (%s); trying it again every %g s", self.url, str(e).strip()[:120], REOPEN_S)
        try:
            self.conn.port.close()
        except OSError:
            pass

    def _reopen(self) -> bool:
        now = time.monotonic()
        if now - self._tried_at < REOPEN_S:
            return False
        self._tried_at = now
        try:
            self.conn.port.open()
        except (OSError, ValueError):
            return False
        self.conn.fd = self.conn.port.fileno()
        self.lost_at = None
        log.warning("%s: serial link back", self.url)
        return True

    def write(self, data: bytes) -> None:
        try:
            if self.serial:
                self._write_serial(data)
            else:
                self.conn.write(data)
        except OSError as e:  # pyserial's SerialException (its own write, on Windows) too
            self.counters["socket_errors"] += 1
            log.debug("%s: %s", self.url, e)

    def _write_serial(self, data: bytes) -> None:
        """What the UART takes now; the rest is dropped and counted. A UART nobody drains (a pty whose
        other end is closed, a cable with flow control held) must not stall the real-time loop, and
        pyserial's blocking write would; its zero-timeout one spins on a full buffer, and mavserial's
        swallows errors, printing "Device ... is dead" on stdout."""
        if self.lost_at is not None:
            self.counters["serial_bytes_dropped"] += len(data)
            return
        try:
            fd = self.conn.port.fileno()
        except (AttributeError, ValueError, OSError):  # no POSIX fd (Windows): pyserial's own write
            self.conn.port.write(data)
            return
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        except OSError as e:  # EIO: the device is gone
            self._lose(e)
            n = 0
        if n < len(data):
            self.counters["serial_bytes_dropped"] += len(data) - n

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


class SimRunner:
    """The simulated vehicle on real sockets, in real time times ``speedup``."""

    def __init__(
        self,
        config: SimConfig,
        urls: list[str],
        speedup: float = 1.0,
        faults: Faults | None = None,
        key: bytes | None = None,
        max_time_s: float | None = None,
    ) -> None:
        # bounded as every SimConfig number is (it scales the link-loss timeouts): 1e9 was refused as
        # "invalid link_timeout_scale", a field nobody typed
        if not (isinstance(speedup, (int, float)) and 0 < speedup <= MAX_MAGNITUDE / config.link_timeout_scale):
            raise ConfigError("speedup", speedup, f"a number in (0, {MAX_MAGNITUDE / config.link_timeout_scale:g}]")
        # Link-loss timeouts hold in wall seconds: the client on the other end runs in wall time.
        self.config = replace(config, link_timeout_scale=config.link_timeout_scale * max(1.0, float(speedup)))
        self.speedup = float(speedup)
        self.max_time_s = max_time_s
        self.ap = make_autopilot(self.config, faults)
        ts = int(max(0.0, time.time() - SIGNING_EPOCH_UNIX_S) * 1e5)
        seeds = np.random.SeedSequence([self.config.seed, 0x6C696E6B]).spawn(2 * len(urls))
        rngs = [np.random.default_rng(s) for s in seeds]
        self.links: list[Link] = []
        try:
            for i, url in enumerate(urls):
                self.links.append(Link(url, self.ap.sysid, key, i, (rngs[2 * i], rngs[2 * i + 1]), ts))
        except Exception:
            self.close()
            raise
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.sim_now = 0.0
        self.lag_s = 0.0
        self.error: BaseException | None = None
        self._unpackable: set[str] = set()  # message types said to be unpackable (logged once each)

    # -- queries (thread-safe)
    def local_port(self, i: int = 0) -> int:
        return self.links[i].local_port()

    @property
    def faults(self) -> Faults:
        return self.ap.faults

    def set_faults(self, faults: Faults) -> None:
        with self._lock:
            self.ap.set_faults(faults)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return self._counters()

    def _counters(self) -> dict[str, int]:
        out: Counter[str] = Counter()
        for i, link in enumerate(self.links):
            for prefix, c in (("", link.codec.counters), ("", link.counters), ("in.", link.shape_in.counters),
                              ("out.", link.shape_out.counters)):
                for k, v in c.items():
                    out[f"link{i}.{prefix}{k}"] += v
                    out[f"{prefix}{k}"] += v
        return dict(out)

    def truth(self) -> dict:
        with self._lock:
            return self.ap.truth_dict(self._counters())

    def write_truth(self, path: str) -> None:
        with self._lock:
            self.ap.truth.write(path, self._counters())

    def state(self) -> dict[str, Any]:
        with self._lock:
            ap = self.ap
            n, e, d = ap.position_ned
            return {"t": ap.t, "armed": ap.armed, "mode": ap.mode, "north": n, "east": e, "down": d,
                    "landed": ap.landed, "landed_state": ap.landed_state(), "crashed": ap.crashed,
                    "estimate_ready": ap.estimate_ready, "failsafes": len(ap.truth.failsafes)}

    # -- the loop
    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for link in self.links:
            link.close()

    def run(self) -> None:
        try:
            self._loop()
        except Exception as e:  # reported to the owner of the thread
            self.error = e
            log.exception("simulator loop failed")
            with self._lock:  # the truth written after it says how the flight ended
                self.ap.truth.event(self.ap.t, "loop_failed", error=f"{type(e).__name__}: {e}"[:200])

    def _loop(self) -> None:
        dt_wall = self.config.physics_dt_s / self.speedup
        last = time.monotonic()
        while not self._stop.is_set():
            wall = time.monotonic()
            step = (wall - last) * self.speedup
            last = wall
            if step > MAX_CATCHUP_S:
                self.lag_s += step - MAX_CATCHUP_S
                step = MAX_CATCHUP_S
            if self.max_time_s is not None:
                step = min(step, self.max_time_s - self.sim_now)
            with self._lock:
                self.sim_now += step
                self._service(self.sim_now)
            if self.max_time_s is not None and self.sim_now >= self.max_time_s:
                break
            fds = [fd for fd in (link.fileno() for link in self.links) if fd is not None]
            timeout = min(0.01, max(0.0005, dt_wall))
            try:
                select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                time.sleep(timeout)

    def _service(self, now: float) -> None:
        ap = self.ap
        faults = ap.faults
        for link in self.links:
            for data in link.read_all():
                link.shape_in.push(data, now, faults)
            for data in link.shape_in.pop_due(now):
                for msg in link.codec.decode(data):
                    for reply in ap.handle(msg, now):
                        self._send(link, reply, now, faults)
        out = ap.tick(now)
        for link in self.links:
            for msg in out:
                self._send(link, msg, now, faults)
            for data in link.shape_out.pop_due(now):
                link.write(data)

    def _send(self, link: Link, msg: Any, now: float, faults: Faults) -> None:
        """``msg`` onto ``link``'s outgoing shaper. A message that cannot be packed (a field beyond its
        type's range: an int32 interval of 3e9 us) is a bug in what built it, and is handled as a handler
        exception is: dropped, counted as ``handler_errors``, logged (once per message type), the vehicle
        flying on. It was a loop failure: gdm-sim stopped mid-flight, exit 1."""
        try:
            data = link.codec.encode(msg)
        except Exception:
            self.ap.truth.counters["handler_errors"] += 1
            kind = msg.get_type()
            if kind not in self._unpackable:
                self._unpackable.add(kind)
                log.exception("%s could not be packed; dropped (counted as handler_errors)", kind)
            return
        link.shape_out.push(data, now, faults)

