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
    ModelMismatchError("grid_size", 16, 12), ModelMismatchError("grid_size", 16, 12, "/x/model.onnx"),
    BusyError("/runs/a", "gdm-train", 4242), BusyError("/runs/a", "gdm-train"),
    MissingExtra("dist", "ray"), CommandFailed("arm", "DENIED"), LinkLost("no heartbeat for 3.1 s"),
    Disarmed("disarmed in flight", on_ground=False), AlreadyArmed("armed"), UnsupportedVehicle("a rover"),
    NoGasReadings("none"),
])
def test_an_error_pickles_back_with_its_type_message_and_fields(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err) and isinstance(back, GdmError)
    assert vars(back) == vars(err)


def test_a_command_shows_its_own_progress_and_a_library_s_warnings_but_not_its_info():
    """gdm-export, interrupted, went on with torch's atexit INFO ("FakeTensor cache stats:", ...):
    the root logger was at INFO. Now the project's loggers are, and the root at WARNING."""
    import subprocess
    import sys

    code = ("import logging; from gdm_edge.cli import run\n"
            "def main(argv):\n"
            "    logging.getLogger('torch._subclasses.fake_tensor').info('cache stats')\n"
            "    logging.getLogger('torch').warning('a library warning')\n"
            "    logging.getLogger('gdm_edge.mission').info('step 3 of 77')\n"
            "    logging.getLogger('gdm-fly').info('flight log: f.jsonl')\n"
            "    logging.getLogger('train.dqn').info('episode 64')\n"
            "    return 0\n"
            "raise SystemExit(run(main, [], 'gdm-x'))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines() == ["gdm-x: a library warning", "gdm-x: step 3 of 77", "gdm-x: flight log: f.jsonl",
                                     "gdm-x: episode 64"]
