"""The mission loop with the dry-run vehicle (no MAVLink): what an unexpected error in flight does."""

import os
import signal
import time

import numpy as np
import pytest

from gdm_edge.env import episode_rng
from gdm_edge.flightlog import FlightLogWriter, load
from gdm_edge.grid import Grid
from gdm_edge.mapping import GridMapping
from gdm_edge.mavlink_link import CommandFailed
from gdm_edge.mission import Mission
from gdm_edge.plume import sample_plume
from gdm_edge.vehicle import AlreadyArmed, BatteryLow, DryRunVehicle, FlightConfig, NoGasReadings, UnsupportedVehicle


class FailingPolicy:
    """Moves right, then fails at its ``fail_at``-th decision, as a broken model would."""

    conc_scale = 1.0

    def __init__(self, fail_at: int):
        self.fail_at, self.calls = fail_at, 0

    def act(self, obs: np.ndarray, valid: np.ndarray) -> int:
        self.calls += 1
        if self.calls == self.fail_at:
            raise FloatingPointError("the model produced NaN Q-values")
        return int(np.flatnonzero(valid)[-1])


class RecordingVehicle(DryRunVehicle):
    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.finished = 0

    def finish(self, how=None) -> bool:
        self.finished += 1
        return super().finish(how)


def mission(tmp_path, policy, budget=10):
    grid, mapping = Grid(16), GridMapping()
    plume = sample_plume(episode_rng(0), "neutral", grid)
    v = RecordingVehicle(plume, grid, mapping, FlightConfig())
    w = FlightLogWriter(tmp_path / "flight.jsonl")
    w.header(grid_size=16, budget=budget)
    return Mission(v, policy, grid, mapping, budget, (0, 0), w), v, w


def test_an_unexpected_error_in_flight_lands_then_is_raised_with_a_footer(tmp_path):
    m, v, w = mission(tmp_path, FailingPolicy(fail_at=4))
    with pytest.raises(FloatingPointError):
        m.run()
    w.close()
    assert v.finished == 1 and not v.armed  # landed before the error left the mission
    _, steps, footer = load(tmp_path / "flight.jsonl")
    assert len(steps) == 4  # the start cell and three moves
    assert footer["aborted"] == "internal_error" and footer["landed"] is True
    assert footer["detail"] == "FloatingPointError: the model produced NaN Q-values"


def test_a_completed_dry_run_lands_once_with_no_abort(tmp_path):
    m, v, w = mission(tmp_path, FailingPolicy(fail_at=10**9), budget=5)
    res = m.run()
    w.close()
    assert res.aborted is None and res.landed and res.steps == 5 and v.finished == 1


class SwallowingPolicy(FailingPolicy):
    """At its third decision a SIGTERM comes and its KeyboardInterrupt is cleared, as a C extension that
    checks for signals in a long call (onnxruntime, numpy) may do."""

    def act(self, obs: np.ndarray, valid: np.ndarray) -> int:
        if self.calls == 2:
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)
            except KeyboardInterrupt:
                pass
        return super().act(obs, valid)


def test_a_sigterm_whose_keyboardinterrupt_was_swallowed_still_ends_the_mission_and_lands(tmp_path):
    """gdm-fly's SIGTERM (a service manager's stop) raises a KeyboardInterrupt that ends the mission; one a
    C extension swallowed flew all 77 moves on. The next move's start raises it again."""
    from gdm_edge.cli import signals_interrupt

    m, v, w = mission(tmp_path, SwallowingPolicy(fail_at=10**9))
    with signals_interrupt(signal.SIGTERM):
        res = m.run()
    w.close()
    assert res.aborted == "interrupted" and res.steps == 3 and v.finished == 1 and res.landed, res
    assert load(tmp_path / "flight.jsonl")[2]["detail"] == "SIGTERM"


def test_progress_is_shown_every_ten_moves_and_at_the_last(tmp_path, caplog):
    """A real 77-cell flight runs for minutes: stderr said nothing between "flight log:" and the summary."""
    import logging

    m, v, w = mission(tmp_path, FailingPolicy(fail_at=10**9), budget=23)
    with caplog.at_level(logging.INFO, logger="gdm_edge.mission"):
        res = m.run()
    w.close()
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("move ")]
    assert [ln.split(":")[0] for ln in lines] == ["move 10 of 23", "move 20 of 23", "move 23 of 23"]
    _, steps, _ = load(tmp_path / "flight.jsonl")
    last = steps[-1]
    assert lines[-1] == (f"move 23 of 23: cell ({last['cell'][0]}, {last['cell'][1]}); {res.samples} samples, "
                         f"{res.missing} missing, {res.unique_cells} cells")


class NotFlyingVehicle(RecordingVehicle):
    """A vehicle whose prepare() ends before gdm-fly arms it (``raises``), or, with ``arm_first``,
    just after it armed it (a take-off refused on the ground)."""

    def __init__(self, *a, raises: Exception, armed: bool = False, arm_first: bool = False, **kw):
        super().__init__(*a, **kw)
        self.raises, self.armed, self.arm_first = raises, armed, arm_first

    def prepare(self):
        if self.arm_first:
            self.armed = self.flown = True
        raise self.raises


def _not_flying(tmp_path, **kw):
    grid, mapping = Grid(16), GridMapping()
    v = NotFlyingVehicle(sample_plume(episode_rng(0), "neutral", grid), grid, mapping, FlightConfig(), **kw)
    w = FlightLogWriter(tmp_path / "flight.jsonl")
    w.header(grid_size=16, budget=5)
    res = Mission(v, FailingPolicy(10**9), grid, mapping, 5, (0, 0), w).run()
    w.close()
    return res, v, load(tmp_path / "flight.jsonl")[2]


@pytest.mark.parametrize("raises, outcome", [
    (NoGasReadings("no gas reading"), "no_gas_readings"),
    (UnsupportedVehicle("a rover"), "unsupported_vehicle"),
    (CommandFailed("stream request", "no LOCAL_POSITION_NED received"), "no_telemetry"),
    (CommandFailed("arm", "MAV_RESULT_DENIED"), "arm_refused"),
    (BatteryLow("18 %"), "battery_low"),
    (KeyboardInterrupt(), "interrupted"),
])
def test_a_mission_that_armed_nothing_says_so_and_not_that_the_vehicle_may_be_airborne(tmp_path, raises, outcome):
    """An abort before anything was armed wrote `"landed": false`, as an abort in the air does: a
    supervisor reading the footer would take a vehicle that never left the ground for one still up.
    Now the footer says `"flown": false` and `"landed": true`; nothing is landed."""
    res, v, footer = _not_flying(tmp_path, raises=raises)
    assert res.aborted == outcome and res.flown is False and res.landed is True and v.finished == 0
    assert footer["aborted"] == outcome and footer["flown"] is False and footer["landed"] is True, footer


def test_a_vehicle_already_armed_by_someone_else_is_not_said_to_be_landed(tmp_path):
    res, v, footer = _not_flying(tmp_path, raises=AlreadyArmed("already armed (in the air)"), armed=True)
    assert res.aborted == "already_armed" and v.finished == 0  # not ours to land
    assert footer["flown"] is False and footer["landed"] is False, footer


def test_a_take_off_refused_after_arming_is_flown_and_landed(tmp_path):
    res, v, footer = _not_flying(tmp_path, raises=CommandFailed("takeoff", "MAV_RESULT_FAILED"), arm_first=True)
    assert res.aborted == "takeoff_failed" and v.finished == 1
    assert footer["flown"] is True and footer["landed"] is True, footer


def test_a_completed_flight_is_flown(tmp_path):
    m, v, w = mission(tmp_path, FailingPolicy(fail_at=10**9), budget=2)
    res = m.run()
    w.close()
    assert res.flown is True and load(tmp_path / "flight.jsonl")[2]["flown"] is True


class _ArmAcceptedLink:
    """A lossy link on which the autopilot answers the arm with ``result`` while no HEARTBEAT that
    comes says armed; the disarm with ``disarm`` (a result, or an exception it raises). With
    ``interrupt``, Ctrl-C comes during the wait for the HEARTBEAT."""

    def __init__(self, result: int, disarm=0, interrupt: bool = False):
        from gdm_edge.mavlink_link import LinkState

        self.state = LinkState(position=(0.0, 0.0, 0.0))
        self.result, self.texts_received, self.unsigned_to_a_signer = result, 0, False
        self.disarm, self.interrupt, self.sent = disarm, interrupt, []

    def command(self, cmd, *params, name=None, acted=None, **_):
        self.sent.append((name, cmd, params))
        if name != "disarm":
            return self.result
        if isinstance(self.disarm, BaseException):
            raise self.disarm
        return self.disarm

    def wait(self, pred, timeout_s):
        if self.interrupt:
            raise KeyboardInterrupt
        self.state.t_vehicle_s += timeout_s
        return bool(pred(self.state))

    def take_texts(self):
        return []


@pytest.mark.parametrize("result", ["ACCEPTED", "ACTED_NO_ACK"])
def test_an_arm_accepted_but_not_seen_armed_may_have_armed_the_vehicle(tmp_path, result):
    """The arm ACCEPTED (or seen acting with no ACK), and then no HEARTBEAT said armed within 5 s (a
    lossy link): the footer said `"flown": false, "landed": true`, and the retry silently replaced
    the log as a mission's that armed nothing. The vehicle may be armed: `flown` is true, `landed`
    false, and the log is refused as any flight's."""
    from pymavlink.dialects.v20 import common as M

    from gdm_edge.errors import InputFileError
    from gdm_edge.flightlog import never_flown
    from gdm_edge.mavlink_link import ACTED_NO_ACK
    from gdm_edge.vehicle import MavVehicle

    class ArmOnly(MavVehicle):
        def prepare(self):
            self._arm()  # the phases before it (streams, mode) done

    code = M.MAV_RESULT_ACCEPTED if result == "ACCEPTED" else ACTED_NO_ACK
    grid, mapping = Grid(16), GridMapping()
    v = ArmOnly(_ArmAcceptedLink(code), FlightConfig(), gas_source=object())
    path = tmp_path / "flight.jsonl"
    with FlightLogWriter(path) as w:
        w.header(grid_size=16, budget=5)
        res = Mission(v, FailingPolicy(10**9), grid, mapping, 5, (0, 0), w).run()
    footer = load(path)[2]
    assert res.aborted == "arm_refused" and res.flown is True and res.landed is False
    assert footer["flown"] is True and footer["landed"] is False, footer
    assert "it may be armed all the same" in footer["detail"], footer["detail"]
    assert not never_flown(path)
    with pytest.raises(InputFileError, match="exists"):
        FlightLogWriter(path)


@pytest.mark.parametrize("disarm, said", [
    (0, "a disarm (not forced) was sent and accepted"),  # MAV_RESULT_ACCEPTED
    (4, "a disarm (not forced) was sent: MAV_RESULT_FAILED; watch the vehicle"),
    (-1, "a disarm (not forced) was sent: no COMMAND_ACK; watch the vehicle"),
    ("lost", "a disarm (not forced) was sent, but the link was lost before any answer (no autopilot heartbeat for "
             "3.2 s): watch the vehicle"),
    ("ctrl-c", "a disarm (not forced) was sent, then interrupted: watch the vehicle"),
])
@pytest.mark.parametrize("interrupt", [False, True])
def test_an_arm_accepted_but_not_seen_armed_is_disarmed_not_forced(tmp_path, disarm, said, interrupt):
    """The arm accepted, then no HEARTBEAT said armed within 5 s (or Ctrl-C came first): the vehicle
    may sit armed on the ground, props spinning, and nothing was sent to it, as it had nothing to land.
    Now it is sent a disarm that is not forced (refused in the air: safe whatever the vehicle does),
    once; what came of it (refused, unanswered, the link lost) is logged, an event and in the footer's
    detail, and the mission ends all the same."""
    from pymavlink.dialects.v20 import common as M

    from gdm_edge.flightlog import read_records
    from gdm_edge.mavlink_link import LinkLost
    from gdm_edge.vehicle import MavVehicle

    class ArmOnly(MavVehicle):
        def prepare(self):
            self._arm()

    raises = {"lost": LinkLost("no autopilot heartbeat for 3.2 s"), "ctrl-c": KeyboardInterrupt()}
    link = _ArmAcceptedLink(M.MAV_RESULT_ACCEPTED, raises.get(disarm, disarm), interrupt=interrupt)
    grid, mapping = Grid(16), GridMapping()
    path = tmp_path / "flight.jsonl"
    with FlightLogWriter(path) as w:
        w.header(grid_size=16, budget=5)
        res = Mission(ArmOnly(link, FlightConfig(), gas_source=object()), FailingPolicy(10**9), grid, mapping, 5,
                      (0, 0), w).run()
    assert [(n, p) for n, _, p in link.sent] == [("arm", (1,)), ("disarm", (0, 0))]  # param2 0: not forced
    assert link.sent[1][1] == M.MAV_CMD_COMPONENT_ARM_DISARM
    footer = load(path)[2]
    assert res.aborted == ("interrupted" if interrupt else "arm_refused") and res.flown is True
    assert footer["detail"].endswith(said) and footer["landed"] is False, footer
    events = [r for r in read_records(path) if r.get("event") == "disarm"]
    assert events == [{"kind": "event", "event": "disarm", "forced": False, "detail": said}]
