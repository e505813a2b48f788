"""``gdm_edge.cli.signals_interrupt``: SIGTERM / SIGHUP as Ctrl-C, nohup respected, handlers restored;
``stop_with_parent``: a child stopped when its parent dies."""

import contextlib
import os
import signal
import subprocess
import sys
import time

import pytest

from gdm_edge.cli import raise_if_stopped, signals_interrupt


def test_a_signal_in_the_block_raises_keyboardinterrupt_naming_it_and_the_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt) as e:
        with signals_interrupt(signal.SIGTERM, signal.SIGHUP):
            assert signal.getsignal(signal.SIGTERM) is not before
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler's exception ends the sleep at once
            pytest.fail("SIGTERM did not raise")
    assert str(e.value) == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_stop_whose_keyboardinterrupt_was_swallowed_is_raised_again_at_the_next_step():
    """A C extension that checks for signals runs the handler and may clear its KeyboardInterrupt: a
    SIGTERMed export then finished and exited 0. raise_if_stopped raises it again, and only in the block."""
    with pytest.raises(KeyboardInterrupt) as e:
        with signals_interrupt(signal.SIGTERM, signal.SIGHUP):
            raise_if_stopped()  # nothing taken yet: nothing raised
            try:
                os.kill(os.getpid(), signal.SIGHUP)
                time.sleep(5)
            except KeyboardInterrupt:
                pass  # swallowed, as such an extension does
            raise_if_stopped()
            pytest.fail("the swallowed SIGHUP was not raised again")
    assert str(e.value) == "SIGHUP"
    raise_if_stopped()  # outside a block: nothing pending, whatever the last block took
    with signals_interrupt(signal.SIGTERM):
        raise_if_stopped()  # a new block starts with none


def test_an_ignored_signal_stays_ignored():
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        with signals_interrupt(signal.SIGTERM, signal.SIGHUP):
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)  # ignored: nothing raised
            time.sleep(0.05)
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, previous)


def test_stop_signals_and_not_ignored():
    from gdm_edge.cli import STOP_SIGNALS, not_ignored

    assert STOP_SIGNALS == (signal.SIGTERM, signal.SIGHUP)
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        assert not_ignored(STOP_SIGNALS) == (signal.SIGTERM,)
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert not_ignored(STOP_SIGNALS) == STOP_SIGNALS


WATCHED = """
import signal, sys, time
from pathlib import Path
import gdm_edge.cli as c
got = []
signal.signal(signal.SIGTERM, lambda *_: got.append(1))
if sys.argv[2] == "poll":  # as on a POSIX system without prctl
    c._parent_death_signal = lambda: False
c.stop_with_parent(int(sys.argv[1]))
Path(sys.argv[3] + ".ready").write_text("")
deadline = time.monotonic() + 60
while not got and time.monotonic() < deadline:
    time.sleep(0.05)
time.sleep(1)  # time for any further signal
Path(sys.argv[3]).write_text(str(len(got)))
"""

# the parent: threads alive (as gdm-demo's sim relay) when it is killed, its child started from the main thread
PARENT = """
import os, subprocess, sys, threading, time
for _ in range(3):
    threading.Thread(target=time.sleep, args=(600,), daemon=True).start()
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], str(os.getpid()), *sys.argv[2:]], start_new_session=True)
print(child.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX: no watch on Windows")
@pytest.mark.parametrize("how", ["prctl", "poll"])
def test_a_child_that_watches_its_parent_gets_one_sigterm_when_the_parent_is_killed(tmp_path, how):
    """gdm-demo's steps: a SIGKILL of gdm-demo left them running. Linux's parent-death signal comes once
    for each of the parent's threads as they end (a second SIGTERM is gdm-fly's "stop waiting for the
    landing"): one SIGTERM comes of it."""
    if how == "prctl" and not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    result = tmp_path / "got"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, WATCHED, how, str(result)], stdout=subprocess.PIPE,
                              text=True)
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 60
        while not result.with_suffix(".ready").exists():
            assert time.monotonic() < deadline and parent.poll() is None
            time.sleep(0.05)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        while not result.exists():  # a hang guard: the child writes it 1 s after its first SIGTERM
            assert time.monotonic() < deadline + 60, "no SIGTERM came to the child"
            time.sleep(0.05)
        assert result.read_text() == "1"
    finally:
        parent.kill()
        parent.wait()
        with contextlib.suppress(OSError, NameError):
            os.kill(child, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_child_whose_parent_ended_before_its_watch_was_set_ends_at_once():
    """The parent-death signal is set in the child: a parent killed before that sends none (the child has a
    new parent by then), so the child ends by itself, as that SIGTERM would have ended it."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    p = subprocess.run([sys.executable, "-c", f"from gdm_edge.cli import stop_with_parent; stop_with_parent({gone.pid}); "
                        "import time; time.sleep(60)"], timeout=50)
    assert p.returncode == 128 + signal.SIGTERM
