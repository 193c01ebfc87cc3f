"""navd's configuration: YAML files loaded into frozen, typed, validated dataclasses.

The loader is generic: every section is a frozen dataclass and is built from YAML by its type
hints (nested dataclasses, ``Literal[...]``, ``int`` accepted where ``float`` is asked,
``list``/``tuple``, ``dict[str, X]``, ``Optional``/unions, ``Path``). It rejects unknown keys
(suggesting the closest known one), wrong types and impossible values (each dataclass may define
``validate()``, which raises :class:`navd.errors.ConfigError` with ``key`` relative to itself, or
``ValueError``). Every error names the file, the dotted key and the reason::

    config/navd.yaml: car.steering.ratio: must be > 0, got -15.3

Relative paths (``car`` as a file, ``car.dbc``, ``output.dbc``, ``log.dir``, ``state_dir``) are
resolved against the directory of the file that contains them.

The ``filter`` and ``alerts`` sections are typed by ``navd.estimator.core.FilterConfig`` and
``navd.estimator.alerts.AlertConfig``; they are imported lazily, and while they do not exist these two
sections are kept as plain mappings. ``validate()`` may raise or return its problems as a list
of ``(key, reason)`` (the convention of navd.estimator.core and navd.estimator.alerts).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import importlib
import json
import math
import os
import reprlib
import stat
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Union

import yaml

from navd.errors import ConfigError
from navd.ranges import out_of_range, ranged
from navd.textsafe import printable

#: navd's own output messages, as named in ``dbc/navd.dbc``; frame id = ``output.base_id`` +
#: index here, unless ``output.ids`` overrides it
OUTPUT_MESSAGES: tuple[str, ...] = (
    "NAVD_POS_LOCAL",
    "NAVD_POS_LAT",
    "NAVD_POS_LON",
    "NAVD_MOTION",
    "NAVD_TYRE_PARAMS",
    "NAVD_TYRE_FORCES",
    "NAVD_UNCERTAINTY",
    "NAVD_ALERTS",
    "NAVD_STATUS",
)

#: the repository's ``dbc/`` directory (navd's own DBC is shipped there)
DBC_DIR = Path(__file__).resolve().parent.parent / "dbc"

CHECKSUM_ALGORITHMS = ("none", "crc8_sae_j1850", "toyota")
WHEELS = ("fl", "fr", "rl", "rr")


def _not_below(obj: Any, name: str, floor: str) -> None:
    """``obj.name`` must be at least ``obj.floor``: a back-off's longest wait and its shortest, a
    retention and one file's size."""
    v, lo = getattr(obj, name), getattr(obj, floor)
    if v < lo:
        raise ConfigError(f"must be >= {floor} ({lo}), got {v}", key=name)


# ---------------------------------------------------------------------------------------------
# The car profile
# ---------------------------------------------------------------------------------------------


class _CanInput:
    """What the three CAN inputs share: a frame is late ``timeout_s`` after the last, which is
    ``timeout`` when set and ten nominal periods otherwise (the issue's default)."""

    period: float
    timeout: Optional[float]

    @property
    def timeout_s(self) -> float:
        return self.timeout if self.timeout is not None else 10.0 * self.period


@dataclass(frozen=True)
class SteeringConfig(_CanInput):
    """Where the steering-wheel angle is on CAN and how to turn it into the road-wheel angle:
    ``delta = sign * (angle - offset) / ratio`` with ``angle = signal + sum(extra_signals)`` in
    ``unit``, then converted to rad."""

    message: Union[str, int]  # DBC message name or frame id
    signal: str
    ratio: float = ranged(lo=5, hi=40, unit="")  # steering-wheel angle / road-wheel angle (dimensionless)
    extra_signals: tuple[str, ...] = ()
    unit: Literal["deg", "rad"] = "deg"
    offset: float = ranged(0.0, -1000, 1000, "(steering.unit)")  # in `unit`
    sign: Literal[1, -1] = 1
    counter: Optional[str] = None
    checksum: Optional[str] = None
    checksum_algorithm: Literal["none", "crc8_sae_j1850", "toyota"] = "none"
    fault_signals: tuple[str, ...] = ()
    period: float = ranged(0.01, 0.001, 10, "s")  # s, nominal
    timeout: Optional[float] = ranged(None, 0.001, 60, "s")  # s; None = 10 x period

    def validate(self) -> None:
        _check_checksum_pair(self)

    @property
    def signals_used(self) -> tuple[str, ...]:
        return (self.signal, *self.extra_signals)


@dataclass(frozen=True)
class WheelSpeedsConfig(_CanInput):
    """Where the wheel speeds are on CAN; the car computes them as ``omega * nominal_radius``."""

    message: Union[str, int]
    signals: dict[str, str]  # wheel (fl, fr, rl, rr) -> signal name
    nominal_radius: float = ranged(lo=0.1, hi=2, unit="m")  # m
    unit: Literal["km/h", "mph", "m/s"] = "km/h"
    counter: Optional[str] = None
    checksum: Optional[str] = None
    checksum_algorithm: Literal["none", "crc8_sae_j1850", "toyota"] = "none"
    fault_signals: tuple[str, ...] = ()
    period: float = ranged(0.01, 0.001, 10, "s")  # s
    timeout: Optional[float] = ranged(None, 0.001, 60, "s")  # s; None = 10 x period

    def validate(self) -> None:
        for wheel in self.signals:
            if wheel not in WHEELS:
                raise ConfigError(_unknown("wheel", wheel, WHEELS), key=f"signals.{wheel}")
        for wheel in ("fl", "fr"):
            if wheel not in self.signals:
                raise ConfigError("the front wheels fl and fr are required", key="signals")
        _check_checksum_pair(self)

    @property
    def signals_used(self) -> tuple[str, ...]:
        return tuple(self.signals.values())


@dataclass(frozen=True)
class GeometryConfig:
    """Vehicle geometry: a, b (m) from the centre of mass G to the front and rear axles."""

    a: float = ranged(lo=0.1, hi=10, unit="m")  # m
    b: float = ranged(lo=0.1, hi=10, unit="m")  # m
    mass: float = ranged(lo=100, hi=100000, unit="kg")  # kg
    track: float = ranged(1.55, 0.5, 3, "m")  # m

    @property
    def wheelbase(self) -> float:
        return self.a + self.b


@dataclass(frozen=True)
class AntennaConfig:
    """GNSS antenna position relative to G in the body frame (m, x forward, y left)."""

    forward: float = ranged(0.0, -20, 20, "m")
    left: float = ranged(0.0, -5, 5, "m")
    #: s, how much later than its true time of validity this receiver stamps its fixes (the
    #: RAV4's u-blox: 0.1); taken off the fix times once, where they are parsed
    stamp_latency_s: float = ranged(0.0, 0, 1, "s")


@dataclass(frozen=True)
class GnssCanConfig(_CanInput):
    """A GNSS receiver that puts its fixes on CAN (lat/lon in deg, accuracy in m)."""

    message: Union[str, int]
    lat: str
    lon: str
    accuracy: Optional[str] = None
    period: float = ranged(0.1, 0.01, 10, "s")  # s
    timeout: Optional[float] = ranged(None, 0.01, 60, "s")  # s; None = 10 x period

    @property
    def signals_used(self) -> tuple[str, ...]:
        return tuple(s for s in (self.lat, self.lon, self.accuracy) if s)


@dataclass(frozen=True)
class CarConfig:
    """A car is a profile, never code: its DBC, where its inputs are, their units, geometry."""

    name: str
    dbc: Path
    steering: SteeringConfig
    wheel_speeds: WheelSpeedsConfig
    geometry: GeometryConfig
    gnss_antenna: AntennaConfig = AntennaConfig()
    gnss_can: Optional[GnssCanConfig] = None

    def validate(self) -> None:
        _check_car_dbc(self)


def _check_checksum_pair(cfg: Any) -> None:
    if cfg.checksum is None and cfg.checksum_algorithm != "none":
        raise ConfigError(
            f"checksum_algorithm is {_show(cfg.checksum_algorithm)} but no checksum signal is named",
            key="checksum",
        )
    if cfg.checksum is not None and cfg.checksum_algorithm == "none":
        raise ConfigError(
            f"checksum signal {_show(cfg.checksum)} named but checksum_algorithm is 'none'",
            key="checksum_algorithm",
        )


@functools.lru_cache(maxsize=16)
def _load_dbc_cached(path: str, mtime_ns: int) -> Any:
    import cantools

    # strict=False: real DBCs (opendbc) have overlapping signals in messages navd never reads
    return cantools.database.load_file(path, strict=False)


def load_dbc(path: Path) -> Any:
    """Load a DBC once (cached by path and modification time); raises ConfigError if it fails."""
    try:
        st = path.stat()
    except OSError as exc:
        raise ConfigError(f"DBC file not found: {printable(str(path))} ({exc.strerror})", key="dbc") from None
    if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_DBC_BYTES:
        why = "not a regular file" if not stat.S_ISREG(st.st_mode) else f"more than {MAX_DBC_BYTES} bytes"
        raise ConfigError(f"cannot load DBC {printable(str(path))}: {why}", key="dbc")
    try:
        return _load_dbc_cached(str(path), st.st_mtime_ns)
    except Exception as exc:  # cantools raises several unrelated types on a bad file
        raise ConfigError(f"cannot load DBC {printable(str(path))}: {printable(str(exc), 300)}", key="dbc") from None


def find_message(db: Any, ref: Union[str, int]) -> Any:
    """The cantools message named ``ref`` (or with frame id ``ref``); KeyError if absent."""
    if isinstance(ref, int):
        return db.get_message_by_frame_id(ref)
    return db.get_message_by_name(ref)


def _check_car_dbc(car: CarConfig) -> None:
    """The messages and signals the profile names exist in its DBC, and checksums sit in the
    last byte (where navd.io.can.checksums computes them)."""
    db = load_dbc(car.dbc)
    inputs: list[tuple[str, Any]] = [("steering", car.steering), ("wheel_speeds", car.wheel_speeds)]
    if car.gnss_can is not None:
        inputs.append(("gnss_can", car.gnss_can))
    for section, cfg in inputs:
        try:
            msg = find_message(db, cfg.message)
        except KeyError:
            names = [m.name for m in db.messages]
            raise ConfigError(
                _unknown(f"message in {car.dbc.name}", cfg.message, names), key=f"{section}.message"
            ) from None
        known = [s.name for s in msg.signals]

        def need(name: str, key: str) -> Any:
            if name not in known:
                raise ConfigError(
                    _unknown(f"signal of {msg.name} in {car.dbc.name}", name, known),
                    key=f"{section}.{key}",
                )
            return msg.get_signal_by_name(name)

        if section == "wheel_speeds":
            for wheel, sig in cfg.signals.items():
                need(sig, f"signals.{wheel}")
        else:
            for i, sig in enumerate(cfg.signals_used):
                need(sig, "signal" if (section == "steering" and i == 0) else "extra_signals")
        for i, sig in enumerate(getattr(cfg, "fault_signals", ())):
            need(sig, f"fault_signals[{i}]")
        if getattr(cfg, "counter", None):
            need(cfg.counter, "counter")
        if getattr(cfg, "checksum", None):
            s = need(cfg.checksum, "checksum")
            if s.length != 8 or _byte_of(s) != msg.length - 1:
                raise ConfigError(
                    f"checksum signal {s.name} of {msg.name} must be the 8 bits of the last byte",
                    key=f"{section}.checksum",
                )


def _byte_of(sig: Any) -> int:
    """Byte index holding an 8-bit, byte-aligned signal (-1 if it is not byte-aligned)."""
    if sig.start % 8 != (7 if sig.byte_order == "big_endian" else 0):
        return -1
    return sig.start // 8


# ---------------------------------------------------------------------------------------------
# The other sections
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CanConfig:
    """The CAN interface, through python-can."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: Optional[int] = ranged(None, 5000, 1000000, "bit/s")  # bit/s; None = leave the interface as configured
    receive_own_messages: bool = False
    reconnect_min_s: float = ranged(0.1, 0.01, 60, "s")
    reconnect_max_s: float = ranged(5.0, 0.01, 3600, "s")

    def validate(self) -> None:
        _not_below(self, "reconnect_max_s", "reconnect_min_s")


@dataclass(frozen=True)
class GnssSourceConfig:
    type: Literal["gpsd", "nmea", "can"]
    host: str = "127.0.0.1"  # gpsd
    port: int = ranged(2947, 1, 65535, "")  # gpsd
    device: Optional[str] = None  # nmea: serial device
    baudrate: int = ranged(9600, 300, 4000000, "bit/s")  # nmea, bit/s
    path: Optional[Path] = None  # nmea: a file to read instead of a device (replay, tests)
    #: m per axis: the best horizontal 1-sigma this receiver may claim; a smaller GST std or
    #: HDOP figure is raised to it (navd.gnss.sanity). 0.5: standalone; RTK fixed: ~0.02
    min_std_m: float = ranged(0.5, 0.001, 100, "m")

    def validate(self) -> None:
        if self.type == "nmea" and self.device is None and self.path is None:
            raise ConfigError("an nmea source needs a device or a path", key="device")


@dataclass(frozen=True)
class OriginConfig:
    """Origin of the local ENU plane (deg, deg, m); None = the first good fix."""

    lat: float = ranged(lo=-90, hi=90, unit="deg")
    lon: float = ranged(lo=-180, hi=180, unit="deg")
    alt: float = ranged(0.0, -1000, 10000, "m")


@dataclass(frozen=True)
class GnssConfig:
    sources: tuple[GnssSourceConfig, ...] = (GnssSourceConfig(type="gpsd"),)
    latency_s: float = ranged(0.1, 0, 2, "s")  # s, expected delay from a fix's time of validity to its arrival at navd
    uere_m: float = ranged(3.0, 0.01, 100, "m")  # m, user equivalent range error: std = uere * HDOP
    default_std_m: float = ranged(2.5, 0.01, 1000, "m")  # m, std when the receiver gives neither accuracy nor HDOP
    origin: Optional[OriginConfig] = None
    max_speed: float = ranged(100.0, 1, 200, "m/s")  # m/s, faster fixes are rejected
    lost_after_s: float = ranged(2.0, 0.1, 60, "s")  # s without a fix -> GNSS lost


@dataclass(frozen=True)
class OutputConfig:
    """navd's own messages on the bus (``dbc/navd.dbc``) and their rates."""

    enabled: bool = True
    dbc: Optional[Path] = None  # None = navd's dbc/navd.dbc
    base_id: int = ranged(0x6A0, 0, 0x1FFFFFFF, "")  # id of the first message in OUTPUT_MESSAGES, the others follow
    ids: dict[str, int] = ranged(lo=0, hi=0x1FFFFFFF, unit="", default_factory=dict)  # per-message override
    extended: bool = False  # 29-bit identifiers
    state_hz: float = ranged(50.0, 0.1, 200, "Hz")
    alerts_hz: float = ranged(10.0, 0.1, 200, "Hz")  # alerts are also sent at once on a change
    status_hz: float = ranged(1.0, 0.1, 100, "Hz")

    def validate(self) -> None:
        for name in self.ids:
            if name not in OUTPUT_MESSAGES:
                raise ConfigError(_unknown("output message", name, OUTPUT_MESSAGES), key=f"ids.{name}")
        top = 0x1FFFFFFF if self.extended else 0x7FF
        ids = self.frame_ids
        for name, fid in ids.items():
            if not 0 <= fid <= top:
                key = f"ids.{name}" if name in self.ids else "base_id"
                raise ConfigError(f"frame id 0x{fid:X} of {name} is outside 0..0x{top:X}", key=key)
        seen: dict[int, str] = {}
        for name, fid in ids.items():
            if fid in seen:
                raise ConfigError(f"{name} and {seen[fid]} share frame id 0x{fid:X}", key="ids")
            seen[fid] = name

    @property
    def frame_ids(self) -> dict[str, int]:
        """Frame id of each of navd's output messages."""
        return {n: self.ids.get(n, self.base_id + i) for i, n in enumerate(OUTPUT_MESSAGES)}

    @property
    def dbc_path(self) -> Path:
        return self.dbc if self.dbc is not None else DBC_DIR / "navd.dbc"


@dataclass(frozen=True)
class LogConfig:
    """MCAP logs."""

    dir: Path = Path("/var/log/navd")
    max_file_mb: float = ranged(256.0, 0.1, 1000000, "MB")  # MB, a new file beyond
    max_file_s: float = ranged(3600.0, 1, 604800, "s")  # s, a new file beyond
    retention_mb: float = ranged(4096.0, 0.1, 100000000, "MB")  # MB, oldest files deleted beyond
    compression: Literal["zstd", "lz4", "none"] = "zstd"

    def validate(self) -> None:
        _not_below(self, "retention_mb", "max_file_mb")


def _lazy_type(module: str, name: str) -> Optional[type]:
    """navd.estimator.core.FilterConfig / navd.estimator.alerts.AlertConfig, or None while they do not exist."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return None
        raise
    cls = getattr(mod, name, None)
    return cls if dataclasses.is_dataclass(cls) else None


def _section_default(module: str, name: str) -> Any:
    cls = _lazy_type(module, name)
    return cls() if cls is not None else {}


@dataclass(frozen=True)
class Config:
    """navd's whole configuration. ``filter`` is a ``navd.estimator.core.FilterConfig`` and ``alerts`` a
    ``navd.estimator.alerts.AlertConfig`` (plain dicts while those classes do not exist)."""

    car: CarConfig
    can: CanConfig = CanConfig()
    gnss: GnssConfig = GnssConfig()
    filter: Any = field(default_factory=lambda: _section_default("navd.estimator.settings", "FilterConfig"))
    alerts: Any = field(default_factory=lambda: _section_default("navd.estimator.alerts", "AlertConfig"))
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
        # navd transmits only on its own ids: they must not be ids it listens to
        db = load_dbc(self.car.dbc)
        listened = {}
        for section, ref in (("steering", self.car.steering.message),
                             ("wheel_speeds", self.car.wheel_speeds.message)):
            listened[find_message(db, ref).frame_id] = section
        for name, fid in self.output.frame_ids.items():
            if fid in listened:
                raise ConfigError(
                    f"frame id 0x{fid:X} of {name} is the car's {listened[fid]} message",
                    key="output.base_id" if name not in self.output.ids else f"output.ids.{name}",
                )
        _check_output_dbc(self.output)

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


def _check_output_dbc(out: OutputConfig) -> None:
    path = out.dbc_path
    try:
        db = load_dbc(path)
    except ConfigError as exc:
        raise ConfigError(exc.reason, key="output.dbc") from None
    names = {m.name for m in db.messages}
    for name in OUTPUT_MESSAGES:
        if name not in names:
            raise ConfigError(f"{path.name} lacks message {name}", key="output.dbc")


# ---------------------------------------------------------------------------------------------
# The generic builder
# ---------------------------------------------------------------------------------------------


class _Ctx:
    """Where we are: the file (for messages) and the directory relative paths resolve against."""

    def __init__(self, file: Optional[Path], base: Path, read: Optional[dict] = None):
        self.file = file
        self.base = base
        #: path -> the bytes read from it (shared with the contexts of included files)
        self.read: dict[Path, bytes] = {} if read is None else read

    def error(self, key: str, reason: str) -> ConfigError:
        return ConfigError(reason, file=printable(str(self.file)) if self.file else None,
                           key=printable(key) if key else None)


def _unknown(what: str, name: Any, known: typing.Iterable[str]) -> str:
    known = list(known)
    close = difflib.get_close_matches(str(name), known, n=1, cutoff=0.6)
    if close:
        hint = f"; did you mean {close[0]!r}?"
    else:  # a DBC may have hundreds of messages: a dozen, and how many there are
        shown = ", ".join(printable(str(k), 60) for k in known[:12])
        hint = f"; known: {shown}" + (f", ... ({len(known)} in all)" if len(known) > 12 else "")
    return f"unknown {what} {_show(name)}{hint}"


def _tname(tp: Any) -> str:
    if tp is type(None):
        return "null"
    if isinstance(tp, type):
        return {"str": "string", "int": "integer", "float": "number", "bool": "boolean",
                "Path": "path"}.get(tp.__name__, tp.__name__)
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_tname(a) for a in typing.get_args(tp))
    if origin in (list, tuple):
        return f"list of {_tname(typing.get_args(tp)[0])}"
    if origin is dict:
        return f"mapping of {_tname(typing.get_args(tp)[1])}"
    return str(tp)


#: a value from a file, shown in a message: a few items and characters of it, never the whole
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 4, 4, 4, 60, 60


def _show(v: Any) -> str:
    """``repr(v)`` bounded (reprlib stops at a few items, so a huge value costs nothing) and with
    control characters escaped."""
    return printable(_REPR.repr(v))


def _yname(v: Any) -> str:
    return {type(None): "null", bool: "boolean", int: "integer", float: "number", str: "string",
            list: "list", dict: "mapping"}.get(type(v), type(v).__name__)


def _build(tp: Any, value: Any, key: str, ctx: _Ctx) -> Any:
    """Turn YAML data ``value`` into an instance of type ``tp``, or raise ConfigError at ``key``."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return _build_dataclass(tp, value, key, ctx)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ctx.error(key, f"must be {_tname(tp)}, got null")
        errors = []
        for arm in args:
            if arm is type(None):
                continue
            try:
                return _build(arm, value, key, ctx)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        raise ctx.error(key, f"must be {_tname(tp)}, got {_yname(value)} {_show(value)}")
    if origin is Literal:
        allowed = typing.get_args(tp)
        # bool is an int in Python: never let True stand for 1
        if isinstance(value, bool) or value not in allowed:
            raise ctx.error(key, f"must be one of {', '.join(repr(a) for a in allowed)}, got {_show(value)}")
        return value
    if origin in (list, tuple):
        args = typing.get_args(tp)
        item = args[0] if args else Any
        if origin is tuple and len(args) == 2 and args[1] is not Ellipsis:
            raise TypeError(f"unsupported config type {tp} at {key}")
        if not isinstance(value, list):
            raise ctx.error(key, f"must be a list, got {_yname(value)} {_show(value)}")
        items = [_build(item, v, f"{key}[{i}]", ctx) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        args = typing.get_args(tp)
        vt = args[1] if args else Any
        if not isinstance(value, dict):
            raise ctx.error(key, f"must be a mapping, got {_yname(value)} {_show(value)}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ctx.error(f"{key}.{k}", "keys must be strings")
            out[k] = _build(vt, v, f"{key}.{k}", ctx)
        return out
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.error(key, f"must be a boolean, got {_yname(value)} {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(key, f"must be an integer, got {_yname(value)} {_show(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ctx.error(key, f"must be a number, got {_yname(value)} {_show(value)}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond a float's range: 10**400
            raise ctx.error(key, f"must be a number, got an integer too large for one: {_show(value)}") from None
        if math.isnan(v):
            raise ctx.error(key, "must be a number, got NaN")
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ctx.error(key, f"must be a string, got {_yname(value)} {_show(value)}")
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            raise ctx.error(key, f"must be a path (string), got {_yname(value)} {_show(value)}")
        p = Path(value).expanduser()
        return p if p.is_absolute() else (ctx.base / p).resolve()
    raise TypeError(f"unsupported config type {tp!r} at {key}")


def _build_dataclass(cls: type, value: Any, key: str, ctx: _Ctx) -> Any:
    if isinstance(value, cls):
        return value
    if value is None:
        value = {}
    if not isinstance(value, dict):
        raise ctx.error(key, f"must be a mapping, got {_yname(value)} {_show(value)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.metadata.get("yaml", True)}
    prefix = f"{key}." if key else ""
    for k in value:
        if k not in fields:
            raise ctx.error(f"{prefix}{k}", _unknown("key", k, fields))
    kwargs = {}
    for name, f in fields.items():
        sub = f"{prefix}{name}"
        if name in value:
            if name in _SPECIAL and not key:
                kwargs[name] = _SPECIAL[name](value[name], sub, ctx)
            else:
                kwargs[name] = _build(hints[name], value[name], sub, ctx)
            _check_range(f, kwargs[name], sub, ctx)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ctx.error(sub, "required key missing")
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a __post_init__ of a class we do not own
        raise ctx.error(key, str(exc)) from None
    _validate(obj, key, ctx)
    return obj


def _check_range(f: dataclasses.Field, value: Any, key: str, ctx: _Ctx) -> None:
    """``value`` of field ``f`` inside the field's range (navd.ranges), each value of a mapping
    (``output.ids``) too."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_range(f, v, f"{key}.{k}", ctx)
        return
    reason = out_of_range(f, value)
    if reason is not None:
        raise ctx.error(key, reason)


def _validate(obj: Any, key: str, ctx: _Ctx) -> None:
    check = getattr(obj, "validate", None)
    if check is None:
        return
    prefix = f"{key}." if key else ""
    try:
        problems = check()
    except ConfigError as exc:
        if exc.file:  # already complete (e.g. raised inside a car file)
            raise
        raise ctx.error(f"{prefix}{exc.key}" if exc.key else key, exc.reason) from None
    except ValueError as exc:
        raise ctx.error(key, str(exc)) from None
    # navd.estimator.core / navd.estimator.alerts return their problems as [(key, reason), ...] instead of raising
    if problems:
        sub, reason = problems[0]
        raise ctx.error(f"{prefix}{sub}" if sub else key, reason)


def _build_car(value: Any, key: str, ctx: _Ctx) -> CarConfig:
    if isinstance(value, str):
        path = Path(value).expanduser()
        path = path if path.is_absolute() else (ctx.base / path).resolve()
        raw = _read_yaml(path, ctx, key)
        cctx = _Ctx(path, path.parent, ctx.read)
        if not isinstance(raw, dict) or "car" not in raw:
            raise cctx.error("car", "a car file must have a top-level 'car:' mapping")
        for k in raw:
            if k != "car":
                raise cctx.error(k, _unknown("top-level key in a car file", k, ["car"]))
        ctx.car_file = path  # type: ignore[attr-defined]
        return _build_dataclass(CarConfig, raw["car"], "car", cctx)
    return _build_dataclass(CarConfig, value, key, ctx)


def _build_lazy(module: str, name: str) -> Any:
    def build(value: Any, key: str, ctx: _Ctx) -> Any:
        cls = _lazy_type(module, name)
        if cls is None:
            if value is None:
                return {}
            if not isinstance(value, dict):
                raise ctx.error(key, f"must be a mapping, got {_yname(value)} {_show(value)}")
            return dict(value)
        return _build_dataclass(cls, value, key, ctx)

    return build


_SPECIAL = {
    "car": _build_car,
    "filter": _build_lazy("navd.estimator.settings", "FilterConfig"),
    "alerts": _build_lazy("navd.estimator.alerts", "AlertConfig"),
}


#: bytes: the largest config or car file navd reads (config/navd.yaml is 9 KB, a car profile 2 KB)
MAX_YAML_BYTES = 256 * 1024
#: the most a YAML document may expand to, counting one per node plus the characters of each
#: scalar, an alias at every place it is used. YAML's aliases share one node, but navd's hash,
#: its error messages and the replay's rewrite of a log's config expand them: a 1.2 KB "billion
#: laughs" file reached 3.4 GB. A document without aliases stays below 2 x its size, so
#: aliases keep working as a shorthand (``period: &p 0.01`` ... ``*p``) and only a blow-up is
#: refused.
MAX_YAML_EXPANDED = 2 * MAX_YAML_BYTES
#: nesting levels: PyYAML composes recursively, "[" x 100000 would end in a RecursionError
MAX_YAML_DEPTH = 64
#: bytes: the largest DBC navd reads (opendbc's largest is about 1 MB)
MAX_DBC_BYTES = 16 * 1024 * 1024


class _SafeLoader(yaml.SafeLoader):
    """SafeLoader that rejects a key given twice in one mapping (PyYAML keeps the last), limits
    the nesting depth and the expanded size (see MAX_YAML_EXPANDED), and refuses an alias to a
    collection that contains it (a cycle, which nothing could expand)."""

    def __init__(self, stream: Any):
        super().__init__(stream)
        self._depth = 0
        self._expanded = 0
        self._open: set[str] = set()  # anchors of the collections being composed
        self._size: dict[int, int] = {}  # id(node) -> its expanded size

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            if event.anchor in self._open:
                raise yaml.composer.ComposerError(None, None, f"alias *{printable(event.anchor, 40)} refers to a "
                                                  "collection that contains it", event.start_mark)
            node = super().compose_node(parent, index)
            self._grow(self._size.get(id(node), 1), event)
            return node
        if self._depth >= MAX_YAML_DEPTH:
            raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_YAML_DEPTH} levels",
                                              event.start_mark)
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            self._open.add(anchor)
        self._depth += 1
        before = self._expanded
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
            self._open.discard(anchor)
        own = 1 + (len(node.value) if isinstance(node, yaml.ScalarNode) else 0)
        self._grow(own, event)
        self._size[id(node)] = self._expanded - before
        return node

    def _grow(self, n: int, event: Any) -> None:
        self._expanded += n
        if self._expanded > MAX_YAML_EXPANDED:
            raise yaml.composer.ComposerError(
                None, None, f"expands to more than {MAX_YAML_EXPANDED} nodes and characters "
                "(aliases counted at each use)", event.start_mark)


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
    seen = set()
    for knode, _ in node.value:
        if knode.tag == "tag:yaml.org,2002:merge":  # ``<<: *base``: its keys may be overridden
            continue
        k = loader.construct_object(knode)
        try:
            hash(k)
        except TypeError:  # ``? [a, b]``: a list or a mapping as a key
            raise yaml.constructor.ConstructorError(
                None, None, f"a key must be a plain value, not {_yname(k)}", knode.start_mark) from None
        if k in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {_show(k)}", knode.start_mark
            )
        seen.add(k)
    return loader.construct_mapping(node)


_SafeLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def read_limited(path: Path, limit: int) -> bytes:
    """The bytes of ``path``, which must be a regular file (a symlink to one is fine) of at most
    ``limit`` bytes. Opened without blocking, so a FIFO or a device is refused, not waited on
    or read forever; OSError (with ``strerror`` saying why) otherwise."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "a socket"
                    if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise OSError(0, f"{kind}, not a regular file")
        if st.st_size > limit:
            raise OSError(0, f"{st.st_size} bytes, more than the {limit} a config file may have")
        chunks, n = [], 0
        while n <= limit:  # at most limit + 1 bytes, whatever st_size said
            b = os.read(fd, limit + 1 - n)
            if not b:
                break
            chunks.append(b)
            n += len(b)
        if n > limit:
            raise OSError(0, f"more than the {limit} bytes a config file may have")
        return b"".join(chunks)
    finally:
        os.close(fd)


def parse_yaml(data: bytes, source: str) -> Any:
    """The YAML document in ``data``, read with navd's limits (MAX_YAML_BYTES, MAX_YAML_EXPANDED,
    MAX_YAML_DEPTH, no duplicate keys). ``source`` names it in the ConfigError: a config file or
    a log's attachment, which are read by this one function."""
    src = printable(source)
    if len(data) > MAX_YAML_BYTES:
        raise ConfigError(f"{len(data)} bytes, more than the {MAX_YAML_BYTES} a config file may have", file=src)
    loader = None
    try:
        loader = _SafeLoader(data)  # decodes the stream: non-UTF-8 bytes or a NUL raise here
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise ConfigError(f"invalid YAML: {printable(str(exc).replace(chr(10), chr(32)), 400)}", file=src) from None
    finally:
        if loader is not None:
            loader.dispose()


def _read_yaml(path: Path, ctx: _Ctx, key: str) -> Any:
    try:
        text = read_limited(path, MAX_YAML_BYTES)
    except OSError as exc:
        raise ctx.error(key, f"cannot read {printable(str(path))}: {exc.strerror}") from None
    ctx.read[path] = text
    return parse_yaml(text, str(path))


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


def _read_dbc_bytes(path: Path, key: str, ctx: _Ctx) -> bytes:
    try:
        return read_limited(path, MAX_DBC_BYTES)
    except OSError as exc:  # it loaded a moment ago: changed under us
        raise ctx.error(key, f"cannot read {printable(str(path))}: {exc.strerror}") from None


def _load_raw(raw: Any, file: Optional[Path], base: Path, read: Optional[dict] = None) -> Config:
    ctx = _Ctx(file, base, read)
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ctx.error("", f"the top level must be a mapping, got {_yname(raw)}")
    if "car" not in raw:
        raise ctx.error("car", "required key missing")
    cfg = _build_dataclass(Config, raw, "", ctx)
    sources: dict[str, bytes] = {}
    if file is not None:
        sources["config"] = ctx.read[file] if file in ctx.read else read_limited(file, MAX_YAML_BYTES)
    car_file = getattr(ctx, "car_file", None)
    if car_file is not None:
        sources["car"] = ctx.read[car_file]
    sources["car_dbc"] = _read_dbc_bytes(cfg.car.dbc, "car.dbc", ctx)
    sources["output_dbc"] = _read_dbc_bytes(cfg.output.dbc_path, "output.dbc", ctx)
    return dataclasses.replace(cfg, file=file, sources=sources)


def load_config(path: str | Path) -> Config:
    """Load and validate a navd config file; ConfigError (exit status 78) names file, key, reason."""
    path = Path(path).expanduser().resolve()
    ctx = _Ctx(path, path.parent)
    raw = _read_yaml(path, ctx, "")
    return _load_raw(raw, path, path.parent, ctx.read)
