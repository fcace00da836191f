"""salsa_core.keyframe_runner's worker process at its edges: a parent that dies without closing it,
and a request whose error cannot be pickled back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from salsa_core.config import load_config
from salsa_core.keyframe_runner import KeyframeWorkerError, ProcessRunner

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


def _runner() -> ProcessRunner:
    runner = ProcessRunner(load_config(None, {"worker": "process"}))
    runner.flush()  # started and answering
    return runner


class _TwoArgumentError(Exception):
    """Pickles, but cannot be unpickled (its ``args`` do not fit its ``__init__``)."""

    def __init__(self, what, why):
        super().__init__(f"{what}: {why}")


class _LockHoldingError(Exception):
    """Cannot be pickled (it holds a lock)."""

    def __init__(self):
        super().__init__("holds a lock")
        self.lock = threading.Lock()


class _UnreadableSession:
    """A session whose pose graph raises ``error`` when the worker reads it (``restore``)."""

    def __init__(self, error: str):
        self.error = error

    @property
    def graph(self):
        raise _TwoArgumentError("graph", "unreadable") if self.error == "two arguments" else _LockHoldingError()


def _call_within(runner: ProcessRunner, timeout_s: float, *args):
    """``runner.call(*args)`` on a thread: its result or exception, or a failure if it hangs."""
    outcome: dict = {}

    def call():
        try:
            outcome["value"] = runner.call(*args)
        except BaseException as error:  # noqa: BLE001: examined by the test
            outcome["error"] = error

    thread = threading.Thread(target=call, daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), f"call{args} hangs"
    return outcome


def test_a_request_whose_error_cannot_travel_back_raises_it_by_name_and_the_worker_goes_on():
    runner = _runner()
    try:
        for error, text in (("two arguments", "_TwoArgumentError: graph: unreadable"), ("lock", "_LockHoldingError: holds a lock")):
            outcome = _call_within(runner, 20.0, "restore", _UnreadableSession(error))
            assert isinstance(outcome.get("error"), RuntimeError) and not isinstance(outcome["error"], KeyframeWorkerError), outcome
            assert text in str(outcome["error"]) and "Traceback" in str(outcome["error"])
            assert _call_within(runner, 20.0, "keyframe_stamps") == {"value": {}}
        assert runner.error is None
    finally:
        runner.close()
