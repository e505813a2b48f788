"""A flight log is never silently replaced: gdm-fly refuses an existing --log (exit 2, before
connecting, the old log untouched) unless --overwrite; ``{time}`` in --log gives one log per flight."""

import calendar
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gdm_edge.errors import InputFileError
from gdm_edge.flightlog import FlightLogWriter, load, log_path


def fly(*args):
    return subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--dry-run", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture
def model(tiny_onnx):
    return tiny_onnx


def test_time_in_the_path_is_the_start_in_utc():
    assert log_path("logs/flight-{time}.jsonl", 0.0) == Path("logs/flight-19700101T000000Z.jsonl")
    assert log_path("f-{time}.jsonl", 365 * 86400 + 3661.9) == Path("f-19710101T010101Z.jsonl")
    assert log_path("flight.jsonl", 12345.0) == Path("flight.jsonl")


def test_the_writer_creates_exclusively(tmp_path):
    p = tmp_path / "f.jsonl"
    with FlightLogWriter(p) as w:
        w.header(start_unix_s=0.0)
        with pytest.raises(InputFileError, match="exists"):
            FlightLogWriter(p)  # a second writer, even while the first is open
    assert p.read_text().count("\n") == 1


def test_a_second_flight_onto_the_same_log_is_refused_and_the_first_kept(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    first = fly("--model", str(model), "--log", str(log), "--seed", "1", "--json")
    assert first.returncode == 0, first.stderr
    before = log.read_bytes()
    second = fly("--model", str(model), "--log", str(log), "--seed", "2", "--json")
    assert second.returncode == 2
    (line,) = second.stderr.strip().splitlines()
    header, steps, _ = load(log)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(header["start_unix_s"]))
    assert len(steps) == 78 and max(s["step"] for s in steps) == 77 == json.loads(first.stdout)["steps"]
    assert line == (f"gdm-fly: error: {log}: exists (a flight log of 77 steps, started {started}); "
                    "pass another --log (with {time} in it for one log per flight), or --overwrite")
    assert log.read_bytes() == before
    again = fly("--model", str(model), "--log", str(log), "--seed", "2", "--overwrite", "--json")
    assert again.returncode == 0, again.stderr
    header, _, _ = load(log)
    assert header["vehicle"]["seed"] == 2  # the new flight's


def test_time_in_log_gives_each_flight_its_own_file(model, tmp_path):
    t0 = int(time.time())
    p = fly("--model", str(model), "--log", str(tmp_path / "flight-{time}.jsonl"), "--budget", "5", "--json")
    t1 = time.time()
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    (made,) = tmp_path.glob("flight-*.jsonl")
    assert out["log"] == str(made) and f"flight log: {made}" in p.stderr
    m = re.fullmatch(r"flight-(\d{8}T\d{6}Z)\.jsonl", made.name)
    stamp = calendar.timegm(time.strptime(m.group(1), "%Y%m%dT%H%M%SZ"))
    assert t0 <= stamp <= t1
    header, steps, footer = load(made)
    assert len(steps) == 1 + 5 and footer["aborted"] is None  # the start cell, then 5 moves


@pytest.mark.parametrize("name", ["flight.json", "m.onnx", "map.png", "flight.log", "flight.jsonl.bak", "flight",
                                  "flight-{time}", "flight.{time}", "logs/"])
@pytest.mark.parametrize("dry", [True, False])
def test_a_log_not_named_jsonl_is_exit_2_before_anything(model, tmp_path, name, dry):
    """--log took any name: a slip (--log m.onnx, --log map.png, a {time} template that lost its .jsonl)
    was written as JSON lines under it. Now it is refused, one line, exit 2, before a flight connects
    (nobody is on this port: the heartbeat would have been waited for) and with nothing written; an
    existing file of that name is untouched."""
    (tmp_path / "m.onnx").write_bytes(b"mine")  # not the --model: another file the slip would have named
    args = ["--model", str(model), "--log", str(tmp_path / name), "--budget", "3"]
    if dry:
        p = fly(*args)
    else:
        p = subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--connection",
                            f"udpout:127.0.0.1:{_free_udp_port()}", "--heartbeat-wait", "30", *args],
                           capture_output=True, text=True, timeout=20)
    assert p.returncode == 2 and p.stderr.splitlines() == [
        f"gdm-fly: error: invalid --log {str(tmp_path / name)!r}: expected a JSON-lines flight log ending in .jsonl"]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.onnx"] and (tmp_path / "m.onnx").read_bytes() == b"mine"


def test_a_log_ending_in_jsonl_in_any_case_flies(model, tmp_path):
    p = fly("--model", str(model), "--log", str(tmp_path / "FLIGHT-{time}.JSONL"), "--budget", "2")
    assert p.returncode == 0, p.stderr
    (made,) = tmp_path.iterdir()
    assert made.name.startswith("FLIGHT-") and made.suffix == ".JSONL" and load(made)[2]["outcome"] == "completed"


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_flight_that_never_starts_leaves_no_log_and_keeps_the_old_one(model, tmp_path):
    def no_autopilot(log, *extra):
        return subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--connection",
                               f"udpin:127.0.0.1:{_free_udp_port()}", "--model", str(model), "--log", str(log),
                               "--heartbeat-wait", "1", *extra], capture_output=True, text=True, timeout=120)

    log = tmp_path / "flight.jsonl"
    p = no_autopilot(log)
    assert p.returncode == 1 and "no autopilot heartbeat" in p.stderr
    assert not log.exists()  # nothing recorded: no empty file to refuse the retry
    assert fly("--model", str(model), "--log", str(log), "--budget", "3").returncode == 0
    before = log.read_bytes()
    p = no_autopilot(log, "--overwrite")
    assert p.returncode == 1
    assert log.read_bytes() == before  # --overwrite cuts the old log only at the new flight's first record


def test_an_existing_empty_file_is_used_without_overwrite(model, tmp_path):
    log = tmp_path / "flight.jsonl"
    log.touch()
    p = fly("--model", str(model), "--log", str(log), "--budget", "3")
    assert p.returncode == 0, p.stderr
    _, steps, footer = load(log)
    assert len(steps) == 1 + 3 and footer["aborted"] is None


def test_a_log_path_that_is_not_a_regular_file_is_refused_and_left_alone(tmp_path):
    """A directory, a named pipe (as /dev/null is a device) with --overwrite, a path under a file: one
    InputFileError, and nothing replaced (the pipe stays a pipe). They were tracebacks: IsADirectoryError,
    an EINVAL from truncating /dev/null, NotADirectoryError."""
    import os
    import stat

    (tmp_path / "d").mkdir()
    os.mkfifo(tmp_path / "pipe")
    (tmp_path / "afile").write_text("x")
    for path, why in ((tmp_path / "d", "not a regular file"), (tmp_path / "pipe", "not a regular file"),
                      (tmp_path / "afile" / "f.jsonl", "its folder cannot be made")):
        with pytest.raises(InputFileError, match=why):
            FlightLogWriter(path, overwrite=True)
    assert stat.S_ISFIFO(os.stat(tmp_path / "pipe").st_mode) and (tmp_path / "afile").read_text() == "x"


def test_an_existing_log_that_cannot_be_written_is_one_line_not_a_traceback(tmp_path, monkeypatch):
    """A root-owned flight.jsonl from an earlier sudo run, the service now a normal user: the reopen of
    the existing log raised PermissionError past the handler (a traceback, exit 1)."""
    import builtins

    path = tmp_path / "flight.jsonl"
    path.write_text("")
    real_open = builtins.open

    def no_write(file, mode="r", *a, **kw):
        if str(file) == str(path) and "+" in mode:
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, mode, *a, **kw)

    monkeypatch.setattr(builtins, "open", no_write)
    with pytest.raises(InputFileError, match="exists and cannot be written .Permission denied"):
        FlightLogWriter(path, overwrite=True)
    assert path.exists()


def _write_log(path, footer, steps=0):
    with FlightLogWriter(path, overwrite=True) as w:
        w.header(start_unix_s=0.0, grid_size=16)
        w.write("event", event=footer.get("aborted"), detail="why")
        for i in range(steps):
            w.step(step=i, cell=[0, i], action=None, ned=[0.0, 0.0, -5.0], concentration=0.1)
        w.footer(outcome="aborted", detail="why", samples=steps, missing=0, unique_cells=steps, steps=steps, **footer)


def test_the_log_of_a_mission_that_armed_nothing_does_not_block_the_retry(model, tmp_path):
    """gdm-fly without the --signing-key of an autopilot that signs ends no_telemetry before arming,
    and its log (header, event, footer) blocked the same command with the key: "exists (a flight log
    of 0 steps ...) ... or --overwrite". A log whose footer says nothing was armed ("flown": false)
    holds no flight's samples: the retry replaces it (at its first record), as a failed start's
    removed log would have let it."""
    log = tmp_path / "flight.jsonl"
    _write_log(log, {"aborted": "no_telemetry", "landed": True, "flown": False})
    p = fly("--model", str(model), "--log", str(log), "--budget", "3", "--json")
    assert p.returncode == 0, p.stderr
    assert f"{log}: the log of a mission that armed nothing; this one replaces it" in p.stderr
    _, steps, footer = load(log)
    assert len(steps) == 1 + 3 and footer["aborted"] is None and footer["flown"] is True


@pytest.mark.parametrize("footer, steps", [
    ({"aborted": "takeoff_failed", "landed": True, "flown": True}, 0),  # armed, maybe climbed: a flight
    ({"aborted": "no_telemetry", "landed": False}, 0),  # gdm-fly before "flown": nothing says what it was
    ({"aborted": "link_lost", "landed": False, "flown": False}, 2),  # samples: not "nothing armed", whatever it says
])
def test_a_log_of_a_mission_that_armed_is_still_refused(model, tmp_path, footer, steps):
    log = tmp_path / "flight.jsonl"
    _write_log(log, footer, steps)
    before = log.read_bytes()
    p = fly("--model", str(model), "--log", str(log), "--budget", "3")
    assert p.returncode == 2 and f"{log}: exists (a flight log of " in p.stderr and "--overwrite" in p.stderr, p.stderr
    assert log.read_bytes() == before


@pytest.mark.parametrize("flags, named", [
    (["--dry-run", "--gas", "neutrall"], "invalid gas 'neutrall'"),
    (["--dry-run", "--seed", "-1"], "invalid --seed -1"),
    (["--dry-run", "--budget", "0"], "invalid --budget 0"),
    (["--connection", "udpout:no-such-host.invalid:14550"], "a host this machine can resolve"),
])
def test_a_bad_value_is_named_before_an_existing_log_is(model, tmp_path, flags, named):
    """`gdm-fly --dry-run ... --gas neutrall` beside an earlier flight.jsonl (--log's default) said
    "flight.jsonl: exists", and only the retry with another --log named the typo: the log was
    claimed before --gas was read (and before gdm-fly's link resolved a udpout: host). Now every
    input is checked first."""
    first = subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--dry-run", "--model",
                            str(model), "--budget", "2"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0 and (tmp_path / "flight.jsonl").exists(), first.stderr  # the default --log
    before = (tmp_path / "flight.jsonl").read_bytes()
    p = subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--model", str(model),
                        *flags], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert named in line and "exists" not in line, line
    assert (tmp_path / "flight.jsonl").read_bytes() == before


def test_help_gives_the_log_s_default():
    p = subprocess.run([sys.executable, "-c", "from gdm_edge.fly_cli import cli; cli()", "--help"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "(default flight.jsonl;" in " ".join(p.stdout.split()), p.stdout


needs_flock = pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: only the create is exclusive")


@needs_flock
@pytest.mark.parametrize("old", ["never_flown", "empty"])
def test_two_writers_cannot_both_reuse_one_log(tmp_path, old):
    """Two gdm-fly given the same --log, a log of a mission that armed nothing (or an empty file) there:
    both reopened it ("r+", no O_EXCL, no lock), both cut it at their first record, and their records
    interleaved (header B, step 0 of B, step 1 of A); an --overwrite cut a flight in progress. Now
    the second is refused, and the first's log is whole."""
    from gdm_edge.errors import BusyError

    p = tmp_path / "flight.jsonl"
    if old == "empty":
        p.touch()
    else:
        _write_log(p, {"aborted": "no_telemetry", "landed": True, "flown": False})
    with FlightLogWriter(p) as a:
        with pytest.raises(BusyError, match="in use by another gdm-fly"):
            FlightLogWriter(p)  # before a's first record
        a.header(start_unix_s=1.0, who="a")
        with pytest.raises(InputFileError, match="exists"):
            FlightLogWriter(p)  # after it: a flight's log
        with pytest.raises(BusyError, match="in use by another gdm-fly"):
            FlightLogWriter(p, overwrite=True)  # nor is a flight in progress cut by an --overwrite
        a.step(step=0, cell=[0, 0])
        a.step(step=1, cell=[0, 1])
    recs = [json.loads(line) for line in p.read_text().splitlines()]
    assert [r["kind"] for r in recs] == ["header", "step", "step"] and recs[0]["who"] == "a", recs


@needs_flock
def test_a_new_log_is_held_from_its_create(tmp_path):
    """The created (still empty) file counted as "an existing empty file" to a second writer, which
    reused it beside the first."""
    from gdm_edge.errors import BusyError

    p = tmp_path / "flight.jsonl"
    a = FlightLogWriter(p)
    with pytest.raises(BusyError, match="in use by another gdm-fly"):
        FlightLogWriter(p)
    a.close()  # no record: the file it created is removed
    assert not p.exists()
    with FlightLogWriter(p) as b:  # the retry once the first is gone
        b.header(start_unix_s=0.0)
    assert load(p)[0]["start_unix_s"] == 0.0


@needs_flock
def test_a_writer_that_opened_a_log_removed_before_its_lock_opens_the_new_one(tmp_path, monkeypatch):
    """The file a writer opened can be removed (a writer closed before its first record) or replaced
    before it locks it: it then writes the file at the path, not one nobody sees."""
    import gdm_edge.flightlog as fl

    p = tmp_path / "flight.jsonl"
    p.touch()
    real_lock, calls = fl.try_flock, []

    def lock_after_a_replace(f):
        calls.append(1)
        if len(calls) == 1:  # the file opened is swapped for another before the lock
            p.unlink()
            p.touch()
        return real_lock(f)

    monkeypatch.setattr(fl, "try_flock", lock_after_a_replace)
    with FlightLogWriter(p) as w:
        w.header(start_unix_s=0.0)
    assert len(calls) == 2 and load(p)[0]["start_unix_s"] == 0.0
