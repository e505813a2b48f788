"""``flight.jsonl``: one JSON object per line, flushed and fsynced per record.

First a header (``"kind": "header"``: model, grid mapping, vehicle, start
time), then one ``"kind": "step"`` record per step (step, cell, action, NED
position, concentration or null when missing, time), with ``"kind": "event"`` records between
them (``airborne``; ``autopilot_text``: each STATUSTEXT of the autopilot, its severity and text;
an abort before take-off), then a footer
(``"kind": "footer"``: outcome). A process killed mid-mission leaves every
record up to the last sample readable; the reader tolerates a truncated last
line.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterator

from gdm_edge.errors import InputFileError

FORMAT = "gdm-edge/flight-log/1"


def _clean(v: Any) -> Any:
    """JSON has no NaN: non-finite numbers become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


class FlightLogWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", encoding="utf-8")
        self.closed = False

    def write(self, kind: str, **fields: Any) -> None:
        if self.closed:
            raise ValueError("flight log is closed")
        line = json.dumps(_clean({"kind": kind, **fields}), allow_nan=False)
        self._f.write(line + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def header(self, **fields: Any) -> None:
        self.write("header", format=FORMAT, **fields)

    def step(self, **fields: Any) -> None:
        self.write("step", **fields)

    def footer(self, **fields: Any) -> None:
        self.write("footer", **fields)

    def close(self) -> None:
        if not self.closed:
            self._f.close()
            self.closed = True

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                return  # the write that was cut short
            raise InputFileError(p, f"line {i + 1} is not JSON ({e.msg})") from e
        if not isinstance(rec, dict) or "kind" not in rec:
            raise InputFileError(p, f"line {i + 1} is not a flight-log record")
        yield rec


def load(path: str | Path) -> tuple[dict | None, list[dict], dict | None]:
    """(header, step records, footer or None if the flight did not finish)."""
    header, steps, footer = None, [], None
    for rec in read_records(path):
        if rec["kind"] == "header":
            header = rec
        elif rec["kind"] == "step":
            steps.append(rec)
        elif rec["kind"] == "footer":
            footer = rec
    if header is None:
        raise InputFileError(path, "no header record: not a gdm-fly log")
    return header, steps, footer
