"""Procedural outdoor worlds: a city of blocks on a road grid, and a city grown along a given route.

World frame: x east, y north, z up, metres. Every random choice comes from a Generator seeded by
the caller, so the same seed builds the same world.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from salsa_core.sim.buildings import Lot, add_building, overlaps
from salsa_core.sim.config import CityConfig, PoseFileConfig
from salsa_core.sim.furniture import add_bush, add_clutter, add_hedge_or_fence, add_parked_car, add_street_light, add_traffic_light, add_tree
from salsa_core.sim.scene import Heightfield, Scene, SceneBuilder

logger = logging.getLogger(__name__)

_GROUND_MARGIN_M = 250.0  # the heightfield extends this far beyond the built area
_CORNER_CLEAR_M = 7.0  # no trees, cars or lights this close to a block corner
_KERB_SEGMENT_M = 6.0  # sidewalk slabs are split so they follow the terrain
_WALL_REFLECTIVITY = 0.4
_SIDEWALK_REFLECTIVITY = 0.3
_ITEM_FOOTPRINT = 0.5 * np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])  # (4, 2) square tested for overlap with lots (m)


@dataclass(frozen=True)
class RoadNetwork:
    """A grid of straight roads.

    Attributes:
        road_x: (NX,) float64 world x of the north-south road centre lines, ascending (m).
        road_y: (NY,) float64 world y of the east-west road centre lines, ascending (m).
        road_width_m: kerb to kerb (m).
    Intersection (i, j) is at (road_x[i], road_y[j]).
    """

    road_x: np.ndarray
    road_y: np.ndarray
    road_width_m: float


@dataclass(frozen=True)
class World:
    """A scene and, for the city, its road network (None elsewhere)."""

    scene: Scene
    roads: RoadNetwork | None = None


@dataclass(frozen=True)
class _Side:
    """One street side of a block: the kerb line from ``start`` along ``along`` for ``length_m``;
    ``inward`` points from the road into the block."""

    start: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length_m: float

    def point(self, s: float, inset: float) -> np.ndarray:
        return self.start + s * self.along + inset * self.inward


def undulating_ground(rng: np.random.Generator, config: CityConfig, lo: np.ndarray, hi: np.ndarray) -> Heightfield:
    """Gentle terrain over the box [lo, hi] (2,) (m): a random tilt plus three long sinusoids,
    zero at the box centre."""
    cell = config.ground_cell_m
    xs = np.arange(lo[0], hi[0] + cell, cell)
    ys = np.arange(lo[1], hi[1] + cell, cell)
    X, Y = np.meshgrid(xs, ys)
    center = 0.5 * (lo + hi)
    tilt_dir = rng.uniform(0.0, 2.0 * np.pi)
    heights = rng.uniform(0.0, config.ground_tilt) * (np.cos(tilt_dir) * (X - center[0]) + np.sin(tilt_dir) * (Y - center[1]))
    for _ in range(3):
        wavelength = config.ground_wavelength_m * rng.uniform(1.0, 3.0)
        direction = rng.uniform(0.0, 2.0 * np.pi)
        amplitude = config.ground_relief_m / 3.0 * rng.uniform(0.5, 1.5)
        phase = 2.0 * np.pi * (np.cos(direction) * (X - center[0]) + np.sin(direction) * (Y - center[1])) / wavelength
        heights += amplitude * np.sin(phase + rng.uniform(0.0, 2.0 * np.pi))
    ground = Heightfield(np.array([xs[0], ys[0]]), cell, heights, reflectivity=0.15)
    return Heightfield(ground.origin_xy, cell, heights - ground.height(center[:1], center[1:])[0], reflectivity=0.15)


def _block_heights(rng: np.random.Generator, config: CityConfig) -> tuple[float, float]:
    """A block's character: mean building height and spread (m)."""
    lo, hi = config.building_height_min_m, config.building_height_max_m
    return float(rng.uniform(lo, hi)), 0.25 * (hi - lo)


def _lots_along(rng: np.random.Generator, config: CityConfig, span: tuple[float, float]) -> list[tuple[float, float]]:
    """(centre, width) of lots packed along [span] (m), with occasional gaps between buildings."""
    lots, pos = [], span[0]
    while span[1] - pos >= config.lot_width_min_m:
        width = float(rng.uniform(config.lot_width_min_m, config.lot_width_max_m))
        if span[1] - pos - width < config.lot_width_min_m:
            width = span[1] - pos
        gap = 0.0 if rng.random() < 0.5 else float(rng.uniform(2.0, 6.0))
        if width - gap >= 4.0:
            lots.append((pos + 0.5 * (width - gap), width - gap))
        pos += width
    return lots


def _add_front_garden(builder: SceneBuilder, rng: np.random.Generator, lot: Lot, setback_m: float) -> None:
    """Hedges, fences or shrubs in the strip between the building line and a set-back building."""
    if setback_m < 1.2 or rng.random() < 0.3:
        return
    b = -0.5 * setback_m
    if rng.random() < 0.5:
        add_hedge_or_fence(builder, rng, lot.point(-0.5 * lot.width_m + 0.3, b), lot.point(0.5 * lot.width_m - 0.3, b))
        return
    for a in np.arange(-0.5 * lot.width_m + 1.0, 0.5 * lot.width_m - 0.5, float(rng.uniform(2.0, 4.0))):
        add_bush(builder, rng, lot.point(float(a), b))


def _add_empty_lot(builder: SceneBuilder, rng: np.random.Generator, lot: Lot) -> None:
    """A walled garden with trees, or a fenced car park."""
    if rng.random() < 0.5:
        gate = float(rng.uniform(-0.3, 0.3)) * lot.width_m
        for a0, a1 in ((-0.5 * lot.width_m, gate - 1.5), (gate + 1.5, 0.5 * lot.width_m)):
            if a1 - a0 > 0.5:
                builder.add_box_on_ground(lot.point(0.5 * (a0 + a1), 0.15), np.array([a1 - a0, 0.3, rng.uniform(1.0, 2.0)]), lot.yaw, _WALL_REFLECTIVITY)
        for _ in range(int(rng.integers(1, 4))):
            add_tree(builder, rng, lot.point(float(rng.uniform(-0.35, 0.35)) * lot.width_m, float(rng.uniform(0.3, 0.7)) * lot.depth_m))
        return
    add_hedge_or_fence(builder, rng, lot.point(-0.5 * lot.width_m, 0.3), lot.point(0.5 * lot.width_m, 0.3))
    cars = int(lot.width_m // 2.8)
    for k in range(cars):
        if rng.random() < 0.7:
            a = -0.5 * lot.width_m + 1.4 + 2.8 * k
            add_parked_car(builder, rng, lot.point(a, min(5.0, 0.5 * lot.depth_m)), lot.yaw + 0.5 * np.pi)


def _add_row(builder: SceneBuilder, rng: np.random.Generator, config: CityConfig, side: _Side, span: tuple[float, float], max_depth: float, heights: tuple[float, float]) -> None:
    """Buildings (or empty lots) along one side's building line between ``span`` (m along the side)."""
    for center, width in _lots_along(rng, config, span):
        setback = float(rng.uniform(0.0, config.setback_max_m))
        depth = min(float(rng.uniform(config.building_depth_min_m, config.building_depth_max_m)), max_depth - setback)
        if depth < 3.0:
            continue
        lot = Lot(side.point(center, config.sidewalk_width_m + setback), side.along, side.inward, width, depth)
        if rng.random() < config.empty_lot_probability:
            _add_empty_lot(builder, rng, lot)
            continue
        height = float(np.clip(rng.normal(*heights), config.building_height_min_m, config.building_height_max_m))
        add_building(builder, rng, lot, height, config)
        _add_front_garden(builder, rng, lot, setback)


def _add_courtyard_building(builder: SceneBuilder, rng: np.random.Generator, config: CityConfig, lo: np.ndarray, hi: np.ndarray, heights: tuple[float, float]) -> None:
    """A free-standing building at a random yaw inside the block's inner rectangle [lo, hi]."""
    room = hi - lo - 4.0
    if room.min() < 10.0:
        return
    yaw = float(rng.uniform(-np.pi / 4.0, np.pi / 4.0))
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    w, d = rng.uniform(0.4, 0.9) * room.max(), rng.uniform(8.0, 20.0)
    scale = min(1.0, room[0] / (w * c + d * s), room[1] / (w * s + d * c))
    w, d = float(w * scale), float(d * scale)
    if min(w, d) < 5.0:
        return
    along = np.array([np.cos(yaw), np.sin(yaw)])
    inward = np.array([-along[1], along[0]])
    center = 0.5 * (lo + hi)
    lot = Lot(center - 0.5 * d * inward, along, inward, w, d)
    add_building(builder, rng, lot, float(np.clip(rng.normal(*heights), config.building_height_min_m, config.building_height_max_m)), config)


def _add_park(builder: SceneBuilder, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> None:
    """Trees at least 5 m apart, benches, and a kiosk inside [lo, hi]."""
    area = float(np.prod(hi - lo))
    trees: list[np.ndarray] = []
    for _ in range(int(area / 120.0)):
        xy = rng.uniform(lo + 2.0, hi - 2.0)
        if all(np.hypot(*(xy - t)) >= 5.0 for t in trees):
            trees.append(xy)
            add_tree(builder, rng, xy)
    for _ in range(int(rng.integers(2, 6))):
        add_clutter(builder, rng, rng.uniform(lo + 3.0, hi - 3.0), float(rng.uniform(-np.pi, np.pi)), kind="bench")
    yaw = float(rng.uniform(-np.pi, np.pi))
    builder.add_box_on_ground(rng.uniform(lo + 8.0, hi - 8.0), np.array([4.0, 3.0, 3.0]), yaw, 0.5)


def _add_sidewalk(builder: SceneBuilder, rng: np.random.Generator, config: CityConfig, side: _Side, tree_lined: bool) -> None:
    """Kerb slabs, street lights, trees, parked cars and clutter along one side."""
    sw, L = config.sidewalk_width_m, side.length_m
    yaw = float(np.arctan2(side.along[1], side.along[0]))
    if config.kerb_height_m > 0.0 and sw > 0.0:
        pieces = max(int(np.ceil(L / _KERB_SEGMENT_M)), 1)
        for k in range(pieces):
            xy = side.point((k + 0.5) * L / pieces, 0.5 * sw)
            top = float(builder.ground.height(xy[:1], xy[1:])[0]) + config.kerb_height_m
            bottom = builder.ground_under_box(xy, np.array([L / pieces, sw]), yaw) - builder.sink_m
            builder.add_box(np.array([xy[0], xy[1], 0.5 * (top + bottom)]), np.array([L / pieces, sw, top - bottom]), yaw, _SIDEWALK_REFLECTIVITY)
    usable = (_CORNER_CLEAR_M, L - _CORNER_CLEAR_M)
    lights = np.arange(usable[0] + rng.uniform(0.0, config.light_spacing_m), usable[1], config.light_spacing_m)
    for s in lights:
        add_street_light(builder, side.point(float(s), min(0.6, 0.5 * sw + 0.1)), -side.inward)
    if tree_lined and sw >= 1.5:
        for s in np.arange(usable[0] + rng.uniform(0.0, config.tree_spacing_m), usable[1], config.tree_spacing_m):
            if np.all(np.abs(lights - s) > 2.0) and rng.random() < config.tree_probability:
                add_tree(builder, rng, side.point(float(s), min(1.5, 0.5 * sw)))
    for s in np.arange(usable[0] + 1.0, usable[1] - config.parking_slot_m, config.parking_slot_m):
        if rng.random() < config.parked_car_probability:
            heading = yaw if rng.random() < 0.5 else yaw + np.pi
            add_parked_car(builder, rng, side.point(float(s) + 0.5 * config.parking_slot_m, -1.1), heading)
    for _ in range(int(rng.poisson(config.clutter_per_100m * L / 100.0))):
        if sw < 1.0:
            break
        add_clutter(builder, rng, side.point(float(rng.uniform(3.0, L - 3.0)), float(rng.uniform(0.4, sw - 0.4))), yaw)


def _add_block(builder: SceneBuilder, rng: np.random.Generator, config: CityConfig, lo: np.ndarray, hi: np.ndarray) -> None:
    """Everything inside one block, whose kerb rectangle is [lo, hi] (2,) (m)."""
    size = hi - lo
    sides = (
        _Side(np.array([lo[0], lo[1]]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), float(size[0])),  # south
        _Side(np.array([hi[0], hi[1]]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), float(size[0])),  # north
        _Side(np.array([hi[0], lo[1]]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), float(size[1])),  # east
        _Side(np.array([lo[0], hi[1]]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), float(size[1])),  # west
    )
    sw = config.sidewalk_width_m
    inner_lo, inner_hi = lo + sw, hi - sw
    for side in sides:
        _add_sidewalk(builder, rng, config, side, rng.random() < config.tree_lined_probability)
    if rng.random() < config.park_block_probability:
        _add_park(builder, rng, inner_lo, inner_hi)
        return
    heights = _block_heights(rng, config)
    inner = inner_hi - inner_lo
    depth_ns = min(config.building_depth_max_m, 0.5 * inner[1] - 1.0)
    depth_ew = min(config.building_depth_max_m, 0.5 * inner[0] - 1.0)
    for side in sides[:2]:
        _add_row(builder, rng, config, side, (sw, side.length_m - sw), depth_ns, heights)
    for side in sides[2:]:
        _add_row(builder, rng, config, side, (sw + depth_ns, side.length_m - sw - depth_ns), depth_ew, heights)
    if rng.random() < config.courtyard_building_probability:
        _add_courtyard_building(builder, rng, config, inner_lo + np.array([depth_ew, depth_ns]), inner_hi - np.array([depth_ew, depth_ns]), heights)


def build_city(config: CityConfig, seed: int) -> World:
    """A city of ``blocks_x`` x ``blocks_y`` drivable blocks on a grid of roads.

    With ``scenery_ring`` one more ring of blocks surrounds them, so that no drivable road faces
    empty land; the road network returned holds the drivable roads only. Road centre lines start
    at x = y = 0 (the scenery ring's outer roads); block sizes are drawn per column and per row.
    """
    rng = np.random.default_rng(seed)
    rw = config.road_width_m
    ring = 1 if config.scenery_ring else 0
    columns, rows = config.blocks_x + 2 * ring, config.blocks_y + 2 * ring
    road_x = np.concatenate([[0.0], np.cumsum(rng.uniform(config.block_min_m, config.block_max_m, columns) + rw)])
    road_y = np.concatenate([[0.0], np.cumsum(rng.uniform(config.block_min_m, config.block_max_m, rows) + rw)])
    lo = np.array([road_x[0], road_y[0]]) - _GROUND_MARGIN_M
    hi = np.array([road_x[-1], road_y[-1]]) + _GROUND_MARGIN_M
    builder = SceneBuilder(undulating_ground(rng, config, lo, hi))
    for i in range(columns):
        for j in range(rows):
            block_lo = np.array([road_x[i] + 0.5 * rw, road_y[j] + 0.5 * rw])
            block_hi = np.array([road_x[i + 1] - 0.5 * rw, road_y[j + 1] - 0.5 * rw])
            _add_block(builder, rng, config, block_lo, block_hi)
    drivable_x = road_x[ring : road_x.size - ring]
    drivable_y = road_y[ring : road_y.size - ring]
    corner = 0.5 * rw + 0.7
    for x in drivable_x:
        for y in drivable_y:
            if rng.random() < 0.5:
                for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                    add_traffic_light(builder, np.array([x + sx * corner, y + sy * corner]), 0.0)
    scene = builder.build(name=f"city {config.blocks_x}x{config.blocks_y} seed {seed}")
    logger.info("built %s: %d boxes, %d cylinders, %d ellipsoids", scene.name, len(scene.boxes), len(scene.cylinders), len(scene.ellipsoids))
    return World(scene=scene, roads=RoadNetwork(drivable_x.copy(), drivable_y.copy(), rw))


def route_ground(route_xyz: np.ndarray, smoothing_m: float, cell_m: float) -> Heightfield:
    """Ground under a route: route heights (M, 3) (m, ground level) spread by a Gaussian of
    ``smoothing_m`` and extended smoothly away from the route."""
    lo = route_xyz[:, :2].min(axis=0) - _GROUND_MARGIN_M
    hi = route_xyz[:, :2].max(axis=0) + _GROUND_MARGIN_M
    xs = np.arange(lo[0], hi[0] + cell_m, cell_m)
    ys = np.arange(lo[1], hi[1] + cell_m, cell_m)
    X, Y = np.meshgrid(xs, ys)
    nodes = np.stack([X.ravel(), Y.ravel()], axis=1)
    k = min(32, route_xyz.shape[0])
    distance, index = cKDTree(route_xyz[:, :2]).query(nodes, k=k)
    distance, index = distance.reshape(-1, k), index.reshape(-1, k)
    weights = np.exp(-(distance**2 - distance[:, :1] ** 2) / (2.0 * smoothing_m**2))  # nearest always weighs 1
    heights = (weights * route_xyz[index, 2]).sum(axis=1) / weights.sum(axis=1)
    return Heightfield(lo.copy(), cell_m, heights.reshape(X.shape), reflectivity=0.15)


def _distance_to_route(tree: cKDTree, route_xy: np.ndarray, polygon: np.ndarray) -> float:
    """Smallest distance (m) from any route sample to a convex ``polygon`` (4, 2)."""
    center = polygon.mean(axis=0)
    reach = float(np.linalg.norm(polygon - center, axis=1).max())
    near = tree.query_ball_point(center, reach + 50.0)
    if not near:
        return np.inf
    points = route_xy[near]
    edges = np.roll(polygon, -1, axis=0) - polygon
    rel = points[:, None, :] - polygon[None]  # (P, 4, 2)
    f = np.clip(np.einsum("pkd,kd->pk", rel, edges) / np.einsum("kd,kd->k", edges, edges), 0.0, 1.0)
    closest = polygon[None] + f[..., None] * edges[None]
    edge_distance = np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    inside = np.all(cross >= 0.0, axis=1) | np.all(cross <= 0.0, axis=1)
    return float(np.where(inside, 0.0, edge_distance).min())


def build_route_world(route_xyz: np.ndarray, city: CityConfig, config: PoseFileConfig, seed: int) -> World:
    """A city grown along a route: building lots on both sides every ``lot_spacing_m``, street
    lights, trees and parked cars at the street edge, none closer to any part of the route than
    the clearances allow (so revisited stretches stay drivable and look the same).

    Args:
        route_xyz: (M, 3) float64 ground points under the route (m), in driving order, spaced
            about a metre or less.
    """
    rng = np.random.default_rng(seed)
    builder = SceneBuilder(route_ground(route_xyz, config.ground_smoothing_m, city.ground_cell_m))
    xy = route_xyz[:, :2]
    tree = cKDTree(xy)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    placed: list[np.ndarray] = []
    half = config.street_half_width_m
    heights = _block_heights(rng, city)
    for target in np.arange(0.0, s[-1], config.lot_spacing_m):
        k = int(np.searchsorted(s, target))
        k = min(max(k, 1), xy.shape[0] - 1)
        tangent = xy[k] - xy[k - 1]
        if np.linalg.norm(tangent) < 1e-6:
            continue
        tangent = tangent / np.linalg.norm(tangent)
        left = np.array([-tangent[1], tangent[0]])
        if rng.random() < 0.1:
            heights = _block_heights(rng, city)
        for side in (left, -left):
            width = float(rng.uniform(city.lot_width_min_m, min(city.lot_width_max_m, config.lot_spacing_m)))
            depth = float(rng.uniform(city.building_depth_min_m, city.building_depth_max_m))
            lot = Lot(xy[k] + side * (half + rng.uniform(0.0, city.setback_max_m)), tangent, side, width, depth)
            footprint = lot.footprint()
            if _distance_to_route(tree, xy, footprint) >= max(config.clearance_m, 0.7 * half) and not any(overlaps(footprint, other) for other in placed):
                placed.append(footprint)
                if rng.random() < city.empty_lot_probability:
                    _add_empty_lot(builder, rng, lot)
                else:
                    add_building(builder, rng, lot, float(np.clip(rng.normal(*heights), city.building_height_min_m, city.building_height_max_m)), city)
            for item, offset in (("tree", half - 2.0), ("light", half - 1.0), ("car", half - 3.5)):
                along = float(rng.uniform(-0.5, 0.5)) * config.lot_spacing_m
                spot = xy[k] + along * tangent + side * offset
                if tree.query(spot)[0] < config.clearance_m or any(overlaps(spot + _ITEM_FOOTPRINT, other) for other in placed):
                    continue
                if item == "tree" and rng.random() < city.tree_probability:
                    add_tree(builder, rng, spot)
                elif item == "light" and rng.random() < 0.5:
                    add_street_light(builder, spot, -side)
                elif item == "car" and rng.random() < city.parked_car_probability:
                    add_parked_car(builder, rng, spot, float(np.arctan2(tangent[1], tangent[0])))
    scene = builder.build(name=f"route world seed {seed}")
    logger.info("built %s along %.0f m: %d boxes, %d cylinders, %d ellipsoids", scene.name, s[-1], len(scene.boxes), len(scene.cylinders), len(scene.ellipsoids))
    return World(scene=scene)
