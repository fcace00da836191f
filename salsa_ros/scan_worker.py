"""The node's odometry thread: scans are handled in arrival order, off the rclpy executor.

The subscription callback only hands each message over (microseconds), so the executor never
holds a scan back behind a busy callback group: measured with the callback running KISS-ICP
itself (which holds the GIL), scans waited in the DDS reader for a median of 0.4 s and up to
3.7 s at 10 Hz on 2 cores (bench/bench_node.py, 300 scans; with this thread, scan-in to
odometry-out took 41.5 ms median). At most ``capacity`` scans wait; a new scan
arriving at a full queue pushes out the oldest waiting one, which the caller counts and reports.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

Item = TypeVar("Item")


class ScanWorker(Generic[Item]):
    """Runs ``handle(item)`` on its own thread for each submitted item, in order.

    Args:
        handle: called with each item; it must not raise (the node's handler logs and counts).
        capacity: items waiting at most (>= 1).
        name: the thread's name.
    """

    def __init__(self, handle: Callable[[Item], None], capacity: int, name: str = "odometry") -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._handle = handle
        self._capacity = capacity
        self._items: deque[Item] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: Item) -> Item | None:
        """Queue ``item``; returns the oldest waiting item when it had to make room for it, else None.

        Raises:
            RuntimeError: the worker is closed.
        """
        with self._cond:
            if self._closed:
                raise RuntimeError("the scan worker is closed")
            dropped = self._items.popleft() if len(self._items) >= self._capacity else None
            self._items.append(item)
            self._cond.notify_all()
        return dropped

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._items or self._closed)
                if not self._items:
                    return
                item = self._items.popleft()
            self._handle(item)

    def close(self) -> None:
        """Handle the items still waiting, then stop the thread (idempotent)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()
