"""6-DoF localisation success, RTE and RRE on hand-made poses."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.eval.localization import evaluate_localization, pose_error


def pose(yaw_deg: float = 0.0, t=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(yaw_deg) * np.asarray(axis)).as_matrix()
    T[:3, 3] = t
    return T


def test_pose_error_is_translation_and_rotation_difference():
    truth = pose(30.0, (10.0, -2.0, 0.5))
    estimate = pose(33.0, (10.0, -2.0, 1.5), axis=(0.0, 0.0, 1.0))
    error = pose_error(estimate, truth)
    assert error.translation_m == pytest.approx(1.0)
    assert error.rotation_deg == pytest.approx(3.0)


def test_success_rate_and_means_over_successes():
    truth = [pose(10.0 * i, (i, 2.0 * i, 0.0)) for i in range(5)]
    estimates = [
        truth[0],  # exact: success
        truth[1] @ pose(2.0, (1.0, 0.0, 0.0), axis=(1.0, 0.0, 0.0)),  # 1 m, 2 deg: success
        truth[2] @ pose(0.0, (0.0, 3.0, 0.0)),  # 3 m: failure
        truth[3] @ pose(10.0),  # 10 deg: failure
        None,  # no pose: failure
    ]
    result = evaluate_localization(estimates, truth)
    assert result.num_queries == 5 and result.num_success == 2
    assert result.success_rate == pytest.approx(0.4)
    assert result.mean_rte_m == pytest.approx(0.5)
    assert result.mean_rre_deg == pytest.approx(1.0)
    np.testing.assert_allclose(result.rte_m[:4], [0.0, 1.0, 3.0, 0.0], atol=1e-12)
    assert np.isnan(result.rte_m[4]) and np.isnan(result.rre_deg[4])
    # the bounds are parameters
    loose = evaluate_localization(estimates, truth, max_translation_m=5.0, max_rotation_deg=15.0)
    assert loose.num_success == 4


def test_no_success_and_mismatched_inputs():
    result = evaluate_localization([None], [np.eye(4)])
    assert result.success_rate == 0.0 and np.isnan(result.mean_rte_m)
    with pytest.raises(ValueError, match="estimates"):
        evaluate_localization([np.eye(4)], [])
