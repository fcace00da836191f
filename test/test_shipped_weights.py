"""The SALSA weights that ship in the package: what their metadata promises, and that they
recognise places of a world they were never trained on (the demo's city, world seed 0)."""

import numpy as np
import pytest
import torch

from salsa_core.descriptor.checkpoint import load_checkpoint
from salsa_core.descriptor.extractor import SHIPPED_WEIGHTS, DescriptorExtractor
from salsa_core.sim import simulate_sequence, simulation_preset

pytestmark = pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason=f"no shipped weights at {SHIPPED_WEIGHTS} (make weights)")

QUERIES = (620, 700, 900, 1000, 1100, 1140)  # revisits of the demo route: opposite direction (620, 700), same direction
MAP_STEP = 5  # the map: every 5th scan of the first 60 s (0.5 s, about 4 m apart)
MAP_END = 600


def test_the_shipped_file_is_small_half_precision_and_documents_itself():
    assert SHIPPED_WEIGHTS.stat().st_size < 20e6
    stored = torch.load(SHIPPED_WEIGHTS, weights_only=True)
    network = {value.dtype for key, value in stored["state_dict"].items() if value.is_floating_point() and not key.startswith("pca.")}
    assert network == {torch.float16} and stored["state_dict"]["pca.weight"].dtype == torch.float32
    metadata = load_checkpoint(SHIPPED_WEIGHTS).metadata
    assert metadata.pca_fitted
    assert "salsa train --config config/train_salsa.yaml" in metadata.command and "salsa export-weights" in metadata.command
    assert metadata.preprocess["max_voxels"] and metadata.preprocess["crop_radius_m"]
    assert "seed" in metadata.trained_on and metadata.extra["train_config"]["data"]
    stages = [*metadata.extra.get("earlier_train_configs", []), metadata.extra["train_config"]]
    trained_worlds = {source["seed"] for stage in stages for source in stage["data"]}
    assert trained_worlds.isdisjoint({0, 101, 102, 103, 104, 105, 106})  # the demo world below, the evaluation and validation worlds
    assert any(key.endswith("/salsa/R@1_5m") for key in metadata.evaluation)


def test_the_shipped_weights_retrieve_revisits_of_an_unseen_world():
    """Top-1 among a map of 120 scans of the route's first minute: a random network would pick a
    map scan within 5 m about once in 40 tries; the trained one must find most revisits."""
    drive = simulate_sequence(simulation_preset("demo"))
    extractor = DescriptorExtractor()
    map_indices = np.arange(0, MAP_END, MAP_STEP)
    map_descriptors = np.stack([d.global_descriptor for d in extractor.compute_batch([drive.scan(int(i)).points for i in map_indices])])
    positions = drive.poses[:, :3, 3]
    hits = 0
    for query in QUERIES:
        nearest_map = map_indices[np.argmin(np.linalg.norm(positions[map_indices] - positions[query], axis=1))]
        assert np.linalg.norm(positions[nearest_map] - positions[query]) < 5.0  # the query does revisit the map
        descriptor = extractor.compute(drive.scan(query).points).global_descriptor
        best = map_indices[int(np.argmax(map_descriptors @ descriptor))]
        hits += np.linalg.norm(positions[best] - positions[query]) < 5.0
    assert hits >= 4, f"{hits}/{len(QUERIES)} revisits found"


def test_opposite_direction_revisits_are_matched_through_the_turned_view():
    """Queries driving the demo's first street the other way (scans 620 and 700): the database's
    distance to the map scan they revisit goes through the 180-degree view and is smaller than
    the distance of the scan as seen."""
    drive = simulate_sequence(simulation_preset("demo"))
    extractor = DescriptorExtractor()
    positions = drive.poses[:, :3, 3]
    map_indices = np.arange(0, MAP_END, MAP_STEP)
    for query in QUERIES[:2]:
        revisited = int(map_indices[np.argmin(np.linalg.norm(positions[map_indices] - positions[query], axis=1))])
        query_descriptor, map_descriptor = extractor.compute_batch([drive.scan(query).points, drive.scan(revisited).points])
        match = query_descriptor.compare(map_descriptor.for_storage())
        as_seen = float(np.linalg.norm(query_descriptor.global_descriptor - map_descriptor.global_descriptor))
        assert match.yaw_rad == pytest.approx(np.pi), (query, revisited, match, as_seen)
        assert match.distance < as_seen
