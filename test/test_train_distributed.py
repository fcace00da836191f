"""Data-parallel training: torchrun with 2 CPU processes on gloo trains the same model as 1 process."""

import csv
import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from salsa_core.config.train import TrainConfig
from salsa_core.train.checkpoint import load_train_state

WORKER = textwrap.dedent(
    """
    import json, os, sys
    import torch
    from salsa_core.config.train import TrainConfig
    from salsa_core.train.datasets import TrainingSet
    from salsa_core.stopping import StopRequest
    from salsa_core.train.toy import PointMlpModel, toy_sequence
    from salsa_core.train.trainer import train

    config = TrainConfig.model_validate(json.loads(open(sys.argv[1]).read()))
    torch.manual_seed(0)
    model = PointMlpModel()
    # argv[3]: a time limit in seconds, or "mining": a limit of 0 s set during the first mining pass after a step
    stop = StopRequest(None if sys.argv[3] == "mining" else float(sys.argv[3])) if len(sys.argv) > 3 else None
    if len(sys.argv) > 3 and sys.argv[3] == "mining":
        trained = []
        def limit(module, *_):
            if module.training:
                trained.append(1)
            elif trained and stop.time_limit_s is None:
                stop.time_limit_s = 0.0
        model.register_forward_hook(limit)
    result = train(config, TrainingSet([toy_sequence(0), toy_sequence(1)]), sys.argv[2], model=model, stop=stop)
    rank = os.environ.get("RANK", "0")
    torch.save(result.model.state_dict(), f"{sys.argv[2]}/rank{rank}.pt")
    open(f"{sys.argv[2]}/stopped{rank}.txt", "w").write(result.stopped or "")
    """
)


# a model with buffers (BatchNorm: a DDP forward broadcasts them) and a frame without a voxel
# after preprocessing (sunk below the ground), so that some steps have a usable share on one
# process only
BUFFERED_WORKER = textwrap.dedent(
    """
    import json, os, sys
    import numpy as np
    import torch
    from torch import nn
    from salsa_core.config.train import TrainConfig
    from salsa_core.train.datasets import ArraySequence, TrainingSet
    from salsa_core.train.toy import PointMlpModel, toy_sequence
    from salsa_core.train.trainer import train

    class BufferedModel(PointMlpModel):
        def __init__(self):
            super().__init__()
            self.local = nn.Sequential(nn.Linear(4, 32), nn.BatchNorm1d(32), nn.ReLU(), nn.Linear(32, 8))

    config = TrainConfig.model_validate(json.loads(open(sys.argv[1]).read()))
    torch.manual_seed(0)
    toy = toy_sequence(0)
    clouds = [toy.load(i) for i in range(len(toy))]
    clouds[3] = clouds[3] - np.array([0.0, 0.0, 50.0], dtype=np.float32)
    holey = ArraySequence("holey", "holey", clouds, toy.poses, toy.stamps)
    result = train(config, TrainingSet([holey, toy_sequence(1)]), sys.argv[2], model=BufferedModel())
    open(f"{sys.argv[2]}/trained{os.environ.get('RANK', '0')}.txt", "w").write(str(result.trained_steps))
    """
)


def _config(tmp_path, mining_batch_size=16, batch_size=4, ground_height_m=None):
    config = TrainConfig.model_validate(
        {
            "seed": 3,
            "progress": False,
            "num_threads": 1,
            "preprocess": {"ground_height_m": ground_height_m},
            # every query kept (margin 4 on unit vectors): batches of 4, 4, 2 split evenly over 2 processes
            "triplets": {
                "positive_radius_m": 3.0, "negative_radius_m": 8.0, "queries_per_subset": 10, "negatives_per_subset": 8, "mining_margin": 4.0,
                "mining_batch_size": mining_batch_size,
            },
            # no subsampling inside the local loss, so both runs see the same pairs
            "loss": {"max_positive_pairs": 100000, "hard_negative_samples": 100000},
            "augment": {"enabled": False},
            "optim": {"epochs": 2, "batch_size": batch_size},
        }
    )
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config.model_dump(mode="json")))
    return path


def _run(command, tmp_path, timeout_s=300):
    # torchrun keeps a log folder per run under the temporary directory and never removes it
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env) as process:
        try:
            stdout, stderr = process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            # torchrun passes a SIGTERM on to its workers (a SIGKILL would leave them running)
            process.terminate()
            process.communicate(timeout=60)
            pytest.fail(f"{command[-3:]} did not finish within {timeout_s} s")
    assert process.returncode == 0, stdout[-3000:] + stderr[-3000:]


def _ddp_and_single(tmp_path, config):
    """Train with torchrun (2 processes) and in one process; returns the rank-0 weights of both
    and their training logs."""
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script), str(config), str(tmp_path / "ddp")], tmp_path)
    _run([sys.executable, str(script), str(config), str(tmp_path / "single")], tmp_path)
    ddp_log = list(csv.DictReader((tmp_path / "ddp" / "train_log.csv").open()))
    single_log = list(csv.DictReader((tmp_path / "single" / "train_log.csv").open()))
    return torch.load(tmp_path / "ddp" / "rank0.pt", weights_only=True), torch.load(tmp_path / "single" / "rank0.pt", weights_only=True), ddp_log, single_log


def test_torchrun_two_cpu_processes_weigh_an_uneven_split_as_one_process(tmp_path):
    # every query kept: two batches of 5 triplets per subset, 3 on rank 0 and 2 on rank 1
    ddp, single, ddp_log, single_log = _ddp_and_single(tmp_path, _config(tmp_path, batch_size=5))
    assert [r["step"] for r in ddp_log] == [r["step"] for r in single_log] and len(ddp_log) >= 4
    assert all(int(r["triplets"]) == 5 for r in ddp_log)
    for ours, reference in zip(ddp_log, single_log):
        for column in ("loss", "triplet_loss", "local_loss", "local_pairs"):
            assert float(ours[column]) == pytest.approx(float(reference[column]), rel=1e-4), (ours["step"], column)
    for name, value in ddp.items():
        torch.testing.assert_close(value, single[name], rtol=0, atol=1e-3, msg=f"DDP and single-process differ on {name}")


def test_torchrun_two_cpu_processes_skip_together_a_share_without_a_voxel(tmp_path):
    # batches of 2: one triplet per process, and the triplets of frame 3 have a cloud without a voxel
    script = tmp_path / "buffered_worker.py"
    script.write_text(BUFFERED_WORKER)
    config = _config(tmp_path, batch_size=2, ground_height_m=-5.0)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script), str(config)]
    _run([*torchrun, str(tmp_path / "ddp")], tmp_path, timeout_s=120)  # before, it hung in the first such step
    trained = {(tmp_path / "ddp" / f"trained{rank}.txt").read_text() for rank in (0, 1)}
    assert len(trained) == 1 and 0 < int(trained.pop()) < load_train_state(tmp_path / "ddp" / "checkpoints" / "final.pt").progress.step


def test_torchrun_two_cpu_processes_match_one_process(tmp_path):
    _, single, ddp_log, single_log = _ddp_and_single(tmp_path, _config(tmp_path))
    rank0 = torch.load(tmp_path / "ddp" / "rank0.pt", weights_only=True)
    rank1 = torch.load(tmp_path / "ddp" / "rank1.pt", weights_only=True)
    for name, value in rank0.items():
        torch.testing.assert_close(rank1[name], value, rtol=0, atol=0, msg=f"ranks disagree on {name}")
        # Adam turns float-rounding differences of near-zero gradients into ~1e-4 weight differences
        torch.testing.assert_close(value, single[name], rtol=0, atol=1e-3, msg=f"DDP and single-process differ on {name}")
    assert [r["step"] for r in ddp_log] == [r["step"] for r in single_log] and len(ddp_log) >= 6
    for ours, reference in zip(ddp_log, single_log):
        assert float(ours["loss"]) == pytest.approx(float(reference["loss"]), rel=1e-4)
    assert float(ddp_log[-1]["loss"]) < float(ddp_log[0]["loss"])
    state = load_train_state(tmp_path / "ddp" / "checkpoints" / "final.pt")
    assert state.metadata["world_size"] == 2 and state.metadata["trained_steps"] > 0
    assert TrainConfig.model_validate(state.train_config).optim.batch_size == 4


def _stopped_then_resumed(tmp_path, config, stop):
    """Train with torchrun (2 processes) straight, and again with ``stop`` (the worker's argv[3])
    then resumed; assert both processes stopped on the time limit and the resumed weights are the
    straight run's, bit for bit. Returns the stopped run's newest training state."""
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script), str(config)]
    _run([*torchrun, str(tmp_path / "straight")], tmp_path)
    _run([*torchrun, str(tmp_path / "run"), stop], tmp_path)
    assert {(tmp_path / "run" / f"stopped{rank}.txt").read_text() for rank in (0, 1)} == {"time limit of 0 s reached"}
    state = load_train_state(sorted((tmp_path / "run" / "checkpoints").glob("step_*.pt"))[-1])
    _run([*torchrun, str(tmp_path / "run")], tmp_path)
    straight = torch.load(tmp_path / "straight" / "rank0.pt", weights_only=True)
    for rank in (0, 1):
        resumed = torch.load(tmp_path / "run" / f"rank{rank}.pt", weights_only=True)
        for name, value in straight.items():
            torch.testing.assert_close(resumed[name], value, rtol=0, atol=0, msg=f"rank {rank}: {name}")
    return state


def test_torchrun_two_cpu_processes_stop_together_and_resume_exactly(tmp_path):
    state = _stopped_then_resumed(tmp_path, _config(tmp_path), "0")  # stops after its first step, inside the first subset
    assert state.progress.batch == 1 and len(state.subset.rng_states) == 2


def test_torchrun_two_cpu_processes_stop_together_during_mining_and_resume_exactly(tmp_path):
    state = _stopped_then_resumed(tmp_path, _config(tmp_path, mining_batch_size=2), "mining")  # several mining batches per process
    assert state.progress.batch == 0 and state.subset is None and state.metadata["trained_steps"] > 0
