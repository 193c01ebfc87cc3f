"""The sections of navd's configuration, as frozen dataclasses: the car profile (its DBC, where
its inputs are on CAN, their units, its geometry) and the can, gnss, output and log sections.

Each numeric field carries its range (navd.ranges); ``validate()`` checks the relations between
keys and raises ConfigError with ``key`` relative to its class. navd.config.loader builds them
from YAML, and ``filter`` and ``alerts`` are the estimator's own classes (navd.estimator)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional, Union

from navd.config.dbc import DBC_DIR, OUTPUT_MESSAGES, check_car_dbc
from navd.config.reasons import show, unknown
from navd.errors import ConfigError
from navd.estimator.inputs import DEFAULT_FIX_STD_M
from navd.ranges import ranged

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
                raise ConfigError(unknown("wheel", wheel, WHEELS), key=f"signals.{wheel}")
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
        check_car_dbc(self)


def _check_checksum_pair(cfg: Any) -> None:
    if cfg.checksum is None and cfg.checksum_algorithm != "none":
        raise ConfigError(
            f"checksum_algorithm is {show(cfg.checksum_algorithm)} but no checksum signal is named",
            key="checksum",
        )
    if cfg.checksum is not None and cfg.checksum_algorithm == "none":
        raise ConfigError(
            f"checksum signal {show(cfg.checksum)} named but checksum_algorithm is 'none'",
            key="checksum_algorithm",
        )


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
    default_std_m: float = ranged(DEFAULT_FIX_STD_M, 0.01, 1000, "m")  # m, std when the receiver gives neither accuracy nor HDOP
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
                raise ConfigError(unknown("output message", name, OUTPUT_MESSAGES), key=f"ids.{name}")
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
