"""SpectralGV scores of re-ranking jobs (a query scan and its candidate scans) over one sequence's
SALSA descriptors, in order, in this process or by worker processes.

The workers start at the first call that has jobs and serve every later call until ``close``, so
that the map/query and the sequential re-ranking of ``salsa evaluate`` pay one start. Each worker
receives the descriptors (keypoints and local features) once, when it starts, and then only scan
indices. Scores go through the query's turned views as the pipeline's verifier does
(``score_through_views``). See salsa_core.workers for how the workers start.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from types import TracebackType

import torch

from salsa_core.config.verification import SpectralGVConfig
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.verification.salsa_verifier import score_through_views
from salsa_core.verification.spectral_gv import SpectralGV, SpectralGVResult
from salsa_core.workers import available_memory_bytes, ordered_map, resolve_workers, spawn_pool, worker_count

logger = logging.getLogger(__name__)

MIN_SCANS_PER_WORKER = 150
"""Scans (each) below which fewer workers are started, or none. A sequence has about one job per
scan; a worker's start (torch, and a copy of every descriptor: 0.38 MB per scan with the 180° view)
took 4-5 s on this project's CPU, as long as scoring 150 jobs of 20 candidates (30 ms each)."""

MEMORY_SHARE = 0.5
"""Share of the available memory that the workers' copies of the descriptors may take together;
fewer workers are started where more would need more."""

JOBS_IN_FLIGHT_PER_WORKER = 4
"""Jobs handed out per worker ahead of the one being yielded."""

Job = tuple[int, Sequence[int]]
"""(query scan, candidate scans)."""

_worker: tuple[SpectralGV, Sequence[SalsaDescriptor]] | None = None
"""In a worker: its scorer and the sequence's descriptors."""


def score_job(scorer: SpectralGV, descriptors: Sequence[SalsaDescriptor], query_scan: int, candidate_scans: Sequence[int]) -> SpectralGVResult:
    """SpectralGV scores of the candidate scans (C of them) against the query scan, each against
    the query view closest to its retrieval yaw (``SalsaDescriptor.compare``)."""
    query = descriptors[int(query_scan)]
    matches = [descriptors[int(c)] for c in candidate_scans]
    return score_through_views(scorer, query, [query.compare(m).yaw_rad for m in matches], matches).sgv


class SpectralGVScores:
    """Scores jobs over ``descriptors`` (per scan, a SalsaDescriptor with local features) with the
    SpectralGV settings ``config`` (None = defaults), by up to ``workers`` processes (0 = one per
    available core; 1 = this process; fewer when each would get fewer than
    :data:`MIN_SCANS_PER_WORKER` scans, or when their copies of the descriptors would take more
    than :data:`MEMORY_SHARE` of the available memory). The scores are the same whatever the
    number. Use as a context manager, or call ``close``.

    Raises:
        ValueError: ``workers`` is negative.
    """

    def __init__(self, descriptors: Sequence[SalsaDescriptor], config: SpectralGVConfig | None = None, workers: int = 1):
        self.descriptors = descriptors
        self.config = config
        self.workers = worker_count(resolve_workers(workers), len(descriptors), MIN_SCANS_PER_WORKER)
        if self.workers > 1:
            self.workers = min(self.workers, _workers_in_memory(descriptors))
        self._scorer = SpectralGV(config)
        self._pool: ProcessPoolExecutor | None = None

    def score(self, jobs: Sequence[Job]) -> Iterator[SpectralGVResult]:
        """:func:`score_job` of each (query scan, candidate scans) job, in order."""
        if self.workers == 1 or not jobs:
            for query, candidates in jobs:
                yield score_job(self._scorer, self.descriptors, query, candidates)
            return
        if self._pool is None:
            threads = max(1, torch.get_num_threads() // self.workers)
            self._pool = spawn_pool(self.workers, _start_worker, (list(self.descriptors), self.config, threads))
        yield from ordered_map(self._pool, _score, jobs, self.workers * JOBS_IN_FLIGHT_PER_WORKER)

    def close(self) -> None:
        """End the workers, if any started."""
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def __enter__(self) -> SpectralGVScores:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def _workers_in_memory(descriptors: Sequence[SalsaDescriptor]) -> int:
    """How many workers' copies of ``descriptors`` fit in :data:`MEMORY_SHARE` of the available memory (at least 1)."""
    copy_bytes = sum(
        view.keypoints.nbytes + view.local_features.nbytes + view.global_descriptor.nbytes
        for descriptor in descriptors
        for view in (descriptor, *descriptor.turned)
    )
    fitting = int(MEMORY_SHARE * available_memory_bytes() // max(1, copy_bytes))
    if fitting < 2:
        logger.info("SpectralGV scores in this process: a worker's copy of the descriptors (%.0f MB) does not fit in memory", copy_bytes / 1e6)
    return max(1, fitting)


def _start_worker(descriptors: list[SalsaDescriptor], config: SpectralGVConfig | None, threads: int) -> None:
    global _worker
    torch.set_num_threads(threads)
    _worker = (SpectralGV(config), descriptors)


def _score(job: Job) -> SpectralGVResult:
    scorer, descriptors = _worker
    return score_job(scorer, descriptors, job[0], job[1])
