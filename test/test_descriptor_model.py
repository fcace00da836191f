"""The SALSA network and extractor: size, shapes, invariances, batching, devices, training."""

import logging

import numpy as np
import pytest
import torch

from salsa_core.config.salsa import SalsaConfig
from salsa_core.descriptor.checkpoint import CheckpointMetadata, save_checkpoint
from salsa_core.descriptor import extractor as extractor_module
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.descriptor.model import SalsaModelConfig, VoxelBatch, build_model, count_parameters
from salsa_core.descriptor.preprocess import EmptyCloudError, voxelize

PAPER_BACKBONE_AND_AGGREGATOR = 3.63e6
PAPER_PCA = 0.13e6


def street_scan(seed: int = 0, n: int = 6000) -> np.ndarray:
    """A small synthetic scan: two building facades, a few poles and boxes, some clutter (m, sensor frame)."""
    rng = np.random.default_rng(seed)
    facade_x = rng.uniform(-30.0, 30.0, n // 3)
    left = np.stack([facade_x, np.full(n // 3, 8.0) + rng.normal(0, 0.05, n // 3), rng.uniform(-1.4, 6.0, n // 3)], 1)
    right = np.stack([facade_x, np.full(n // 3, -9.0) + rng.normal(0, 0.05, n // 3), rng.uniform(-1.4, 4.0, n // 3)], 1)
    angle = rng.uniform(0, 2 * np.pi, n // 6)
    poles = np.stack([np.repeat([5.0, -12.0], n // 12) + 0.2 * np.cos(angle), np.repeat([4.0, -5.0], n // 12) + 0.2 * np.sin(angle), rng.uniform(-1.4, 5.0, n // 6)], 1)
    clutter = rng.uniform([-25.0, -8.0, -1.5], [25.0, 8.0, 1.0], size=(n - 2 * (n // 3) - n // 6, 3))
    return np.concatenate([left, right, poles, clutter]).astype(np.float32)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: on shared cores, two OpenMP threads are many times slower, not faster."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def model():
    return build_model(seed=0).eval()


@pytest.fixture(scope="module")
def extractor():
    return DescriptorExtractor(SalsaConfig(seed=0))


def test_parameter_count_is_within_5_percent_of_the_paper(model):
    count = count_parameters(model)
    assert abs(count.backbone + count.aggregator - PAPER_BACKBONE_AND_AGGREGATOR) / PAPER_BACKBONE_AND_AGGREGATOR < 0.05
    assert abs(count.pca - PAPER_PCA) / PAPER_PCA < 0.05
    assert abs(count.total - 3.74e6) / 3.74e6 < 0.05
    assert count.pca == 512 * 256 + 256


def test_output_shapes_and_norms(extractor):
    descriptor = extractor.compute(street_scan())
    m = len(descriptor.keypoints)
    assert descriptor.global_descriptor.shape == (256,) and descriptor.global_descriptor.dtype == np.float32
    assert descriptor.keypoints.shape == (m, 3) and descriptor.local_features.shape == (m, 16)
    assert descriptor.keypoints.dtype == np.float32 and descriptor.local_features.dtype == np.float32
    assert np.linalg.norm(descriptor.global_descriptor) == pytest.approx(1.0, abs=1e-5)
    assert 500 < m < 6000
    assert np.isfinite(descriptor.local_features).all()


def test_turned_views_describe_the_scan_turned_with_keypoints_in_its_own_frame(extractor):
    """The view turned by 180 degrees of a scan turned by 180 degrees is the scan as seen: same
    global descriptor. A view's keypoints are those of the turned scan, turned back into the
    scan's frame."""
    scan = street_scan(2)
    turned_scan = scan * np.array([-1.0, -1.0, 1.0], dtype=np.float32)
    descriptor, of_turned = extractor.compute_batch([scan, turned_scan])
    (view,) = descriptor.turned
    assert view.yaw_rad == pytest.approx(np.pi)
    np.testing.assert_allclose(of_turned.turned[0].global_descriptor, descriptor.global_descriptor, atol=1e-4)
    np.testing.assert_allclose(view.global_descriptor, of_turned.global_descriptor, atol=1e-4)
    assert not np.allclose(view.global_descriptor, descriptor.global_descriptor, atol=1e-2)
    np.testing.assert_allclose(view.keypoints, of_turned.keypoints * np.array([-1.0, -1.0, 1.0]), atol=1e-4)
    assert DescriptorExtractor(SalsaConfig(seed=0, num_turned_views=0)).compute(scan).turned == ()
    as_seen = extractor.compute_as_seen(scan)  # a keyframe described while the worker is behind
    assert as_seen.turned == () and as_seen.turned_views_shed
    np.testing.assert_allclose(as_seen.global_descriptor, descriptor.global_descriptor, atol=5e-4)  # batches of 1 and 4 clouds
    np.testing.assert_array_equal(as_seen.keypoints, descriptor.keypoints)


def test_global_descriptor_is_invariant_to_the_order_of_the_points(model):
    cloud = voxelize(street_scan())
    permutation = torch.randperm(len(cloud), generator=torch.Generator().manual_seed(1))
    batch = VoxelBatch.from_clouds([cloud])
    shuffled = VoxelBatch(points=batch.points[permutation], coords=batch.coords[permutation], batch=batch.batch, cloud_sizes=batch.cloud_sizes)
    with torch.inference_mode():
        original, permuted = model(batch), model(shuffled)
    torch.testing.assert_close(permuted.global_descriptor, original.global_descriptor, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(permuted.local_features, original.local_features[permutation], rtol=1e-4, atol=1e-4)


def test_extractor_is_invariant_to_the_input_order_exactly(extractor):
    scan = street_scan(3)
    first = extractor.compute(scan)
    second = extractor.compute(scan[np.random.default_rng(0).permutation(len(scan))])
    np.testing.assert_array_equal(first.global_descriptor, second.global_descriptor)
    np.testing.assert_array_equal(first.keypoints, second.keypoints)


def test_batched_equals_one_at_a_time_and_clouds_do_not_interact(extractor):
    scans = [street_scan(4), street_scan(5, n=3000), street_scan(6, n=9000)]
    batched = extractor.compute_batch(scans)
    for scan, together in zip(scans, batched):
        alone = extractor.compute(scan)
        # float32 sums in another order; the whitening magnifies them in the global descriptor (about 4e-4)
        assert np.linalg.norm(together.global_descriptor - alone.global_descriptor) < 2e-3
        np.testing.assert_allclose(together.local_features, alone.local_features, rtol=1e-4, atol=1e-4)
    assert np.linalg.norm(batched[0].global_descriptor - batched[1].global_descriptor) > 0.1  # other scans lie far farther apart


def test_empty_and_one_point_inputs(extractor):
    with pytest.raises(EmptyCloudError, match="no point left"):
        extractor.compute(np.zeros((0, 3), dtype=np.float32))
    with pytest.raises(EmptyCloudError, match=r"scans \[1\]"):
        extractor.compute_batch([street_scan(), np.array([[1.0, 1.0, -5.0]], dtype=np.float32)])  # below the ground
    one = extractor.compute(np.array([[4.0, 2.0, 0.5]], dtype=np.float32))
    assert one.global_descriptor.shape == (256,) and one.keypoints.shape == (1, 3) and one.local_features.shape == (1, 16)
    assert np.isfinite(one.global_descriptor).all()


@pytest.mark.slow
def test_200k_point_scan():
    rng = np.random.default_rng(7)
    radius = rng.uniform(2.0, 80.0, 200_000)
    azimuth = rng.uniform(-np.pi, np.pi, 200_000)
    points = np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), rng.uniform(-1.5, 8.0, 200_000)], 1).astype(np.float32)
    descriptor = DescriptorExtractor(SalsaConfig(seed=0, preprocess_from_checkpoint=False)).compute(points)  # no voxel cap
    assert descriptor.global_descriptor.shape == (256,)
    assert descriptor.local_features.shape == (len(descriptor.keypoints), 16)
    assert len(descriptor.keypoints) > 50_000


def test_random_weights_are_deterministic_and_announced(caplog, monkeypatch, tmp_path):
    monkeypatch.setattr(extractor_module, "SHIPPED_WEIGHTS", tmp_path / "none.pt")  # as before trained weights shipped
    scan = street_scan(8)
    with caplog.at_level(logging.WARNING, logger="salsa_core.descriptor.extractor"):
        first = DescriptorExtractor(SalsaConfig(seed=3)).compute(scan)
    assert "RANDOM weights" in caplog.text
    np.testing.assert_array_equal(first.global_descriptor, DescriptorExtractor(SalsaConfig(seed=3)).compute(scan).global_descriptor)
    assert not np.allclose(first.global_descriptor, DescriptorExtractor(SalsaConfig(seed=4)).compute(scan).global_descriptor)


def test_the_extractor_records_the_weights_file_it_loaded(monkeypatch, tmp_path):
    monkeypatch.setattr(extractor_module, "SHIPPED_WEIGHTS", tmp_path / "none.pt")  # as before trained weights shipped
    assert DescriptorExtractor(SalsaConfig()).weights_path is None  # random weights
    path = save_checkpoint(tmp_path / "m.pt", build_model(SalsaModelConfig()), CheckpointMetadata())
    assert DescriptorExtractor(SalsaConfig(checkpoint=str(path))).weights_path == path
    with pytest.raises(FileNotFoundError, match="salsa.checkpoint"):
        DescriptorExtractor(SalsaConfig(checkpoint=str(tmp_path / "missing.pt")))


def test_training_forward_backward_reaches_every_parameter():
    model = build_model(SalsaModelConfig(), seed=0).train()
    batch = VoxelBatch.from_clouds([voxelize(street_scan(9, n=3000)), voxelize(street_scan(10, n=3000))])
    output = model(batch)
    loss = output.raw_global[0] @ output.raw_global[1] + output.local_features.square().mean()
    loss.backward()
    without_grad = [name for name, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
    assert without_grad == []
    assert not model.pca.weight.requires_grad  # fitted, not trained


def test_voxel_size_must_match_the_model(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", build_model(SalsaModelConfig(voxel_size_m=0.5)), CheckpointMetadata())
    with pytest.raises(ValueError, match="voxel_size_m: 0.5"):
        DescriptorExtractor(SalsaConfig(checkpoint=str(path), voxel_size_m=0.4))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message when CUDA is absent")
def test_cuda_without_a_device_is_a_clear_error():
    with pytest.raises(ValueError, match="salsa.device: cpu"):
        DescriptorExtractor(SalsaConfig(device="cuda"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cpu_and_cuda_give_the_same_descriptors():
    scan = street_scan(11)
    cpu = DescriptorExtractor(SalsaConfig(seed=0), device="cpu").compute(scan)
    cuda = DescriptorExtractor(SalsaConfig(seed=0), device="cuda").compute(scan)
    np.testing.assert_allclose(cuda.global_descriptor, cpu.global_descriptor, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(cuda.local_features, cpu.local_features, rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(cuda.keypoints, cpu.keypoints)
