"""Shared test fixtures and paths."""

import os
import signal
from pathlib import Path

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "77")
import salsa_core  # noqa: E402,F401  before any test module loads torch: it sets OMP_WAIT_POLICY=PASSIVE

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    """../shared/data beside the checkout; tests that need it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real LiDAR excerpts not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def signals_heeded():
    """SIGINT and SIGTERM with their default handlers (a test run in a background job inherits SIGINT ignored)."""
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    for number, handler in previous.items():
        signal.signal(number, handler)
