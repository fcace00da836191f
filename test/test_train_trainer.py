"""The trainer on a tiny fixed set (stand-in model): the loss goes down, runs resume exactly, logs are written."""

import csv

import numpy as np
import pytest
import torch

from salsa_core.config.train import TrainConfig
from salsa_core.geometry import make_transform
from salsa_core.train.batches import build_triplet_batch
from salsa_core.train.checkpoint import load_train_state, periodic_checkpoints
from salsa_core.train.datasets import ArraySequence, TrainingSet
from salsa_core.train.feature_cache import cache_local_features, cached_triplet_loss
from salsa_core.train.mining import Triplet
from salsa_core.train.toy import PointMlpModel, toy_sequence
from salsa_core.train.trainer import batch_losses, train

TINY_MODEL = {
    "channels": [16, 16],
    "head_dim": 8,
    "block_reps": 1,
    "num_tokens": 16,
    "fuser_depth": 1,
    "mixer_tokens": 8,
    "mixer_channels": 4,
    "local_dim": 8,
    "pca_dim": 16,
    "drop_path_rate": 0.0,
}


def tiny_config(**overrides):
    data = {
        "seed": 1,
        "progress": False,
        "num_threads": 1,
        "model": TINY_MODEL,
        "preprocess": {"ground_height_m": None},
        "triplets": {"positive_radius_m": 3.0, "negative_radius_m": 8.0, "queries_per_subset": 6, "negatives_per_subset": 8, "mining_margin": 4.0},
        "loss": {"max_positive_pairs": 64, "hard_negative_samples": 64},
        "augment": {"enabled": False},
        "frozen_backbone": {},
        "optim": {"epochs": 2, "batch_size": 3, "lr": 1e-3, "max_lr": 5e-3},
    }
    for key, value in overrides.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) else value
    return TrainConfig.model_validate(data)


def copies_of(model_class):
    """A factory of ``model_class()`` instances that all start from the same (seeded) weights."""
    torch.manual_seed(0)
    initial = model_class().state_dict()

    def make():
        model = model_class()
        model.load_state_dict(initial)
        return model

    return make


def assert_same_weights(result, reference):
    """Two training results' models are bit for bit the same."""
    for name, value in reference.model.state_dict().items():
        torch.testing.assert_close(result.model.state_dict()[name], value, rtol=0, atol=0, msg=name)


def _fixed_loss(model, training_set, config):
    triplets = [Triplet(0, 9, 4), Triplet(2, 7, 0), Triplet(4, 5, 1)]
    batch = build_triplet_batch(training_set, triplets, config.preprocess, config.augment, config.loss.correspondence_radius_m, np.random.default_rng(0))
    model.train()
    with torch.no_grad():
        loss, _ = batch_losses(model, batch, config, torch.Generator().manual_seed(0))
    return float(loss)


@pytest.mark.parametrize("global_space", ["raw", "centred"])
def test_a_few_steps_reduce_the_loss(tmp_path, global_space):
    training_set = TrainingSet([toy_sequence(0), toy_sequence(1)])
    config = tiny_config(optim={"epochs": 12}, loss={"global_space": global_space})
    torch.manual_seed(0)
    model = PointMlpModel(pca_dim=8)
    before = _fixed_loss(model, training_set, config)
    result = train(config, training_set, tmp_path, model=model)
    after = _fixed_loss(result.model, training_set, config)
    assert result.trained_steps > 0
    assert after < 0.8 * before, f"loss {before:.4f} -> {after:.4f}"
    rows = list(csv.DictReader(result.log_csv.open()))
    assert len(rows) == result.trained_steps
    assert result.curves_png.stat().st_size > 1000
    assert (tmp_path / "train_config.yaml").is_file()
    state = load_train_state(result.checkpoint)
    assert state.progress.step == result.steps and state.metadata["data"][0]["name"] == "toy0"


def test_a_frozen_backbone_keeps_its_weights_while_the_aggregator_lowers_the_triplet_loss(tmp_path):
    training_set = TrainingSet([toy_sequence(0), toy_sequence(1)])
    config = tiny_config(optim={"epochs": 12}, loss={"global_space": "centred"}, frozen_backbone={"enabled": True, "views": 2})
    torch.manual_seed(0)
    model = PointMlpModel(pca_dim=8)
    initial = {name: value.clone() for name, value in model.state_dict().items()}
    cache = cache_local_features(model, training_set, config)
    triplets = [Triplet(0, 9, 4), Triplet(2, 7, 0), Triplet(4, 5, 1), Triplet(11, 18, 13)]

    def fixed_loss(aggregator):
        with torch.no_grad():
            return float(cached_triplet_loss(aggregator, cache, triplets, config, np.random.default_rng(0)))

    before = fixed_loss(model.aggregator)
    result = train(config, training_set, tmp_path, model=model)
    after = fixed_loss(result.model.aggregator)
    assert result.trained_steps > 0
    assert after < 0.8 * before, f"loss {before:.4f} -> {after:.4f}"
    for name, value in result.model.state_dict().items():
        changed = not torch.equal(value, initial[name])
        assert changed == name.startswith("aggregator.") or not name.startswith(("local.", "aggregator.")), name
    rows = list(csv.DictReader(result.log_csv.open()))
    assert all(float(row["local_loss"]) == 0.0 for row in rows)


def test_whitened_loss_refits_the_pca_on_the_mining_descriptors(tmp_path):
    training_set = TrainingSet([toy_sequence(0), toy_sequence(1)])
    torch.manual_seed(0)
    model = PointMlpModel(pca_dim=8)
    initial = model.pca.weight.detach().clone()
    result = train(tiny_config(loss={"global_space": "whitened"}), training_set, tmp_path, model=model)
    assert not torch.allclose(result.model.pca.weight, initial)
    assert torch.count_nonzero(result.model.pca.bias) > 0, "a fitted whitening removes the descriptors' mean"


def test_whitened_loss_needs_more_mining_descriptors_than_pca_dimensions(tmp_path):
    training_set = TrainingSet([toy_sequence(0), toy_sequence(1)])
    with pytest.raises(ValueError, match="must be more than 16"):
        train(tiny_config(loss={"global_space": "whitened"}), training_set, tmp_path, model=PointMlpModel(pca_dim=16))


@pytest.mark.parametrize("frozen_backbone", [False, True])
def test_resume_continues_exactly(tmp_path, frozen_backbone):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config(frozen_backbone={"enabled": frozen_backbone}, augment={"enabled": frozen_backbone})
    fresh = copies_of(PointMlpModel)
    straight = train(config, training_set, tmp_path / "straight", model=fresh())
    # interrupt a run after its earliest kept periodic checkpoint, then resume it
    interrupted = tmp_path / "interrupted"
    first = train(config, training_set, interrupted, model=fresh())
    checkpoints = periodic_checkpoints(interrupted / "checkpoints")
    assert checkpoints, "periodic checkpoints must be written"
    for later in [*checkpoints[1:], first.checkpoint]:  # an interrupted run has no final checkpoint
        later.unlink()
    resumed = train(config, training_set, interrupted, model=fresh())
    assert_same_weights(resumed, straight)
    steps = [int(r["step"]) for r in csv.DictReader(resumed.log_csv.open())]
    assert steps == sorted(set(steps)) and len(steps) == first.trained_steps


def test_resuming_a_finished_run_trains_nothing_more_and_returns_its_weights(tmp_path):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config(checkpoint_every_subsets=3)  # the last periodic checkpoint lies before the end
    fresh = copies_of(PointMlpModel)
    finished = train(config, training_set, tmp_path, model=fresh())
    assert load_train_state(periodic_checkpoints(tmp_path / "checkpoints")[-1]).progress.step < finished.steps
    rows = finished.log_csv.read_text()
    model, forwards = fresh(), []
    model.register_forward_hook(lambda *_: forwards.append(1))
    again = train(config, training_set, tmp_path, model=model)
    assert not forwards, "the finished run was trained or mined again"
    assert_same_weights(again, finished)
    assert again.stopped is None and again.trained_steps == finished.trained_steps and again.final_loss == finished.final_loss
    assert again.log_csv.read_text() == rows, "no step was trained again"


def test_a_run_resumes_with_other_run_settings_to_the_same_weights(tmp_path):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config()
    fresh = copies_of(PointMlpModel)
    straight = train(config, training_set, tmp_path / "straight", model=fresh())
    run = tmp_path / "run"
    done = train(config, training_set, run, model=fresh())
    for later in [*periodic_checkpoints(run / "checkpoints")[1:], done.checkpoint]:
        later.unlink()
    moved = config.model_validate(
        {**config.model_dump(mode="json"), "keep_checkpoints": 7, "checkpoint_every_subsets": 2, "render_workers": 3, "describe_workers": 2, "whitening": {"method": "learned"}}
    )
    resumed = train(moved, training_set, run, model=fresh())
    assert_same_weights(resumed, straight)
    assert load_train_state(resumed.checkpoint).train_config["keep_checkpoints"] == 7


def test_mining_by_worker_processes_trains_the_same_weights(tmp_path, monkeypatch):
    from salsa_core.train import model_workers

    monkeypatch.setattr(model_workers, "MIN_FRAMES_PER_WORKER", 4)
    training_set = TrainingSet([toy_sequence(0, scans=16)])
    fresh = copies_of(PointMlpModel)
    results = [
        train(tiny_config(optim={"epochs": 1}, triplets={"queries_per_subset": 8}, describe_workers=workers), training_set, tmp_path / str(workers), model=fresh())
        for workers in (1, 2)
    ]
    assert results[0].trained_steps > 0
    assert_same_weights(results[1], results[0])


def test_no_positive_is_refused(tmp_path):
    far = ArraySequence("far", "w", [np.ones((50, 3), np.float32)] * 2, np.stack([np.eye(4), make_transform(translation=[100, 0, 0])]), np.arange(2.0))
    with pytest.raises(ValueError, match="no frame has a positive"):
        train(tiny_config(), TrainingSet([far]), tmp_path, model=PointMlpModel())


def test_checkpoint_of_another_config_is_refused(tmp_path):
    training_set = TrainingSet([toy_sequence(0)])
    train(tiny_config(optim={"epochs": 1}), training_set, tmp_path, model=PointMlpModel())
    with pytest.raises(ValueError, match=r"another TrainConfig \(changed: seed\)"):
        train(tiny_config(optim={"epochs": 1}, seed=5), training_set, tmp_path, model=PointMlpModel())


def test_default_model_is_the_salsa_network_of_the_config(tmp_path):
    config = tiny_config(optim={"epochs": 1})
    result = train(config, TrainingSet([toy_sequence(0)]), tmp_path)
    state = load_train_state(result.checkpoint)
    assert state.model_config["channels"] == TINY_MODEL["channels"]
    assert result.trained_steps > 0 and np.isfinite(result.final_loss)


# Its first batch is skipped: the schedule steps before the optimizer ever has, which torch warns of.
@pytest.mark.filterwarnings("error:Detected call of:UserWarning")
def test_the_progress_bar_counts_skipped_steps_to_its_total(tmp_path, monkeypatch):
    import salsa_core.train.trainer as trainer_module

    bars, calls = [], []

    class RecordedBar:
        def __init__(self, total, initial, **kwargs):
            self.total, self.counted = total, initial
            bars.append(self)

        def update(self, n=1):
            self.counted += n

        def set_postfix(self, *args, **kwargs):
            pass

        write = close = set_postfix

    def every_other_batch_unusable(*args, **kwargs):
        calls.append(None)
        return None if len(calls) % 2 else build_triplet_batch(*args, **kwargs)

    monkeypatch.setattr(trainer_module, "tqdm", RecordedBar)
    monkeypatch.setattr(trainer_module, "build_triplet_batch", every_other_batch_unusable)
    result = train(tiny_config(progress=True), TrainingSet([toy_sequence(0)]), tmp_path, model=PointMlpModel())
    assert 0 < result.trained_steps < result.steps
    assert [(bar.total, bar.counted) for bar in bars] == [(result.steps, result.steps)]
