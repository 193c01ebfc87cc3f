"""navd's configuration: a YAML file loaded into frozen, typed, validated dataclasses.

``schema`` holds the sections, ``loader`` the whole ``Config`` and ``load_config``, ``build`` the
type-hint-driven builder and its messages, ``yamlsafe`` the bounded YAML reader and ``dbc`` the
DBC loading and the checks of a profile against its DBC. The names callers use are here.
"""

from navd.config.dbc import DBC_DIR, MAX_DBC_BYTES, OUTPUT_MESSAGES, find_message, load_dbc
from navd.config.loader import Config, load_config
from navd.config.schema import (
    CHECKSUM_ALGORITHMS,
    WHEELS,
    AntennaConfig,
    CanConfig,
    CarConfig,
    GeometryConfig,
    GnssCanConfig,
    GnssConfig,
    GnssSourceConfig,
    LogConfig,
    OriginConfig,
    OutputConfig,
    SteeringConfig,
    WheelSpeedsConfig,
)
from navd.config.yamlsafe import MAX_YAML_BYTES, MAX_YAML_DEPTH, MAX_YAML_EXPANDED, parse_yaml, read_limited

__all__ = [
    "CHECKSUM_ALGORITHMS", "DBC_DIR", "MAX_DBC_BYTES", "MAX_YAML_BYTES", "MAX_YAML_DEPTH", "MAX_YAML_EXPANDED",
    "OUTPUT_MESSAGES", "WHEELS", "AntennaConfig", "CanConfig", "CarConfig", "Config", "GeometryConfig",
    "GnssCanConfig", "GnssConfig", "GnssSourceConfig", "LogConfig", "OriginConfig", "OutputConfig",
    "SteeringConfig", "WheelSpeedsConfig", "find_message", "load_config", "load_dbc", "parse_yaml", "read_limited",
]
