"""The car's CAN frames -> validated inputs (``SteerAngle``, ``WheelSpeeds``, ``GnssFix``).

``CarDecoder(car)`` loads the car's DBC once and builds the frame-id -> handler map once. Each
handler has its signals compiled into shift-and-mask extractors, so a wanted frame costs a few
integer operations and an unknown frame one dict lookup.

Validation of a wanted frame, in this order (the first failure names the reason):

    length     len(data) differs from the DBC's message length
    checksum   the profile's algorithm (crc8_sae_j1850 | toyota) disagrees with the last byte
    counter    the rolling counter did not advance by +1 mod 2^bits (the first frame, and the
               first after a timeout, are accepted as they come)
    range      a used signal's physical value is outside the DBC's [min, max] (cantools does not
               check ranges when decoding)
    fault      one of the profile's fault signals is nonzero

An invalid frame is not returned (``feed`` gives None); it is counted per message and reason in
``counts`` and logged, at most once per ``LOG_EVERY_S`` per message and reason.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Union

import can

from navd.io.can.checksums import crc8_sae_j1850, toyota_checksum
from navd.config import CarConfig, find_message, load_dbc
from navd.errors import DbcError
from navd.estimator.inputs import DEFAULT_FIX_STD_M, GnssFix, SteerAngle, WheelSpeeds

log = logging.getLogger(__name__)

#: seconds between two log lines about the same message and reason
LOG_EVERY_S = 10.0

REASONS = ("length", "checksum", "counter", "range", "fault")

#: bit of each input kind in ``inputs_valid`` (also NAVD_STATUS.INPUTS_VALID; bit 2 is GNSS,
#: which the GNSS layer sets)
INPUT_BITS = {"steering": 0, "wheel_speeds": 1, "gnss_can": 3}

_SPEED_UNITS = {"km/h": 1.0 / 3.6, "mph": 0.44704, "m/s": 1.0}


def _crc8_frame(frame_id: int, data: bytes) -> int:
    # the reference car's CRC: id (2 bytes, big-endian) + payload without the CRC byte
    return crc8_sae_j1850(frame_id.to_bytes(2, "big") + data[:-1])


_CHECKSUMS: dict[str, Optional[Callable[[int, bytes], int]]] = {
    "none": None,
    "crc8_sae_j1850": _crc8_frame,
    "toyota": toyota_checksum,
}


@dataclass(frozen=True, slots=True)
class _Field:
    """One signal compiled to ``((int.from_bytes(data, order) >> shift) & mask)`` and scaling."""

    name: str
    little: bool
    shift: int
    mask: int
    sign_bit: int  # 0 for unsigned
    scale: float
    offset: float
    minimum: Optional[float]
    maximum: Optional[float]
    #: the DBC range as raw integers, so that 0.1 * -7 = -0.7000000000000001 is not "< -0.7"
    raw_lo: float
    raw_hi: float

    def raw(self, le: int, be: int) -> int:
        r = ((le if self.little else be) >> self.shift) & self.mask
        if self.sign_bit and r & self.sign_bit:
            r -= self.mask + 1
        return r


def _compile(sig: Any, length: int, message: str) -> _Field:
    if sig.is_float or sig.multiplexer_ids:
        raise DbcError(f"signal {sig.name} of {message}: float or multiplexed signals are not supported")
    if sig.byte_order == "little_endian":
        little, shift = True, sig.start
    else:
        # cantools numbers a big-endian signal's start as its most significant bit, bit 7 of
        # byte 0 first; in the integer int.from_bytes(data, "big") that bit is at index
        # (length-1-byte)*8 + bit, and the signal's lsb `length-1` below it
        msb = (length - 1 - sig.start // 8) * 8 + sig.start % 8
        little, shift = False, msb - (sig.length - 1)
    lo, hi = -math.inf, math.inf
    scale = float(sig.scale)
    if sig.minimum is not None:
        lo = (float(sig.minimum) - sig.offset) / scale
    if sig.maximum is not None:
        hi = (float(sig.maximum) - sig.offset) / scale
    if scale < 0:
        lo, hi = hi, lo
    # rounding to 1e-6 raw steps absorbs the float error of min/max written in decimal
    lo = math.ceil(round(lo, 6)) if math.isfinite(lo) else lo
    hi = math.floor(round(hi, 6)) if math.isfinite(hi) else hi
    return _Field(
        raw_lo=lo,
        raw_hi=hi,
        name=sig.name,
        little=little,
        shift=shift,
        mask=(1 << sig.length) - 1,
        sign_bit=(1 << (sig.length - 1)) if sig.is_signed else 0,
        scale=float(sig.scale),
        offset=float(sig.offset),
        minimum=None if sig.minimum is None else float(sig.minimum),
        maximum=None if sig.maximum is None else float(sig.maximum),
    )


@dataclass(slots=True)
class _Handler:
    kind: str  # steering | wheel_speeds | gnss_can
    name: str  # DBC message name
    frame_id: int
    extended: bool
    length: int
    checksum: Optional[Callable[[int, bytes], int]]
    counter: Optional[_Field]
    values: tuple[_Field, ...]  # used signals, range-checked, in the order the builder wants
    faults: tuple[_Field, ...]
    timeout: float
    build: Callable[[float, list[float]], Any]
    last_counter: Optional[int] = None
    last_valid_t: Optional[float] = None
    last_ok: bool = False
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(("ok",) + REASONS, 0))
    last_log: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class DecoderStatus:
    """Compact state of the CAN inputs at time ``t`` (s)."""

    t: float
    valid: dict[str, bool]  # input kind -> last frame valid and not timed out
    inputs_valid: int  # bits as INPUT_BITS
    rejected: int  # invalid wanted frames since start
    ignored: int  # frames of ids navd does not read


class CarDecoder:
    """Decode and validate the car's CAN inputs described by a :class:`CarConfig`.

    ``feed(msg)`` returns a ``SteerAngle`` (road-wheel angle, rad, left positive),
    ``WheelSpeeds`` (m/s) or ``GnssFix`` for a valid wanted frame, stamped with the frame's
    receive time ``msg.timestamp`` (s); None for anything else.
    """

    def __init__(self, car: CarConfig, *, default_std_m: float = DEFAULT_FIX_STD_M):
        # default_std_m: a CAN fix's 1-sigma (m) where the car gives no accuracy, or 0 for one
        # (receivers send 0 for "unknown"), as the NMEA parsers fill in gnss.default_std_m
        self.car = car
        self.db = load_dbc(car.dbc)
        self.ignored = 0
        self._handlers: dict[int, _Handler] = {}
        self._add("steering", car.steering, self._steering_builder(car))
        self._add("wheel_speeds", car.wheel_speeds, self._wheels_builder(car))
        if car.gnss_can is not None:
            self._add("gnss_can", car.gnss_can, self._gnss_builder(car, default_std_m))

    # -- construction -----------------------------------------------------------------------

    def _add(self, kind: str, cfg: Any, builder: tuple[tuple[str, ...], Callable]) -> None:
        try:
            msg = find_message(self.db, cfg.message)
        except KeyError:
            raise DbcError(f"{self.car.dbc}: no message {cfg.message!r} (car.{kind}.message)") from None
        names, build = builder

        def compile_(name: str) -> _Field:
            try:
                return _compile(msg.get_signal_by_name(name), msg.length, msg.name)
            except KeyError:
                raise DbcError(f"{self.car.dbc}: message {msg.name} has no signal {name!r}") from None

        counter_name = getattr(cfg, "counter", None)
        checksum_alg = getattr(cfg, "checksum_algorithm", "none")
        if msg.frame_id in self._handlers:
            raise DbcError(f"{self.car.dbc}: {msg.name} is used for two inputs")
        self._handlers[msg.frame_id] = _Handler(
            kind=kind,
            name=msg.name,
            frame_id=msg.frame_id,
            extended=bool(msg.is_extended_frame),
            length=msg.length,
            checksum=_CHECKSUMS[checksum_alg],
            counter=compile_(counter_name) if counter_name else None,
            values=tuple(compile_(n) for n in names),
            faults=tuple(compile_(n) for n in getattr(cfg, "fault_signals", ())),
            timeout=cfg.timeout_s,
            build=build,
        )

    @staticmethod
    def _steering_builder(car: CarConfig) -> tuple[tuple[str, ...], Callable]:
        s = car.steering
        k = (math.pi / 180.0 if s.unit == "deg" else 1.0) * s.sign / s.ratio
        offset = s.offset

        def build(t: float, v: list[float]) -> SteerAngle:
            return SteerAngle(t, k * (sum(v) - offset))

        return s.signals_used, build

    @staticmethod
    def _wheels_builder(car: CarConfig) -> tuple[tuple[str, ...], Callable]:
        w = car.wheel_speeds
        k = _SPEED_UNITS[w.unit]
        wheels = [wh for wh in ("fl", "fr", "rl", "rr") if wh in w.signals]
        names = tuple(w.signals[wh] for wh in wheels)
        nan = math.nan

        def build(t: float, v: list[float]) -> WheelSpeeds:
            d = dict(zip(wheels, v))
            return WheelSpeeds(t, d["fl"] * k, d["fr"] * k, d.get("rl", nan) * k, d.get("rr", nan) * k)

        def build4(t: float, v: list[float]) -> WheelSpeeds:  # all four, in order: no dict
            fl, fr, rl, rr = v
            return WheelSpeeds(t, fl * k, fr * k, rl * k, rr * k)

        return names, build4 if len(wheels) == 4 else build

    @staticmethod
    def _gnss_builder(car: CarConfig, default_std_m: float) -> tuple[tuple[str, ...], Callable]:
        g = car.gnss_can
        assert g is not None

        def build(t: float, v: list[float]) -> GnssFix:
            acc = v[2] if len(v) > 2 and v[2] > 0 else default_std_m
            return GnssFix(t, v[0], v[1], std_east=acc, std_north=acc, mode=2, source="can")

        return g.signals_used, build

    # -- the API ----------------------------------------------------------------------------

    @property
    def can_filters(self) -> list[dict[str, Union[int, bool]]]:
        """python-can receive filters for exactly the ids navd reads (kernel-side on SocketCAN)."""
        return [
            {"can_id": h.frame_id, "can_mask": 0x1FFFFFFF if h.extended else 0x7FF, "extended": h.extended}
            for h in self._handlers.values()
        ]

    @property
    def wanted_ids(self) -> frozenset[int]:
        """The arbitration ids ``feed`` decodes; a frame of any other id is only counted in
        ``ignored`` (a caller may count it there itself and skip ``feed``)."""
        return frozenset(self._handlers)

    @property
    def frame_ids(self) -> dict[str, int]:
        """Input kind -> frame id."""
        return {h.kind: h.frame_id for h in self._handlers.values()}

    @property
    def counts(self) -> dict[str, dict[str, int]]:
        """DBC message name -> {'ok', 'length', 'checksum', 'counter', 'range', 'fault'} counts."""
        return {h.name: dict(h.counts) for h in self._handlers.values()}

    @property
    def rejected(self) -> int:
        return sum(n for h in self._handlers.values() for r, n in h.counts.items() if r != "ok")

    def feed(self, msg: can.Message) -> SteerAngle | WheelSpeeds | GnssFix | None:
        """Validate and decode one frame; None if it is unknown (counted in ``ignored``) or
        invalid (counted in ``counts``)."""
        if msg.is_remote_frame or msg.is_error_frame:
            self.ignored += 1
            return None
        return self.feed_data(msg.timestamp, msg.arbitration_id, msg.is_extended_id, bytes(msg.data))

    def feed_data(self, t: float, can_id: int, extended: bool, data: bytes) -> SteerAngle | WheelSpeeds | GnssFix | None:
        """``feed`` for a data frame given by its fields (receive time s, id, 29-bit flag,
        payload): the replay's rows, which need no ``can.Message`` built for them."""
        h = self._handlers.get(can_id)
        if h is None or extended != h.extended:
            self.ignored += 1
            return None
        if len(data) != h.length:
            return self._reject(h, "length", t, f"{len(data)} bytes, DBC says {h.length}")
        if h.checksum is not None:
            expected = h.checksum(h.frame_id, data)
            if expected != data[-1]:
                return self._reject(h, "checksum", t, f"0x{data[-1]:02X}, expected 0x{expected:02X}")
        le = int.from_bytes(data, "little")
        be = int.from_bytes(data, "big")
        if h.counter is not None:
            c = h.counter.raw(le, be)
            last = h.last_counter
            fresh = last is None or h.last_valid_t is None or t - h.last_valid_t > h.timeout
            h.last_counter = c  # resynchronise: one lost frame costs one rejection, not all
            if not fresh and c != (last + 1) & h.counter.mask:
                return self._reject(h, "counter", t, f"{c} after {last}")
        values = []
        for f in h.values:
            r = f.raw(le, be)
            if r < f.raw_lo or r > f.raw_hi:
                v = r * f.scale + f.offset
                return self._reject(h, "range", t, f"{f.name} = {v:g} outside [{f.minimum}, {f.maximum}]")
            values.append(r * f.scale + f.offset)
        for f in h.faults:
            if f.raw(le, be):
                return self._reject(h, "fault", t, f"{f.name} set")
        h.counts["ok"] += 1
        h.last_valid_t = t
        h.last_ok = True
        return h.build(t, values)

    def _reject(self, h: _Handler, reason: str, t: float, detail: str) -> None:
        h.counts[reason] += 1
        if reason in ("length", "checksum") and h.counter is not None and h.last_counter is not None:
            # a corrupted frame still took its slot: expect the counter after it, so one bad
            # frame is not counted twice (checksum, then counter on the next frame)
            h.last_counter = (h.last_counter + 1) & h.counter.mask
        h.last_ok = False
        last = h.last_log.get(reason)
        if last is None or t - last >= LOG_EVERY_S or t < last:
            h.last_log[reason] = t
            log.warning("%s (0x%X) rejected: %s: %s (%d so far)", h.name, h.frame_id, reason,
                        detail, h.counts[reason])
        return None

    def check_timeouts(self, now: float) -> dict[str, bool]:
        """DBC message name -> True when no valid frame arrived within its timeout before
        ``now`` (s, the clock of ``msg.timestamp``); True before the first valid frame."""
        return {
            h.name: h.last_valid_t is None or now - h.last_valid_t > h.timeout
            for h in self._handlers.values()
        }

    def status(self, now: float) -> DecoderStatus:
        timed_out = self.check_timeouts(now)
        valid = {h.kind: h.last_ok and not timed_out[h.name] for h in self._handlers.values()}
        bits = 0
        for kind, ok in valid.items():
            if ok:
                bits |= 1 << INPUT_BITS[kind]
        return DecoderStatus(now, valid, bits, self.rejected, self.ignored)
