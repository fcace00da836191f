"""salsa_core.workers: how many worker processes, and the order and bound of ordered_map."""

import os
import signal

import pytest

from salsa_core.workers import available_cpus, available_memory_bytes, ordered_map, resolve_workers, spawn_pool, worker_count


def test_worker_count_follows_the_request_and_the_work():
    assert resolve_workers(0) == available_cpus() >= 1 and resolve_workers(3) == 3
    with pytest.raises(ValueError, match="0 \\(one per CPU core\\)"):
        resolve_workers(-1)
    assert worker_count(1, 10_000, 50) == 1
    assert worker_count(3, 10_000, 50) == 3
    assert worker_count(8, 120, 50) == 2
    assert worker_count(8, 49, 50) == 1
    assert worker_count(8, 5, 1) == 5
    assert 0 < available_memory_bytes() < 2**50


def test_under_torchrun_each_process_takes_its_share_of_the_cores(monkeypatch):
    monkeypatch.setattr("salsa_core.workers.available_cpus", lambda: 16)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert resolve_workers(0) == 4 and resolve_workers(3) == 3
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "32")
    assert resolve_workers(0) == 1
    monkeypatch.delenv("LOCAL_WORLD_SIZE")
    assert resolve_workers(0) == 16


class _Recorded:
    """A pool stand-in that runs each item when it is submitted and records the order."""

    def __init__(self):
        self.submitted = []

    def submit(self, function, item):
        from concurrent.futures import Future

        self.submitted.append(item)
        future = Future()
        future.set_result(function(item))
        return future


def test_ordered_map_yields_in_order_with_a_bounded_number_handed_out():
    pool = _Recorded()
    results = ordered_map(pool, lambda x: x * x, range(10), in_flight=3)
    assert next(results) == 0 and pool.submitted == [0, 1, 2]
    assert next(results) == 1 and pool.submitted == [0, 1, 2, 3]
    assert list(results) == [x * x for x in range(2, 10)]


def _signal_disposition(_):
    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN, os.getpid()


def test_spawned_workers_ignore_sigint_and_run_apart():
    with spawn_pool(2) as pool:
        results = list(ordered_map(pool, _signal_disposition, range(4), in_flight=2))
    assert all(ignored for ignored, _ in results)
    assert os.getpid() not in {pid for _, pid in results}
