"""Vectorised ray casting of a whole sweep against a Scene.

Culling, so that a 64x1024 sweep in a city costs a fraction of a second:
1. the ground is intersected first (Lipschitz-safe marching, then Newton), which bounds every
   downward ray's range;
2. each solid gets an azimuth / elevation window as seen from the sweep's origins (the corners of
   a box footprint, the bounding circle of a cylinder or ellipsoid, padded by how far the sensor
   moves during the sweep) and a near distance;
3. rays are sorted by azimuth, so a window is a contiguous slice of rays; only (ray, solid) pairs
   inside the slice, inside the elevation window and not already blocked nearer are tested.

All inputs and outputs are in the world frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from salsa_core.sim.scene import Heightfield, Scene

KIND_NONE, KIND_GROUND, KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID = 0, 1, 2, 3, 4
"""Values of ``RayHits.kind``."""

_T_EPS_M = 1e-6  # hits nearer than this to the ray origin are ignored (self-intersection)
_DIR_EPS = 1e-12  # direction components smaller than this are nudged to avoid 0 * inf
_GROUND_SAFE_STEPS = 2  # conservative marching steps that never pass the first ground crossing
_GROUND_NEWTON_STEPS = 30  # safeguarded Newton refinements after marching (most rays need 2-3)
_GROUND_TOLERANCE_M = 1e-4  # |ray z - ground z| accepted as a ground hit (m)
_ANGLE_PAD_RAD = 1e-9  # window padding against round-off


@dataclass(frozen=True)
class RayHits:
    """First intersection of every ray.

    Attributes:
        range_m: (N,) float64 distance along the unit direction to the first hit (m), inf if none.
        kind: (N,) int8 KIND_* of what was hit (KIND_NONE if nothing).
        index: (N,) int64 index of the solid within its kind's arrays (-1 for ground or nothing).
        cos_incidence: (N,) float64 |cos| of the angle between ray and surface normal (0 if none).
        reflectivity: (N,) float64 reflectivity of the surface hit in [0, 1] (0 if none).
    """

    range_m: np.ndarray
    kind: np.ndarray
    index: np.ndarray
    cos_incidence: np.ndarray
    reflectivity: np.ndarray


@dataclass(frozen=True)
class _Windows:
    """Where a set of solids can be seen from the sweep origins (one row per solid)."""

    az_lo: np.ndarray  # (P,) rad
    az_hi: np.ndarray  # (P,) rad, az_hi >= az_lo
    full: np.ndarray  # (P,) bool: visible in every azimuth
    el_lo: np.ndarray  # (P,) rad
    el_hi: np.ndarray  # (P,) rad
    near_m: np.ndarray  # (P,) horizontal distance below which no point of the solid lies (m)


@dataclass(frozen=True)
class _Origins:
    """The sweep origins summarised: a centre and how far the origins spread from it."""

    center_xy: np.ndarray  # (2,)
    spread_m: float
    z_lo: float
    z_hi: float


def _nudge(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < _DIR_EPS, _DIR_EPS, d)


def _elevation_window(z_lo: np.ndarray, z_hi: np.ndarray, near: np.ndarray, far: np.ndarray, origins: _Origins) -> tuple[np.ndarray, np.ndarray]:
    below = z_lo - origins.z_hi
    above = z_hi - origins.z_lo
    el_lo = np.arctan2(below, np.where(below < 0.0, near, far))
    el_hi = np.arctan2(above, np.where(above > 0.0, near, far))
    return el_lo - _ANGLE_PAD_RAD, el_hi + _ANGLE_PAD_RAD


def _circle_windows(center_xy: np.ndarray, radius: np.ndarray, z_lo: np.ndarray, z_hi: np.ndarray, origins: _Origins) -> _Windows:
    rel = center_xy - origins.center_xy
    dist = np.hypot(rel[:, 0], rel[:, 1])
    reach = radius + origins.spread_m
    full = dist <= reach
    az = np.arctan2(rel[:, 1], rel[:, 0])
    half = np.arcsin(np.clip(reach / np.maximum(dist, 1e-12), 0.0, 1.0)) + _ANGLE_PAD_RAD
    near = np.maximum(dist - reach, 0.0)
    el_lo, el_hi = _elevation_window(z_lo, z_hi, near, dist + reach, origins)
    return _Windows(az - half, az + half, full, el_lo, el_hi, near)


def _cylinder_windows(scene: Scene, origins: _Origins) -> _Windows:
    cylinders = scene.cylinders
    return _circle_windows(cylinders.center_xy, cylinders.radius, cylinders.z_min, cylinders.z_max, origins)


def _ellipsoid_windows(scene: Scene, origins: _Origins) -> _Windows:
    e = scene.ellipsoids
    return _circle_windows(e.center[:, :2], e.radii[:, :2].max(axis=1), e.center[:, 2] - e.radii[:, 2], e.center[:, 2] + e.radii[:, 2], origins)


def _box_windows(scene: Scene, origins: _Origins) -> _Windows:
    boxes = scene.boxes
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    rel = origins.center_xy - boxes.center[:, :2]
    local_x = c * rel[:, 0] + s * rel[:, 1]
    local_y = -s * rel[:, 0] + c * rel[:, 1]
    hx = boxes.half_size[:, 0] + origins.spread_m
    hy = boxes.half_size[:, 1] + origins.spread_m
    full = (np.abs(local_x) <= hx) & (np.abs(local_y) <= hy)
    near = np.hypot(np.maximum(np.abs(local_x) - hx, 0.0), np.maximum(np.abs(local_y) - hy, 0.0))
    corner_x = np.stack([hx, hx, -hx, -hx], axis=1)  # (B, 4) box frame
    corner_y = np.stack([hy, -hy, hy, -hy], axis=1)
    wx = boxes.center[:, :1] + c[:, None] * corner_x - s[:, None] * corner_y - origins.center_xy[0]
    wy = boxes.center[:, 1:2] + s[:, None] * corner_x + c[:, None] * corner_y - origins.center_xy[1]
    az_center = np.arctan2(-rel[:, 1], -rel[:, 0])
    rel_az = np.angle(np.exp(1j * (np.arctan2(wy, wx) - az_center[:, None])))  # (B, 4) in (-pi, pi]
    far = np.hypot(wx, wy).max(axis=1)
    z_lo = boxes.center[:, 2] - boxes.half_size[:, 2]
    z_hi = boxes.center[:, 2] + boxes.half_size[:, 2]
    el_lo, el_hi = _elevation_window(z_lo, z_hi, near, far, origins)
    return _Windows(az_center + rel_az.min(axis=1) - _ANGLE_PAD_RAD, az_center + rel_az.max(axis=1) + _ANGLE_PAD_RAD, full, el_lo, el_hi, near)


@dataclass(frozen=True)
class _RayIndex:
    """Rays sorted by elevation band, then azimuth: a window is a few contiguous slices."""

    order: np.ndarray  # (N,) ray indices in (band, azimuth) order
    key: np.ndarray  # (N,) ascending band * _BAND_KEY_STRIDE + azimuth + pi
    band_edges: np.ndarray  # (B - 1,) elevation boundaries between bands (rad)
    band_start: np.ndarray  # (B + 1,) first position of each band in ``order``
    elevation: np.ndarray  # (N,) per ray (rad)


_BAND_KEY_STRIDE = 8.0  # > 2 pi, so band keys never overlap
_ELEVATION_BANDS = 16


def _index_rays(azimuth: np.ndarray, elevation: np.ndarray) -> _RayIndex:
    edges = np.unique(np.quantile(elevation, np.linspace(0.0, 1.0, _ELEVATION_BANDS + 1)[1:-1]))
    band = np.searchsorted(edges, elevation, side="right")
    key = band * _BAND_KEY_STRIDE + azimuth + np.pi
    order = np.argsort(key, kind="stable")
    band_start = np.searchsorted(band[order], np.arange(edges.size + 2), side="left")
    return _RayIndex(order, key[order], edges, band_start, elevation)


def _ray_slices(windows: _Windows, index: _RayIndex, best: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(solid, start, stop) slices of ``index.order`` that a solid's window covers: one per
    elevation band it overlaps (two when the azimuth window wraps), skipping bands whose rays
    all stop nearer than the solid."""
    band_lo = np.searchsorted(index.band_edges, windows.el_lo, side="right")
    band_hi = np.searchsorted(index.band_edges, windows.el_hi, side="right")
    counts = band_hi - band_lo + 1
    solid = np.repeat(np.arange(counts.size), counts)
    band = np.repeat(band_lo - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()))
    starts, stops = index.band_start[band], index.band_start[band + 1]
    farthest = np.maximum.reduceat(best[index.order], np.minimum(index.band_start[:-1], best.size - 1))
    farthest = np.where(index.band_start[1:] > index.band_start[:-1], farthest, 0.0)
    reachable = (stops > starts) & (windows.near_m[solid] < farthest[band])
    solid, band = solid[reachable], band[reachable]
    shift = np.floor((windows.az_lo[solid] + np.pi) / (2.0 * np.pi)) * 2.0 * np.pi
    lo = windows.az_lo[solid] - shift + np.pi  # in [0, 2 pi)
    hi = windows.az_hi[solid] - shift + np.pi
    full = windows.full[solid] | (hi - lo >= 2.0 * np.pi)
    base = band * _BAND_KEY_STRIDE
    start1 = np.where(full, index.band_start[band], np.searchsorted(index.key, base + lo, side="left"))
    stop1 = np.where(full, index.band_start[band + 1], np.searchsorted(index.key, base + np.minimum(hi, 2.0 * np.pi), side="right"))
    wraps = ~full & (hi > 2.0 * np.pi)
    start2 = index.band_start[band[wraps]]
    stop2 = np.searchsorted(index.key, base[wraps] + hi[wraps] - 2.0 * np.pi, side="right")
    return (
        np.concatenate([solid, solid[wraps]]),
        np.concatenate([start1, start2]),
        np.concatenate([stop1, stop2]),
    )


def _candidate_pairs(windows: _Windows, index: _RayIndex, best: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ray, solid) index pairs worth an exact test."""
    solid, start, stop = _ray_slices(windows, index, best)
    counts = stop - start
    keep = counts > 0
    solid, start, counts = solid[keep], start[keep], counts[keep]
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    first = np.cumsum(counts) - counts
    position = np.arange(total, dtype=np.int64) + np.repeat(start - first, counts)
    pair_solid = np.repeat(solid, counts)
    pair_ray = index.order[position]
    el = index.elevation[pair_ray]
    useful = (el >= windows.el_lo[pair_solid]) & (el <= windows.el_hi[pair_solid]) & (best[pair_ray] > windows.near_m[pair_solid])
    return pair_ray[useful], pair_solid[useful]


def _intersect_boxes(scene: Scene, origins: np.ndarray, directions: np.ndarray, ray: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range (inf if missed) and |cos incidence| of each (ray, box) pair."""
    boxes = scene.boxes
    c, s = np.cos(boxes.yaw[box]), np.sin(boxes.yaw[box])
    o = origins[ray] - boxes.center[box]
    d = directions[ray]
    half = boxes.half_size[box]
    local = (  # (origin, direction) along the box's own x, y and z axes
        (c * o[:, 0] + s * o[:, 1], c * d[:, 0] + s * d[:, 1]),
        (c * o[:, 1] - s * o[:, 0], c * d[:, 1] - s * d[:, 0]),
        (o[:, 2], d[:, 2]),
    )
    t_near = np.full(ray.size, -np.inf)
    t_far = np.full(ray.size, np.inf)
    cos = np.zeros(ray.size)
    for axis, (lo, ld) in enumerate(local):
        inv = 1.0 / _nudge(ld)
        t1 = (-half[:, axis] - lo) * inv
        t2 = (half[:, axis] - lo) * inv
        enter = np.minimum(t1, t2)
        later = enter > t_near
        t_near = np.where(later, enter, t_near)
        cos = np.where(later, np.abs(ld), cos)
        t_far = np.minimum(t_far, np.maximum(t1, t2))
    hit = (t_near <= t_far) & (t_near > _T_EPS_M)
    return np.where(hit, t_near, np.inf), cos


def _intersect_cylinders(scene: Scene, origins: np.ndarray, directions: np.ndarray, ray: np.ndarray, cyl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range (inf if missed) and |cos incidence| of each (ray, cylinder) pair."""
    cylinders = scene.cylinders
    o = origins[ray]
    d = directions[ray]
    ox = o[:, 0] - cylinders.center_xy[cyl, 0]
    oy = o[:, 1] - cylinders.center_xy[cyl, 1]
    r = cylinders.radius[cyl]
    z_min, z_max = cylinders.z_min[cyl], cylinders.z_max[cyl]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = ox * d[:, 0] + oy * d[:, 1]
    disc = b * b - a * (ox * ox + oy * oy - r * r)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
    z_side = o[:, 2] + t_side * d[:, 2]
    side_ok = (disc > 0.0) & (a > _DIR_EPS) & (t_side > _T_EPS_M) & (z_side >= z_min) & (z_side <= z_max)
    t_side = np.where(side_ok, t_side, np.inf)
    dz = _nudge(d[:, 2])
    t_cap = np.inf
    for z_cap in (z_min, z_max):
        t = (z_cap - o[:, 2]) / dz
        px, py = ox + t * d[:, 0], oy + t * d[:, 1]
        cap_ok = (t > _T_EPS_M) & (px * px + py * py <= r * r)
        t_cap = np.minimum(t_cap, np.where(cap_ok, t, np.inf))
    t_hit = np.minimum(t_side, t_cap)
    with np.errstate(invalid="ignore"):
        cos_side = np.abs((ox + t_side * d[:, 0]) * d[:, 0] + (oy + t_side * d[:, 1]) * d[:, 1]) / r
    cos = np.where(t_side <= t_cap, cos_side, np.abs(d[:, 2]))
    return t_hit, cos


def _intersect_ellipsoids(scene: Scene, origins: np.ndarray, directions: np.ndarray, ray: np.ndarray, ell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range (inf if missed) and |cos incidence| of each (ray, ellipsoid) pair."""
    ellipsoids = scene.ellipsoids
    radii = ellipsoids.radii[ell]
    o = (origins[ray] - ellipsoids.center[ell]) / radii
    d = directions[ray] / radii
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", o, d)
    disc = b * b - a * (np.einsum("ij,ij->i", o, o) - 1.0)
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    ok = (disc > 0.0) & (t > _T_EPS_M)
    normal = (o + t[:, None] * d) / radii  # gradient of the implicit function, unnormalised
    with np.errstate(invalid="ignore"):
        cos = np.abs(np.einsum("ij,ij->i", normal, directions[ray])) / np.linalg.norm(normal, axis=1)
    return np.where(ok, t, np.inf), cos


def intersect_ground(ground: Heightfield, origins: np.ndarray, directions: np.ndarray, max_range_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First crossing of each ray with the heightfield.

    Args:
        ground: the terrain.
        origins: (N, 3) float64 ray origins (m), world frame.
        directions: (N, 3) float64 unit directions, world frame.
        max_range_m: (N,) float64 farthest range searched (m).

    Returns:
        range (N,) float64 (m, inf if no hit within max_range_m) and |cos incidence| (N,) float64.
        Rays starting below the ground never hit it.
    """
    n = origins.shape[0]
    t_hit = np.full(n, np.inf)
    cos_hit = np.zeros(n)
    slope = ground.max_slope
    horizontal = np.hypot(directions[:, 0], directions[:, 1])
    closing = -directions[:, 2] + slope * horizontal  # bound on how fast the gap to the ground shrinks per metre
    gap0 = origins[:, 2] - ground.height(origins[:, 0], origins[:, 1])
    idx = np.flatnonzero((closing > 1e-9) & (gap0 > 0.0) & (gap0 < closing * max_range_m))
    o, d, rate, limit = origins[idx], directions[idx], closing[idx], max_range_m[idx]
    t = np.zeros(idx.size)
    for _ in range(_GROUND_SAFE_STEPS):
        p = o + t[:, None] * d
        t = t + (p[:, 2] - ground.height(p[:, 0], p[:, 1])) / rate
        alive = t <= limit
        idx, o, d, rate, limit, t = idx[alive], o[alive], d[alive], rate[alive], limit[alive], t[alive]
    t_above = t.copy()  # the ray is above the ground here
    t_below = np.full(t.size, np.inf)  # and below it here (inf: not found yet)
    for _ in range(_GROUND_NEWTON_STEPS + 1):
        p = o + t[:, None] * d
        z, gx, gy = ground.height_and_gradient(p[:, 0], p[:, 1])
        f = p[:, 2] - z
        done = np.abs(f) < _GROUND_TOLERANCE_M
        hit = done & (t > _T_EPS_M) & (t <= limit)
        normal_dot = -gx[hit] * d[hit, 0] - gy[hit] * d[hit, 1] + d[hit, 2]
        t_hit[idx[hit]] = t[hit]
        cos_hit[idx[hit]] = np.abs(normal_dot) / np.sqrt(1.0 + gx[hit] ** 2 + gy[hit] ** 2)
        t_above = np.where(f > 0.0, t, t_above)
        t_below = np.where(f < 0.0, t, t_below)
        go = ~done & (t_above <= limit)
        idx, o, d, rate, limit, t, f = idx[go], o[go], d[go], rate[go], limit[go], t[go], f[go]
        t_above, t_below = t_above[go], t_below[go]
        df = d[:, 2] - gx[go] * d[:, 0] - gy[go] * d[:, 1]
        newton = t - f / np.where(df < -1e-9, df, -1e-9)
        fallback = np.where(np.isfinite(t_below), 0.5 * (t_above + t_below), t_above + np.maximum(f, 0.0) / rate)
        t = np.where((df < -1e-9) & (newton > t_above) & (newton < t_below), newton, fallback)
    return t_hit, cos_hit


def _summarise_origins(origins: np.ndarray) -> _Origins:
    center = origins[:, :2].mean(axis=0)
    spread = float(np.hypot(*(origins[:, :2] - center).T).max()) if origins.shape[0] else 0.0
    return _Origins(center, spread, float(origins[:, 2].min()), float(origins[:, 2].max()))


def cast_rays(scene: Scene, origins: np.ndarray, directions: np.ndarray, max_range_m: float) -> RayHits:
    """First hit of every ray in ``scene``.

    Args:
        scene: the world.
        origins: (N, 3) float64 ray origins in the world frame (m); one per ray, so a moving
            sensor casts each ray from its pose at the ray's time.
        directions: (N, 3) float64 unit ray directions in the world frame.
        max_range_m: rays are not followed farther than this (m).

    Returns:
        RayHits with one entry per ray.
    """
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    if origins.ndim != 2 or origins.shape[1] != 3 or directions.shape != origins.shape:
        raise ValueError(f"origins and directions must both be (N, 3), got {origins.shape} and {directions.shape}")
    n = origins.shape[0]
    best, best_cos = intersect_ground(scene.ground, origins, directions, np.full(n, float(max_range_m)))
    kind = np.where(np.isfinite(best), KIND_GROUND, KIND_NONE).astype(np.int8)
    index = np.full(n, -1, dtype=np.int64)
    reflectivity = np.where(np.isfinite(best), scene.ground.reflectivity, 0.0)
    best = np.minimum(best, float(max_range_m) + _T_EPS_M)
    if n == 0 or scene.num_primitives == 0:
        return RayHits(np.where(kind == KIND_NONE, np.inf, best), kind, index, best_cos, reflectivity)

    summary = _summarise_origins(origins)
    rays = _index_rays(np.arctan2(directions[:, 1], directions[:, 0]), np.arcsin(np.clip(directions[:, 2], -1.0, 1.0)))

    solids = (
        (KIND_BOX, scene.boxes.reflectivity, _box_windows, _intersect_boxes, len(scene.boxes)),
        (KIND_CYLINDER, scene.cylinders.reflectivity, _cylinder_windows, _intersect_cylinders, len(scene.cylinders)),
        (KIND_ELLIPSOID, scene.ellipsoids.reflectivity, _ellipsoid_windows, _intersect_ellipsoids, len(scene.ellipsoids)),
    )
    for solid_kind, solid_reflectivity, windows_of, intersect, count in solids:
        if count == 0:
            continue
        ray, solid = _candidate_pairs(windows_of(scene, summary), rays, best)
        if ray.size == 0:
            continue
        t, cos = intersect(scene, origins, directions, ray, solid)
        nearer = t < best[ray]
        ray, solid, t, cos = ray[nearer], solid[nearer], t[nearer], cos[nearer]
        np.minimum.at(best, ray, t)
        won = t == best[ray]
        ray, solid = ray[won], solid[won]
        kind[ray] = solid_kind
        index[ray] = solid
        best_cos[ray] = cos[won]
        reflectivity[ray] = solid_reflectivity[solid]
    best = np.where(kind == KIND_NONE, np.inf, best)
    return RayHits(best, kind, index, np.where(kind == KIND_NONE, 0.0, best_cos), reflectivity)
