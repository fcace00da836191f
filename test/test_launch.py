"""launch/loop_node.launch.py and rviz/loop_node.rviz: the launch file starts the installed
loop_node with an installed parameters file and remaps its input topic the way the node resolves
it; every topic of the RViz view is one the node publishes or subscribes to, with a QoS that
matches.

The PyPI ROS wheels have neither `launch` nor `launch_ros`, so the launch file runs here against
recording stand-ins of the five classes it uses; with a full ROS install it also runs against the
real ones."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

from salsa_ros.node_config import NodeConfig

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / "launch" / "loop_node.launch.py"
RVIZ_FILE = ROOT / "rviz" / "loop_node.rviz"
DOMAIN_ID = 47  # this module's private ROS domain


class Recorded:
    """Stands in for a launch class: keeps its positional and keyword arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stand_ins() -> dict[str, types.ModuleType]:
    modules = {}
    for module_name, names in {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument"],
        "launch.conditions": ["IfCondition"],
        "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution"],
        "launch_ros": [],
        "launch_ros.actions": ["Node"],
        "launch_ros.substitutions": ["FindPackageShare"],
    }.items():
        module = types.ModuleType(module_name)
        for name in names:
            setattr(module, name, type(name, (Recorded,), {}))
        modules[module_name] = module
    return modules


def _load_launch_module(name: str):
    spec = importlib.util.spec_from_file_location(name, LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def described(monkeypatch):
    """The launch description built against the stand-ins: (arguments by name, nodes by executable)."""
    for name, module in _stand_ins().items():
        monkeypatch.setitem(sys.modules, name, module)
    description = _load_launch_module("loop_node_launch_stand_in").generate_launch_description()
    (entities,) = description.args
    arguments = {e.args[0]: e.kwargs for e in entities if type(e).__name__ == "DeclareLaunchArgument"}
    nodes = {e.kwargs["executable"]: e.kwargs for e in entities if type(e).__name__ == "Node"}
    return arguments, nodes


@pytest.fixture
def setup_kwargs(monkeypatch) -> dict:
    """The keyword arguments setup.py passes to setuptools.setup (run from the repository root)."""
    import setuptools

    captured = {}
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: captured.update(kwargs))
    spec = importlib.util.spec_from_file_location("salsa_ros_setup", ROOT / "setup.py")
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    return captured


def _console_scripts(setup_kwargs: dict) -> set[str]:
    return {script.split("=")[0].strip() for script in setup_kwargs["entry_points"]["console_scripts"]}


def _installed_share_files(setup_kwargs: dict) -> set[str]:
    """Paths under share/salsa_ros that the data_files install, relative to it."""
    installed = set()
    for target, files in setup_kwargs["data_files"]:
        if target.startswith("share/salsa_ros"):
            relative = target.removeprefix("share/salsa_ros").strip("/")
            installed.update(str(Path(relative) / Path(f).name) for f in files)
    return installed


def _share_path(substitution) -> str:
    """``PathJoinSubstitution([FindPackageShare('salsa_ros'), 'a', 'b'])`` (stand-ins) as 'a/b'."""
    (parts,) = substitution.args
    share, *rest = parts
    assert type(share).__name__ == "FindPackageShare" and share.args == ("salsa_ros",)
    return str(Path(*rest))


def test_the_launch_file_starts_the_installed_loop_node_with_an_installed_params_file(described, setup_kwargs):
    arguments, nodes = described
    node = nodes["loop_node"]
    assert node["package"] == "salsa_ros" and node["name"] == "loop_node"
    assert "loop_node" in _console_scripts(setup_kwargs)
    installed = _installed_share_files(setup_kwargs)
    params_default = _share_path(arguments["params_file"]["default_value"])
    assert params_default == "config/loop_node.yaml"
    assert {params_default, "config/loop_node_livox.yaml", "launch/loop_node.launch.py", "rviz/loop_node.rviz"} <= installed
    params_file, overrides = node["parameters"]
    assert params_file.args == ("params_file",)
    assert overrides["use_sim_time"].args == ("use_sim_time",)
    assert arguments["use_sim_time"]["default_value"] == "false"


def test_the_launch_file_remaps_the_topic_the_shipped_params_files_subscribe_to(described):
    arguments, nodes = described
    ((source, target),) = nodes["loop_node"]["remappings"]
    assert target.args == ("points_topic",)
    assert arguments["points_topic"]["default_value"] == source
    ((rviz_source, rviz_target),) = nodes["rviz2"]["remappings"]  # its input cloud display shows the same topic
    assert (rviz_source, rviz_target.args) == (source, ("points_topic",))
    assert "Value: " + source in RVIZ_FILE.read_text()
    for params_file in ("loop_node.yaml", "loop_node_livox.yaml"):
        (params,) = yaml.safe_load((ROOT / "config" / params_file).read_text()).values()
        assert params["ros__parameters"].get("input_topic", NodeConfig().input_topic) == source, params_file


def test_rviz_starts_only_on_request_with_the_installed_view(described):
    arguments, nodes = described
    rviz = nodes["rviz2"]
    assert arguments["rviz"]["default_value"] == "false"
    assert rviz["condition"].args[0].args == ("rviz",)
    flag, view = rviz["arguments"]
    assert flag == "-d" and _share_path(view) == "rviz/loop_node.rviz"


def test_the_launch_file_runs_against_the_real_launch_packages():
    pytest.importorskip("launch_ros", reason="launch_ros is not on PyPI; a full ROS 2 install has it")
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument

    description = _load_launch_module("loop_node_launch").generate_launch_description()
    assert isinstance(description, LaunchDescription)
    declared = {e.name for e in description.entities if isinstance(e, DeclareLaunchArgument)}
    assert declared == {"params_file", "points_topic", "use_sim_time", "rviz"}


def _rviz_topics() -> dict[str, dict]:
    """``{topic: its Topic block}`` of every display of the RViz view."""
    view = yaml.safe_load(RVIZ_FILE.read_text())
    displays = view["Visualization Manager"]["Displays"]
    assert view["Visualization Manager"]["Global Options"]["Fixed Frame"] == NodeConfig().map_frame
    return {d["Topic"]["Value"]: d["Topic"] for d in displays if "Topic" in d}


def test_every_rviz_topic_is_the_nodes_with_a_matching_qos():
    rclpy = pytest.importorskip("rclpy")
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from salsa_ros.loop_node import LoopNode

    class IdlePipeline:
        def __init__(self, config, map_file):
            pass

        def close(self):
            pass

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    try:
        node = LoopNode(pipeline_factory=IdlePipeline, context=context, cli_args=["--ros-args", "-r", "/points:=/velodyne_points"])
        try:
            published = {p.topic_name: p.qos_profile for p in node.publishers}
            subscribed = {s.topic_name for s in node.subscriptions}
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert subscribed == {"/velodyne_points", "/initialpose"}, "the launch file's remapping must reach the cloud subscription"
    view = yaml.safe_load(RVIZ_FILE.read_text())
    (tool,) = [t for t in view["Visualization Manager"]["Tools"] if t["Class"] == "rviz_default_plugins/SetInitialPose"]
    assert tool["Topic"]["Value"] in subscribed, "RViz's 2D Pose Estimate reaches the node"
    topics = _rviz_topics()
    assert NodeConfig().input_topic in topics
    shown = {topic: block for topic, block in topics.items() if topic != NodeConfig().input_topic}
    assert {"/loop_node/odometry", "/loop_node/odometry_corrected", "/loop_node/path", "/loop_node/loop_closures", "/loop_node/map"} <= set(shown)
    for topic, block in shown.items():
        assert topic in published, f"{topic} in {RVIZ_FILE.name} is not published by loop_node ({sorted(published)})"
        qos = published[topic]
        if block["Reliability Policy"] == "Reliable":
            assert qos.reliability == ReliabilityPolicy.RELIABLE, f"{topic}: RViz would receive nothing"
        latched = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert (block["Durability Policy"] == "Transient Local") == latched, f"{topic}: RViz would miss the last message or receive nothing"

