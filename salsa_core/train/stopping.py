"""Stopping a training run early and cleanly: a wall-clock limit, SIGINT (Ctrl-C) or SIGTERM.

The trainer asks :meth:`TrainingStop.reason` after every optimisation step. Once it names a
reason, the run writes a resumable checkpoint (mid-subset if need be) and returns; ``salsa train
--resume`` then continues exactly where it stopped. This is what a cluster job with a time limit,
a preempted node (SIGTERM) or a user's Ctrl-C needs: at most one step's work is lost.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

logger = logging.getLogger(__name__)

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TrainingStop:
    """When a training run should stop before the end of its schedule.

    Args:
        time_limit_s: stop once this many seconds (wall clock) have passed since this object was
            made; None = no limit.
    """

    def __init__(self, time_limit_s: float | None = None) -> None:
        if time_limit_s is not None and time_limit_s < 0:
            raise ValueError(f"time limit {time_limit_s} s is negative; give seconds >= 0, or none for no limit")
        self.time_limit_s = time_limit_s
        self._start = time.monotonic()
        self._signal: str | None = None

    def reason(self) -> str | None:
        """Why the run should stop now (a signal received, or the time limit passed), or None."""
        if self._signal is not None:
            return f"{self._signal} received"
        if self.time_limit_s is not None and time.monotonic() - self._start >= self.time_limit_s:
            return f"time limit of {self.time_limit_s:g} s reached"
        return None

    @contextmanager
    def signals_caught(self) -> Iterator[None]:
        """Within this block, SIGINT and SIGTERM ask the run to stop after its current step.

        A second such signal acts as it did before the block (Ctrl-C raises KeyboardInterrupt,
        SIGTERM ends the process), for a run that must end at once. Outside the main thread,
        where Python cannot install handlers, signals are left alone.
        """
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {number: signal.getsignal(number) for number in _SIGNALS}

        def handle(number: int, _frame: object) -> None:
            self._signal = signal.Signals(number).name
            logger.warning(
                "%s: training stops after this step and writes a resumable checkpoint (salsa train --resume continues it); "
                "send it again to stop at once without one",
                self._signal,
            )
            for restored, handler in previous.items():
                signal.signal(restored, handler)

        for number in _SIGNALS:
            signal.signal(number, handle)
        try:
            yield
        finally:
            for number, handler in previous.items():
                signal.signal(number, handler)
