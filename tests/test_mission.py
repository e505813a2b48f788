"""The mission loop with the dry-run vehicle (no MAVLink): what an unexpected error in flight does."""

import numpy as np
import pytest

from gdm_edge.env import episode_rng
from gdm_edge.flightlog import FlightLogWriter, load
from gdm_edge.grid import Grid
from gdm_edge.mapping import GridMapping
from gdm_edge.mission import Mission
from gdm_edge.plume import sample_plume
from gdm_edge.vehicle import DryRunVehicle, FlightConfig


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
