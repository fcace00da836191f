"""Ray casting: analytical hits on every primitive and on the ground, and culling that changes nothing."""

import numpy as np
import pytest

from salsa_core.sim.raycast import KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID, KIND_GROUND, KIND_NONE, cast_rays, intersect_ground
from salsa_core.sim.scene import Heightfield, SceneBuilder


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _plane(slope_x: float, z0: float = 0.0) -> Heightfield:
    """z = z0 + slope_x * x, exactly representable by a bilinear grid."""
    xs = np.arange(-300.0, 301.0, 10.0)
    return Heightfield(np.array([-300.0, -300.0]), 10.0, np.tile(z0 + slope_x * xs, (xs.size, 1)))


def test_ray_hits_a_wall_at_its_distance_with_the_incidence_cosine():
    builder = SceneBuilder(Heightfield.flat(-10.0))
    builder.add_box(np.array([20.0, 0.0, 0.0]), np.array([2.0, 100.0, 10.0]), 0.0, 0.5)  # face at x = 19
    scene = builder.build()
    origins = np.zeros((2, 3))
    directions = _unit([[1.0, 0.0, 0.0], [np.cos(np.pi / 3), np.sin(np.pi / 3), 0.0]])
    hits = cast_rays(scene, origins, directions, 100.0)
    assert hits.kind.tolist() == [KIND_BOX, KIND_BOX]
    np.testing.assert_allclose(hits.range_m, [19.0, 19.0 / np.cos(np.pi / 3)], atol=1e-9)
    np.testing.assert_allclose(hits.cos_incidence, [1.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(hits.reflectivity, 0.5)


def test_yawed_box_cylinder_and_ellipsoid_surfaces():
    builder = SceneBuilder(Heightfield.flat(-10.0))
    builder.add_box(np.array([0.0, -10.0, 0.0]), np.array([2.0, 2.0, 4.0]), np.pi / 4, 0.4)  # a corner points at the origin
    builder.add_cylinder(np.array([0.0, 10.0]), 0.5, -2.0, 2.0, 0.3)
    builder.add_ellipsoid(np.array([-10.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0]), 0.2)
    scene = builder.build()
    directions = _unit([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.5]])
    hits = cast_rays(scene, np.zeros((4, 3)), directions, 100.0)
    assert hits.kind.tolist() == [KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID, KIND_NONE]
    np.testing.assert_allclose(hits.range_m[:3], [10.0 - np.sqrt(2.0), 9.5, 9.0], atol=1e-9)
    assert np.isinf(hits.range_m[3])  # passes over the 2 m high pole


def test_ray_reaches_flat_and_sloped_ground_at_the_analytical_range():
    height = 1.73
    elevation = np.radians([-2.0, -8.0, -24.8])
    directions = np.stack([np.cos(elevation), np.zeros(3), np.sin(elevation)], axis=1)
    origins = np.tile([0.0, 0.0, height], (3, 1))
    t, cos = intersect_ground(Heightfield.flat(0.0), origins, directions, np.full(3, 200.0))
    np.testing.assert_allclose(t, height / np.sin(-elevation), rtol=1e-9)
    np.testing.assert_allclose(cos, np.sin(-elevation), rtol=1e-9)
    slope = 0.05  # rising ahead: hit where height + t sin(e) = slope t cos(e)
    t, _ = intersect_ground(_plane(slope), origins, directions, np.full(3, 200.0))
    np.testing.assert_allclose(t, height / (slope * np.cos(elevation) - np.sin(elevation)), rtol=1e-6)


def test_ground_is_missed_upwards_beyond_max_range_and_from_below():
    ground = Heightfield.flat(0.0)
    origins = np.array([[0.0, 0.0, 1.7], [0.0, 0.0, 1.7], [0.0, 0.0, -1.0]])
    directions = _unit([[1.0, 0.0, 0.1], [1.0, 0.0, -0.01], [1.0, 0.0, -0.5]])
    t, _ = intersect_ground(ground, origins, directions, np.full(3, 100.0))
    assert np.all(np.isinf(t))  # up; hits at 170 m > 100 m; starts below the ground
    hits = cast_rays(SceneBuilder(ground).build(), origins, directions, 100.0)
    assert hits.kind.tolist() == [KIND_NONE] * 3


def test_nearest_surface_wins_over_ground_and_farther_solids():
    builder = SceneBuilder(Heightfield.flat(0.0))
    builder.add_box(np.array([10.0, 0.0, 1.0]), np.array([1.0, 10.0, 2.0]), 0.0, 0.5)
    builder.add_box(np.array([20.0, 0.0, 5.0]), np.array([1.0, 10.0, 10.0]), 0.0, 0.5)
    scene = builder.build()
    directions = _unit([[1.0, 0.0, -0.05], [1.0, 0.0, 0.2], [1.0, 0.0, -0.5]])
    hits = cast_rays(scene, np.tile([0.0, 0.0, 1.5], (3, 1)), directions, 100.0)
    assert hits.kind.tolist() == [KIND_BOX, KIND_BOX, KIND_GROUND]
    assert hits.index.tolist()[:2] == [0, 1]
    np.testing.assert_allclose(hits.range_m[0], 9.5 * np.linalg.norm([1.0, 0.0, -0.05]), rtol=1e-9)


def _brute_force(scene, origins, directions, max_range):
    from salsa_core.sim import raycast

    best, _ = intersect_ground(scene.ground, origins, directions, np.full(len(origins), max_range))
    n = len(origins)
    for intersect, count in (
        (raycast._intersect_boxes, len(scene.boxes)),
        (raycast._intersect_cylinders, len(scene.cylinders)),
        (raycast._intersect_ellipsoids, len(scene.ellipsoids)),
    ):
        ray, solid = np.repeat(np.arange(n), count), np.tile(np.arange(count), n)
        t, _ = intersect(scene, origins, directions, ray, solid)
        np.minimum.at(best, ray, t)
    return np.where(best <= max_range, best, np.inf)


@pytest.mark.parametrize("seed", [0, 1])
def test_culled_cast_equals_brute_force_from_moving_origins(seed):
    rng = np.random.default_rng(seed)
    xs = np.arange(-100.0, 101.0, 5.0)
    X, Y = np.meshgrid(xs, xs)
    ground = Heightfield(np.array([-100.0, -100.0]), 5.0, 0.5 * np.sin(X / 30.0) + 0.3 * np.cos(Y / 45.0))
    builder = SceneBuilder(ground)
    for _ in range(40):
        builder.add_box_on_ground(rng.uniform(-60, 60, 2), rng.uniform([0.5, 0.5, 0.5], [15.0, 15.0, 12.0]), float(rng.uniform(-np.pi, np.pi)), 0.5)
    for _ in range(20):
        builder.add_cylinder_on_ground(rng.uniform(-60, 60, 2), float(rng.uniform(0.1, 1.0)), float(rng.uniform(1.0, 8.0)), 0.4)
    for _ in range(20):
        xy = rng.uniform(-60, 60, 2)
        builder.add_ellipsoid(np.array([xy[0], xy[1], rng.uniform(1.0, 5.0)]), rng.uniform(0.5, 3.0, 3), 0.3)
    scene = builder.build()
    n = 4000
    t = np.sort(rng.uniform(0.0, 1.0, n))
    origins = np.stack([3.0 * t, 0.5 * t, np.full(n, 1.8)], axis=1)  # the sensor moves 3 m during the "sweep"
    directions = _unit(np.stack([rng.normal(size=n), rng.normal(size=n), rng.uniform(-0.6, 0.3, n)], axis=1))
    hits = cast_rays(scene, origins, directions, 80.0)
    reference = _brute_force(scene, origins, directions, 80.0)
    assert np.array_equal(np.isfinite(hits.range_m), np.isfinite(reference))
    finite = np.isfinite(reference)
    assert finite.mean() > 0.5 and (hits.kind > KIND_GROUND).sum() > 200  # the scene is actually hit
    np.testing.assert_allclose(hits.range_m[finite], reference[finite], atol=1e-9)
