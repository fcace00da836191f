"""Rate-limit repeated warnings per key, counting what was held back."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable


class Throttle:
    """Let one event per key through every ``period_s`` seconds; count the ones held back.

    Thread-safe. ``clock`` returns monotonic seconds (``time.monotonic`` by default; tests pass
    their own).
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic):
        if period_s < 0.0:
            raise ValueError(f"period_s must be >= 0 s, got {period_s}")
        self.period_s = period_s
        self._clock = clock
        self._last: dict[Hashable, float] = {}
        self._held: dict[Hashable, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: Hashable) -> int | None:
        """None when the event for ``key`` is held back; else how many were held back before it."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._held[key] = self._held.get(key, 0) + 1
                return None
            self._last[key] = now
            return self._held.pop(key, 0)
