"""Ctrl-C (SIGINT) and SIGTERM as a flag a loop polls at its safe points.

The recorder stops at a message boundary so its MCAP chunk is never half-written
(``raise_at_once=False``). Training stops at once, as Ctrl-C should, but polls the flag at each
epoch boundary too: a KeyboardInterrupt raised while a finaliser runs (``__del__``, a weakref
callback) is printed as "Exception ignored" and lost, and the run would go on for its remaining
epochs.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterable

__all__ = ["InterruptFlag", "deferred_interrupt"]


class InterruptFlag:
    """Set by ``deferred_interrupt``'s handler: the name of the signal that asked to stop."""

    def __init__(self):
        self.requested: str | None = None

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt(f"stopped by {self.requested}")


@contextlib.contextmanager
def deferred_interrupt(signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM), *, raise_at_once: bool = False):
    """Turn the first of ``signals`` into a flag the caller polls between steps (a second signal
    raises at once); with ``raise_at_once`` the first raises KeyboardInterrupt too, and the flag
    catches the case where that exception was swallowed. SIGTERM is worth including where
    cleanup matters: its default kills the process without running ``finally``. The previous
    handlers are restored on exit; outside the main thread (no signal handling) it does nothing."""
    flag = InterruptFlag()

    def handler(signum, frame):
        name = signal.Signals(signum).name
        if flag.requested:
            raise KeyboardInterrupt(f"second signal {name}")
        flag.requested = name
        if raise_at_once:
            raise KeyboardInterrupt(name)

    previous = {}
    try:
        for s in signals:
            previous[s] = signal.signal(s, handler)
    except ValueError:  # not the main thread: signals cannot be handled here
        pass
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
