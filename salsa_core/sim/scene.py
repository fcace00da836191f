"""Scene primitives that numpy can ray-cast: a heightfield ground, yawed boxes, vertical
cylinders and axis-aligned ellipsoids, each with a reflectivity in [0, 1].

All coordinates are in the world frame (x, y horizontal, z up), metres; yaw is about +z in
radians, counter-clockwise seen from above.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Heightfield:
    """Ground height on a regular grid, bilinear between grid nodes, clamped outside the grid.

    Attributes:
        origin_xy: (2,) float64 world x, y of node [0, 0] (m).
        cell_m: grid spacing (m).
        heights: (ny, nx) float64 ground z at node (row j, column i) = origin + (i, j) * cell (m).
        reflectivity: reflectivity of the ground in [0, 1].
    """

    origin_xy: np.ndarray
    cell_m: float
    heights: np.ndarray
    reflectivity: float = 0.15

    def __post_init__(self) -> None:
        if self.heights.ndim != 2 or min(self.heights.shape) < 2:
            raise ValueError(f"heights must be a (ny, nx) grid with ny, nx >= 2, got shape {self.heights.shape}")
        if not self.cell_m > 0.0:
            raise ValueError(f"cell_m must be > 0, got {self.cell_m}")

    @classmethod
    def flat(cls, z_m: float = 0.0, extent_m: float = 1.0, reflectivity: float = 0.15) -> Heightfield:
        """A horizontal plane at height ``z_m`` (clamping makes it infinite)."""
        return cls(np.array([-extent_m, -extent_m]), extent_m, np.full((3, 3), float(z_m)), reflectivity)

    @property
    def max_slope(self) -> float:
        """Upper bound of |grad z| anywhere (m/m): the bilinear gradient is bounded by the edge slopes."""
        gx = np.abs(np.diff(self.heights, axis=1)).max() / self.cell_m
        gy = np.abs(np.diff(self.heights, axis=0)).max() / self.cell_m
        return float(np.hypot(gx, gy))

    def _cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        ny, nx = self.heights.shape
        u = np.clip((x - self.origin_xy[0]) / self.cell_m, 0.0, nx - 1.0)
        v = np.clip((y - self.origin_xy[1]) / self.cell_m, 0.0, ny - 1.0)
        i = np.minimum(u.astype(np.int64), nx - 2)
        j = np.minimum(v.astype(np.int64), ny - 2)
        return u - i, v - j, i, j, (u > 0.0) & (u < nx - 1.0), (v > 0.0) & (v < ny - 1.0)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground z (m) at world (x, y) arrays of any matching shape."""
        fu, fv, i, j, _, _ = self._cell(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        h = self.heights
        top = h[j, i] + fu * (h[j, i + 1] - h[j, i])
        bottom = h[j + 1, i] + fu * (h[j + 1, i + 1] - h[j + 1, i])
        return top + fv * (bottom - top)

    def height_and_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground z (m) and its gradient dz/dx, dz/dy (m/m) at world (x, y); zero gradient outside the grid."""
        fu, fv, i, j, inside_u, inside_v = self._cell(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        h = self.heights
        h00, h01, h10, h11 = h[j, i], h[j, i + 1], h[j + 1, i], h[j + 1, i + 1]
        top = h00 + fu * (h01 - h00)
        bottom = h10 + fu * (h11 - h10)
        z = top + fv * (bottom - top)
        dzdx = ((h01 - h00) + fv * ((h11 - h10) - (h01 - h00))) / self.cell_m * inside_u
        dzdy = (bottom - top) / self.cell_m * inside_v
        return z, dzdx, dzdy


@dataclass(frozen=True)
class Boxes:
    """Solid boxes yawed about +z.

    Attributes:
        center: (B, 3) float64 box centres (m).
        half_size: (B, 3) float64 half extents along the box's own x, y, z (m).
        yaw: (B,) float64 rotation of the box x axis from world x (rad).
        reflectivity: (B,) float64 in [0, 1].
    """

    center: np.ndarray
    half_size: np.ndarray
    yaw: np.ndarray
    reflectivity: np.ndarray

    def __len__(self) -> int:
        return int(self.center.shape[0])


@dataclass(frozen=True)
class Cylinders:
    """Solid vertical cylinders (poles, trunks, bollards), capped at both ends.

    Attributes:
        center_xy: (C, 2) float64 axis position (m).
        radius: (C,) float64 (m).
        z_min: (C,) float64 bottom (m).
        z_max: (C,) float64 top (m).
        reflectivity: (C,) float64 in [0, 1].
    """

    center_xy: np.ndarray
    radius: np.ndarray
    z_min: np.ndarray
    z_max: np.ndarray
    reflectivity: np.ndarray

    def __len__(self) -> int:
        return int(self.radius.shape[0])


@dataclass(frozen=True)
class Ellipsoids:
    """Solid axis-aligned ellipsoids (tree crowns, bushes).

    Attributes:
        center: (E, 3) float64 centres (m).
        radii: (E, 3) float64 semi-axes along world x, y, z (m).
        reflectivity: (E,) float64 in [0, 1].
    """

    center: np.ndarray
    radii: np.ndarray
    reflectivity: np.ndarray

    def __len__(self) -> int:
        return int(self.center.shape[0])


@dataclass(frozen=True)
class Scene:
    """A static world: ground plus solid primitives.

    Attributes:
        ground: the terrain.
        boxes, cylinders, ellipsoids: the solids standing on it.
        name: a short description (e.g. ``"city 4x4 seed 0"``).
    """

    ground: Heightfield
    boxes: Boxes
    cylinders: Cylinders
    ellipsoids: Ellipsoids
    name: str = "scene"

    @property
    def num_primitives(self) -> int:
        """Number of solids (the ground not counted)."""
        return len(self.boxes) + len(self.cylinders) + len(self.ellipsoids)


@dataclass
class SceneBuilder:
    """Collects primitives one by one, then freezes them into a Scene.

    Box and cylinder bottoms given to the ``*_on_ground`` helpers are sunk ``sink_m`` below the
    lowest ground point under them, so nothing floats on a slope.
    """

    ground: Heightfield
    sink_m: float = 0.3
    _boxes: list[tuple[float, ...]] = field(default_factory=list)
    _cylinders: list[tuple[float, ...]] = field(default_factory=list)
    _ellipsoids: list[tuple[float, ...]] = field(default_factory=list)

    def add_box(self, center: np.ndarray, size: np.ndarray, yaw: float, reflectivity: float) -> None:
        """A box of full ``size`` (3,) (m) centred at ``center`` (3,) (m), yawed by ``yaw`` (rad)."""
        if min(size) <= 0.0:
            raise ValueError(f"box size must be positive, got {list(size)}")
        self._boxes.append((*center, *(0.5 * np.asarray(size, dtype=np.float64)), yaw, reflectivity))

    def ground_under_box(self, center_xy: np.ndarray, size_xy: np.ndarray, yaw: float) -> float:
        """Lowest ground z (m) under the corners and centre of a yawed footprint."""
        c, s = np.cos(yaw), np.sin(yaw)
        hx, hy = 0.5 * size_xy[0], 0.5 * size_xy[1]
        local = np.array([[0.0, 0.0], [hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
        xs = center_xy[0] + c * local[:, 0] - s * local[:, 1]
        ys = center_xy[1] + s * local[:, 0] + c * local[:, 1]
        return float(self.ground.height(xs, ys).min())

    def add_box_on_ground(self, center_xy: np.ndarray, size: np.ndarray, yaw: float, reflectivity: float, base_m: float = 0.0) -> float:
        """A box whose bottom is ``base_m`` above the ground (sunk below it when base_m == 0).

        Args:
            center_xy: (2,) footprint centre (m).
            size: (3,) full size along the box x, y and z (m); z is the height above the ground.
            yaw: rad.
            reflectivity: in [0, 1].
            base_m: height of the bottom above the lowest ground point under the footprint (m).

        Returns:
            The ground z used (m), so that details can be stacked on the box.
        """
        gz = self.ground_under_box(np.asarray(center_xy), np.asarray(size[:2]), yaw)
        bottom = gz + base_m if base_m > 0.0 else gz - self.sink_m
        top = gz + base_m + size[2]
        self.add_box(np.array([center_xy[0], center_xy[1], 0.5 * (bottom + top)]), np.array([size[0], size[1], top - bottom]), yaw, reflectivity)
        return gz

    def add_cylinder(self, center_xy: np.ndarray, radius: float, z_min: float, z_max: float, reflectivity: float) -> None:
        """A vertical cylinder from ``z_min`` to ``z_max`` (m)."""
        if radius <= 0.0 or z_max <= z_min:
            raise ValueError(f"cylinder needs radius > 0 and z_max > z_min, got r={radius}, z=[{z_min}, {z_max}]")
        self._cylinders.append((center_xy[0], center_xy[1], radius, z_min, z_max, reflectivity))

    def add_cylinder_on_ground(self, center_xy: np.ndarray, radius: float, height: float, reflectivity: float) -> float:
        """A vertical cylinder standing ``height`` (m) above the ground; returns the ground z (m)."""
        gz = float(self.ground.height(np.array([center_xy[0]]), np.array([center_xy[1]]))[0])
        self.add_cylinder(center_xy, radius, gz - self.sink_m, gz + height, reflectivity)
        return gz

    def add_ellipsoid(self, center: np.ndarray, radii: np.ndarray, reflectivity: float) -> None:
        """An axis-aligned ellipsoid with semi-axes ``radii`` (3,) (m)."""
        if min(radii) <= 0.0:
            raise ValueError(f"ellipsoid radii must be positive, got {list(radii)}")
        self._ellipsoids.append((*center, *radii, reflectivity))

    def build(self, name: str = "scene") -> Scene:
        """Freeze everything added so far into arrays."""
        b = np.array(self._boxes, dtype=np.float64).reshape(-1, 8)
        c = np.array(self._cylinders, dtype=np.float64).reshape(-1, 6)
        e = np.array(self._ellipsoids, dtype=np.float64).reshape(-1, 7)
        return Scene(
            ground=self.ground,
            boxes=Boxes(center=b[:, 0:3].copy(), half_size=b[:, 3:6].copy(), yaw=b[:, 6].copy(), reflectivity=b[:, 7].copy()),
            cylinders=Cylinders(center_xy=c[:, 0:2].copy(), radius=c[:, 2].copy(), z_min=c[:, 3].copy(), z_max=c[:, 4].copy(), reflectivity=c[:, 5].copy()),
            ellipsoids=Ellipsoids(center=e[:, 0:3].copy(), radii=e[:, 3:6].copy(), reflectivity=e[:, 6].copy()),
            name=name,
        )
