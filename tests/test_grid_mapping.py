import math

import numpy as np
import pytest

from gdm_edge.errors import ConfigError
from gdm_edge.grid import ACTION_NAMES, Action, Grid, Obstacle, parse_cell
from gdm_edge.mapping import GridMapping
from gdm_edge.observation import CHANNELS, encode_observation


def test_action_order_is_the_contract():
    assert [a.value for a in Action] == [0, 1, 2, 3]
    assert ACTION_NAMES == ("UP", "DOWN", "LEFT", "RIGHT")


def test_moves_and_blocked_moves():
    g = Grid(4, Obstacle(1, 1, 1, 1))
    assert g.move((0, 0), Action.UP) == ((0, 0), True)  # off grid: stay
    assert g.move((0, 0), Action.DOWN) == ((1, 0), False)
    assert g.move((1, 0), Action.RIGHT) == ((1, 0), True)  # obstacle: stay
    assert g.move((3, 3), Action.RIGHT) == ((3, 3), True)
    assert g.valid_actions((0, 1)).tolist() == [False, False, True, True]
    assert sorted(g.neighbours((0, 1))) == [(0, 0), (0, 2)]


def test_transition_table_matches_move():
    g = Grid(5, Obstacle(2, 2, 2, 1))
    nxt, blocked = g.transition_table()
    for k in range(g.n_cells):
        for a in Action:
            new, b = g.move(g.cell(k), a)
            assert nxt[k, a] == g.index(new) and blocked[k, a] == b


@pytest.mark.parametrize("size", [1, 0, -3])
def test_grid_too_small(size):
    with pytest.raises(ConfigError, match="grid_size"):
        Grid(size)


def test_start_cell_checks():
    g = Grid(16, Obstacle(6, 7, 3, 2))
    with pytest.raises(ConfigError, match="start_cell"):
        g.check_start((16, 0))
    with pytest.raises(ConfigError, match="obstacle"):
        g.check_start((7, 8))
    assert g.check_start((0, 0)) == (0, 0)
    assert parse_cell("3, 4") == (3, 4)
    with pytest.raises(ConfigError):
        parse_cell("3")


@pytest.mark.parametrize("heading", [0.0, 90.0, 37.5, -120.0])
def test_mapping_round_trip_and_axes(heading):
    m = GridMapping(origin_north_m=10.0, origin_east_m=-4.0, cell_size_m=2.5, heading_deg=heading, altitude_m=7.0)
    for (i, j) in [(0, 0), (3, 5), (15, 15)]:
        n, e, d = m.cell_to_ned(i, j)
        assert d == -7.0
        assert m.ned_to_cell(n, e) == (i, j)
        r, c = m.ned_to_rowcol(n, e)
        assert r == pytest.approx(i) and c == pytest.approx(j)
    # one step UP moves cell_size along the heading; RIGHT along heading + 90
    n0, e0, _ = m.cell_to_ned(5, 5)
    n1, e1, _ = m.cell_to_ned(4, 5)
    n2, e2, _ = m.cell_to_ned(5, 6)
    h = math.radians(heading)
    assert (n1 - n0, e1 - e0) == pytest.approx((2.5 * math.cos(h), 2.5 * math.sin(h)))
    assert (n2 - n0, e2 - e0) == pytest.approx((2.5 * math.cos(h + math.pi / 2), 2.5 * math.sin(h + math.pi / 2)))


def test_heading_zero_is_north_east():
    m = GridMapping(cell_size_m=1.0)
    assert m.cell_to_ned(-1, 0)[:2] == pytest.approx((1.0, 0.0))  # UP = north
    assert m.cell_to_ned(0, 1)[:2] == pytest.approx((0.0, 1.0))  # RIGHT = east


def test_altitude_is_above_the_ground_down():
    m = GridMapping(altitude_m=5.0, ground_down_m=-3.0)  # the take-off ground 3 m above the local origin
    assert m.cell_to_ned(4, 2)[2] == -8.0 and GridMapping(altitude_m=5.0, ground_down_m=6.0).cell_to_ned(0, 0)[2] == 1.0
    assert m.cell_to_ned(4, 2)[:2] == GridMapping(altitude_m=5.0).cell_to_ned(4, 2)[:2]
    with pytest.raises(ConfigError, match="ground_down_m"):
        GridMapping(ground_down_m=float("inf"))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_mapping_rejects_bad_cell_size(bad):
    with pytest.raises(ConfigError, match="cell_size_m"):
        GridMapping(cell_size_m=bad)


def test_observation_channels():
    assert CHANNELS == ("current", "visited", "concentration")
    visited = np.zeros((4, 4), bool)
    visited[0, 0] = visited[0, 1] = visited[1, 1] = True
    conc = np.full((4, 4), 9.0)
    conc[1, 1] = np.nan  # a missing sample is never fed as a number
    o = encode_observation(4, (0, 1), visited, conc, 3.0)
    assert o.dtype == np.float32 and o.shape == (3, 4, 4)
    assert o[0].sum() == 1 and o[0, 0, 1] == 1
    assert o[1].sum() == 3
    assert o[2, 0, 0] == pytest.approx(3.0) and o[2, 1, 1] == 0 and o[2, 3, 3] == 0
