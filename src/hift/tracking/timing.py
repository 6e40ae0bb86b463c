"""Optional stage timing inside the tracker and its backends (what ``hift bench`` reads).

The tracker and the backends name their stages with ``timer.stage(name)``; by default the timer
is :data:`NO_TIMING`, whose stages cost one attribute lookup and time nothing.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from typing import Dict


class StageTimer:
    """Adds up the wall time spent in each named stage."""

    def __init__(self):
        self.seconds: Dict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start

    def reset(self) -> None:
        self.seconds.clear()


class _NoTiming:
    _nothing = contextlib.nullcontext()

    def stage(self, name: str):
        return self._nothing


NO_TIMING = _NoTiming()
