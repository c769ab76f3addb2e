"""Ctrl-C as a flag: the recorder defers it to a safe point; training raises at once and the
flag re-raises a KeyboardInterrupt that a finaliser swallowed."""

from __future__ import annotations

import signal

import pytest

from msvf_rl.training.interrupts import deferred_interrupt


def _swallowing_finaliser():
    try:
        signal.raise_signal(signal.SIGINT)  # the handler runs here, synchronously
    except KeyboardInterrupt:
        pass  # what Python does with an exception raised in __del__: printed and dropped


def test_training_interrupt_raises_at_once_and_again_at_the_next_check_if_swallowed():
    before = signal.getsignal(signal.SIGINT)
    with deferred_interrupt((signal.SIGINT,), raise_at_once=True) as flag:
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is before  # restored on the way out
    with deferred_interrupt((signal.SIGINT,), raise_at_once=True) as flag:
        _swallowing_finaliser()
        with pytest.raises(KeyboardInterrupt, match="stopped by SIGINT"):
            flag.check()


def test_recording_interrupt_waits_for_the_check_and_a_second_signal_raises():
    with deferred_interrupt((signal.SIGINT,)) as flag:
        signal.raise_signal(signal.SIGINT)  # deferred: nothing raised here
        assert flag.requested == "SIGINT"
        with pytest.raises(KeyboardInterrupt, match="second signal SIGINT"):
            signal.raise_signal(signal.SIGINT)
        with pytest.raises(KeyboardInterrupt, match="stopped by SIGINT"):
            flag.check()
