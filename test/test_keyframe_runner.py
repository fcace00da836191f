"""salsa_core.keyframe_runner's worker process at its edges: a parent that dies without closing it,
a request whose error cannot be pickled back, jobs and requests that race ``close``, and a worker
killed in the middle of a reply."""

from __future__ import annotations

import fcntl
import logging
import os
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from salsa_core.config import load_config
from salsa_core.factories import make_extractor
from salsa_core.keyframe_backend import KeyframeJob
from salsa_core.keyframe_runner import KeyframeWorkerError, ProcessRunner, ThreadRunner
from salsa_core.types import Keyframe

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


def _within(timeout_s: float, function, *args):
    """``function(*args)`` on a thread: its result or exception, or a failure if it hangs."""
    outcome: dict = {}

    def run():
        try:
            outcome["value"] = function(*args)
        except BaseException as error:  # noqa: BLE001: examined by the test
            outcome["error"] = error

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), f"{function.__name__}{args} hangs"
    return outcome


def _call_within(runner: ProcessRunner, timeout_s: float, *args):
    """``runner.call(*args)`` on a thread: its result or exception, or a failure if it hangs."""
    return _within(timeout_s, runner.call, *args)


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


def _job(keyframe_id: int) -> KeyframeJob:
    rng = np.random.default_rng(keyframe_id)
    points = np.column_stack([rng.uniform(-20, 20, (3000, 2)), rng.uniform(0, 3, 3000)])
    return KeyframeJob(Keyframe(keyframe_id, float(keyframe_id), np.eye(4), points.astype(np.float32)), points)


class _SlowPut:
    """The runner's command queue with a pause before each job or request is sent: the caller's
    thread preempted between deciding to send a command and sending it."""

    def __init__(self, inner, delay_s: float):
        self._inner, self._delay_s = inner, delay_s

    def put(self, command) -> None:
        if command is not None:
            time.sleep(self._delay_s)
        self._inner.put(command)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def test_a_job_or_request_racing_close_is_done_or_refused_never_lost():
    runner = _runner()
    runner._commands = _SlowPut(runner._commands, 0.5)
    outcomes: dict = {}

    def submit():
        try:
            outcomes["submitted"] = runner.submit(_job(0), block=True)
        except Exception as error:  # noqa: BLE001: examined by the test
            outcomes["submitted"] = error

    def call():
        try:
            outcomes["called"] = runner.call("keyframe_stamps")
        except Exception as error:  # noqa: BLE001: examined by the test
            outcomes["called"] = error

    threads = [threading.Thread(target=submit, daemon=True), threading.Thread(target=call, daemon=True)]
    for thread in threads:
        thread.start()
    time.sleep(0.1)  # both have been let in
    runner.close()
    for thread in threads:
        thread.join(10.0)
        assert not thread.is_alive(), "a request sent as the runner closed is never answered"
    if outcomes["submitted"] is True:
        assert runner.summary().keyframes == 1, "a job accepted as the runner closed was never done"
    else:
        assert isinstance(outcomes["submitted"], KeyframeWorkerError), outcomes
    called = outcomes["called"]
    assert isinstance(called, KeyframeWorkerError) or called in ({}, {0: 0.0}), outcomes


_STALL_LOGGER = "test_keyframe_runner.stall"
_HALF_A_PIPE = 32 * 1024
"""Bytes waiting in a pipe that only a message far larger than the pipe's 64 KiB, half written, reaches
here (the worker's other messages and commands are under 2 KiB)."""
_MAP_VOXEL_M = 0.1


def _largest_pipe_backlog() -> int:
    """The most bytes waiting to be read in any pipe this process holds an end of."""
    largest = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{fd}").startswith("pipe:"):
                largest = max(largest, struct.unpack("i", fcntl.ioctl(int(fd), termios.FIONREAD, b"\0" * 4))[0])
        except OSError:  # closed meanwhile
            continue
    return largest


def _kill_this_process_once_a_large_message_is_half_sent() -> None:
    """SIGKILL this process once one of its pipes holds more than _HALF_A_PIPE (give up after 60 s)."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if _largest_pipe_backlog() > _HALF_A_PIPE:
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(0.01)


class _KillsItsWorkerMidReply:
    """The configured extractor. Describing the first keyframe, it logs a record on _STALL_LOGGER (the
    parent's listener then stops reading: _StallUntilGone) and starts a thread that SIGKILLs the worker
    process once one of its pipes holds more than _HALF_A_PIPE: the worker is then blocked in the middle
    of writing a large reply, with part of it on the pipe."""

    def __init__(self, config):
        self._config = config
        self._inner = None

    def compute(self, points):
        if self._inner is None:
            self._inner = make_extractor(self._config)
            logging.getLogger(_STALL_LOGGER).warning("the parent stops reading until this worker is gone")
            threading.Thread(target=_kill_this_process_once_a_large_message_is_half_sent, daemon=True).start()
        return self._inner.compute(points)


class _StallUntilGone(logging.Handler):
    """In the parent: handling a record holds the listener thread until process ``pid`` is gone (60 s at most)."""

    def __init__(self, pid: int):
        super().__init__()
        self.pid = pid

    def emit(self, record: logging.LogRecord) -> None:
        deadline = time.monotonic() + 60.0
        while not _gone(self.pid) and time.monotonic() < deadline:
            time.sleep(0.05)


def test_a_worker_killed_in_the_middle_of_a_large_reply_is_a_clear_error_not_a_hang():
    """The worker is SIGKILLed (as by the OOM killer) in the middle of writing a 24 MB map_cloud reply,
    and the parent then reads the part of it on the pipe: the call raises KeyframeWorkerError, as for any
    dead worker, and close returns."""
    config = load_config(None, {"worker": "process"})
    runner = ProcessRunner(config, extractor=_KillsItsWorkerMidReply(config))
    stall = _StallUntilGone(runner.pid)
    logging.getLogger(_STALL_LOGGER).addHandler(stall)
    try:
        job = _job(0)
        axes = (np.arange(200), np.arange(100), np.arange(100))  # 2 million points, one per map voxel: a 24 MB map cloud
        job.keyframe.points = ((np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) + 0.5) * _MAP_VOXEL_M).astype(np.float32)
        assert runner.submit(job, block=True)
        outcome = _call_within(runner, 60.0, "map_cloud", _MAP_VOXEL_M)
        assert isinstance(outcome.get("error"), KeyframeWorkerError), outcome
        assert "died (killed by SIGKILL, exit code -9" in str(outcome["error"])
        assert runner.error is outcome["error"]
    finally:
        logging.getLogger(_STALL_LOGGER).removeHandler(stall)
        assert "error" not in _within(60.0, runner.close)


class _HeldBackend:
    """A stand-in KeyframeBackend whose keyframe job waits until the test releases it."""

    def __init__(self) -> None:
        self.started, self.release = threading.Event(), threading.Event()

    def process(self, job) -> None:
        self.started.set()
        self.release.wait(30.0)


def test_a_thread_runner_flush_queued_behind_the_end_of_the_queue_returns_and_submit_after_close_is_refused():
    """A flush whose marker lands after close's end of the queue (close raced it) returns once the
    worker has ended, instead of waiting for a marker no thread will reach; a closed runner refuses jobs."""
    backend = _HeldBackend()
    runner = ThreadRunner(backend, queue_size=4)
    assert runner.submit("the first keyframe", block=True)
    assert backend.started.wait(10.0)
    runner._queue.put(None)  # what a racing close() puts, before the flush's marker
    flusher = threading.Thread(target=runner.flush)
    flusher.start()
    backend.release.set()
    flusher.join(30.0)
    assert not flusher.is_alive(), "flush waited for a marker behind the end of the queue"
    runner.close()
    with pytest.raises(KeyframeWorkerError, match="closed"):
        runner.submit("a later keyframe", block=True)
    runner.flush()  # closed: returns at once
