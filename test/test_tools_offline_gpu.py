"""tools/train_on_offline_gpu.sh: its arguments are checked, and (slow) a whole run on the CPU
trains, whitens and exports weights that load, with the training log beside them."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from salsa_core.descriptor.checkpoint import load_checkpoint
from test_cli import tiny_train_config

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "train_on_offline_gpu.sh"


def run_script(*args: str, **env: str) -> subprocess.CompletedProcess:
    """The script on the CPU with this interpreter, which has every package (no wheels installed)."""
    environment = {**os.environ, "PYTHON": sys.executable, "DEVICE": "cpu", "WHEELS": "/nonexistent", **env}
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=ROOT, env=environment, capture_output=True, text=True, timeout=900)


def test_wrong_arguments_print_the_usage_and_exit_2():
    result = run_script("only-a-config.yaml")
    assert result.returncode == 2
    assert "usage:" in result.stderr


def test_a_budget_that_leaves_no_training_time_is_refused(tmp_path):
    result = run_script("config/train_salsa_gpu.yaml", "10", str(tmp_path / "out"), FIT_RESERVE_S="3600")
    assert result.returncode == 2
    assert "no time left to train" in result.stdout  # once the log is open, stderr goes with stdout into it
    assert (tmp_path / "out" / "train_on_offline_gpu.log").is_file()


@pytest.mark.slow
def test_a_cpu_run_exports_weights_that_load(tmp_path):
    config = tmp_path / "tiny.yaml"
    simulated = {"kind": "sim", "preset": "demo", "seed": 11, "sensor": "vlp16", "step": 30, "overrides": {"route": {"duration_s": 100}}}
    config.write_text(yaml.safe_dump({**tiny_train_config([simulated]), "render_workers": 1, "describe_workers": 1}))
    out = tmp_path / "out"
    result = run_script(str(config), "900", str(out), RUN=str(tmp_path / "run"), FIT_RESERVE_S="120")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    weights = load_checkpoint(out / "salsa.pt")
    assert weights.metadata.pca_fitted
    assert weights.metadata.extra["trained_steps"] == weights.metadata.extra["total_steps"] == 2
    assert (out / "train_log.csv").read_text().count("\n") >= 3
    assert "== done" in (out / "train_on_offline_gpu.log").read_text()
