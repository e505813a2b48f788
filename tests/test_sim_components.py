"""Unit tests of the simulator's parts: world geometry, kinematics, link shaper, codec, config."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gdm_edge.errors import ConfigError
from gdm_edge.grid import Grid, Obstacle
from gdm_edge.mapping import GridMapping
from gdm_edge.plume import Plume

from firmware_sim import Faults, SimConfig
from firmware_sim.faults import LinkShaper, parse_window
from firmware_sim.mav import ENC, LinkCodec, signing_key
from firmware_sim.physics import Demand, GaussMarkov, Kinematics, Limits, sqrt_controller
from firmware_sim.truth import clean
from firmware_sim.world import GeoOrigin, World


def world(heading: float = 0.0, cell: float = 2.0) -> World:
    grid = Grid(16, Obstacle(6, 7, 3, 2))
    plume = Plume("neutral", 8.0, 3.0, 0.3)
    return World(grid, plume, GridMapping(cell_size_m=cell, heading_deg=heading), GeoOrigin(47.0, 8.0, 400.0))


# ------------------------------------------------------------------ world
def test_ranges_to_the_obstacle_block_by_hand():
    w = world()
    # Block rows 6-8, cols 7-8 -> north in [-17, -11], east in [13, 17] (2 m cells, centre of (0,0) at 0,0).
    n, e = -12.0, 10.0  # cell (6, 5)
    d = w.ranges(n, e, np.array([0.0, 90.0, 180.0, 270.0, 45.0]))
    assert d[1] == pytest.approx(3.0)  # east: 13 - 10
    assert np.isinf(d[0]) and np.isinf(d[2]) and np.isinf(d[3])
    # 45 deg (north-east) from (-12, 10): reaches north = -11 after 1 m north, at east 11 < 13: misses.
    assert np.isinf(d[4])
    # From (-20, 10), bearing 45: hits the block's south face (north = -17) at east 13 after 3*sqrt(2) m.
    assert w.ranges(-20.0, 10.0, np.array([45.0]))[0] == pytest.approx(3 * math.sqrt(2))
    # Inside a solid cell the range is 0.
    assert w.ranges(-14.0, 15.0, np.array([0.0]))[0] == 0.0


def test_heading_rotates_the_grid_and_solid_cells_follow():
    w = world(heading=90.0)  # UP points east, RIGHT points south
    n, e, _ = w.mapping.cell_to_ned(6, 7)
    # north = -i s cos h - j s sin h = -14, east = -i s sin h + j s cos h = -12
    assert (n, e) == pytest.approx((-14.0, -12.0))
    assert w.solid_cell(n, e) == (6, 7)
    assert w.solid_cell(0.0, 0.0) is None
    assert w.concentration(n, e) == pytest.approx(float(w.plume.concentration(np.array([[6.0, 7.0]]))[0]))


def test_geo_origin_round_trip_and_scale():
    o = GeoOrigin(47.0, 8.0, 400.0)
    lat, lon, alt = o.to_global(100.0, -50.0, -10.0)
    assert alt == 410.0
    assert (lat - 47.0) * math.pi / 180 * 6378137.0 == pytest.approx(100.0)
    assert o.to_ned(lat, lon, alt) == pytest.approx((100.0, -50.0, -10.0))


# -------------------------------------------------------------- physics
def test_sqrt_controller_is_continuous_and_brakes_at_the_accel_limit():
    kp, a = 2.0, 2.5
    edge = a / kp**2
    assert sqrt_controller(edge, kp, a) == pytest.approx(kp * edge)
    assert sqrt_controller(edge * 1.0001, kp, a) == pytest.approx(kp * edge, rel=1e-3)
    # Far away v^2 = 2 a (e - edge/2): constant deceleration a.
    assert sqrt_controller(10.0, kp, a) ** 2 == pytest.approx(2 * a * (10.0 - edge / 2))


def test_kinematics_respects_speed_and_acceleration_limits_and_settles():
    lim = Limits(speed_xy=5.0, speed_up=2.0, speed_dn=1.0, accel_xy=2.5, accel_z=2.5)
    k = Kinematics(0, 0, -10)
    dt = 0.02
    speeds, accels = [], []
    for _ in range(1500):
        before = k.vel.copy()
        k.step(dt, Demand(north=50.0, east=0.0, down=-10.0), lim, k.pos, np.zeros(2))
        speeds.append(math.hypot(*k.vel[:2]))
        accels.append(np.linalg.norm((k.vel - before)[:2]) / dt)
    assert max(speeds) == pytest.approx(5.0)
    assert max(accels) <= 2.5 + 1e-9
    assert k.pos == pytest.approx([50.0, 0.0, -10.0], abs=1e-3)


def test_steady_wind_leaves_the_offset_the_controller_predicts():
    lim = Limits(speed_xy=5.0, speed_up=2.0, speed_dn=1.0, accel_xy=2.5, accel_z=2.5, kp_xy=2.0)
    k = Kinematics(0, 0, -5)
    wind = np.array([0.6, 0.0])
    for _ in range(2000):
        k.step(0.02, Demand(north=0.0, east=0.0, down=-5.0), lim, k.pos, wind)
    # At rest over ground v + w = 0 and v = kp * error, so the error is -w / kp.
    assert k.pos[0] == pytest.approx(0.6 / 2.0, abs=1e-3)


@pytest.mark.parametrize("dt", [0.02, 0.1, 1.0])
def test_gauss_markov_matches_its_closed_form_for_any_step(dt):
    """GPS error and gust: from rest, Var x(t) = σ²(1 − exp(−2t/τ)) and Corr(x(t), x(t+s)) = exp(−s/τ),
    whatever the physics step (an Euler step settles at σ²/(1 − dt/2τ): 1.1 σ² at dt = τ/5)."""
    sigma, tau, n = 1.5, 5.0, 20000
    gm = GaussMarkov(np.random.default_rng(7), sigma, tau, n)  # n independent copies, one per column
    t_check, lag = 2.0, 3.0
    k1, k2 = round(t_check / dt), round((t_check + lag) / dt)
    x1 = x2 = None
    for k in range(1, k2 + 1):
        x = gm.step(dt).copy()
        if k == k1:
            x1 = x
    x2 = x
    var1 = sigma ** 2 * (1 - math.exp(-2 * t_check / tau))
    var2 = sigma ** 2 * (1 - math.exp(-2 * (t_check + lag) / tau))
    # sample variance of n normals: relative sd sqrt(2/n) = 1 %; 5 sd
    assert np.var(x1) == pytest.approx(var1, rel=0.05)
    assert np.var(x2) == pytest.approx(var2, rel=0.05)
    cov = float(np.mean(x1 * x2))  # Cov(x(t), x(t+s)) = exp(−s/τ)·Var x(t)
    assert cov == pytest.approx(math.exp(-lag / tau) * var1, abs=5 * math.sqrt(var1 * var2 / n))


def test_gauss_markov_is_stationary_at_sigma_and_seeded():
    a = GaussMarkov(np.random.default_rng(3), 2.0, 2.0, 5000)
    for _ in range(200):  # 100 τ at dt = τ: a step as long as the correlation time stays bounded
        a.step(2.0)
    assert np.std(a.x) == pytest.approx(2.0, rel=0.05)
    b, c = (GaussMarkov(np.random.default_rng(11), 0.7, 5.0, 3) for _ in range(2))
    for _ in range(50):
        assert np.array_equal(b.step(0.02), c.step(0.02))
    off = GaussMarkov(np.random.default_rng(11), 0.0, 5.0, 3)
    assert not off.step(0.02).any()


def test_a_disarmed_vehicle_falls_like_a_stone():
    k = Kinematics(0, 0, -20.0)
    t, impact = 0.0, 0.0
    while not impact:
        impact = k.fall(0.001)
        t += 0.001
    assert t == pytest.approx(math.sqrt(2 * 20 / 9.80665), abs=0.01)
    assert impact == pytest.approx(math.sqrt(2 * 9.80665 * 20), rel=0.01)


# ---------------------------------------------------------------- shaper
def _run_shaper(faults: Faults, n: int = 20000, spacing: float = 0.01, seed: int = 1):
    sh = LinkShaper(np.random.default_rng(seed), "in")
    got = []
    for i in range(n):
        t = i * spacing
        sh.push(i.to_bytes(4, "little"), t, faults)
        got += [(t, int.from_bytes(d, "little")) for d in sh.pop_due(t)]
    got += [(n * spacing + 10, int.from_bytes(d, "little")) for d in sh.pop_due(n * spacing + 10)]
    return sh, got


def test_loss_rate_is_binomial():
    sh, got = _run_shaper(Faults(loss_in=0.2))
    lost = 20000 - len(got)
    sd = math.sqrt(20000 * 0.2 * 0.8)
    assert abs(lost - 4000) < 4 * sd
    assert sh.counters["dropped_loss"] == lost
    # loss_out does not touch the incoming direction
    assert len(_run_shaper(Faults(loss_out=0.9), n=1000)[1]) == 1000


def test_latency_delays_every_datagram_exactly():
    _, got = _run_shaper(Faults(latency_s=0.25), n=1000, spacing=0.125)
    # pop_due runs at push times (multiples of 0.125 s, exact in binary), so a 0.25 s delay is seen 2 pushes later.
    delays = [t - i * 0.125 for t, i in got if t < 100.0]
    assert delays and all(d == pytest.approx(0.25, abs=1e-9) for d in delays)


def test_duplicates_and_reordering_and_blackout():
    _, got = _run_shaper(Faults(duplicate=0.1), n=5000)
    ids = [i for _, i in got]
    dups = len(ids) - len(set(ids))
    assert abs(dups - 500) < 4 * math.sqrt(5000 * 0.1 * 0.9)
    _, got = _run_shaper(Faults(reorder=0.1), n=5000)
    ids = [i for _, i in got]
    assert sorted(ids) == list(range(5000))  # nothing lost
    inversions = sum(1 for a, b in zip(ids, ids[1:]) if b < a)
    assert abs(inversions - 5000 * 0.1 * 0.9) < 100  # a held datagram swaps with the next one (unless that one is held too)
    sh, got = _run_shaper(Faults(blackout=(10.0, 20.0)), n=3000)
    times = [i * 0.01 for _, i in got]
    assert not any(10.0 <= t < 20.0 for t in times) and len(got) == 2000
    assert sh.counters["dropped_blackout"] == 1000


def test_faults_validate_and_windows_parse():
    with pytest.raises(ConfigError):
        Faults(loss_in=1.5)
    with pytest.raises(ConfigError):
        Faults(refuse_arm=-1)
    with pytest.raises(ConfigError):
        Faults(blackout=(5.0, 1.0))
    assert parse_window("1.5,inf", "w") == (1.5, math.inf)
    with pytest.raises(ConfigError):
        parse_window("3", "blackout")


# ----------------------------------------------------------------- codec
def test_codec_sorts_out_bad_frames_and_keeps_good_ones():
    tx, rx = LinkCodec(255, 190), LinkCodec(1, 1)
    good = tx.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    assert rx.decode(bytes(bad_crc)) == []
    assert rx.decode(good[:7]) == []  # truncated: with datagram framing the next datagram starts clean
    msgs = rx.decode(good)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and msgs[0].get_srcSystem() == 255
    assert rx.counters["bad_frames"] == 1 and rx.counters["messages"] == 1
    seqs = [tx.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0))[4] for _ in range(3)]
    assert seqs == [1, 2, 3]  # one sequence number per frame on a link (the first frame had 0)


def test_signing_key_matches_mavproxy_convention():
    import hashlib

    assert signing_key("secret") == hashlib.sha256(b"secret").digest()
    key = signing_key("secret")
    tx, rx = LinkCodec(255, 190, key=key, initial_timestamp=100), LinkCodec(1, 1, key=key)
    assert [m.get_type() for m in rx.decode(tx.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0)))] == ["HEARTBEAT"]
    # A forged frame with a far-future timestamp does not lock the real sender out.
    forged = LinkCodec(255, 190, key=signing_key("nope"), initial_timestamp=10**13).encode(ENC.heartbeat_encode(6, 8, 0, 0, 0))
    assert rx.decode(forged) == []
    assert [m.get_type() for m in rx.decode(tx.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0)))] == ["HEARTBEAT"]
    # A replayed frame (same timestamp) is refused.
    frame = tx.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0))
    assert len(rx.decode(frame)) == 1 and rx.decode(frame) == []


def test_the_sim_s_signing_timestamp_follows_the_clock_so_a_client_started_later_hears_it():
    """The sending side's timestamp was set at start-up and then counted frames: a pymavlink client
    started a minute later (its own timestamp 'now') refused every frame, a new stream more than 60 s
    behind it, and gdm-fly saw no heartbeat."""
    from pymavlink.dialects.v20 import ardupilotmega as m2

    from firmware_sim.mav import SIGNING_EPOCH_UNIX_S

    key = signing_key("secret")
    now = [SIGNING_EPOCH_UNIX_S + 3e8]
    sim = LinkCodec(1, 1, key=key, initial_timestamp=int(3e13), clock=lambda: now[0])
    now[0] += 120.0  # the client starts two minutes after the sim
    client = m2.MAVLink(None)
    client.signing.secret_key, client.signing.timestamp = key, int((now[0] - SIGNING_EPOCH_UNIX_S) * 1e5)
    msgs = client.parse_buffer(sim.encode(ENC.heartbeat_encode(2, 3, 0, 0, 0))) or []
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and client.signing.goodsig_count == 1
    # and the sim's next timestamp is at least what the other end signed with, as ArduPilot's
    peer = LinkCodec(255, 190, key=key, initial_timestamp=int(4e13))
    assert [m.get_type() for m in sim.decode(peer.encode(ENC.heartbeat_encode(6, 8, 0, 0, 0)))] == ["HEARTBEAT"]
    frame = sim.encode(ENC.heartbeat_encode(2, 3, 0, 0, 0))
    assert int.from_bytes(frame[-12:-6], "little") >= int(4e13)


# ---------------------------------------------------------------- config
def test_config_validation_names_the_bad_value():
    with pytest.raises(ConfigError, match="autopilot"):
        SimConfig(autopilot="inav")
    with pytest.raises(ConfigError, match="gas"):
        SimConfig(gas="Z")
    with pytest.raises(ConfigError, match="cell_size_m"):
        SimConfig(cell_size_m=0)
    with pytest.raises(ConfigError, match="start"):
        SimConfig(obstacle=True, start_north_m=-14.0, start_east_m=15.0).world()
    assert SimConfig(gas="D").gas == "neutral"


def test_truth_json_is_strict():
    data = clean({"a": math.nan, "b": [1.23456789, math.inf], "c": np.arange(3), "d": (1, 2)})
    assert data == {"a": None, "b": [1.234568, None], "c": [0, 1, 2], "d": [1, 2]}
    json.dumps(data, allow_nan=False)
