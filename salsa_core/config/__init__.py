"""Typed configuration: one section per stage, defaults in code, YAML overrides."""

from salsa_core.config.io import ConfigError, dump_config, load_config, validate_config
from salsa_core.config.pipeline import PipelineConfig

__all__ = ["ConfigError", "PipelineConfig", "dump_config", "load_config", "validate_config"]
