"""``gdm-fly``: fly an exported GDM-Net policy over MAVLink (ArduPilot or PX4), logging every gas sample.

Everything is validated before a single byte goes to the vehicle: the
connection string, the model against the grid, the start cell, the cell size.
Exit 0 when the mission completed, 1 when it was aborted (the log footer and
the JSON say why), 2 on bad input.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

from gdm_edge import __version__
from gdm_edge.cli import (STOP_SIGNALS, ArgumentParser, check_seed, check_suffix, emit, entry,
                          refuse_an_input_as_output, signals_interrupt)
from gdm_edge.errors import ConfigError
from gdm_edge.flightlog import SUFFIX, FlightLogWriter, log_path
from gdm_edge.grid import Grid, Obstacle, parse_cell
from gdm_edge.mapping import MAX_ALTITUDE_M, MAX_ORIGIN_M, GridMapping
from gdm_edge.meta import flight_differences, meta_obstacle
from gdm_edge.mission import Fence, Mission
from gdm_edge.policy import Policy
from gdm_edge.vehicle import DryRunVehicle, FlightConfig

log = logging.getLogger("gdm-fly")

FLIGHT_ONLY = ("--connection", "--autopilot", "--signing-key", "--source-system", "--target-system", "--link-timeout",
               "--heartbeat-wait", "--end", "--battery-reserve", "--dwell", "--arrival-tolerance", "--arrival-timeout",
               "--land-timeout", "--gas-source", "--gas-name", "--gas-wait")
"""Flags only a flight reads: the link, the autopilot's commands and waits, the real gas sensor. A dry run
teleports on the simulated plume and would ignore them (refused with --dry-run). The grid's placement
(--cell-size, --heading, --origin, --altitude) is the dry run's too: its log's positions."""


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="gdm-fly", description=__doc__)
    p.add_argument("--connection", help="pymavlink URL: udp:|udpin:|udpout:|tcp:HOST:PORT or DEVICE,BAUD")
    p.add_argument("--model", required=True, help="model.onnx from gdm-export")
    p.add_argument("--budget", type=int, default=77, help="moves (default 77)")
    p.add_argument("--grid-size", type=int, default=16, help="grid side the runtime expects (the model must match)")
    p.add_argument("--cell-size", type=float, default=2.0, help="cell side in metres (default 2)")
    p.add_argument("--altitude", type=float, default=5.0, help="flight altitude above take-off, m (default 5)")
    p.add_argument("--heading", type=float, default=0.0, help="compass heading of the grid's UP axis, deg (default 0)")
    p.add_argument("--origin", help="N,E of cell (0,0)'s centre in local NED (default: the start cell is at the take-off point)")
    p.add_argument("--start-cell", default="0,0", help="start cell I,J (default 0,0)")
    p.add_argument("--obstacle", action="store_true",
                   help="the grid has the obstacle block the model was trained with (default layout: 3x2 at row 6, col 7); "
                        "never entered")
    p.add_argument("--fence-margin", type=float, default=0.5, help="geofence = grid bounds plus this many cells")
    p.add_argument("--log", default="flight.jsonl",
                   help="flight log, a .jsonl name (default flight.jsonl; JSON lines, fsynced per sample); {time} in "
                        "it becomes the start, UTC (flight-{time}.jsonl: one log per flight); an existing log is refused")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --log, if it is a flight log (any other file is refused)")
    p.add_argument("--autopilot", choices=["ardupilot", "px4"], help="override the autopilot detected from HEARTBEAT")
    p.add_argument("--signing-key", help="MAVLink 2 signing passphrase (key = sha256(passphrase))")
    p.add_argument("--end", choices=["land", "rtl"], default="land", help="how the mission ends (and Ctrl-C)")
    p.add_argument("--battery-reserve", type=float, default=25.0,
                   help="percent charge: no take-off below it, and the mission lands when the charge falls below it "
                        "(default 25; 0 off)")
    p.add_argument("--dwell", type=float, default=1.0, help="gas sampling per cell, vehicle seconds")
    p.add_argument("--arrival-tolerance", type=float, default=0.4,
                   help="metres from a cell's setpoint that count as arrived (the autopilot's estimate; default 0.4: "
                        "0.9 with 2 m cells for a plain GPS whose estimate wanders; below half a cell)")
    p.add_argument("--arrival-timeout", type=float, default=20.0,
                   help="vehicle seconds the flight to a cell may go without coming 0.5 m closer; then it is "
                        "retried once, then the mission holds and lands (default 20)")
    p.add_argument("--land-timeout", type=float, default=90.0,
                   help="vehicle seconds the landing (or RTL) at the end may go without coming 0.5 m lower or "
                        "closer to home; then gdm-fly stops waiting for the disarm and exits 1 (default 90)")
    p.add_argument("--link-timeout", type=float, default=3.0, help="seconds without autopilot heartbeat = link lost")
    p.add_argument("--heartbeat-wait", type=float, default=15.0, help="seconds to wait for the first autopilot heartbeat")
    p.add_argument("--source-system", type=int, default=1, help="our MAVLink system id (component is 191)")
    p.add_argument("--target-system", type=int,
                   help="the vehicle's MAVLink system id, where the link carries several autopilots (default: the "
                        "first one heard; the others' messages are ignored)")
    p.add_argument("--gas-source", default="mavlink",
                   help="'mavlink' (NAMED_VALUE_FLOAT --gas-name) or 'serial:DEVICE[,BAUD]' (line protocol, see docs/flight.md)")
    p.add_argument("--gas-name", default="GAS",
                   help="NAMED_VALUE_FLOAT name (at most 10 characters) / serial line key, either case (default GAS)")
    p.add_argument("--gas-wait", type=float, default=5.0,
                   help="vehicle seconds to wait before arming for a first reading of --gas-name: with none, nothing "
                        "is armed (default 5; 0: no check, for a sensor powered only once armed)")
    p.add_argument("--dry-run", action="store_true",
                   help="fly the policy on the simulated grid, no MAVLink (a flight's flags, --connection and the "
                        "like, are refused)")
    p.add_argument("--gas", help="with --dry-run only: the simulated gas type (default neutral)")
    p.add_argument("--seed", type=int, help="with --dry-run only: the simulated plume's seed (default 0)")
    p.add_argument("--json", action="store_true")
    return p


def given(parser: ArgumentParser, argv: list[str] | None) -> set[str]:
    """The dests of the flags given on the command line (an abbreviation too, and a flag given its default
    value): the parse again with every default suppressed, so that no default says anything."""
    import argparse

    for action in parser._actions:
        action.default = argparse.SUPPRESS
    return set(vars(parser.parse_args(argv)))


def human(r: dict) -> str:
    s = f"{r['samples']} samples over {r['unique_cells']} cells; log {r['log']}"
    if r["aborted"]:
        return s + f"\nABORTED: {r['aborted']}" + ("" if r["flown"] else " (gdm-fly armed nothing)")
    return s + "\ncompleted" + (", landed" if r["landed"] else "")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    # -- validate everything before any byte goes to the vehicle ------------
    # (and before the log is created: a bad value is named, not an existing log)
    if not a.dry_run:
        if not a.connection:
            parser.error("the following arguments are required: --connection (a pymavlink URL or a serial "
                         "DEVICE,BAUD), or --dry-run")
        for flag, value, what in (("--gas", a.gas, "gas type"), ("--seed", a.seed, "plume's seed")):
            if value is not None:  # a flight samples the real gas: the value would be ignored
                parser.error(f"argument {flag}: only with --dry-run (the simulated {what}; a flight samples "
                             "the real gas)")
    else:
        explicit = given(build_parser(), argv)
        flags = [f for f in FLIGHT_ONLY if f[2:].replace("-", "_") in explicit]
        if flags:  # the reverse of --gas and --seed: the dry run would go on without them, as if they held
            many = len(flags) > 1
            parser.error(f"argument{'s' if many else ''} {', '.join(flags)}: not with --dry-run "
                         f"({'flight settings' if many else 'a flight setting'}: a dry run flies no vehicle and "
                         f"would ignore {'them' if many else 'it'})")
        from gdm_edge.plume import parse_gas

        gas = parse_gas("neutral" if a.gas is None else a.gas)
        seed = 0 if a.seed is None else a.seed
        check_seed("--seed", seed)
    # named as what it holds: a slip (--log model.onnx, --log map.png) is refused before anything is flown or
    # written. {time} holds no dot, nor does the time it becomes: the template's suffix is the log's
    check_suffix("--log", a.log, [SUFFIX], "a JSON-lines flight log")
    if a.budget <= 0:
        raise ConfigError("--budget", a.budget, "an integer > 0")
    if not 0 < a.altitude <= MAX_ALTITUDE_M:  # NaN fails too
        raise ConfigError("--altitude", a.altitude, f"metres above take-off in (0, {MAX_ALTITUDE_M:g}]")
    for flag, v in (("--arrival-timeout", a.arrival_timeout), ("--land-timeout", a.land_timeout), ("--dwell", a.dwell),
                    ("--link-timeout", a.link_timeout), ("--heartbeat-wait", a.heartbeat_wait)):
        if not (math.isfinite(v) and v > 0):  # NaN never ends a wait; 0 or less ends it before any reading
            raise ConfigError(flag, v, "a number of seconds > 0")
    if not (math.isfinite(a.gas_wait) and a.gas_wait >= 0):
        raise ConfigError("--gas-wait", a.gas_wait, "a number of seconds >= 0 (0: no check)")
    if not 0 <= a.battery_reserve < 100:  # NaN fails too
        raise ConfigError("--battery-reserve", a.battery_reserve, "a percentage in [0, 100)")
    for flag, sysid in (("--source-system", a.source_system), ("--target-system", a.target_system)):
        if sysid is not None and not 1 <= sysid <= 255:
            raise ConfigError(flag, sysid, "a MAVLink system id, 1..255")
    mapping = GridMapping(cell_size_m=a.cell_size, heading_deg=a.heading, altitude_m=a.altitude)
    if not a.dry_run and not (math.isfinite(a.arrival_tolerance) and 0 < a.arrival_tolerance < a.cell_size / 2):
        # half a cell or more: "arrived" could be over the neighbouring cell, its sample taken for this one's.
        # A dry run teleports (and refuses the flag): its default must not refuse a small --cell-size
        raise ConfigError("--arrival-tolerance", a.arrival_tolerance, f"metres in (0, {a.cell_size / 2:g}): under half "
                          "of --cell-size")
    origin_given = a.origin is not None
    if origin_given:
        try:
            n0, e0 = (float(x) for x in a.origin.split(","))
        except ValueError:
            n0 = e0 = math.nan
        if not (abs(n0) <= MAX_ORIGIN_M and abs(e0) <= MAX_ORIGIN_M):  # NaN fails too
            raise ConfigError("--origin", a.origin, f"two numbers N,E in metres, each within ±{MAX_ORIGIN_M:g}")
        mapping = mapping.with_origin(n0, e0)
    policy = Policy.load(a.model, grid_size=a.grid_size)
    # --obstacle declares the block the model was trained with (its layout is in the metadata)
    grid = Grid(a.grid_size, (meta_obstacle(policy.meta) if policy.meta.get("obstacle") else Obstacle()) if a.obstacle else None)
    start = grid.check_start(parse_cell(a.start_cell, "--start-cell"))
    fence = Fence(grid.size, a.fence_margin)
    for line in flight_differences(policy.meta, a.obstacle, start, a.budget):
        log.warning("%s", line)
    if policy.parity is None:
        log.warning("%s carries no parity proof (gdm-export writes one, with a digest of the file): nothing "
                    "vouches for these weights", a.model)
    elif "sha256" not in policy.parity:  # Policy.load checks the file against the digest when there is one
        log.warning("%s: its parity proof predates gdm-export's digest of the file (2026-12-22), so a change "
                    "since its export would go unseen: export it again", a.model)
    from gdm_edge.mavlink_link import check_connection

    from gdm_edge.gas_source import parse_gas_source

    gas_kind, gas_dev, gas_baud = parse_gas_source(a.gas_source)
    if gas_kind == "mavlink" and not (0 < len(a.gas_name) <= 10 and a.gas_name.isascii() and a.gas_name.isprintable()):
        # NAMED_VALUE_FLOAT's name is char[10]: a longer name arrives cut (CH4_PPM_RAW as CH4_PPM_RA) and never matches
        raise ConfigError("--gas-name", a.gas_name, "a NAMED_VALUE_FLOAT name: 1 to 10 printable ASCII characters")
    if gas_kind == "serial" and not (a.gas_name.strip() and "," not in a.gas_name):
        raise ConfigError("--gas-name", a.gas_name, "a serial line's key: not blank, no comma")
    if not a.dry_run:
        check_connection(a.connection)  # an unresolvable udpout: host too, before the log is created
    cfg = FlightConfig(altitude_m=a.altitude, dwell_s=a.dwell, arrival_timeout_s=a.arrival_timeout, end_action=a.end,
                       battery_reserve_pct=a.battery_reserve, yaw_deg=mapping.yaw_deg(), land_timeout_s=a.land_timeout,
                       gas_wait_s=a.gas_wait, arrival_tolerance_m=a.arrival_tolerance)

    # -- fly -------------------------------------------------------------------
    log_file = log_path(a.log, time.time())
    refuse_an_input_as_output([("--log", log_file)], [("--model", a.model)])
    writer = FlightLogWriter(log_file, overwrite=a.overwrite)
    # SIGTERM (a service manager's stop) and SIGHUP (a dropped ssh session) end the flight as Ctrl-C
    # does, landing the vehicle, instead of killing gdm-fly and leaving the vehicle uncommanded
    with signals_interrupt(*STOP_SIGNALS):
        link = gas_source = None
        try:
            if a.dry_run:
                from gdm_edge.env import episode_rng
                from gdm_edge.plume import PlumeConfig, sample_plume

                plume = sample_plume(episode_rng(seed), gas, grid, PlumeConfig())
                vehicle = DryRunVehicle(plume, grid, mapping, cfg)
                vehicle_desc = {"kind": "dry-run", "gas": plume.gas, "seed": seed}
            else:
                from gdm_edge.mavlink_link import MavLink
                from gdm_edge.vehicle import MavVehicle

                link = MavLink(a.connection, source_system=a.source_system, signing=a.signing_key,
                               link_timeout_s=a.link_timeout, gas_name=a.gas_name,
                               target_system=a.target_system).start()
                kind = link.wait_heartbeat(a.heartbeat_wait)
                others = [] if a.target_system is not None else link.other_autopilots()
                if others:  # two vehicles on one link: flying the one heard first could be flying the wrong one
                    raise ConfigError("--target-system", None, f"one of the vehicles on {a.connection}: systems "
                                      f"{', '.join(map(str, sorted([link.state.target[0], *others])))} (gdm-fly does "
                                      "not pick one of several)")
                rtt = link.measure_rtt()  # before any command, so a slow link's first ACKs are waited for
                log.info("link round trip: %s", "no TIMESYNC answer" if rtt is None else f"{1e3 * rtt:.0f} ms")
                if a.autopilot:
                    link.state.autopilot = kind = a.autopilot
                if gas_kind == "serial":
                    from gdm_edge.gas_source import SerialGasSource

                    gas_source = SerialGasSource(gas_dev, gas_baud, lambda: link.state.t_vehicle_s, a.gas_name)
                vehicle = MavVehicle(link, cfg, gas_source)
                vehicle_desc = {"kind": kind, "target": list(link.state.target), "connection": a.connection,
                                "rtt_ms": None if rtt is None else round(1e3 * rtt, 1)}
            log.info("vehicle: %s", vehicle_desc)
            log.info("flight log: %s", log_file)  # named once there is a flight to log (a failed link leaves none)
            writer.header(model=str(Path(a.model).resolve()), model_meta=policy.meta, model_parity=policy.parity,
                          mapping=mapping.__dict__,
                          grid_size=grid.size, obstacle=a.obstacle,
                          obstacle_cells=[list(c) for c in grid.obstacle.cells()] if grid.obstacle else [],
                          start_cell=list(start), budget=a.budget,
                          vehicle=vehicle_desc, flight=cfg.__dict__, package_version=__version__, start_unix_s=time.time())
            mission = Mission(vehicle, policy, grid, mapping, a.budget, start, writer,
                              fence, origin_given=origin_given)
            res = mission.run()
        finally:
            writer.close()
            if link is not None:
                link.close()
            if gas_source is not None:
                gas_source.close()
    oh = sorted(mission.step_overhead_s)
    out = {"samples": res.samples, "missing": res.missing, "unique_cells": res.unique_cells, "aborted": res.aborted,
           "landed": res.landed, "flown": res.flown, "steps": res.steps, "log": str(log_file),
           "step_overhead_ms_p50": 1e3 * oh[len(oh) // 2] if oh else None}
    emit(out, a.json, human)
    return 0 if res.aborted is None else 1


cli = entry(main, "gdm-fly")
