"""Buildings with varied street facades, built from boxes (and cylinder columns).

A building is placed by its street-front midpoint ``origin`` (2,), the unit vector ``along`` the
street (2,) and the unit vector ``inward`` from the street into the lot (2,). Facade details
(pilasters, ledges, balconies, arcades, podiums, rooftop plant) sit on the street face only.
World frame, metres; all randomness comes from the caller's Generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from salsa_core.sim.config import CityConfig
from salsa_core.sim.scene import SceneBuilder

FACADE_STYLES = ("grid", "balconies", "arcade", "podium", "plain")
_STYLE_WEIGHTS = np.array([0.3, 0.25, 0.1, 0.15, 0.2])
_MAX_DETAILS_PER_FACADE = 60  # caps the primitive count of very wide, tall buildings


@dataclass(frozen=True)
class Lot:
    """Where a building goes.

    Attributes:
        origin: (2,) street-front midpoint (m).
        along: (2,) unit vector along the street.
        inward: (2,) unit vector from the street into the lot.
        width_m: along the street (m).
        depth_m: into the lot (m).
    """

    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    width_m: float
    depth_m: float

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.along[1], self.along[0]))

    def point(self, a: float, b: float) -> np.ndarray:
        """(2,) world point ``a`` m along the street and ``b`` m inward from the front midpoint."""
        return self.origin + a * self.along + b * self.inward

    def footprint(self) -> np.ndarray:
        """(4, 2) world corners of the full lot rectangle."""
        h = 0.5 * self.width_m
        return np.array([self.point(-h, 0.0), self.point(h, 0.0), self.point(h, self.depth_m), self.point(-h, self.depth_m)])


class _Facade:
    """Adds boxes in the lot frame: a along the street, b inward (negative = over the sidewalk), z above ground."""

    def __init__(self, builder: SceneBuilder, lot: Lot, ground_z: float, reflectivity: float):
        self.builder, self.lot, self.gz, self.reflectivity = builder, lot, ground_z, reflectivity
        self.count = 0

    def box(self, a: float, b: float, width: float, depth: float, z0: float, height: float, reflectivity: float | None = None) -> None:
        """Box centred at (a, b) of ``width`` along, ``depth`` inward, from z0 to z0 + height above ground."""
        if self.count >= _MAX_DETAILS_PER_FACADE or width <= 0.0 or depth <= 0.0 or height <= 0.0:
            return
        xy = self.lot.point(a, b)
        bottom = self.gz + z0 if z0 > 0.0 else self.gz - self.builder.sink_m
        top = self.gz + z0 + height
        self.builder.add_box(np.array([xy[0], xy[1], 0.5 * (bottom + top)]), np.array([width, depth, top - bottom]), self.lot.yaw, self.reflectivity if reflectivity is None else reflectivity)
        self.count += 1


def add_building(builder: SceneBuilder, rng: np.random.Generator, lot: Lot, height_m: float, config: CityConfig, style: str | None = None) -> None:
    """A building filling ``lot`` up to ``height_m`` (m), with a facade of ``style`` (random if None)."""
    style = style or str(rng.choice(FACADE_STYLES, p=_STYLE_WEIGHTS))
    if style not in FACADE_STYLES:
        raise ValueError(f"unknown facade style {style!r}; choose one of {FACADE_STYLES}")
    w, d = lot.width_m, lot.depth_m
    gz = builder.ground_under_box(lot.point(0.0, 0.5 * d), np.array([w, d]), lot.yaw)
    facade = _Facade(builder, lot, gz, float(rng.uniform(0.2, 0.7)))
    floors = max(int(height_m // config.floor_height_m), 1)
    fh = config.floor_height_m
    if style == "arcade":
        recess = float(rng.uniform(2.0, 3.0))
        facade.box(0.0, 0.5 * (d + recess), w, d - recess, 0.0, fh)
        facade.box(0.0, 0.5 * d, w, d, fh, height_m - fh)
        spacing = float(rng.uniform(3.5, 5.0))
        for a in np.arange(-0.5 * w + 0.5, 0.5 * w - 0.4, spacing):
            xy = lot.point(a, 0.4)
            builder.add_cylinder(xy, 0.3, gz - builder.sink_m, gz + fh, facade.reflectivity)
    elif style == "podium":
        podium = min(2, floors) * fh
        setback = float(rng.uniform(3.0, 6.0))
        facade.box(0.0, 0.5 * d, w, d, 0.0, podium)
        if height_m > podium + fh and d > setback + 4.0:
            tower_w = w * float(rng.uniform(0.5, 0.9))
            facade.box(float(rng.uniform(-0.5, 0.5)) * (w - tower_w), setback + 0.5 * (d - setback), tower_w, d - setback, podium, height_m - podium)
        facade.box(0.0, -0.15, w, 0.3, podium - 0.5, 0.6)  # podium cornice
    else:
        facade.box(0.0, 0.5 * d, w, d, 0.0, height_m)
    if style != "arcade":
        _ground_floor(facade, rng, w, fh)
    if style == "grid":
        spacing = float(rng.uniform(3.0, 6.0))
        for a in np.arange(-0.5 * w + 0.2, 0.5 * w, spacing):
            facade.box(a, -0.15, 0.4, 0.3, 0.0, height_m)
        for k in range(1, floors):
            facade.box(0.0, -0.12, w, 0.25, k * fh - 0.3, 0.3)
    elif style == "balconies" and floors > 1:
        spacing = float(rng.uniform(5.0, 8.0))
        width = min(float(rng.uniform(2.5, 4.0)), spacing - 0.5)
        projection = float(rng.uniform(1.0, 1.6))
        continuous = rng.random() < 0.3
        for k in range(1, floors):
            if continuous:
                facade.box(0.0, -0.5 * projection, w - 1.0, projection, k * fh, 1.0)
                continue
            for a in np.arange(-0.5 * w + 0.5 * spacing, 0.5 * w - 0.5 * width, spacing):
                facade.box(a, -0.5 * projection, width, projection, k * fh, 1.0)
    if style != "podium" and height_m > 4.0:
        facade.box(0.0, -0.25, w, 0.5, height_m - 0.6, 0.6)  # cornice / parapet
    if rng.random() < 0.5:
        top = podium if style == "podium" else height_m
        for _ in range(int(rng.integers(1, 4))):
            size = rng.uniform(1.5, 4.0, size=2)
            a = float(rng.uniform(-0.4, 0.4)) * max(w - size[0], 0.0)
            b = float(rng.uniform(0.3, 0.7)) * d
            facade.box(a, b, float(size[0]), float(size[1]), top, float(rng.uniform(1.2, 3.0)), reflectivity=0.5)


def _ground_floor(facade: _Facade, rng: np.random.Generator, width: float, floor_height: float) -> None:
    """Street-level relief, the part of a facade a car-mounted LiDAR sees best: shopfront piers
    at irregular spacing under a fascia, or a plinth; entrance steps with a canopy."""
    if rng.random() < 0.65:
        a = -0.5 * width + float(rng.uniform(0.3, 1.5))
        while a < 0.5 * width - 0.3:
            depth = float(rng.uniform(0.2, 0.5))
            facade.box(a, -0.5 * depth, float(rng.uniform(0.4, 1.0)), depth, 0.0, floor_height)
            a += float(rng.uniform(2.5, 6.0))
        facade.box(0.0, -0.25, width, 0.5, floor_height - 0.7, 0.7)
    else:
        facade.box(0.0, -0.1, width, 0.2, 0.0, float(rng.uniform(0.5, 1.2)))
    for _ in range(int(rng.integers(0, 3))):
        a = float(rng.uniform(-0.4, 0.4)) * width
        step_w, step_d = float(rng.uniform(1.5, 3.0)), float(rng.uniform(0.8, 1.5))
        facade.box(a, -0.5 * step_d, step_w, step_d, 0.0, float(rng.uniform(0.15, 0.45)))
        if rng.random() < 0.5:
            facade.box(a, -0.6, step_w + 0.6, 1.2, float(rng.uniform(2.5, 3.0)), 0.15)


def overlaps(a: np.ndarray, b: np.ndarray) -> bool:
    """True when convex polygons ``a`` (N, 2) and ``b`` (M, 2) overlap (separating-axis test)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True
