"""``flight.jsonl``: one JSON object per line, flushed and fsynced per record.

First a header (``"kind": "header"``: model, grid mapping, vehicle, start
time), then one ``"kind": "step"`` record per step (step, cell, action, NED
position, concentration or null when missing, time), with ``"kind": "event"`` records between
them (``airborne``; ``autopilot_text``: each STATUSTEXT of the autopilot, its severity and text;
an abort before take-off; ``disarm``: the one sent after an arm accepted but never seen), then a footer
(``"kind": "footer"``: outcome, ``aborted``, ``detail``, ``landed``: the vehicle is down and disarmed
as far as gdm-fly knows, ``flown``: gdm-fly armed it, or may have: the autopilot accepted its arm
command). A process killed mid-mission leaves every record up to the last sample readable; the
reader tolerates a truncated last line.

A log whose mission armed nothing (footer ``"flown": false``, no step) records only why: it is no
flight's samples, and the retry with the same ``--log`` replaces it without ``--overwrite``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Iterator

from gdm_edge.cli import file_head, is_open_at, json_format, refuse_to_replace, try_flock
from gdm_edge.errors import BusyError, GdmError, InputFileError

FORMAT = "gdm-edge/flight-log/1"
SUFFIX = ".jsonl"  # JSON lines: gdm-fly's --log ends in it
log = logging.getLogger(__name__)


def _clean(v: Any) -> Any:
    """JSON has no NaN: non-finite numbers become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


TIME_FIELD = "{time}"  # in a --log path: the flight's start, UTC (flight-{time}.jsonl)


def log_path(template: str | Path, t_unix_s: float) -> Path:
    """``template`` with ``{time}`` replaced by ``t_unix_s`` as ``20261217T065800Z`` (UTC, to the
    second): one new log per flight for a companion computer's service, whose command line is fixed."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_unix_s))
    return Path(str(template).replace(TIME_FIELD, stamp))


def is_flight_log(path: str | Path) -> bool:
    """Whether ``path`` begins as a gdm-fly log: the header record, with its ``format``, on the first line
    (a log cut short by a crashed flight has it too: it is written, and fsynced, before anything else)."""
    return (json_format(file_head(path)) or "").startswith(FORMAT.rsplit("/", 1)[0] + "/")


class FlightLogWriter:
    """Creates ``path`` and writes records to it. An existing log is another flight's samples and is
    refused (InputFileError) unless ``overwrite``; a file that is no flight log (``is_flight_log``: a model,
    a truth file, notes) is refused even then, saying what it seems to be. The create is exclusive (``O_EXCL``), and the writer
    holds an exclusive ``flock`` on the file it writes until it is closed, so two gdm-fly processes
    given the same path cannot both write it, a reused file (below) included: the second is refused
    (BusyError) and writes nothing. A writer closed before its first record (no heartbeat, a refused
    arm before the header) leaves nothing behind: the file it created is removed, and an old log it
    was to replace stays as it was (it is cut at the first record, not at the open). An existing
    empty file holds nothing and is simply reused, and so is a log of a mission that armed nothing
    (``never_flown``), as that log is replaced: at the first record. Where the OS has no ``flock``
    (Windows) only the create is exclusive."""

    def __init__(self, path: str | Path, overwrite: bool = False):
        self.path = Path(path)
        self.records = 0
        if self.path.exists() and not self.path.is_file():  # a directory, /dev/null, a pipe: never replaced
            raise InputFileError(self.path, "not a regular file; pass a file path as --log")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # under a file, no permission
            raise InputFileError(self.path, f"its folder cannot be made ({e.strerror or e})") from None
        for _ in range(_OPEN_TRIES):
            try:
                self._f = open(self.path, "x", encoding="utf-8")
                self._created = True
            except FileExistsError:
                try:  # an existing log this user may not write (a root-owned one from an earlier sudo run)
                    self._refuse_unless_replaceable(overwrite)  # first: "exists", not "cannot be written"
                    self._f = open(self.path, "r+", encoding="utf-8")
                except FileNotFoundError:  # removed since (a writer closed before its first record)
                    continue
                except OSError as e:
                    raise InputFileError(self.path, f"exists and cannot be written ({e.strerror or e})") from None
                self._created = False
            except OSError as e:  # a directory, no permission
                raise InputFileError(self.path, e.strerror or str(e)) from None
            if try_flock(self._f) is False:  # another gdm-fly writes it (its new log, or the one it reuses)
                self._f.close()  # not removed, even if created here: the other writer has it
                raise BusyError(self.path, "another gdm-fly writing its flight log there")
            if is_open_at(self._f, self.path):
                break
            self._f.close()  # removed or replaced between the open and the lock: open what is there now
        else:
            raise BusyError(self.path, "other gdm-fly processes, replacing it as this one opens it")
        if not self._created:
            try:  # again, now that no other gdm-fly can write it: it may have written a flight meanwhile
                self._refuse_unless_replaceable(overwrite, announce=True)
            except InputFileError:
                self._f.close()
                raise
        self.closed = False

    def _refuse_unless_replaceable(self, overwrite: bool, announce: bool = False) -> None:
        """InputFileError unless the existing ``path`` may be replaced: ``overwrite``, an empty file,
        or a log of a mission that armed nothing (said once on stderr, with ``announce``)."""
        if self.path.stat().st_size == 0:
            return
        if overwrite or not never_flown(self.path):  # another flight's samples, or a file of another kind
            refuse_to_replace(self.path, "--log", overwrite, "a flight log", is_flight_log, _describe,
                              f" (with {TIME_FIELD} in it for one log per flight)")
            return
        if announce:
            log.info("%s: the log of a mission that armed nothing; this one replaces it", self.path)

    def write(self, kind: str, **fields: Any) -> None:
        if self.closed:
            raise ValueError("flight log is closed")
        line = json.dumps(_clean({"kind": kind, **fields}), allow_nan=False)
        if self.records == 0 and not self._created:
            self._f.truncate(0)  # the old log goes only now that there is a flight to replace it
        self._f.write(line + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        self.records += 1

    def header(self, **fields: Any) -> None:
        self.write("header", format=FORMAT, **fields)

    def step(self, **fields: Any) -> None:
        self.write("step", **fields)

    def footer(self, **fields: Any) -> None:
        self.write("footer", **fields)

    def close(self) -> None:
        if not self.closed:
            if self.records == 0 and self._created:  # removed while still locked: no other writer has it yet
                self.path.unlink(missing_ok=True)
            self._f.close()
            self.closed = True

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_OPEN_TRIES = 5


def read_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """Records in order; a truncated (unparseable) *last* line is skipped, any other bad line is an error."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(p, "flight log not found")
    lines = p.read_text(encoding="utf-8", errors="replace").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    for i, line in enumerate(lines):
        try:
            rec = json.loads(line)
        except (ValueError, RecursionError) as e:  # JSONDecodeError; an integer of > 4300 digits; deep nesting
            if i == len(lines) - 1:
                return  # the write that was cut short
            why = e.msg if isinstance(e, json.JSONDecodeError) else str(e).split(";")[0][:80]
            raise InputFileError(p, f"line {i + 1} is not JSON ({why})") from e
        if not isinstance(rec, dict) or "kind" not in rec:
            raise InputFileError(p, f"line {i + 1} is not a flight-log record")
        yield rec


def load(path: str | Path) -> tuple[dict | None, list[dict], dict | None]:
    """(header, step records, footer or None if the flight did not finish)."""
    header, steps, footer, n = None, [], None, 0
    for n, rec in enumerate(read_records(path), 1):
        if rec["kind"] == "header":
            header = rec
        elif rec["kind"] == "step":
            steps.append(rec)
        elif rec["kind"] == "footer":
            footer = rec
    if header is None:
        if n == 0 and _a_cut_header(Path(path)):  # read_records skipped it, as it skips any cut last line
            raise InputFileError(path, "its header line is cut short: gdm-fly was killed as it began the log, "
                                 "before anything was flown")
        raise InputFileError(path, "no header record: not a gdm-fly log")
    return header, steps, footer


_HEADER_START = json.dumps({"kind": "header"})[:-1]  # '{"kind": "header"', as FlightLog.write begins it


def _a_cut_header(p: Path) -> bool:
    """Whether ``p`` holds one unfinished line that begins as a header does (or is the start of that)."""
    try:
        text = p.read_text(encoding="utf-8", errors="replace").rstrip()
    except OSError:
        return False
    return bool(text) and "\n" not in text and (text.startswith(_HEADER_START) or _HEADER_START.startswith(text))


def never_flown(path: str | Path) -> bool:
    """Whether ``path`` is a flight log of a mission that armed nothing (its footer's ``flown`` is
    false and it holds no step): only why the mission stopped (no telemetry, no gas reading ...),
    nothing a retry's log would lose. A log of gdm-fly before the ``flown`` field is not one."""
    try:
        recs = list(read_records(path))
    except (GdmError, OSError, ValueError):
        return False
    return (bool(recs) and recs[0].get("kind") == "header" and recs[-1].get("kind") == "footer"
            and recs[-1].get("flown") is False and not any(r.get("kind") == "step" for r in recs))


def _describe(path: Path) -> str:
    """What an existing log holds, for the refusal: ``a flight log of 77 steps, started 2026-12-17 06:58 UTC``."""
    try:
        recs = list(read_records(path))
    except (GdmError, OSError, ValueError):
        return "not a readable flight log"
    if not recs or recs[0].get("kind") != "header":
        return "not a flight log"
    steps = max((int(r.get("step", 0)) for r in recs if r.get("kind") == "step" and isinstance(r.get("step"), int)),
                default=0)  # the moves, as gdm-fly and gdm-map count them (step 0 is the start cell's sample)
    t0 = recs[0].get("start_unix_s")
    when = f", started {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(t0))}" if isinstance(t0, (int, float)) else ""
    return f"a flight log of {steps} step{'s' * (steps != 1)}{when}"
