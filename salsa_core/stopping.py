"""Stopping a long run early and cleanly: a wall-clock limit, SIGINT (Ctrl-C) or SIGTERM.

A long loop (the trainer after every optimisation step, ``salsa replay`` before every scan) asks
:meth:`StopRequest.reason`. Once it names a reason, the loop ends and keeps its work: training
writes a resumable checkpoint (mid-subset if need be) that ``salsa train --resume`` continues
exactly; a replay writes its outputs for the scans it has processed. This is what a cluster job
with a time limit, a preempted node (SIGTERM) or a user's Ctrl-C needs.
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


TRAINING_STOPS = "training stops after this step and writes a resumable checkpoint (salsa train --resume continues it)"
REPLAY_STOPS = "the replay stops before the next scan and writes its outputs for the scans so far"


class StopRequest:
    """When a long run should stop before its end.

    Args:
        time_limit_s: stop once this many seconds (wall clock) have passed since this object was
            made; None = no limit.
        on_signal: what the run does when a signal asks it to stop, for the warning it logs.
    """

    def __init__(self, time_limit_s: float | None = None, on_signal: str = TRAINING_STOPS) -> None:
        if time_limit_s is not None and time_limit_s < 0:
            raise ValueError(f"time limit {time_limit_s} s is negative; give seconds >= 0, or none for no limit")
        self.time_limit_s = time_limit_s
        self.on_signal = on_signal
        self._start = time.monotonic()
        self.signal_number: int | None = None
        """The signal that asked the run to stop (``signal.SIGINT`` ...), None while none did."""

    def reason(self) -> str | None:
        """Why the run should stop now (a signal received, or the time limit passed), or None."""
        if self.signal_number is not None:
            return f"{signal.Signals(self.signal_number).name} received"
        if self.time_limit_s is not None and time.monotonic() - self._start >= self.time_limit_s:
            return f"time limit of {self.time_limit_s:g} s reached"
        return None

    @contextmanager
    def signals_caught(self) -> Iterator[None]:
        """Within this block, SIGINT and SIGTERM ask the run to stop (see ``reason``).

        A second such signal acts as it did before the block (Ctrl-C raises KeyboardInterrupt,
        SIGTERM ends the process), for a run that must end at once. A signal the process ignores
        (SIGINT in a job a script started in the background) stays ignored. Outside the main
        thread, where Python cannot install handlers, signals are left alone.
        """
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {number: signal.getsignal(number) for number in _SIGNALS if signal.getsignal(number) is not signal.SIG_IGN}

        def handle(number: int, _frame: object) -> None:
            self.signal_number = number
            logger.warning("%s: %s; send it again to stop at once", signal.Signals(number).name, self.on_signal)
            for restored, handler in previous.items():
                signal.signal(restored, handler)

        for number in previous:
            signal.signal(number, handle)
        try:
            yield
        finally:
            for number, handler in previous.items():
                signal.signal(number, handler)
