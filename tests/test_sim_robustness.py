"""Robustness: random and malformed datagrams at the sim's port do not stop it flying and answering.

Four kinds, in equal numbers, shuffled: random bytes; truncated valid frames;
valid frames with a corrupted CRC or payload byte; and well-formed frames for
system 1 carrying absurd values (NaN, infinities, 1e30, out-of-range enums and
integers) in commands, setpoints, parameter writes, mode changes and stream
requests.  The vehicle hovers meanwhile; afterwards it must still be armed at
its hover point, answer commands, TIMESYNC and PING, and have counted no
handler error.  The counts are printed (run with ``-s`` to see them).
"""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from firmware_sim.autopilot import Autopilot  # noqa: E402
from firmware_sim.mav import ENC, LinkCodec  # noqa: E402
from firmware_sim.testing import running_sim  # noqa: E402

mavutil.set_dialect("ardupilotmega")

ABSURD_F = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e30, -1e30]
ABSURD_U32 = [2**32 - 1, 2**31, 0xDEADBEEF]
CMDS = [400, 176, 22, 207, 178, 511, 510, 512, 410, 520, 31999, 65535]  # not LAND/RTL: any params are valid there


def absurd_frames(rng: np.random.Generator, codec: LinkCodec) -> list[bytes]:
    f = lambda: float(rng.choice(ABSURD_F))  # noqa: E731
    u32 = lambda: int(rng.choice(ABSURD_U32))  # noqa: E731
    u16 = lambda: int(rng.integers(0, 65536))  # noqa: E731
    name = bytes(rng.integers(33, 127, size=int(rng.integers(1, 17))).astype(np.uint8))
    msgs = [
        ENC.command_long_encode(1, 1, int(rng.choice(CMDS)), 255, f(), f(), f(), f(), f(), f(), f()),
        ENC.command_int_encode(1, 1, int(rng.integers(0, 256)), int(rng.choice(CMDS)), 255, 255, f(), f(), f(), f(),
                               int(rng.choice([2**31 - 1, -(2**31)])), int(rng.choice([2**31 - 1, -(2**31)])), f()),
        ENC.set_position_target_local_ned_encode(u32(), 1, 1, int(rng.integers(0, 256)), u16(), f(), f(), f(), f(), f(), f(),
                                                 f(), f(), f(), f(), f()),
        ENC.set_position_target_global_int_encode(u32(), 1, 1, int(rng.integers(0, 256)), u16(), 2**31 - 1, -(2**31), f(),
                                                  f(), f(), f(), f(), f(), f(), f(), f()),
        ENC.param_set_encode(1, 1, name, f(), int(rng.integers(0, 256))),
        ENC.param_set_encode(1, 1, b"WPNAV_SPEED", f(), 9),
        ENC.param_set_encode(1, 1, b"MPC_XY_CRUISE", f(), 9),
        ENC.param_request_read_encode(1, 1, name, int(rng.choice([32767, -32768, 30000]))),
        ENC.set_mode_encode(1, int(rng.integers(0, 256)), u32()),
        ENC.request_data_stream_encode(1, 1, int(rng.choice([200, 255, 99])), 65535, 1),
        ENC.mission_count_encode(1, 1, 65535, 255),
        ENC.timesync_encode(-(2**63), 2**63 - 1),
        ENC.heartbeat_encode(255, 255, 255, u32(), 255, 255),
    ]
    return [codec.encode(m) for m in msgs]


def malformed(rng: np.random.Generator, n: int) -> tuple[list[bytes], dict[str, int]]:
    codec = LinkCodec(77, 42)
    template = [codec.encode(ENC.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)),
                codec.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0)),
                codec.encode(ENC.param_request_read_encode(1, 1, b"RTL_ALT", -1))]
    out: list[bytes] = []
    counts = {"random_bytes": 0, "truncated": 0, "bad_crc": 0, "absurd_values": 0}
    absurd: list[bytes] = []
    kinds = rng.integers(0, 4, size=n)
    for k in kinds:
        if k == 0:
            out.append(bytes(rng.integers(0, 256, size=int(rng.integers(1, 300))).astype(np.uint8)))
            counts["random_bytes"] += 1
        elif k == 1:
            t = template[int(rng.integers(0, len(template)))]
            out.append(t[: int(rng.integers(1, len(t)))])
            counts["truncated"] += 1
        elif k == 2:
            t = bytearray(template[int(rng.integers(0, len(template)))])
            t[int(rng.integers(3, len(t)))] ^= int(rng.integers(1, 256))
            out.append(bytes(t))
            counts["bad_crc"] += 1
        else:
            if not absurd:
                absurd = absurd_frames(rng, codec)
            out.append(absurd.pop())
            counts["absurd_values"] += 1
    return out, counts


def hover(c, autopilot: str) -> None:
    c.wait_heartbeat(timeout=30)
    while True:
        m = c.recv_match(type="GPS_RAW_INT", blocking=True, timeout=30)
        if m and m.fix_type >= 3:
            break

    def cmd(command, *p):
        p = list(p) + [0.0] * (7 - len(p))
        for _ in range(5):
            c.mav.command_long_send(1, 1, command, 0, *p)
            a = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=3, condition=f"COMMAND_ACK.command=={command} and COMMAND_ACK.target_system==245")
            if a is not None:
                return a.result
        raise AssertionError(f"no ACK for {command}")

    if autopilot == "ardupilot":
        assert cmd(176, 1, 4) == 0
        assert cmd(400, 1) == 0
        assert cmd(22, 0, 0, 0, 0, 0, 0, 5.0) == 0
    else:  # Hold: PX4 arms in its boot mode, POSCTL, only with stick input
        assert cmd(176, 1, 4, 3) == 0
        assert cmd(400, 1) == 0
        assert cmd(22, 0, 0, 0, math.nan, math.nan, math.nan, 488.0 + 5.0) == 0
    return cmd


def wait_for_reads(sim, target: int, stall_s: float) -> None:
    """Until the sim has read ``target`` datagrams; a sim that reads nothing for ``stall_s`` fails the
    test here (on a loaded machine a short pause is normal; seconds with no read is not)."""
    last, since = -1, time.monotonic()
    while True:
        got = sim.counters().get("datagrams_in", 0)
        if got >= target:
            return
        if got != last:
            last, since = got, time.monotonic()
        elif time.monotonic() - since > stall_s:
            raise AssertionError(f"the sim read nothing for {stall_s} s at {got} of {target} datagrams")
        time.sleep(0.001)


def flood(autopilot: str, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    datagrams, counts = malformed(rng, n)
    with running_sim(autopilot=autopilot, speedup=5.0) as sim:
        c = mavutil.mavlink_connection(sim.url, source_system=245, source_component=190)
        c.mav.heartbeat_send(18, 8, 0, 0, 0)
        cmd = hover(c, autopilot)
        assert sim.wait_until(lambda s: s["down"] < -4.9 and s["mode"] in ("GUIDED", "AUTO.LOITER"), 60)
        time.sleep(0.5)  # settle (2.5 simulated seconds)
        before = sim.state()
        base = sim.counters().get("datagrams_in", 0)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.bind(("127.0.0.1", 0))
        t0 = time.monotonic()
        batch = 100
        for i in range(0, n, batch):
            for d in datagrams[i : i + batch]:
                raw.sendto(d, ("127.0.0.1", sim.port))
            # Pace the sender to what the sim has read (at most two batches in flight), so the
            # kernel's receive buffer does not drop the flood, however slowly a loaded machine lets it read.
            wait_for_reads(sim, base + i, stall_s=10.0)
            if i % 5000 == 0:
                c.mav.heartbeat_send(18, 8, 0, 0, 0)
        wait_for_reads(sim, base + n, stall_s=10.0)
        flood_s = time.monotonic() - t0
        raw.close()
        # Still flying, still answering.
        assert cmd(512, 148) == 0
        c.mav.timesync_send(0, 4242)
        assert c.recv_match(type="TIMESYNC", blocking=True, timeout=5, condition="TIMESYNC.ts1==4242") is not None
        c.mav.ping_send(99, 5, 0, 0)
        assert c.recv_match(type="PING", blocking=True, timeout=5, condition="PING.time_usec==99") is not None
        after = sim.state()
        truth = sim.truth()
        cn = sim.counters()
        c.close()
    received = cn.get("datagrams_in", 0) - base
    print(f"\n[{autopilot}] sent {n} malformed datagrams {counts} in {flood_s:.1f} s; sim read {received}; "
          f"bad frames {cn.get('bad_frames', 0)}, parse errors {cn.get('parse_errors', 0)}, "
          f"unknown ids {cn.get('unknown_messages', 0)}, valid messages {cn.get('messages', 0)}; "
          f"setpoints rejected {truth['counters'].get('setpoints_rejected', 0)}, "
          f"handler errors {truth['counters'].get('handler_errors', 0)}")
    assert received >= 0.99 * n
    assert truth["counters"].get("handler_errors", 0) == 0
    assert cn.get("parse_errors", 0) == 0
    assert cn.get("bad_frames", 0) >= counts["bad_crc"]  # every corrupted frame was caught
    assert not truth["crashes"]
    assert after["armed"] and not after["landed"] and after["mode"] == before["mode"]
    assert math.dist((after["north"], after["east"], after["down"]), (before["north"], before["east"], before["down"])) < 0.2


@pytest.mark.parametrize("autopilot", ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)])  # 15 s each: one codec
def test_hundred_thousand_malformed_datagrams(autopilot):
    # About 10-15 s each (the sim reads ~20 000 datagrams/s): ArduPilot's stays in the default run; PX4's, the same codec, runs with -m slow.
    flood(autopilot, 100_000, seed=1)


def test_a_reply_that_cannot_be_packed_is_dropped_and_counted_and_the_vehicle_flies_on(monkeypatch, caplog):
    """A reply whose field is beyond its type (an int32 interval of 3e9 us) was a struct.error in the loop,
    outside the handlers' guard: gdm-sim stopped, exit 1. Now it is one handler error, logged once a type."""
    bad = ENC.message_interval_encode(33, 3_000_000_000)
    monkeypatch.setitem(Autopilot._COMMANDS, 510, lambda ap, p, frame: (0, [bad]))  # GET_MESSAGE_INTERVAL
    with running_sim(speedup=5.0) as sim:
        c = mavutil.mavlink_connection(sim.url, source_system=245, source_component=190)
        c.mav.heartbeat_send(18, 8, 0, 0, 0)
        for _ in range(2):
            c.mav.command_long_send(1, 1, 510, 0, 33, 0, 0, 0, 0, 0, 0)
            assert c.recv_match(type="COMMAND_ACK", blocking=True, timeout=10, condition="COMMAND_ACK.command==510")
        c.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)  # still answering
        assert c.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=10) is not None
        assert sim.truth()["counters"].get("handler_errors") == 2
        c.close()
    assert caplog.text.count("MESSAGE_INTERVAL could not be packed") == 1
