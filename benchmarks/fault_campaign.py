"""Fault campaign: navd's real entry points fed seeded, fuzzed hostile input (issue 24).

    python benchmarks/fault_campaign.py [--seed N] [--scale F] [--jobs J] [--save DIR]
    python benchmarks/fault_campaign.py --seed N --case KIND:INDEX [--save DIR]   # one case again

Kinds and the entry point each drives (full scale; ``--scale 0.01`` runs a hundredth):

    can     1,000,000 frames (1,000 drives of 1,000 frames) on the watched ids of the shipped
            config/navd.yaml (STEERING 0x120, WHEEL_SPEEDS 0x1A0), through ``Pipeline.on_frame``
            (the daemon's path, even cases) or ``navd.replay.run.run_events`` over candump rows (the
            replay's path, odd cases; every tenth of those also writes its MCAP log): lengths,
            checksums right and wrong, counters, extreme and NaN-prone values, fault bits,
            29-bit/remote/error flags and, in three drives in a hundred, receive stamps (NaN, inf,
            jumps of 1e5..1e12 s, steps back).
    nmea    10,000 sentences (1,000 streams of 12 epochs, 10 sentences of each mutated): mutated
            GGA/RMC/GST/HDT/VTG among valid ones, through
            ``NmeaParser.feed_line`` and its fixes into ``Pipeline.on_fix`` (a live source, even
            cases) or through the replay's ``read_nmea`` and ``run_events`` (odd cases).
    config  500 YAML mutations of config/navd.yaml through ``navd check-config`` (``navd.cli.main``
            in the worker; every tenth as a subprocess ``python -m navd check-config``); a config
            it accepts then drives a 3 s replay.
    mcap    200 mutations of a log ``navd replay`` wrote (byte flips, truncation, chunk tampering,
            message JSON, attachments, metadata) through ``navd review LOG --summary`` and
            ``navd replay LOG --out NEW`` (in the worker; every tenth as subprocesses).

Every case ends as one of: ``result``, ``clear-error`` (a NavdError; from the CLI an exit status
of sysexits with an ``error:`` line), ``traceback`` (any other exception, an exit without an
``error:`` line, or a worker killed by a signal), ``hang`` (over its limit of CPU time, or of
WALL_FACTOR times that in wall time for a case that waits) or ``over-memory`` (MemoryError, or
killed at the address-space limit). Cases run in worker subprocesses (``--jobs``, default the cores),
each under ``resource.setrlimit(RLIMIT_AS)``; the parent kills a worker whose case overruns and
goes on after it. Every failure is printed with its reproducer; ``--save DIR`` writes its input.

The last line is ``fault_campaign_failures: N`` (tracebacks + hangs + over-memory); the exit
status is 0 only when N is 0. Progress goes to stderr.

Time at full scale on a 2-core machine, both cores used: 116 s (plus 4 s for the base log) with
49 failures, none of them hangs; the code before issue 24's fixes, with 173 failures of which 65
hangs (each one costs its limit), took 12 min for can and nmea and 14 min for config and mcap
under a load of 5 to 10 from other work.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import random
import re
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "navd.yaml"
CAR = REPO / "config" / "examples" / "reference-car.yaml"

OUTCOMES = ("result", "clear-error", "traceback", "hang", "over-memory")
FAILURES = ("traceback", "hang", "over-memory")
#: exit statuses navd documents (README, sysexits.h): 65 data, 69 unavailable, 70 software,
#: 74 I/O, 75 temporary failure (another instance), 78 configuration
CLEAR_EXITS = frozenset({65, 69, 70, 74, 75, 78})

#: cases per kind at scale 1, inputs per case, and the wall-time limit of one case (s): the
#: clean cases take about 0.1 s (can), 5 ms (nmea), 0.5 s (config), 2 s (mcap) on a loaded
#: 2-core machine; the limits leave the machine's load room
KINDS = {
    "can": {"cases": 1000, "inputs": 1000, "timeout": 15.0},
    "nmea": {"cases": 1000, "inputs": 10, "timeout": 10.0},
    "config": {"cases": 500, "inputs": 1, "timeout": 15.0},
    "mcap": {"cases": 200, "inputs": 1, "timeout": 20.0},
}
#: a case that waits (a FIFO, a lock) is a hang after this many times its CPU limit in wall time
WALL_FACTOR = 4.0
#: address-space limit of a worker (and of its subprocesses): numba and LLVM map ~1 GB
MEM_LIMIT = 3 << 30
#: a subprocess sample: every SUBPROCESS_EVERY-th case of config and mcap goes through the CLI
SUBPROCESS_EVERY = 10

T0 = 1767225600.0  # 2026-01-01T00:00:00Z, the drives' start
LAT0, LON0 = 48.137, 11.575
STEER_ID, WHEELS_ID = 0x120, 0x1A0
STEER_OFFSET_DEG, STEER_RATIO = 1.8, 15.3


def _rng(seed: int, kind: str, index: int) -> random.Random:
    # a str seed is hashed with sha512: the same case on any machine and Python run
    return random.Random(f"navd-fault/{seed}/{kind}/{index}")


# =============================================================================================
# Inputs: a clean drive, and the frames and sentences that say it
# =============================================================================================


def _crc(frame_id: int, data: bytes) -> int:
    from navd.io.can.checksums import crc8_sae_j1850

    return crc8_sae_j1850(frame_id.to_bytes(2, "big") + bytes(data[:7]))


def steer_frame(counter: int, deg: float | None = None, raw: int | None = None, fault: bool = False) -> bytearray:
    """STEERING (reference_car.dbc): STEER_ANGLE 16 bit big-endian signed 0.1 deg in bytes 0-1,
    STEER_FAULT bit 32, COUNTER bits 48..51, CRC-8 in byte 7."""
    r = (int(round(deg * 10.0)) if raw is None else raw) & 0xFFFF
    d = bytearray(8)
    d[0], d[1] = r >> 8, r & 0xFF
    d[4] = 1 if fault else 0
    d[6] = counter & 0xF
    d[7] = _crc(STEER_ID, d)
    return d


def wheels_frame(counter: int, kmh=None, raws=None) -> bytearray:
    """WHEEL_SPEEDS: four 13-bit little-endian 1/32 km/h at bits 0, 13, 26, 39, COUNTER bits
    52..55, CRC-8 in byte 7."""
    if raws is None:
        raws = [int(round(v * 32.0)) for v in kmh]
    v = 0
    for k, r in enumerate(raws):
        v |= (r & 0x1FFF) << (13 * k)
    v |= (counter & 0xF) << 52
    d = bytearray(v.to_bytes(8, "little"))
    d[7] = _crc(WHEELS_ID, d)
    return d


@dataclass
class Drive:
    """A clean drive at 100 Hz: frames (t, id, data) and truth fixes (t, lat, lon, speed, track)."""

    frames: list = field(default_factory=list)
    fixes: list = field(default_factory=list)


def clean_drive(rng: random.Random, seconds: float = 5.0, fix_hz: float = 10.0) -> Drive:
    """A kinematic bicycle at a steady speed with a gentle weave: steer and wheel frames at
    100 Hz (valid counters and CRCs), fixes at ``fix_hz``."""
    v = rng.uniform(5.0, 25.0)
    amp = math.radians(rng.uniform(0.0, 3.0))
    x = y = 0.0
    psi = rng.uniform(-math.pi, math.pi)
    wheelbase = 2.65
    dt = 0.01
    n = int(round(seconds / dt))
    every = max(1, int(round(1.0 / (fix_hz * dt)))) if fix_hz > 0 else 0
    d = Drive()
    for i in range(n):
        t = T0 + i * dt
        delta = amp * math.sin(2 * math.pi * 0.2 * i * dt)
        kmh = v * 3.6
        d.frames.append((t + 0.001, STEER_ID, steer_frame(i, math.degrees(delta) * STEER_RATIO + STEER_OFFSET_DEG)))
        d.frames.append((t + 0.006, WHEELS_ID, wheels_frame(i, [kmh] * 4)))
        if every and i % every == 0:
            lat = LAT0 + y / 111320.0
            lon = LON0 + x / (111320.0 * math.cos(math.radians(LAT0)))
            track = (90.0 - math.degrees(psi)) % 360.0
            d.fixes.append((t, lat, lon, v, track))
        psi += v / wheelbase * math.tan(delta) * dt
        x += v * math.cos(psi) * dt
        y += v * math.sin(psi) * dt
    return d


def _fix(t: float, lat: float, lon: float, speed: float, track: float):
    from navd.estimator.geo import enu_course
    from navd.estimator.inputs import GnssFix

    return GnssFix(t=t, lat=lat, lon=lon, alt=520.0, std_east=0.5, std_north=0.5, speed=speed,
                   course=enu_course(track), mode=3, source="fuzz", extra={"t_arrival": t + 0.1})


# =============================================================================================
# can: fuzzed frames on the watched ids
# =============================================================================================

HUGE_T = (1e5, 1e6, 1e8, 1e12, -3600.0, -1e8)


def _mutate_frame(rng: random.Random, t: float, cid: int, data: bytearray, counter: int):
    """One hostile frame for a clean one: returns (t, id, extended, remote, error, data)."""
    ext = remote = error = False
    op = rng.randrange(16)
    d = bytearray(data)
    fix_crc = True
    if op == 0:  # length: short, long, empty, CAN FD sizes
        d = d[: rng.randrange(8)] if rng.random() < 0.5 else d + bytes(rng.choice((1, 4, 8, 56)))
        fix_crc = False
    elif op == 1:  # checksum wrong
        d[7] ^= 1 << rng.randrange(8)
        fix_crc = False
    elif op == 2:  # random payload, checksum right
        d = bytearray(rng.randbytes(8))
    elif op == 3:  # random payload, checksum as it comes
        d = bytearray(rng.randbytes(8))
        fix_crc = False
    elif op == 4:  # counter skipped, repeated or random
        c = rng.choice((counter + 2, counter, counter - 1, rng.randrange(16)))
        d = steer_frame(c, raw=int.from_bytes(d[0:2], "big")) if cid == STEER_ID else \
            wheels_frame(c, raws=_wheel_raws(d))
    elif op == 5:  # extreme values, all valid
        if cid == STEER_ID:
            d = steer_frame(counter, raw=rng.choice((0x7FFF, 0x8000, 0x7FFE, 0x8001, 0, 0xFFFF)))
        else:
            d = wheels_frame(counter, raws=[rng.choice((0, 0x1FFF, 1, 0x1FFE)) for _ in range(4)])
    elif op == 6:  # NaN-prone values: road-wheel angle at +-pi/2 or +-pi, wheels far apart
        if cid == STEER_ID:
            deg = rng.choice((90.0, -90.0, 180.0, -180.0, 89.999)) * STEER_RATIO + STEER_OFFSET_DEG
            d = steer_frame(counter, deg=max(-3276.8, min(3276.7, deg)))
        else:
            d = wheels_frame(counter, raws=rng.choice(([0x1FFF, 0, 0x1FFF, 0], [0, 0, 0x1FFF, 0x1FFF],
                                                       [0x1FFF, 0x1FFF, 0, 0], [0, 0x1FFF, 0, 0x1FFF])))
    elif op == 7:  # fault bit set (steering), or its byte full of ones
        if cid == STEER_ID:
            d = steer_frame(counter, raw=int.from_bytes(d[0:2], "big"), fault=True)
        else:
            d[4] |= rng.randrange(256)
    elif op == 8:  # one bit flipped, checksum right
        k = rng.randrange(56)
        d[k // 8] ^= 1 << (k % 8)
    elif op == 9:  # one bit flipped, checksum as it comes
        k = rng.randrange(64)
        d[k // 8] ^= 1 << (k % 8)
        fix_crc = False
    elif op == 10:  # 29-bit id, remote or error frame
        which = rng.randrange(3)
        ext, remote, error = which == 0, which == 1, which == 2
    elif op == 11:  # all zeros / all ones with the right checksum
        d = bytearray(b"\x00" * 8 if rng.random() < 0.5 else b"\xff" * 8)
    elif op == 12:  # the other watched id's payload under this id
        other = WHEELS_ID if cid == STEER_ID else STEER_ID
        d = steer_frame(counter, 0.0) if other == STEER_ID else wheels_frame(counter, [50.0] * 4)
    elif op == 13:  # a random value of the used signals, valid
        if cid == STEER_ID:
            d = steer_frame(counter, raw=rng.randrange(0x10000))
        else:
            d = wheels_frame(counter, raws=[rng.randrange(0x2000) for _ in range(4)])
    elif op == 14:  # the same frame twice in a row (duplicate)
        pass
    else:  # steering at its full rate of change: a swing of 700 deg in one frame
        if cid == STEER_ID:
            d = steer_frame(counter, deg=rng.choice((-700.0, 700.0)))
    if fix_crc and len(d) == 8:
        d[7] = _crc(cid, d)
    return t, cid, ext, remote, error, bytes(d)


def _wheel_raws(d: bytearray) -> list[int]:
    v = int.from_bytes(bytes(d[:8]).ljust(8, b"\0"), "little")
    return [(v >> (13 * k)) & 0x1FFF for k in range(4)]


def gen_can(seed: int, index: int) -> dict:
    """Case ``index``: 1,000 frames (5 s of both watched ids at 100 Hz), a share of them
    hostile, and 10 Hz fixes of the clean drive."""
    rng = _rng(seed, "can", index)
    drive = clean_drive(rng, 5.0, 10.0 if rng.random() < 0.8 else 0.0)
    p = rng.choice((0.01, 0.05, 0.2, 0.5, 1.0))
    time_faults = rng.random() < 0.03
    frames = []
    for k, (t, cid, data) in enumerate(drive.frames):
        counter = k // 2
        if rng.random() < p:
            f = _mutate_frame(rng, t, cid, data, counter)
        else:
            f = (t, cid, False, False, False, bytes(data))
        if time_faults and rng.random() < 0.02:
            t2 = rng.choice((math.nan, math.inf, -math.inf, 0.0, -1.0, t + rng.choice(HUGE_T), t - 0.5))
            f = (t2,) + f[1:]
        frames.append(f)
    path = "daemon" if index % 2 == 0 else "replay"
    what = f"{path} path, {p:.0%} of frames hostile" + (", receive stamps too" if time_faults else "")
    return {"frames": frames, "fixes": drive.fixes, "path": path, "log": index % 20 == 1, "what": what}


def _candump(frames) -> str:
    """The frames as candump -L lines (what ``navd replay --can`` reads)."""
    out = []
    for t, cid, ext, remote, error, data in frames:
        ids = f"{cid:08X}" if ext else f"{cid:03X}"
        body = "R" if remote else data.hex().upper()
        out.append(f"({t:.6f}) vcan0 {ids}#{body}" + ("  ERR" if error else ""))
    return "\n".join(out) + "\n"


def _nmea_of_fixes(fixes) -> str:
    lines = []
    for t, lat, lon, speed, track in fixes:
        lines += clean_epoch(t, lat, lon, speed, track)
    return "".join(s + "\r\n" for s in lines)


def save_can(case: dict, path: Path) -> list[Path]:
    a, b = path.with_suffix(".log"), path.with_suffix(".nmea")
    a.write_text(_candump(case["frames"]))
    b.write_text(_nmea_of_fixes(case["fixes"]))
    return [a, b]


def run_can(case: dict, env: "Env") -> str:
    import can

    from navd.replay.run import run_events

    cfg = env.config
    fixes = [_fix(*f) for f in case["fixes"]]
    if case["path"] == "daemon":
        from navd.app.pipeline import Pipeline

        pipe = Pipeline(cfg, gnss_expected=bool(fixes), defer_controls=True)
        fi = 0
        last = None
        for t, cid, ext, remote, error, data in case["frames"]:
            while fi < len(fixes) and fixes[fi].t + 0.1 < t:
                last = pipe.on_fix(fixes[fi], None, fixes[fi].t + 0.1).state or last
                fi += 1
            msg = can.Message(timestamp=t, arbitration_id=cid, is_extended_id=ext, is_remote_frame=remote,
                              is_error_frame=error, data=data, dlc=len(data), check=False)
            last = pipe.on_frame(msg).state or last
        pipe.estimator.flush()
        return _state_note(last, bool(fixes))
    rows = [(t, cid, ext, len(data), data.hex(), "vcan0", error, remote) for t, cid, ext, remote, error, data in case["frames"]]
    evs = [(f.t + 0.1, f, None) for f in fixes]
    states = []
    out = None
    if case["log"]:
        out = env.tmp / "can-case.mcap"
    run_events(cfg, rows, evs, out, on_state=states.append, log_process=False)
    return _state_note(states[-1] if states else None, bool(fixes))


def _state_note(state, gnss: bool = True) -> str:
    """Which of the last state's values are not finite (not counting those that are null by
    design: the dual-antenna slip angles, and lat/lon before any fix gave an origin)."""
    if state is None:
        return "no state"
    by_design = {"alpha_f_gnss", "alpha_r_gnss"} | (set() if gnss else {"lat", "lon", "antenna_lat", "antenna_lon"})
    bad = [k for k, v in state.items() if isinstance(v, float) and not math.isfinite(v) and k not in by_design]
    return f"non-finite state: {','.join(sorted(bad)[:8])}" if bad else "finite state"


# =============================================================================================
# nmea: fuzzed sentences
# =============================================================================================


def _nmea(body: str) -> str:
    from navd.gnss.sentences import nmea_checksum

    return f"${body}*{nmea_checksum(body):02X}"


def _dm(value: float, deg_digits: int) -> str:
    a = abs(value)
    deg = int(a)
    minutes = (a - deg) * 60.0
    return f"{deg:0{deg_digits}d}{minutes:07.4f}"


def clean_epoch(t: float, lat: float, lon: float, speed: float, track: float) -> list[str]:
    """GGA, RMC, GST, HDT, VTG of one epoch, as a u-blox with a dual antenna sends them."""
    tm = time.gmtime(t)
    hhmmss = f"{tm.tm_hour:02d}{tm.tm_min:02d}{tm.tm_sec:02d}.{int(round((t % 1) * 100)) % 100:02d}"
    date = f"{tm.tm_mday:02d}{tm.tm_mon:02d}{tm.tm_year % 100:02d}"
    la = _dm(lat, 2) + ("N" if lat >= 0 else "S")
    lo = _dm(lon, 3) + ("E" if lon >= 0 else "W")
    la, lah = la[:-1], la[-1]
    lo, loh = lo[:-1], lo[-1]
    kn = speed / (1852.0 / 3600.0)
    return [
        _nmea(f"GPGGA,{hhmmss},{la},{lah},{lo},{loh},1,12,0.8,520.0,M,47.0,M,,"),
        _nmea(f"GPRMC,{hhmmss},A,{la},{lah},{lo},{loh},{kn:.2f},{track:.2f},{date},,,A"),
        _nmea(f"GPGST,{hhmmss},1.0,0.6,0.5,30.0,0.5,0.6,1.2"),
        _nmea(f"GPHDT,{track:.2f},T"),
        _nmea(f"GPVTG,{track:.2f},T,,M,{kn:.2f},N,{speed * 3.6:.2f},K,A"),
    ]


_HOSTILE_FIELDS = ("", "1e308", "-1e308", "1e400", "inf", "nan", "-0", "9" * 40, "0", "-999999",
                   "0.000000001", "abc", "1e-300", "0x10", "+5", "1.2.3", "  1", "-", ".")


def _mutate_sentence(rng: random.Random, s: str) -> tuple[bytes, str]:
    """One hostile line for a clean sentence; returns (bytes, what was done)."""
    body = s[1: s.rfind("*")]
    fields = body.split(",")
    op = rng.randrange(14)
    recheck = rng.random() < 0.8
    what = ""
    if op == 0:  # a field deleted
        k = rng.randrange(1, len(fields))
        del fields[k]
        what = f"field {k} deleted"
    elif op == 1:  # a field emptied
        k = rng.randrange(1, len(fields))
        fields[k] = ""
        what = f"field {k} emptied"
    elif op == 2:  # a digit changed
        pos = [i for i, c in enumerate(body) if c.isdigit()]
        i = rng.choice(pos)
        body = body[:i] + str(rng.randrange(10)) + body[i + 1:]
        fields = body.split(",")
        what = f"digit {i} changed"
    elif op == 3:  # a hostile number in a field
        k = rng.randrange(1, len(fields))
        fields[k] = rng.choice(_HOSTILE_FIELDS)
        what = f"field {k} = {fields[k][:12]!r}"
    elif op == 4:  # time of day or date absurd: a year ahead, hour 25, leap second, far past
        if fields[0][2:] in ("GGA", "RMC", "GST"):
            if fields[0][2:] == "RMC" and rng.random() < 0.5:
                fields[9] = rng.choice(("010127", "020126", "311225", "311299", "290223", "000000", "320126",
                                        "010180", "010136"))
            else:
                fields[1] = rng.choice(("250000.00", "235960.00", "000000.00", "120000", "1", "12345.6",
                                        "235959.999999", "-10000.00"))
        else:
            fields[1] = rng.choice(_HOSTILE_FIELDS)
        what = "time/date"
    elif op == 5:  # checksum wrong, missing, lower case, star gone
        tail = rng.choice(("*00", "", "*", "*zz", "*" + s[-2:].lower(), s[-3:] + s[-2:]))
        return (("$" + body + tail) + "\r\n").encode(), f"checksum {tail!r}"
    elif op == 6:  # encodings: latin-1, UTF-8, NUL, UTF-16, BOM
        raw = (s + "\r\n").encode()
        enc = rng.randrange(5)
        if enc == 0:
            raw = raw.replace(b",", b",\xe9", 1)
        elif enc == 1:
            raw = raw.replace(b",", ",\u00b0".encode(), 1)
        elif enc == 2:
            i = rng.randrange(len(raw))
            raw = raw[:i] + b"\0" + raw[i:]
        elif enc == 3:
            raw = (s + "\r\n").encode("utf-16")
        else:
            raw = b"\xef\xbb\xbf" + raw
        return raw, f"encoding {enc}"
    elif op == 7:  # line endings: CR only, LF CR, none, CR in the middle, two on one line
        end = rng.randrange(5)
        if end == 0:
            return (s + "\r").encode(), "CR only"
        if end == 1:
            return (s + "\n\r").encode(), "LF CR"
        if end == 2:
            return s.encode(), "no line end"
        if end == 3:
            i = rng.randrange(1, len(s))
            return (s[:i] + "\r" + s[i:] + "\r\n").encode(), "CR inside"
        return (s + s + "\r\n").encode(), "two sentences on one line"
    elif op == 8:  # truncated
        i = rng.randrange(1, len(s))
        return (s[:i] + "\r\n").encode(), f"cut at {i}"
    elif op == 9:  # very long
        fields.append("9" * rng.choice((100, 1000, 100000)))
        what = "very long"
    elif op == 10:  # extra fields
        for _ in range(rng.randrange(1, 40)):
            fields.insert(rng.randrange(1, len(fields) + 1), rng.choice(_HOSTILE_FIELDS))
        what = "extra fields"
    elif op == 11:  # talker or type changed
        fields[0] = rng.choice(("XXGGA", "GPGGX", "GNRMC", "GP", "GPGGAA", "gpgga", "GLGST", "BDHDT"))
        what = f"address {fields[0]}"
    elif op == 12:  # random bytes
        return rng.randbytes(rng.randrange(1, 120)) + b"\r\n", "random bytes"
    else:  # hemisphere or status letters wrong
        k = rng.randrange(1, len(fields))
        fields[k] = rng.choice(("X", "n", "NS", "A", "V", "W", "E", "T"))
        what = f"field {k} letter"
    body = ",".join(fields)
    line = _nmea(body) if recheck else "$" + body + s[s.rfind("*"):]
    return (line + "\r\n").encode(), what + ("" if recheck else ", checksum stale")


#: hostile sentences in one NMEA case (in a stream of NMEA_EPOCHS epochs of 5 sentences)
NMEA_PER_CASE = 10
NMEA_EPOCHS = 12


def gen_nmea(seed: int, index: int) -> dict:
    """Case ``index``: NMEA_EPOCHS epochs of valid sentences at 1 Hz, NMEA_PER_CASE sentences of
    epochs 2 and later hostile."""
    rng = _rng(seed, "nmea", index)
    v = rng.uniform(0.0, 30.0)
    track = rng.uniform(0.0, 360.0)
    lines: list[bytes] = []
    targets = set(rng.sample([(e, k) for e in range(2, NMEA_EPOCHS) for k in range(5)], NMEA_PER_CASE))
    whats = []
    for e in range(NMEA_EPOCHS):
        t = T0 + e
        y = v * e * math.cos(math.radians(track))
        x = v * e * math.sin(math.radians(track))
        lat = LAT0 + y / 111320.0
        lon = LON0 + x / (111320.0 * math.cos(math.radians(LAT0)))
        for k, s in enumerate(clean_epoch(t, lat, lon, v, track)):
            if (e, k) in targets:
                raw, what = _mutate_sentence(rng, s)
                lines.append(raw)
                whats.append(f"{e}.{s[3:6]}: {what}")
            else:
                lines.append((s + "\r\n").encode())
    path = "live" if index % 2 == 0 else "replay"
    return {"lines": lines, "what": f"{path}: " + "; ".join(whats), "path": path, "speed": v}


def save_nmea(case: dict, path: Path) -> list[Path]:
    p = path.with_suffix(".nmea")
    p.write_bytes(b"".join(case["lines"]))
    return [p]


def run_nmea(case: dict, env: "Env") -> str:
    import can

    cfg = env.config
    if case["path"] == "live":
        from navd.gnss.nmea import NmeaParser
        from navd.app.pipeline import Pipeline

        parser = NmeaParser(uere_m=cfg.gnss.uere_m, default_std_m=cfg.gnss.default_std_m, source="nmea")
        pipe = Pipeline(cfg, gnss_expected=True, defer_controls=True)
        n = 0
        frames = iter(_nmea_frames(case["speed"]))
        nxt = next(frames)
        # a serial port hands over what it read: lines split at LF, as the source reads them;
        # the car's frames between them
        blob = b"".join(case["lines"])
        for k, line in enumerate(blob.split(b"\n")):
            t_arr = T0 + 0.2 * k
            while nxt is not None and nxt[0] < t_arr:
                pipe.on_frame(can.Message(timestamp=nxt[0], arbitration_id=nxt[1], is_extended_id=False,
                                          data=nxt[2], check=False))
                nxt = next(frames, None)
            for fix in parser.feed_line(line, t_arr):
                pipe.on_fix(fix, fix.extra.get("raw"))
                n += 1
        for fix in parser.flush():
            pipe.on_fix(fix, fix.extra.get("raw"))
            n += 1
        return f"{n} fixes, {parser.dropped} dropped"
    from navd.replay.inputs import read_nmea
    from navd.replay.run import run_events

    p = env.tmp / "case.nmea"
    p.write_bytes(b"".join(case["lines"]))
    fixes = read_nmea(p, cfg)
    rows = [(t, cid, False, 8, data.hex(), "vcan0", False, False) for t, cid, data in _nmea_frames(case["speed"])]
    res = run_events(cfg, rows, fixes, None, log_process=False)
    return f"{res.fixes} fixes, {res.states} states"


def _nmea_frames(speed: float) -> list[tuple[float, int, bytes]]:
    """The car's steer and wheel frames at 10 Hz beside an NMEA case: straight on at ``speed``."""
    out = []
    for k in range(NMEA_EPOCHS * 10):
        t = T0 + 0.1 * k
        out.append((t + 0.001, STEER_ID, bytes(steer_frame(k, STEER_OFFSET_DEG))))
        out.append((t + 0.002, WHEELS_ID, bytes(wheels_frame(k, [speed * 3.6] * 4))))
    return out


# =============================================================================================
# config: fuzzed YAML through navd check-config
# =============================================================================================

#: YAML scalars put in place of a value (PyYAML's floats need a dot: "1e308" is a string,
#: "1.0e+308" a float; both are here)
_HOSTILE_VALUES = (".inf", "-.inf", ".nan", "1.0e+308", "-1.0e+308", "1.0e-300", "1.0e-12", "1.0e+400",
                   "1e308", "0", "-1", "-0.0", "0.0", "4.9e-324",
                   "18446744073709551617", "1" + "0" * 400, "abc", "true", "null", "[]", "{}", "[1, 2]",
                   "{a: 1}", "'\\x1b[31mred'", "\"\\e[2J\"", "0x6A0", "1_000", "2026-01-01", "!!binary aGk=",
                   "!!python/object:os.system x", "'" + "x" * 100000 + "'", "~", "*undefined_alias")


def _yaml_paths(tree, prefix=()):
    """Every (path, value) of a YAML tree's leaves and mappings."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield prefix + (k,), v
            yield from _yaml_paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield prefix + (i,), v
            yield from _yaml_paths(v, prefix + (i,))


def _set(tree, path, value):
    for k in path[:-1]:
        tree = tree[k]
    if value is _DELETE:
        del tree[path[-1]]
    else:
        tree[path[-1]] = value


_DELETE = object()


def base_config_tree() -> dict:
    """config/navd.yaml with the car profile inline and its DBC as an absolute path."""
    import yaml

    tree = yaml.safe_load(CONFIG.read_text())
    car = yaml.safe_load(CAR.read_text())["car"]
    car["dbc"] = str((CAR.parent / car["dbc"]).resolve())
    tree["car"] = car
    tree["log"]["dir"] = "log"
    tree["state_dir"] = "state"
    return tree


def _laughs(depth: int) -> str:
    """A flow sequence of ``depth`` anchored levels, each nine aliases of the one before: a few
    hundred bytes of YAML that stand for 9^depth strings."""
    levels = ['&a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for k in range(1, depth):
        levels.append(f"&a{k} [" + ",".join([f"*a{k - 1}"] * 9) + "]")
    return "[" + ", ".join(levels) + "]"


def gen_config(seed: int, index: int) -> dict:
    """Case ``index``: the YAML text of a hostile config (bytes) and what was done."""
    import yaml

    rng = _rng(seed, "config", index)
    tree = base_config_tree()
    op = rng.randrange(12)
    if op <= 4:  # a value made hostile (types, huge, non-finite, strings, tags), 1-3 times
        paths = [p for p, _ in _yaml_paths(tree)]
        whats = []
        marks = {}
        for j in range(rng.randrange(1, 4)):
            p = rng.choice(paths)
            token = f"__FUZZ{j}__"
            val = rng.choice(_HOSTILE_VALUES)
            try:
                _set(tree, p, token)
            except (KeyError, IndexError, TypeError):
                continue
            marks[token] = val
            whats.append(f"{'.'.join(map(str, p))} = {val[:24]}")
        text = yaml.safe_dump(tree, sort_keys=False)
        for token, val in marks.items():
            text = text.replace(token, val)
        return {"yaml": text.encode(), "what": "; ".join(whats)}
    if op == 5:  # a key deleted, or an unknown key added
        paths = [p for p, _ in _yaml_paths(tree) if not isinstance(p[-1], int)]
        p = rng.choice(paths)
        if rng.random() < 0.5:
            _set(tree, p, _DELETE)
            what = f"deleted {'.'.join(map(str, p))}"
        else:
            parent = p[:-1]
            name = str(p[-1]) + rng.choice(("_x", "s", "")) if rng.random() < 0.7 else "zz_unknown"
            node = tree
            for k in parent:
                node = node[k]
            if isinstance(node, dict):
                node[name if name not in node else name + "_2"] = 1
            what = f"unknown key under {'.'.join(map(str, parent)) or 'top'}"
        return {"yaml": yaml.safe_dump(tree, sort_keys=False).encode(), "what": what}
    text = yaml.safe_dump(tree, sort_keys=False)
    if op == 6:  # aliases: a billion laughs under a key
        depth = rng.randrange(2, 10)
        key = rng.choice(("mass", "q_pos", "ratio", "state_hz", "uere_m", "channel", "max_step_s"))
        return {"yaml": text.replace(f"{key}: ", f"{key}: {_laughs(depth)} #", 1).encode(),
                "what": f"billion laughs 9^{depth} under {key}"}
    if op == 7:  # deep nesting
        n = rng.choice((50, 1000, 10000, 100000))
        k = rng.randrange(3)
        nest = "[" * n + "]" * n if k == 0 else "{a: " * n + "1" + "}" * n if k == 1 else "- " * min(n, 5000) + "1"
        key = rng.choice(("mass", "q_pos", "channel", "max_step_s"))
        return {"yaml": text.replace(f"{key}: ", f"{key}: {nest} #", 1).encode() if k < 2 else
                (text + f"\ndeep:\n  {nest}\n").encode(), "what": f"nesting {n} ({k})"}
    if op == 8:  # big file
        mb = rng.choice((1, 4, 16))
        pad = rng.choice(("comment", "string"))
        if pad == "comment":
            blob = ("#" + "x" * 1023 + "\n") * (mb * 1024)
            return {"yaml": (text + blob).encode(), "what": f"{mb} MB of comments"}
        return {"yaml": text.replace("name: ", "name: " + "x" * (mb << 20) + " #", 1).encode(),
                "what": f"{mb} MB car name"}
    if op == 9:  # bytes: non-UTF-8, BOM, NUL, tabs, CR only
        raw = text.encode()
        k = rng.randrange(6)
        if k == 0:
            i = rng.randrange(len(raw))
            raw = raw[:i] + b"\xff\xfe" + raw[i:]
        elif k == 1:
            raw = b"\xef\xbb\xbf" + raw
        elif k == 2:
            raw = raw.replace(b"\n", b"\0\n", 1)
        elif k == 3:
            raw = raw.replace(b"  ", b"\t", 3)
        elif k == 4:
            raw = raw.replace(b"\n", b"\r")
        else:
            raw = text.encode("utf-16")
        return {"yaml": raw, "what": f"bytes {k}"}
    if op == 10:  # truncated, empty, top level not a mapping, duplicate key
        k = rng.randrange(5)
        if k == 0:
            i = rng.randrange(len(text))
            return {"yaml": text[:i].encode(), "what": f"cut at {i}"}
        if k == 1:
            return {"yaml": b"", "what": "empty"}
        if k == 2:
            return {"yaml": rng.choice((b"- 1\n- 2\n", b"42\n", b"'car'\n", b"null\n")), "what": "top level"}
        if k == 3:
            return {"yaml": (text + "\ncan:\n  channel: can1\n").encode(), "what": "duplicate key"}
        return {"yaml": text.replace("car:", "? [car]\n: 1\ncar:", 1).encode(), "what": "complex key"}
    # op 11: the car (or a DBC) as another file: missing, a directory, /dev/zero, a FIFO, a config
    k = rng.randrange(5)
    target = ("does-not-exist.yaml", ".", "/dev/zero", "@FIFO@", "@SELF@")[k]
    if rng.random() < 0.5:
        tree["car"] = target
        what = f"car: {target}"
    else:
        tree["car"]["dbc"] = target
        what = f"car.dbc: {target}"
    return {"yaml": yaml.safe_dump(tree, sort_keys=False).encode(), "what": what}


def save_config(case: dict, path: Path) -> list[Path]:
    """The YAML as the case ran it: a FIFO of its own beside it where it names one."""
    p = path.with_suffix(".yaml")
    data = case["yaml"].replace(b"@SELF@", p.name.encode())
    out = [p]
    if b"@FIFO@" in data:
        fifo = path.with_suffix(".fifo")
        if not fifo.exists():
            os.mkfifo(fifo)
        data = data.replace(b"@FIFO@", fifo.name.encode())
        out.append(fifo)
    p.write_bytes(data)
    return out


def _materialise_config(case: dict, env: "Env") -> Path:
    d = env.tmp / "config-case"
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    p = d / "navd.yaml"
    data = case["yaml"]
    if b"@FIFO@" in data:
        os.mkfifo(d / "fifo")
        data = data.replace(b"@FIFO@", b"fifo")
    p.write_bytes(data.replace(b"@SELF@", b"navd.yaml"))
    return p


def run_config(case: dict, env: "Env") -> str:
    p = _materialise_config(case, env)
    if case.get("subprocess"):
        rc, err = _subprocess([sys.executable, "-m", "navd", "check-config", str(p)], env)
        verdict = _verdict("check-config", rc, err)
    else:
        verdict = _cli(["check-config", str(p)])
    if verdict[0] != "result":
        raise Verdict(*verdict)
    # a config that navd accepts must also run: a 3 s drive through the replay
    from navd.config import load_config
    from navd.replay.run import run_events

    cfg = load_config(p)
    drive = clean_drive(_rng(0, "config-drive", 0), 3.0, 10.0)
    rows = [(t, cid, False, 8, bytes(d).hex(), "vcan0", False, False) for t, cid, d in drive.frames]
    fixes = [(f.t + 0.1, f, None) for f in (_fix(*x) for x in drive.fixes)]
    res = run_events(cfg, rows, fixes, None, log_process=False)
    return f"accepted, {res.states} states in a 3 s drive"


# =============================================================================================
# mcap: fuzzed logs through navd review --summary and navd replay
# =============================================================================================


def make_base_log(out_dir: Path) -> Path:
    """A 6 s drive (the kinematic drive's frames as candump, its fixes as NMEA, plus frames of
    ids navd ignores) replayed by ``navd replay --config config/navd.yaml``: a real navd log."""
    from navd import cli

    out_dir.mkdir(parents=True, exist_ok=True)
    drive = clean_drive(random.Random("navd-fault/base-log"), 6.0, 5.0)
    frames = [(t, cid, False, False, False, bytes(d)) for t, cid, d in drive.frames]
    frames += [(T0 + 0.02 * k + 0.003, 0x1C4, False, False, False, bytes(8)) for k in range(300)]
    frames.sort(key=lambda f: f[0])
    (out_dir / "base.log").write_text(_candump(frames))
    (out_dir / "base.nmea").write_text(_nmea_of_fixes(drive.fixes))
    base = out_dir / "base.mcap"
    with _quiet():
        rc = cli.main(["replay", "--config", str(CONFIG), "--can", str(out_dir / "base.log"), "--gnss",
                       str(out_dir / "base.nmea"), "--out", str(base), "--no-progress", "--one-process"])
    if rc != 0:
        raise SystemExit(f"fault_campaign: the base log could not be written (exit {rc})")
    return base


def _records(blob: bytes):
    """The top-level records of an MCAP file: (offset, opcode, content start, content end)."""
    out = []
    i = 8
    while i + 9 <= len(blob) - 8:
        op = blob[i]
        (n,) = struct.unpack_from("<Q", blob, i + 1)
        if i + 9 + n > len(blob):
            break
        out.append((i, op, i + 9, i + 9 + n))
        i += 9 + n
    return out


def _zstd_bomb(size: int) -> bytes:
    import zstandard

    c = zstandard.ZstdCompressor(level=1)
    obj = c.compressobj(size=size)
    zeros = bytes(1 << 24)
    parts = []
    left = size
    while left > 0:
        n = min(left, len(zeros))
        parts.append(obj.compress(zeros[:n]))
        left -= n
    parts.append(obj.flush())
    return b"".join(parts)


def _chunk_with(content: bytes, records: bytes, *, size: int | None = None, crc: int | None = None,
                compression: str | None = None) -> bytes:
    """A chunk record's content with its records (and header fields) replaced."""
    start, end, usize, ucrc = struct.unpack_from("<QQQI", content, 0)
    (clen,) = struct.unpack_from("<I", content, 28)
    comp = content[32: 32 + clen].decode()
    comp = comp if compression is None else compression
    usize = usize if size is None else size
    ucrc = ucrc if crc is None else crc
    c = comp.encode()
    return struct.pack("<QQQI", start, end, usize, ucrc) + struct.pack("<I", len(c)) + c + \
        struct.pack("<Q", len(records)) + records


def _rewrite(base: Path, rng: random.Random, op: int) -> tuple[bytes, str]:
    """The base log written again with the mcap library's Writer, one thing changed."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    with open(base, "rb") as f:
        recs = list(StreamReader(f, validate_crcs=True).records)
    schemas = [r for r in recs if isinstance(r, Schema)]
    channels = {r.id: r for r in recs if isinstance(r, Channel)}
    msgs = [r for r in recs if isinstance(r, Message)]
    atts = [r for r in recs if isinstance(r, Attachment)]
    metas = [r for r in recs if isinstance(r, Metadata)]
    topics = sorted({c.topic for c in channels.values()})
    what = ""
    data_of = {}  # message index -> new data
    time_of = {}  # message index -> new log time
    if op == 0:  # message JSON: a whole message replaced
        topic = rng.choice(topics)
        idx = [i for i, m in enumerate(msgs) if channels[m.channel_id].topic == topic]
        k = rng.choice(idx)
        new = rng.choice((b"{}", b"[]", b"null", b'"state"', b"1e308", b"{bad json", b"", b"\xff\xfe",
                          b"[" * 100000 + b"]" * 100000, b"1" * 5000, rng.randbytes(40),
                          json.dumps({"n": 2**70}).encode()))
        data_of[k] = new
        what = f"{topic} message {k} = {new[:16]!r}"
    elif op == 1:  # message JSON: one field hostile, or deleted, in 1..5 messages of a topic
        topic = rng.choice(topics)
        idx = [i for i, m in enumerate(msgs) if channels[m.channel_id].topic == topic]
        val = rng.choice((None, "abc", "", 1e308, -1e308, "NaN", "Infinity", [], {}, True, 2**70,
                          "\x1b[31m", -1, 0, "\u202e", [1e308], ["zz"], "DELETE"))
        for k in rng.sample(idx, min(len(idx), rng.randrange(1, 6))):
            try:
                obj = json.loads(msgs[k].data)
            except ValueError:
                continue
            if isinstance(obj, dict) and obj:
                key = rng.choice(sorted(obj))
                if val == "DELETE":
                    del obj[key]
                elif isinstance(obj[key], list) and obj[key] and rng.random() < 0.6:
                    obj[key][rng.randrange(len(obj[key]))] = val  # one column entry of a batch
                else:
                    obj[key] = val
                text = json.dumps(obj)
                if val in ("NaN", "Infinity"):
                    text = text.replace(f'"{val}"', val)
                data_of[k] = text.encode()
                what = f"{topic}: {key} = {str(val)[:12]!r}"
    elif op == 2:  # times: one /can/rx batch or /gnss/input fix far away, or log times hostile
        k = rng.randrange(3)
        topic = ("/can/rx", "/gnss/input", None)[k]
        if topic is not None:
            idx = [i for i, m in enumerate(msgs) if channels[m.channel_id].topic == topic]
            j = rng.choice(idx)
            obj = json.loads(msgs[j].data)
            dt = rng.choice((1e5, 1e6, 1e8, -1e8, 3.2e7, -3600.0))
            if topic == "/can/rx":
                obj["t"] = [t + dt for t in obj["t"]]
            else:
                obj["t"] = obj["t"] + dt
                if isinstance(obj.get("extra"), dict) and "t_arrival" in obj["extra"]:
                    obj["extra"]["t_arrival"] += dt
            data_of[j] = json.dumps(obj).encode()
            what = f"{topic} message {j} time {dt:+g} s"
        else:
            j = rng.randrange(len(msgs))
            time_of[j] = rng.choice((0, 2**63 - 1, 2**64 - 1, 1))
            what = f"log time of message {j} = {time_of[j]}"
    elif op == 3:  # attachments
        k = rng.randrange(7)
        a = rng.choice(atts)
        i = atts.index(a)
        if k == 0:
            cfg_att = next((x for x in atts if x.name.startswith("config/")), a)
            i = atts.index(cfg_att)
            key = rng.choice(("mass: ", "q_pos: ", "state_hz: ", "channel: "))
            text = cfg_att.data.decode().replace(key, key + _laughs(9) + " #", 1)
            atts[i] = _att(cfg_att, data=text.encode())
            what = f"billion laughs under {key.strip()} in {cfg_att.name}"
        elif k == 1:
            atts[i] = _att(a, name=rng.choice(("../../escape.yaml", "/etc/passwd", "\x1b[2Jconfig/navd.yaml",
                                                "", "config/" + "x" * 5000, "car_dbc/\x00nul.dbc")))
            what = f"attachment name {atts[i].name[:20]!r}"
        elif k == 2:
            del atts[i]
            what = f"attachment {a.name} dropped"
        elif k == 3:
            atts[i] = _att(a, data=rng.randbytes(rng.randrange(0, 2000)))
            what = f"attachment {a.name} random bytes"
        elif k == 4:
            atts[i] = _att(a, data=a.data[: rng.randrange(len(a.data) + 1)])
            what = f"attachment {a.name} cut"
        elif k == 5:
            atts[i] = _att(a, data=a.data.replace(b"1500.0", rng.choice((b".inf", b"1e-300", b"abc", b"-1")), 1)
                           .replace(b"0.05", rng.choice((b"1e-12", b".nan", b"0")), 1))
            what = f"attachment {a.name} values"
        else:
            atts.append(_att(a, name="config/second.yaml", data=b"car: {}\n"))
            what = "a second config attachment"
    elif op == 4:  # metadata
        m = rng.choice(metas)
        i = metas.index(m)
        md = dict(m.metadata)
        key = rng.choice(sorted(md) + ["\x1b[31mkey"])
        md[key] = rng.choice(("\x1b[2J\x1b[31mred", "x" * 100000, "", "\u202eevil", "\x00", "../.."))
        metas[i] = Metadata(name=m.name, metadata=md)
        what = f"metadata {key[:12]!r}"
    else:  # op 5: messages of one topic dropped, or duplicated, or reversed
        topic = rng.choice(topics)
        k = rng.randrange(3)
        keep = []
        for i, m in enumerate(msgs):
            if channels[m.channel_id].topic == topic and k == 0:
                continue
            keep.append(i)
            if channels[m.channel_id].topic == topic and k == 1:
                keep.append(i)
        if k == 2:
            sel = [i for i in keep if channels[msgs[i].channel_id].topic == topic]
            rev = iter(reversed(sel))
            keep = [next(rev) if channels[msgs[i].channel_id].topic == topic else i for i in keep]
        what = f"{topic} {('dropped', 'doubled', 'reversed')[k]}"
        msgs = [msgs[i] for i in keep]
        data_of = {}
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    w.start(profile="", library="navd")
    sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in schemas}
    cid = {c.id: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), dict(c.metadata))
           for c in channels.values()}
    for i, m in enumerate(msgs):
        lt = time_of.get(i, m.log_time)
        w.add_message(cid[m.channel_id], lt, data_of.get(i, m.data), m.publish_time if i not in time_of else lt,
                      m.sequence)
    for a in atts:
        w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    for m in metas:
        w.add_metadata(m.name, dict(m.metadata))
    w.finish()
    return buf.getvalue(), what


def _att(a, name=None, data=None):
    from mcap.records import Attachment

    return Attachment(log_time=a.log_time, create_time=a.create_time, name=a.name if name is None else name,
                      media_type=a.media_type, data=a.data if data is None else data)


def gen_mcap(seed: int, index: int, base: Path) -> dict:
    """Case ``index``: the bytes of a hostile log made from ``base``."""
    rng = _rng(seed, "mcap", index)
    blob = base.read_bytes()
    op = rng.randrange(10)
    if op == 0:  # byte flips
        b = bytearray(blob)
        n = rng.choice((1, 2, 8, 64))
        for _ in range(n):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return {"mcap": bytes(b), "what": f"{n} bits flipped"}
    if op == 1:  # truncation
        i = rng.randrange(len(blob))
        return {"mcap": blob[:i], "what": f"cut at {i} of {len(blob)}"}
    if op in (2, 3):  # chunk tampering
        recs = [r for r in _records(blob) if r[1] == 0x06]
        off, _, a, e = rng.choice(recs)
        content = blob[a:e]
        k = rng.randrange(7)
        if k == 0:  # a zstd bomb: a few kB that claim and hold 3 GB
            new = _chunk_with(content, _bomb(), size=3 << 30, crc=0)
            what = "chunk holds a 3 GB zstd bomb"
        elif k == 1:
            new = _chunk_with(content, content[-rng.randrange(1, 200):], crc=0)
            what = "chunk records cut"
        elif k == 2:
            new = _chunk_with(content, content[48:], size=rng.choice((0, 1, 2**40, 2**64 - 1)))
            what = "chunk uncompressed size"
        elif k == 3:
            new = _chunk_with(content, content[48:], compression=rng.choice(("lz4", "bogus", "", "\x1b[31m")))
            what = "chunk compression name"
        elif k == 4:
            new = _chunk_with(content, rng.randbytes(rng.randrange(10, 5000)), crc=0)
            what = "chunk records random"
        elif k == 5:
            new = _chunk_with(content, content[48:], crc=rng.randrange(1, 2**32))
            what = "chunk crc wrong"
        else:  # the chunk's records decompressed, one inner record's length field huge
            import zstandard

            (clen,) = struct.unpack_from("<I", content, 28)
            recs_data = content[32 + clen + 8:]
            try:
                raw = bytearray(zstandard.ZstdDecompressor().decompress(recs_data))
            except zstandard.ZstdError:
                raw = bytearray(recs_data)
            j = 0
            hits = []
            while j + 9 <= len(raw):
                (n,) = struct.unpack_from("<Q", raw, j + 1)
                hits.append(j)
                j += 9 + n
            j = rng.choice(hits) if hits else 0
            if j + 9 <= len(raw):
                struct.pack_into("<Q", raw, j + 1, rng.choice((2**63, 2**32, 10**9)))
            new = _chunk_with(content, zstandard.ZstdCompressor(level=1).compress(bytes(raw)), size=len(raw), crc=0)
            what = "inner record length huge"
        rec = bytes([0x06]) + struct.pack("<Q", len(new)) + new
        return {"mcap": blob[:off] + rec + blob[e:], "what": what}
    data, what = _rewrite(base, rng, op - 4)
    return {"mcap": data, "what": what}


_BOMB: bytes | None = None


def _bomb() -> bytes:
    global _BOMB
    if _BOMB is None:
        _BOMB = _zstd_bomb(3 << 30)
    return _BOMB


def save_mcap(case: dict, path: Path) -> list[Path]:
    p = path.with_suffix(".mcap")
    p.write_bytes(case["mcap"])
    return [p]


def run_mcap(case: dict, env: "Env") -> str:
    p = env.tmp / "case.mcap"
    out = env.tmp / "case-replay.mcap"
    p.write_bytes(case["mcap"])
    notes = []
    for argv in (["review", str(p), "--summary"], ["replay", str(p), "--out", str(out), "--no-progress"]):
        if out.exists():
            out.unlink()
        if case.get("subprocess"):
            rc, err = _subprocess([sys.executable, "-m", "navd"] + argv, env)
            v = _verdict(argv[0], rc, err)
        else:
            v = _cli(argv)
        if v[0] in FAILURES:
            raise Verdict(*v)
        notes.append(f"{argv[0]}: {v[0]}" + (f" ({v[1]})" if v[0] != "result" else ""))
    if all(n.endswith("result") for n in notes):
        return "; ".join(notes)
    raise Verdict("clear-error", "; ".join(notes))


# =============================================================================================
# probe: cases that fail on purpose (the classifier's own test)
# =============================================================================================


PROBES = ("result", "clear-error", "traceback", "hang", "over-memory", "exit-no-error", "cli-traceback",
          "cli-clear", "crash", "cli-hang")


def gen_probe(seed: int, index: int) -> dict:
    return {"do": PROBES[index % len(PROBES)], "what": PROBES[index % len(PROBES)]}


def run_probe(case: dict, env: "Env") -> str:
    do = case["do"]
    if do == "result":
        return "fine"
    if do == "clear-error":
        from navd.errors import InputError

        raise InputError("probe: a clear error")
    if do == "traceback":
        return str({}["no such key"])
    if do == "hang":  # busy: the CPU limit; "cli-hang" waits: the wall-time limit
        while True:
            pass
    if do == "over-memory":
        return str(len(bytearray(MEM_LIMIT * 2)))  # past the worker's address-space limit
    if do == "crash":  # the worker itself dies (a segfault in compiled code would)
        os.kill(os.getpid(), signal.SIGSEGV)
    code = {"exit-no-error": "import sys; sys.exit(3)",
            "cli-traceback": "raise ValueError('probe')",
            "cli-clear": "import sys; print('error: probe: bad', file=sys.stderr); sys.exit(78)",
            "cli-hang": "import time; time.sleep(3600)"}[do]
    rc, err = _subprocess([sys.executable, "-c", code], env)
    v = _verdict("probe", rc, err)
    if v[0] == "result":
        return v[1]
    raise Verdict(*v)


# =============================================================================================
# Classification
# =============================================================================================


#: the traceback of the last case that ended with one in this process (``--case`` prints it)
LAST_TRACEBACK = ""


class Verdict(Exception):
    """A case's outcome other than an exception of its own (CLI exit statuses, subprocesses)."""

    def __init__(self, outcome: str, detail: str):
        super().__init__(detail)
        self.outcome = outcome
        self.detail = detail


@contextlib.contextmanager
def _quiet():
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        yield out, err


def _cli(argv: list[str]) -> tuple[str, str]:
    """``navd ARGV`` in this process (``navd.cli.main``): (outcome, detail)."""
    from navd import cli

    from navd.textsafe import printable

    with _quiet() as (_, err):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 2
        except MemoryError:
            return "over-memory", f"{argv[0]}: MemoryError"
        except Exception as exc:  # noqa: BLE001 - what navd.cli.main let through: a traceback
            global LAST_TRACEBACK
            LAST_TRACEBACK = traceback.format_exc()
            return "traceback", f"{argv[0]}: {type(exc).__name__}: {printable(str(exc), 160)} [{_where(exc)}]"
    return _verdict(argv[0], rc, err.getvalue())


def _verdict(cmd: str, rc: int, stderr: str) -> tuple[str, str]:
    """An exit status and stderr as an outcome: 0 result; a sysexits status with an ``error:``
    line a clear error; a MemoryError or SIGKILL over-memory; anything else a traceback."""
    from navd.textsafe import printable

    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    if rc == 0 and "Traceback (most recent call last)" not in stderr:
        return "result", f"{cmd}: exit 0"
    if "MemoryError" in stderr or rc in (-signal.SIGKILL, 128 + signal.SIGKILL):
        return "over-memory", f"{cmd}: exit {rc}: {printable(last, 160)}"
    errs = [ln for ln in lines if ln.startswith("error: ")]
    if rc in CLEAR_EXITS and errs and "Traceback (most recent call last)" not in stderr:
        return "clear-error", f"{cmd}: exit {rc}: {printable(errs[-1], 160)}"
    if "Traceback (most recent call last)" in stderr:
        at = [k for k, ln in enumerate(lines) if ln.strip().startswith('File "')]
        frames = [lines[k].strip() for k in at]
        inside = [f for f in frames if "/navd/" in f] or frames
        where = ""
        if inside:  # File "/x/navd/review.py", line 174, in load
            f = inside[-1]
            path, _, rest = f[6:].partition('", line ')
            path = path[path.rfind("/navd/") + 1:] if "/navd/" in path else Path(path).name
            line, _, func = rest.partition(", in ")
            where = f" [{path}:{line} in {func}]"
        # the exception's own line: the first after the last frame that is not indented (its
        # message may go on over more lines)
        after = [ln for ln in lines[(at[-1] + 1) if at else 0:] if not ln.startswith(" ")]
        name, _, msg = (after[0] if after else last).partition(": ")
        return "traceback", f"{cmd}: {name.rsplit('.', 1)[-1]}: {printable(msg, 160)}{where}"
    return "traceback", f"{cmd}: exit {rc} without an error: line: {printable(last, 160)}"


def _subprocess(argv: list[str], env: "Env") -> tuple[int, str]:
    """A command under the worker's memory limit and 0.8 of the case's time limits (CPU, and
    wall time for a command that waits): over either is a hang."""
    cpu = max(1, int(env.timeout * 0.8))

    def limits():
        resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT, MEM_LIMIT))
        resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 60))  # SIGXCPU at the soft limit

    name = f"navd {argv[3]}" if argv[1:3] == ["-m", "navd"] else f"{Path(argv[0]).name} {argv[1]}"
    try:
        p = subprocess.run(argv, cwd=env.tmp, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, timeout=env.timeout * WALL_FACTOR * 0.8, preexec_fn=limits,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, start_new_session=True)
    except subprocess.TimeoutExpired as exc:
        raise Verdict("hang", f"{name}: over {exc.timeout:.0f} s of wall time (a subprocess)") from None
    if p.returncode == -signal.SIGXCPU:
        raise Verdict("hang", f"{name}: over {cpu} s of CPU (a subprocess)")
    return p.returncode, p.stderr.decode("utf-8", "replace")


def _where(exc: BaseException) -> str:
    """The innermost frame of a traceback inside navd (else the innermost), as file:line."""
    tb = traceback.extract_tb(exc.__traceback__)
    inside = [f for f in tb if "/navd/" in f.filename.replace(os.sep, "/")]
    f = (inside or tb or [None])[-1]
    if f is None:
        return "?"
    name = f.filename.replace(os.sep, "/")
    name = name[name.rfind("/navd/") + 1:] if "/navd/" in name else Path(name).name
    return f"{name}:{f.lineno} in {f.name}"


def classify(run, case, env) -> tuple[str, str]:
    """Run one case in this process: (outcome, detail)."""
    from navd.errors import NavdError
    from navd.textsafe import printable

    try:
        return "result", run(case, env)
    except Verdict as v:
        return v.outcome, v.detail
    except MemoryError:
        return "over-memory", "MemoryError"
    except NavdError as exc:
        return "clear-error", f"{type(exc).__name__}: {printable(str(exc), 160)}"
    except Exception as exc:  # noqa: BLE001 - the point: anything else is a traceback
        global LAST_TRACEBACK
        LAST_TRACEBACK = traceback.format_exc()
        return "traceback", f"{type(exc).__name__}: {printable(str(exc), 160)} [{_where(exc)}]"


# =============================================================================================
# Workers
# =============================================================================================

GEN = {"can": gen_can, "nmea": gen_nmea, "config": gen_config, "mcap": gen_mcap, "probe": gen_probe}
RUN = {"can": run_can, "nmea": run_nmea, "config": run_config, "mcap": run_mcap, "probe": run_probe}
SAVE = {"can": save_can, "nmea": save_nmea, "config": save_config, "mcap": save_mcap}


@dataclass
class Env:
    tmp: Path
    timeout: float
    base: Path | None = None
    _config: object = None

    @property
    def config(self):
        if self._config is None:
            from navd.config import load_config

            self._config = load_config(CONFIG)
        return self._config


def make_case(kind: str, seed: int, index: int, base: Path | None) -> dict:
    case = GEN[kind](seed, index, base) if kind == "mcap" else GEN[kind](seed, index)
    if kind in ("config", "mcap") and index % SUBPROCESS_EVERY == SUBPROCESS_EVERY - 1:
        case["subprocess"] = True
    return case


def worker_main(kind: str, seed: int, start: int, end: int, base: str | None, timeout: float) -> int:
    """Run cases start..end-1 of a kind, one JSON line each on fd 3's stream (the protocol):
    ``{"begin": i}`` before a case, ``{"i": i, "o": outcome, "d": detail}`` after it. Exits
    after an over-memory (the heap may be left in pieces); the parent starts another."""
    resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT, MEM_LIMIT))
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # what the code under test prints does not mix with the protocol
    import logging

    logging.getLogger().addHandler(logging.NullHandler())
    logging.getLogger().setLevel(logging.CRITICAL)
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 1000))
    with tempfile.TemporaryDirectory(prefix="navd-fault-") as tmp:
        env = Env(Path(tmp), timeout, Path(base) if base else None)
        if kind in ("can", "nmea", "config", "mcap"):
            env.config  # noqa: B018 - load it (and numba's kernels) before the first case's clock
            import navd.app.pipeline  # noqa: F401
            import navd.replay.run  # noqa: F401 - loaded before the first case's clock too
            from navd.app.pipeline import Pipeline

            Pipeline(env.config)
        proto.write(json.dumps({"ready": True}) + "\n")
        for i in range(start, end):
            proto.write(json.dumps({"begin": i}) + "\n")
            try:
                case = make_case(kind, seed, i, env.base)
                outcome, detail = classify(RUN[kind], case, env)
            except MemoryError:
                outcome, detail = "over-memory", "MemoryError"
            proto.write(json.dumps({"i": i, "o": outcome, "d": detail}) + "\n")
            if outcome == "over-memory":
                return 0
    return 0


def _cpu_s(pid: int) -> float:
    """CPU seconds of process ``pid`` and of its children it has waited for (/proc)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except OSError:
        return 0.0
    return sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")


@dataclass
class Batch:
    kind: str
    start: int
    end: int


class Campaign:
    """Batches of cases to worker subprocesses, ``jobs`` at a time; the results per kind."""

    def __init__(self, seed: int, jobs: int, base: Path | None, save: Path | None, progress: bool = True,
                 timeouts: dict | None = None):
        self.seed = seed
        self.jobs = jobs
        self.base = base
        self.save = save
        self.progress = progress
        self.timeouts = {k: v["timeout"] for k, v in KINDS.items()} | {"probe": 3.0} | (timeouts or {})
        self.counts: dict[str, Counter] = {}
        self.totals: dict[str, int] = {}
        self.failures: list[tuple[str, int, str, str, str]] = []  # kind, index, outcome, detail, input
        self.notes: dict[str, Counter] = {}
        self._lock = threading.Lock()
        self._last_progress = 0.0
        self.error: BaseException | None = None

    def run(self, plan: dict[str, int], batch: dict[str, int] | None = None) -> None:
        batch = batch or {}
        work: list[Batch] = []
        for kind, n in plan.items():
            self.counts[kind] = Counter()
            self.notes[kind] = Counter()
            self.totals[kind] = n
            size = batch.get(kind) or max(1, {"can": 100, "nmea": 250, "config": 100, "mcap": 25, "probe": len(PROBES)}[kind])
            work += [Batch(kind, a, min(n, a + size)) for a in range(0, n, size)]
        # the slow kinds first, so that the pool ends together
        order = {"mcap": 0, "config": 1, "can": 2, "nmea": 3, "probe": 4}
        work.sort(key=lambda b: (order[b.kind], b.start))
        queue = list(reversed(work))
        threads = [threading.Thread(target=self._drain, args=(queue,)) for _ in range(max(1, self.jobs))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if self.error is not None:
            raise self.error
        self._show(force=True)

    def _drain(self, queue: list[Batch]) -> None:
        try:
            while True:
                with self._lock:
                    if not queue or self.error is not None:
                        return
                    b = queue.pop()
                self._run_batch(b)
        except BaseException as exc:  # noqa: BLE001 - said by run(), in the main thread
            self.error = exc

    def _run_batch(self, b: Batch) -> None:
        i = b.start
        while i < b.end:
            i = self._worker(b.kind, i, b.end)

    def _worker(self, kind: str, start: int, end: int) -> int:
        """One worker subprocess from case ``start``; returns where the next must start."""
        timeout = self.timeouts[kind]
        argv = [sys.executable, str(Path(__file__).resolve()), "--worker", kind, "--seed", str(self.seed),
                "--start", str(start), "--end", str(end), "--timeout", str(timeout)]
        if self.base is not None:
            argv += ["--base", str(self.base)]
        errf = tempfile.TemporaryFile()
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=errf, stdin=subprocess.DEVNULL,
                             start_new_session=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        lines: list[dict] = []
        cond = threading.Condition()
        done = [False]

        def reader():
            for raw in p.stdout:
                try:
                    msg = json.loads(raw)
                except ValueError:
                    continue
                with cond:
                    lines.append(msg)
                    cond.notify()
            with cond:
                done[0] = True
                cond.notify()

        rt = threading.Thread(target=reader, daemon=True)
        rt.start()
        current = None
        nxt = start
        # between cases (start-up: imports, numba's kernels; making a case) a generous limit;
        # a case's own: its CPU time (a machine shared with other work slows a case down but
        # gives it no more CPU), and WALL_FACTOR times that in wall time for a case that waits
        gap_deadline = time.monotonic() + max(180.0, timeout * WALL_FACTOR)
        t_begin = cpu_begin = 0.0
        try:
            while True:
                with cond:
                    if not lines and not done[0]:
                        cond.wait(1.0)
                    batch, lines[:] = list(lines), []
                    finished = done[0]
                for msg in batch:
                    if "begin" in msg:
                        current = msg["begin"]
                        t_begin, cpu_begin = time.monotonic(), _cpu_s(p.pid)
                    elif "i" in msg:
                        self._record(kind, msg["i"], msg["o"], msg["d"])
                        current = None
                        nxt = msg["i"] + 1
                        gap_deadline = time.monotonic() + max(180.0, timeout * WALL_FACTOR)
                if batch:
                    continue
                if finished:
                    try:
                        p.wait(timeout=30.0)  # stdout closed: the worker is exiting
                    except subprocess.TimeoutExpired:
                        pass
                    break
                now = time.monotonic()
                if current is None:
                    if now >= gap_deadline:  # never got going
                        self._kill(p)
                        errf.seek(0)
                        tail = errf.read().decode("utf-8", "replace").strip().splitlines()[-1:] or ["?"]
                        raise SystemExit(f"fault_campaign: a {kind} worker did not start: {tail[0]}")
                    continue
                cpu = _cpu_s(p.pid) - cpu_begin
                wall = now - t_begin
                if cpu > timeout or wall > timeout * WALL_FACTOR:
                    self._kill(p)
                    self._record(kind, current, "hang", f"over {timeout:.0f} s of CPU" if cpu > timeout else
                                 f"over {wall:.0f} s of wall time with {cpu:.1f} s of CPU")
                    return current + 1
        finally:
            if p.poll() is None:
                self._kill(p)
            p.wait()
        rc = p.returncode
        if current is not None:  # died inside a case
            errf.seek(0)
            tail = errf.read().decode("utf-8", "replace").strip().splitlines()
            last = tail[-1] if tail else ""
            if rc in (-signal.SIGKILL,) or "MemoryError" in last:
                self._record(kind, current, "over-memory", f"worker exit {rc}: {last[:160]}")
            else:
                self._record(kind, current, "traceback", f"worker died, exit {rc}: {last[:160]}")
            return current + 1
        if nxt < end and rc != 0:
            errf.seek(0)
            tail = errf.read().decode("utf-8", "replace").strip().splitlines()
            raise SystemExit(f"fault_campaign: a {kind} worker failed (exit {rc}): {tail[-1] if tail else '?'}")
        return nxt if nxt < end else end

    @staticmethod
    def _kill(p: subprocess.Popen) -> None:
        try:
            os.killpg(p.pid, signal.SIGKILL)  # the worker's own session: it and its children
        except ProcessLookupError:
            pass

    def _record(self, kind: str, i: int, outcome: str, detail: str) -> None:
        from navd.textsafe import printable

        with self._lock:
            self.counts[kind][outcome] += 1
            if outcome == "result" and detail.startswith("non-finite"):
                self.notes[kind][detail] += 1
            if outcome in FAILURES:
                case = make_case(kind, self.seed, i, self.base)
                what = printable(case.get("what", ""), 100)
                self.failures.append((kind, i, outcome, detail, what))
                print(f"FAIL {kind}:{i} {outcome}: {detail} (input: {what})  "
                      f"[reproduce: {Path(__file__).name} --seed {self.seed} --case {kind}:{i}]",
                      file=sys.stderr, flush=True)
                if self.save is not None and kind in SAVE:
                    self.save.mkdir(parents=True, exist_ok=True)
                    SAVE[kind](case, self.save / f"{kind}-{self.seed}-{i}")
        self._show()

    def _show(self, force: bool = False) -> None:
        if not self.progress:
            return
        now = time.monotonic()
        if not force and now - self._last_progress < 5.0:
            return
        self._last_progress = now
        parts = [f"{k} {sum(c.values())}/{self.totals[k]}" for k, c in self.counts.items()]
        print("fault_campaign: " + ", ".join(parts), file=sys.stderr, flush=True)

    @property
    def n_failures(self) -> int:
        return sum(c[o] for c in self.counts.values() for o in FAILURES)

    def report(self, wall_s: float) -> str:
        head = f"{'kind':<8}{'cases':>7}{'inputs':>10}" + "".join(f"{o:>13}" for o in OUTCOMES)
        rows = [head]
        for kind, c in self.counts.items():
            per = KINDS.get(kind, {"inputs": 1})["inputs"]
            rows.append(f"{kind:<8}{sum(c.values()):>7}{sum(c.values()) * per:>10}"
                        + "".join(f"{c[o]:>13}" for o in OUTCOMES))
        for kind, n in self.notes.items():
            for note, k in sorted(n.items()):
                rows.append(f"  {kind}: {k} results ended with a {note} (not counted as a failure)")
        groups: dict[tuple[str, str, str], list[int]] = {}
        for kind, i, outcome, detail, what in sorted(self.failures):
            key = (kind, outcome, _distinct(detail, outcome, kind, what))
            groups.setdefault(key, []).append((i, what))
        if groups:
            rows.append(f"distinct failures: {len(groups)}")
            for (kind, outcome, det), cases in sorted(groups.items()):
                i, what = cases[0]
                rows.append(f"  {kind} {outcome} x{len(cases)}: {det}  "
                            f"[first: --seed {self.seed} --case {kind}:{i}: {what}]")
        rows.append(f"wall time: {wall_s:.0f} s")
        rows.append(f"fault_campaign_failures: {self.n_failures}")
        return "\n".join(rows)


def _distinct(detail: str, outcome: str = "traceback", kind: str = "", what: str = "") -> str:
    """A failure's detail without the case's own values: command, exception type and place; for a
    hang or an over-memory (no place) the kind of input too (an NMEA case's ten are not one)."""
    if outcome != "traceback":
        shape = re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "N", detail)
        return shape + (f" / input: {re.sub(r'[-+]?[0-9][0-9.e+]*', 'N', what)[:60]}" if kind != "nmea" else "")
    if "[" in detail and detail.endswith("]"):
        parts = detail.split(": ")
        head = ": ".join(parts[:2]) if parts[0] in ("review", "replay", "check-config") else parts[0]
        return f"{head} [{detail[detail.rfind('[') + 1:-1]}]"
    return detail


def plan_for(scale: float, kinds: list[str]) -> dict[str, int]:
    return {k: max(1, int(round(KINDS[k]["cases"] * scale))) if k in KINDS else len(PROBES) for k in kinds}


def run_one(kind: str, seed: int, index: int, base: Path | None, save: Path | None) -> int:
    """``--case KIND:I``: the case in a worker (its limits), with the outcome and the traceback."""
    if save is not None and kind in SAVE:
        save.mkdir(parents=True, exist_ok=True)
        for p in SAVE[kind](make_case(kind, seed, index, base), save / f"{kind}-{seed}-{index}"):
            print(f"saved {p}")
    c = Campaign(seed, 1, base, None, progress=False)
    c.counts[kind], c.notes[kind], c.totals[kind] = Counter(), Counter(), 1
    c._worker(kind, index, index + 1)
    for k, i, outcome, detail, what in c.failures:
        print(f"{k}:{i} {outcome}: {detail} (input: {what})")
    if not c.failures:
        print(f"{kind}:{index} {next(iter(c.counts[kind]))}")
    # the traceback, in this process, where the case does not hang or eat the memory
    if any(f[2] == "traceback" for f in c.failures) and kind != "probe":
        with tempfile.TemporaryDirectory(prefix="navd-fault-") as tmp:
            env = Env(Path(tmp), KINDS[kind]["timeout"], base)
            with _quiet():
                classify(RUN[kind], make_case(kind, seed, index, base), env)
            print(LAST_TRACEBACK or "(the traceback was in a subprocess: run the saved input with navd --debug)",
                  end="")
    return 1 if c.failures else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the full campaign (default 1)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: cores)")
    ap.add_argument("--kinds", default="can,nmea,config,mcap", help="comma-separated kinds (default all)")
    ap.add_argument("--save", type=Path, default=None, help="write each failing input into DIR")
    ap.add_argument("--case", default=None, metavar="KIND:INDEX", help="run one case again")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--start", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--end", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--base", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--timeout", type=float, default=10.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker_main(args.worker, args.seed, args.start, args.end, args.base, args.timeout)
    kinds = [k for k in args.kinds.split(",") if k]
    with tempfile.TemporaryDirectory(prefix="navd-fault-base-") as tmp:
        base = make_base_log(Path(tmp)) if ("mcap" in kinds or (args.case or "").startswith("mcap")) else None
        if args.case:
            kind, _, idx = args.case.partition(":")
            return run_one(kind, args.seed, int(idx), base, args.save)
        t0 = time.monotonic()
        c = Campaign(args.seed, args.jobs, base, args.save)
        c.run(plan_for(args.scale, kinds))
        print(c.report(time.monotonic() - t0))
        return 0 if c.n_failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
