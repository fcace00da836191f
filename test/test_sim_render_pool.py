"""render_pool: worker processes render a simulated drive's scans in order, the same bit for bit
as one process, and their errors reach the caller."""

import numpy as np
import pytest

from salsa_core.io.rosbag import read_pointclouds
from salsa_core.sim import simulate_sequence, simulation_preset, write_sequence
from salsa_core.sim import render_pool
from salsa_core.sim.render_pool import RenderPool
from salsa_core.workers import spawn_pool

SMALL = {
    "city": {"blocks_x": 2, "blocks_y": 2, "block_min_m": 45.0, "block_max_m": 55.0, "scenery_ring": False},
    "route": {"duration_s": 30.0, "min_same_direction_revisits": 0, "min_opposite_direction_revisits": 0},
    "sensor": {"model": "spinning", "beams": 8, "columns": 128, "fov_up_deg": 10.0, "fov_down_deg": -20.0, "elevations_deg": None},
    "max_scans": 9,
}


@pytest.fixture(scope="module")
def small():
    return simulate_sequence(simulation_preset("demo", SMALL))


def _assert_same_scans(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.stamp == y.stamp and x.frame_id == y.frame_id
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.times, y.times)
        np.testing.assert_array_equal(x.intensity, y.intensity)


def test_workers_render_the_same_scans_in_the_asked_order(small, monkeypatch):
    pools = []

    def counted_pool(workers):
        pools.append(workers)
        return spawn_pool(workers)

    monkeypatch.setattr(render_pool, "spawn_pool", counted_pool)
    order = [7, 0, 3, 3, 8, 1, 5]
    with RenderPool(2, min_scans_per_worker=1) as pool:
        _assert_same_scans(list(pool.render(small, order)), [small.scan(index) for index in order])
        other = simulate_sequence(simulation_preset("demo", {**SMALL, "world_seed": 7, "noise_seed": 7}))
        _assert_same_scans(list(pool.render(other, range(9))), [other.scan(index) for index in range(9)])
        _assert_same_scans(list(pool.render(small, [2])), [small.scan(2)])
    assert pools == [2], "one pool of 2 workers for every drive"
    with RenderPool(2) as pool:
        list(pool.render(small, order))  # 7 scans: too few for a worker
    assert pools == [2]


def test_an_index_outside_the_drive_raises_in_the_caller(small):
    with pytest.raises(IndexError, match="9 scans"), RenderPool(2, min_scans_per_worker=1) as pool:
        list(pool.render(small, [0, 1, 9, 2]))


@pytest.fixture
def pool_for_few_scans(monkeypatch):
    """Workers started for any number of scans (the drives here are tiny)."""
    monkeypatch.setattr(render_pool, "MIN_SCANS_PER_WORKER", 1)


def test_a_bag_written_by_workers_is_the_bag_of_one_process(small, tmp_path, pool_for_few_scans):
    one = read_pointclouds(write_sequence(small, tmp_path / "one").bag, "/points")
    pooled = read_pointclouds(write_sequence(small, tmp_path / "two", workers=2).bag, "/points")
    _assert_same_scans(list(pooled), list(one))


def test_negative_workers_are_refused():
    with pytest.raises(ValueError, match="0 \\(one per CPU core\\)"):
        RenderPool(-1)
