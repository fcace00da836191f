"""Simulated drives' scans rendered by worker processes, in order, the same bit for bit as in one.

Each scan's noise is drawn from (noise_seed, scan index) (``SimulatedSequence.scan``), so which
process renders a scan does not change it. A :class:`RenderPool` starts its workers once, for
every drive it renders (a training recipe's six drives pay one start); each worker rebuilds a
drive's world and route from its config (see salsa_core.workers for how the workers start).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING

from salsa_core.types import PointCloud
from salsa_core.workers import resolve_workers, spawn_pool, worker_count

if TYPE_CHECKING:
    from salsa_core.sim.config import SimulationConfig
    from salsa_core.sim.export import SimulatedSequence

MIN_SCANS_PER_WORKER = 50
"""Scans (each) below which a drive is rendered with fewer workers, or in the caller alone: a
worker's start and world build (2.5 s on this project's CPU) cost about as much as rendering 50
to 100 sweeps of 16 beams."""

SCANS_PER_CHUNK = 8
"""Scans handed to a worker at a time: large enough that messages stay few, small enough that a
Ctrl-C, which waits for the chunks being rendered, ends within about a second."""


class RenderPool:
    """``workers`` processes (0 = one per available core; 1 = none) that render the scans of any
    number of drives: started at the first drive with ``min_scans_per_worker`` scans for two of
    them (shorter drives are rendered in the caller), stopped by :meth:`close` or at the end of a
    ``with`` block.

    Args:
        workers: the most worker processes.
        min_scans_per_worker: a drive's least share per worker; None = :data:`MIN_SCANS_PER_WORKER`.

    Raises:
        ValueError: ``workers`` is negative.
    """

    def __init__(self, workers: int = 1, min_scans_per_worker: int | None = None) -> None:
        self.workers = resolve_workers(workers)
        self.min_scans_per_worker = MIN_SCANS_PER_WORKER if min_scans_per_worker is None else min_scans_per_worker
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
            self._executor = spawn_pool(self.workers)
        render = functools.partial(_render, sequence.config, len(sequence))
        yield from self._executor.map(render, indices, chunksize=SCANS_PER_CHUNK)

    def close(self) -> None:
        """Stop the workers (waiting for the scans they render now; the queued ones are dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


def render_scans(sequence: SimulatedSequence, indices: Iterable[int], workers: int = 1) -> Iterator[PointCloud]:
    """The scans ``indices`` of one drive, in order, by a :class:`RenderPool` of ``workers``."""
    with RenderPool(workers) as pool:
        yield from pool.render(sequence, indices)


_drive: tuple[SimulationConfig, SimulatedSequence] | None = None
"""In a worker: the drive it rendered last, with its config."""


def _render(config: SimulationConfig, expected_scans: int, index: int) -> PointCloud:
    """In a worker: scan ``index`` of the drive of ``config``, rebuilt when it is not the last one's."""
    from salsa_core.sim.export import simulate_sequence

    global _drive
    if _drive is None or _drive[0] != config:
        _drive = (config, simulate_sequence(config))
    sequence = _drive[1]
    if len(sequence) != expected_scans:
        raise RuntimeError(f"a render worker rebuilt {len(sequence)} scans from the drive's config where the caller has {expected_scans}")
    return sequence.scan(index)
