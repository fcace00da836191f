"""Odometry noise: injected per-axis step errors come back per axis; drift and jitter tell apart over long stretches."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.eval.odometry_noise import AxisErrors, Drive, drive_errors, measure_odometry_noise
from salsa_core.geometry import invert_transform, make_transform

STEP_M = 2.0
SPACING_M = STEP_M - 0.01
"""Every pose a mark (float path lengths of exact 2 m steps may fall just short of 2 m)."""


def _drive(num_steps=400, seed=0):
    """A reference drive of exact 2 m steps that turns, climbs and rolls a little, with stamps."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(num_steps):
        turn = Rotation.from_rotvec(rng.normal(0.0, [0.01, 0.01, 0.1])).as_matrix()
        forward = np.array([STEP_M, 0.0, 0.0])
        poses.append(poses[-1] @ make_transform(turn, forward))
    return np.arange(num_steps + 1) * 0.2, np.stack(poses)


def _perturbed(reference, errors):
    """Odometry whose step k differs from the reference's by ``errors[k]`` (E = inv(dP) @ dQ)."""
    estimate = [make_transform(Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix(), [50.0, -20.0, 3.0])]  # another world frame
    for k in range(reference.shape[0] - 1):
        dQ = invert_transform(reference[k]) @ reference[k + 1]
        E = make_transform(Rotation.from_rotvec(errors[k, :3]).as_matrix(), errors[k, 3:])
        estimate.append(estimate[-1] @ dQ @ invert_transform(E))
    return np.stack(estimate)


def test_injected_per_axis_noise_is_measured_per_axis():
    stamps, reference = _drive()
    rng = np.random.default_rng(1)
    sigmas = np.array([0.001, 0.002, 0.005, 0.10, 0.05, 0.02])
    injected = rng.normal(0.0, sigmas, size=(reference.shape[0] - 1, 6))
    estimate = _perturbed(reference, injected)

    errors = drive_errors(Drive(stamps, reference, stamps + 0.001, estimate), SPACING_M)
    # path_pairs skips the segment from pose 0, then pairs consecutive 2 m marks
    np.testing.assert_allclose(errors, injected[1:], atol=1e-9)
    step = AxisErrors.of(errors, STEP_M)
    assert step.num_stretches == reference.shape[0] - 2
    np.testing.assert_allclose(step.rms, sigmas, rtol=0.15)
    assert step.rms[2] > 2 * step.rms[1] > 2 * step.rms[0]
    assert step.rms[3] > 1.5 * step.rms[4] > 3 * step.rms[5]


def test_perfect_odometry_in_another_world_frame_has_no_noise():
    stamps, reference = _drive(50)
    estimate = _perturbed(reference, np.zeros((reference.shape[0] - 1, 6)))
    noise = measure_odometry_noise([Drive(stamps, reference, stamps, estimate)], drift_length_m=20.0)
    assert np.all(noise.step.rms < 1e-9) and np.all(noise.drift.rms < 1e-9)


def test_a_steady_bias_drifts_more_than_its_step_rms_says_and_jitter_less():
    stamps, reference = _drive(400)
    steps = reference.shape[0] - 1
    bias = np.tile([0.0, 0.001, 0.0, 0.0, 0.0, 0.0], (steps, 1))  # a steady pitch error per step
    jitter = np.zeros((steps, 6))
    jitter[:, 3] = 0.1 * (-1.0) ** np.arange(steps)  # forward error that the next step undoes
    drives = {name: Drive(stamps, reference, stamps, _perturbed(reference, e)) for name, e in (("bias", bias), ("jitter", jitter))}
    biased = measure_odometry_noise([drives["bias"]], SPACING_M, 20 * STEP_M - 0.01)
    assert biased.step.rms[1] == pytest.approx(0.001, rel=1e-6)
    assert np.hypot(*biased.drift.rms[:2]) == pytest.approx(0.020, rel=0.05)  # 20 steps add up (the turns mix in roll)
    assert biased.random_walk_sigmas[1] > 4 * biased.step.rms[1]  # sqrt(20) times the step's
    jittery = measure_odometry_noise([drives["jitter"]], SPACING_M, 20 * STEP_M - 0.01)
    assert jittery.step.rms[3] == pytest.approx(0.1, rel=1e-6)
    assert jittery.drift.rms[3] < 0.1 * jittery.step.rms[3]  # the turns keep it from cancelling exactly
    # the suggestion claims no more precision than either scale shows
    assert biased.suggested_sigmas[1] == biased.random_walk_sigmas[1]
    assert jittery.suggested_sigmas[3] == jittery.step.rms[3]


def test_drives_pool_and_bad_inputs_say_what_to_change():
    stamps, reference = _drive(100)
    rng = np.random.default_rng(2)
    drives = [Drive(stamps, reference, stamps, _perturbed(reference, rng.normal(0.0, 0.01, (100, 6)))) for _ in range(2)]
    one = measure_odometry_noise(drives[:1], SPACING_M, 10.0)
    both = measure_odometry_noise(drives, SPACING_M, 10.0)
    assert both.step.num_stretches == 2 * one.step.num_stretches
    with pytest.raises(ValueError, match="share one clock"):
        drive_errors(Drive(stamps, reference, stamps + 100.0, reference, name="late"), STEP_M)
    with pytest.raises(ValueError, match="must be > 0"):
        drive_errors(drives[0], 0.0)
    with pytest.raises(ValueError, match="must be longer than the spacing"):
        measure_odometry_noise(drives, 2.0, 2.0)
    with pytest.raises(ValueError, match="at least one drive"):
        measure_odometry_noise([])
    with pytest.raises(ValueError, match="at least 2 stretches"):
        AxisErrors.of(np.zeros((1, 6)), STEP_M)
