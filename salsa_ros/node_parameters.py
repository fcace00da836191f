"""Declare the node and pipeline parameters on an rclpy node and keep them validated.

At start every parameter is declared with its type, range and description (values from
``--params-file`` / ``-p`` override the defaults) and the whole set is validated by the pydantic
models; afterwards ``ros2 param set`` goes through the same validation and is refused with the
model's message when it fails. Overrides that name no parameter of this node (a misspelt or renamed
one) are logged as a warning, because rclpy ignores them silently.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from salsa_core.config import ConfigError, PipelineConfig
from salsa_ros.node_config import NodeConfig
from salsa_ros.parameters import RosValue, build_config, node_specs, pipeline_specs


ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
"""Parameters rclpy declares on every node."""


def _reason(error: Exception, name: str) -> str:
    """rclpy's message without the parameter name it appends."""
    return str(error).removesuffix(f": {name}")


class NodeParameters:
    """The validated node and pipeline configuration behind a node's ROS parameters.

    Attributes:
        node: the validated node-level settings; replaced when a ``ros2 param set`` succeeds.
        pipeline: the validated pipeline settings; changes take effect when the owner rebuilds its
            pipeline (``~/reset``).

    Raises (constructor):
        ConfigError: a parameter override has the wrong type or an invalid value; the message
            lists every bad parameter.
    """

    def __init__(self, ros_node: Node, on_change: Callable[[set[str]], None] | None = None):
        self._ros_node = ros_node
        self._on_change = on_change
        self._node_specs = node_specs()
        self._pipeline_specs = pipeline_specs()
        self._kinds = {spec.name: spec.kind for spec in self._node_specs + self._pipeline_specs}
        self._values = self._declare_all()
        self._warn_unknown_overrides()
        self.node: NodeConfig = self._build_node(self._values, "the node parameters")
        self.pipeline: PipelineConfig = self._build_pipeline(self._values, "the node parameters")
        ros_node.add_pre_set_parameters_callback(self._coerce_integers)
        ros_node.add_on_set_parameters_callback(self._validate_change)

    @property
    def values(self) -> dict[str, RosValue]:
        """``{parameter name: ROS value}`` of every declared node and pipeline parameter."""
        return dict(self._values)

    def _declare_all(self) -> dict[str, RosValue]:
        errors: list[str] = []
        values: dict[str, RosValue] = {}
        for spec in self._node_specs + self._pipeline_specs:
            try:
                parameter = self._ros_node.declare_parameter(spec.name, spec.default, spec.descriptor)
            except InvalidParameterTypeException as error:
                hint = "; write a decimal point for a double, e.g. 1.0" if spec.kind is float else ""
                errors.append(f"  {spec.name}: {_reason(error, spec.name)}{hint}")
                continue
            except InvalidParameterValueException as error:
                errors.append(f"  {spec.name}: {_reason(error, spec.name)} (allowed: {spec.descriptor.additional_constraints})")
                continue
            values[spec.name] = parameter.value
        if errors:
            raise ConfigError("invalid loop_node parameters:\n" + "\n".join(errors))
        return values

    def _warn_unknown_overrides(self) -> None:
        # rclpy keeps the --params-file / -p values in a private dict; without it nothing is checked
        overrides = getattr(self._ros_node, "_parameter_overrides", {})
        unknown = sorted(
            name for name in overrides
            if name not in self._kinds and name not in ROS_OWN_PARAMETERS and not name.startswith("qos_overrides.")
        )
        if unknown:
            self._ros_node.get_logger().warning(
                f"ignoring {len(unknown)} parameter(s) that loop_node does not have: {', '.join(unknown)} "
                "(misspelt or renamed? config/loop_node.yaml lists every parameter)"
            )

    def _build_node(self, values: dict[str, RosValue], source: str) -> NodeConfig:
        return build_config(NodeConfig, self._node_specs, values, source)

    def _build_pipeline(self, values: dict[str, RosValue], source: str) -> PipelineConfig:
        return build_config(PipelineConfig, self._pipeline_specs, values, source)

    def _coerce_integers(self, parameters: Sequence[Parameter]) -> list[Parameter]:
        """``ros2 param set x 1`` on a double parameter means 1.0."""
        return [
            Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            if self._kinds.get(p.name) is float and p.type_ == Parameter.Type.INTEGER
            else p
            for p in parameters
        ]

    def _validate_change(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        candidate = dict(self._values)
        candidate.update({p.name: p.value for p in parameters if p.name in candidate})
        changed = {p.name for p in parameters if p.name in self._values}
        try:
            node = self._build_node(candidate, "ros2 param set")
            pipeline = self._build_pipeline(candidate, "ros2 param set")
        except ConfigError as error:
            return SetParametersResult(successful=False, reason=str(error))
        self._values, self.node, self.pipeline = candidate, node, pipeline
        if self._on_change is not None and changed:
            self._on_change(changed)
        return SetParametersResult(successful=True)
