"""The node's odometry thread: order kept, a full queue drops the oldest waiting scan, close drains."""

import threading

import pytest

from salsa_ros.scan_worker import ScanWorker


def test_items_are_handled_in_order_on_another_thread():
    seen, threads = [], set()

    def handle(item):
        seen.append(item)
        threads.add(threading.current_thread().name)

    worker = ScanWorker(handle, capacity=100)
    for k in range(50):
        assert worker.submit(k) is None
    worker.close()
    assert seen == list(range(50))
    assert threads == {"odometry"}


def test_a_full_queue_drops_the_oldest_waiting_item_and_says_which():
    started, release = threading.Event(), threading.Event()
    seen = []

    def handle(item):
        started.set()
        release.wait(10.0)
        seen.append(item)

    worker = ScanWorker(handle, capacity=2)
    worker.submit("busy")
    assert started.wait(10.0)  # taken by the thread: the queue is empty again
    assert worker.submit("a") is None
    assert worker.submit("b") is None
    assert worker.submit("c") == "a"
    release.set()
    worker.close()
    assert seen == ["busy", "b", "c"]


def test_close_handles_what_is_still_waiting_and_refuses_more():
    seen = []
    worker = ScanWorker(seen.append, capacity=10)
    for k in range(5):
        worker.submit(k)
    worker.close()
    assert seen == list(range(5))
    with pytest.raises(RuntimeError, match="closed"):
        worker.submit(5)
    worker.close()


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="capacity"):
        ScanWorker(print, capacity=0)
