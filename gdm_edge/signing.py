"""MAVLink 2 signing key (https://mavlink.io/en/guide/message_signing.html).

The 32-byte secret key is ``sha256(passphrase)``, MAVProxy's ``signing setup
PASSPHRASE`` convention, so gdm-fly, gdm-sim and MAVProxy given the same
passphrase interoperate. The one definition, used by the runtime and the simulator.

It also holds the one fix both ends of a signed link need on top of pymavlink:
pymavlink records a stream's timestamp *before* it compares the signature, so a
single forged frame with a far-future timestamp makes every later genuine frame
of that stream look "old" and locks the real sender out (for gdm-fly: the
autopilot's telemetry stops, the link is declared lost and the mission holds
and lands). ArduPilot checks the signature first; :func:`check_signature_first`
makes a pymavlink parser do the same.
"""

from __future__ import annotations

import hashlib


def signing_key(passphrase: str | bytes) -> bytes:
    if isinstance(passphrase, str):
        passphrase = passphrase.encode("utf-8")
    return hashlib.sha256(passphrase).digest()


def signature_matches(key: bytes | None, msgbuf: bytes | bytearray) -> bool:
    """Whether a signed MAVLink 2 frame's 6-byte signature is ``sha256(key + frame[:-6])[:6]``."""
    return key is not None and hashlib.sha256(bytes(key) + bytes(msgbuf[:-6])).digest()[:6] == bytes(msgbuf[-6:])


def check_signature_first(mav) -> None:
    """Make the pymavlink parser ``mav`` (a ``MAVLink`` instance) reject a frame whose
    signature is wrong before it looks at, or records, the frame's timestamp."""
    if getattr(mav, "_gdm_signature_first", False):
        return
    plain = mav.check_signature

    def check(msgbuf, src_system, src_component):
        return signature_matches(mav.signing.secret_key, msgbuf) and plain(msgbuf, src_system, src_component)

    mav.check_signature = check
    mav._gdm_signature_first = True
