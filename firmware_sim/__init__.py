"""firmware_sim (``gdm-sim``): a software-in-the-loop MAVLink vehicle.

It behaves like ArduPilot Copter or PX4 for the messages a companion
computer uses, flies a kinematic multicopter over the foundation's plume
field, senses it (NAMED_VALUE_FLOAT "GAS", DISTANCE_SENSOR), and injects the
faults that kill real flights.  Layers, innermost first:

* ``autopilot`` (+ ``ardupilot``, ``px4``): the state machine, no sockets,
  injected clock: ``handle(msg, now)``, ``tick(now)``;
* ``mav``: bytes ↔ messages for one link (MAVLink 2, signing);
* ``faults``: the ``Faults`` dataclass and the per-direction link shaper;
* ``transport``: the sockets, picked by pymavlink URL, and the real-time
  (``speedup``) loop;
* ``testing``: ``running_sim(...)``, the sim in a thread for tests, and
  ``InMemoryLink``, the whole byte path without sockets;
* ``cli``: ``gdm-sim``.

Imports numpy, pymavlink, the standard library and ``gdm_edge`` only.
"""

from __future__ import annotations

from firmware_sim.config import SimConfig
from firmware_sim.faults import ALWAYS, Faults

__all__ = ["SimConfig", "Faults", "ALWAYS", "make_autopilot"]


def make_autopilot(config: SimConfig | None = None, faults: Faults | None = None):
    """The autopilot ``config.autopilot`` names (ArduPilotCopter or PX4)."""
    from firmware_sim.ardupilot import ArduPilotCopter
    from firmware_sim.px4 import PX4

    config = config or SimConfig()
    cls = ArduPilotCopter if config.autopilot == "ardupilot" else PX4
    return cls(config, faults)
