"""``gdm_edge.cli.signals_interrupt``: SIGTERM / SIGHUP as Ctrl-C, nohup respected, handlers restored."""

import os
import signal
import time

import pytest

from gdm_edge.cli import signals_interrupt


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
