"""navd's own CAN output (``dbc/navd.dbc``): encoder, receiver-side decoder, output schedule.

Every navd frame is 8 bytes, little-endian (Intel) signals, and ends with:

    COUNTER  bits 52..55   4-bit rolling counter, +1 mod 16 per frame of that message
    CRC      byte 7        CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected)
                           over the frame id (2 bytes big-endian; 4 bytes for 29-bit ids)
                           followed by bytes 0..6 of the payload

NAVD_POS_LAT and NAVD_POS_LON are always sent together and carry the same counter value, so a
receiver pairs them by counter. Values outside a signal's range are clipped to it (never an
exception); NaN is sent as 0 (or the nearest end of the range). Either sets NAVD_STATUS.CLIPPED
in the next status frame. The counts of NAVD_STATUS are sent modulo 2^bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import can
import numpy as np

from navd.io.can.canpack import compiled_pack_frames
from navd.io.can.checksums import _table as _crc_table
from navd.io.can.checksums import crc8_sae_j1850
from navd.config import OUTPUT_MESSAGES, OutputConfig, load_dbc
from navd.errors import ChecksumError, DbcError

ALERTS = ("SKID", "SLIP_FRONT", "SLIP_REAR", "TRACTION_RISK_FRONT", "TRACTION_RISK_REAR",
          "GNSS_LOST", "ESTIMATE_DEGRADED")

#: state messages: DBC signal -> key of the estimate mapping given to encode_state
STATE_SIGNALS: dict[str, dict[str, str]] = {
    "NAVD_POS_LOCAL": {"X": "x", "Y": "y"},
    "NAVD_POS_LAT": {"LAT": "lat"},
    "NAVD_POS_LON": {"LON": "lon"},
    "NAVD_MOTION": {"HEADING": "heading", "COURSE": "course", "SPEED": "speed", "YAW_RATE": "yaw_rate"},
    "NAVD_TYRE_PARAMS": {"R": "R", "R_REL": "R_rel", "C_AF": "C_af", "C_AR": "C_ar"},
    "NAVD_TYRE_FORCES": {"ALPHA_F": "alpha_f", "ALPHA_R": "alpha_r", "F_YF": "F_yf", "F_YR": "F_yr"},
    "NAVD_UNCERTAINTY": {"STD_X": "std_x", "STD_Y": "std_y", "STD_HEADING": "std_heading"},
}
#: angles sent wrapped to (-pi, pi]
_ANGLES = {"heading", "course"}

STATUS_SIGNALS = {
    "HEALTH": "health",  # 0 ok, 1 degraded, 2 fault
    "GNSS_STATE": "gnss_state",  # 0 none, 1 lost, 2 ok, 3 dead reckoning
    "INPUTS_VALID": "inputs_valid",  # bit 0 steering, 1 wheel speeds, 2 GNSS, 3 GNSS on CAN
    "REJECTED_FRAMES": "rejected_frames",
    "GATE_REJECTIONS": "gate_rejections",
    "RESETS": "resets",
    "UPTIME": "uptime",  # s
}
#: status signals sent modulo 2^bits rather than clipped (receivers take differences)
_MODULAR = {"REJECTED_FRAMES", "GATE_REJECTIONS", "RESETS", "UPTIME"}


def frame_crc(frame_id: int, data: bytes, extended: bool = False) -> int:
    """navd's CRC: CRC-8/SAE-J1850 over id (2 bytes BE, 4 if extended) + data[0:7]."""
    return crc8_sae_j1850(frame_id.to_bytes(4 if extended else 2, "big") + bytes(data[:7]))


def _wrap(a: float) -> float:
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def _state_values(est: Mapping[str, float], keys: tuple[str, ...], angles: tuple[int, ...]) -> list[float]:
    """The estimate's values of ``keys`` as floats (a missing one NaN), the ``angles``-th of
    them wrapped to (-pi, pi] where finite."""
    get = est.get
    nan = math.nan
    vals = [float(get(k, nan)) for k in keys]
    for i in angles:
        if math.isfinite(vals[i]):
            vals[i] = _wrap(vals[i])
    return vals


#: CRC-8/SAE-J1850 lookup table (poly 0x1D)
_CRC = _crc_table(0x1D)


@dataclass(frozen=True, slots=True)
class _Sig:
    """One integer signal compiled for packing: ``raw = round((v - offset) / scale)`` (what
    cantools' conversions compute, exactly: see ``_compile_sig``), two's complement in
    ``mask``, shifted to ``shift`` in the little-endian (``little``) or big-endian integer of
    the payload."""

    name: str
    little: bool
    shift: int
    mask: int
    scale: float
    offset: float
    lo: float
    hi: float


def _compile_sig(sig: Any, length: int) -> Optional[_Sig]:
    """None for what the fast path does not do (float or multiplexed signals): cantools then."""
    if sig.is_float or sig.multiplexer_ids or sig.is_multiplexer:
        return None
    if sig.byte_order == "little_endian":
        little, shift = True, sig.start
    else:
        # as navd.io.can.decoder._compile: cantools' big-endian start is the msb, numbered from
        # bit 7 of byte 0; in int.from_bytes(data, "big") it is bit (length-1-byte)*8 + bit
        msb = (length - 1 - sig.start // 8) * 8 + sig.start % 8
        little, shift = False, msb - (sig.length - 1)
    # cantools: LinearConversion rounds (v - offset) / scale; LinearIntegerConversion divides
    # exactly when divmod leaves no remainder, which is the same float (the division is
    # correctly rounded and the exact quotient is representable); IdentityConversion rounds v
    lo = -math.inf if sig.minimum is None else float(sig.minimum)
    hi = math.inf if sig.maximum is None else float(sig.maximum)
    return _Sig(sig.name, little, shift, (1 << sig.length) - 1, sig.scale, sig.offset, lo, hi)


def _make_packer(sigs: tuple[_Sig, ...], counter: Optional[_Sig], crc_init: int) -> Callable:
    """Python source for one message, compiled once: ``pack(vals, counter, clip) -> bytes``.

    Per signal, in ``sigs`` order: clip to [lo, hi] (NaN to the value nearest 0, calling
    ``clip(name)`` for either), ``raw = round((v - offset) / scale) & mask`` shifted into
    place; then the counter, and the CRC of bytes 0..6 (continuing ``crc_init``, the register
    after the id bytes) into byte 7. Unrolled, with the constants bound as globals of the
    function: a loop over ``_Sig`` objects cost ~2 us per frame in attribute lookups alone."""
    ns: dict[str, Any] = {"T": _CRC}
    src = ["def pack(vals, counter, clip):"]
    if sigs:
        src.append(f"    {', '.join(f'v{i}' for i in range(len(sigs)))}, = vals")
    le_terms, be_terms = [], []
    for i, s in enumerate(sigs):
        ns[f"lo{i}"], ns[f"hi{i}"] = s.lo, s.hi
        ns[f"nan{i}"] = min(max(0.0, s.lo), s.hi)
        ns[f"off{i}"], ns[f"sc{i}"] = s.offset, s.scale
        src += [f"    if not (lo{i} <= v{i} <= hi{i}):",  # NaN fails both comparisons
                f"        v{i} = nan{i} if v{i} != v{i} else (lo{i} if v{i} < lo{i} else hi{i})",
                f"        clip({s.name!r})"]
        term = f"((round((v{i} - off{i}) / sc{i}) & {s.mask}) << {s.shift})"
        (le_terms if s.little else be_terms).append(term)
    if counter is not None:
        term = f"((counter & {counter.mask}) << {counter.shift})"
        (le_terms if counter.little else be_terms).append(term)
    src.append(f"    le = {' | '.join(le_terms) or '0'}")
    if be_terms:
        src.append(f"    le |= int.from_bytes(({' | '.join(be_terms)}).to_bytes(8, 'big'), 'little')")
    # byte 7 is the CRC's whatever a signal put there (as the cantools path overwrites it)
    src.append("    le &= 0xFFFFFFFFFFFFFF")
    src.append(f"    c = {crc_init}")
    for k in range(7):
        src.append(f"    c = T[c ^ ((le >> {8 * k}) & 0xFF)]")
    src.append("    return (le | ((c ^ 0xFF) << 56)).to_bytes(8, 'little')")
    exec(compile("\n".join(src), "<navd.io.can.encoder packer>", "exec"), ns)  # noqa: S102 - our own source
    return ns["pack"]


@dataclass
class _Out:
    name: str
    frame_id: int
    msg: Any  # cantools Message
    ranges: dict[str, tuple[float, float]]
    counter: int = 0
    #: the value signals (all but COUNTER and CRC), in DBC order; None: cantools encodes
    sigs: Optional[tuple[_Sig, ...]] = None
    counter_sig: Optional[_Sig] = None
    #: CRC register after the id bytes (they are the same in every frame of the message)
    crc_init: int = 0xFF
    #: ``_make_packer``'s function, and the callback that records a clipped signal
    packer: Optional[Callable] = None
    clip: Optional[Callable] = None


@dataclass
class _StateBatch:
    """The state frames packed by ``navd.io.can.canpack.pack_frames`` (its tables, in the state
    plan's order of messages and signals)."""

    keys: tuple[str, ...]  # each signal's key of the estimate
    angles: tuple[int, ...]  # the signals sent wrapped to (-pi, pi]
    names: tuple[tuple[str, str], ...]  # each signal's (message, signal), for the clip record
    vals: np.ndarray
    sigf: np.ndarray
    sigi: np.ndarray
    msgi: np.ndarray
    crc: np.ndarray
    counters: np.ndarray
    out: np.ndarray
    outs: tuple[_Out, ...]
    pack: Callable


class NavdEncoder:
    """Encode navd's outputs into python-can messages on the configured ids.

    ``clipped`` holds the (message, signal) pairs clipped since the last status frame.
    ``pack_frames``: the compiled ``canpack.pack_frames`` the state frames go through
    (``"auto"``: ``compiled_pack_frames()``), or None for the generated packers.
    """

    def __init__(self, output: OutputConfig, dbc_path: Optional[Path] = None, *,
                 pack_frames: Callable | None | str = "auto"):
        self.output = output
        path = Path(dbc_path) if dbc_path is not None else output.dbc_path
        self.db = load_dbc(path)
        self.extended = output.extended
        self._out: dict[str, _Out] = {}
        for name, fid in output.frame_ids.items():
            try:
                msg = self.db.get_message_by_name(name)
            except KeyError:
                raise DbcError(f"{path}: no message {name}") from None
            if msg.length != 8 or {"COUNTER", "CRC"} - {s.name for s in msg.signals}:
                raise DbcError(f"{path}: {name} must be 8 bytes with COUNTER and CRC")
            ranges = {s.name: (float(s.minimum), float(s.maximum)) for s in msg.signals}
            o = _Out(name, fid, msg, ranges)
            compiled = {s.name: _compile_sig(s, msg.length) for s in msg.signals}
            if all(c is not None for c in compiled.values()) and not msg.is_container:
                o.sigs = tuple(c for n, c in compiled.items() if n not in ("COUNTER", "CRC"))
                o.counter_sig = compiled["COUNTER"]
            crc = 0xFF
            for b in fid.to_bytes(4 if self.extended else 2, "big"):
                crc = _CRC[crc ^ b]
            o.crc_init = crc
            if o.sigs is not None:
                o.packer = _make_packer(o.sigs, o.counter_sig, crc)
                o.clip = self._clip_recorder(name)
            self._out[name] = o
        self.clipped: set[tuple[str, str]] = set()
        self._clipped_total = 0
        # per state message: (out, estimate keys, signal names, indexes of the angles), in the
        # compiled signal order
        self._state_plan: list[tuple[_Out, tuple[str, ...], tuple[str, ...], tuple[int, ...]]] = []
        for name, sig_keys in STATE_SIGNALS.items():
            if name not in self._out:
                continue
            o = self._out[name]
            if o.sigs is not None and {c.name for c in o.sigs} != set(sig_keys):
                o.sigs = None  # a DBC with other signals: cantools says what is wrong
            order = tuple(c.name for c in o.sigs) if o.sigs is not None else tuple(sig_keys)
            keys = tuple(sig_keys[n] for n in order)
            self._state_plan.append((o, keys, order, tuple(i for i, k in enumerate(keys) if k in _ANGLES)))
        if isinstance(pack_frames, str):  # "auto"
            pack_frames = compiled_pack_frames()
        self._batch = self._state_batch(pack_frames) if pack_frames is not None else None

    def _state_batch(self, pack_frames: Callable) -> Optional[_StateBatch]:
        """The tables of ``navd.io.can.canpack`` for the state frames, when every state message
        is of little-endian integer signals; else None (the generated packers do it)."""
        if not self._state_plan:
            return None
        plan = self._state_plan
        if any(o.sigs is None or not all(c.little for c in o.sigs) or not o.counter_sig.little for o, *_ in plan):
            return None
        sigs = [c for o, *_ in plan for c in o.sigs]  # type: ignore[union-attr]
        if len(sigs) > 62:  # the clip mask is an int64
            return None
        msgi, first = [], 0
        for o, *_ in plan:
            msgi.append((first, len(o.sigs), o.counter_sig.shift, o.counter_sig.mask, o.crc_init))
            first += len(o.sigs)
        # the angles' indexes among all the state signals, and each message's estimate keys
        angles = tuple(i for i, k in enumerate(k for _, keys, _, _ in plan for k in keys) if k in _ANGLES)
        return _StateBatch(
            keys=tuple(k for _, keys, _, _ in plan for k in keys),
            angles=angles,
            names=tuple((o.name, c.name) for o, *_ in plan for c in o.sigs),
            vals=np.zeros(len(sigs)),
            sigf=np.array([(c.scale, c.offset, c.lo, c.hi, min(max(0.0, c.lo), c.hi)) for c in sigs],
                          dtype=np.float64).reshape(len(sigs), 5),
            sigi=np.array([(c.shift, c.mask) for c in sigs], dtype=np.int64).reshape(len(sigs), 2),
            msgi=np.array(msgi, dtype=np.int64).reshape(len(plan), 5),
            crc=np.array(_CRC, dtype=np.int64),
            counters=np.zeros(len(plan), dtype=np.int64),
            out=np.zeros(8 * len(plan), dtype=np.uint8),
            outs=tuple(o for o, *_ in plan),
            pack=pack_frames,
        )

    @property
    def frame_ids(self) -> dict[str, int]:
        return {o.name: o.frame_id for o in self._out.values()}

    @property
    def clipped_total(self) -> int:
        """Values clipped (or NaN) since start."""
        return self._clipped_total

    def _frame(self, name: str, values: dict[str, float], t: Optional[float]) -> can.Message:
        o = self._out[name]
        if o.sigs is not None:
            return self._pack(o, [values[s.name] for s in o.sigs], t)
        for sig, v in values.items():
            lo, hi = o.ranges[sig]
            if v != v:  # NaN
                c = min(max(0.0, lo), hi)
            else:
                c = min(max(v, lo), hi)
            if c != v:
                values[sig] = c
                self.clipped.add((name, sig))
                self._clipped_total += 1
        values["COUNTER"] = o.counter
        values["CRC"] = 0
        o.counter = (o.counter + 1) & 0xF
        data = bytearray(o.msg.encode(values, scaling=True, strict=False))
        data[7] = frame_crc(o.frame_id, data, self.extended)
        return can.Message(
            timestamp=0.0 if t is None else t,
            arbitration_id=o.frame_id,
            is_extended_id=self.extended,
            data=bytes(data),
        )

    def _pack(self, o: _Out, vals: list[float], t: Optional[float]) -> can.Message:
        """The compiled encoder: ``vals`` in ``o.sigs`` order, physical units. Gives the bytes
        cantools gives (tests/test_canio_encoder_fast.py checks it) in a fraction of its time."""
        data = o.packer(vals, o.counter, o.clip)  # type: ignore[misc]
        o.counter = (o.counter + 1) & 0xF
        # positional, as in _encode_state_batch (timestamp, id, extended, remote, error,
        # channel, dlc, data)
        return can.Message(0.0 if t is None else t, o.frame_id, self.extended, False, False, None, 8, data)

    def _clip_recorder(self, name: str) -> Callable[[str], None]:
        def clip(sig: str) -> None:
            self.clipped.add((name, sig))
            self._clipped_total += 1

        return clip

    def encode_state(self, est: Mapping[str, float]) -> list[can.Message]:
        """The 7 state frames (positions, motion, tyres, uncertainty) for one estimate.

        ``est`` keys (SI units, radians, ENU angles counter-clockwise from east): t, x, y, lat,
        lon (deg), heading, course, speed, yaw_rate, R, R_rel, C_af, C_ar, F_yf, F_yr,
        alpha_f, alpha_r, std_x, std_y, std_heading. A missing key is sent as NaN is.
        """
        t = est.get("t")
        if self._batch is not None:
            return self._encode_state_batch(self._batch, est, t)
        out = []
        for o, keys, sigs, angles in self._state_plan:
            vals = _state_values(est, keys, angles)
            if o.sigs is not None:
                out.append(self._pack(o, vals, t))
            else:
                out.append(self._frame(o.name, dict(zip(sigs, vals)), t))
        return out

    def _encode_state_batch(self, b: _StateBatch, est: Mapping[str, float], t: Optional[float]) -> list[can.Message]:
        """``encode_state`` by one call of the compiled ``pack_frames``: the same frames."""
        b.vals[:] = _state_values(est, b.keys, b.angles)
        # the state messages' counters are b.counters on this path (their _Out.counter stays 0)
        clipped = b.pack(b.vals, b.sigf, b.sigi, b.msgi, b.crc, b.counters, b.out)
        if clipped:
            for i, pair in enumerate(b.names):
                if clipped >> i & 1:
                    self.clipped.add(pair)
                    self._clipped_total += 1
        data = bytearray(b.out)  # its slices are bytearrays: Message keeps them as they are
        ts = 0.0 if t is None else t
        ext = self.extended
        msg = can.Message
        # positional: (timestamp, arbitration_id, is_extended_id, is_remote_frame,
        # is_error_frame, channel, dlc, data); python-can's keywords cost 1 us of a frame's 1.6
        return [msg(ts, o.frame_id, ext, False, False, None, 8, data[8 * m:8 * m + 8])
                for m, o in enumerate(b.outs)]

    def encode_alerts(self, alerts: Mapping[str, tuple[bool, int]], t: Optional[float] = None) -> list[can.Message]:
        """NAVD_ALERTS from {alert name: (active, level 0..3)}; absent alerts are sent inactive."""
        values: dict[str, float] = {}
        for name in alerts:
            if name not in ALERTS:
                raise KeyError(f"unknown alert {name!r}; navd.dbc has {', '.join(ALERTS)}")
        for name in ALERTS:
            active, level = alerts.get(name, (False, 0))
            values[name] = 1.0 if active else 0.0
            values[f"{name}_LEVEL"] = float(level)
        return [self._frame("NAVD_ALERTS", values, t)]

    def encode_status(self, status: Mapping[str, Any], t: Optional[float] = None) -> list[can.Message]:
        """NAVD_STATUS from a mapping with health, gnss_state, inputs_valid (bits),
        rejected_frames, gate_rejections, resets, uptime (s); CLIPPED is set by the encoder
        when values were clipped since the previous status frame."""
        o = self._out["NAVD_STATUS"]
        values: dict[str, float] = {}
        for sig, key in STATUS_SIGNALS.items():
            v = status.get(key, 0)
            if sig in _MODULAR:
                top = int(o.ranges[sig][1]) + 1
                v = int(v) % top
            values[sig] = float(v)
        # the value of CLIPPED describes the frames before this one: take it, then clear
        values["CLIPPED"] = 1.0 if self.clipped else 0.0
        self.clipped.clear()
        return [self._frame("NAVD_STATUS", values, t)]


@dataclass(frozen=True)
class NavdFrame:
    """One decoded navd frame: message name, physical values, counter, and whether the
    counter followed the previous frame of that message (True for the first)."""

    name: str
    t: float
    values: dict[str, float]
    counter: int
    counter_ok: bool


class NavdDecoder:
    """Receiver side of navd's output: checks CRC (ChecksumError) and the counter, decodes."""

    def __init__(self, output: Optional[OutputConfig] = None, dbc_path: Optional[Path] = None):
        output = output or OutputConfig()
        self.db = load_dbc(Path(dbc_path) if dbc_path is not None else output.dbc_path)
        self.extended = output.extended
        self._by_id = {fid: self.db.get_message_by_name(n) for n, fid in output.frame_ids.items()}
        self._names = {fid: n for n, fid in output.frame_ids.items()}
        self._last: dict[int, int] = {}
        self.counter_errors = 0

    def decode(self, msg: can.Message) -> Optional[NavdFrame]:
        m = self._by_id.get(msg.arbitration_id)
        if m is None or msg.is_extended_id != self.extended:
            return None
        data = bytes(msg.data)
        if len(data) != 8:
            raise ChecksumError(f"{self._names[msg.arbitration_id]}: {len(data)} bytes, expected 8")
        crc = frame_crc(msg.arbitration_id, data, self.extended)
        if crc != data[7]:
            raise ChecksumError(
                f"{self._names[msg.arbitration_id]} (0x{msg.arbitration_id:X}): CRC 0x{data[7]:02X}, "
                f"expected 0x{crc:02X}"
            )
        values = m.decode(data, decode_choices=False, scaling=True)
        counter = int(values["COUNTER"])
        last = self._last.get(msg.arbitration_id)
        ok = last is None or counter == (last + 1) & 0xF
        if not ok:
            self.counter_errors += 1
        self._last[msg.arbitration_id] = counter
        return NavdFrame(m.name, msg.timestamp, values, counter, ok)


@dataclass
class OutputSchedule:
    """When to send: state at state_hz, alerts at once on a change and at alerts_hz, status at
    status_hz. Times in s on any monotonic clock."""

    output: OutputConfig
    _next: dict[str, float] = field(default_factory=dict)
    _last_alerts: Optional[dict] = None

    def _due(self, kind: str, now: float, hz: float) -> bool:
        nxt = self._next.get(kind)
        if nxt is not None and now < nxt:
            return False
        # schedule from the previous slot, not from now, so the rate does not drift; after a
        # stall longer than a period, restart from now rather than bursting
        period = 1.0 / hz
        self._next[kind] = now + period if nxt is None or now - nxt > period else nxt + period
        return True

    def state_due(self, now: float) -> bool:
        return self.output.enabled and self._due("state", now, self.output.state_hz)

    def alerts_due(self, now: float, alerts: Mapping[str, tuple[bool, int]]) -> bool:
        if not self.output.enabled:
            return False
        snapshot = dict(alerts)
        changed = snapshot != self._last_alerts
        self._last_alerts = snapshot
        if changed:
            self._next["alerts"] = now + 1.0 / self.output.alerts_hz
            return True
        return self._due("alerts", now, self.output.alerts_hz)

    def status_due(self, now: float) -> bool:
        return self.output.enabled and self._due("status", now, self.output.status_hz)

    @property
    def next_alerts(self) -> float:
        """The time of the next periodic alerts frame (-inf before the first)."""
        return self._next.get("alerts", -math.inf)

    def next_due(self) -> float:
        """The earliest time at which anything periodic is due: -inf before every kind has
        gone out once, inf when output is disabled. Before it, the *_due checks of the
        periodic kinds are all False (an alerts change is the caller's to notice)."""
        if not self.output.enabled:
            return math.inf
        nxt = self._next
        if len(nxt) < 3:
            return -math.inf
        return min(nxt.values())


__all__ = ["ALERTS", "OUTPUT_MESSAGES", "NavdDecoder", "NavdEncoder", "NavdFrame", "OutputSchedule",
           "frame_crc"]
