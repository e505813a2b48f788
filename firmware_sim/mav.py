"""The MAVLink 2 codec of the simulator: messages in and out of bytes, no sockets.

The simulator always speaks MAVLink 2 with the ``ardupilotmega`` dialect
(which includes ``common``).  It imports the generated v2.0 module directly
instead of going through ``mavutil``'s process-wide dialect switch, so a test
client in the same process keeps whatever dialect it chose.

``LinkCodec`` is one end of one link: it numbers and (optionally) signs what
it encodes, and parses what it receives with pymavlink's parser in robust
mode, sorting out bad frames, unknown messages and frames whose signature
does not verify.  It holds no socket; the transport hands it bytes.

Signing (MAVLink 2, https://mavlink.io/en/guide/message_signing.html): the
32-byte secret key is ``sha256(passphrase)``, as MAVProxy's
``signing setup PASSPHRASE`` makes it, so a MAVProxy or pymavlink client
using the same passphrase interoperates.
"""

from __future__ import annotations

from collections import Counter
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gdm_edge.signing import check_signature_first, signing_key

__all__ = ["mavlink", "ENC", "LinkCodec", "signing_key", "SIGNING_EPOCH_UNIX_S"]

#: A message factory: ``ENC.heartbeat_encode(...)`` builds message objects (it holds no link state).
ENC = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

#: The MAVLink signing timestamp counts 10 µs units since 2015-01-01 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400

# Unsigned messages a signed autopilot still accepts (ArduPilot lets RADIO_STATUS through,
# since radios cannot sign).
_UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class LinkCodec:
    """Encode and decode the frames of one link.

    ``datagram=True`` (UDP) resets the parser at every datagram, so a
    truncated frame in one datagram cannot swallow the start of the next;
    a byte stream (TCP) keeps the parser's state across reads.

    ``counters`` counts what :meth:`decode` threw away: ``bad_frames``
    (bad prefix, CRC, length), ``unknown_messages`` (ids outside the
    dialect), ``signature_rejected`` (unsigned or wrongly signed frames while
    a key is set), and ``parse_errors`` (anything else the parser raised).
    """

    def __init__(
        self,
        system: int = 1,
        component: int = 1,
        *,
        key: bytes | None = None,
        link_id: int = 0,
        initial_timestamp: int = 0,
        datagram: bool = True,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self._tx = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self._rx = mavlink.MAVLink(None)
        check_signature_first(self._rx)  # as ArduPilot: a forged frame cannot lock the sender out
        self._rx.robust_parsing = True
        self.datagram = datagram
        self.key = key
        self.clock = clock
        """Unix time for the signing timestamp (None: it counts frames from ``initial_timestamp`` alone,
        as the in-memory link's deterministic tests want)."""
        self.counters: Counter[str] = Counter()
        if key is not None:
            if len(key) != 32:
                raise ValueError("a MAVLink 2 signing key has 32 bytes")
            for m in (self._tx, self._rx):
                m.signing.secret_key = key
                m.signing.link_id = int(link_id) & 0xFF
                m.signing.timestamp = int(initial_timestamp)
            self._tx.signing.sign_outgoing = True
            self._rx.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in _UNSIGNED_OK

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """The frame of ``msg`` with this link's next sequence number (signed when a key is set).

        The signing timestamp follows the clock and what the other end signs, as ArduPilot's does: set
        once at start-up and then +1 a frame, it fell behind real time, and a client started a minute
        after the sim (pymavlink, like the MAVLink C library, refuses a new stream 60 s behind its own
        time) heard nothing."""
        if self.key is not None:
            sg = self._tx.signing
            now = int(max(0.0, self.clock() - SIGNING_EPOCH_UNIX_S) * 1e5) if self.clock is not None else 0
            sg.timestamp = max(sg.timestamp, now, self._rx.signing.timestamp)
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        return bytes(buf)

    def reset_parser(self) -> None:
        """Forget a partly received frame (a stream link's client gone mid-frame)."""
        self._reset_parser()

    def _reset_parser(self) -> None:
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False

    def decode(self, data: bytes | bytearray) -> list[mavlink.MAVLink_message]:
        """The valid messages in ``data``; everything else is counted and dropped."""
        if self.datagram:
            self._reset_parser()
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # the parser must never take the vehicle down
            self.counters["parse_errors"] += 1
            self._reset_parser()
            return []
        out: list[mavlink.MAVLink_message] = []
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                self.counters["signature_rejected" if "signature" in reason.lower() else "bad_frames"] += 1
            elif kind.startswith("UNKNOWN"):
                self.counters["unknown_messages"] += 1
            else:
                out.append(m)
        self.counters["messages"] += len(out)
        return out
