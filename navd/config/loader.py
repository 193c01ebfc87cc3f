"""A config file to a ``Config``: navd's whole configuration, typed end to end.

Every error names the file, the dotted key and the reason, and exits navd with status 78::

    config/navd.yaml: car.steering.ratio: must be in [5, 40], got -15.3

Relative paths (``car`` as a file, ``car.dbc``, ``output.dbc``, ``log.dir``, ``state_dir``) are
resolved against the directory of the file that contains them. A Config keeps the bytes of every
file it was read from (config, car, the two DBCs), which the logs carry.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

from navd.config.build import Ctx, build_dataclass
from navd.config.dbc import MAX_DBC_BYTES, check_output_dbc, check_output_ids
from navd.config.reasons import yaml_name
from navd.config.schema import CanConfig, CarConfig, GnssConfig, LogConfig, OutputConfig
from navd.config.yamlsafe import MAX_YAML_BYTES, read_limited
from navd.errors import ConfigError
from navd.estimator.alerts import AlertConfig
from navd.estimator.settings import FilterConfig
from navd.textsafe import printable


@dataclass(frozen=True)
class Config:
    """navd's whole configuration: one typed section per top-level key of the file."""

    car: CarConfig = field(metadata={"include": True})  # a mapping, or the path of a car file
    can: CanConfig = CanConfig()
    gnss: GnssConfig = GnssConfig()
    filter: FilterConfig = FilterConfig()
    alerts: AlertConfig = AlertConfig()
    output: OutputConfig = OutputConfig()
    log: LogConfig = LogConfig()
    state_dir: Path = Path("/var/lib/navd")
    #: the main config file (None for Config.default)
    file: Optional[Path] = field(default=None, metadata={"yaml": False}, compare=False)
    #: raw bytes of every file used, by role: config, car, car_dbc, output_dbc
    sources: Mapping[str, bytes] = field(
        default_factory=dict, metadata={"yaml": False}, compare=False, repr=False
    )

    def validate(self) -> None:
        if any(s.type == "can" for s in self.gnss.sources) and self.car.gnss_can is None:
            raise ConfigError("a gnss source of type 'can' needs car.gnss_can", key="gnss.sources")
        check_output_ids(self.car, self.output)
        check_output_dbc(self.output)

    @classmethod
    def default(cls, car: CarConfig | Mapping | str | Path, **sections: Any) -> "Config":
        """A config without a file, for tests: ``car`` a CarConfig, a mapping (paths relative
        to the working directory) or a car YAML file; other sections as mappings or objects."""
        raw: dict[str, Any] = {}
        for k, v in sections.items():
            raw[k] = _to_plain(v) if dataclasses.is_dataclass(v) else v
        raw["car"] = str(car) if isinstance(car, Path) else (_to_plain(car) if isinstance(car, CarConfig) else car)
        return _load_raw(raw, file=None, base=Path.cwd())

    def as_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain JSON-able data (paths as strings)."""
        d = _to_plain(self)
        d.pop("file", None)
        d.pop("sources", None)
        return d

    @functools.cached_property
    def hash(self) -> str:
        """sha256 (hex) of the canonical resolved configuration."""
        text = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def source_files(self) -> dict[str, bytes]:
        """Raw texts of the files used (config, car, car_dbc, output_dbc), for the logs."""
        return dict(self.sources)


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, bytes):
        return None
    return obj


def _read_dbc_bytes(path: Path, key: str, ctx: Ctx) -> bytes:
    try:
        return read_limited(path, MAX_DBC_BYTES)
    except OSError as exc:  # it loaded a moment ago: changed under us
        raise ctx.error(key, f"cannot read {printable(str(path))}: {exc.strerror}") from None


def _load_raw(raw: Any, file: Optional[Path], base: Path, read: Optional[dict] = None) -> Config:
    """The Config of the YAML document ``raw`` (read from ``file``, paths relative to ``base``)."""
    ctx = Ctx(file, base, read)
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ctx.error("", f"the top level must be a mapping, got {yaml_name(raw)}")
    if "car" not in raw:
        raise ctx.error("car", "required key missing")
    cfg = build_dataclass(Config, raw, "", ctx)
    sources: dict[str, bytes] = {}
    if file is not None:
        sources["config"] = ctx.read[file] if file in ctx.read else read_limited(file, MAX_YAML_BYTES)
    if "car" in ctx.included:
        sources["car"] = ctx.read[ctx.included["car"]]
    sources["car_dbc"] = _read_dbc_bytes(cfg.car.dbc, "car.dbc", ctx)
    sources["output_dbc"] = _read_dbc_bytes(cfg.output.dbc_path, "output.dbc", ctx)
    return dataclasses.replace(cfg, file=file, sources=sources)


def load_config(path: str | Path) -> Config:
    """Load and validate a navd config file; ConfigError (exit status 78) names file, key, reason."""
    path = Path(path).expanduser().resolve()
    ctx = Ctx(path, path.parent)
    raw = ctx.read_yaml(path, "")
    return _load_raw(raw, path, path.parent, ctx.read)
