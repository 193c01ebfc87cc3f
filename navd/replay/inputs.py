"""The replay's inputs read from files: CAN logs (candump ``-L`` fast, any other format by
python-can), NMEA files, and the raw ``/can/rx`` frames and ``/gnss/input`` fixes of a navd
MCAP log; ``merge`` puts frames and fixes in arrival order.

Arrival times. A frame arrives at its receive stamp. An NMEA fix is valid at the sentence's
UTC - the car profile's ``gnss_antenna.stamp_latency_s`` and arrives at the sentence's UTC +
``gnss.latency_s``, kept in ``fix.extra["t_arrival"]`` so that a replay of the output log sees
the same arrival; a fix read back from a log arrives at that ``t_arrival``, else at ``t``.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import can
import can.io.canutils

from navd.config import Config
from navd.errors import InputError, LogError
from navd.estimator.inputs import GnssFix
from navd.gnss.nmea import NmeaParser
from navd.io import candump
from navd.io.candump import bus_name
from navd.textsafe import printable

#: GnssFix float fields (NaN is written as null in the log and read back as NaN)
_FIX_FLOATS = ("t", "lat", "lon", "alt", "std_east", "std_north", "speed", "course", "heading",
               "std_speed", "std_course", "std_heading")


def read_can_log(path: str | os.PathLike, skipped: list[tuple[int, str]] | None = None) -> list[can.Message]:
    """Every frame of a python-can log file (any format ``can.LogReader`` knows), in file
    order. Raises LogError naming the file when it cannot be read.

    A candump ``-L`` file (``.log``) is read by ``_read_candump``: its classic data frames
    directly, which gives the same messages as python-can's reader in a fifth of the time (1.0 s
    -> 0.2 s on the 135,468-frame RAV4 log: at 100x real time the whole budget is 0.6 s); any
    other frame line (CAN FD, remote, error frames, direction markers) by python-can's reader,
    one line at a time. A line that is no candump frame is appended to ``skipped`` as (line
    number, text); without ``skipped`` it raises InputError naming the file and the line."""
    try:
        if str(path).lower().endswith(".log"):
            return _read_candump(path, skipped)
        return list(can.LogReader(str(path)))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise LogError(f"{path}: cannot read the CAN log: {printable(exc)}") from exc


#: a candump -L line python-can's reader takes as a frame: (time) bus id#payload, the payload
#: hex bytes, ``#F`` and hex bytes (FD, F the flags), or ``R`` and a length (remote), and an
#: optional direction; python-can's reader itself takes any first and last character as the
#: parentheses and any odd digit count, which would give a wrong time or payload, not an error
_CANDUMP_LINE = re.compile(r"\(([^()\s]+)\)\s+\S+\s+[0-9A-Fa-f]{1,8}#(?:(?:#[0-9A-Fa-f])?(?:[0-9A-Fa-f]{2})*|[Rr]\d*)"
                           r"(?:\s+[RrTt])?\s*")


def _python_can_line(line: str) -> list[can.Message] | None:
    """python-can's reading of one candump line, or None when it is no frame."""
    m = _CANDUMP_LINE.fullmatch(line)
    if m is None:
        return None
    try:
        float(m.group(1))
        return list(can.io.canutils.CanutilsLogReader(io.StringIO(line)))
    except (ValueError, IndexError):
        return None


def _read_candump(path: str | os.PathLike, skipped: list[tuple[int, str]] | None) -> list[can.Message]:
    """candump -L lines ``(t) chan ID#HEX`` -> messages as python-can builds them (is_rx, channel
    a str unless all digits, extended for ids of more than 3 digits); any other line by
    ``_python_can_line``; a line that is no frame skipped into ``skipped`` (see ``read_can_log``)."""
    Message = can.Message
    out: list[can.Message] = []
    append = out.append
    with open(path, encoding="ascii", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) == 3:
                ts, chan, frame = parts
                cid, sep, data = frame.partition("#")
                if (sep and not len(data) % 2 and not (data and data[0] in "#Rr") and ts.startswith("(")
                        and ts.endswith(")")):
                    try:
                        can_id = int(cid, 16)
                        payload = bytearray.fromhex(data)
                        t = float(ts[1:-1])
                    except ValueError:
                        can_id = -1
                    if 0 <= can_id < 0x20000000 and len(cid) <= 8:  # CAN_ERR_FLAG: python-can's own handling
                        append(Message(timestamp=t, arbitration_id=can_id, is_extended_id=len(cid) > 3,
                                       dlc=len(payload), data=payload, channel=bus_name(chan), check=False))
                        continue
            msgs = _python_can_line(line)
            if msgs is None:
                if skipped is None:
                    raise InputError(f"{path}: line {lineno}: not a candump frame: {printable(line.rstrip())}")
                skipped.append((lineno, line.rstrip()))
                continue
            out.extend(msgs)
    return out


#: one received frame as the replay carries it, exactly the row the log's /can/rx batch holds
#: (``navd.log.records.CAN_KEYS``): (receive time s, id, 29-bit, dlc, payload as lowercase
#: hex, bus: str, or int when all digits as python-can gives it, error frame, remote frame)
CanRow = tuple[float, int, bool, int, str, "str | int", bool, bool]

def read_can_rows(path: str | os.PathLike) -> Sequence[CanRow] | None:
    """The frames of a candump ``-L`` file as ``CanRow`` tuples, in file order; None when the
    file holds anything but classic data frames (then ``read_can_log`` is the reader). The
    same frames as python-can's reader gives, without a ``can.Message`` for each (``Pipeline``
    takes the rows). A file of candump's regular layout is parsed in bulk
    (``navd.io.candump.regular_rows``: 0.13 s against 0.22 s line by line for the RAV4 log, best
    of 5) into a read-only ``navd.io.candump.CanRows`` that keeps the rows in columns; any other
    line by line here, into a list. Raises LogError naming the file when it cannot be read."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise LogError(f"{path}: cannot read the CAN log: {exc}") from exc
    rows = candump.regular_rows(raw)  # looked up on the module, so that a test can pick the backend
    return rows if rows is not None else _line_rows(raw)


def _line_rows(raw: bytes) -> list[CanRow] | None:
    """``read_can_rows`` line by line, for any file ``regular_rows`` is not sure of."""
    out: list[CanRow] = []
    append = out.append
    fromhex = bytes.fromhex
    chans: dict[str, str | int] = {}
    try:
        for line in raw.decode("ascii").splitlines():
            if not line:
                continue
            ts, chan, frame = line.split()  # ValueError: a direction marker, a comment...
            cid, _, data = frame.partition("#")
            # validates the payload: an FD ("##"), remote ("R") or odd-length one raises
            fromhex(data)
            if ts[0] != "(" or ts[-1] != ")":
                return None
            ch = chans.get(chan)
            if ch is None:
                ch = chans[chan] = bus_name(chan)
            can_id = int(cid, 16)
            if len(cid) > 3:
                if can_id & 0x20000000:  # CAN_ERR_FLAG: python-can's own handling
                    return None
                append((float(ts[1:-1]), can_id, True, len(data) >> 1, data.lower(), ch, False, False))
            else:
                append((float(ts[1:-1]), can_id, False, len(data) >> 1, data.lower(), ch, False, False))
    except (ValueError, UnicodeDecodeError):
        return None
    return out


def read_nmea(path: str | os.PathLike, config: Config) -> list[tuple[float, GnssFix, str]]:
    """The fixes of an NMEA file as ``(arrival time, fix, raw sentences)``; ``fix.t`` is the
    time of validity (sentence UTC - the car profile's ``gnss_antenna.stamp_latency_s``),
    arrival = sentence UTC + ``gnss.latency_s``, also stored in
    ``fix.extra["t_arrival"]``."""
    stamp = float(config.car.gnss_antenna.stamp_latency_s)
    lat = stamp + float(config.gnss.latency_s)
    parser = NmeaParser(uere_m=config.gnss.uere_m, default_std_m=config.gnss.default_std_m,
                        stamp_latency_s=stamp, source="nmea")
    try:
        with open(path, "rb") as fh:
            fixes = parser.feed_lines(fh, math.nan)
    except OSError as exc:
        raise LogError(f"{path}: cannot read the NMEA file: {exc}") from exc
    out = []
    for fix in fixes:
        t_arr = fix.t + lat
        fix.extra["t_arrival"] = t_arr
        out.append((t_arr, fix, fix.extra.get("raw")))
    return out


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def fix_from_log(d: Mapping[str, Any]) -> GnssFix:
    """A GnssFix back from its ``/gnss/input`` message (null -> NaN). Raises ValueError (or
    TypeError) for a message that is no fix: a field of the wrong type."""
    if not isinstance(d, Mapping):
        raise ValueError(f"not an object but {type(d).__name__}")
    kw = {}
    for k in _FIX_FLOATS:
        v = d.get(k)
        if not (v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))):
            raise ValueError(f"{k}: {printable(v, 40)} is not a number")
        kw[k] = _num(v)
    extra = d.get("extra") or {}
    mode = d.get("mode") or 0
    if not isinstance(extra, Mapping):
        raise ValueError("extra: not an object")
    if not isinstance(mode, int) or not 0 <= mode <= 3:
        raise ValueError(f"mode: {printable(mode, 40)} is not a fix mode (0-3)")
    t_arr = extra.get("t_arrival")  # the sanity check and the pipeline read it
    if not (t_arr is None or (isinstance(t_arr, (int, float)) and not isinstance(t_arr, bool))):
        raise ValueError(f"extra.t_arrival: {printable(t_arr, 40)} is not a number")
    _loggable(extra, "extra")  # the replay's log writes it again
    return GnssFix(**kw, mode=int(mode), source=str(d.get("source") or "gnss"), extra=dict(extra))


def _loggable(v: Any, where: str) -> None:
    """ValueError when ``v`` (JSON read from a log) holds an integer the log cannot write
    again (beyond 64 bits)."""
    if isinstance(v, int):
        if not -(1 << 63) <= v < 1 << 64:
            raise ValueError(f"{where}: {printable(v, 40)} is beyond 64 bits")
    elif isinstance(v, Mapping):
        for k, x in v.items():
            _loggable(x, f"{where}.{printable(k, 40)}")
    elif isinstance(v, list):
        for x in v:
            _loggable(x, where)


def frame_from_log(f: Mapping[str, Any]) -> can.Message:
    """A can.Message back from one ``/can/rx`` frame dict (``iter_can_frames``; a null time is
    NaN). Raises ValueError (or TypeError, KeyError) for a dict that is no frame."""
    return _frame(f["t"], f["id"], f["extended"], f["dlc"], f["data"], f.get("channel"), f.get("error"),
                  f.get("remote"))


def _frame(t: Any, can_id: Any, ext: Any, dlc: Any, data: Any, channel: Any, error: Any, remote: Any) -> can.Message:
    if t is None:
        t = math.nan
    elif not isinstance(t, (int, float)) or isinstance(t, bool):
        raise ValueError(f"t: {printable(t, 40)} is not a number")
    if not isinstance(can_id, int) or not 0 <= can_id < 1 << 29:
        raise ValueError(f"id: {printable(can_id, 40)} is not a CAN id")
    if not isinstance(dlc, int) or not 0 <= dlc <= 64:
        raise ValueError(f"dlc: {printable(dlc, 40)} is not a length")
    if not isinstance(data, str):
        raise ValueError(f"data: {printable(data, 40)} is not hex")
    try:
        payload = bytes.fromhex(data)
    except ValueError:
        raise ValueError(f"data: {printable(data, 40)} is not hex") from None
    if not (channel is None or isinstance(channel, str) or (isinstance(channel, int) and 0 <= channel < 1 << 31)):
        raise ValueError(f"channel: {printable(channel, 40)} is not a bus name")
    return can.Message(timestamp=float(t), arbitration_id=can_id, is_extended_id=bool(ext), dlc=dlc,
                       data=payload, channel=channel, is_error_frame=bool(error), is_remote_frame=bool(remote),
                       check=False)


def _frames_of_rx(msg: Any) -> list[can.Message]:
    """The frames of one ``/can/rx`` message (navd.CanFrameBatch: columns ``CAN_KEYS`` of ``n``
    values each, or one navd.CanFrame). Raises ValueError for a message that is neither."""
    from navd.log.records import CAN_KEYS

    if not isinstance(msg, Mapping):
        raise ValueError(f"not an object but {type(msg).__name__}")
    if "n" not in msg:
        try:
            return [frame_from_log(msg)]
        except KeyError as exc:
            raise ValueError(f"no {printable(exc.args[0], 40)} field") from None
    n = msg["n"]
    if not isinstance(n, int) or n < 0:
        raise ValueError(f"n: {printable(n, 40)} is not a count")
    cols = []
    for k in CAN_KEYS:
        c = msg.get(k)
        if not isinstance(c, list) or len(c) != n:
            raise ValueError(f"column {k!r} " + ("missing" if c is None else "not a list" if not isinstance(c, list)
                                                 else f"of {len(c)} values, n is {n}"))
        cols.append(c)
    return [_frame(*row) for row in zip(*cols)]


def _log_time(ns: int) -> str:
    """An MCAP log time (ns since the UTC epoch) as UTC and ns, for an error message."""
    import datetime as dt

    try:
        utc = dt.datetime.fromtimestamp(ns / 1e9, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    except (OverflowError, OSError, ValueError):
        return f"{ns} ns"
    return f"{utc} ({ns} ns)"


def read_mcap_inputs(path: str | os.PathLike, *, sort: bool = True
                     ) -> tuple[list[can.Message], list[tuple[float, GnssFix, str | None]]]:
    """The raw inputs of a navd log: /can/rx frames sorted by receive time (stable), and the
    /gnss/input fixes not from CAN as (arrival, fix, raw), sorted by arrival (``sort`` False:
    both in log order, as the replay screens their times, ``screen_inputs``). A message that
    is not what navd writes (not JSON, a batch with a column missing or of another length, a
    payload that is not hex, a fix field of the wrong type) raises InputError naming the
    topic and its log time."""
    from mcap.records import Message

    from navd.log.reader import RecordScan, scan_records

    frames: list[can.Message] = []
    fixes: list[tuple[float, GnssFix, str | None]] = []
    scan = RecordScan()
    for rec in scan_records(path, scan):
        if not isinstance(rec, Message):
            continue
        ch = scan.channels.get(rec.channel_id)
        if ch is None:
            raise LogError(f"{path}: message on unknown channel {rec.channel_id}")
        topic = ch.topic
        if topic != "/can/rx" and topic != "/gnss/input":
            continue
        try:
            if ch.message_encoding != "json":
                raise ValueError(f"encoding {printable(ch.message_encoding, 40)}, not json")
            msg = json.loads(rec.data)
            if topic == "/can/rx":
                frames.extend(_frames_of_rx(msg))
                continue
            fix = fix_from_log(msg)
            raw = msg.get("raw")
            if not (raw is None or isinstance(raw, str)):
                raise ValueError(f"raw: {printable(raw, 40)} is not text")
        except (ValueError, TypeError, OverflowError, RecursionError) as exc:
            raise InputError(f"{path}: {topic} at log time {_log_time(rec.log_time)}: {printable(str(exc))}"
                             ) from None
        if fix.source.startswith("can:"):
            continue
        t_arr = fix.extra.get("t_arrival")
        t_arr = float(t_arr) if isinstance(t_arr, (int, float)) and math.isfinite(t_arr) else fix.t
        fixes.append((t_arr, fix, raw))
    if sort:
        frames.sort(key=lambda m: m.timestamp)
        fixes.sort(key=lambda e: e[0])
    return frames, fixes


def merge(frames: Sequence[can.Message] | Sequence[CanRow],
          fixes: list[tuple[float, GnssFix, Any]]) -> Iterator[tuple[bool, Any]]:
    """Events in arrival order: ``(True, frame)`` for a frame (a ``can.Message`` or a
    ``CanRow``), ``(False, (t, fix, raw))`` for a fix; a frame goes before a fix arriving at
    the same time."""
    times = _frame_times(frames)
    i = 0
    n = len(frames)
    for ev in fixes:
        t = ev[0]
        while i < n and times[i] <= t:
            yield True, frames[i]
            i += 1
        yield False, ev
    while i < n:
        yield True, frames[i]
        i += 1


def _frame_times(frames: list) -> list[float]:
    if frames and isinstance(frames[0], tuple):
        return [r[0] for r in frames]
    return [m.timestamp for m in frames]
