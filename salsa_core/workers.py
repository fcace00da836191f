"""Worker processes for the offline commands' long loops (rendering, describing): how many, and a
``spawn``-started pool whose workers leave Ctrl-C to the caller.

``spawn``, never ``fork``: the caller may hold torch's or ROS's threads. Each worker ignores
SIGINT, so that Ctrl-C reaches the caller alone, which then ends the pool. A SIGTERM to the whole
process group (``timeout``, ``kill -- -PGID``, a cluster's time limit) ends the workers with the
caller; a caller that stops cleanly on it reads the broken pool as its stop (the trainer's mining).
As with any ``spawn`` start, a script that uses such a pool must guard its entry point with
``if __name__ == "__main__":``.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def available_cpus() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def available_memory_bytes() -> int:
    """Memory the system can give without swapping (``MemAvailable`` of /proc/meminfo; elsewhere
    the free pages)."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def local_processes() -> int:
    """Processes that share this machine's cores under torchrun (its ``LOCAL_WORLD_SIZE``), else 1."""
    return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))


def resolve_workers(requested: int) -> int:
    """``requested`` worker processes, with 0 meaning one per available core, or under torchrun
    one per core of this process's share (the cores divided by :func:`local_processes`, at least 1).

    Raises:
        ValueError: ``requested`` is negative.
    """
    if requested < 0:
        raise ValueError(f"workers must be 0 (one per CPU core) or more, got {requested}")
    return max(1, available_cpus() // local_processes()) if requested == 0 else requested


def worker_count(workers: int, items: int, min_items_per_worker: int) -> int:
    """Workers for ``items`` pieces of work: at most ``workers``, fewer when each would get fewer
    than ``min_items_per_worker``; 1 means do the work in the caller's process."""
    return max(1, min(workers, items // max(1, min_items_per_worker)))


def spawn_pool(workers: int, initializer: Callable[..., None] | None = None, initargs: tuple[Any, ...] = ()) -> ProcessPoolExecutor:
    """``workers`` ``spawn``-started processes that ignore SIGINT, each running ``initializer(*initargs)`` first.

    Every worker is started here, not on demand: a ``spawn`` pool starts a worker at a submit that
    finds none idle, and one started after the others died (a SIGTERM to the process group) was
    never terminated by the pool's clean-up, which then waited for it forever (CPython 3.11's
    ``terminate_broken`` joins every process it knows, including those added after it terminated
    the rest).
    """
    pool = ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"), _start_worker, (initializer, initargs))
    for _ in range(workers):
        pool.submit(os.getpid)  # no result has come back yet, so each submit starts a worker
    return pool


def ordered_map(pool: ProcessPoolExecutor, function: Callable[[T], R], items: Iterable[T], in_flight: int) -> Iterator[R]:
    """``function(item)`` for each of ``items`` in ``pool``, yielded in order, with at most
    ``in_flight`` items handed out and not yet yielded (``Executor.map`` would take every item
    at once, e.g. every scan of a long sequence read into memory)."""
    pending: deque[Future[R]] = deque()
    try:
        for item in items:
            pending.append(pool.submit(function, item))
            if len(pending) >= in_flight:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for future in pending:
            future.cancel()


def _start_worker(initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)
