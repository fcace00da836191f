"""6-DoF metric localisation: success rate within translation / rotation bounds, RTE and RRE."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from salsa_core.geometry import invert_transform, rotation_angle


@dataclass(frozen=True)
class PoseError:
    """Error of one estimated relative pose.

    Attributes:
        translation_m: RTE, ``||t_est - t_gt||`` (m).
        rotation_deg: RRE, angle of ``R_gt^T R_est`` (deg).
    """

    translation_m: float
    rotation_deg: float


def pose_error(T_estimate: np.ndarray, T_ground_truth: np.ndarray) -> PoseError:
    """RTE / RRE between two (4, 4) poses of the same frames (e.g. both ``T_match_query``)."""
    delta = invert_transform(T_ground_truth) @ np.asarray(T_estimate, dtype=np.float64)
    return PoseError(float(np.linalg.norm(delta[:3, 3])), float(np.rad2deg(rotation_angle(delta))))


@dataclass(frozen=True)
class LocalizationResult:
    """6-DoF localisation over a set of queries.

    Attributes:
        num_queries: queries evaluated.
        num_success: queries with an estimate within both bounds.
        success_rate: ``num_success / num_queries`` (0.0 when there is no query).
        mean_rte_m, mean_rre_deg: mean errors over the successes (NaN when none).
        rte_m, rre_deg: (num_queries,) float64 errors per query, NaN where no pose was estimated.
        max_translation_m, max_rotation_deg: the success bounds.
    """

    num_queries: int
    num_success: int
    success_rate: float
    mean_rte_m: float
    mean_rre_deg: float
    rte_m: np.ndarray
    rre_deg: np.ndarray
    max_translation_m: float
    max_rotation_deg: float


def evaluate_localization(
    estimates: Sequence[np.ndarray | None],
    ground_truth: Sequence[np.ndarray],
    *,
    max_translation_m: float = 2.0,
    max_rotation_deg: float = 5.0,
) -> LocalizationResult:
    """Success (RTE <= ``max_translation_m`` and RRE <= ``max_rotation_deg``), mean RTE / RRE.

    Args:
        estimates: per query the estimated (4, 4) relative pose, or None when none was found
            (counts as a failure).
        ground_truth: per query the true (4, 4) relative pose of the same frames.
    """
    if len(estimates) != len(ground_truth):
        raise ValueError(f"{len(estimates)} estimates for {len(ground_truth)} ground-truth poses")
    n = len(estimates)
    rte = np.full(n, np.nan)
    rre = np.full(n, np.nan)
    for i, (estimate, truth) in enumerate(zip(estimates, ground_truth)):
        if estimate is not None:
            error = pose_error(estimate, truth)
            rte[i], rre[i] = error.translation_m, error.rotation_deg
    with np.errstate(invalid="ignore"):
        success = (rte <= max_translation_m) & (rre <= max_rotation_deg)
    num_success = int(success.sum())
    return LocalizationResult(
        num_queries=n,
        num_success=num_success,
        success_rate=num_success / n if n else 0.0,
        mean_rte_m=float(rte[success].mean()) if num_success else float("nan"),
        mean_rre_deg=float(rre[success].mean()) if num_success else float("nan"),
        rte_m=rte,
        rre_deg=rre,
        max_translation_m=float(max_translation_m),
        max_rotation_deg=float(max_rotation_deg),
    )
