"""Procedural worlds: deterministic cities with clear roads, a corridor of identical bays, a city
grown along a route."""

import numpy as np
from scipy.spatial import cKDTree

from salsa_core.geometry import make_transform, yaw_matrix
from salsa_core.sim.buildings import overlaps
from salsa_core.sim.config import CityConfig, CorridorConfig, PoseFileConfig, SpinningLidarConfig
from salsa_core.sim.corridor import build_corridor
from salsa_core.sim.furniture import CLUTTER_KINDS, add_clutter, add_parked_car, add_tree
from salsa_core.sim.scene import Heightfield, SceneBuilder
from salsa_core.sim.scanner import cast_sweep
from salsa_core.sim.sensors import SpinningLidar
from salsa_core.sim.trajectory import Trajectory
from salsa_core.sim.world import build_city, build_route_world

SMALL_CITY = CityConfig(blocks_x=2, blocks_y=2, block_min_m=50.0, block_max_m=60.0, scenery_ring=False)


def _box_corners(scene, index: int) -> np.ndarray:
    b = scene.boxes
    c, s = np.cos(b.yaw[index]), np.sin(b.yaw[index])
    hx, hy = b.half_size[index, :2]
    local = np.array([[hx, hy], [hx, -hy], [-hx, -hy], [-hx, hy]])
    return b.center[index, :2] + local @ np.array([[c, s], [-s, c]])


def test_city_is_deterministic_per_seed_and_varied_across_seeds():
    a, b, c = build_city(SMALL_CITY, 7), build_city(SMALL_CITY, 7), build_city(SMALL_CITY, 8)
    np.testing.assert_array_equal(a.scene.boxes.center, b.scene.boxes.center)
    np.testing.assert_array_equal(a.scene.ground.heights, b.scene.ground.heights)
    assert a.scene.num_primitives != c.scene.num_primitives or not np.array_equal(a.scene.boxes.center, c.scene.boxes.center)
    scene = a.scene
    assert len(scene.boxes) > 300 and len(scene.cylinders) > 30 and len(scene.ellipsoids) > 10
    assert np.any(np.abs(np.mod(scene.boxes.yaw, np.pi / 2)) > 0.05)  # some yawed buildings
    assert scene.ground.max_slope < 0.08 and np.ptp(scene.ground.heights) > 0.1  # gentle, not flat


def test_street_furniture_shapes():
    rng = np.random.default_rng(0)
    tree = SceneBuilder(Heightfield.flat(1.0, extent_m=50.0))
    add_tree(tree, rng, np.array([3.0, 4.0]))
    trees = tree.build()
    (trunk_xy,), (crown,) = trees.cylinders.center_xy, trees.ellipsoids.center
    np.testing.assert_allclose(crown[:2], trunk_xy)  # the crown sits on its trunk
    assert trees.cylinders.z_min[0] < 1.0 < trees.cylinders.z_max[0] < crown[2]
    assert crown[2] - trees.ellipsoids.radii[0, 2] < trees.cylinders.z_max[0]  # ...and hides the trunk top

    cars = SceneBuilder(Heightfield.flat(0.0, extent_m=50.0))
    for k in range(20):
        add_parked_car(cars, rng, np.array([6.0 * k - 60.0, 0.0]), 0.0)
    boxes = cars.build().boxes
    assert 20 <= len(boxes) <= 40  # body + cabin, or one van box
    assert np.all((boxes.half_size[:, 0] <= 2.8) & (boxes.half_size[:, 1] <= 1.05) & (boxes.center[:, 2] - boxes.half_size[:, 2] > 0.2))

    clutter = SceneBuilder(Heightfield.flat(0.0, extent_m=50.0))
    for kind in CLUTTER_KINDS:
        add_clutter(clutter, rng, np.array([0.0, 0.0]), 0.0, kind)
    small = clutter.build()
    assert small.num_primitives >= len(CLUTTER_KINDS)
    assert np.all(np.concatenate([small.boxes.center[:, 2] + small.boxes.half_size[:, 2], small.cylinders.z_max]) < 3.0)


def test_roads_are_clear_of_every_solid():
    world = build_city(SMALL_CITY, 3)
    roads, scene = world.roads, world.scene
    half_lane = 0.5 * roads.road_width_m - 2.5  # the driving lanes, parked cars excluded
    lo, hi = roads.road_x[0], roads.road_x[-1]
    lanes = [np.array([[x - half_lane, lo], [x + half_lane, lo], [x + half_lane, hi], [x - half_lane, hi]]) for x in roads.road_x]
    lanes += [np.array([[lo, y - half_lane], [hi, y - half_lane], [hi, y + half_lane], [lo, y + half_lane]]) for y in roads.road_y]
    for index in range(len(scene.boxes)):
        corners = _box_corners(scene, index)
        assert not any(overlaps(corners, lane) for lane in lanes), f"box {index} at {scene.boxes.center[index]} is on a road"
    for xy, r in zip(scene.cylinders.center_xy, scene.cylinders.radius):
        distance = min(np.abs(xy[0] - roads.road_x).min(), np.abs(xy[1] - roads.road_y).min())
        assert distance >= half_lane + r - 1e-9


def _corridor_ranges(scene, x_m: float) -> np.ndarray:
    """(16 * 256,) range per ray (m, capped at 40) of a static sensor at x_m on the outbound lane."""
    sensor = SpinningLidar(SpinningLidarConfig(beams=16, columns=256, fov_up_deg=15.0, fov_down_deg=-15.0, max_range_m=40.0))
    pose = make_transform(yaw_matrix(0.0), [x_m, -0.4, 0.6])
    hits = cast_sweep(scene, sensor.pattern(0.0), Trajectory(np.array([0.0, 1.0]), np.stack([pose, pose])), 0.0, sensor.max_range_m)
    return np.minimum(hits.range_m, 40.0)


def test_corridor_bays_repeat_so_places_a_bay_apart_look_the_same():
    config = CorridorConfig()
    scene = build_corridor(config).scene
    s = config.bay_spacing_m
    here = _corridor_ranges(scene, 21.0)
    bay_later = _corridor_ranges(scene, 21.0 + s)
    half_bay = _corridor_ranges(scene, 21.0 + 0.5 * s)
    repeated = (here < 15.0) & (bay_later < 15.0)  # rays that stay in the repeated part (not the end walls)
    assert repeated.mean() > 0.8
    np.testing.assert_allclose(here[repeated], bay_later[repeated], atol=1e-9)  # identical, not just similar
    assert np.mean(np.abs(here - half_bay)[repeated] > 0.1) > 0.05  # while half a bay on, the view differs


def test_route_world_lines_the_route_with_buildings_and_keeps_it_clear():
    s = np.arange(0.0, 400.0, 1.0)
    route = np.stack([s, 30.0 * np.sin(s / 80.0), np.zeros_like(s)], axis=1)  # a gentle S-bend
    config = PoseFileConfig(path="unused", clearance_m=4.0)
    world = build_route_world(route, CityConfig(), config, seed=1)
    scene = world.scene
    assert len(scene.boxes) > 100 and len(scene.cylinders) > 5
    tree = cKDTree(route[:, :2])
    samples = np.concatenate([_box_corners(scene, i) for i in range(len(scene.boxes))] + [scene.boxes.center[:, :2]])
    assert tree.query(samples)[0].min() >= 2.0  # no box edge within the carriageway
    assert tree.query(scene.cylinders.center_xy)[0].min() >= config.clearance_m - 1e-9
    near = np.linalg.norm(scene.boxes.center[:, :2] - route[200, :2], axis=1) < 40.0
    assert near.sum() > 5  # buildings on the way, not only at the ends
    np.testing.assert_allclose(scene.ground.height(route[:, 0], route[:, 1]), 0.0, atol=1e-9)
