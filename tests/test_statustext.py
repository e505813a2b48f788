"""Long STATUSTEXTs: sent in MAVLink 2 chunks (PX4) or cut to one message (ArduPilot), and joined
back into one text by the runtime's ``StatusTextAssembler``.

Expected texts are written out by hand from the MAVLink definition of STATUSTEXT (``id`` 0: a text
in one message; ``chunk_seq`` from 0; a null in the 50-character field ends the text) and PX4's
STATUSTEXT stream (one id per text, counting up; a text of exactly 100 characters is two full
chunks and nothing more).
"""

from __future__ import annotations

import pytest

from firmware_sim import Faults, SimConfig, make_autopilot
from firmware_sim.testing import InMemoryLink
from gdm_edge.mavlink_link import StatusTextAssembler

CRIT, INFO = 2, 6
A50 = "a" * 50
B50 = "b" * 50


def test_id_zero_is_a_whole_text_at_once():
    asm = StatusTextAssembler()
    assert asm.add(INFO, "Landed", 0, 0, now=0.0) == [(INFO, "Landed")]
    assert asm.expired(now=100.0) == []


def test_chunks_join_when_a_short_chunk_ends_the_text():
    asm = StatusTextAssembler()
    assert asm.add(CRIT, A50, 7, 0, now=0.0) == []
    assert asm.add(CRIT, "end", 7, 1, now=0.01) == [(CRIT, A50 + "end")]
    assert asm.expired(now=100.0) == []  # nothing left open


def test_a_text_of_whole_chunks_ends_at_the_next_id_or_the_timeout():
    asm = StatusTextAssembler(timeout_s=1.0)
    assert asm.add(CRIT, A50, 3, 0, now=0.0) == []
    assert asm.add(CRIT, B50, 3, 1, now=0.1) == []
    # the next text (a new id) closes the first: 100 characters, then the short one
    assert asm.add(INFO, "Takeoff", 4, 0, now=0.2) == [(CRIT, A50 + B50), (INFO, "Takeoff")]
    assert asm.add(CRIT, A50, 5, 0, now=1.0) == []
    assert asm.expired(now=1.9) == []  # 0.9 s after its last chunk: still open
    assert asm.expired(now=2.0) == [(CRIT, A50)]
    assert asm.expired(now=9.0) == []


def test_a_lost_chunk_shows_and_an_id_reused_starts_a_new_text():
    asm = StatusTextAssembler()
    assert asm.add(CRIT, A50, 9, 0, now=0.0) == []
    assert asm.add(CRIT, "tail", 9, 2, now=0.0) == [(CRIT, A50 + "[...]" + "tail")]
    # the 16-bit id came round while a text of that id was open: the old one ends as it was
    assert asm.add(CRIT, A50, 11, 0, now=0.0) == []
    assert asm.add(INFO, B50, 11, 0, now=0.0) == [(CRIT, A50)]
    assert asm.add(INFO, "x", 11, 1, now=0.0) == [(INFO, B50 + "x")]


def _arm_refused(autopilot: str) -> tuple[str, list]:
    L = InMemoryLink(make_autopilot(SimConfig(autopilot=autopilot, seed=1), Faults(refuse_arm=1)))
    assert L.run_until(lambda: L.ap.estimate_ready, 5.0)
    if autopilot == "px4":  # Hold: in its boot mode, POSCTL, PX4 arms only with stick input
        assert L.command(176, 1, 4, 3) == 0
    L.received.clear()
    assert L.command(400, 1) != 0  # refused
    L.advance(0.1)  # the text goes out with the next tick
    return L.ap.FAULT_ARM_TEXT, L.of_type("STATUSTEXT")


def test_px4_sends_a_long_text_in_chunks_that_join_back_whole():
    reason, msgs = _arm_refused("px4")
    assert len(reason) == 60
    assert [(m.chunk_seq, m.text) for m in msgs] == [(0, reason[:50]), (1, reason[50:])]
    assert msgs[0].id == msgs[1].id != 0  # one id per text, counted up from 0 (the boot text took 0)
    asm = StatusTextAssembler()
    joined = [t for m in msgs for t in asm.add(m.severity, m.text, m.id, m.chunk_seq, now=0.0)]
    assert joined == [(CRIT, reason)]


@pytest.mark.parametrize("text,sent", [("x" * 49, ["x" * 49]), ("y" * 127, ["y" * 50, "y" * 50, "y" * 27]),
                                       ("z" * 140, ["z" * 50, "z" * 50, "z" * 27])])
def test_px4_chunk_boundaries_and_its_127_character_limit(text, sent):
    ap = make_autopilot(SimConfig(autopilot="px4", seed=1))
    ap._outbox.clear()
    ap._say(INFO, text)
    assert [m.text for m in ap._outbox] == sent
    assert [m.chunk_seq for m in ap._outbox] == list(range(len(sent)))


def test_ardupilot_cuts_a_long_text_to_one_message():
    ap = make_autopilot(SimConfig(autopilot="ardupilot", seed=1))
    ap._outbox.clear()
    ap._say(INFO, "q" * 80)
    assert [(m.text, m.id, m.chunk_seq) for m in ap._outbox] == [("q" * 50, 0, 0)]
    reason, msgs = _arm_refused("ardupilot")
    assert [(m.id, m.text) for m in msgs] == [(0, reason)]


def test_texts_of_two_components_with_the_same_id_stay_apart():
    """Each sender counts its ids from 0: a camera's text of id 5 neither cuts nor joins the autopilot's."""
    asm = StatusTextAssembler()
    assert asm.add(CRIT, A50, 5, 0, now=0.0, source=1) == []
    assert asm.add(INFO, B50, 5, 0, now=0.0, source=100) == []  # the camera's own id 5
    # the camera's next text ends only the camera's open one
    assert asm.add(INFO, "camera ok", 6, 0, now=0.0, source=100) == [(INFO, B50), (INFO, "camera ok")]
    assert asm.pending  # the autopilot's is still open
    assert asm.add(CRIT, "end", 5, 1, now=0.0, source=1) == [(CRIT, A50 + "end")]
    assert not asm.pending


@pytest.mark.parametrize("camera", [False, True])
def test_a_refusal_quotes_a_text_of_whole_chunks_that_ends_only_at_the_timeout(camera):
    """PX4 sends a reason of exactly 100 characters as two full chunks and nothing more: it ends
    only at the assembler's timeout (1 s), after refusal()'s 0.5 s; the refusal waits for it.
    With ``camera``, another component of the vehicle sends a text under the same id meanwhile."""
    import os
    import threading

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from gdm_edge.mavlink_link import MavLink

    ap = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1, dialect="ardupilotmega")
    link = MavLink(f"udpout:127.0.0.1:{ap.port.getsockname()[1]}").start()
    stop = threading.Event()

    def heartbeats() -> None:
        while not stop.is_set():
            ap.mav.heartbeat_send(2, 12, 0, 0, 4)  # MAV_TYPE_QUADROTOR, PX4, active
            stop.wait(0.2)

    th = threading.Thread(target=heartbeats, daemon=True)
    try:
        assert ap.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is not None  # the link's: ap knows its peer
        th.start()
        link.wait_heartbeat(10.0)
        cam = type(ap.mav)(ap, srcSystem=1, srcComponent=100)  # a camera of the same vehicle, through the same socket
        n0 = link.texts_received
        reason = "A" * 50 + "B" * 50
        ap.mav.statustext_send(CRIT, reason[:50].encode(), 5, 0)
        if camera:
            cam.statustext_send(INFO, b"C" * 50, 5, 0)
            cam.statustext_send(INFO, b"camera ok", 5, 1)
        ap.mav.statustext_send(CRIT, reason[50:].encode(), 5, 1)
        err = link.refusal("arm", "DENIED", n0)
        texts = [(t.severity, t.text) for t in link.take_texts()]
    finally:
        stop.set()
        link.close()
        ap.close()
    assert str(err) == f"arm refused by the autopilot: DENIED ({reason})"
    assert texts == [(INFO, "C" * 50 + "camera ok")] * camera + [(CRIT, reason)]
