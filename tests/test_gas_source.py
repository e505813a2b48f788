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


def test_a_cr_only_sensor_is_read_and_a_line_without_end_is_dropped(tmp_path):
    """Many instruments end a line with CR alone: all of it was one line, never split, grown (and
    re-split, quadratically) for the whole flight, and no reading came. A wrong baud rate's garbage,
    which rarely holds a line end, is dropped as one unreadable line at MAX_LINE bytes."""
    from gdm_edge.gas_source import MAX_LINE

    f = tmp_path / "cr.txt"
    f.write_bytes(b"GAS,1.5\rGAS,2.5\r\rGAS,3.5\r" + b"\xf3" * (3 * MAX_LINE) + b"\nGAS,4.5\n")
    src = SerialGasSource(str(f), 9600, clock=lambda: 1.0)
    try:
        assert _wait(lambda: not src._thread.is_alive())
        # the garbage is counted as lines, never read: a NaN "reading" passed the check before arming
        assert [s.value for s in src.readings_since(0.0)] == [1.5, 2.5, 3.5, 4.5] and src.lines >= 5
    finally:
        src.close()


def test_the_rest_of_a_dropped_line_is_no_reading(tmp_path):
    """A line dropped at MAX_LINE in one read: the rest of it, up to its end, came in the next read and was
    taken for a line of its own (here "GAS,3.0", a reading of the garbage's)."""
    from gdm_edge.gas_source import MAX_LINE

    f = tmp_path / "long.txt"
    first = b"GAS," + b"7" * (4096 - 4)  # one os.read of 4096 bytes, no line end in it
    assert len(first) > MAX_LINE
    f.write_bytes(first + b"GAS,3.0\nGAS,4.0\n" + b"8" * (2 * MAX_LINE))  # and a hung-up, over-long last line
    src = SerialGasSource(str(f), 9600, clock=lambda: 1.0)
    try:
        assert _wait(lambda: not src._thread.is_alive())
        assert [s.value for s in src.readings_since(0.0)] == [4.0]
        assert src.lines == 3  # the dropped line, GAS,4.0, the over-long last one
    finally:
        src.close()


def test_a_baud_rate_the_serial_driver_cannot_set_is_refused():
    """termios has no B14400: the port kept its old speed, with no word, and every line came garbled."""
    from gdm_edge.errors import ConfigError
    from gdm_edge.gas_source import parse_gas_source

    master, slave = os.openpty()
    try:  # 250000: neither Linux's termios nor macOS's has it
        with pytest.raises(ConfigError, match="a baud rate this system's serial driver sets"):
            SerialGasSource(os.ttyname(slave), 250000, clock=lambda: 1.0)
        SerialGasSource(os.ttyname(slave), 19200, clock=lambda: 1.0).close()
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(ConfigError, match="baud > 0"):
        parse_gas_source("serial:/dev/ttyUSB0,-9600")
    with pytest.raises(ConfigError, match="a baud rate this system's serial driver sets"):  # before connecting
        parse_gas_source("serial:/dev/ttyUSB0,250000")
    assert parse_gas_source("serial:/dev/ttyUSB0,115200") == ("serial", "/dev/ttyUSB0", 115200)


def test_the_mavlink_source_s_silence_names_what_it_heard():
    """Readings named GAS that were all NaN are "no readable ... GAS", not "no ... named 'GAS'" (which
    its own bracket then contradicted); none at all names what the vehicle does send."""
    from types import SimpleNamespace

    from gdm_edge.gas_source import MavlinkGasSource
    from gdm_edge.mavlink_link import Sample

    def source(readings, heard):
        link = SimpleNamespace(gas_name="GAS", gas_names_heard=set(heard), state=SimpleNamespace(target=(1, 1)),
                               gas_since=lambda t: [Sample(v, i * 0.2) for i, v in enumerate(readings)])
        return MavlinkGasSource(link).describe_silence()

    assert source([math.nan] * 3, {"GAS"}) == ("no readable NAMED_VALUE_FLOAT named 'GAS' from system 1 "
                                               "(its 3 'GAS' readings were all unreadable (NaN: not a plain number))")
    assert source([], {"CH4", "TEMP"}) == ("no NAMED_VALUE_FLOAT named 'GAS' from system 1 "
                                           "(it sends 'CH4', 'TEMP': name one with --gas-name)")
    assert source([], set()) == "no NAMED_VALUE_FLOAT named 'GAS' from system 1 (it sends none)"
