"""The serial gas sensor reader (gdm_edge.gas_source) on a pseudo-terminal and a file."""

from __future__ import annotations

import logging
import math
import os
import time

import pytest

from gdm_edge.gas_source import SerialGasSource, parse_line


@pytest.mark.parametrize("line, value", [
    ("GAS,1.5", 1.5), ("2", 2.0), ("GAS, 3e-2\r", 0.03), ("gas,.5", 0.5), ("-1", -1.0),
    ("TEMP,21.0", None), ("", None),
    ("GAS,1_5", math.nan),  # float() reads 15.0: a garbled line that would pass as a plausible reading
    ("GAS,nan", math.nan), ("GAS,inf", math.nan), ("GAS,ERR", math.nan), ("GAS,1.5.2", math.nan),
])
def test_parse_line_takes_decimal_readings_only(line, value):
    got = parse_line(line)
    assert (got is None and value is None) or (math.isnan(got) and math.isnan(value)) or got == value


def _wait(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not pred():
        time.sleep(0.01)
    return pred()


def test_a_hung_up_sensor_stops_the_reader_and_says_so(caplog):
    """The far end of the line closes (a USB adapter unplugged): the device reads EIO, or nothing,
    for ever. The reader keeps what came, the last line without its newline too, warns once and ends
    (before, it spun a core for the rest of the flight, silently)."""
    master, slave = os.openpty()
    src = SerialGasSource(os.ttyname(slave), 115200, clock=lambda: 7.0)
    os.close(slave)
    try:
        with caplog.at_level(logging.WARNING, logger="gdm_edge.gas_source"):
            os.write(master, b"GAS,1.5\nGAS,2.5\n")
            assert _wait(lambda: len(src.readings_since(0.0)) == 2)
            os.close(master)
            assert _wait(lambda: not src._thread.is_alive())
        assert [s.value for s in src.readings_since(0.0)] == [1.5, 2.5] and src.closed_reason
        assert sum("no more readings" in r.message for r in caplog.records) == 1
    finally:
        src.close()


def test_a_file_is_read_to_its_end_last_line_included(tmp_path):
    f = tmp_path / "gas.txt"
    f.write_bytes(b"GAS,1.5\r\nTEMP,20\nGAS,2.5\nGAS,3.5")  # no newline after the last reading
    src = SerialGasSource(str(f), 9600, clock=lambda: 1.0)
    try:
        assert _wait(lambda: not src._thread.is_alive())
        assert [s.value for s in src.readings_since(0.0)] == [1.5, 2.5, 3.5]
        assert src.closed_reason == "end of file"
    finally:
        src.close()
