"""navd's GNSS sources built from the ``gnss`` config section: the one place that knows every
kind (gpsd, nmea; can fixes come through the CAN decoder instead)."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable

from navd.config import GnssConfig
from navd.errors import ConfigError
from navd.gnss.base import ThreadSource
from navd.gnss.gpsd import GpsdSource
from navd.gnss.stream import NmeaStreamSource


def make_sources(config: GnssConfig, out: queue.Queue, *, stamp_latency_s: float = 0.0,
                 clock: Callable[[], float] = time.time) -> list[ThreadSource]:
    """The threaded sources of ``config.sources``, pushing into ``out``. ``stamp_latency_s``:
    how much later than its time of validity the receiver stamps a fix (the car profile's
    ``gnss_antenna.stamp_latency_s``), taken off once, here, never again downstream."""
    common = {
        "uere_m": config.uere_m,
        "default_std_m": config.default_std_m,
        "stamp_latency_s": float(stamp_latency_s),
        "lost_after_s": config.lost_after_s,
        "clock": clock,
    }
    built: list[ThreadSource] = []
    for i, src in enumerate(config.sources):
        if src.type == "gpsd":
            built.append(GpsdSource(src.host or "127.0.0.1", src.port, out, **common))
        elif src.type == "nmea":
            path = src.device or src.path
            if not path:
                raise ConfigError("an nmea source needs 'device' or 'path'", key=f"gnss.sources[{i}]")
            built.append(NmeaStreamSource(path, out, baudrate=src.baudrate, **common))
        elif src.type != "can":
            raise ConfigError(f"unknown source type {src.type!r} (gpsd, nmea or can)", key=f"gnss.sources[{i}].type")
    return built
