"""The interface every loop verifier implements."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from salsa_core.types import Keyframe, LoopCandidate, LoopDecision


@runtime_checkable
class Verifier(Protocol):
    """Decides which retrieval candidates become loop factors, and with which relative pose."""

    def verify(
        self,
        query: Keyframe,
        candidates: Sequence[tuple[Keyframe, LoopCandidate]],
        T_match_query_odom: Sequence[np.ndarray | None] | None = None,
    ) -> list[LoopDecision]:
        """Verify each candidate of one query keyframe.

        Args:
            query: the new keyframe (points (M, 3) float32, sensor frame, metres).
            candidates: (match keyframe, retrieval candidate) pairs, best retrieval rank first.
            T_match_query_odom: one entry per candidate: the (4, 4) float64 relative pose
                ``T_match_query`` implied by odometry / the current pose graph, or None where it
                is not trustworthy (other session, long loop). None skips the agreement gate for
                every candidate.

        Returns:
            One LoopDecision per candidate, possibly re-ordered (most promising first). An
            accepted decision carries ``T_match_query``, which maps query-sensor points into the
            match sensor frame; a rejected one names the gate, the measured value and the
            threshold in ``failure``.
        """
