"""Load, validate and write configs as YAML."""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from salsa_core.config.pipeline import PipelineConfig

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file or override has a wrong key, type or value; the message says which and why."""


def _sections(model: type[BaseModel]) -> dict[str, type[BaseModel]]:
    """The fields of ``model`` that are config sections themselves, by name."""
    return {
        name: field.annotation
        for name, field in model.model_fields.items()
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)
    }


def _unknown_key_hint(model: type[BaseModel], loc: tuple) -> str:
    """What to write instead of an unknown key at ``loc``: a close spelling in its own section,
    else the sections of ``model`` that have a field of that name (a key that moved)."""
    *parents, name = [str(part) for part in loc]
    section = model
    for part in parents:
        section = _sections(section).get(part)
        if section is None:
            return "check the spelling against the defaults"
    close = difflib.get_close_matches(name, list(section.model_fields), n=1)
    if close:
        return f"did you mean {'.'.join([*parents, close[0]])}?"
    elsewhere = [f"{other}.{name}" for other, fields in _sections(model).items() if name in fields.model_fields]
    if elsewhere:
        return f"{' or '.join(elsewhere)} has that name"
    return "check the spelling against the defaults"


def _describe(error: ValidationError, source: str, model: type[BaseModel]) -> str:
    lines = [f"invalid configuration in {source}:"]
    for item in error.errors():
        key = ".".join(str(p) for p in item["loc"]) or "<root>"
        if item["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key (value {item.get('input')!r}); {_unknown_key_hint(model, item['loc'])}")
        else:
            lines.append(f"  {key} = {item.get('input')!r}: {item['msg']}")
    return "\n".join(lines)


def validate_config(data: dict[str, Any] | None, model: type[M] = PipelineConfig, source: str = "<dict>") -> M:
    """Build ``model`` from a nested dict, raising ConfigError that names every bad key and value."""
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"invalid configuration in {source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return model.model_validate(data or {})
    except ValidationError as error:
        raise ConfigError(_describe(error, source, model)) from None


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``override`` applied key by key, nested dicts merged rather than replaced."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def load_config(
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    model: type[M] = PipelineConfig,
    defaults: M | None = None,
) -> M:
    """Defaults in code (or the fields set in ``defaults``), overridden by the YAML file at
    ``path``, then by ``overrides``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ConfigError: a key is unknown, or a value has the wrong type or is out of range.
    """
    data: dict[str, Any] = defaults.model_dump(exclude_unset=True) if defaults is not None else {}
    source = "<defaults>"
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} not found; pass an existing YAML file or omit it for the defaults")
        try:
            loaded = yaml.safe_load(path.read_text())
        except yaml.YAMLError as error:
            raise ConfigError(f"{path} is not valid YAML: {error}") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"invalid configuration in {path}: expected a mapping at the top level")
        data = deep_merge(data, loaded or {})
        source = str(path)
    if overrides:
        data = deep_merge(data, overrides)
        source += " + overrides"
    return validate_config(data, model, source)


def dump_config(config: BaseModel, path: str | Path) -> Path:
    """Write the effective config as YAML (every field, defaults included); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    return path
