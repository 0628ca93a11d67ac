"""Configuration: typed sections (schema.py) resolved from YAML files and overrides (loader.py)."""

from cokoslam.config.loader import dump_config, load_config, resolve_config_path, shipped_config_names
from cokoslam.config.schema import CokoConfig

__all__ = ["CokoConfig", "dump_config", "load_config", "resolve_config_path", "shipped_config_names"]
