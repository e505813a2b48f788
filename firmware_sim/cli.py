"""``gdm-sim``: run the simulated vehicle on MAVLink links until interrupted (or ``--max-time``).

    gdm-sim --connection udpout:127.0.0.1:14550 --autopilot px4 --gas B --seed 3 \\
            --speedup 10 --truth-out truth.json

Several ``--connection`` (or ``--out``) flags open several links.  A TOML file
(``--config``) may set any ``SimConfig`` field; flags override it.  On exit it
prints a summary (one JSON object with ``--json``) and writes ``--truth-out``.
Exit 0 on a normal stop, 2 on a bad flag or value (one line naming it), 1 if the
loop fails.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import time
from typing import Any

from gdm_edge.cli import (STOP_SIGNALS, ArgumentParser, check_suffix, emit, entry, not_ignored,
                          refuse_an_input_as_output)
from gdm_edge.config import build, load_toml, override
from gdm_edge.errors import ConfigError, GdmError
from gdm_edge.plume import GAS_NAMES

from firmware_sim import truth
from firmware_sim.config import AUTOPILOTS, SimConfig
from firmware_sim.faults import Faults, parse_window
from firmware_sim.mav import signing_key
from firmware_sim.transport import SimRunner

log = logging.getLogger("firmware_sim.cli")  # the same name under python -m


def _pair(text: str | None, name: str) -> tuple[float, float] | None:
    if text is None:
        return None
    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = float(parts[0]), float(parts[1])
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError
    except ValueError:
        raise ConfigError(name, text, "two finite numbers 'A,B'") from None
    return a, b


def _polygon(text: str | None) -> tuple[tuple[float, float], ...] | None:
    if text is None:
        return None
    return tuple(_pair(v, "fence-polygon") for v in text.split(";") if v.strip())  # type: ignore[misc]


def _params(items: list[str] | None) -> tuple[tuple[str, float], ...] | None:
    if not items:
        return None
    out = []
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            out.append((name.strip().upper(), float(value)))
        except ValueError:
            raise ConfigError("param", item, "NAME=VALUE") from None
    return tuple(out)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="gdm-sim", description="A software-in-the-loop MAVLink vehicle (ArduPilot Copter or PX4) over a gas plume.")
    p.add_argument("--connection", "--out", dest="connections", action="append", metavar="URL",
                   help="pymavlink URL: udpout:127.0.0.1:14550, udpin:0.0.0.0:14550, tcpin:0.0.0.0:5760, "
                        "or a serial DEVICE,BAUD such as /dev/ttyUSB0,921600 (repeatable)")
    p.add_argument("--autopilot", choices=AUTOPILOTS, help="behave like ArduPilot Copter (default) or PX4")
    p.add_argument("--gas", help="plume class: " + ", ".join(GAS_NAMES) + " or A-F (default neutral)")
    p.add_argument("--seed", type=int, help="seed of the plume and of every random stream (default 0)")
    p.add_argument("--obstacle", action="store_true", default=None, help="place the 3x2 obstacle block (solid)")
    p.add_argument("--grid-size", type=int, help="grid side l (default 16)")
    p.add_argument("--cell-size", type=float, help="cell side in metres (default 2)")
    p.add_argument("--heading", type=float, help="compass direction of the grid's UP axis, degrees (default 0)")
    p.add_argument("--origin", help="NED 'NORTH,EAST' of cell (0,0)'s centre (default 0,0 = home)")
    p.add_argument("--altitude", type=float, help="flight altitude of the grid mapping, m (recorded; default 5)")
    p.add_argument("--start", help="boot position NED 'NORTH,EAST' (default 0,0)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--max-time", type=float, help="stop after this many simulated seconds")
    p.add_argument("--truth-out", metavar="FILE.json",
                   help="write the ground truth here on exit, a .json file (an existing non-empty file, or one another "
                        "gdm-sim still holds, is refused: exit 2)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --truth-out, if it is a gdm-sim truth file (any other file is refused)")
    p.add_argument("--signing-key", metavar="PASSPHRASE", help="MAVLink 2 signing: ignore unsigned frames, sign ours")
    p.add_argument("--config", metavar="FILE.toml", help="SimConfig fields from a TOML file (flags override)")
    p.add_argument("--json", action="store_true", help="print one JSON object on exit")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="autopilot parameter at boot (repeatable; replaces the --config params entry of its name only)")

    s = p.add_argument_group("physics and sensors")
    s.add_argument("--wind", help="steady wind drift 'NORTH,EAST' m/s")
    s.add_argument("--gust", type=float, help="gust standard deviation, m/s")
    s.add_argument("--gps-noise", type=float, help="position-estimate error standard deviation, m")
    s.add_argument("--estimate-offset", type=float, metavar="M",
                   help="constant error of the estimate's down axis, m: LOCAL_POSITION_NED z on the ground (default 0)")
    s.add_argument("--gas-rate", type=float, help="GAS message rate, Hz (default 5)")
    s.add_argument("--gas-noise", type=float, help="GAS noise standard deviation")
    s.add_argument("--gas-lag", type=float, help="GAS first-order time constant, s")
    s.add_argument("--range-max", type=float, help="rangefinder maximum range, m (default 10, at most 655.33)")
    s.add_argument("--estimate-ready", type=float, help="seconds until GPS fix / position estimate (default 2)")
    s.add_argument("--mav-type", help="the HEARTBEAT's vehicle type, a MAV_TYPE name (default QUADROTOR; the "
                                      "physics stay a multicopter's)")
    s.add_argument("--fence-polygon", help="geofence polygon 'N,E;N,E;N,E...' in local NED metres")

    f = p.add_argument_group("faults (times in simulated seconds; windows 'START,END')")
    f.add_argument("--loss-in", type=float, default=0.0, help="probability a datagram to the vehicle is lost")
    f.add_argument("--loss-out", type=float, default=0.0, help="probability a datagram from the vehicle is lost")
    f.add_argument("--latency", type=float, default=0.0, help="added one-way delay, s")
    f.add_argument("--jitter", type=float, default=0.0, help="uniform extra delay up to this, s")
    f.add_argument("--duplicate", type=float, default=0.0, help="probability a datagram is delivered twice")
    f.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is swapped with the next")
    f.add_argument("--blackout", help="window with no traffic either way")
    f.add_argument("--refuse-arm", type=int, default=0, help="refuse the first N arm commands")
    f.add_argument("--ignore-mode-changes", type=int, default=0, help="ACK but ignore the first N mode changes")
    f.add_argument("--drop-acks", type=int, default=0, help="drop the first N COMMAND_ACKs")
    f.add_argument("--drop-acks-command", type=int, default=0,
                   help="with --drop-acks: only the ACKs of this MAV_CMD id (e.g. 22, NAV_TAKEOFF)")
    f.add_argument("--lose-commands", type=int, default=0,
                   help="lose the first N commands on the way in (they do not act and get no ACK)")
    f.add_argument("--lose-commands-command", type=int, default=0,
                   help="with --lose-commands: only the commands of this MAV_CMD id (e.g. 21, NAV_LAND)")
    f.add_argument("--ack-loss", type=float, default=0.0, help="probability a COMMAND_ACK is dropped")
    f.add_argument("--no-home", action="store_true", help="never send HOME_POSITION")
    f.add_argument("--stale-home", type=float, default=0.0, metavar="M",
                   help="the home set before arming lies M metres below the ground the vehicle arms on (an "
                        "estimate that drifted while disarmed); arming resets it")
    f.add_argument("--gas-nan", help="window in which GAS reads NaN")
    f.add_argument("--gas-dropout", help="window in which GAS is not sent")
    f.add_argument("--range-nan", help="window in which the rangefinders report unknown")
    f.add_argument("--range-dropout", help="window in which the rangefinders are not sent")
    return p


def config_from(args: Any) -> SimConfig:
    cfg = SimConfig()
    if args.config:
        cfg = build(SimConfig, load_toml(args.config))
    origin = _pair(args.origin, "origin")
    start = _pair(args.start, "start")
    wind = _pair(args.wind, "wind")
    updates = {
        "autopilot": args.autopilot,
        "gas": args.gas,
        "seed": args.seed,
        "obstacle": args.obstacle,
        "grid_size": args.grid_size,
        "cell_size_m": args.cell_size,
        "heading_deg": args.heading,
        "origin_north_m": origin[0] if origin else None,
        "origin_east_m": origin[1] if origin else None,
        "altitude_m": args.altitude,
        "start_north_m": start[0] if start else None,
        "start_east_m": start[1] if start else None,
        "wind_north_m_s": wind[0] if wind else None,
        "wind_east_m_s": wind[1] if wind else None,
        "wind_gust_m_s": args.gust,
        "gps_noise_m": args.gps_noise,
        "estimate_offset_down_m": args.estimate_offset,
        "gas_rate_hz": args.gas_rate,
        "gas_noise_std": args.gas_noise,
        "gas_lag_s": args.gas_lag,
        "range_max_m": args.range_max,
        "estimate_ready_s": args.estimate_ready,
        "mav_type": args.mav_type,
        "fence_polygon": _polygon(args.fence_polygon),
        "params": _merged_params(cfg.params, _params(args.param)),
    }
    return override(cfg, updates)


def _merged_params(base: tuple[tuple[str, float], ...], flags: tuple[tuple[str, float], ...] | None):
    """The config's ``params`` with each --param laid over the entry of its name (one --param replaced them all)."""
    if flags is None:
        return None
    return tuple({**dict(base), **dict(flags)}.items())


def faults_from(args: Any) -> Faults:
    def w(text: str | None, name: str):
        return parse_window(text, name) if text is not None else None

    return Faults(
        loss_in=args.loss_in, loss_out=args.loss_out, latency_s=args.latency, jitter_s=args.jitter,
        duplicate=args.duplicate, reorder=args.reorder, blackout=w(args.blackout, "blackout"),
        refuse_arm=args.refuse_arm, ignore_mode_changes=args.ignore_mode_changes, drop_acks=args.drop_acks,
        drop_acks_command=args.drop_acks_command, lose_commands=args.lose_commands,
        lose_commands_command=args.lose_commands_command,
        ack_loss=args.ack_loss, no_home=args.no_home, stale_home_m=args.stale_home, gas_nan=w(args.gas_nan, "gas-nan"),
        gas_dropout=w(args.gas_dropout, "gas-dropout"), range_nan=w(args.range_nan, "range-nan"),
        range_dropout=w(args.range_dropout, "range-dropout"),
    )


def _human(r: dict[str, Any]) -> str:
    lines = [
        f"gdm-sim: {r['autopilot']} flew {r['sim_time_s']:.1f} simulated s in {r['wall_s']:.1f} s "
        f"({len(r['connections'])} link(s))",
        f"  commands {r['commands']}, crashes {r['crashes']}, fence breaches {r['fence_breaches']}, "
        f"failsafes {r['failsafes']}, bad frames {r['bad_frames']}, signature rejected {r['signature_rejected']}",
    ]
    if r["truth"]:
        lines.append(f"  truth: {r['truth']}")
    return "\n".join(lines)


def _keep_truth(runner: SimRunner, path: str) -> bool:
    """Write the truth of a flight whose loop failed (its ``events`` end with ``loop_failed``): what the
    client commanded up to the failure is not reproducible from the seed, and releasing the claim lost it.
    False (the claim then released) where it cannot be serialised or written."""
    try:
        runner.write_truth(path)
    except Exception as e:  # a truth state the failure left unsound: nothing half-written replaces the claim
        log.warning("the truth could not be written after the failure (%s)", e)
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.connections:  # it said "invalid connection None"
        parser.error("the following arguments are required: --connection URL (or --out URL; e.g. "
                     "udpin:127.0.0.1:14550, which gdm-fly --connection udpout:127.0.0.1:14550 flies)")
    if args.max_time is not None and not (math.isfinite(args.max_time) and args.max_time > 0):
        raise ConfigError("max-time", args.max_time, "a number of seconds > 0")
    config = config_from(args)
    faults = faults_from(args)
    key = signing_key(args.signing_key) if args.signing_key else None
    if args.truth_out:
        refuse_an_input_as_output([("--truth-out", args.truth_out)], [("--config", args.config)])
        check_suffix("--truth-out", args.truth_out, [".json"])
    claim = truth.reserve(args.truth_out, args.overwrite) if args.truth_out else None  # held to the exit
    try:
        return _fly(args, config, faults, key)
    finally:
        if claim is not None:  # the empty file it created goes if no truth replaced it: any start that failed
            claim.close()


def _fly(args: Any, config: SimConfig, faults: Faults, key: bytes | None) -> int:
    """The run, its --truth-out claimed (``main``): the links opened, the loop, the truth written."""
    try:
        runner = SimRunner(config, args.connections, speedup=args.speedup, faults=faults, key=key, max_time_s=args.max_time)
    except (OSError, OverflowError) as e:  # OverflowError: a port past 65535, which the socket refuses
        raise ConfigError("connection", ",".join(args.connections), f"a URL this machine can open ({e})") from e
    # SIGTERM (kill, a service manager) and SIGHUP (its terminal or ssh session gone) stop the run as
    # Ctrl-C does, so the truth is written; a SIGHUP already ignored (nohup) stays ignored
    previous = {sig: signal.signal(sig, lambda *_: runner.stop()) for sig in not_ignored(STOP_SIGNALS)}
    log.info("%s vehicle on %s (speedup %g, seed %d)", config.autopilot, ", ".join(args.connections), args.speedup, config.seed)
    t0 = time.monotonic()
    try:
        runner.run()
    except KeyboardInterrupt:
        log.info("interrupted; stopping")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        runner.close()
    if runner.error is not None:
        kept = bool(args.truth_out) and _keep_truth(runner, args.truth_out)
        raise GdmError(f"simulator loop failed: {runner.error}"
                       + (f" (the truth up to it: {args.truth_out})" if kept else "")) from runner.error
    if args.truth_out:
        runner.write_truth(args.truth_out)
    record = runner.truth()
    c = record["counters"]
    result = {
        "autopilot": config.autopilot,
        "connections": args.connections,
        "seed": config.seed,
        "gas": config.gas,
        "sim_time_s": runner.ap.t,
        "wall_s": time.monotonic() - t0,
        "commands": len(record["commands"]),
        "crashes": len(record["crashes"]),
        "fence_breaches": len(record["fence_breaches"]),
        "failsafes": len(record["failsafes"]),
        "bad_frames": int(c.get("bad_frames", 0)),
        "signature_rejected": int(c.get("signature_rejected", 0)),
        "truth": args.truth_out,
    }
    emit(result, args.json, _human)
    return 0


cli = entry(main, "gdm-sim")

if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli())
