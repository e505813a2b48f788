"""Test harnesses: the simulator in a thread on 127.0.0.1, or in memory with no sockets.

For the companion runtime (``gdm-fly``) and its tests
=====================================================

``running_sim(**options)`` is a context manager that starts a simulated
vehicle in a background thread, bound to ``127.0.0.1`` on an ephemeral port,
and stops it (sockets closed, thread joined) on exit::

    from firmware_sim.testing import running_sim
    from firmware_sim import Faults

    with running_sim(autopilot="px4", speedup=20, seed=3, gas="neutral",
                     faults=Faults(loss_in=0.1)) as sim:
        run_companion(connection=sim.url)        # "udpout:127.0.0.1:PORT"
        truth = sim.truth()                      # dict, see firmware_sim.truth
        assert not truth["crashes"]

Options (keywords):

* ``autopilot``: ``"ardupilot"`` (default) or ``"px4"``;
* ``speedup``: simulated seconds per wall second (default 10);
* ``faults``: a ``Faults`` (default none); change it live with
  ``sim.set_faults(faults)`` or ``sim.set_faults(loss_in=0.5)``;
* ``link``: ``"udp"`` (default: the sim listens, ``sim.url`` is
  ``udpout:127.0.0.1:PORT`` for the client), ``"tcp"`` (``sim.url`` is
  ``tcp:127.0.0.1:PORT``), or ``"udpout"`` with ``client_port=P`` (the client
  listens on ``udpin:127.0.0.1:P`` first and the sim sends to it, as ArduPilot
  SITL does to 14550; ``sim.url`` is then ``udpin:127.0.0.1:P``), or ``"serial"``
  (POSIX: the sim on one end of a ``serial_pair()``, ``sim.url`` the other end's
  ``/dev/pts/N,921600``, as a companion computer's UART to the flight controller;
  ``sim.port`` is 0);
* ``signing_key``: a passphrase; the sim then ignores unsigned or wrongly signed
  frames and signs its own (key = sha256(passphrase), MAVProxy's convention);
* ``config``: a full ``SimConfig``; any other keyword is a ``SimConfig`` field
  (``seed``, ``gas``, ``grid_size``, ``obstacle``, ``cell_size_m``,
  ``heading_deg``, ``gas_noise_std``, ``gps_noise_m``, ``params`` ...).

The handle (``SimHandle``) has ``url``, ``port``, ``config``, ``truth()``
(a consistent snapshot), ``state()`` (time, armed, mode, position, landed
state, crashed), ``wait_until(predicate, timeout_s)`` (polls ``state()``;
wall-clock timeout, for tests only), ``set_faults(...)``, ``counters()``
(link and codec counts), ``stop()`` and, on a serial link, ``unplug()``.

What a client sees: HEARTBEAT from system 1 component 1, type QUADROTOR,
autopilot 3 (ArduPilot) or 12 (PX4); the streams and commands listed in
``docs/simulator.md``; NAMED_VALUE_FLOAT "GAS" (5 Hz by default) and
DISTANCE_SENSOR (ids 0-3, orientations forward/right/back/left).  The
grid mapping defaults to cell (0, 0) at home, 2 m cells, heading 0 (rows run
south, columns east).  Link-loss timeouts (GCS heartbeat, PX4 offboard
stream) are stretched by the speedup so that they hold in wall seconds for a
client that runs in wall time; everything else is in simulated seconds.

``serial_pair()`` is a context manager yielding two serial device paths joined
like a null-modem cable (two ptys whose master ends a thread joins, as
``socat pty,raw,echo=0 pty,raw,echo=0`` does): ``gdm-sim --connection A,921600``
and ``gdm-fly --connection B,921600`` then fly over a real serial stack
(pyserial, termios, pymavlink's mavserial) on one machine.

``InMemoryLink`` joins a client codec and an autopilot by bytes in memory (no
sockets, no threads, fake clock): the fastest way to test against the sim.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from typing import Any, Callable, Iterator

from firmware_sim.config import SimConfig
from firmware_sim.faults import Faults
from firmware_sim.mav import ENC, LinkCodec, mavlink
from firmware_sim.mav import signing_key as passphrase_key

SERIAL_BAUD = 921600
"""The baud rate of ``running_sim(link="serial")``: a companion computer's usual UART to the flight
controller (ArduPilot's SERIAL2_BAUD = 921, PX4's SER_TEL2_BAUD = 921600); a pty ignores it."""

__all__ = ["running_sim", "serial_pair", "SimHandle", "InMemoryLink"]


class InMemoryLink:
    """A MAVLink client and an autopilot joined by bytes, with a fake clock.

    ``send(msg)`` encodes ``msg`` as the client (system 255, component 190 by
    default), decodes it on the vehicle side and returns the decoded replies;
    ``advance(dt)`` moves the clock and returns the decoded broadcast traffic.
    Everything the client received is also kept in ``received``.
    """

    def __init__(self, autopilot: Any, system: int = 255, component: int = 190, key: bytes | None = None,
                 vehicle_key: bytes | None = None) -> None:
        self.ap = autopilot
        self.client = LinkCodec(system, component, key=key, datagram=True, initial_timestamp=1)
        self.vehicle = LinkCodec(autopilot.sysid, 1, key=vehicle_key, datagram=True, initial_timestamp=1)
        self.now = 0.0
        self.received: list = []

    def _to_client(self, msgs: list) -> list:
        out = []
        for m in msgs:
            out.extend(self.client.decode(self.vehicle.encode(m)))
        self.received.extend(out)
        return out

    def send(self, msg: Any) -> list:
        replies: list = []
        for m in self.vehicle.decode(self.client.encode(msg)):
            replies.extend(self.ap.handle(m, self.now))
        return self._to_client(replies)

    def send_raw(self, data: bytes) -> list:
        replies: list = []
        for m in self.vehicle.decode(data):
            replies.extend(self.ap.handle(m, self.now))
        return self._to_client(replies)

    def advance(self, dt: float) -> list:
        self.now += dt
        return self._to_client(self.ap.tick(self.now))

    def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1)) -> int | None:
        """Send COMMAND_LONG; the result of its COMMAND_ACK, or None if none came back."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        replies = self.send(ENC.command_long_encode(target[0], target[1], command, 0, *p))
        acks = [m for m in replies if m.get_type() == "COMMAND_ACK" and m.command == command]
        return acks[0].result if acks else None

    def setpoint(self, north: float, east: float, down: float, yaw_rad: float | None = None,
                 frame: int = mavlink.MAV_FRAME_LOCAL_NED) -> list:
        """SET_POSITION_TARGET_LOCAL_NED, position only (0x0DF8) or position + yaw (0x09F8)."""
        mask = 0x0DF8 if yaw_rad is None else 0x09F8
        return self.send(ENC.set_position_target_local_ned_encode(
            int(self.now * 1000), 1, 1, frame, mask, north, east, down, 0, 0, 0, 0, 0, 0, yaw_rad or 0.0, 0))

    def of_type(self, kind: str) -> list:
        """Every message of this type the client has received so far."""
        return [m for m in self.received if m.get_type() == kind]

    def run_until(self, predicate: Callable[[], bool], max_s: float, step_s: float = 0.1) -> bool:
        """Advance in ``step_s`` steps until ``predicate()`` holds (True) or ``max_s`` simulated seconds pass (False)."""
        end = self.now + max_s
        while self.now < end - 1e-9:
            self.advance(step_s)
            if predicate():
                return True
        return predicate()


class SimHandle:
    """What ``running_sim`` yields; see the module docstring."""

    def __init__(self, runner: Any, url: str, port: int, config: SimConfig,
                 unplug: Callable[[], None] | None = None) -> None:
        self._runner = runner
        self.url = url
        self.port = port
        self.config = config
        self._unplug = unplug

    def unplug(self) -> None:
        """A serial link (``link="serial"``) only: the cable pulled out. Both ends' reads and writes then
        fail with EIO, as a USB-serial adapter's do when it is unplugged."""
        if self._unplug is None:
            raise ValueError("unplug() is for a serial link (running_sim(link='serial'))")
        self._unplug()

    def truth(self) -> dict:
        return self._runner.truth()

    def state(self) -> dict:
        return self._runner.state()

    def counters(self) -> dict:
        return self._runner.counters()

    def set_faults(self, faults: Faults | None = None, **changes: Any) -> Faults:
        base = faults if faults is not None else self._runner.faults
        new = dataclasses.replace(base, **changes) if changes else base
        self._runner.set_faults(new)
        return new

    def wait_until(self, predicate: Callable[[dict], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self.state()):
                return True
            time.sleep(poll_s)
        return predicate(self.state())

    def stop(self) -> None:
        self._runner.stop()


@contextlib.contextmanager
def serial_pair() -> Iterator[tuple[str, str]]:
    """Two serial devices joined byte for byte, like a null-modem cable (see the module docstring).

    Both slave ends are raw and held open here, so that bytes sent while nobody has the other end open
    are kept in its buffer (up to the kernel's limit; past it they are lost, as on a wire with nobody
    listening) instead of failing the pump. POSIX only."""
    import os
    import select
    import tty

    ends = [os.openpty() for _ in range(2)]
    for master, slave in ends:
        tty.setraw(slave)
        os.set_blocking(master, False)
    masters = [m for m, _ in ends]
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set():
            ready, _, _ = select.select(masters, [], [], 0.05)
            for i, m in enumerate(masters):
                if m not in ready:
                    continue
                try:
                    data = os.read(m, 65536)
                    os.write(masters[1 - i], data)  # what the other end's buffer cannot take is lost
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:  # EIO: the pair is being closed
                    return

    thread = threading.Thread(target=pump, name="serial-pair", daemon=True)
    thread.start()
    try:
        yield os.ttyname(ends[0][1]), os.ttyname(ends[1][1])
    finally:
        stop.set()
        thread.join(timeout=5)
        for fd in (fd for pair in ends for fd in pair):
            with contextlib.suppress(OSError):
                os.close(fd)


@contextlib.contextmanager
def running_sim(
    autopilot: str = "ardupilot",
    speedup: float = 10.0,
    faults: Faults | None = None,
    link: str = "udp",
    client_port: int | None = None,
    signing_key: str | None = None,
    config: SimConfig | None = None,
    **config_fields: Any,
) -> Iterator[SimHandle]:
    from firmware_sim.transport import SimRunner

    if config is None:
        config = SimConfig(autopilot=autopilot, **config_fields)
    elif config_fields:
        config = dataclasses.replace(config, **config_fields)
    if link == "udp":
        url_sim = "udpin:127.0.0.1:0"
    elif link == "tcp":
        url_sim = "tcpin:127.0.0.1:0"
    elif link == "udpout":
        if client_port is None:
            raise ValueError("link='udpout' needs client_port (the port the client listens on)")
        url_sim = f"udpout:127.0.0.1:{int(client_port)}"
    elif link != "serial":
        raise ValueError("link is 'udp', 'tcp', 'udpout' or 'serial'")
    with contextlib.ExitStack() as stack:
        pair = contextlib.ExitStack()  # the serial pair, which the handle's unplug() closes early
        stack.callback(pair.close)
        if link == "serial":
            sim_end, client_end = pair.enter_context(serial_pair())
            url_sim = f"{sim_end},{SERIAL_BAUD}"
        key = passphrase_key(signing_key) if signing_key else None
        runner = SimRunner(config, [url_sim], speedup=speedup, faults=faults, key=key)
        port = 0 if link == "serial" else runner.local_port(0)
        if link == "udp":
            url = f"udpout:127.0.0.1:{port}"
        elif link == "tcp":
            url = f"tcp:127.0.0.1:{port}"
        elif link == "serial":
            url = f"{client_end},{SERIAL_BAUD}"
        else:
            url = f"udpin:127.0.0.1:{client_port}"
            port = int(client_port)  # type: ignore[arg-type]
        thread = threading.Thread(target=runner.run, name="gdm-sim", daemon=True)
        thread.start()
        try:
            yield SimHandle(runner, url, port, runner.config, unplug=pair.close if link == "serial" else None)
        finally:
            runner.stop()
            thread.join(timeout=10)
            runner.close()
            if runner.error is not None:
                raise RuntimeError("the simulator thread failed") from runner.error
