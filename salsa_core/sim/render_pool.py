"""Simulated drives' scans rendered by worker processes, in order, the same bit for bit as in one.

Each scan's noise is drawn from (noise_seed, scan index) (``SimulatedSequence.scan``), so which
process renders a scan does not change it. A :class:`RenderPool` starts its workers once, for
every drive it renders (a training recipe's six drives pay one start). They start with ``spawn``
(never ``fork``: the caller may hold torch's or ROS's threads), rebuild each drive's world and
route from its config, and ignore SIGINT, so that Ctrl-C reaches the caller alone and ends the
pool there. As with any ``spawn`` start, a script that renders with workers must guard its entry
point with ``if __name__ == "__main__":``.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import signal
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING

from salsa_core.types import PointCloud

if TYPE_CHECKING:
    from salsa_core.sim.config import SimulationConfig
    from salsa_core.sim.export import SimulatedSequence

MIN_SCANS_PER_WORKER = 50
"""Scans (each) below which a drive is rendered with fewer workers, or in the caller alone: a
worker's start and world build (about 1.3 s on this project's CPU) cost about as much as
rendering 25 to 50 sweeps of 16 beams."""

CHUNKS_PER_WORKER = 4
"""A drive's scans are handed out in about this many chunks per worker (fewer, larger messages)."""


def available_cpus() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def resolve_workers(requested: int) -> int:
    """``requested`` worker processes, with 0 meaning one per available core.

    Raises:
        ValueError: ``requested`` is negative.
    """
    if requested < 0:
        raise ValueError(f"render workers must be 0 (one per CPU core) or more, got {requested}")
    return available_cpus() if requested == 0 else requested


def worker_count(workers: int, scans: int, min_scans_per_worker: int | None = None) -> int:
    """Workers for a drive of ``scans`` scans: at most ``workers``, fewer when each would render
    fewer than ``min_scans_per_worker`` (None = :data:`MIN_SCANS_PER_WORKER`); 1 means render in
    the caller's process."""
    least = MIN_SCANS_PER_WORKER if min_scans_per_worker is None else max(1, min_scans_per_worker)
    return max(1, min(workers, scans // least))


class RenderPool:
    """Up to ``workers`` processes (0 = one per available core; 1 = none) that render the scans
    of any number of drives; started at the first drive that is long enough (see
    :func:`worker_count`), stopped by :meth:`close` or at the end of a ``with`` block.

    Args:
        workers: the most worker processes.
        min_scans_per_worker: see :func:`worker_count`.

    Raises:
        ValueError: ``workers`` is negative.
    """

    def __init__(self, workers: int = 1, min_scans_per_worker: int | None = None) -> None:
        self.workers = resolve_workers(workers)
        self.min_scans_per_worker = min_scans_per_worker
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> RenderPool:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def render(self, sequence: SimulatedSequence, indices: Iterable[int]) -> Iterator[PointCloud]:
        """The scans ``indices`` (0-based) of ``sequence`` (from ``simulate_sequence``), in that order.

        Raises:
            IndexError: an index outside the sequence (from whichever process rendered it).
        """
        indices = list(indices)
        count = worker_count(self.workers, len(indices), self.min_scans_per_worker)
        if count == 1:
            yield from (sequence.scan(index) for index in indices)
            return
        if self._executor is None:
            self._executor = ProcessPoolExecutor(self.workers, multiprocessing.get_context("spawn"), _ignore_sigint)
        render = functools.partial(_render, sequence.config, len(sequence))
        yield from self._executor.map(render, indices, chunksize=max(1, len(indices) // (count * CHUNKS_PER_WORKER)))

    def close(self) -> None:
        """Stop the workers (waiting for the scans they render now; the queued ones are dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


def render_scans(sequence: SimulatedSequence, indices: Iterable[int], workers: int = 1) -> Iterator[PointCloud]:
    """The scans ``indices`` of one drive, in order, by a :class:`RenderPool` of ``workers``."""
    with RenderPool(workers) as pool:
        yield from pool.render(sequence, indices)


_drive: tuple[str, SimulatedSequence] | None = None
"""In a worker: the drive it rendered last, with its config as JSON."""


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _render(config: SimulationConfig, expected_scans: int, index: int) -> PointCloud:
    """In a worker: scan ``index`` of the drive of ``config``, rebuilt when it is not the last one's."""
    from salsa_core.sim.export import simulate_sequence

    global _drive
    key = config.model_dump_json()
    if _drive is None or _drive[0] != key:
        _drive = (key, simulate_sequence(config))
    sequence = _drive[1]
    if len(sequence) != expected_scans:
        raise RuntimeError(f"a render worker rebuilt {len(sequence)} scans from the drive's config where the caller has {expected_scans}")
    return sequence.scan(index)
