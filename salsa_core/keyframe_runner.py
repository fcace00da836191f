"""Where the pipeline's KeyframeBackend runs (``PipelineConfig.worker``):

- ``inline``: on the caller's thread, inside ``process_scan``.
- ``thread``: on a worker thread behind a bounded queue. KISS-ICP keeps the GIL while it
  registers, so odometry and the keyframe stages still take turns on one interpreter.
- ``process``: in a worker process (multiprocessing, ``spawn`` start: never ``fork``, the ROS node
  has DDS threads) with its own interpreter and GIL. Jobs and requests travel down one FIFO
  command queue; results, replies and the worker's log records come back on one one-way result
  pipe, read by a listener thread in the parent that keeps the latest BackendSummary and the pending
  loop decisions. Requests (``call``) are answered after every job queued before them, so
  ``flush``/``save`` see every keyframe submitted so far. With ``worker_describe_ahead`` a second
  thread of the worker describes the next keyframe while the first closes the loops of the one
  before (the same results: the descriptor reads no other state). A worker process that dies, even
  in the middle of a message, makes the next call raise ``KeyframeWorkerError`` instead of hanging:
  it holds the result pipe's only write end, so its death ends the pipe.

Every runner has ``submit(job, block) -> bool`` (False: the queue was full and ``block`` is
False), ``call(method, *args)`` (a KeyframeBackend method's result), ``summary()`` and
``take_decisions()`` (non-blocking), ``queue_depth()``, ``flush()`` and ``close()``.
"""

from __future__ import annotations

import itertools
import logging
import logging.handlers
import multiprocessing
import os
import pickle
import queue
import signal
import threading
import traceback
from collections.abc import Callable
from contextlib import suppress
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from typing import Any

from salsa_core.config import PipelineConfig
from salsa_core.keyframe_backend import BackendSummary, KeyframeBackend, KeyframeJob
from salsa_core.types import LoopDecision

logger = logging.getLogger(__name__)

POLL_S = 0.2
"""How often a waiting thread looks again: the worker process for its parent's death, ``submit``
for the worker's failure (s)."""
CLOSE_TIMEOUT_S = 30.0
"""How long ``close`` waits for a worker process to exit after its queue is done (s)."""
TERM_IDLE_S = 5.0
"""A worker process that got SIGTERM goes on serving its queue and exits once no command has come
for this long (s): a SIGTERM to the whole process group (``timeout``, ``kill -- -PGID``, systemd)
leaves the parent to finish and close it in order, and a parent that never closes it (its exit
hook terminating daemon children, then joining them) is not kept waiting."""


def _exit_reason(exitcode: int | None) -> str:
    """A process's exit code in words: a signal by name (SIGKILL with the kernel's out-of-memory killer
    as its usual sender on a robot), else the code."""
    if exitcode is None or exitcode >= 0:
        return f"exit code {exitcode}"
    try:
        name = signal.Signals(-exitcode).name
    except ValueError:
        return f"exit code {exitcode}"
    hint = "; out of memory? see dmesg" if name == "SIGKILL" else ""
    return f"killed by {name}, exit code {exitcode}{hint}"


class KeyframeWorkerError(RuntimeError):
    """The keyframe worker process failed to start or died; the pipeline cannot go on."""


def _run_job(stage: Callable[[KeyframeJob], None], job: KeyframeJob) -> bool:
    """A worker's keyframe stage (a ``KeyframeBackend`` method taking the job): a failure is
    logged and the pipeline goes on without the keyframe (False)."""
    try:
        stage(job)
    except Exception:
        logger.exception("keyframe %d failed; the pipeline goes on without it", job.keyframe.id)
        return False
    return True


class _CommandsInOrder:
    """The worker process's command queue as it comes; a job leaving it is reported ``("taken",)``
    and gets every keyframe stage (``run_job``) on the worker's main thread. After
    ``terminated`` is set (SIGTERM), TERM_IDLE_S without a command read as the end (None). So does
    the parent process's death (SIGKILL, or a SIGTERM to it alone, leave it no time to close the
    worker): the commands still queued are left, and the worker exits (what it sends meanwhile is
    dropped: see ``_ResultSender``)."""

    def __init__(self, backend: KeyframeBackend, commands, results: _ResultSender, terminated: threading.Event) -> None:
        self._backend, self._commands, self._results, self._terminated = backend, commands, results, terminated
        self._parent = multiprocessing.parent_process()

    def run_job(self, job: KeyframeJob) -> None:
        """The keyframe stages ``get`` has not run on a job it returned."""
        _run_job(self._backend.process, job)

    def get(self) -> Any:
        idle_s = 0.0
        while True:
            if self._parent is not None and not self._parent.is_alive():
                return None
            try:
                command = self._commands.get(timeout=POLL_S)
                break
            except queue.Empty:
                idle_s = idle_s + POLL_S if self._terminated.is_set() else 0.0
                if idle_s >= TERM_IDLE_S:
                    logger.warning("the keyframe worker got SIGTERM and no command for %.0f s; it ends", TERM_IDLE_S)
                    return None
        if isinstance(command, KeyframeJob):
            self._results.put(("taken",))
        return command


class _DescribeAhead(_CommandsInOrder):
    """The command queue read on a thread of its own that describes each keyframe job as it
    arrives (``KeyframeBackend.describe``), so that the next keyframe's descriptor is computed
    while the worker's main thread closes this one's loops (``run_job``); on two cores the
    two overlap (``PipelineConfig.worker_describe_ahead``).

    ``get`` returns the commands in their order, jobs described; a job whose description failed
    is logged and left out. One described command at most waits for ``get``, so the worker holds
    up to three keyframes: one being closed, one described, one being described.
    """

    def __init__(self, backend: KeyframeBackend, commands, results: _ResultSender, terminated: threading.Event) -> None:
        super().__init__(backend, commands, results, terminated)
        self._described: queue.Queue = queue.Queue(maxsize=1)
        threading.Thread(target=self._work, name="salsa-describe-ahead", daemon=True).start()

    def _work(self) -> None:
        try:
            while (command := super().get()) is not None:
                if not isinstance(command, KeyframeJob) or _run_job(self._backend.describe, command):
                    self._described.put(command)
        finally:
            self._described.put(None)  # the commands' end, or this thread's: the main thread ends too

    def get(self) -> Any:
        return self._described.get()

    def run_job(self, job: KeyframeJob) -> None:
        _run_job(self._backend.close_loops, job)


class InlineRunner:
    """The backend called directly on the caller's thread (errors propagate to the caller)."""

    def __init__(self, backend: KeyframeBackend):
        self.backend = backend

    def submit(self, job: KeyframeJob, block: bool) -> bool:
        self.backend.process(job)
        return True

    def call(self, method: str, *args: Any) -> Any:
        return getattr(self.backend, method)(*args)

    def summary(self) -> BackendSummary:
        return self.backend.summary()

    @property
    def error(self) -> KeyframeWorkerError | None:
        """Why the worker stopped for good (never, on the caller's thread)."""
        return None

    def take_decisions(self) -> tuple[LoopDecision, ...]:
        return self.backend.drain_decisions()

    def queue_depth(self) -> int:
        return 0

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


class ThreadRunner(InlineRunner):
    """The backend on a daemon worker thread behind a queue of ``queue_size`` keyframes; requests
    are answered at once from the shared state (under the backend's lock)."""

    def __init__(self, backend: KeyframeBackend, queue_size: int):
        super().__init__(backend)
        self._queue: queue.Queue[KeyframeJob | threading.Event | None] = queue.Queue(maxsize=queue_size)
        self._worker = threading.Thread(target=self._work, name="salsa-keyframes", daemon=True)
        self._closed = False
        self._worker.start()

    def _work(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            if isinstance(job, threading.Event):  # a flush: every keyframe queued before it is done
                job.set()
                continue
            _run_job(self.backend.process, job)

    def submit(self, job: KeyframeJob, block: bool) -> bool:
        """Queue ``job``; False when the queue is full and ``block`` is False.

        Raises:
            KeyframeWorkerError: the runner is closed (as ``ProcessRunner.submit``).
        """
        if self._closed:
            raise KeyframeWorkerError("the keyframe worker thread is closed")
        try:
            self._queue.put(job, block=block)
        except queue.Full:
            return False
        return True

    def queue_depth(self) -> int:
        return self._queue.qsize()

    def flush(self) -> None:
        """Wait for the keyframes queued so far (not for those queued meanwhile by another thread);
        returns at once once closed, and when ``close`` ends the worker meanwhile."""
        if self._closed:
            return
        done = threading.Event()
        self._queue.put(done)
        while not done.wait(POLL_S):
            if not self._worker.is_alive():  # close came first: the worker will not reach it
                return

    def close(self) -> None:
        """Finish the queued jobs and join the worker thread."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
        self._worker.join()


class _ResultSender:
    """In the worker process: its end of the result pipe, shared by its threads (the main one, the
    describe-ahead one, any that logs). A message is pickled on the thread that sends it, then
    written whole under a lock, so that messages never interleave. Once the parent is gone (a broken
    pipe) they are dropped: ``_CommandsInOrder.get`` sees its death and the worker ends."""

    def __init__(self, connection: Connection) -> None:
        self._connection = connection
        self._lock = threading.Lock()

    def put(self, message: tuple) -> None:
        """Send ``message``; it is on its way to the parent when this returns."""
        data = ForkingPickler.dumps(message)
        with self._lock, suppress(BrokenPipeError):
            self._connection.send_bytes(data)


class _ResultLogHandler(logging.handlers.QueueHandler):
    """In the worker process: log records, made picklable (``QueueHandler.prepare``), go back to the
    parent on the result pipe (its ``queue`` is the worker's ``_ResultSender``)."""

    def enqueue(self, record: logging.LogRecord) -> None:
        self.queue.put(("log", record))


def _worker_main(config: PipelineConfig, extractor, verifier, commands, connection, log_level: int) -> None:
    """The worker process: build the backend, then serve the command queue in order.

    Commands: a KeyframeJob; ``(request id, method name, args)``; None (finish and exit).
    Results: ``("ready",)``, ``("init_error", text)``, ``("taken",)`` when a job leaves the queue,
    ``("job", decisions, summary)`` when it is done, ``("reply", request id, ok, value or
    exception, summary)``, ``("log", LogRecord)``, ``("closed",)``; on ``connection``, the write end
    of the result pipe.
    """
    results = _ResultSender(connection)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent closes us in order
    terminated = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminated.set())  # so may a SIGTERM (TERM_IDLE_S)
    if config.worker_niceness:
        os.nice(config.worker_niceness)  # keyframes can wait; the odometry of the next scan cannot
    root = logging.getLogger()
    root.handlers[:] = [_ResultLogHandler(results)]
    root.setLevel(log_level)
    try:
        backend = KeyframeBackend(config, extractor, verifier)
    except BaseException as error:  # noqa: BLE001: reported to the parent, which raises it
        results.put(("init_error", f"{type(error).__name__}: {error}\n{traceback.format_exc()}"))
        return
    results.put(("ready",))
    source = (_DescribeAhead if config.worker_describe_ahead else _CommandsInOrder)(backend, commands, results, terminated)
    while True:
        command = source.get()
        if command is None:
            break
        if isinstance(command, KeyframeJob):
            source.run_job(command)
            results.put(("job", backend.drain_decisions(), backend.summary()))
            continue
        request_id, method, args = command
        try:
            reply = ("reply", request_id, True, getattr(backend, method)(*args), backend.summary())
        except Exception as error:  # noqa: BLE001: raised again in the caller
            reply = ("reply", request_id, False, _portable(error), backend.summary())
        results.put(reply)
    results.put(("closed",))


def _portable(error: Exception) -> Exception:
    """``error`` when it survives the trip to the parent (pickled and unpickled); else a RuntimeError
    that names it and carries its message and traceback, so that the caller gets an answer (a reply
    that cannot be sent or read would leave ``call`` waiting forever)."""
    try:
        pickle.loads(ForkingPickler.dumps(error))
    except Exception:  # noqa: BLE001: any failure to pickle or unpickle it
        trace = "".join(traceback.format_exception(error))
        return RuntimeError(f"{type(error).__name__}: {error} (raised in the keyframe worker process, where it cannot be pickled back)\n{trace}")
    return error


class _Request:
    def __init__(self) -> None:
        self.done = threading.Event()
        self.ok = False
        self.value: Any = None


class ProcessRunner:
    """The backend in a ``spawn``-ed worker process (see the module docstring).

    The extractor/verifier overrides, when given, are pickled into the worker (define their
    classes at module level); otherwise the worker builds them from ``config``.
    """

    def __init__(self, config: PipelineConfig, extractor=None, verifier=None):
        self._queue_size = config.queue_size
        context = multiprocessing.get_context("spawn")
        self._commands = context.Queue()
        self._results, results = context.Pipe(duplex=False)
        self._process = context.Process(
            target=_worker_main,
            args=(config, extractor, verifier, self._commands, results, logging.getLogger("salsa_core").getEffectiveLevel()),
            name="salsa-keyframes",
            daemon=True,
        )
        self._process.start()
        results.close()  # the worker now holds the only write end: its death ends the pipe (see _listen)
        self._cond = threading.Condition()
        self._waiting_jobs = 0  # submitted and not yet taken by the worker
        self._summary = BackendSummary()
        self._decisions: list[LoopDecision] = []
        self._requests: dict[int, _Request] = {}
        self._ids = itertools.count()
        self._error: KeyframeWorkerError | None = None
        self._closed = False
        self._listener = threading.Thread(target=self._listen, name="salsa-keyframes-listener", daemon=True)
        self._listener.start()

    @property
    def pid(self) -> int | None:
        """The worker process id."""
        return self._process.pid

    # --- the listener thread -------------------------------------------------------------

    def _listen(self) -> None:
        """Read the worker's messages until it closes, fails to start or dies."""
        while True:
            try:
                data = self._results.recv_bytes()
            except (EOFError, OSError):  # the write end closed, between two messages or within one: the worker died
                self._process.join(CLOSE_TIMEOUT_S)  # it is exiting: its exit code
                self._fail(f"the keyframe worker process (pid {self._process.pid}) died ({_exit_reason(self._process.exitcode)})")
                return
            try:
                message = pickle.loads(data)
            except Exception as error:  # noqa: BLE001: a message that cannot be unpickled
                self._fail(f"lost the keyframe worker process (pid {self._process.pid}): {type(error).__name__}: {error}")
                return
            kind = message[0]
            if kind == "log":
                record = message[1]
                logging.getLogger(record.name).handle(record)
            elif kind == "taken":
                with self._cond:
                    self._waiting_jobs -= 1
                    self._cond.notify_all()
            elif kind == "job":
                with self._cond:
                    self._decisions.extend(message[1])
                    self._summary = message[2]
            elif kind == "reply":
                _, request_id, ok, value, summary = message
                with self._cond:
                    self._summary = summary
                    request = self._requests.pop(request_id)
                request.ok, request.value = ok, value
                request.done.set()
            elif kind == "init_error":
                self._fail(f"the keyframe worker process failed to start: {message[1]}")
                return
            elif kind == "closed":
                with self._cond:
                    closing = self._closed
                if not closing:  # it ended on its own, after a SIGTERM (TERM_IDLE_S)
                    self._fail(f"the keyframe worker process (pid {self._process.pid}) ended after a SIGTERM")
                return

    def _fail(self, reason: str) -> None:
        self._commands.cancel_join_thread()  # nothing reads the commands any more: exiting must not wait to send them
        with self._cond:
            if self._error is None:
                self._error = KeyframeWorkerError(reason)
                if not self._closed:
                    logger.error("%s", reason)
            requests, self._requests = list(self._requests.values()), {}
            self._cond.notify_all()
        for request in requests:
            request.done.set()

    def _check(self) -> None:
        if self._error is not None:
            raise self._error
        if self._closed:
            raise KeyframeWorkerError("the keyframe worker process is closed")

    # --- the caller's side ---------------------------------------------------------------

    def submit(self, job: KeyframeJob, block: bool) -> bool:
        with self._cond:
            self._check()
            while self._waiting_jobs >= self._queue_size:
                if not block:
                    return False
                self._cond.wait(POLL_S)
                self._check()
            self._waiting_jobs += 1
            self._commands.put(job)  # under the lock: never after close's end of the commands
        return True

    def call(self, method: str, *args: Any) -> Any:
        """``KeyframeBackend.<method>(*args)`` in the worker, after every job queued so far.

        Raises:
            KeyframeWorkerError: the worker process died (or is closed) before answering.
            Exception: what the backend method raised.
        """
        request = _Request()
        with self._cond:
            self._check()
            request_id = next(self._ids)
            self._requests[request_id] = request
            self._commands.put((request_id, method, args))  # under the lock: never after close's end of the commands
        request.done.wait()  # set by the listener's reply, or by _fail when the worker dies
        if not request.ok:
            if self._error is not None and request.value is None:
                raise self._error
            raise request.value
        return request.value

    def summary(self) -> BackendSummary:
        """The summary after the latest job or request the worker finished (the last one it sent
        when it has died: see ``error``)."""
        with self._cond:
            return self._summary

    @property
    def error(self) -> KeyframeWorkerError | None:
        """Why the worker process stopped for good (died, failed to start, ended after a SIGTERM), or None."""
        with self._cond:
            return self._error

    def take_decisions(self) -> tuple[LoopDecision, ...]:
        with self._cond:
            decisions, self._decisions = tuple(self._decisions), []
        return decisions

    def queue_depth(self) -> int:
        with self._cond:
            return self._waiting_jobs

    def flush(self) -> None:
        self.call("summary")

    def close(self) -> None:
        """Finish the queued jobs, stop the worker process and join it (no error if it died)."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            failed = self._error is not None
            if not failed:
                self._commands.put(None)  # after every job and request let in before
        if not failed:
            self._listener.join()
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            logger.error("the keyframe worker process (pid %d) did not exit; killing it", self._process.pid)
            self._process.kill()
            self._process.join()
        self._listener.join()
        self._commands.close()
        self._results.close()


def make_runner(config: PipelineConfig, extractor=None, verifier=None) -> InlineRunner | ThreadRunner | ProcessRunner:
    """The runner ``config.worker`` names, with its backend."""
    if config.worker == "process":
        return ProcessRunner(config, extractor, verifier)
    backend = KeyframeBackend(config, extractor, verifier)
    if config.worker == "thread":
        return ThreadRunner(backend, config.queue_size)
    return InlineRunner(backend)
