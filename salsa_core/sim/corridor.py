"""An indoor corridor of identical bays: the hard case for place recognition, where places a bay
apart look the same.

World frame: the corridor runs along +x from 0 to ``length_m``, centred on y = 0, floor at z = 0.
Each bay (``bay_spacing_m`` long) holds a door on each wall, a pillar pair and a ceiling beam at
its start, a ceiling lamp and a radiator; only the two end walls differ.
"""

from __future__ import annotations

import numpy as np

from salsa_core.sim.config import CorridorConfig
from salsa_core.sim.scene import Heightfield, SceneBuilder
from salsa_core.sim.world import World

_WALL_THICKNESS_M = 0.2
_WALL_REFLECTIVITY = 0.6
_DOOR_REFLECTIVITY = 0.35


def bay_starts(config: CorridorConfig) -> np.ndarray:
    """(K,) float64 x (m) where each complete bay starts."""
    return np.arange(0.0, config.length_m - config.bay_spacing_m + 1e-9, config.bay_spacing_m)


def _wall_with_doors(builder: SceneBuilder, config: CorridorConfig, side: float, door_centers: np.ndarray) -> None:
    """One side wall (side = +1 left / -1 right) with a recessed door at each of ``door_centers``."""
    L, H, half_w = config.length_m, config.height_m, 0.5 * config.width_m
    y_face = side * half_w
    y_wall = side * (half_w + 0.5 * _WALL_THICKNESS_M)
    edges = np.concatenate([[0.0], np.ravel([[c - 0.5 * config.door_width_m, c + 0.5 * config.door_width_m] for c in door_centers]), [L]])
    for x0, x1 in edges.reshape(-1, 2):
        if x1 - x0 > 1e-6:
            builder.add_box(np.array([0.5 * (x0 + x1), y_wall, 0.5 * H]), np.array([x1 - x0, _WALL_THICKNESS_M, H]), 0.0, _WALL_REFLECTIVITY)
    lintel = H - config.door_height_m
    for c in door_centers:
        builder.add_box(np.array([c, y_wall, config.door_height_m + 0.5 * lintel]), np.array([config.door_width_m, _WALL_THICKNESS_M, lintel]), 0.0, _WALL_REFLECTIVITY)
        leaf_y = y_face + side * (config.door_recess_m + 0.025)
        builder.add_box(np.array([c, leaf_y, 0.5 * config.door_height_m]), np.array([config.door_width_m, 0.05, config.door_height_m]), 0.0, _DOOR_REFLECTIVITY)
        jamb = config.door_recess_m + 0.05
        for end in (-1.0, 1.0):
            x = c + end * (0.5 * config.door_width_m + 0.05)
            builder.add_box(np.array([x, y_face + side * 0.5 * jamb, 0.5 * config.door_height_m]), np.array([0.1, jamb, config.door_height_m]), 0.0, _WALL_REFLECTIVITY)


def build_corridor(config: CorridorConfig) -> World:
    """The corridor scene (deterministic: it has no random parts)."""
    builder = SceneBuilder(Heightfield.flat(0.0, extent_m=config.length_m, reflectivity=0.25))
    L, W, H = config.length_m, config.width_m, config.height_m
    starts = bay_starts(config)
    s = config.bay_spacing_m
    _wall_with_doors(builder, config, 1.0, starts + 0.5 * s)
    _wall_with_doors(builder, config, -1.0, starts + 0.75 * s)
    builder.add_box(np.array([0.5 * L, 0.0, H + 0.15]), np.array([L + 1.0, W + 1.0, 0.3]), 0.0, 0.5)  # ceiling slab
    for x in (-0.15, L + 0.15):
        builder.add_box(np.array([x, 0.0, 0.5 * H]), np.array([0.3, W + 1.0, H + 0.3]), 0.0, _WALL_REFLECTIVITY)  # end walls
    builder.add_box(np.array([L - 0.05, 0.0, 1.2]), np.array([0.1, 1.2, 2.4]), 0.0, 0.2)  # exit door at the far end
    for x in starts[1:]:
        if config.pillar_depth_m > 0.0:
            for side in (-1.0, 1.0):
                y = side * (0.5 * W - 0.5 * config.pillar_depth_m)
                builder.add_box(np.array([x, y, 0.5 * H]), np.array([config.pillar_width_m, config.pillar_depth_m, H]), 0.0, _WALL_REFLECTIVITY)
        builder.add_box(np.array([x, 0.0, H - 0.2]), np.array([0.4, W, 0.4]), 0.0, 0.5)  # ceiling beam
    for x in starts + 0.5 * s:
        builder.add_box(np.array([x, 0.0, H - 0.04]), np.array([1.2, 0.3, 0.08]), 0.0, 0.9)  # lamp
        builder.add_box(np.array([x - 0.25 * s, -0.5 * W + 0.06, 0.45]), np.array([1.0, 0.12, 0.6]), 0.0, 0.5)  # radiator
    return World(scene=builder.build(name=f"corridor {L:.0f} m, bays of {s:.1f} m"))
