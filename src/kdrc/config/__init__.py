"""Problem files: the TOML schema, its validation and the specifications it builds."""

from kdrc.config.schema import (
    Config,
    config_to_dict,
    config_to_toml,
    default_grid,
    load_config,
    parse_config,
)

__all__ = [
    "Config",
    "config_to_dict",
    "config_to_toml",
    "default_grid",
    "load_config",
    "parse_config",
]
