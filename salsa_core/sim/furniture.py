"""Street furniture: trees, street lights, parked cars and small clutter, each placed at a world
point (2,) in metres with a heading (rad) where it matters."""

from __future__ import annotations

import numpy as np

from salsa_core.sim.scene import SceneBuilder

VEGETATION_REFLECTIVITY = 0.35
METAL_REFLECTIVITY = 0.55
CLUTTER_KINDS = ("bin", "bench", "bollards", "hydrant", "sign", "cabinet", "shelter", "bike_rack", "planter")


def _forward(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw)])


def add_tree(builder: SceneBuilder, rng: np.random.Generator, xy: np.ndarray) -> None:
    """A trunk (cylinder) under a crown (ellipsoid) of random size."""
    trunk_height = float(rng.uniform(2.0, 3.5))
    gz = builder.add_cylinder_on_ground(xy, float(rng.uniform(0.15, 0.3)), trunk_height, 0.3)
    radius = float(rng.uniform(1.5, 3.2))
    radius_z = float(rng.uniform(1.5, 3.0))
    center = np.array([xy[0], xy[1], gz + trunk_height + 0.6 * radius_z])
    builder.add_ellipsoid(center, np.array([radius, radius * float(rng.uniform(0.85, 1.15)), radius_z]), VEGETATION_REFLECTIVITY)


def add_bush(builder: SceneBuilder, rng: np.random.Generator, xy: np.ndarray) -> None:
    """A low shrub: an ellipsoid resting half-sunk on the ground."""
    gz = float(builder.ground.height(xy[:1], xy[1:])[0])
    radius = float(rng.uniform(0.5, 1.1))
    builder.add_ellipsoid(np.array([xy[0], xy[1], gz + 0.3 * radius]), np.array([radius, radius * float(rng.uniform(0.8, 1.2)), radius * float(rng.uniform(0.7, 1.1))]), VEGETATION_REFLECTIVITY)


def add_hedge_or_fence(builder: SceneBuilder, rng: np.random.Generator, start: np.ndarray, end: np.ndarray) -> None:
    """A hedge (thick, green) or a fence (thin, with posts) from ``start`` to ``end`` (2,) (m),
    broken by a gate gap."""
    length = float(np.linalg.norm(end - start))
    if length < 2.0:
        return
    along = (end - start) / length
    yaw = float(np.arctan2(along[1], along[0]))
    hedge = rng.random() < 0.5
    height = float(rng.uniform(0.8, 1.6)) if hedge else float(rng.uniform(1.0, 2.0))
    gate = float(rng.uniform(0.2, 0.8)) * length
    for s0, s1 in ((0.0, gate - 0.8), (gate + 0.8, length)):
        if s1 - s0 < 0.5:
            continue
        mid = start + 0.5 * (s0 + s1) * along
        size = np.array([s1 - s0, float(rng.uniform(0.6, 1.0)) if hedge else 0.05, height])
        builder.add_box_on_ground(mid, size, yaw, VEGETATION_REFLECTIVITY if hedge else METAL_REFLECTIVITY)
        if not hedge:
            for s in np.arange(s0, s1, 2.5):
                builder.add_cylinder_on_ground(start + s * along, 0.05, height + 0.1, METAL_REFLECTIVITY)


def add_street_light(builder: SceneBuilder, xy: np.ndarray, toward_road: np.ndarray) -> None:
    """An 8 m pole with an arm reaching 1.8 m over the road along ``toward_road`` (2,) unit."""
    gz = builder.add_cylinder_on_ground(xy, 0.12, 8.0, METAL_REFLECTIVITY)
    arm = xy + 0.9 * toward_road
    yaw = float(np.arctan2(toward_road[1], toward_road[0]))
    builder.add_box(np.array([arm[0], arm[1], gz + 7.85]), np.array([1.8, 0.15, 0.15]), yaw, METAL_REFLECTIVITY)
    head = xy + 1.7 * toward_road
    builder.add_box(np.array([head[0], head[1], gz + 7.7]), np.array([0.6, 0.3, 0.2]), yaw, 0.7)


def add_traffic_light(builder: SceneBuilder, xy: np.ndarray, yaw: float) -> None:
    """A 4.5 m pole with a signal head on top."""
    gz = builder.add_cylinder_on_ground(xy, 0.1, 4.5, METAL_REFLECTIVITY)
    builder.add_box(np.array([xy[0], xy[1], gz + 4.0]), np.array([0.35, 0.35, 1.0]), yaw, 0.2)


def add_parked_car(builder: SceneBuilder, rng: np.random.Generator, xy: np.ndarray, yaw: float) -> None:
    """A car (body + cabin) or, sometimes, a van (one taller box), heading ``yaw``."""
    yaw = yaw + float(rng.normal(0.0, 0.03))
    paint = float(rng.uniform(0.1, 0.8))
    if rng.random() < 0.15:
        builder.add_box_on_ground(xy, np.array([rng.uniform(4.8, 5.6), rng.uniform(1.9, 2.1), rng.uniform(1.9, 2.4)]), yaw, paint, base_m=0.3)
        return
    length, width = float(rng.uniform(3.8, 4.8)), float(rng.uniform(1.65, 1.9))
    gz = builder.add_box_on_ground(xy, np.array([length, width, 0.8]), yaw, paint, base_m=0.25)
    cabin = xy - 0.1 * length * _forward(yaw)
    builder.add_box(np.array([cabin[0], cabin[1], gz + 1.05 + 0.25]), np.array([0.55 * length, width - 0.15, 0.5]), yaw, 0.15)


def add_clutter(builder: SceneBuilder, rng: np.random.Generator, xy: np.ndarray, yaw: float, kind: str | None = None) -> None:
    """One small sidewalk object of ``kind`` (random from CLUTTER_KINDS if None), facing ``yaw``."""
    kind = kind or str(rng.choice(CLUTTER_KINDS))
    along = _forward(yaw)
    if kind == "bin":
        builder.add_cylinder_on_ground(xy, 0.3, 1.1, 0.4)
    elif kind == "bench":
        builder.add_box_on_ground(xy, np.array([1.8, 0.6, 0.85]), yaw, 0.3)
    elif kind == "bollards":
        for k in range(int(rng.integers(3, 7))):
            builder.add_cylinder_on_ground(xy + 1.5 * k * along, 0.1, 0.9, METAL_REFLECTIVITY)
    elif kind == "hydrant":
        builder.add_cylinder_on_ground(xy, 0.15, 0.75, 0.6)
    elif kind == "sign":
        gz = builder.add_cylinder_on_ground(xy, 0.05, 2.6, METAL_REFLECTIVITY)
        builder.add_box(np.array([xy[0], xy[1], gz + 2.3]), np.array([0.05, 0.6, 0.6]), yaw, 0.9)
    elif kind == "cabinet":
        builder.add_box_on_ground(xy, np.array([1.0, 0.5, 1.4]), yaw, 0.45)
    elif kind == "shelter":
        gz = builder.add_box_on_ground(xy, np.array([4.0, 0.1, 2.5]), yaw, 0.3)
        roof = xy + 0.7 * np.array([-along[1], along[0]])
        builder.add_box(np.array([roof[0], roof[1], gz + 2.55]), np.array([4.2, 1.6, 0.1]), yaw, 0.3)
    elif kind == "bike_rack":
        for k in range(int(rng.integers(3, 8))):
            builder.add_box_on_ground(xy + 0.8 * k * along, np.array([0.05, 0.8, 0.8]), yaw, METAL_REFLECTIVITY)
    elif kind == "planter":
        builder.add_box_on_ground(xy, np.array([rng.uniform(0.8, 2.0), rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.8)]), yaw, 0.35)
        add_bush(builder, rng, xy)
    else:
        raise ValueError(f"unknown clutter kind {kind!r}; choose one of {CLUTTER_KINDS}")
