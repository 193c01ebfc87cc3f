"""GNSS fixes carried on the CAN bus (some cars broadcast their receiver's position), decoded
through the car's DBC by the profile's ``car.gnss_can`` (message, lat, lon, accuracy, period).

The fix's time is the frame's receive timestamp minus ``latency_s``: such messages carry no
time of validity of their own.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from navd.config import GnssCanConfig
from navd.errors import DbcError
from navd.estimator.geo import enu_course
from navd.estimator.inputs import GnssFix


class CanFixDecoder:
    """``feed(msg) -> GnssFix | None`` for the profile's ``gnss_can`` message.

    config: the profile's ``car.gnss_can``. dbc: a ``cantools`` database, or a path to a DBC file.
    Not in the profile (yet), so keywords: the signals ``alt`` (m), ``speed`` (m/s), ``course``
    (deg clockwise from north) and ``valid`` (0: no fix); ``latency_s`` (s, the bus delay taken
    off the receive time), ``accuracy_scale`` (multiplies the accuracy signal, e.g. 0.51 for a
    95 % figure), ``default_std_m`` (m, when there is no accuracy signal).
    ``frame_id``: the id to route to ``feed``. Counters in ``counts``: ``frames``, ``fixes``,
    ``decode_error``, ``no-fix``, ``other-id``.
    """

    def __init__(self, config: GnssCanConfig | None, dbc: Any, *, alt: str | None = None, speed: str | None = None,
                 course: str | None = None, valid: str | None = None, latency_s: float = 0.0,
                 accuracy_scale: float = 1.0, default_std_m: float = 2.5):
        import cantools

        if config is None:
            raise DbcError("CanFixDecoder: car.gnss_can is not set")
        if not hasattr(dbc, "get_message_by_name"):
            try:
                dbc = cantools.database.load_file(str(dbc))
            except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
                raise DbcError(f"{dbc}: cannot load DBC: {exc}") from exc
        self.dbc = dbc
        msg_key = config.message
        try:
            if isinstance(msg_key, int):
                self.message = dbc.get_message_by_frame_id(msg_key)
            else:
                self.message = dbc.get_message_by_name(str(msg_key))
        except KeyError:
            raise DbcError(f"car.gnss_can.message: {msg_key!r} is not in the DBC") from None
        self.frame_id: int = self.message.frame_id
        self.is_extended_frame: bool = self.message.is_extended_frame
        names = {s.name for s in self.message.signals}
        self.signals: dict[str, str | None] = {}
        for key, sig, required in (("lat", config.lat, True), ("lon", config.lon, True),
                                   ("accuracy", config.accuracy, False), ("alt", alt, False),
                                   ("speed", speed, False), ("course", course, False), ("valid", valid, False)):
            if sig is None:
                if required:
                    raise DbcError(f"car.gnss_can.{key}: missing (a signal of {self.message.name})")
                self.signals[key] = None
                continue
            if sig not in names:
                raise DbcError(f"car.gnss_can.{key}: signal {sig!r} is not in message {self.message.name}")
            self.signals[key] = sig
        self.latency_s = float(latency_s)
        self.accuracy_scale = float(accuracy_scale)
        self.default_std_m = float(default_std_m)
        self.period = config.period
        self.counts: Counter[str] = Counter()

    def feed(self, msg) -> GnssFix | None:
        """Decode one ``can.Message``; None for another id, a bad frame or no fix."""
        if msg.arbitration_id != self.frame_id:
            self.counts["other-id"] += 1
            return None
        self.counts["frames"] += 1
        try:
            values = self.message.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception:  # cantools raises several types for short or bad frames
            self.counts["decode_error"] += 1
            return None

        def val(key: str) -> float:
            sig = self.signals[key]
            if sig is None or sig not in values:
                return math.nan
            v = float(values[sig])
            return v if math.isfinite(v) else math.nan

        lat, lon = val("lat"), val("lon")
        mode = 3 if math.isfinite(val("alt")) else 2
        if self.signals["valid"] is not None and not val("valid"):
            mode = 1
        acc = val("accuracy")
        if math.isfinite(acc) and acc > 0:
            std, std_from = acc * self.accuracy_scale, "can"
        else:
            std, std_from = self.default_std_m, "default"
        track = val("course")
        t_rx = float(msg.timestamp)
        fix = GnssFix(
            t=t_rx - self.latency_s,
            lat=lat,
            lon=lon,
            alt=val("alt"),
            std_east=std,
            std_north=std,
            speed=val("speed"),
            course=enu_course(track) if math.isfinite(track) else math.nan,
            mode=mode,
            source=f"can:{self.message.name}",
            extra={"t_arrival": t_rx, "std_from": std_from, "accuracy": acc},
        )
        if mode < 2:
            self.counts["no-fix"] += 1
        self.counts["fixes"] += 1
        return fix
