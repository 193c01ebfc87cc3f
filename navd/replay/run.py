"""Replay: navd's ``Pipeline`` driven by recorded inputs instead of sockets.

Three inputs, one loop (``run_events``):

* files (``replay_files``): a CAN log in any format python-can's ``can.LogReader`` reads
  (candump ``-L``, ASC, BLF, ...; receive stamps in UTC epoch seconds) and an NMEA 0183 file;
* a navd MCAP log (``replay_mcap``): its raw ``/can/rx`` frames and ``/gnss/input`` fixes, with
  the configuration and DBCs attached to it (``config_from_attachments``) or one given;
* a directory of either (``replay_dir``), in parallel processes.

Times. A CAN frame arrives at its receive stamp. An NMEA file has no arrival times: each fix
is stamped with its time of validity ``t = UTC of the sentence - stamp latency`` (the car
profile's ``gnss_antenna.stamp_latency_s``: how late the receiver stamps its fixes; applied once,
by the NMEA parser, as ``make_sources`` does for a live source), and its arrival on navd's clock
is taken as the sentence's UTC plus ``gnss.latency_s`` (the delay from the receiver to navd).
It is kept in ``fix.extra["t_arrival"]`` so that a replay of the output MCAP sees the same
arrival time. A fix read back from an MCAP log arrives at its logged ``extra.t_arrival`` (the
daemon's clock when it came in), else at ``t``.
Events are merged in arrival order; on a tie the CAN frame goes first. Fixes that came over
CAN (``source`` "can:...") are not re-fed from ``/gnss/input``: they come again from their
frames.

Faults. Before anything is fed, each stream's times are screened (``screen_inputs``,
``navd.replay.timescreen``): a NaN, infinite or absurd time (a jump its neighbours do not follow) is
dropped, and what was dropped, out of order or a jump that stays is counted per stream in the
``ReplayResult`` and said by ``navd replay``. A candump line that is no frame is skipped and
counted with its line number; an MCAP message that is not what navd writes is an InputError
naming the topic and the log time (a replay reproduces a log: it does not guess).

Determinism. Nothing here reads the wall clock or writes a path into the log: attachments are
named ``<role>/<file name>`` (``log_attachments``), the metadata holds the car's name and what
``NavLog`` derives from the inputs, so the same inputs give a byte-identical MCAP file, and so
does a replay of that file.
"""

from __future__ import annotations

import bisect
import io
import json
import math
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import can.io.canutils
import numpy as np
import yaml

from navd.io.candump import CanRows, bus_name, regular_rows
from navd.config import Config, load_config, parse_yaml
from navd.errors import ConfigError, InputError, LogError, NavdError
from navd.gnss.nmea import NmeaParser
from navd.estimator.inputs import GnssFix
from navd.app.pipeline import NO_OUTPUTS, Outputs, Pipeline
from navd.textsafe import printable
from navd.replay.timescreen import ABSURD, JUMP_S, KEPT, NON_FINITE, TimeScreen, screen

#: roles of ``Config.sources`` and the attachment directory each is stored under
ROLES = ("config", "car", "car_dbc", "output_dbc")

#: GnssFix float fields (NaN is written as null in the log and read back as NaN)
_FIX_FLOATS = ("t", "lat", "lon", "alt", "std_east", "std_north", "speed", "course", "heading",
               "std_speed", "std_course", "std_heading")

#: metadata keys that NavLog writes itself (not passed through from a replayed log)
_NAVLOG_KEYS = frozenset({"version", "config_name", "config_sha256", "attachments_sha256",
                          "start_utc", "file_index"})

Progress = Callable[[int, int], None]

#: chunks of the replay's log: NavLog fsyncs at every chunk end, which the daemon needs (a
#: kill -9 loses one chunk) but a replay does not (it can be run again). At the daemon's 1 s,
#: 60 fsyncs took 8 of 12 s wall on the RAV4 log on a busy machine; 10 s / 4 MiB keeps 6.
REPLAY_CHUNK_S = 10.0
REPLAY_CHUNK_BYTES = 4 * 1024 * 1024
#: CAN batches of the replay's log: mcap's writer costs ~5 us per message whatever its size, so
#: 100 ms batches (~230 frames on the RAV4 bus) instead of the daemon's 10 ms take 0.1 s CPU
#: off the RAV4 replay (same navd.CanFrameBatch messages, more frames in each)
REPLAY_CAN_BATCH_S = 0.1
REPLAY_CAN_BATCH_MAX = 1024


# ---------------------------------------------------------------------------------------------
# Configuration <-> attachments
# ---------------------------------------------------------------------------------------------


def log_attachments(config: Config) -> dict[str, bytes]:
    """The files of ``config`` as MCAP attachments: ``{"<role>/<file name>": bytes}``, role one
    of ``ROLES`` (config first, so NavLog takes it as the config). No directory of this machine
    is in a name."""
    names = {"config": config.file.name if config.file is not None else "navd.yaml",
             "car_dbc": config.car.dbc.name, "output_dbc": config.output.dbc_path.name}
    if "car" in config.sources:
        names["car"] = _car_file_name(config)
    out: dict[str, bytes] = {}
    for role in ROLES:
        if role in config.sources:
            out[f"{role}/{names[role]}"] = bytes(config.sources[role])
    return out


def config_attachment_name(atts: Mapping[str, bytes]) -> str | None:
    """The name of the ``config/`` attachment of ``log_attachments``'s kind, or None."""
    return next((n for n in atts if _role_of(n)[0] == "config"), None)


def _car_file_name(config: Config) -> str:
    # bytes the config loader has read already: the same loader, so its bounds hold here too
    raw = parse_yaml(config.sources.get("config", b""), "config") or {}
    car = raw.get("car") if isinstance(raw, dict) else None
    return Path(car).name if isinstance(car, str) else "car.yaml"


def _role_of(name: str) -> tuple[str | None, str]:
    head, _, base = name.rpartition("/")
    return (head if head in ROLES else None), (base or name)


def config_from_attachments(atts: Mapping[str, bytes], workdir: str | os.PathLike,
                            config_name: str | None = None) -> Config:
    """Rebuild the Config a log was written with from its attachments.

    The YAML is rewritten into ``workdir`` with the car profile inline and its DBC paths
    pointing to the attached DBCs written beside it, then loaded with ``load_config`` (so the
    same validation applies). Attachments are matched by role (``<role>/<name>``, as
    ``log_attachments`` writes them) and, for logs written otherwise, by the file names the
    config refers to (``car: FILE``, ``car.dbc``, ``output.dbc``). Raises ConfigError naming
    the attachment that is missing.
    """
    work = Path(workdir)
    by_role: dict[str, tuple[str, bytes]] = {}
    by_base: dict[str, tuple[str, bytes]] = {}
    for name, data in atts.items():
        role, base = _role_of(name)
        if role is not None:
            by_role.setdefault(role, (name, data))
        by_base.setdefault(base, (name, data))
    yamls = [n for n in atts if n.lower().endswith((".yaml", ".yml"))]

    if "config" in by_role:
        cname, cdata = by_role["config"]
    elif config_name is not None and config_name in atts:
        cname, cdata = config_name, atts[config_name]
    else:
        # the config is the YAML that is not a bare car file (a car file has only ``car:``)
        cands = [n for n in yamls if not _is_car_file(atts[n])] or yamls
        if not cands:
            raise ConfigError("the log has no configuration attached (give one with --config)",
                              key="attachments")
        cname, cdata = cands[0], atts[cands[0]]
    raw = _yaml(cdata, cname)
    car = raw.get("car")
    if isinstance(car, str):
        hit = by_role.get("car") or by_base.get(Path(car).name)
        if hit is None:
            raise ConfigError(f"the config names car file {car!r}, which is not attached", key=cname)
        car_raw = _yaml(hit[1], hit[0])
        car = car_raw.get("car")
    if not isinstance(car, dict):
        raise ConfigError("car: must be a mapping or a car file", key=cname)
    car = dict(car)
    dbc_ref = car.get("dbc")
    if not isinstance(dbc_ref, str):
        raise ConfigError("car.dbc: missing", key=cname)
    hit = by_role.get("car_dbc") or by_base.get(Path(dbc_ref).name)
    if hit is None:
        raise ConfigError(f"car.dbc {Path(dbc_ref).name!r} is not attached", key=cname)
    work.mkdir(parents=True, exist_ok=True)
    car_dbc = work / ("car-" + Path(dbc_ref).name)
    car_dbc.write_bytes(hit[1])
    car["dbc"] = str(car_dbc)
    raw["car"] = car
    out = dict(raw.get("output") or {})
    if out.get("dbc"):
        hit = by_role.get("output_dbc") or by_base.get(Path(out["dbc"]).name)
        if hit is None:
            raise ConfigError(f"output.dbc {Path(out['dbc']).name!r} is not attached", key=cname)
        out_dbc = work / ("output-" + Path(out["dbc"]).name)
        out_dbc.write_bytes(hit[1])
        out["dbc"] = str(out_dbc)
        raw["output"] = out
    path = work / "config.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return load_config(path)


def _yaml(data: bytes, name: str) -> dict:
    raw = parse_yaml(data, name)  # navd's one YAML loader: size, alias expansion and depth bounded
    if not isinstance(raw, dict):
        raise ConfigError("the top level must be a mapping", key=name)
    return raw


def _is_car_file(data: bytes) -> bool:
    try:
        raw = parse_yaml(data, "")
    except ConfigError:
        return False
    return isinstance(raw, dict) and set(raw) == {"car"} and isinstance(raw["car"], dict)


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------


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
#: (``navd.log.writer.CAN_KEYS``): (receive time s, id, 29-bit, dlc, payload as lowercase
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
    rows = regular_rows(raw)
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
    arrival = sentence UTC + ``gnss.latency_s`` (see the module docstring), also stored in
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
    from navd.log.writer import CAN_KEYS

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


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


@dataclass
class ReplayResult:
    """What one replay did. Times in UTC epoch s, distance in m (integrated ``speed`` of the
    state outputs), wall_s the processing time."""

    source: str
    out: str | None = None
    frames: int = 0
    fixes: int = 0
    states: int = 0
    alerts_raised: int = 0
    t_first: float = math.nan
    t_last: float = math.nan
    distance_m: float = 0.0
    wall_s: float = 0.0
    #: CPU time of the process that wrote the log (``navd.log.LogProcess``), 0 when none
    log_cpu_s: float = 0.0
    error: str | None = None
    alert_changes: list = field(default_factory=list)  # (t, name, active)
    #: what the screen of the input times found, per stream ("can", "gnss"; ``screen_inputs``)
    times: dict[str, TimeScreen] = field(default_factory=dict)
    #: lines of the CAN log that are no frame, skipped, and the first of them (number, text)
    lines_skipped: int = 0
    first_skipped: tuple[int, str] | None = None

    def notes(self) -> list[str]:
        """What the summary says beyond the counts: inputs dropped, skipped or out of order
        (empty for clean inputs)."""
        out = []
        if self.lines_skipped:
            ln, text = self.first_skipped or (0, "")
            many = self.lines_skipped > 1
            out.append(f"can: {self.lines_skipped} line{'s' if many else ''} that {'are' if many else 'is'} no "
                       f"candump frame skipped, the first line {ln}: {printable(text, 80)}")
        for kind, unit in (("can", "frames"), ("gnss", "fixes")):
            sc = self.times.get(kind)
            text = sc.describe(unit) if sc is not None else None
            if text is not None:
                out.append(text)
        return out

    @property
    def duration_s(self) -> float:
        return self.t_last - self.t_first if math.isfinite(self.t_first) else 0.0

    @property
    def speed_x(self) -> float:
        """Recorded time per processing time."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.nan


#: s: a CAN log and a GNSS file whose times are further apart than this, without overlapping,
#: are not of one drive (the estimator would integrate the gap between them)
MAX_STREAMS_APART_S = 60.0


def _frame_time_array(frames: Sequence[can.Message] | Sequence[CanRow]) -> np.ndarray:
    if isinstance(frames, CanRows):
        return frames.time_array()
    if frames and isinstance(frames[0], tuple):
        return np.array([r[0] for r in frames], dtype=np.float64)
    return np.array([m.timestamp for m in frames], dtype=np.float64)


def screen_inputs(frames: Sequence[can.Message] | Sequence[CanRow], fixes: list[tuple[float, GnssFix, Any]],
                  source: str = "") -> tuple[Sequence[Any], list[tuple[float, GnssFix, Any]], dict[str, TimeScreen]]:
    """The frames and fixes without the ones whose time is NaN, infinite or an absurd jump
    away from their stream's neighbours (``navd.replay.timescreen``: frames by receive time, fixes by
    arrival, each in the order given; a fix also when it is valid more than
    ``JUMP_S["gnss"]`` after its arrival), and what was found per stream.
    Raises InputError when what is left of the two streams is more than
    ``MAX_STREAMS_APART_S`` apart (a CAN log and an NMEA file of different drives)."""
    t_can = _frame_time_array(frames)
    keep, can_screen = screen("can", t_can)
    if keep is not None:
        frames = [frames[k] for k in keep.tolist()]
        t_can = t_can[keep]
    gnss_screen = TimeScreen(kind="gnss")
    t_fix = np.zeros(0)
    if fixes:
        t_fix = np.array([f[0] for f in fixes], dtype=np.float64)
        # a fix valid long after it arrived is from no clock of this drive (a stale one is
        # the sanity check's: rejected and counted as stale)
        t_valid = np.array([f[1].t for f in fixes], dtype=np.float64)
        with np.errstate(invalid="ignore"):
            flags = np.where(~np.isfinite(t_valid), NON_FINITE,
                             np.where(t_valid - t_fix > JUMP_S["gnss"], ABSURD, KEPT)).astype(np.int8)
        keep, gnss_screen = screen("gnss", t_fix, flags)
        if keep is not None:
            fixes = [fixes[k] for k in keep.tolist()]
            t_fix = t_fix[keep]
    if len(t_can) and len(t_fix):
        c0, c1, g0, g1 = t_can.min(), t_can.max(), t_fix.min(), t_fix.max()
        apart = max(g0 - c1, c0 - g1)
        if apart > MAX_STREAMS_APART_S:
            raise InputError(f"{source or 'replay'}: the CAN frames ({c0:.3f} .. {c1:.3f} s) and the GNSS fixes "
                             f"({g0:.3f} .. {g1:.3f} s, UTC epoch) are {apart:.6g} s apart: not of one drive")
    return frames, fixes, {"can": can_screen, "gnss": gnss_screen}


def run_events(config: Config, frames: Sequence[can.Message] | Sequence[CanRow], fixes: list[tuple[float, GnssFix, Any]],
               out: str | os.PathLike | None = None, *, attachments: Mapping[str, bytes] | None = None,
               metadata: Mapping[str, Any] | None = None, progress: Progress | None = None,
               on_state: Callable[[dict], None] | None = None, source: str = "",
               log_process: bool = True, screened: Mapping[str, TimeScreen] | None = None) -> ReplayResult:
    """Feed frames (``can.Message`` objects, or ``CanRow`` tuples from ``read_can_rows``: the
    same outputs and log) and fixes through a ``Pipeline`` in arrival order, logging to
    ``out`` (an ``.mcap`` path, or None for no log). ``on_state`` sees every state output;
    ``progress(done, total)`` is called every few thousand events. ``log_process``: the log
    is written by a process of its own where one can run (``navd.log.LogProcess``: the
    same file, on another core); False keeps it in this one. The inputs' times are screened
    first (``screen_inputs``) unless ``screened`` says what a screen already found. The local
    plane's origin is the configuration's ``gnss.origin`` where there is one, as in the daemon
    (not the origin persisted in a state directory: a replay depends on its inputs only)."""
    from navd.gnss.origin import resolve_origin
    from navd.log import LogProcess, NavLog

    if screened is None:
        frames, fixes, screened = screen_inputs(frames, fixes, source)
    res = ReplayResult(source=source, out=str(out) if out is not None else None, times=dict(screened))
    log = None
    if out is not None:
        md = {"car": config.car.name, **(metadata or {})}
        atts = dict(attachments) if attachments is not None else log_attachments(config)
        cname = config_attachment_name(atts)
        log = NavLog(out, config_files=atts, metadata=md, compression=config.log.compression,
                     config_name=cname, chunk_s=REPLAY_CHUNK_S, chunk_bytes=REPLAY_CHUNK_BYTES,
                     can_batch_s=REPLAY_CAN_BATCH_S, can_batch_max=REPLAY_CAN_BATCH_MAX)
    w0 = time.perf_counter()
    # the bulk reader's rows come with their times and ids (navd.io.candump.CanRows)
    rows = bool(frames) and isinstance(frames[0], tuple)
    cols = isinstance(frames, CanRows)
    times = frames.times if cols else [r[0] for r in frames] if rows else []  # type: ignore[union-attr]
    pipe = Pipeline(config, log=log, frame=resolve_origin(config.gnss.origin, None), gnss_expected=bool(fixes) or None,
                    defer_controls=True)
    if log is not None and log_process:
        # the child inherits the rows and the pipeline's encoder, and makes the output frames
        log = pipe.log = LogProcess.start(log, inherit=(frames, times), encoder=pipe.encoder) or log
    total = len(frames) + len(fixes)
    step = 4096
    done = 0
    last_t = None
    last_v = 0.0
    dist = 0.0
    states = raised = 0
    changes = res.alert_changes
    on_frame, on_raw, on_fix = pipe.on_frame, pipe.on_raw, pipe.on_fix

    def outputs(o: Outputs) -> None:
        nonlocal states, raised, dist, last_t, last_v
        st = o.state
        if st is None:
            return
        states += 1
        t, v = st["t"], st["speed"]
        if last_t is not None and math.isfinite(v):
            dist += 0.5 * (v + last_v) * (t - last_t)
        last_t, last_v = t, (v if math.isfinite(v) else 0.0)
        for name, active, _ in o.alert_changes:
            changes.append((t, name, active))
            raised += bool(active)
        if on_state is not None:
            on_state(st)

    # ``merge`` inlined: a generator's yield per frame was 6 % of the loop. Before a frame
    # go the fixes arriving strictly before it (on a tie the frame goes first), which is
    # merge's order for any frame order.
    inf = math.inf
    fi, nfix = 0, len(fixes)
    t_fix = fixes[0][0] if fixes else inf

    def fixes_before(t: float | None) -> None:
        """Feed the fixes arriving strictly before ``t`` (called only when one does: t_fix <
        t); ``t`` None: all that are left, whatever their arrival (a NaN one included)."""
        nonlocal fi, t_fix, done
        while fi < nfix and (t is None or t_fix < t):
            fx = fixes[fi]
            outputs(on_fix(fx[1], fx[2], fx[0]))
            fi += 1
            t_fix = fixes[fi][0] if fi < nfix else inf
            done += 1
            if progress is not None and done % step == 0:
                progress(done, total)

    # rows in time order (a candump file almost always is) take the bulk path: the frames of
    # ids navd does not read go to Pipeline.skip_rows by runs, not one call each
    if cols:
        bulk = frames.in_time_order()  # type: ignore[union-attr]
    else:
        bulk = rows and all(a <= b for a, b in zip(times, times[1:]))
    try:
        if bulk:
            wanted = pipe.decoder.wanted_ids
            pipe.attach_rows(frames, times)
            on_row, on_data_row, on_ignored_row = pipe.on_row, pipe.on_data_row, pipe.on_ignored_row
            n = len(frames)
            if cols:  # regular rows are data frames: no error or remote flag to look at
                ids = np.array(sorted(wanted), dtype=np.int64)
                at = np.flatnonzero(np.isin(frames.ids, ids))  # type: ignore[union-attr]
                data = frames.data_rows(at)  # type: ignore[union-attr]
                marks = at.tolist()
            else:
                data = None
                marks = [k for k, r in enumerate(frames) if r[1] in wanted or r[6] or r[7]]
            marks.append(n)
            skip_rows = pipe.skip_rows
            bisect_right = bisect.bisect_right
            i = 0
            for m, w in enumerate(marks):
                while i < w:  # the ignored frames before the next wanted one
                    if t_fix < times[i]:
                        fixes_before(times[i])
                    # up to the next fix's arrival (a frame at its time goes first)
                    j = w if t_fix >= times[w - 1] else bisect_right(times, t_fix, i, w)
                    k = skip_rows(frames, times, i, j)
                    if k < j:  # the first frame at or past an output deadline
                        o = on_ignored_row(k)
                        if o is not NO_OUTPUTS:
                            outputs(o)
                        k += 1
                    if progress is not None and (done + k - i) // step != done // step:
                        progress(done + k - i, total)
                    done += k - i
                    i = k
                if w < n:
                    if t_fix < times[w]:
                        fixes_before(times[w])
                    o = on_data_row(w, *data[m]) if data is not None else on_row(w)
                    if o is not NO_OUTPUTS:
                        outputs(o)
                    i = w + 1
                    done += 1
                    if progress is not None and done % step == 0:
                        progress(done, total)
        else:
            for ev in frames:
                t = ev[0] if rows else ev.timestamp
                if t_fix < t:
                    fixes_before(t)
                o = on_raw(*ev) if rows else on_frame(ev)
                if o is not NO_OUTPUTS:
                    outputs(o)
                done += 1
                if progress is not None and done % step == 0:
                    progress(done, total)
        fixes_before(None)
        pipe.estimator.flush()  # the last controls, as if each had been applied on arrival
    finally:
        if log is not None:
            log.close()
    if isinstance(log, LogProcess):
        res.log_cpu_s = log.summary.get("cpu_s", 0.0)
    if progress is not None:
        progress(total, total)
    res.wall_s = time.perf_counter() - w0
    res.frames = len(frames)
    res.fixes = len(fixes)
    res.states = states
    res.alerts_raised = raised
    res.distance_m = dist
    f_first = f_last = None
    if frames:
        f_first, f_last = (frames[0][0], frames[-1][0]) if rows else (frames[0].timestamp, frames[-1].timestamp)
    ts = [x for x in (f_first, (fixes[0][0] if fixes else None)) if x is not None]
    te = [x for x in (f_last, (fixes[-1][0] if fixes else None)) if x is not None]
    if ts:
        res.t_first, res.t_last = min(ts), max(te)
    return res


#: the largest share of a candump file's lines that may be no frame (skipped, counted): a
#: torn last line, a line garbled in transfer; more and the file is refused
MAX_SKIPPED_FRACTION = 0.1


def _read_can_log_skipping(path: str | os.PathLike) -> tuple[list[can.Message], list[tuple[int, str]]]:
    """``read_can_log`` with the lines that are no frame skipped, and those lines; InputError
    naming the file and the first of them when they are over ``MAX_SKIPPED_FRACTION``."""
    skipped: list[tuple[int, str]] = []
    frames = read_can_log(path, skipped)
    total = len(frames) + len(skipped)
    if skipped and (not frames or len(skipped) > MAX_SKIPPED_FRACTION * total):
        ln, text = skipped[0]
        raise InputError(f"{path}: line {ln}: not a candump frame: {printable(text, 80)} "
                         f"({len(skipped)} of {total} lines are not: not a candump -L file?)")
    return frames, skipped


def replay_files(config: Config | str | os.PathLike, can_log: str | os.PathLike,
                 nmea: str | os.PathLike | None = None, out: str | os.PathLike | None = None,
                 **kw: Any) -> ReplayResult:
    """Replay a CAN log file and an NMEA file (optional) with ``config`` (a Config or a
    path); see ``run_events`` for the keywords. Lines of a candump file that are no frame are
    skipped and counted (``ReplayResult.lines_skipped``) where they are at most
    ``MAX_SKIPPED_FRACTION`` of its lines; more raise InputError naming the file and the
    first of them."""
    cfg = config if isinstance(config, Config) else load_config(config)
    frames = read_can_rows(can_log) if str(can_log).lower().endswith(".log") else None
    skipped: list[tuple[int, str]] = []
    if frames is None:
        frames, skipped = _read_can_log_skipping(can_log)
    fixes = read_nmea(nmea, cfg) if nmea is not None else []
    res = run_events(cfg, frames, fixes, out, source=str(can_log), **kw)
    res.lines_skipped = len(skipped)
    res.first_skipped = skipped[0] if skipped else None
    return res


def replay_mcap(log_path: str | os.PathLike, out: str | os.PathLike | None = None,
                config: Config | str | os.PathLike | None = None, **kw: Any) -> ReplayResult:
    """Re-run the estimator over the raw inputs of a navd MCAP log, with the configuration
    attached to it (or ``config``). The output keeps the log's attachments and metadata when
    its own configuration is used, so a replay of a replay is byte-identical."""
    from navd.log.reader import attachments as read_atts
    from navd.log.reader import metadata as read_md

    atts = read_atts(log_path)
    md = read_md(log_path).get("navd", {})
    extra = {k: v for k, v in md.items() if k not in _NAVLOG_KEYS}
    # the times are screened in log order (an absurd batch is told by its neighbours there),
    # then the inputs sorted as read_mcap_inputs sorts them
    frames, fixes = read_mcap_inputs(log_path, sort=False)
    frames, fixes, screened = screen_inputs(frames, fixes, str(log_path))
    frames.sort(key=lambda m: m.timestamp)  # type: ignore[union-attr]
    fixes.sort(key=lambda e: e[0])
    kw["screened"] = screened
    if config is not None:
        cfg = config if isinstance(config, Config) else load_config(config)
        extra.pop("car", None)
        kw.setdefault("metadata", extra)
        return run_events(cfg, frames, fixes, out, source=str(log_path), **kw)
    # the DBCs are opened again by the decoder and encoder: keep the directory for the run
    with tempfile.TemporaryDirectory(prefix="navd-replay-") as tmp:
        try:
            cfg = config_from_attachments(atts, tmp, md.get("config_name"))
        except ConfigError as exc:
            # the configuration rebuilt in tmp is the log's: say so, not where tmp was
            text = str(exc).replace(str(Path(tmp) / "config.yaml"), "its attached configuration")
            raise ConfigError(printable(text.replace(str(tmp), "(attachments)"), 400), file=str(log_path)) from None
        kw.setdefault("attachments", atts)
        kw.setdefault("metadata", extra)
        return run_events(cfg, frames, fixes, out, source=str(log_path), **kw)


# ---------------------------------------------------------------------------------------------
# To a bus
# ---------------------------------------------------------------------------------------------


def play_to_bus(frames: Iterable[can.Message], bus: can.BusABC, *, realtime: bool = False,
                sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic) -> int:
    """Send ``frames`` on ``bus`` in order; with ``realtime``, paced by their receive-time
    deltas (against ``clock``, so a slow send does not accumulate drift). Returns the count."""
    n = 0
    t0_log = t0_wall = None
    for msg in frames:
        if realtime:
            if t0_log is None:
                t0_log, t0_wall = msg.timestamp, clock()
            else:
                delay = (msg.timestamp - t0_log) - (clock() - t0_wall)
                if delay > 0:
                    sleep(delay)
        bus.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                             dlc=msg.dlc, data=msg.data, is_remote_frame=msg.is_remote_frame,
                             is_error_frame=msg.is_error_frame, check=False))
        n += 1
    return n


def frames_of(path: str | os.PathLike, notes: list[str] | None = None) -> list[can.Message]:
    """The received frames of a navd MCAP log (in time order), or of any python-can log file
    (in file order), without those of a NaN, infinite or absurd time (``screen_inputs``) and
    a candump file's lines that are no frame (``replay_files``' rule); ``notes`` gets what
    was dropped or found, as ``ReplayResult.notes`` says it."""
    mcap = str(path).endswith(".mcap")
    res = ReplayResult(source=str(path))
    if mcap:
        frames: Sequence[can.Message] = read_mcap_inputs(path, sort=False)[0]
    else:
        frames, skipped = _read_can_log_skipping(path)
        res.lines_skipped, res.first_skipped = len(skipped), (skipped[0] if skipped else None)
    frames, _, res.times = screen_inputs(frames, [], str(path))
    out = list(frames)
    if mcap:
        out.sort(key=lambda m: m.timestamp)
    if notes is not None:
        notes.extend(res.notes())
    return out


# ---------------------------------------------------------------------------------------------
# A directory
# ---------------------------------------------------------------------------------------------


def _one(args: tuple[str, str, str | None]) -> ReplayResult:
    path, out, config = args
    try:
        return replay_mcap(path, out, config)
    except (NavdError, OSError, ValueError, KeyError) as exc:
        return ReplayResult(source=path, out=out, error=f"{type(exc).__name__}: {printable(str(exc), 300)}")


def replay_dir(directory: str | os.PathLike, outdir: str | os.PathLike, *, jobs: int = 1,
               config: str | os.PathLike | None = None) -> list[ReplayResult]:
    """Replay every ``*.mcap`` of ``directory`` into ``outdir`` (same names), ``jobs``
    processes at a time; a failing file gives a result with ``error`` set and does not stop
    the others. Results in file-name order."""
    from concurrent.futures import ProcessPoolExecutor

    src = Path(directory)
    files = sorted(p for p in src.glob("*.mcap") if p.is_file())
    if not files:
        raise LogError(f"{src}: no .mcap files")
    dst = Path(outdir)
    dst.mkdir(parents=True, exist_ok=True)
    if dst.resolve() == src.resolve():
        raise LogError(f"{dst}: the output directory must not be the input directory")
    work = [(str(p), str(dst / p.name), str(config) if config is not None else None) for p in files]
    if jobs <= 1:
        return [_one(w) for w in work]
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        return list(ex.map(_one, work))


def summary_table(results: list[ReplayResult]) -> str:
    """A plain-text table: file, duration, frames, distance, alerts raised, error."""
    rows = [("file", "duration_s", "frames", "distance_m", "alerts", "error")]
    for r in results:
        rows.append((Path(r.source).name, f"{r.duration_s:.1f}", str(r.frames), f"{r.distance_m:.0f}",
                     str(r.alerts_raised), r.error or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    lines = []
    for row in rows:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     + "  " + row[-1])
    return "\n".join(lines)


def tty_progress(stream: Any = None) -> Progress | None:
    """A one-line \\r progress bar on ``stream`` (stderr) if it is a terminal, else None."""
    stream = stream if stream is not None else sys.stderr
    if not (hasattr(stream, "isatty") and stream.isatty()):
        return None
    w0 = time.perf_counter()

    def show(done: int, total: int) -> None:
        frac = done / total if total else 1.0
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - w0
        stream.write(f"\r[{bar:<30s}] {100 * frac:5.1f} % {done}/{total} events {el:.1f} s")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return show


__all__ = [
    "ReplayResult", "run_events", "screen_inputs", "replay_files", "replay_mcap", "replay_dir", "summary_table",
    "read_can_log", "read_can_rows", "CanRow", "read_nmea", "read_mcap_inputs", "merge", "fix_from_log", "frame_from_log",
    "log_attachments", "config_from_attachments", "play_to_bus", "frames_of", "tty_progress",
]
