import math

import numpy as np
import pytest

from gdm_edge.errors import ConfigError
from gdm_edge.grid import Grid, Obstacle
from gdm_edge.plume import GAS_NAMES, STABILITY, Plume, PlumeConfig, parse_gas, parse_gas_list, sample_plume

TABLE_I = {  # paper Table I, typed from the paper independently of gdm_edge.plume
    "very_unstable": (2.92206, 1.38403),
    "moderately_unstable": (2.03447, 1.08212),
    "slightly_unstable": (1.32307, 0.81559),
    "neutral": (0.93636, 0.60371),
    "moderately_stable": (0.96506, 0.65967),
    "very_stable": (0.83042, 0.56893),
}


def eq6_by_hand(x, y, sy, sz, G=40.0, W=5.0, h=1.0, zs=np.arange(0.0, 4.0001, 0.5)):
    if x <= 0:
        return 0.0
    total = 0.0
    for z in zs:
        total += (
            G / (2 * math.pi * sy * sz * W)
            * math.exp(-(y**2) / (2 * sy**2))
            * (math.exp(-((z - h) ** 2) / (2 * sz**2)) + math.exp(-((z + h) ** 2) / (2 * sz**2)))
        )
    return total


def test_table_i():
    assert STABILITY == TABLE_I


@pytest.mark.parametrize("gas", GAS_NAMES)
def test_values_equal_eq6_at_sampled_points(gas):
    rng = np.random.default_rng(11)
    p = Plume(gas, 7.3, 4.1, wind_dir_rad=0.7)
    pts = rng.uniform(-2, 18, size=(50, 2))
    got = p.concentration(pts)
    w = np.array([math.cos(0.7), math.sin(0.7)])
    for (r, c), g in zip(pts, got):
        d = np.array([r - 7.3, c - 4.1])
        x, y = d @ w, d @ np.array([-w[1], w[0]])
        assert g == pytest.approx(eq6_by_hand(x, y, *TABLE_I[gas]), rel=1e-12, abs=1e-15)


def test_classes_order_by_spread_as_table_i():
    """Crosswind spread of the field (second moment across the ridge) orders as Table I's σy."""
    grid = Grid(128)
    spreads = {}
    for gas in GAS_NAMES:
        # wind towards +col; fine cells (0.25 m) so the moment is well resolved
        f = Plume(gas, 64.0, 2.0, math.pi / 2, PlumeConfig(cell_m=0.25)).field(grid)
        col = f[:, 40]
        rows = np.arange(128) - 64.0
        spreads[gas] = math.sqrt((col * rows**2).sum() / col.sum()) * 0.25
        assert spreads[gas] == pytest.approx(TABLE_I[gas][0], rel=0.02)
    by_field = sorted(GAS_NAMES, key=lambda g: spreads[g])
    by_table = sorted(GAS_NAMES, key=lambda g: TABLE_I[g][0])
    assert by_field == by_table


def test_upwind_is_clean_and_downwind_has_gas():
    p = Plume("neutral", 8.0, 8.0, 0.0)  # wind towards +row
    assert p.concentration(np.array([[5.0, 8.0]]))[0] == 0.0
    assert p.concentration(np.array([[12.0, 8.0]]))[0] > 1.0


def test_obstacle_shadow_and_interior():
    grid = Grid(16, Obstacle(6, 7, 3, 2))
    free = Plume("very_unstable", 2.0, 7.5, 0.0)  # wind top to bottom, straight at the block
    shad = Plume("very_unstable", 2.0, 7.5, 0.0, obstacle=grid.obstacle)
    f0, f1 = free.field(Grid(16)), shad.field(grid)
    assert np.all(f1[6:9, 7:9] == 0.0)  # inside the block
    # cell (9, 7) is 0.5 cells behind the block's downwind face (row 8.5)
    assert f1[9, 7] / f0[9, 7] == pytest.approx(1 - 0.75 * math.exp(-0.5 / 3.0), rel=1e-9)
    assert f1[12, 7] / f0[12, 7] == pytest.approx(1 - 0.75 * math.exp(-3.5 / 3.0), rel=1e-9)
    np.testing.assert_array_equal(f1[:6], f0[:6])  # upwind untouched
    np.testing.assert_array_equal(f1[:, :5], f0[:, :5])  # outside the block's crosswind extent


def test_sampling_is_deterministic_and_seed_dependent():
    grid = Grid(16, Obstacle(6, 7, 3, 2))
    a = sample_plume(np.random.default_rng(5), "neutral", grid).field(grid)
    b = sample_plume(np.random.default_rng(5), "neutral", grid).field(grid)
    c = sample_plume(np.random.default_rng(6), "neutral", grid).field(grid)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_gas_names():
    assert parse_gas("D") == "neutral" and parse_gas("Very-Stable") == "very_stable"
    assert parse_gas_list("all") == GAS_NAMES
    assert parse_gas_list("A,neutral") == ("very_unstable", "neutral")
    with pytest.raises(ConfigError, match="'argon'"):
        parse_gas("argon")
