"""Synthetic LiDAR worlds for tests, demos and training: procedural scenes, a culled numpy ray
caster, spinning and rosette sensor models, trajectories with revisits, and bag export.

Start with ``simulate_sequence(simulation_preset("demo"))`` and ``write_sequence``, or do both with
``simulate_to_bag``.
"""

from salsa_core.sim.config import SENSOR_PRESETS, SIMULATION_PRESETS, SimulationConfig, sensor_preset, simulation_preset
from salsa_core.sim.export import SequenceFiles, SimulatedSequence, simulate_sequence, simulate_to_bag, write_sequence
from salsa_core.sim.trajectory import Revisits, true_revisits

__all__ = [
    "SENSOR_PRESETS",
    "SIMULATION_PRESETS",
    "Revisits",
    "SequenceFiles",
    "SimulatedSequence",
    "SimulationConfig",
    "sensor_preset",
    "simulate_sequence",
    "simulate_to_bag",
    "simulation_preset",
    "true_revisits",
    "write_sequence",
]
