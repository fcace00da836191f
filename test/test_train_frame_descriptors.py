"""describe_frames: training-frame descriptors from worker processes are the caller's, bit for bit,
in frame order; empty frames, interruptions and the model's mode behave as in one process."""

import numpy as np
import pytest
import torch

from salsa_core.config.train import TrainPreprocessConfig
from salsa_core.train import model_workers
from salsa_core.train.datasets import ArraySequence, TrainingSet
from salsa_core.train.frame_descriptors import DescriptionInterrupted, describe_frames
from salsa_core.train.pca import fit_model_pca
from salsa_core.train.toy import PointMlpModel, toy_sequence

PREPROCESS = TrainPreprocessConfig(ground_height_m=None)


@pytest.fixture
def workers_for_few_frames(monkeypatch):
    monkeypatch.setattr(model_workers, "MIN_FRAMES_PER_WORKER", 1)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PointMlpModel(pca_dim=8)


def _with_an_empty_frame() -> TrainingSet:
    toy = toy_sequence(0, scans=12)
    clouds = [toy.load(i) for i in range(len(toy))]
    clouds[5] = np.zeros((0, 3), np.float32)
    return TrainingSet([ArraySequence("holes", "toy0", clouds, toy.poses, toy.stamps), toy_sequence(1, scans=12)])


@pytest.mark.parametrize("whitened", [False, True])
def test_workers_give_the_callers_descriptors_in_frame_order(model, workers_for_few_frames, whitened):
    training_set = _with_an_empty_frame()
    frames = np.array([20, 3, 5, 0, 17, 9, 11, 2, 23])
    here = describe_frames(model, training_set, frames, PREPROCESS, 2, whitened=whitened, workers=1)
    pooled = describe_frames(model, training_set, frames, PREPROCESS, 2, whitened=whitened, workers=2)
    np.testing.assert_array_equal(pooled, here)
    assert here.shape == (9, 8 if whitened else model.aggregator.output_dim)
    assert not here[2].any() and here[[0, 1, 3]].any(axis=1).all()  # frame 5 is empty
    assert not np.array_equal(here[0], here[1])


def test_the_models_mode_is_kept_and_its_weights_untouched(model, workers_for_few_frames):
    before = {name: value.clone() for name, value in model.state_dict().items()}
    model.train()
    describe_frames(model, TrainingSet([toy_sequence(0)]), np.arange(10), PREPROCESS, 4, workers=2)
    assert model.training
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)


def test_an_interruption_ends_a_pooled_description(model, workers_for_few_frames):
    asked = []

    def interrupted():
        asked.append(1)
        return len(asked) > 3

    with pytest.raises(DescriptionInterrupted, match="described 6 of 10 frames"):
        describe_frames(model, TrainingSet([toy_sequence(0)]), np.arange(10), PREPROCESS, 2, interrupted=interrupted, workers=2)


def test_frames_without_any_voxel_are_refused_from_workers(model, workers_for_few_frames):
    empty = ArraySequence("empty", "e", [np.zeros((0, 3), np.float32)] * 4, np.stack([np.eye(4)] * 4), np.arange(4.0))
    with pytest.raises(ValueError, match="none of 4 frames has a voxel"):
        describe_frames(model, TrainingSet([empty]), np.arange(4), PREPROCESS, 2, workers=2)


def test_negative_workers_are_refused(model):
    with pytest.raises(ValueError, match="workers must be 0"):
        describe_frames(model, TrainingSet([toy_sequence(0)]), np.arange(4), PREPROCESS, 2, workers=-1)


def test_a_pca_fitted_on_pooled_descriptors_is_the_same(workers_for_few_frames):
    training_set = TrainingSet([toy_sequence(0, scans=12), toy_sequence(1, scans=12)])
    fitted = []
    for workers in (1, 2):
        torch.manual_seed(0)
        model = PointMlpModel(pca_dim=8)
        fit_model_pca(model, training_set, PREPROCESS, batch_size=4, workers=workers)
        fitted.append(model.pca.state_dict())
    for name, value in fitted[0].items():
        torch.testing.assert_close(fitted[1][name], value, rtol=0, atol=0, msg=name)
