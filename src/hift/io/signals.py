"""Ending a long run well when the user stops it (Ctrl-C, ``kill``).

:class:`StopRequest` turns the first SIGINT or SIGTERM into a request that the run checks
between units of work (frames, steps), so that it stops at a boundary with everything before it
complete; a second signal interrupts at once (:class:`Interrupted`), for a run stuck inside one
unit (a stalled stream).
"""

from __future__ import annotations

import signal
import threading
from typing import Optional

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


class Interrupted(KeyboardInterrupt):
    """A second stop signal: raised where it arrives. ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopRequest:
    """``with StopRequest() as stop:`` ... ``if stop.requested: break``.

    Outside the main thread (where handlers cannot be installed) it never requests a stop and
    signals keep their usual effect.
    """

    def __init__(self, signals=(signal.SIGINT, signal.SIGTERM)):
        self.signals = tuple(signals)
        self.signum: Optional[int] = None
        self._previous = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.signum, 128 + int(self.signum or 0))

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise Interrupted(signum)
        self.signum = signum

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for number in self.signals:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc):
        for number, previous in self._previous.items():
            signal.signal(number, previous)
        self._previous.clear()
        return False
