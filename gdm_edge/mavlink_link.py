"""The companion's MAVLink link to an autopilot (pymavlink only, never torch).

A background I/O thread owns the connection: it parses every incoming
message into a state cache, sends our HEARTBEAT at 1 Hz (type
ONBOARD_CONTROLLER) and, when asked, streams a position setpoint at a fixed
rate (PX4 offboard needs a continuous stream, kept alive while the mission
thinks or samples). Sends are serialised by a lock (pymavlink's sequence
numbers and signing state are not thread-safe).

The autopilot is the sender of HEARTBEATs with component 1 whose type is not
a GCS and whose autopilot field is not INVALID; heartbeats of ground stations
and other companions are ignored (pymavlink's own ``set_mode`` helpers do not
make this distinction). On a listening UDP link (``udp:``, ``udpin:``) every
send goes to the address that autopilot's heartbeats come from
(``MavLink._udp_recv``), not to every sender pymavlink heard. Commands are
COMMAND_LONG with COMMAND_ACK matching on the command id, retried with
``confirmation`` incremented, waiting longer while the autopilot answers
IN_PROGRESS. Mode changes are confirmed from the
autopilot's HEARTBEAT ``custom_mode``, never from the ACK alone.

Protocol references: https://mavlink.io/en/services/command.html,
https://mavlink.io/en/messages/common.html, ArduPilot Copter and PX4 flight
mode encodings (``custom_mode``).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import re
import socket
import struct
import sys
import threading
import time
from collections import deque
from pathlib import Path
from dataclasses import dataclass, field
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gdm_edge.errors import BusyError, ConfigError, GdmError  # noqa: E402
from gdm_edge.signing import check_signature_first, signing_key  # noqa: E402

log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

ARDUPILOT, PX4 = "ardupilot", "px4"
AUTOPILOT_IDS = {mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT, mavlink.MAV_AUTOPILOT_PX4: PX4}

#: ArduPilot Copter custom modes.
COPTER_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main << 16) | (sub << 24)


PX4_MODES = {
    "OFFBOARD": px4_mode(6), "POSCTL": px4_mode(3), "TAKEOFF": px4_mode(4, 2), "LOITER": px4_mode(4, 3),
    "RTL": px4_mode(4, 5), "LAND": px4_mode(4, 6),
}

TYPE_MASK_POS_YAW = 0x09F8  # position + yaw (velocity, acceleration, yaw rate ignored)

_URL = re.compile(r"^(udp|udpin|udpout|tcp|tcpin):([^:]*):(\d+)$")
MAX_BAUD = 2**31 - 1
"""The highest serial baud rate taken: pyserial's limit (past it, an OverflowError); FT232H-class USB UARTs run
at 12 Mbaud."""


def mode_name(autopilot: str | None, custom_mode: int | None) -> str:
    """A HEARTBEAT's flight mode in words, for messages: pymavlink's name and the number
    (``LOITER (custom_mode 5)``), or the number alone where the name is unknown."""
    if custom_mode is None:
        return "an unknown mode"
    if autopilot == PX4:
        name = mavutil.interpret_px4_mode(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)
    else:
        name = mavutil.mode_mapping_acm.get(custom_mode)
    return f"custom_mode {custom_mode}" if not name or name == "UNKNOWN" else f"{name} (custom_mode {custom_mode})"


class LinkLost(GdmError):
    """No autopilot heartbeat for the link timeout."""


SIGNING_HINT = ("the autopilot signs its MAVLink 2 frames and this link does not: an autopilot that requires "
                "signing ignores our commands; pass its --signing-key")


class CommandFailed(GdmError):
    def __init__(self, command: str, result: str):
        self.command, self.result = command, result
        super().__init__(f"{command} refused by the autopilot: {result}")

    def __reduce__(self):
        return type(self), (self.command, self.result)


def parse_connection(url: str) -> tuple[str, int | None]:
    """Validate a pymavlink connection string; returns ``(device, baud)``.

    Accepted: ``udp:|udpin:|udpout:|tcp:|tcpin:HOST:PORT`` and a serial
    ``DEVICE,BAUD`` (or ``DEVICE`` at 57600): a path under /dev/, ``COMn``, or a
    link to a character device anywhere (socat's ``pty,link=/tmp/ttyV0``).
    """
    url = str(url).strip()
    m = _URL.match(url)
    if m:
        port = int(m.group(3))
        if not 0 < port < 65536:
            raise ConfigError("--connection", url, "a port in 1..65535")
        if not m.group(2) and m.group(1) not in ("udpin", "udp", "tcpin"):  # udpin::14550 listens on every interface
            raise ConfigError("--connection", url, f"a host to {'send to' if m.group(1) == 'udpout' else 'connect to'}")
        return url, None
    if re.match(r"^[a-z]+:", url) and not url.startswith("/"):
        raise ConfigError("--connection", url, "udp:|udpin:|udpout:|tcp:|tcpin:HOST:PORT or a serial DEVICE,BAUD")
    dev, _, baud = url.partition(",")
    if not dev or not (dev.startswith("/dev/") or dev.upper().startswith("COM") or _is_char_device(dev)):
        raise ConfigError("--connection", url, "udp:|udpin:|udpout:|tcp:|tcpin:HOST:PORT or a serial DEVICE,BAUD")
    try:
        b = int(baud) if baud else 57600
        if not 0 < b <= MAX_BAUD:
            raise ValueError
    except ValueError:
        raise ConfigError("--connection", url, f"a serial DEVICE,BAUD with an integer baud rate in 1..{MAX_BAUD}") from None
    return dev, b


def check_connection(url: str) -> tuple[str, int | None]:
    """``parse_connection``, and a ``udpout:`` host resolved: pymavlink resolves it at every send and
    a failure is only logged, so an unresolvable one (a typo, no DNS) looked like a vehicle that was
    not there (ConfigError instead)."""
    device, baud = parse_connection(url)
    if url.startswith("udpout:"):
        host, _, port = url[len("udpout:"):].rpartition(":")
        try:
            socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except OSError as e:
            raise ConfigError("--connection", url, f"a host this machine can resolve ({_reason(e)})") from e
    return device, baud


def open_serial(device: str, baud: int, source_system: int, source_component: int):
    """pymavlink's serial connection on ``device``, opened as one: ``mavlink_connection`` takes any name
    with a ':' for a UDP address, and /dev/serial/by-path/...-usb-0:1.3:1.0-port0, a USB adapter's
    stable name, has three (its "UDP ports must be specified as host:port" was a traceback)."""
    mavutil.set_dialect("ardupilotmega")
    return mavutil.mavserial(device, baud=baud, source_system=source_system, source_component=source_component)


LISTENING = ("udpin:", "udp:", "tcpin:")
"""pymavlink URLs that bind a port and wait for the other end (``udp:`` is pymavlink's ``udpin:``)."""


def open_network(url: str, **kwargs):
    """pymavlink's connection for a network ``url``; a listening one (``LISTENING``) holds its port
    alone, and a port another process holds is refused (BusyError, one line naming the port).

    pymavlink sets SO_REUSEADDR on the sockets it binds. For TCP that only lets a new listener bind
    over the last one's TIME_WAIT connections (a quick restart) while a second live listener is still
    refused, so a tcpin: socket is left as it is. For UDP on Linux it lets any number of sockets
    that set it bind the same port, and each datagram goes to one of them: a second gdm-sim on a
    udpin: port took the flight of the first one, still running, without a word. So a UDP port is
    first bound without SO_REUSEADDR (taken by any socket, reused or not: EADDRINUSE), and the
    option is cleared on the socket pymavlink bound, so that no later one (reused or not) can share
    it. UDP has no TIME_WAIT: a restart on the same port binds as soon as the last process is gone."""
    kind = url.split(":", 1)[0] + ":"
    udp = kind in ("udpin:", "udp:")
    if udp:
        _refuse_a_held_udp_port(url)
    try:
        conn = mavutil.mavlink_connection(url, **kwargs)
    except OSError as e:
        if e.errno == errno.EADDRINUSE and kind in LISTENING:
            raise port_held(url) from None
        raise
    if udp:
        conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)
    return conn


def port_held(url: str) -> BusyError:
    """The refusal of a listening ``url`` whose port another process holds (gdm-demo knows gdm-sim's by it)."""
    port = url.rpartition(":")[2]
    proto = "TCP" if url.startswith("tcpin:") else "UDP"
    return BusyError(url, f"another process: {proto} port {port} is bound already (a gdm-sim or gdm-fly still "
                          "running?); stop it, or pick another port")


def _refuse_a_held_udp_port(url: str) -> None:
    """BusyError when a socket holds ``url``'s UDP address (with SO_REUSEADDR too, as pymavlink binds);
    anything else wrong with the address is left to pymavlink to say, as before."""
    host, _, port = url.split(":", 1)[1].rpartition(":")
    try:
        number = int(port)
    except ValueError:
        return
    if number == 0:  # an ephemeral port: the kernel gives a free one
        return
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((host, number))
        except OSError as e:
            if e.errno == errno.EADDRINUSE and not _only_wildcards_hold(host, number):
                raise port_held(url) from None
        except (OverflowError, ValueError):
            pass


def _only_wildcards_hold(host: str, port: int) -> bool:
    """Whether the sockets on UDP ``port`` are all bound to the wildcard address (0.0.0.0) and ours is a
    specific one: a ground station listening on 0.0.0.0:14550 with SO_REUSEADDR (QGroundControl's
    bind) conflicts with the probe's bind, but what is sent to 127.0.0.1:14550 goes to the socket bound
    there, not to it, so ``udpin:127.0.0.1:14550`` beside it is no shared port. Read from Linux's
    /proc/net/udp; False where that cannot be read (the port is then refused, as a held one)."""
    try:
        ours = socket.gethostbyname(host) if host else "0.0.0.0"
        rows = Path("/proc/net/udp").read_text().splitlines()[1:]
    except (OSError, UnicodeError):
        return False
    holders = []
    for row in rows:
        try:
            ip_hex, port_hex = row.split()[1].split(":")
            if int(port_hex, 16) == port:  # the address as the kernel's native-order u32 of the network bytes
                holders.append(socket.inet_ntoa(struct.pack("=I", int(ip_hex, 16))))
        except (IndexError, ValueError, struct.error):
            continue
    return ours != "0.0.0.0" and bool(holders) and all(h == "0.0.0.0" for h in holders)


def _is_char_device(path: str) -> bool:
    """A serial device outside /dev: a link to one, as socat's ``pty,link=/tmp/ttyV0`` makes."""
    import stat

    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


def _reason(e: OSError) -> str:
    """An OSError's own words, one line: ``Connection refused``, pyserial's ``could not open port ...``."""
    text = e.strerror if isinstance(e.strerror, str) and e.strerror else str(e) or type(e).__name__
    return text.strip().splitlines()[0][:160]


@dataclass
class Sample:
    value: float
    t_vehicle_s: float


@dataclass(frozen=True)
class StatusText:
    """One STATUSTEXT from the autopilot: its MAV_SEVERITY, the text, when it came (vehicle clock)
    and its place in the order received (``seq``, from 1)."""

    severity: int
    text: str
    t_vehicle_s: float
    seq: int

    @property
    def severity_name(self) -> str:
        e = mavlink.enums["MAV_SEVERITY"].get(self.severity)
        return e.name.removeprefix("MAV_SEVERITY_").lower() if e else str(self.severity)

    @property
    def is_warning(self) -> bool:
        """WARNING or worse (MAV_SEVERITY counts down from EMERGENCY 0 to DEBUG 7)."""
        return self.severity <= mavlink.MAV_SEVERITY_WARNING


STATUSTEXT_CHUNK = 50  # the text field's length; a shorter chunk held a null: the last one


class StatusTextAssembler:
    """Joins a long STATUSTEXT sent in MAVLink 2 chunks (same ``id``, ``chunk_seq`` 0, 1, ...) back
    into one text. ``id`` 0 is a text in one message (the spec). A chunk shorter than the field
    held a null and ends its text; one that fills the field may be the last too (PX4 sends a text
    of exactly 100 characters as two full chunks and nothing more), so a text also ends when a
    chunk of another id from the same sender arrives or ``timeout_s`` after its last chunk. A
    missing chunk is written ``[...]``, so a lost packet shows rather than silently joining the ends.

    Ids are the sender's own: texts are kept apart by ``source`` (the sending component), so two
    components of one vehicle that both count ids from 0 do not join or cut each other's texts.

    PX4 sends its log messages (up to 127 characters) this way; ArduPilot truncates to 50."""

    def __init__(self, timeout_s: float = 1.0) -> None:
        self.timeout_s = timeout_s
        # (source, id) -> severity, chunks, last wall
        self._open: dict[tuple[int, int], tuple[int, dict[int, str], float]] = {}

    @property
    def pending(self) -> bool:
        """A text has started and not yet ended."""
        return bool(self._open)

    def add(self, severity: int, text: str, text_id: int, chunk_seq: int, now: float,
            source: int = 0) -> list[tuple[int, str]]:
        """The texts finished by this chunk, as (severity, text), oldest first."""
        key = (source, text_id)
        done = [self._finish(k) for k in list(self._open) if k[0] == source and k != key]
        if text_id == 0:
            return done + [(severity, text)]
        sev, chunks, _ = self._open.get(key, (severity, {}, now))
        if chunk_seq in chunks:  # the id came round again (16 bits): the old text is over
            done.append(self._finish(key))
            sev, chunks = severity, {}
        chunks[chunk_seq] = text
        self._open[key] = (sev, chunks, now)
        if len(text) < STATUSTEXT_CHUNK:  # pymavlink decodes one character per byte
            done.append(self._finish(key))
        return done

    def expired(self, now: float) -> list[tuple[int, str]]:
        """The texts whose last chunk came ``timeout_s`` or more ago."""
        return [self._finish(k) for k, (_, _, t) in list(self._open.items()) if now - t >= self.timeout_s]

    def _finish(self, key: tuple[int, int]) -> tuple[int, str]:
        sev, chunks, _ = self._open.pop(key)
        return sev, "".join(chunks.get(k, "[...]") for k in range(max(chunks) + 1))


@dataclass
class LinkState:
    autopilot: str | None = None
    target: tuple[int, int] = (1, 1)
    mav_type: int | None = None
    """Our vehicle's HEARTBEAT ``type`` (MAV_TYPE): a multirotor, a helicopter, a plane, a rover ..."""
    custom_mode: int | None = None
    armed: bool = False
    hb_wall: float = 0.0
    hb_count: int = 0
    """Our autopilot's HEARTBEATs received so far."""
    t_vehicle_s: float = 0.0
    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_t: float = -1.0
    landed_state: int | None = None
    altitude_amsl_m: float | None = None
    """GLOBAL_POSITION_INT ``alt``: PX4's take-off altitude is above sea level, from the ground's."""
    global_count: int = 0
    """GLOBAL_POSITION_INTs received so far (one is fresh once this has grown)."""
    heading_deg: float | None = None
    """Compass heading of the vehicle's nose (GLOBAL_POSITION_INT ``hdg``; None while unknown)."""
    distances: dict[int, tuple[float, float]] = field(default_factory=dict)  # orientation -> (metres, t)
    statustext: deque = field(default_factory=lambda: deque(maxlen=20))  # the latest StatusTexts
    battery_pct: int | None = None  # SYS_STATUS battery_remaining; None until reported (or -1: unknown)
    system_status: int | None = None  # HEARTBEAT system_status (MAV_STATE): CRITICAL while a failsafe is active


NOT_A_VEHICLE = frozenset(getattr(mavlink, f"MAV_TYPE_{n}") for n in (
    "GCS", "ANTENNA_TRACKER", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA", "CHARGING_STATION", "FLARM", "SERVO",
    "ODID", "BATTERY", "PARACHUTE", "LOG", "OSD", "IMU", "GPS", "WINCH", "ILLUMINATOR") if hasattr(mavlink, f"MAV_TYPE_{n}"))
"""HEARTBEAT types that are no vehicle to fly, though some send an autopilot id from component 1
(ArduPilot's AntennaTracker does): a ground station, an antenna tracker, payloads, peripherals."""
OTHERS_LISTEN_S = 1.5
"""How long after our vehicle's first heartbeat ``other_autopilots`` listens: autopilots send theirs at 1 Hz."""

ACK_TIMEOUT_CAP_S = 5.0
"""The longest a measured round trip may stretch a command's wait for its ACK (and a retry's)."""
NO_ACK = -1
"""``command()``'s result when no try was answered."""
ACTED_NO_ACK = -2
"""``command()``'s result when no ACK came but its ``acted`` predicate saw the effect."""


class RoundTrip:
    """The link's round-trip time, smoothed as TCP does (RFC 6298): ``srtt`` and ``rttvar`` from
    each unambiguous sample (a TIMESYNC echo, or the ACK of a command sent once: Karn's rule).
    ``timeout(base)`` is how long to wait for an answer: never below ``base`` (the fixed timeouts
    that suit a local link), stretched to ``srtt + 4 rttvar`` on a slow one, up to the cap."""

    def __init__(self) -> None:
        self.srtt: float | None = None
        self.rttvar = 0.0

    def add(self, rtt_s: float) -> None:
        if self.srtt is None:
            self.srtt, self.rttvar = rtt_s, rtt_s / 2
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt_s)
            self.srtt = 0.875 * self.srtt + 0.125 * rtt_s

    def timeout(self, base_s: float) -> float:
        if self.srtt is None:
            return base_s
        return max(base_s, min(self.srtt + 4 * self.rttvar, ACK_TIMEOUT_CAP_S))


class MavLink:
    """A live link. ``start()`` launches the I/O thread; ``close()`` stops it."""

    def __init__(
        self,
        url: str,
        source_system: int = 1,
        source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        signing: str | None = None,
        link_timeout_s: float = 3.0,
        gas_name: str = "GAS",
        wall_clock: Callable[[], float] = time.monotonic,
        target_system: int | None = None,
    ):
        if target_system is not None and not 1 <= target_system <= 255:
            raise ValueError(f"target_system {target_system}: a MAVLink system id, 1..255")
        device, baud = check_connection(url)
        self.url = url
        try:  # pymavlink prints its TCP retries: to stderr, so that --json's stdout stays one object
            with contextlib.redirect_stdout(sys.stderr):
                if baud is not None:
                    self.conn = open_serial(device, baud, source_system, source_component)
                else:
                    self.conn = open_network(device, source_system=source_system,
                                             source_component=source_component, dialect="ardupilotmega")
        except OSError as e:  # a serial device that is not there (or busy), a TCP autopilot refusing: pyserial's too
            raise ConfigError("--connection", url, f"a link this machine can open ({_reason(e)})") from e
        except ImportError as e:  # pymavlink imports pyserial for a serial link: a dependency, unless installed --no-deps
            raise ConfigError("--connection", url, f"a link this machine can open: a serial one needs pyserial "
                              f"(pip install pyserial; {e})") from e
        if baud is not None:  # serial: mavserial.write prints "Device ... is dead" on stdout (--json's) and swallows
            port = self.conn.port  # the error; pyserial's own raises SerialException, an OSError, which _send logs
            port.write_timeout = 1.0  # a UART that cannot drain (flow control held) fails a send, not hangs it

            def write(buf, port=port):
                return port.write(bytes(buf))

            self.conn.write = write
        self._udp_peers: frozenset[tuple] = frozenset()  # a listening UDP link's senders until the vehicle is picked
        self._vehicle_addr: tuple | None = None  # where its sends go once the vehicle is picked
        self._datagram_from: tuple | None = None  # the sender of the datagram the last message came from
        self._parsed_before_recv = 0
        if isinstance(self.conn, mavutil.mavudp) and self.conn.udp_server:
            self.conn.recv, self.conn.write = self._udp_recv, self._udp_write
        self.signed = bool(signing)
        self.unsigned_heartbeats = 0
        if signing:
            # unsigned frames are refused, as without a callback, but their heartbeats counted, so that
            # silence from an autopilot that does not sign can be named (a radio's unsigned RADIO_STATUS
            # is no autopilot's)
            self.conn.setup_signing(signing_key(signing), sign_outgoing=True,
                                    allow_unsigned_callback=self._refuse_unsigned)
            # a forged far-future frame must not lock the autopilot's telemetry out (gdm_edge/signing.py)
            check_signature_first(self.conn.mav)
        self.link_timeout_s = link_timeout_s
        self.gas_name = gas_name
        self.clock = wall_clock
        self.target_system = target_system  # None: the first autopilot heard
        self.state = LinkState() if target_system is None else LinkState(target=(target_system, 1))
        self._others_heard: set[int] = set()  # other systems' autopilots seen on this link (named once each)
        self._picked_wall: float | None = None  # when our vehicle's first heartbeat came
        self._cv = threading.Condition()
        self._send_lock = threading.Lock()
        self._acks: deque = deque(maxlen=64)
        self._timesync: deque = deque(maxlen=16)  # (ts1 echoed, wall time received)
        self.rtt = RoundTrip()
        self._gas: deque[Sample] = deque(maxlen=4096)
        self.gas_names_heard: set[str] = set()  # every NAMED_VALUE_FLOAT name our vehicle sent, ours or not
        self._texts: deque[StatusText] = deque(maxlen=256)  # received, not yet taken by take_texts()
        self.texts_received = 0
        self._chunks = StatusTextAssembler()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.setpoint: tuple[float, float, float, float] | None = None  # n, e, d, yaw_rad streamed when set
        self.stream_hz = 20.0
        self.setpoints_sent = 0
        self.sent_setpoints: list[tuple[float, float, float]] = []  # every distinct setpoint commanded
        self.commanding = True
        self.last_command_sends = 0  # copies of the last COMMAND_LONG sent (> 1: an answer may be to a duplicate)

    # -- thread -----------------------------------------------------------
    def start(self) -> "MavLink":
        self._thread = threading.Thread(target=self._loop, name="gdm-mavlink", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass

    def _loop(self) -> None:
        next_hb = 0.0
        next_sp = 0.0
        while not self._stop.is_set():
            now = self.clock()
            if now >= next_hb:
                self._send(lambda m: m.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mavlink.MAV_STATE_ACTIVE))
                next_hb = now + 1.0
            sp = self.setpoint  # read once: finish() or stop_commanding() may clear it meanwhile
            if sp is not None and self.commanding and now >= next_sp:
                self._send_setpoint(*sp)
                next_sp = now + 1.0 / self.stream_hz
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.01)
            except (OSError, ValueError) as e:  # a closed socket or a serial hiccup
                log.debug("recv: %s", e)
                msg = None
            while msg is not None:
                self._handle(msg)
                try:
                    msg = self.conn.recv_match(blocking=False)
                except (OSError, ValueError):
                    msg = None

    def _send(self, fn, only_commanding: bool = False) -> bool:
        """Send under the send lock; with ``only_commanding``, not once stop_commanding() has run (it
        takes the same lock, so nothing it stops goes out after it returns).  True if it was sent."""
        with self._send_lock:
            if only_commanding and not self.commanding:
                return False
            try:
                fn(self.conn.mav)
            except OSError as e:  # udpout before the peer exists, a full buffer: the next send retries
                log.debug("send: %s", e)
            return True

    def _udp_recv(self, n=None) -> bytes:
        """A listening UDP link's read (pymavlink's ``mavudp.recv``), noting each datagram's sender.

        pymavlink's listening ``mavudp`` sends every frame to every address that ever sent to it (its
        ``clients``; before its multi-client change of 2021, to ``last_address``, the latest sender):
        with two vehicles streaming to one port, the one we do not fly got our commands and setpoints
        too (each went to whichever had sent last, before). The link reads the datagrams itself, to
        know which address the vehicle's heartbeats come from, and ``_udp_write`` sends there. A
        datagram may hold several frames and pymavlink's parser returns one a call: the next datagram
        is read only when no frame came out of the parser's buffer since the last read, so each
        message is named with its own datagram's sender."""
        mav = self.conn.mav
        parsed, self._parsed_before_recv = self._parsed_before_recv, mav.total_packets_received
        if mav.buf_len() and mav.total_packets_received != parsed:
            return b""  # the last datagram holds more frames
        try:
            data, addr = self.conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b""
            raise
        self._datagram_from = addr
        if self._vehicle_addr is None and addr not in self._udp_peers:
            self._udp_peers = self._udp_peers | {addr}  # replaced, not changed: _udp_write reads it in another thread
        return data

    def _udp_write(self, buf) -> None:
        """A listening UDP link's send: to the picked vehicle's address, and until it is picked to every
        sender heard (as pymavlink did), so that an autopilot waiting for a peer hears our HEARTBEAT."""
        vehicle = self._vehicle_addr
        for addr in (vehicle,) if vehicle is not None else self._udp_peers:
            try:
                self.conn.port.sendto(buf, addr)
            except OSError as e:  # pymavlink's write drops these too; the next send retries
                log.debug("send to %s: %s", addr, e)

    def _follow_vehicle(self) -> None:
        """Our autopilot's HEARTBEAT came (under ``_cv``): a listening UDP link sends to the address it came
        from from now on, the latest one where it moves (a restarted SITL on a new port). Another
        system's datagrams never move it."""
        addr = self._datagram_from
        if addr is None or addr == self._vehicle_addr:
            return
        if self._vehicle_addr is not None:
            log.info("system %d now sends from %s:%d: the link sends there", self.state.target[0], *addr[:2])
        self._vehicle_addr = addr
        self._udp_peers = frozenset()

    def _send_setpoint(self, n: float, e: float, d: float, yaw: float) -> None:
        ts, tc = self.state.target
        t_ms = int(self.state.t_vehicle_s * 1000) & 0xFFFFFFFF
        if self._send(lambda m: m.set_position_target_local_ned_send(
                t_ms, ts, tc, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POS_YAW, n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0),
                only_commanding=True):
            self.setpoints_sent += 1

    # -- parsing ------------------------------------------------------------
    def _handle(self, msg) -> None:
        """Fold one message into the state. Only our vehicle's count: its system (the autopilot we
        picked) for gas, ranges and texts, which other components of it may send, and its autopilot
        component for the rest. A link can carry other vehicles (a router shared by a swarm), whose
        position, clock or ACKs would otherwise be taken for ours."""
        t = msg.get_type()
        s = self.state
        with self._cv:
            src = msg.get_srcSystem()
            if t == "HEARTBEAT":
                self._heartbeat(msg)
            # before the vehicle is picked nothing is ours: a tracker or GCS at system 1 (the default
            # target) would have set the vehicle clock to its own uptime, and readings of the real
            # vehicle, stamped earlier, would all have been taken for old ones
            ours = s.autopilot is not None and src == s.target[0]
            autopilot = ours and msg.get_srcComponent() == s.target[1]
            tb = getattr(msg, "time_boot_ms", None)
            if tb is not None and autopilot:
                s.t_vehicle_s = max(s.t_vehicle_s, tb / 1000.0)
            if not ours or t == "HEARTBEAT":
                pass
            elif t == "STATUSTEXT":
                for sev, text in self._chunks.add(int(msg.severity), str(msg.text), int(msg.id), int(msg.chunk_seq),
                                                  self.clock(), source=msg.get_srcComponent()):
                    self._text(sev, text)
            elif t == "NAMED_VALUE_FLOAT":
                name = str(msg.name).rstrip("\x00")
                if len(self.gas_names_heard) < 64:  # a few sensors' names, not a flood's
                    self.gas_names_heard.add(name)
                if name.upper() == self.gas_name.upper():  # as a serial sensor's key: GAS, gas and Gas are one
                    # another component's time_boot_ms counts from its own boot: stamped on arrival instead,
                    # with the autopilot's clock, as a serial sensor's readings are (ranges too, below)
                    at = msg.time_boot_ms / 1000.0 if autopilot else s.t_vehicle_s
                    self._gas.append(Sample(float(msg.value), at))
            elif t == "DISTANCE_SENSOR":
                cm = int(msg.current_distance)
                metres = math.inf if cm >= 65535 or cm > msg.max_distance else cm / 100.0
                if cm < msg.min_distance:
                    metres = cm / 100.0
                s.distances[int(msg.orientation)] = (metres, msg.time_boot_ms / 1000.0 if autopilot else s.t_vehicle_s)
            elif not autopilot:
                pass
            elif t == "COMMAND_ACK":
                self._acks.append(msg)
            elif t == "TIMESYNC":
                if msg.tc1 != 0:  # an answer (tc1 = 0 is the other side's own request)
                    self._timesync.append((int(msg.ts1), self.clock()))
            elif t == "LOCAL_POSITION_NED":
                s.position = (msg.x, msg.y, msg.z)
                s.velocity = (msg.vx, msg.vy, msg.vz)
                s.position_t = msg.time_boot_ms / 1000.0
            elif t == "EXTENDED_SYS_STATE":
                s.landed_state = int(msg.landed_state)
            elif t == "GLOBAL_POSITION_INT":
                s.altitude_amsl_m = msg.alt / 1000.0
                s.global_count += 1
                s.heading_deg = None if msg.hdg == 65535 else msg.hdg / 100.0
            elif t == "SYS_STATUS":
                s.battery_pct = int(msg.battery_remaining) if msg.battery_remaining >= 0 else None
            self._texts_expired()
            self._cv.notify_all()

    def _heartbeat(self, msg) -> None:
        """An autopilot's HEARTBEAT (a GCS's, or a component's that is no autopilot, says nothing of the
        vehicle): the first one picks the vehicle unless ``target_system`` did; our vehicle's gives
        its mode, armed flag and status; another system's is named once."""
        s = self.state
        if (msg.get_srcComponent() != 1 or msg.type in NOT_A_VEHICLE
                or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID):
            return
        src = msg.get_srcSystem()
        if s.autopilot is None and self.target_system in (None, src):
            s.autopilot = AUTOPILOT_IDS.get(msg.autopilot, "generic")
            s.target = (src, msg.get_srcComponent())
            self._picked_wall = self.clock()
        if s.autopilot is not None and src == s.target[0]:
            s.custom_mode = int(msg.custom_mode)
            s.mav_type = int(msg.type)
            s.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            s.system_status = int(msg.system_status)
            s.hb_wall = self.clock()
            s.hb_count += 1
            self._follow_vehicle()
        elif src not in self._others_heard:  # named before it is counted: whoever sees it heard sees it said
            log.warning("another autopilot, system %d, is on %s: its messages are ignored (this link flies "
                        "system %d; --target-system picks the vehicle)", src, self.url, s.target[0])
            self._others_heard.add(src)

    def _texts_expired(self) -> None:
        """Emit the chunked texts whose last chunk came the assembler's timeout ago (under ``_cv``)."""
        for sev, text in self._chunks.expired(self.clock()):
            self._text(sev, text)

    def _text(self, severity: int, text: str) -> None:
        """One whole STATUSTEXT: kept for refusal(), queued for the log, and a warning printed."""
        self.texts_received += 1
        st = StatusText(severity, text, self.state.t_vehicle_s, self.texts_received)
        self.state.statustext.append(st)
        self._texts.append(st)
        if st.is_warning:
            log.warning("autopilot %s: %s", st.severity_name, st.text)

    # -- waiting ------------------------------------------------------------
    def heartbeat_age(self) -> float:
        return math.inf if self.state.hb_wall == 0 else self.clock() - self.state.hb_wall

    def check_link(self) -> None:
        if self.state.hb_wall and self.heartbeat_age() > self.link_timeout_s:
            raise LinkLost(f"no autopilot heartbeat for {self.heartbeat_age():.1f} s")

    def wait(self, pred: Callable[[LinkState], bool], timeout_wall_s: float,
             on_tick: Callable[[], None] | None = None) -> bool:
        """Wait until ``pred(state)`` holds; raise LinkLost if the heartbeat stops."""
        end = self.clock() + timeout_wall_s
        with self._cv:
            while True:
                if pred(self.state):
                    return True
                self.check_link()
                left = end - self.clock()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
                if on_tick is not None:
                    self._cv.release()
                    try:
                        on_tick()
                    finally:
                        self._cv.acquire()

    def wait_heartbeat(self, timeout_s: float = 10.0) -> str:
        if not self.wait(lambda s: s.autopilot is not None and s.hb_wall > 0, timeout_s):
            raise LinkLost(f"no autopilot heartbeat on {self.url} within {timeout_s:.0f} s{self._signing_silence()}")
        if self.unsigned_to_a_signer:
            log.warning("%s", SIGNING_HINT)
        return self.state.autopilot  # type: ignore[return-value]

    def other_autopilots(self, listen_s: float = OTHERS_LISTEN_S) -> list[int]:
        """The system ids of the other vehicles' autopilots heard on this link, once ``listen_s`` have
        passed since our vehicle's first heartbeat (so each has had a heartbeat's time to be heard)."""
        if self._picked_wall is not None:
            until = self._picked_wall + listen_s
            self.wait(lambda _s: self.clock() >= until, listen_s + 1.0)
        with self._cv:
            return sorted(self._others_heard)

    def _refuse_unsigned(self, _mav, msg_id: int) -> bool:
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self.unsigned_heartbeats += 1
        return False

    def _signing_silence(self) -> str:
        """Why a signing link heard nothing, when its frames were refused: a key the autopilot does not
        share, or an autopilot that does not sign (both looked like a vehicle that was not there)."""
        if not self.signed:
            return ""
        bad = int(getattr(self.conn.mav.signing, "badsig_count", 0))
        if bad:  # pymavlink counts a timestamp over a minute behind its own as a bad signature too
            return (f" ({bad} frames refused by the signature check: another --signing-key than the autopilot's, "
                    "or an autopilot whose signing clock is over a minute behind?)")
        if self.unsigned_heartbeats:
            return (f" ({self.unsigned_heartbeats} unsigned heartbeats refused: an autopilot that does not sign? "
                    "set its signing up with this key, or fly without --signing-key)")
        return ""

    @property
    def unsigned_to_a_signer(self) -> bool:
        """We send unsigned frames (no signing key) and the autopilot's own are signed: one that
        requires signing ignores every command of ours, so nothing is ever acknowledged (ArduPilot
        still takes unsigned frames over USB, so this is a warning, not a refusal)."""
        return not self.signed and self.conn.mav.signing.sig_count > 0

    def measure_rtt(self, pings: int = 3, timeout_s: float = 2.0) -> float | None:
        """Round trips of TIMESYNC requests (ArduPilot and PX4 echo ``ts1``), fed to ``self.rtt``
        so the first commands already wait long enough on a slow link.  Stops at the first
        request left unanswered (lost, or a link that drops TIMESYNC: at most ``timeout_s`` lost
        before the flight).  Returns the smoothed round trip in seconds, or None when nothing
        answered (the fixed timeouts then stay, stretched later by the commands' own ACKs)."""
        for _ in range(pings):
            ts = time.monotonic_ns()
            t_sent = self.clock()
            self._send(lambda m: m.timesync_send(0, ts))
            got: list = []

            def echoed(_s: LinkState) -> bool:
                while self._timesync:
                    ts1, t_recv = self._timesync.popleft()
                    if ts1 == ts:
                        got.append(t_recv)
                        return True
                return False

            if not self.wait(echoed, timeout_s):
                break
            self.rtt.add(got[0] - t_sent)
        return self.rtt.srtt

    # -- commands -----------------------------------------------------------
    def command(self, cmd: int, *params: float, name: str | None = None, retries: int = 3,
                ack_timeout_s: float = 1.0, in_progress_timeout_s: float = 30.0,
                acted: Callable[[LinkState], bool] | None = None) -> int:
        """COMMAND_LONG with ACK matching; returns the MAV_RESULT (raises LinkLost on link loss),
        NO_ACK when no try was answered.  Each try waits ``self.rtt.timeout(ack_timeout_s)`` for the
        ACK, doubled on each retry (up to the cap): a slow link is answered late, not never.
        ``acted``, if given, tells the command's effect from telemetry (the HEARTBEAT's armed flag or
        mode, the take-off's climb): seen while waiting, before any ACK, it ends the wait with
        ACTED_NO_ACK, because on a lossy link a copy can act while every ACK is lost — and a vehicle
        left waiting may undo it (an armed ArduPilot that is not told to take off disarms itself)."""
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = self.state.target
        label = name or (mavlink.enums["MAV_CMD"][cmd].name if cmd in mavlink.enums["MAV_CMD"] else str(cmd))
        with self._cv:
            self._acks.clear()
        wait_s = self.rtt.timeout(ack_timeout_s)
        sampled = False
        for confirmation in range(retries + 1):
            t_sent = self.clock()
            self._send(lambda m: m.command_long_send(ts, tc, cmd, confirmation, *p))
            self.last_command_sends = confirmation + 1
            deadline = wait_s
            while True:
                got: list = []

                def match(st: LinkState) -> bool:
                    while self._acks:
                        a = self._acks.popleft()
                        # addressed to us (0: a MAVLink 1 ACK, which names nobody): not to a GCS, nor to
                        # another component of this system (a camera manager that sent the same command)
                        mine = (getattr(a, "target_system", 0) in (0, self.conn.mav.srcSystem)
                                and getattr(a, "target_component", 0) in (0, self.conn.mav.srcComponent))
                        if a.command == cmd and mine:
                            got.append(a)
                            return True
                    if acted is not None and acted(st):
                        got.append(None)
                        return True
                    return False

                if not self.wait(match, deadline):
                    break
                if got[0] is None:
                    log.info("%s: no COMMAND_ACK (try %d of %d), but telemetry shows it acted", label,
                             confirmation + 1, retries + 1)
                    return ACTED_NO_ACK
                if confirmation == 0 and not sampled:  # the first answer to a command sent once
                    self.rtt.add(self.clock() - t_sent)
                    sampled = True
                res = int(got[0].result)
                if res == mavlink.MAV_RESULT_IN_PROGRESS:
                    deadline = in_progress_timeout_s
                    continue
                return res
            log.info("%s: no COMMAND_ACK within %.1f s (try %d of %d)", label, wait_s, confirmation + 1, retries + 1)
            wait_s = max(wait_s, min(2 * wait_s, ACK_TIMEOUT_CAP_S))
        return NO_ACK

    def request_interval(self, msg_id: int, hz: float) -> int:
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, name="SET_MESSAGE_INTERVAL",
                            retries=1, ack_timeout_s=0.5)

    def set_mode(self, mode: str, timeout_s: float = 5.0) -> None:
        """Change flight mode; confirmed only when the autopilot's HEARTBEAT shows it."""
        ap = self.state.autopilot
        table = PX4_MODES if ap == PX4 else COPTER_MODES
        want = table[mode]
        if ap == PX4:
            main, sub = (want >> 16) & 0xFF, (want >> 24) & 0xFF
            params = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        else:
            params = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, want)

        def in_mode(st: LinkState) -> bool:
            return st.custom_mode == want

        for attempt in range(3):
            n0 = self.texts_received
            # the HEARTBEAT showing the mode ends the ACK wait (every ACK may be lost on a lossy link);
            # not when the vehicle is in that mode already, where it would say nothing of this command
            res = self.command(mavlink.MAV_CMD_DO_SET_MODE, *params, name=f"mode {mode}",
                               acted=None if in_mode(self.state) else in_mode)
            if res == ACTED_NO_ACK:
                return
            if res not in (NO_ACK, mavlink.MAV_RESULT_ACCEPTED):
                raise self.refusal(f"mode {mode}", result_name(res), n0)
            if self.wait(in_mode, timeout_s / 3):
                return
            log.info("mode %s not confirmed by HEARTBEAT (attempt %d)", mode, attempt + 1)
        raise CommandFailed(f"mode {mode}", "not confirmed by the autopilot's HEARTBEAT")

    def mode_is(self, mode: str) -> bool:
        table = PX4_MODES if self.state.autopilot == PX4 else COPTER_MODES
        return self.state.custom_mode == table[mode]

    def take_texts(self) -> list[StatusText]:
        """The STATUSTEXTs received since the last call (for the flight log)."""
        with self._cv:
            out = list(self._texts)
            self._texts.clear()
            return out

    def refusal(self, command: str, result: str, texts_before: int, wait_s: float = 0.5) -> CommandFailed:
        """A CommandFailed that quotes the autopilot's reason: the last warning-or-worse STATUSTEXT
        received after ``texts_before`` (``texts_received`` before the command was sent) — ArduPilot's
        "PreArm: ..." and "Mode change to X failed: ...", PX4's arming-check messages. Waits up to
        ``wait_s`` for one, since it may come just after the COMMAND_ACK."""
        def said(st: LinkState) -> list[StatusText]:
            return [m for m in st.statustext if m.seq > texts_before and m.is_warning]

        if not self.wait(lambda st: bool(said(st)), wait_s) and self._chunks.pending:
            # a text still arriving in chunks; one of whole chunks ends only at its timeout
            def ended(st: LinkState) -> bool:
                self._texts_expired()
                return bool(said(st)) or not self._chunks.pending

            self.wait(ended, self._chunks.timeout_s + 0.1)
        with self._cv:
            why = said(self.state)
        return CommandFailed(command, result + (f" ({why[-1].text})" if why else ""))

    def gas_since(self, t_vehicle_s: float) -> list[Sample]:
        with self._cv:
            return [g for g in self._gas if g.t_vehicle_s >= t_vehicle_s]

    def goto(self, n: float, e: float, d: float, yaw_rad: float) -> None:
        """Command a position: one message now, and the stream keeps repeating it."""
        self.setpoint = (n, e, d, yaw_rad)
        self.sent_setpoints.append((n, e, d))
        if self.commanding:
            self._send_setpoint(n, e, d, yaw_rad)

    def stop_commanding(self) -> None:
        """Never send another setpoint (link lost or the pilot took over): none goes out after this returns,
        not even one the stream thread had already decided to send."""
        with self._send_lock:
            self.commanding = False
            self.setpoint = None


def result_name(res: int) -> str:
    if res == NO_ACK:
        return "no COMMAND_ACK"
    if res == ACTED_NO_ACK:
        return "no COMMAND_ACK, acted"
    e = mavlink.enums["MAV_RESULT"].get(res)
    return e.name if e is not None else str(res)
