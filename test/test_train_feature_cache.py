"""Training the aggregator alone on cached local features: the cache, its views, mining descriptors, the loss."""

import numpy as np
import pytest
import torch

from salsa_core.config.train import TrainConfig
from salsa_core.descriptor.model import VoxelBatch
from salsa_core.train import model_workers
from salsa_core.train.batches import prepare_cloud
from salsa_core.train.datasets import ArraySequence, TrainingSet
from salsa_core.train.feature_cache import cache_local_features, cached_triplet_loss, describe_cached, draw_views
from salsa_core.train.frame_descriptors import describe_frames
from salsa_core.train.mining import Triplet
from salsa_core.train.toy import PointMlpModel, toy_sequence


def config(**frozen):
    return TrainConfig.model_validate(
        {"seed": 3, "preprocess": {"ground_height_m": None}, "frozen_backbone": {"enabled": True, "views": 3, **frozen}, "augment": {"max_dropout": 0.3}}
    )


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = PointMlpModel(pca_dim=8)
    training_set = TrainingSet([toy_sequence(0, scans=6)])
    return model, training_set, cache_local_features(model, training_set, config(), progress=False)


def test_view_zero_is_the_scan_as_seen_and_the_others_are_augmented(setup):
    model, training_set, cache = setup
    assert cache.num_views == 3 and cache.num_frames == len(training_set)
    for frame in range(len(training_set)):
        cloud = prepare_cloud(training_set.load(frame), config().preprocess)
        with torch.no_grad():
            expected = model.local_features(VoxelBatch.from_clouds([cloud]))
        assert cache.views[0][frame].dtype == torch.float16
        torch.testing.assert_close(cache.views[0][frame].float(), expected, rtol=2e-3, atol=2e-3)
        for view in (1, 2):
            augmented = cache.views[view][frame]
            assert augmented.shape != expected.shape or not torch.allclose(augmented.float(), expected, atol=1e-2), f"view {view} is augmented"


@pytest.mark.parametrize("workers", [1, 2])
def test_the_cache_is_reproducible_by_any_number_of_workers(setup, workers, monkeypatch):
    monkeypatch.setattr(model_workers, "MIN_FRAMES_PER_WORKER", 1)
    model, training_set, cache = setup
    again = cache_local_features(model, training_set, config(), workers=workers)
    for view in range(cache.num_views):
        for frame in range(cache.num_frames):
            assert torch.equal(again.views[view][frame], cache.views[view][frame])


def test_cached_mining_descriptors_match_the_full_model(setup):
    model, training_set, cache = setup
    frames = np.array([4, 0, 2])
    full = describe_frames(model, training_set, frames, config().preprocess, batch_size=2)
    np.testing.assert_allclose(describe_cached(model.aggregator, cache, frames, batch_size=2), full, atol=2e-3)


def test_a_frame_without_voxels_gets_a_zero_descriptor_and_its_triplets_are_skipped(setup):
    model = setup[0]
    clouds = [np.random.default_rng(0).uniform(-10, 10, (300, 3)).astype(np.float32), np.zeros((0, 3), np.float32)]
    poses = np.stack([np.eye(4), np.eye(4)])
    cache = cache_local_features(model, TrainingSet([ArraySequence("s", "s", clouds, poses, np.arange(2.0))]), config())
    described = describe_cached(model.aggregator, cache, np.array([0, 1]), batch_size=4)
    assert np.linalg.norm(described[0]) == pytest.approx(1.0, abs=1e-5) and not described[1].any()
    assert cached_triplet_loss(model.aggregator, cache, [Triplet(0, 0, 1)], config(), np.random.default_rng(0)) is None


def test_a_self_positive_draws_another_view_than_its_query():
    rng = np.random.default_rng(0)
    for _ in range(50):
        query, positive, _ = draw_views(Triplet(3, 3, 7), 3, rng)
        assert query != positive and {query, positive} <= {0, 1, 2}
    with pytest.raises(ValueError, match="frozen_backbone.views"):
        draw_views(Triplet(3, 3, 7), 1, rng)


def test_a_self_positive_needs_two_views_in_the_config():
    with pytest.raises(ValueError, match="views >= 2"):
        TrainConfig.model_validate({"triplets": {"self_positive": True}, "frozen_backbone": {"enabled": True, "views": 1}})


def test_the_cached_loss_trains_the_aggregator_only(setup):
    model, _, cache = setup
    model.zero_grad()
    loss = cached_triplet_loss(model.aggregator, cache, [Triplet(0, 5, 2), Triplet(1, 1, 3)], config(), np.random.default_rng(1))
    loss.backward()
    assert float(loss.detach()) > 0.0
    assert all(p.grad is None for p in model.local.parameters())
    assert model.aggregator.pooling.queries.grad.abs().sum() > 0
