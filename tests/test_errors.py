"""Every gdm-edge error survives pickling: gdm-experiment's process pool and Ray send a task's error back
to the driver so. An error whose __init__ takes other arguments than its message could not be unpickled:
the pool's result thread died (BrokenProcessPool, the message lost; Ray: UnserializableException), where
the command should have ended in the error's one line, exit 2."""

import pickle

import pytest

from gdm_edge.cli import MissingExtra
from gdm_edge.errors import BusyError, ConfigError, GdmError, InputFileError, ModelMismatchError
from gdm_edge.mavlink_link import CommandFailed, LinkLost
from gdm_edge.vehicle import AlreadyArmed, Disarmed, NoGasReadings, UnsupportedVehicle


@pytest.mark.parametrize("err", [
    ConfigError("workers", -1, "an integer >= 0"), InputFileError("/x/model.pt", "model file not found"),
    ModelMismatchError("grid_size", 16, 12), BusyError("/runs/a", "gdm-train", 4242), BusyError("/runs/a", "gdm-train"),
    MissingExtra("dist", "ray"), CommandFailed("arm", "DENIED"), LinkLost("no heartbeat for 3.1 s"),
    Disarmed("disarmed in flight", on_ground=False), AlreadyArmed("armed"), UnsupportedVehicle("a rover"),
    NoGasReadings("none"),
])
def test_an_error_pickles_back_with_its_type_message_and_fields(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err) and isinstance(back, GdmError)
    assert vars(back) == vars(err)
