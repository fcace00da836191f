"""Typed config sections <-> ROS 2 parameters.

Every leaf field of a pydantic config section becomes one ROS parameter named by its dotted path
(``odometry.voxel_size_m``), typed from the annotation, described from the field's description,
with a FloatingPointRange / IntegerRange when the field has both a lower and an upper bound.
Optional fields (``X | None``) use a value outside their valid range to stand for None (``0``,
``-1`` or ``''``, stated in the description), because ROS parameters cannot hold None.

Validation is the pydantic model's: ``build_config`` turns a flat ``{name: value}`` mapping into the
model or raises ``salsa_core.config.ConfigError`` naming every bad parameter.
"""

from __future__ import annotations

import argparse
import sys
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Union

import annotated_types
import yaml
from pydantic import BaseModel
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

from salsa_core.config import ConfigError, PipelineConfig, load_config, validate_config
from salsa_ros.node_config import NodeConfig

RosValue = Union[bool, int, float, str]

_ROS_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}
_NONE_CANDIDATES: dict[type, tuple[RosValue, ...]] = {int: (0, -1), float: (0.0, -1.0), str: ("",)}

READ_ONLY_NODE_FIELDS = frozenset(
    {"input_topic", "qos_reliability", "qos_depth", "map_frame", "odom_frame", "sensor_frame", "publish_tf", "map_file", "diagnostics_period_s"}
)
"""Node fields fixed at start (topics, QoS, frames, timers are created once)."""

PIPELINE_NOTE = "applied to the pipeline at the next ~/reset"


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter mirroring one leaf field of a config section.

    Attributes:
        name: dotted ROS parameter name, e.g. ``"odometry.voxel_size_m"``.
        path: the field path inside the section model, e.g. ``("odometry", "voxel_size_m")``.
        kind: the Python type of the ROS value: bool, int, float or str.
        default: the ROS value of the default (``none_value`` when the default is None).
        none_value: the ROS value that stands for None on an Optional field, else None.
        descriptor: the ParameterDescriptor declared with the parameter.
    """

    name: str
    path: tuple[str, ...]
    kind: type
    default: RosValue
    none_value: RosValue | None
    descriptor: ParameterDescriptor

    def to_ros(self, value: Any) -> RosValue:
        """The ROS value of a model field value (None -> ``none_value``)."""
        if value is None:
            if self.none_value is None:
                raise ValueError(f"parameter {self.name} cannot be None")
            return self.none_value
        return self.kind(value)

    def from_ros(self, value: RosValue) -> Any:
        """The model field value of a ROS value (``none_value`` -> None)."""
        if self.none_value is not None and value == self.none_value:
            return None
        return value


def _unwrap_optional(annotation: Any) -> tuple[Any, bool]:
    if typing.get_origin(annotation) in (Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1 and len(args) < len(typing.get_args(annotation)):
            return args[0], True
    return annotation, False


def _bounds(metadata: Iterable[Any]) -> dict[str, float]:
    bounds: dict[str, float] = {}
    for item in metadata:
        for key in ("ge", "gt", "le", "lt"):
            if isinstance(item, getattr(annotated_types, key.capitalize())):
                bounds[key] = getattr(item, key)
    return bounds


def _within(value: float, bounds: Mapping[str, float]) -> bool:
    return (
        ("ge" not in bounds or value >= bounds["ge"])
        and ("gt" not in bounds or value > bounds["gt"])
        and ("le" not in bounds or value <= bounds["le"])
        and ("lt" not in bounds or value < bounds["lt"])
    )


def _kind_and_choices(name: str, annotation: Any) -> tuple[type, tuple[Any, ...]]:
    if typing.get_origin(annotation) is Literal:
        choices = typing.get_args(annotation)
        kinds = {type(c) for c in choices}
        if len(kinds) != 1 or next(iter(kinds)) not in _ROS_TYPES:
            raise TypeError(f"config field {name}: Literal choices must share one of bool/int/float/str, got {choices}")
        return next(iter(kinds)), choices
    if annotation is Path:
        return str, ()
    if annotation in _ROS_TYPES:
        return annotation, ()
    raise TypeError(
        f"config field {name} has type {annotation!r}, which has no ROS parameter mapping; "
        "use bool, int, float, str, a Literal of them, an Optional of those, or a nested Section"
    )


def _range(kind: type, bounds: Mapping[str, float]) -> dict[str, list]:
    low = bounds.get("ge", bounds.get("gt"))
    high = bounds.get("le", bounds.get("lt"))
    if low is None or high is None or kind not in (int, float):
        return {}
    if kind is float:
        return {"floating_point_range": [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]}
    low_i = int(low) + 1 if "gt" in bounds else int(low)
    high_i = int(high) - 1 if "lt" in bounds else int(high)
    return {"integer_range": [IntegerRange(from_value=low_i, to_value=high_i, step=1)]}


def _constraints(bounds: Mapping[str, float], choices: Sequence[Any], pattern: str | None) -> str:
    parts = [f"{symbol} {bounds[key]}" for key, symbol in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")) if key in bounds]
    if choices:
        parts.append("one of: " + ", ".join(str(c) for c in choices))
    if pattern:
        parts.append(f"matches {pattern}")
    return "; ".join(parts)


def section_specs(
    model: type[BaseModel],
    defaults: BaseModel | None = None,
    prefix: tuple[str, ...] = (),
    read_only: frozenset[str] = frozenset(),
    note: str = "",
) -> list[ParameterSpec]:
    """One ParameterSpec per leaf field of ``model``, nested sections flattened with dots.

    Args:
        model: the pydantic section class.
        defaults: an instance whose values are the defaults (``model()`` when None).
        prefix: path of ``model`` inside its parent (used by the recursion).
        read_only: top-level field names declared read-only (fixed after start).
        note: appended to every description (e.g. when a change takes effect).

    Raises:
        TypeError: a field has a type with no ROS mapping, or an Optional field has no value outside
            its range to stand for None.
    """
    defaults = model() if defaults is None else defaults
    specs: list[ParameterSpec] = []
    for field_name, info in model.model_fields.items():
        path = prefix + (field_name,)
        name = ".".join(path)
        value = getattr(defaults, field_name)
        annotation, optional = _unwrap_optional(info.annotation)
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            specs += section_specs(annotation, value, path, read_only, note)
            continue
        kind, choices = _kind_and_choices(name, annotation)
        bounds = _bounds(info.metadata)
        pattern = next((m.pattern for m in info.metadata if getattr(m, "pattern", None)), None)
        description = info.description or ""
        none_value: RosValue | None = None
        if optional:
            none_value = next((c for c in _NONE_CANDIDATES.get(kind, ()) if kind is str or not _within(c, bounds)), None)
            if none_value is None:
                raise TypeError(f"config field {name}: Optional[{kind.__name__}] needs a value outside its range to stand for None")
            description += f" ({none_value!r} = None)"
        if note:
            description += f"; {note}"
        descriptor = ParameterDescriptor(
            name=name,
            type=_ROS_TYPES[kind],
            description=description,
            additional_constraints=_constraints(bounds, choices, pattern),
            read_only=field_name in read_only and not prefix,
            **({} if optional else _range(kind, bounds)),
        )
        spec = ParameterSpec(name, path, kind, none_value if value is None else kind(value), none_value, descriptor)
        specs.append(spec)
    return specs


def build_config(model: type[BaseModel], specs: Sequence[ParameterSpec], values: Mapping[str, RosValue], source: str) -> BaseModel:
    """Validate flat ROS parameter values into ``model``.

    Args:
        model: the pydantic section class the specs were made from.
        specs: its parameter specs.
        values: ``{parameter name: ROS value}``; every spec name must be present.
        source: where the values come from, for the error message.

    Raises:
        ConfigError: a value is out of range, of the wrong type or not an allowed choice; the
            message names each parameter and the rule it broke.
    """
    nested: dict[str, Any] = {}
    for spec in specs:
        level = nested
        for key in spec.path[:-1]:
            level = level.setdefault(key, {})
        level[spec.path[-1]] = spec.from_ros(values[spec.name])
    return validate_config(nested, model, source)


def config_values(config: BaseModel, specs: Sequence[ParameterSpec]) -> dict[str, RosValue]:
    """``{parameter name: ROS value}`` of a config instance."""
    values = {}
    for spec in specs:
        value: Any = config
        for key in spec.path:
            value = getattr(value, key)
        values[spec.name] = spec.to_ros(value)
    return values


NODE_PIPELINE_DEFAULTS = PipelineConfig(worker="process")
"""The pipeline defaults of the node: keyframe work in a worker process, never in the callback (a
worker thread shares the GIL that KISS-ICP holds while it registers: bench/bench_node.py measured
scan-in -> odometry-out median 2469 ms with the thread, 517.7 ms with the process, 64 x 1024)."""


def node_specs() -> list[ParameterSpec]:
    """Parameter specs of the node-level settings (top-level names)."""
    return section_specs(NodeConfig, read_only=READ_ONLY_NODE_FIELDS)


def pipeline_specs() -> list[ParameterSpec]:
    """Parameter specs of the pipeline settings (dotted names), node defaults applied."""
    return section_specs(PipelineConfig, NODE_PIPELINE_DEFAULTS, note=PIPELINE_NOTE)


def parameters_yaml(
    node_name: str = "/**",
    pipeline: PipelineConfig = NODE_PIPELINE_DEFAULTS,
    source: Path | None = None,
    file_name: str = "config/loop_node.yaml",
) -> str:
    """The ros__parameters YAML file of every node and pipeline parameter.

    Args:
        node_name: the node the file applies to (``/**``: any).
        pipeline: the pipeline settings to write (the node's defaults unless given).
        source: the pipeline YAML file ``pipeline`` was read from, named in the header.
        file_name: where the file is written, named in the header's usage line.
    """
    node_params, pipeline_params = node_specs(), pipeline_specs()
    values = {spec.name: spec.default for spec in node_params} | config_values(pipeline, pipeline_params)
    nested: dict[str, Any] = {}
    for spec in node_params + pipeline_params:
        level = nested
        for key in spec.path[:-1]:
            level = level.setdefault(key, {})
        level[spec.path[-1]] = values[spec.name]
    command = "python -m salsa_ros.parameters" + (f" --pipeline-config {source.as_posix()}" if source else "") + f" --write {file_name}"
    settings = "at their defaults" if source is None else f"at the pipeline settings of {source.as_posix()}, defaults elsewhere"
    origin = f"loop_node parameters {settings}\n# (generated by `{command}`)."
    header = f"# {origin}\n# Use: loop_node --ros-args --params-file {file_name}\n# Optional settings use 0, -1 or '' for None (see `ros2 param describe`).\n"
    return header + yaml.safe_dump({node_name: {"ros__parameters": nested}}, sort_keys=False)


def main(argv: Sequence[str] | None = None) -> int:
    """Print or write a parameters file: the defaults, or a pipeline YAML file's settings."""
    parser = argparse.ArgumentParser(description="write a loop_node ros__parameters file, at the defaults or at a pipeline config's settings")
    parser.add_argument("--pipeline-config", type=Path, help="pipeline YAML file (as `salsa replay --config` takes) whose settings the file carries")
    parser.add_argument("--write", type=Path, help="write to this file instead of stdout")
    args = parser.parse_args(argv)
    pipeline = NODE_PIPELINE_DEFAULTS
    if args.pipeline_config is not None:
        try:
            pipeline = load_config(args.pipeline_config, defaults=NODE_PIPELINE_DEFAULTS)
        except (FileNotFoundError, ConfigError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    text = parameters_yaml(pipeline=pipeline, source=args.pipeline_config, file_name=args.write.as_posix() if args.write else "FILE")
    if args.write:
        args.write.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


__all__ = [
    "ConfigError",
    "NODE_PIPELINE_DEFAULTS",
    "ParameterSpec",
    "build_config",
    "config_values",
    "node_specs",
    "parameters_yaml",
    "pipeline_specs",
    "section_specs",
]

if __name__ == "__main__":
    raise SystemExit(main())
