"""Training and evaluation sequences from the simulator: a drive rendered into memory.

The clouds are in the sensor frame, with the pose of each sweep's start as ``T_world_sensor``
(what ``SimulatedSequence.poses`` holds); drives of one world seed share a place.
"""

from __future__ import annotations

import logging
from typing import Any

from tqdm import tqdm

from salsa_core.config.io import deep_merge
from salsa_core.sim import SimulationConfig, sensor_preset, simulate_sequence, simulation_preset
from salsa_core.sim.render_pool import RenderPool
from salsa_core.train.datasets import ArraySequence

logger = logging.getLogger(__name__)


def simulation_for(preset: str, seed: int | None, sensor: str | None = None, overrides: dict[str, Any] | None = None) -> SimulationConfig:
    """``preset`` with world, route and noise seed ``seed`` (None: the preset's), the sensor
    preset ``sensor`` (None: the preset's own) and then ``overrides``.

    Raises:
        KeyError: unknown preset or sensor (the message lists the known ones).
    """
    merged: dict[str, Any] = {} if seed is None else {"world_seed": seed, "route_seed": seed, "noise_seed": seed}
    if sensor is not None:
        merged["sensor"] = sensor_preset(sensor).model_dump()
    return simulation_preset(preset, deep_merge(merged, overrides or {}))


def simulated_sequence(
    config: SimulationConfig, name: str, place: str | None = None, step: int = 1, progress: bool = True, pool: RenderPool | None = None
) -> ArraySequence:
    """Render every ``step``-th sweep of the drive of ``config`` into an in-memory sequence.

    Args:
        config: the simulation.
        name: sequence name.
        place: world-frame identity; default ``sim_<world>_world<seed>`` (same world, same place).
        step: keep sweeps 0, step, 2 step, ...
        progress: show a progress bar while rendering.
        pool: worker processes that render the sweeps (the clouds are the same); None = this process.
    """
    if step < 1:
        raise ValueError(f"step must be at least 1, got {step}")
    simulated = simulate_sequence(config)
    indices = range(0, len(simulated), step)
    scans = (pool or RenderPool(1)).render(simulated, indices)
    clouds = [scan.points for scan in tqdm(scans, desc=f"render {name}", total=len(indices), unit="scan", disable=not progress, leave=False)]
    logger.info("rendered %s: %d of %d sweeps (every %d)", name, len(clouds), len(simulated), step)
    place = place or f"sim_{config.world}_world{config.world_seed}"
    return ArraySequence(name, place, clouds, simulated.poses[::step], simulated.stamps[::step])
