"""Typed configuration: defaults, YAML overrides, validation messages, dump round trip."""

from pathlib import Path

import pytest

from salsa_core.config import ConfigError, PipelineConfig, dump_config, load_config
from salsa_core.descriptor.extractor import DescriptorExtractor

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_valid():
    config = load_config()
    assert config.database.exclude_recent_s == 30.0
    assert config.spectral_gv.distance_m == pytest.approx(0.4)


def test_shipped_pipeline_yaml_loads():
    config = load_config(ROOT / "config" / "pipeline.yaml")
    assert isinstance(config, PipelineConfig)


def test_livox_pipeline_yaml_merges_sweeps_for_salsa():
    config = load_config(ROOT / "config" / "pipeline_livox.yaml")
    assert config.descriptor == "salsa" and config.keyframes.accumulate_scans == 4
    assert PipelineConfig().keyframes.accumulate_scans == 1  # spinning LiDARs: the scan alone
    # the Livox file crops SALSA's input at 100 m; the default keeps the shipped weights' own 50 m
    livox, default = DescriptorExtractor(config.salsa).preprocessing, DescriptorExtractor(PipelineConfig().salsa).preprocessing
    assert (livox.crop_radius_m, livox.max_voxels, livox.ground_height_m) == (100.0, 2500, -1.5)
    assert default.crop_radius_m == 50.0 and default.max_voxels == 2500


def test_each_descriptor_retrieves_its_own_number_of_candidates():
    """Scan Context: database.top_k, each candidate gets ICP; SALSA: salsa_gates.rerank_top_k for
    SpectralGV to re-rank, the pre-selection raised to it where lower, every other field kept."""
    scan_context = load_config(None, {"database": {"top_k": 4, "preselect": 12, "exclude_recent_s": 7.0}})
    assert scan_context.retrieval_database() == scan_context.database
    salsa = scan_context.model_copy(update={"descriptor": "salsa"})
    assert (salsa.retrieval_database().top_k, salsa.retrieval_database().preselect) == (20, 20)
    assert salsa.retrieval_database().exclude_recent_s == 7.0 and salsa.database.top_k == 4
    few = load_config(None, {"descriptor": "salsa", "salsa_gates": {"rerank_top_k": 8}, "database": {"preselect": 50}})
    assert (few.retrieval_database().top_k, few.retrieval_database().preselect) == (8, 50)


def test_yaml_overrides_defaults(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("odometry:\n  voxel_size_m: 0.75\ndatabase:\n  top_k: 7\n")
    config = load_config(path)
    assert config.odometry.voxel_size_m == 0.75
    assert config.database.top_k == 7
    assert config.keyframes == PipelineConfig().keyframes


def test_given_defaults_sit_under_the_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("odometry:\n  voxel_size_m: 0.75\nworker: thread\n")
    base = PipelineConfig(worker="process", database={"top_k": 7})
    config = load_config(path, defaults=base)
    assert config.database.top_k == 7  # from the given defaults
    assert config.worker == "thread" and config.odometry.voxel_size_m == 0.75  # the file wins
    assert config.keyframes == PipelineConfig().keyframes  # neither sets it: code defaults
    assert load_config(defaults=base) == base


@pytest.mark.parametrize(
    ("yaml_text", "expected"),
    [
        ("odometry:\n  voxel_size_m: -1\n", ["odometry.voxel_size_m", "-1", "greater than"]),
        ("odometry:\n  voxel_sise_m: 1\n", ["odometry.voxel_sise_m", "unknown key", "did you mean odometry.voxel_size_m?"]),
        ("salsa_gates:\n  max_accepted: 2\n", ["salsa_gates.max_accepted", "unknown key", "icp_gates.max_accepted has that name"]),
        ("odometry:\n  flux_capacitor: 1\n", ["odometry.flux_capacitor", "unknown key", "check the spelling"]),
        ("database:\n  top_k: many\n", ["database.top_k", "'many'", "integer"]),
        ("pose_graph:\n  robust_kernel: tukey\n", ["pose_graph.robust_kernel", "tukey", "cauchy"]),
        ("- a\n- b\n", ["mapping"]),
    ],
)
def test_bad_values_name_key_value_and_rule(tmp_path, yaml_text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    for fragment in expected:
        assert fragment in str(info.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_assignment_is_validated():
    config = PipelineConfig()
    with pytest.raises(ValueError):
        config.keyframes.min_distance_m = -3.0


def test_dump_round_trip(tmp_path):
    config = load_config(overrides={"keyframes": {"min_distance_m": 3.5}, "descriptor": "salsa"})
    path = dump_config(config, tmp_path / "effective.yaml")
    assert load_config(path) == config


def test_the_training_recipes_in_config_are_valid():
    import yaml

    from salsa_core.config.train import TrainConfig

    recipes = sorted((ROOT / "config").glob("train_*.yaml"))
    assert len(recipes) >= 2
    for recipe in recipes:
        config = TrainConfig.model_validate(yaml.safe_load(recipe.read_text()))
        assert config.data, recipe
