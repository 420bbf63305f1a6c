"""The shared configuration schema, its presets and its loader."""

from cdpr_ti.config.loader import PRESETS, ConfigError, load_config, make_config, to_toml
from cdpr_ti.config.schema import Config

__all__ = ["PRESETS", "Config", "ConfigError", "load_config", "make_config", "to_toml"]
