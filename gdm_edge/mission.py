"""The mission loop: policy steps → cells → setpoints → gas samples → flight log.

Each step builds the observation with the shared encoder, masks moves that
are off-grid, outside the geofence or blocked by an obstacle reported one
cell ahead, asks the policy, flies to the cell, samples gas, and appends the
record to the flight log (flushed and fsynced) before the next move.

Outcomes (``MissionResult.aborted``): None (completed), ``link_lost``,
``pilot_takeover``, ``autopilot_failsafe`` (the mode changed while the autopilot reports a
failsafe: it has the vehicle; gdm-fly yields as for a pilot), ``setpoint_unreachable``,
``no_valid_move``, ``disarmed`` (the vehicle disarmed in the air: a kill switch, a force-disarm, a
crash; nothing more is sent), ``not_landed`` (the landing or RTL at the end was not confirmed by a
disarm within the land timeout), ``battery_low`` (the charge fell below the reserve: the vehicle lands;
before take-off: no take-off),
``arm_refused`` / ``mode_refused`` / ``takeoff_failed`` (before flight), ``no_telemetry`` (before
flight: no position stream, or no stream request acknowledged on a link the autopilot ignores),
``already_armed`` / ``unsupported_vehicle`` (no multirotor or helicopter) / ``no_gas_readings`` (no
reading of the gas's name before arming): nothing is armed, ``interrupted``
(Ctrl-C, SIGTERM, SIGHUP), ``internal_error`` (an unexpected exception: logged in the
footer, then raised once the vehicle is down).  Whenever the vehicle is armed at the end — a take-off that
failed or was interrupted after arming included — it is landed (or RTL) first; an arm the autopilot
accepted that no HEARTBEAT then showed (a lossy link: it may be armed on the ground) is sent a disarm
that is not forced, which autopilots refuse in the air.
``MissionResult.flown`` (the footer's ``flown``) says whether gdm-fly armed the vehicle at all, or may
have (an arm the autopilot accepted counts, even when no HEARTBEAT then says armed); a
mission that did not left it where it was, so ``landed`` is then true unless the vehicle reports
itself armed (``already_armed``: someone else's flight, perhaps in the air).
A missing gas sample is logged as null and encoded like an unvisited
concentration (0): it never reaches the policy as a number.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from gdm_edge.cli import raise_if_stopped
from gdm_edge.errors import ConfigError
from gdm_edge.grid import ACTION_NAMES, Grid
from gdm_edge.mapping import GridMapping
from gdm_edge.mavlink_link import CommandFailed, LinkLost
from gdm_edge.observation import encode_observation
from gdm_edge.vehicle import AutopilotFailsafe, BatteryLow, Disarmed, NotFlown, PilotTakeover

log = logging.getLogger(__name__)

#: Moves between progress lines on stderr (and the last move).
PROGRESS_EVERY = 10


class FenceViolation(RuntimeError):
    """A setpoint outside the geofence was about to be sent (a bug: it is never sent)."""


@dataclass
class Fence:
    """Grid bounds plus a margin, in (row, col) cell units."""

    size: int
    margin_cells: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.margin_cells) and self.margin_cells >= 0):  # NaN would contain nothing
            raise ConfigError("--fence-margin", self.margin_cells, "a number of cells >= 0")

    def contains_rowcol(self, r: float, c: float) -> bool:
        lo, hi = -self.margin_cells, self.size - 1 + self.margin_cells
        return lo <= r <= hi and lo <= c <= hi


@dataclass
class MissionResult:
    samples: int
    missing: int
    unique_cells: int
    aborted: str | None
    landed: bool
    steps: int
    flown: bool = True
    """gdm-fly armed the vehicle or may have (it took off, or the autopilot accepted the arm command,
    whether or not its HEARTBEAT then said armed); False: the mission ended before that, and nothing
    gdm-fly did can have it armed or airborne."""


class Mission:
    def __init__(self, vehicle, policy, grid: Grid, mapping: GridMapping, budget: int, start_cell, flight_log,
                 fence: Fence | None = None, origin_given: bool = False):
        self.vehicle, self.policy, self.grid = vehicle, policy, grid
        self.mapping, self.budget, self.start = mapping, budget, grid.check_start(start_cell)
        self.log, self.fence = flight_log, fence or Fence(grid.size)
        self.origin_given = origin_given
        self.visited = np.zeros((grid.size, grid.size), dtype=bool)
        self.sensed = np.full((grid.size, grid.size), np.nan)
        self.samples = self.missing = self.steps = 0
        self.step_overhead_s: list[float] = []

    def _setpoint(self, cell) -> tuple[float, float, float]:
        r, c = cell
        if not (self.grid.in_bounds(cell) and self.fence.contains_rowcol(r, c)):
            raise FenceViolation(f"cell {cell} is outside the geofence")
        n, e, d = self.mapping.cell_to_ned(r, c)
        rr, cc = self.mapping.ned_to_rowcol(n, e)
        if not self.fence.contains_rowcol(rr, cc):
            raise FenceViolation(f"setpoint {n:.2f},{e:.2f} is outside the geofence")
        return n, e, d

    def _record(self, step: int, cell, action: int | None, conc: float | None, n_readings: int) -> None:
        # counted before the record's write, as the samples are: a Ctrl-C landing in its fsync (the
        # record on disk, the exception raised after) then leaves the footer's counts equal to the log's
        self.steps = step
        self.visited[cell] = True
        if conc is None:
            self.missing += 1
        else:
            self.samples += 1
            if math.isnan(self.sensed[cell]):
                self.sensed[cell] = conc
        self._log_messages()
        n, e, d = self.vehicle.position()
        self.log.step(step=step, cell=list(cell), action=None if action is None else ACTION_NAMES[action],
                      ned=[n, e, d], concentration=conc, readings=n_readings, battery_pct=self.vehicle.battery_pct(),
                      t_vehicle_s=self.vehicle.vehicle_time(), t_unix_s=time.time())

    def _fly_to(self, cell, yaw: float, sp: tuple[float, float, float] | None = None) -> None:
        """Fly to a cell; one retry, then _Unreachable."""
        sp = sp or self._setpoint(cell)
        if not self.vehicle.goto(*sp, yaw):
            log.warning("setpoint %s not reached; retrying once", cell)
            if not self.vehicle.goto(*sp, yaw):
                raise _Unreachable(cell)

    def valid_moves(self, cell) -> np.ndarray:
        valid = self.grid.valid_actions(cell)
        for a in range(4):
            t = self.grid.target(cell, a)
            if valid[a] and not self.fence.contains_rowcol(*t):
                valid[a] = False
        return valid & ~self.vehicle.blocked_by_obstacle(self.mapping.cell_size_m)

    def run(self) -> MissionResult:
        v = self.vehicle
        aborted, landed, detail = None, False, None
        error: Exception | None = None
        try:
            try:
                origin = v.prepare()
            except NotFlown as e:  # before anything was armed: not ours to land either
                log.error("%s", e)
                self.log.write("event", event=e.outcome, detail=str(e))
                return self._end(e.outcome, False, str(e), flown=False)
            except (CommandFailed, BatteryLow) as e:
                aborted = "battery_low" if isinstance(e, BatteryLow) else \
                    {"arm": "arm_refused", "takeoff": "takeoff_failed", "stream": "no_telemetry"}.get(
                        e.command.split()[0], "mode_refused")
                detail = str(e)
                log.error("%s: %s", "during take-off" if v.armed else "before take-off", e)
                self.log.write("event", event=aborted, detail=detail)
            else:
                aborted = self._fly(origin)
        except BatteryLow as e:
            aborted, detail = "battery_low", str(e)
            log.error("%s: ending the mission", e)
            self.log.write("event", event=aborted, detail=detail)
        except _Unreachable as e:
            aborted = "setpoint_unreachable"
            log.error("cell %s not reached after a retry: holding, then %s", e.cell, v.cfg.end_action if hasattr(v, "cfg") else "land")
            v.hold()
        except LinkLost as e:
            log.error("link lost: %s; no more commands, the autopilot's failsafe has the vehicle", e)
            _stop(v)
            return self._end("link_lost", False, str(e))
        except PilotTakeover as e:
            log.error("%s", e)
            _stop(v)
            return self._end(_takeover_reason(e), False, str(e))
        except Disarmed as e:
            log.error("%s", e)
            _stop(v)
            return self._end("disarmed", e.on_ground, str(e))
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM / SIGHUP (gdm-fly's handlers raise it, naming the signal)
            aborted, detail = "interrupted", (str(e) or None)
            log.warning("interrupted%s: ending the mission", f" by {detail}" if detail else "")
        except Exception as e:  # a bug (a FenceViolation, the policy failing ...): land first, then let it show
            error, aborted, detail = e, "internal_error", f"{type(e).__name__}: {e}"
            log.error("unexpected %s in flight; landing before it is raised", detail)
        # Whatever armed the vehicle lands it: the end of the mission, an abort in flight, and also a
        # take-off that failed or was interrupted after arming (a stalled climb, PX4's OFFBOARD refused at
        # altitude, Ctrl-C during the climb), which would otherwise leave it hovering uncommanded.
        flown = bool(v.flown or v.armed)  # before the landing disarms it
        if v.armed:
            try:
                landed = v.finish()
                if not landed:  # still armed: hovering, or an RTL still on its way; exit 0 would say "done"
                    how = v.cfg.end_action if hasattr(v, "cfg") else "land"
                    detail = (f"{detail}; " if detail else "") + (
                        f"not landed and disarmed {getattr(v, 'landing_wait_s', 0.0):.0f} s after the {how} command, "
                        f"the last {v.cfg.land_timeout_s:.0f} s without coming lower"
                        f"{' or closer to home' if how == 'rtl' else ''} "
                        "(--land-timeout); gdm-fly stops waiting: watch the vehicle")
                    log.error("%s", detail)
                    aborted = aborted or "not_landed"
            except (LinkLost, PilotTakeover) as e:
                aborted, detail = aborted or ("link_lost" if isinstance(e, LinkLost) else _takeover_reason(e)), str(e)
            except KeyboardInterrupt:
                log.error("interrupted again while landing: gdm-fly stops waiting; watch the vehicle")
                aborted, detail = aborted or "interrupted", "interrupted again while landing"
        elif getattr(v, "arm_unseen", False):
            # the arm was accepted but no HEARTBEAT said armed (a lossy link): nothing to land, yet it may sit
            # armed on the ground, props spinning. A disarm that is not forced is refused in the air: safe to send
            try:
                said = v.disarm_unseen()
            except KeyboardInterrupt:
                said, aborted = "a disarm (not forced) was sent, then interrupted: watch the vehicle", aborted or "interrupted"
            log.error("the arm was accepted but never seen in a HEARTBEAT: %s", said)
            self.log.write("event", event="disarm", forced=False, detail=said)
            detail = (f"{detail}; " if detail else "") + said
        res = self._end(aborted, landed, detail, flown)
        if error is not None:
            raise error
        return res

    def _fly(self, origin: tuple[float, float, float]) -> str | None:
        """The mission from the take-off point: the start cell, then ``budget`` policy steps.
        Returns the abort reason (None when the budget is flown)."""
        v = self.vehicle
        yaw = math.radians(self.mapping.yaw_deg())
        cell = self.start
        if not self.origin_given:  # the start cell is where the vehicle took off
            n0, e0, _ = origin
            sn, se, _ = self.mapping.with_origin(0.0, 0.0).cell_to_ned(*self.start)
            self.mapping = self.mapping.with_origin(n0 - sn, e0 - se)
        # The altitude is above the ground the vehicle took off from, not above the local frame's origin:
        # that lies wherever the estimator set it (a first GPS fix down the hill, baro drift), and
        # "down = -altitude" there could put the whole grid a few metres up, or underground.
        ground = getattr(v, "ground_down_m", None)
        if ground is not None:
            self.mapping = replace(self.mapping, ground_down_m=float(ground))
        self.log.write("event", event="airborne", mapping=asdict(self.mapping), origin_ned=list(origin))
        self._fly_to(cell, yaw)
        conc, k = v.sample_gas()
        self._record(0, cell, None, conc, k)
        for step in range(1, self.budget + 1):
            t0 = time.perf_counter()
            raise_if_stopped()  # a SIGTERM whose KeyboardInterrupt a C extension swallowed still lands it
            v.guard()
            if v.battery_low():
                raise BatteryLow(v.battery_message())
            valid = self.valid_moves(cell)
            if not valid.any():
                return "no_valid_move"
            obs = encode_observation(self.grid.size, cell, self.visited, np.nan_to_num(self.sensed, nan=0.0),
                                     self.policy.conc_scale)
            a = int(self.policy.act(obs, valid))
            target = self.grid.target(cell, a)
            sp = self._setpoint(target)  # raises before anything outside the fence is sent
            self.step_overhead_s.append(time.perf_counter() - t0)
            self._fly_to(target, yaw, sp)
            cell = target
            conc, k = v.sample_gas()
            self._record(step, cell, a, conc, k)
            if step % PROGRESS_EVERY == 0 or step == self.budget:  # a real flight runs for minutes
                log.info("move %d of %d: cell (%d, %d); %d samples, %d missing, %d cells", step, self.budget,
                         cell[0], cell[1], self.samples, self.missing, int(self.visited.sum()))
        return None

    def _log_messages(self) -> None:
        """The autopilot's STATUSTEXTs since the last record, as events (its warnings and failsafes
        in the log beside the samples they came with)."""
        for m in self.vehicle.take_messages():
            self.log.write("event", event="autopilot_text", severity=m.severity_name, text=m.text,
                           t_vehicle_s=m.t_vehicle_s)

    def _end(self, aborted: str | None, landed: bool, detail: str | None, flown: bool | None = None) -> MissionResult:
        v = self.vehicle
        if flown is None:
            flown = bool(v.flown or v.armed)
        if not flown:  # nothing armed by gdm-fly: the vehicle is on the ground, unless it says it is armed
            landed = not v.armed
        self._log_messages()
        res = MissionResult(self.samples, self.missing, int(self.visited.sum()), aborted, landed, self.steps, flown)
        self.log.footer(outcome="completed" if aborted is None else "aborted", aborted=aborted, detail=detail,
                        landed=landed, flown=flown, samples=res.samples, missing=res.missing,
                        unique_cells=res.unique_cells, steps=res.steps, t_vehicle_s=v.vehicle_time(),
                        t_unix_s=time.time())
        return res


class _Unreachable(Exception):
    def __init__(self, cell):
        self.cell = cell


def _takeover_reason(e: PilotTakeover) -> str:
    return "autopilot_failsafe" if isinstance(e, AutopilotFailsafe) else "pilot_takeover"


def _stop(v) -> None:
    link = getattr(v, "link", None)
    if link is not None:
        link.stop_commanding()
