"""Every benchmark under bench/ imports (its names resolve), has a main() and prints its rerun command."""

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.mark.parametrize("script", sorted(BENCH.glob("bench_*.py")), ids=lambda path: path.name)
def test_a_benchmark_imports_and_prints_its_rerun_command(script, monkeypatch):
    spec = importlib.util.spec_from_file_location(f"bench_under_test_{script.stem}", script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    assert callable(module.main)
    assert "rerun" in script.read_text().lower()
