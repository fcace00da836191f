"""A tiny stand-in for the SALSA network and a tiny world, to exercise the training loop fast.

``PointMlpModel`` has the SalsaModel interface (``VoxelBatch -> SalsaOutput``) with a per-voxel
MLP instead of the SphereFormer backbone, so the trainer, the losses, mining, checkpoints and
distributed training can be tested and benchmarked in seconds on a CPU. It is not a place
recognition model worth shipping.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from salsa_core.descriptor.aggregator import SalsaAggregator
from salsa_core.descriptor.model import SalsaOutput, VoxelBatch
from salsa_core.descriptor.pca import PcaWhitening
from salsa_core.geometry import invert_transform, make_transform, transform_points, yaw_matrix
from salsa_core.io.trajectory import write_kitti_poses
from salsa_core.train.datasets import ArraySequence, ScanSequence


class PointMlpModel(nn.Module):
    """Per-voxel MLP on (x, y, z, range) + the SALSA aggregator and PCA.

    Args:
        local_dim: local feature size.
        hidden: MLP width.
        num_tokens: attention-pooling queries.
        mixer_tokens: tokens after the across-token map.
        mixer_channels: channels per token after the across-channel map.
        pca_dim: global descriptor size after PCA.
    """

    def __init__(self, local_dim: int = 8, hidden: int = 32, num_tokens: int = 16, mixer_tokens: int = 8, mixer_channels: int = 4, pca_dim: int = 16):
        super().__init__()
        self.local = nn.Sequential(nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, local_dim))
        self.aggregator = SalsaAggregator(dim=local_dim, num_tokens=num_tokens, fuser_depth=1, out_tokens=mixer_tokens, out_channels=mixer_channels)
        self.pca = PcaWhitening(self.aggregator.output_dim, pca_dim)

    def local_features(self, batch: VoxelBatch) -> torch.Tensor:
        """(N, local_dim) local features of the batch's voxels."""
        xyz = batch.points
        return self.local(torch.cat([xyz / 10.0, xyz.norm(dim=1, keepdim=True) / 10.0], dim=1))

    def forward(self, batch: VoxelBatch) -> SalsaOutput:
        """Voxels of a batch -> (N, local_dim) local features and (B, D) global descriptors."""
        local = self.local_features(batch)
        raw = self.aggregator(local, list(batch.cloud_sizes))
        return SalsaOutput(local_features=local, raw_global=raw, global_descriptor=self.pca(raw), cloud_sizes=batch.cloud_sizes)


def toy_sequence(seed: int = 0, scans: int = 10, crop_m: float = 18.0) -> ArraySequence:
    """A drive out and back along a street of random pillars (scan k revisits scan scans-1-k).

    Args:
        seed: draws the pillars; each seed is its own place.
        scans: number of scans (even), 10 s apart.
        crop_m: horizontal sensor range (m).

    Returns:
        An in-memory sequence named ``toy<seed>`` in place ``toy<seed>``; ~1 k points per scan.
    """
    rng = np.random.default_rng(seed)
    pillars = rng.uniform([-5.0, -12.0], [60.0, 12.0], (40, 2))
    parts = []
    for x, y in pillars:
        angle = rng.uniform(0.0, 2.0 * np.pi, 30)
        parts.append(np.stack([x + 0.4 * np.cos(angle), y + 0.4 * np.sin(angle), rng.uniform(-1.0, rng.uniform(1.0, 5.0), 30)], axis=1))
    world = np.concatenate(parts)
    half = scans // 2
    xs = np.linspace(0.0, 50.0, half)
    route = np.concatenate([xs, xs[::-1] + 0.7])
    poses = np.stack(
        [make_transform(yaw_matrix(0.0 if i < half else np.pi), [x, 0.3 * (i % 2), 0.0]) for i, x in enumerate(route)]
    )
    clouds = []
    for pose in poses:
        local = transform_points(invert_transform(pose), world)
        clouds.append(local[np.linalg.norm(local[:, :2], axis=1) < crop_m].astype(np.float32))
    return ArraySequence(f"toy{seed}", f"toy{seed}", clouds, poses, np.arange(len(route)) * 10.0)


def write_kitti_folder(sequence: ScanSequence, root: str | Path) -> Path:
    """Write ``sequence`` as a KITTI odometry folder under ``root``: velodyne/NNNNNN.bin (x, y, z,
    intensity 0 as float32), poses.txt (the sensor poses; calib.txt is the identity, so camera =
    LiDAR) and times.txt (the stamps, s). Returns ``root``."""
    root = Path(root)
    (root / "velodyne").mkdir(parents=True)
    for i in range(len(sequence)):
        cloud = sequence.load(i)
        np.hstack([cloud, np.zeros((len(cloud), 1), np.float32)]).astype("<f4").tofile(root / "velodyne" / f"{i:06d}.bin")
    write_kitti_poses(root / "poses.txt", sequence.poses)
    (root / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (root / "times.txt").write_text("".join(f"{t:.1f}\n" for t in sequence.stamps))
    return root
