"""Typed config <-> ROS parameters: specs, validation, the YAML file, and a real rclpy node."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import pytest
import yaml
from pydantic import Field
from rcl_interfaces.msg import ParameterType

from salsa_core.config import ConfigError, PipelineConfig, load_config
from salsa_core.config.base import Section
from salsa_ros.node_config import NodeConfig
from salsa_ros.parameters import (
    NODE_PIPELINE_DEFAULTS,
    build_config,
    config_values,
    node_specs,
    parameters_yaml,
    pipeline_specs,
    section_specs,
)
from salsa_ros.parameters import main as parameters_main

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = 41  # this module's private ROS domain


class _Inner(Section):
    ratio: float = Field(0.5, gt=0.0, lt=1.0, description="a ratio")
    count: int = Field(3, gt=0, lt=10, description="a count")
    cap: int | None = Field(None, ge=1, le=50, description="optional cap")
    name: str | None = Field(None, description="optional name")


class _Outer(Section):
    mode: Literal["a", "b"] = Field("a", description="mode")
    flag: bool = Field(True, description="a flag")
    inner: _Inner = _Inner()


def _flatten(tree: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def test_specs_map_types_ranges_and_none():
    specs = {s.name: s for s in section_specs(_Outer)}
    assert sorted(specs) == ["flag", "inner.cap", "inner.count", "inner.name", "inner.ratio", "mode"]
    assert specs["mode"].descriptor.type == ParameterType.PARAMETER_STRING
    assert "one of: a, b" in specs["mode"].descriptor.additional_constraints
    assert specs["flag"].descriptor.type == ParameterType.PARAMETER_BOOL
    ratio = specs["inner.ratio"].descriptor.floating_point_range[0]
    assert (ratio.from_value, ratio.to_value) == (0.0, 1.0)
    count = specs["inner.count"].descriptor.integer_range[0]
    assert (count.from_value, count.to_value) == (1, 9)  # exclusive bounds made inclusive for ints
    cap = specs["inner.cap"]
    assert cap.none_value == 0 and cap.default == 0 and not cap.descriptor.integer_range
    assert "0 = None" in cap.descriptor.description
    assert specs["inner.name"].none_value == "" and specs["inner.name"].default == ""


def test_optional_without_free_sentinel_is_refused():
    class Bad(Section):
        value: int | None = Field(None, ge=-5, le=5)

    with pytest.raises(TypeError, match="outside its range"):
        section_specs(Bad)


def test_unsupported_field_type_is_refused():
    class Bad(Section):
        values: list[float] = [1.0]

    with pytest.raises(TypeError, match="no ROS parameter mapping"):
        section_specs(Bad)


def test_build_config_round_trips_and_maps_sentinels():
    specs = section_specs(_Outer)
    values = config_values(_Outer(), specs)
    assert values["inner.cap"] == 0
    values["inner.cap"] = 7
    values["inner.name"] = "x"
    config = build_config(_Outer, specs, values, "test")
    assert config.inner.cap == 7 and config.inner.name == "x"
    values["inner.cap"] = 0
    assert build_config(_Outer, specs, values, "test").inner.cap is None


def test_build_config_names_the_bad_parameter():
    specs = pipeline_specs()
    values = config_values(NODE_PIPELINE_DEFAULTS, specs)
    values["odometry.max_range_m"] = -3.0
    values["descriptor"] = "nope"
    with pytest.raises(ConfigError) as error:
        build_config(PipelineConfig, specs, values, "test")
    assert "odometry.max_range_m" in str(error.value) and "descriptor" in str(error.value)


def test_every_pipeline_field_is_a_parameter_and_defaults_round_trip():
    specs = pipeline_specs()
    names = {s.name for s in specs}
    assert "odometry.voxel_size_m" in names and "pose_graph.robust_kernel" in names
    assert len(names) == len(specs)
    assert not names & {s.name for s in node_specs()}
    config = build_config(PipelineConfig, specs, config_values(NODE_PIPELINE_DEFAULTS, specs), "test")
    assert config == NODE_PIPELINE_DEFAULTS
    assert config.worker != "inline", "the node must run keyframe work off the scan callback by default"
    node = build_config(NodeConfig, node_specs(), config_values(NodeConfig(), node_specs()), "test")
    assert node == NodeConfig()


def test_loop_node_yaml_mirrors_the_defaults():
    path = ROOT / "config" / "loop_node.yaml"
    written = _flatten(yaml.safe_load(path.read_text())["/**"]["ros__parameters"])
    expected = _flatten(yaml.safe_load(parameters_yaml())["/**"]["ros__parameters"])
    assert written == expected, (
        "config/loop_node.yaml is out of date with the config defaults; regenerate it with "
        "`.venv/bin/python -m salsa_ros.parameters --write config/loop_node.yaml`"
    )
    for name, value in written.items():
        assert type(value) is next(s.kind for s in node_specs() + pipeline_specs() if s.name == name), name


def _livox_pipeline() -> PipelineConfig:
    return load_config(ROOT / "config" / "pipeline_livox.yaml", defaults=NODE_PIPELINE_DEFAULTS)


def test_loop_node_livox_yaml_carries_the_livox_pipeline_settings():
    path = ROOT / "config" / "loop_node_livox.yaml"
    written = _flatten(yaml.safe_load(path.read_text())["/**"]["ros__parameters"])
    expected = _flatten(yaml.safe_load(parameters_yaml(pipeline=_livox_pipeline()))["/**"]["ros__parameters"])
    assert written == expected, (
        "config/loop_node_livox.yaml is out of date with config/pipeline_livox.yaml; regenerate it with `.venv/bin/python -m "
        "salsa_ros.parameters --pipeline-config config/pipeline_livox.yaml --write config/loop_node_livox.yaml`"
    )
    specs = {spec.name: spec for spec in pipeline_specs()}
    for name, value in _flatten(yaml.safe_load((ROOT / "config" / "pipeline_livox.yaml").read_text())).items():
        assert specs[name].from_ros(written[name]) == value, name  # a None setting as its ROS stand-in
    defaults = _flatten(yaml.safe_load((ROOT / "config" / "loop_node.yaml").read_text())["/**"]["ros__parameters"])
    assert written["worker"] == "process" and written["descriptor"] != defaults["descriptor"]


def test_parameters_main_refuses_a_missing_pipeline_config(tmp_path, capsys):
    assert parameters_main(["--pipeline-config", str(tmp_path / "none.yaml"), "--write", str(tmp_path / "out.yaml")]) == 2
    assert "none.yaml not found" in capsys.readouterr().err
    assert not (tmp_path / "out.yaml").exists()


# --- on a real rclpy node --------------------------------------------------------------------

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from salsa_ros.node_parameters import NodeParameters  # noqa: E402


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    rclpy.shutdown(context=ctx)


def _node(context, *args: str) -> Node:
    return Node("loop_node", context=context, cli_args=["--ros-args", *args] if args else None)


def test_params_file_and_overrides_are_declared_and_validated(context):
    node = _node(context, "--params-file", str(ROOT / "config" / "loop_node.yaml"), "-p", "odometry.voxel_size_m:=0.5", "-p", "descriptor:=salsa")
    try:
        changes = []
        params = NodeParameters(node, on_change=changes.append)
        assert params.pipeline.odometry.voxel_size_m == 0.5
        assert params.pipeline.descriptor == "salsa"
        assert params.pipeline.salsa.max_voxels is None
        assert params.node == NodeConfig()
        described = node.describe_parameter("odometry.voxel_size_m")
        assert described.floating_point_range and "voxel" in described.description

        refused = node.set_parameters([Parameter("odometry.voxel_size_m", value=-1.0)])[0]
        assert not refused.successful and "out of range" in refused.reason
        refused = node.set_parameters([Parameter("database.max_distance", value=-3.0)])[0]
        assert not refused.successful and "database.max_distance" in refused.reason
        assert params.pipeline.database.max_distance is None
        refused = node.set_parameters([Parameter("input_topic", value="/other")])[0]
        assert not refused.successful and "read-only" in refused.reason
        assert changes == []

        accepted = node.set_parameters([Parameter("odometry.voxel_size_m", value=2)])[0]  # int for a double
        assert accepted.successful, accepted.reason
        assert params.pipeline.odometry.voxel_size_m == 2.0
        assert node.set_parameters([Parameter("publish_rejected", value=True)])[0].successful
        assert params.node.publish_rejected
        assert changes == [{"odometry.voxel_size_m"}, {"publish_rejected"}]
    finally:
        node.destroy_node()


def test_livox_params_file_gives_the_node_the_livox_pipeline(context):
    node = _node(context, "--params-file", str(ROOT / "config" / "loop_node_livox.yaml"))
    try:
        params = NodeParameters(node)
        assert params.pipeline == _livox_pipeline()
        assert params.pipeline.descriptor == "salsa" and params.pipeline.keyframes.accumulate_scans == 4
        assert params.pipeline.salsa.crop_radius_m == 100.0 and not params.pipeline.salsa.preprocess_from_checkpoint
        assert params.node == NodeConfig()
    finally:
        node.destroy_node()


def test_overrides_the_node_does_not_have_are_named_in_a_warning(context, monkeypatch):
    node = _node(context, "-p", "pose_graph.odom_sigma_rot_rad:=0.02", "-p", "odometry.voxel_size_m:=0.5")
    warnings = []
    monkeypatch.setattr(node.get_logger(), "warning", lambda message, **_: warnings.append(message))
    try:
        params = NodeParameters(node)
        assert params.pipeline.odometry.voxel_size_m == 0.5
        assert len(warnings) == 1 and "pose_graph.odom_sigma_rot_rad" in warnings[0] and "voxel_size_m" not in warnings[0]
    finally:
        node.destroy_node()
    quiet = _node(context, "--params-file", str(ROOT / "config" / "loop_node.yaml"), "-p", "use_sim_time:=true")
    monkeypatch.setattr(quiet.get_logger(), "warning", lambda message, **_: warnings.append(message))
    try:
        NodeParameters(quiet)
        assert len(warnings) == 1
    finally:
        quiet.destroy_node()


@pytest.mark.parametrize(
    "override, message",
    [
        ("odometry.voxel_size_m:=-2.0", "odometry.voxel_size_m"),
        ("odometry.voxel_size_m:=2", "decimal point"),
        ("qos_reliability:=sometimes", "qos_reliability"),
        ("database.max_distance:=-1.0", "database.max_distance"),
        ("odom_frame:=map", "must differ"),
        ("sensor_frame:=odom", "must differ"),
        ("map_frame:=/world", "starts with '/'"),
        ("initial_pose:='1,2,90'", "4 comma-separated numbers x,y,z,yaw_deg"),
        ("base_frame:=odom", "base_frame 'odom' must differ"),
        ("base_to_sensor:='1,2,3'", "6 comma-separated numbers x,y,z,roll_deg"),
    ],
)
def test_invalid_overrides_are_refused_at_start(context, override, message):
    node = _node(context, "-p", override)
    try:
        with pytest.raises(ConfigError, match=message):
            NodeParameters(node)
    finally:
        node.destroy_node()
