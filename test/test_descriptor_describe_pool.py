"""describe_batches: SALSA descriptors computed by worker processes are the caller's, bit for bit,
in order; errors reach the caller."""

import numpy as np
import pytest

from salsa_core.config.salsa import SalsaConfig
from salsa_core.descriptor import describe_pool
from salsa_core.descriptor.describe_pool import describe_batches
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.descriptor.preprocess import EmptyCloudError


def _scan(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-30, 30, (3000, 2)), np.full(3000, -1.7)]
    walls = np.c_[rng.uniform(-30, 30, 2000), np.full(2000, 8.0 + seed), rng.uniform(-1.5, 3.0, 2000)]
    poles = np.c_[rng.normal(seed, 0.2, (500, 2)), rng.uniform(-1.5, 4.0, 500)]
    return np.vstack([ground, walls, poles])


@pytest.fixture(scope="module")
def extractor():
    return DescriptorExtractor(SalsaConfig(num_threads=1))


@pytest.fixture
def workers_for_few_scans(monkeypatch):
    monkeypatch.setattr(describe_pool, "MIN_SCANS_PER_WORKER", 1)


def _same(a, b, keep_local):
    np.testing.assert_array_equal(a.global_descriptor, b.global_descriptor)
    assert len(a.turned) == len(b.turned) >= 1
    for x, y in zip(a.turned, b.turned):
        assert x.yaw_rad == y.yaw_rad
        np.testing.assert_array_equal(x.global_descriptor, y.global_descriptor)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.local_features, b.local_features)
    assert (len(a.keypoints) > 0) == keep_local


@pytest.mark.parametrize("keep_local", [True, False])
def test_workers_give_the_callers_descriptors_in_order(extractor, workers_for_few_scans, keep_local):
    batches = [[_scan(0), _scan(1)], [_scan(2)], [_scan(3), _scan(4)]]
    here = [d for batch in describe_batches(extractor, batches, 5, workers=1, keep_local=keep_local) for d in batch]
    pooled = [d for batch in describe_batches(extractor, iter(batches), 5, workers=2, keep_local=keep_local) for d in batch]
    assert len(here) == len(pooled) == 5
    for a, b in zip(here, pooled):
        _same(a, b, keep_local)
    assert not np.array_equal(here[0].global_descriptor, here[3].global_descriptor)


def test_an_empty_scan_in_a_worker_raises_in_the_caller(extractor, workers_for_few_scans):
    batches = [[_scan(0)], [np.zeros((10, 3))], [_scan(1)]]
    with pytest.raises(EmptyCloudError, match="no point left"):
        list(describe_batches(extractor, batches, 3, workers=2))
