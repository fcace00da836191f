"""Descriptor evaluation figures on a toy drive with a return leg."""

import numpy as np
import torch

from salsa_core.config.train import TrainPreprocessConfig
from salsa_core.train.evaluate import evaluate_descriptors, format_table, sequence_descriptors
from salsa_core.train.toy import PointMlpModel, toy_sequence


def test_position_as_descriptor_is_perfect_and_noise_is_not():
    drive = toy_sequence(0, scans=20)  # out in 0..90 s, back in 100..190 s
    perfect = evaluate_descriptors(drive.poses[:, :3, 3].astype(np.float32), drive, "oracle", map_duration_s=100.0)
    assert perfect.retrieval.num_queries == 10
    assert perfect.row()["R@1_5m"] == 1.0 and perfect.row()["MRR"] == 1.0
    noise = np.random.default_rng(0).normal(size=(20, 8)).astype(np.float32)
    random = evaluate_descriptors(noise, drive, "noise", map_duration_s=100.0)
    assert random.row()["R@1_5m"] < 0.5
    table = format_table([perfect, random])
    assert "oracle" in table and "100.0" in table


def test_sequence_descriptors_are_unit_norm_per_scan():
    torch.manual_seed(0)
    descriptors = sequence_descriptors(PointMlpModel(), toy_sequence(1, scans=6), TrainPreprocessConfig(ground_height_m=None))
    assert descriptors.shape == (6, 16)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
