"""Score a replay against a reference trajectory: ATE/RPE before and after loop closure, and the
precision / recall of the accepted loops."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import logging

import numpy as np
from scipy.spatial import cKDTree

from salsa_core.eval.loops import evaluate_loops, loop_pose_errors, relative_position_error, revisit_errors
from salsa_core.eval.trajectory import associate, evaluate_trajectory
from salsa_core.io.trajectory import StampedPose, pose_arrays
from salsa_core.replay import ReplayRun

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplayEvaluation:
    """Figures of one replay against its reference (metres and degrees).

    Attributes:
        ate_odometry_m / ate_corrected_m: ATE RMSE (SE(3)-aligned, translation) of the odometry
            and of the final loop-corrected trajectory.
        rpe_100m_odometry_m / rpe_100m_corrected_m: RPE RMSE over 100 m deltas (translation).
        loops_true / loops_false / loops_ambiguous: accepted loops whose keyframes lie within
            ``true_radius_m``, beyond ``false_radius_m``, or in between, by the reference.
        loop_precision: true / (true + false); 1.0 when no loop was accepted.
        revisits / revisits_closed / loop_recall: keyframes that revisit a place (reference),
            those closed by a true loop, and their ratio.
        loop_pose_error_median_m / _max_m / _median_deg / _max_deg: error of the accepted loops'
            measured relative poses against the reference (m, deg).
        loops_wrong_pose: accepted loops whose pose error exceeds ``pose_tolerance_m`` or
            ``pose_tolerance_deg``, whatever their distance class.
        revisit_error_odometry_m / revisit_error_corrected_m: RMSE over the revisit keyframes of
            their position relative to the nearest earlier keyframe, against the reference
            (salsa_core.eval.loops.revisit_errors): how far apart two passes of the same place
            are drawn, before and after loop closure (m); 0.0 when there is no revisit keyframe
            (``revisits`` is 0), as are the loop pose errors when no loop was accepted.
            Both over the replayed session's keyframes only.
            Loops to a session the pipeline loaded before the replay (``salsa replay --map``) are
            in the loop figures when ``map_reference`` gives their map keyframes a pose, and the
            replayed keyframes that revisit the map in ``revisits``.
        map_offset_corrected_m: RMSE over the replayed keyframes within ``true_radius_m`` of a
            loaded map keyframe (by the references) of their corrected position relative to that
            nearest map keyframe, against the references (m): how far from the map a second drive
            is drawn where it drives through it; None without a map reference or such a keyframe.
    """

    ate_odometry_m: float
    ate_corrected_m: float
    rpe_100m_odometry_m: float
    rpe_100m_corrected_m: float
    loops_true: int
    loops_false: int
    loops_ambiguous: int
    loop_precision: float
    revisits: int
    revisits_closed: int
    loop_recall: float
    loop_pose_error_median_m: float
    loop_pose_error_max_m: float
    loop_pose_error_median_deg: float
    loop_pose_error_max_deg: float
    loops_wrong_pose: int
    revisit_error_odometry_m: float
    revisit_error_corrected_m: float
    map_offset_corrected_m: float | None = None

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def _keyframe_truth(ref_stamps: np.ndarray, ref_poses: np.ndarray, stamps: dict[int, float], max_time_diff_s: float) -> dict[int, np.ndarray]:
    """Reference T_world_sensor (4, 4) per keyframe id of ``stamps`` (id -> s) with a reference stamp
    within ``max_time_diff_s``; ``ref_stamps`` (R,) sorted, ``ref_poses`` (R, 4, 4)."""
    ids = sorted(stamps, key=lambda i: stamps[i])
    pairs = associate(ref_stamps, np.array([stamps[i] for i in ids], dtype=np.float64), max_time_diff_s)
    return {ids[e]: ref_poses[r] for r, e in zip(pairs.reference_indices, pairs.estimate_indices)}


def _sorted_reference(reference: Sequence[StampedPose]) -> tuple[np.ndarray, np.ndarray]:
    """(R,) stamps (s) in time order and their (R, 4, 4) poses."""
    trajectory = pose_arrays(reference)
    order = np.argsort(trajectory.stamps, kind="stable")
    return trajectory.stamps[order], trajectory.poses[order]


def _map_offset(live_truth: dict[int, np.ndarray], map_truth: dict[int, np.ndarray], poses: dict[int, np.ndarray], radius_m: float) -> float | None:
    """RMSE (m) over the live keyframes within ``radius_m`` of a map keyframe (by the truth) of their
    estimated position relative to that nearest map keyframe; None when there is none."""
    live = [i for i in live_truth if i in poses]
    maps = [i for i in map_truth if i in poses]
    if not live or not maps:
        return None
    distance, nearest = cKDTree(np.array([map_truth[i][:3, 3] for i in maps])).query(np.array([live_truth[i][:3, 3] for i in live]))
    errors = [
        relative_position_error(map_truth[maps[j]], live_truth[i], poses[maps[j]], poses[i])
        for i, d, j in zip(live, distance, nearest) if d <= radius_m
    ]
    return _rms(np.array(errors)) if errors else None


def evaluate_replay(
    run: ReplayRun,
    reference: Sequence[StampedPose],
    *,
    map_reference: Sequence[StampedPose] | None = None,
    max_time_diff_s: float = 0.02,
    true_radius_m: float = 4.0,
    false_radius_m: float = 20.0,
    exclusion_s: float = 30.0,
    pose_tolerance_m: float = 2.0,
    pose_tolerance_deg: float = 5.0,
) -> ReplayEvaluation:
    """Compare ``run`` with ``reference`` (T_world_sensor per stamp, any world frame).

    Args:
        map_reference: the reference of the drive that made the session the pipeline loaded
            before the replay, in the same world frame as ``reference``; its keyframes and the
            loops to them are then scored too. Without it they are left out of the loop figures.

    Raises:
        ValueError: fewer than 3 scan stamps associate with the reference within
            ``max_time_diff_s`` (check the clocks). Keyframes without a reference pose are left
            out of the loop figures, with a warning.
    """
    ref_stamps, ref_poses = _sorted_reference(reference)
    _check_coverage(ref_stamps, run.stamps, max_time_diff_s)
    odometry = evaluate_trajectory(ref_stamps, ref_poses, run.stamps, run.T_odom_sensor, max_time_diff_s)
    corrected = evaluate_trajectory(ref_stamps, ref_poses, run.stamps, run.corrected_trajectory(), max_time_diff_s)

    map_ids = run.map_keyframe_ids
    live_truth = _keyframe_truth(ref_stamps, ref_poses, {i: t for i, t in run.keyframe_stamps.items() if i not in map_ids}, max_time_diff_s)
    missing = len(run.keyframe_stamps) - len(map_ids) - len(live_truth)
    if missing:
        logger.warning(
            "%d of %d keyframes have no reference pose within %g s (e.g. after the reference ends); "
            "they and their loops are left out of the loop figures", missing, len(run.keyframe_stamps) - len(map_ids), max_time_diff_s,
        )
    map_truth: dict[int, np.ndarray] = {}
    if map_ids and map_reference is None:
        logger.info("the %d keyframes of the loaded map have no reference; the loops to them are left out of the loop figures", len(map_ids))
    elif map_ids:
        map_truth = _keyframe_truth(*_sorted_reference(map_reference), {i: run.keyframe_stamps[i] for i in map_ids}, max_time_diff_s)
        if len(map_truth) < len(map_ids):
            logger.warning("%d of the loaded map's %d keyframes have no map reference pose within %g s; they and their loops are left out of the loop figures",
                           len(map_ids) - len(map_truth), len(map_ids), max_time_diff_s)
    ground_truth = {**map_truth, **live_truth}
    accepted = [d for d in run.decisions if d.accepted and {d.candidate.query_id, d.candidate.match_id} <= ground_truth.keys()]
    loops = evaluate_loops(
        [d.candidate for d in accepted],
        ground_truth,
        run.keyframe_stamps,
        true_radius_m=true_radius_m,
        false_radius_m=false_radius_m,
        exclusion_s=exclusion_s,
        queries=live_truth.keys(),
    )
    pose_errors = loop_pose_errors(
        [(d.candidate, d.T_match_query) for d in accepted if d.T_match_query is not None],
        ground_truth,
        tolerance_m=pose_tolerance_m,
        tolerance_deg=pose_tolerance_deg,
    )
    revisit = {
        name: revisit_errors(live_truth, poses, run.keyframe_stamps, radius_m=true_radius_m, exclusion_s=exclusion_s)
        for name, poses in (("odometry", run.keyframe_odometry), ("corrected", run.keyframe_poses))
    }
    return ReplayEvaluation(
        ate_odometry_m=odometry.ate.translation_m.rmse,
        ate_corrected_m=corrected.ate.translation_m.rmse,
        rpe_100m_odometry_m=odometry.rpe_100m.translation_m.rmse,
        rpe_100m_corrected_m=corrected.rpe_100m.translation_m.rmse,
        loops_true=loops.num_true,
        loops_false=loops.num_false,
        loops_ambiguous=loops.num_ambiguous,
        loop_precision=loops.precision,
        revisits=loops.num_revisits,
        revisits_closed=loops.num_revisits_closed,
        loop_recall=loops.recall,
        **pose_errors.summary(),
        revisit_error_odometry_m=_rms(revisit["odometry"]),
        revisit_error_corrected_m=_rms(revisit["corrected"]),
        map_offset_corrected_m=_map_offset(live_truth, map_truth, run.keyframe_poses, true_radius_m),
    )


def _check_coverage(reference_stamps: np.ndarray, scan_stamps: np.ndarray, max_time_diff_s: float) -> None:
    """Raise a ValueError naming both time spans when fewer than 3 scans have a reference pose."""
    associated = associate(reference_stamps, scan_stamps, max_time_diff_s).estimate_indices.size
    if associated >= 3:
        return

    def span(stamps: np.ndarray) -> str:
        return f"{stamps.min():.3f} to {stamps.max():.3f} s" if stamps.size else "no stamps"

    raise ValueError(
        f"only {associated} of the {scan_stamps.size} replayed scans have a reference pose within {max_time_diff_s:g} s "
        f"(at least 3 are needed): the reference spans {span(reference_stamps)}, the scans {span(scan_stamps)}; "
        "give the reference trajectory of this drive, in the clock of the clouds' header stamps"
    )


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else 0.0
