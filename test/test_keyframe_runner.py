"""salsa_core.keyframe_runner's worker process at its edges: a parent that dies without closing it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _gone(pid: int) -> bool:
    """The process has exited (a zombie not yet reaped counts as exited)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


_PARENT_DIES_SCRIPT = """
import os, signal
from salsa_core.config import load_config
from salsa_core.keyframe_runner import ProcessRunner

if __name__ == "__main__":
    runner = ProcessRunner(load_config(None, {"worker": "process"}))
    runner.flush()
    print(runner.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # as the OOM killer, or a SIGTERM to the parent alone, ends it: no close
"""


def test_a_worker_process_whose_parent_died_without_closing_it_ends_by_itself(tmp_path):
    script = tmp_path / "parent_dies.py"
    script.write_text(_PARENT_DIES_SCRIPT)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == -signal.SIGKILL, done.stderr[-3000:]
    worker = int(done.stdout.split()[0])
    try:
        deadline = time.monotonic() + 15.0
        while not _gone(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _gone(worker), "the worker process outlived its parent"
    finally:
        if not _gone(worker):
            os.kill(worker, signal.SIGKILL)
