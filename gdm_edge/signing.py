"""MAVLink 2 signing key (https://mavlink.io/en/guide/message_signing.html).

The 32-byte secret key is ``sha256(passphrase)``, MAVProxy's ``signing setup
PASSPHRASE`` convention, so gdm-fly, gdm-sim and MAVProxy given the same
passphrase interoperate. The one definition, used by the runtime and the simulator.
"""

from __future__ import annotations

import hashlib


def signing_key(passphrase: str | bytes) -> bytes:
    if isinstance(passphrase, str):
        passphrase = passphrase.encode("utf-8")
    return hashlib.sha256(passphrase).digest()
