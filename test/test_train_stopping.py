"""Stopping a training run early (time limit, SIGINT, SIGTERM) and resuming it exactly."""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from torch.nn import functional as F

from salsa_core.train.checkpoint import load_train_state, save_train_state
from salsa_core.train.datasets import TrainingSet
from salsa_core.stopping import StopRequest
from salsa_core.train import model_workers
from salsa_core.train.toy import PointMlpModel, toy_sequence
from salsa_core.train.trainer import FINAL_CHECKPOINT, train
from test_train_trainer import assert_same_weights, copies_of, tiny_config


class DropoutModel(PointMlpModel):
    """The stand-in model with dropout on its local features, so training draws on torch's global random state."""

    def local_features(self, batch):
        return F.dropout(super().local_features(batch), p=0.3, training=self.training)


@pytest.fixture
def fresh():
    return copies_of(DropoutModel)


def _logged_steps(result):
    return [int(row["step"]) for row in csv.DictReader(result.log_csv.open())]


@pytest.mark.parametrize("frozen_backbone", [False, True])
def test_a_run_stopped_after_every_step_resumes_to_the_weights_of_an_uninterrupted_run(tmp_path, fresh, frozen_backbone):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config(frozen_backbone={"enabled": frozen_backbone}, augment={"enabled": True})
    straight = train(config, training_set, tmp_path / "straight", model=fresh())
    run = tmp_path / "chunks"
    result = train(config, training_set, run, model=fresh(), stop=StopRequest(0.0))
    calls, within_subset, between_subsets = 1, 0, 0
    while result.stopped is not None:
        assert result.stopped == "time limit of 0 s reached"
        assert not (run / "checkpoints" / FINAL_CHECKPOINT).exists()
        state = load_train_state(result.checkpoint)
        assert (state.subset is not None) == (state.progress.batch > 0)
        within_subset += state.progress.batch > 0
        between_subsets += state.progress.batch == 0
        result = train(config, training_set, run, model=fresh(), stop=StopRequest(0.0))
        calls += 1
    assert within_subset > 0 and between_subsets > 0, "the toy schedule stops both inside subsets and between them"
    assert result.checkpoint == run / "checkpoints" / FINAL_CHECKPOINT and result.trained_steps == straight.trained_steps
    assert result.final_loss == straight.final_loss, "the last epoch's mean loss counts the steps of every chunk"
    assert_same_weights(result, straight)
    assert _logged_steps(result) == _logged_steps(straight)


@pytest.mark.parametrize("signal_number", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_run_after_its_step_with_a_checkpoint_that_resumes_exactly(tmp_path, fresh, signals_heeded, signal_number):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config(augment={"enabled": True})
    straight = train(config, training_set, tmp_path / "straight", model=fresh())
    model = fresh()
    forwards = 0

    def signal_on_the_fifth_forward(_module, _inputs, _output):
        nonlocal forwards
        forwards += 1
        if forwards == 5:
            os.kill(os.getpid(), signal_number)

    hook = model.register_forward_hook(signal_on_the_fifth_forward)
    before = signal.getsignal(signal_number)
    stopped = train(config, training_set, tmp_path / "run", model=model, stop=StopRequest())
    hook.remove()
    assert stopped.stopped == f"{signal.Signals(signal_number).name} received"
    assert signal.getsignal(signal_number) is before, "the run's handler is removed when it returns"
    assert 0 < stopped.trained_steps < straight.trained_steps
    assert stopped.checkpoint.is_file() and stopped.curves_png.is_file()
    resumed = train(config, training_set, tmp_path / "run", model=fresh())
    assert resumed.stopped is None
    assert_same_weights(resumed, straight)


def test_a_signal_during_the_first_mining_stops_before_any_step_and_loses_nothing(tmp_path, fresh, signals_heeded):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config(augment={"enabled": True}, triplets={"mining_batch_size": 4})  # several mining batches
    straight = train(config, training_set, tmp_path / "straight", model=fresh())
    model = fresh()
    sent = []

    def signal_on_the_first_mining_batch(module, *_):
        if not module.training and not sent:
            sent.append(os.kill(os.getpid(), signal.SIGINT))

    hook = model.register_forward_hook(signal_on_the_first_mining_batch)
    stopped = train(config, training_set, tmp_path / "run", model=model, stop=StopRequest())
    hook.remove()
    assert stopped.stopped == "SIGINT received" and stopped.trained_steps == 0
    state = load_train_state(stopped.checkpoint)
    assert (state.progress.epoch, state.progress.subset, state.progress.step, state.progress.batch) == (0, 0, 0, 0) and state.subset is None
    assert_same_weights(train(config, training_set, tmp_path / "run", model=fresh()), straight)


_GROUP_SIGTERM_SCRIPT = """
import json, os, signal, sys
sys.path.insert(0, sys.argv[3])
import torch
from salsa_core.stopping import StopRequest
from salsa_core.train import model_workers
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.toy import PointMlpModel, toy_sequence
from salsa_core.train.trainer import train
from test_train_stopping import WORKER_MINING
from test_train_trainer import tiny_config


class SignallingSet(TrainingSet):
    loads = 0

    def load(self, frame):  # in this process only: the workers get loaded clouds
        SignallingSet.loads += 1
        if SignallingSet.loads == int(sys.argv[2]):
            os.killpg(0, signal.SIGTERM)
        return super().load(frame)


if __name__ == "__main__":
    model_workers.MIN_FRAMES_PER_WORKER = 1
    torch.manual_seed(0)
    result = train(tiny_config(**WORKER_MINING), SignallingSet([toy_sequence(0)]), sys.argv[1], model=PointMlpModel(), stop=StopRequest())
    print(json.dumps({"stopped": result.stopped, "steps": result.trained_steps, "checkpoint": str(result.checkpoint)}))
"""

WORKER_MINING = {"triplets": {"mining_batch_size": 2}, "describe_workers": 2}
"""Mining in batches of 2 frames by 2 worker processes (with MIN_FRAMES_PER_WORKER at 1)."""


@pytest.mark.parametrize("signal_at_load", [3, 7])
def test_a_sigterm_to_the_process_group_during_worker_mining_stops_the_run_with_its_checkpoint(tmp_path, monkeypatch, signal_at_load):
    """The workers die with the trainer's SIGTERM; the run still stops at its subset's start and resumes exactly.

    Load 3 comes while the workers start, load 7 while they describe. Before, the run died of
    BrokenProcessPool, or hung in the pool's clean-up when a worker had started after the signal.
    """
    script = tmp_path / "group_sigterm.py"
    script.write_text(_GROUP_SIGTERM_SCRIPT)
    run = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, str(script), str(run), str(signal_at_load), str(Path(__file__).parent)],
        capture_output=True, text=True, timeout=120, start_new_session=True,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["stopped"] == "SIGTERM received" and result["steps"] == 0
    state = load_train_state(Path(result["checkpoint"]))
    assert (state.progress.step, state.progress.batch) == (0, 0) and state.subset is None
    monkeypatch.setattr(model_workers, "MIN_FRAMES_PER_WORKER", 1)
    config, training_set, fresh = tiny_config(**WORKER_MINING), TrainingSet([toy_sequence(0)]), copies_of(PointMlpModel)
    assert_same_weights(train(config, training_set, run, model=fresh()), train(config, training_set, tmp_path / "straight", model=fresh()))


def test_a_time_limit_reached_during_a_later_mining_stops_at_that_subset_s_start(tmp_path, fresh):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config(augment={"enabled": True}, triplets={"mining_batch_size": 4})  # several mining batches
    straight = train(config, training_set, tmp_path / "straight", model=fresh())
    stop = StopRequest()
    model = fresh()
    training_forwards = 0

    def limit_once_mining_follows_a_step(module, *_):
        nonlocal training_forwards
        if module.training:
            training_forwards += 1
        elif training_forwards and stop.time_limit_s is None:
            stop.time_limit_s = 0.0

    hook = model.register_forward_hook(limit_once_mining_follows_a_step)
    stopped = train(config, training_set, tmp_path / "run", model=model, stop=stop)
    hook.remove()
    state = load_train_state(stopped.checkpoint)
    assert stopped.stopped == "time limit of 0 s reached" and stopped.trained_steps > 0
    assert state.progress.batch == 0 and state.subset is None and (state.progress.epoch, state.progress.subset) > (0, 0)
    assert_same_weights(train(config, training_set, tmp_path / "run", model=fresh()), straight)


def test_an_ignored_signal_stays_ignored(tmp_path, fresh, signals_heeded):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    model = fresh()
    hook = model.register_forward_hook(lambda *_: os.kill(os.getpid(), signal.SIGTERM))
    result = train(tiny_config(optim={"epochs": 1}), TrainingSet([toy_sequence(0)]), tmp_path, model=model, stop=StopRequest())
    hook.remove()
    assert result.stopped is None and result.checkpoint.name == FINAL_CHECKPOINT
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN


def test_a_run_without_a_stop_leaves_the_signal_handlers_alone(tmp_path, fresh):
    before = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    seen = []
    model = fresh()
    hook = model.register_forward_hook(lambda *_: seen.append(signal.getsignal(signal.SIGINT)))
    train(tiny_config(optim={"epochs": 1}), TrainingSet([toy_sequence(0)]), tmp_path, model=model)
    hook.remove()
    assert seen and all(handler is before[signal.SIGINT] for handler in seen)
    assert {number: signal.getsignal(number) for number in before} == before


def test_a_mid_subset_checkpoint_resumes_only_with_as_many_processes(tmp_path, fresh):
    training_set = TrainingSet([toy_sequence(0)])
    config = tiny_config()
    result = train(config, training_set, tmp_path, model=fresh(), stop=StopRequest(0.0))
    state = load_train_state(result.checkpoint)
    assert state.progress.batch > 0
    two_processes = dataclasses.replace(state.subset, rng_states=state.subset.rng_states * 2)
    save_train_state(result.checkpoint, dataclasses.replace(state, subset=two_processes))
    with pytest.raises(ValueError, match="mid-subset by 2 process"):
        train(config, training_set, tmp_path, model=fresh())


def test_a_negative_time_limit_is_refused():
    with pytest.raises(ValueError, match="negative"):
        StopRequest(-1.0)
