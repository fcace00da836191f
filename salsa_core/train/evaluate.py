"""Place-recognition figures of a descriptor on a sequence with poses (for ``salsa evaluate``).

The same protocol for any descriptor (SALSA, Scan Context, ...): Recall@1/5 at 5 m and 20 m and
MRR on a map/query split by time, and F1max of sequential top-1 retrieval with an exclusion
window (see design/EVALUATION.md; the metrics are salsa_core.eval.retrieval's).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from types import TracebackType

import numpy as np
import torch
from torch import nn

from salsa_core.config.train import TrainPreprocessConfig
from salsa_core.config.verification import SpectralGVConfig
from salsa_core.eval.retrieval import (
    PROTOCOL_TOP,
    F1Result,
    RerankedMatch,
    Reranker,
    RerankJob,
    RetrievalResult,
    SequentialReranker,
    evaluate_retrieval,
    f1_max,
    sequential_retrieval,
    split_by_time,
)
from salsa_core.eval.text_table import text_table
from salsa_core.train.datasets import ScanSequence, TrainingSet
from salsa_core.train.frame_descriptors import describe_frames
from salsa_core.train.sgv_scores import SpectralGVScores
from salsa_core.types import PlaceDescriptor
from salsa_core.verification.spectral_gv import SpectralGVResult


@dataclass(frozen=True)
class DescriptorEvaluation:
    """Figures of one descriptor on one sequence.

    Attributes:
        descriptor: descriptor name (e.g. ``salsa``, ``scan_context``).
        sequence: sequence name.
        retrieval: map/query retrieval metrics.
        f1: sequential top-1 precision/recall and its F1 maximum.
    """

    descriptor: str
    sequence: str
    retrieval: RetrievalResult
    f1: F1Result

    def row(self) -> dict[str, float | int | str]:
        """One table row: R@1 / R@5 at 5 m and 20 m, MRR, F1max (fractions in [0, 1])."""
        r = self.retrieval
        return {
            "sequence": self.sequence,
            "descriptor": self.descriptor,
            "queries": r.num_queries,
            "R@1_5m": r.recall_at_1_5m,
            "R@5_5m": r.recall_at_5_5m,
            "R@1_20m": r.recall_at_1_20m,
            "R@5_20m": r.recall_at_5_20m,
            "MRR": r.mrr,
            "F1max": self.f1.f1_max,
        }


def sequence_descriptors(
    model: nn.Module, sequence: ScanSequence, preprocess: TrainPreprocessConfig, batch_size: int = 16, device: torch.device | str = "cpu"
) -> np.ndarray:
    """(N, D) float32 PCA-whitened global descriptors of every scan of ``sequence``."""
    return describe_frames(model, TrainingSet([sequence]), np.arange(len(sequence)), preprocess, batch_size, device, whitened=True)


def evaluate_descriptors(
    descriptors: np.ndarray | Sequence[PlaceDescriptor],
    sequence: ScanSequence,
    descriptor: str,
    map_duration_s: float = 170.0,
    exclusion_s: float = 30.0,
    tp_radius_m: float = 3.0,
    fp_radius_m: float = 20.0,
    sequential_rerank: SequentialReranker | None = None,
    top: int = PROTOCOL_TOP,
    **retrieval_options,
) -> DescriptorEvaluation:
    """Retrieval and sequential loop-closure figures of per-scan descriptors of ``sequence``.

    Args:
        descriptors: (N, D) global descriptors compared by L2, or N PlaceDescriptor.
        sequence: the scans' poses (positions in metres) and stamps (s).
        descriptor: name shown in the table.
        map_duration_s: the first seconds form the map, the rest are queries (s).
        exclusion_s: sequential retrieval ignores scans newer than this before the query (s).
        tp_radius_m: accepted matches within this are true (m).
        fp_radius_m: accepted matches beyond this are false (m).
        sequential_rerank: optional hook choosing each sequential query's top-1 among its ``top``
            (``SpectralGVReranking.sequential``), so that F1max is that of the re-ranked top-1.
        top: entries retrieved per query, for MRR and for the ``rerank`` and ``sequential_rerank``
            hooks (``PROTOCOL_TOP``, the field's protocol, by default).
        retrieval_options: passed to ``evaluate_map_query`` (e.g. ``rerank`` for SpectralGV).
    """
    positions = sequence.poses[:, :3, 3]
    retrieval = evaluate_retrieval(descriptors, positions, sequence.stamps, map_duration_s=map_duration_s, top=top, **retrieval_options)
    sequential = sequential_retrieval(descriptors, positions, sequence.stamps, exclusion_s=exclusion_s, rerank=sequential_rerank, top=top)
    return DescriptorEvaluation(descriptor, sequence.name, retrieval, f1_max(sequential, tp_radius_m=tp_radius_m, fp_radius_m=fp_radius_m))


class SpectralGVReranking:
    """SpectralGV re-ranking of one sequence's scans, as the SALSA verifier orders loop candidates:
    each candidate is scored against the query view it is closest to (``compare``'s yaw,
    ``view``) and ranked by ``SpectralGVResult.ranking`` (those within
    ``config.nearest_score_ratio`` of the best score and ``config.nearest_max_offset_m`` of the
    top-scoring candidate's position nearest first, then by score).

    Args:
        descriptors: per scan of the sequence, a SalsaDescriptor (with local features).
        positions: (N, 3) the scans' positions (m), the map's poses that the guard reads.
        config: SpectralGV settings; None = defaults.
        workers: processes that score the hooks' jobs (0 = one per CPU core; see
            :class:`~salsa_core.train.sgv_scores.SpectralGVScores`), started once for both hooks;
            the scores are the same whatever the number. Use as a context manager (or ``close``)
            to end them.

    Attributes:
        scores: the SpectralGVScores of ``descriptors`` that both hooks use.
    """

    def __init__(self, descriptors: Sequence, positions: np.ndarray, config: SpectralGVConfig | None = None, workers: int = 1):
        self.positions = np.asarray(positions, dtype=np.float64)
        self.scores = SpectralGVScores(descriptors, config, workers)

    def close(self) -> None:
        """End the scoring workers, if any started."""
        self.scores.close()

    def __enter__(self) -> SpectralGVReranking:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def _rankings(self, jobs: Sequence[tuple[int, Sequence[int]]]) -> Iterator[tuple[SpectralGVResult, np.ndarray]]:
        """Per (query scan, candidate scans) job, in order: its scores and its ranking (candidate positions)."""
        for (_, candidates), result in zip(jobs, self.scores.score(jobs)):
            yield result, result.ranking(self.positions[np.asarray(candidates, dtype=np.int64)])

    def map_query(self, stamps: np.ndarray, map_duration_s: float = 170.0) -> Reranker:
        """A ``rerank`` hook for :func:`evaluate_descriptors`: each query's retrieved map entries
        by descending score. ``stamps`` (N,) (s) and ``map_duration_s`` give the same map/query
        split as :func:`evaluate_descriptors`."""
        split = split_by_time(stamps, map_duration_s)

        def rerank(jobs: Sequence[RerankJob]) -> Iterator[list[int]]:
            scored = [(int(split.query_indices[q]), [int(split.map_indices[c]) for c in candidates]) for q, candidates in jobs if candidates]
            rankings = self._rankings(scored)
            for _, candidates in jobs:
                yield [candidates[i] for i in next(rankings)[1]] if candidates else []

        return rerank

    def sequential(self) -> SequentialReranker:
        """A ``sequential_rerank`` hook for :func:`evaluate_descriptors`: the first-ranked
        candidate, with minus the best ranking score (score times overlap) of the query's
        candidates as its acceptance distance: that score says whether the query revisits a
        place, the ranking which scan of it lies nearest (the first-ranked may score less)."""

        def rerank(jobs: Sequence[RerankJob]) -> Iterator[RerankedMatch | None]:
            rankings = self._rankings([job for job in jobs if job[1]])
            for _, candidates in jobs:
                if not candidates:
                    yield None
                    continue
                result, ranking = next(rankings)
                best = int(ranking[0])
                yield RerankedMatch(match_index=candidates[best], acceptance_distance=-float(result.ranking_scores.max()))

        return rerank


def format_table(evaluations: Sequence[DescriptorEvaluation]) -> str:
    """A plain-text table, one row per evaluation, percentages for the fractions."""
    header = ["sequence", "descriptor", "queries", "R@1_5m", "R@5_5m", "R@1_20m", "R@5_20m", "MRR", "F1max"]
    return text_table([evaluation.row() for evaluation in evaluations], header, percent=header[3:])
