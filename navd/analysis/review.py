"""``navd review``: what one MCAP log says about a drive, as a report or as text.

    data = load(path)                  # the log's series, read once (a torn tail is tolerated)
    facts = summarize_drive(data)      # DriveFacts: duration, distance, speeds, alerts, GNSS, counts
    print(summary_text(facts))         # aligned "key  value" lines, for a terminal and grep
    write_report(data, "report.html")  # one self-contained HTML file, plots as base64 PNG

Units and frames: times in the report are seconds since the log's first message (the header gives
that instant in UTC); positions are ENU metres about the estimator's origin (x east, y north);
headings are degrees counter-clockwise from east, as navd's state (``navd.State``); slip angles in
degrees; stiffnesses in N/rad; R in metres and as R/nominal (``R_rel``).

The duration is the span of the received CAN traffic (the car's clock; GNSS arrives a receiver
latency later), else of the estimates. Facts come from the estimate (``/nav/state``): distance is the integral of the estimated speed
over time (a sum of noisy positions would grow with the noise), the speed range its min and max.
GNSS outages are gaps between received fixes longer than ``OUTAGE_GAP_S`` (and a drive with no fix
at all); a rejected fix is one the sanity checks refused (``gnss_rejected``) or the filter gated
(``gnss_pos`` with a verdict other than ``accepted``).

Hostile or damaged logs: every message of a topic the review reads is checked against ``SPECS``
(the fields it reads, their types as in navd/schemas/, and bounds) before any of it is used; one
that does not fit is skipped and counted by topic and reason, and the page and the summary say so.
Strings from the log reach the terminal only through ``textsafe.printable``.

Large logs: every series is decimated to at most ``MAX_POINTS`` points before plotting (the facts
use every sample). The plots need matplotlib (the ``review`` extra), imported only by
``write_report``.
"""

from __future__ import annotations

import base64
import hashlib
import html
import io
import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navd import __version__
from navd.estimator.alerts import ALERT_NAMES, AlertConfig
from navd.config import parse_yaml
from navd.errors import ConfigError, LogError
from navd.log.reader import RecordScan, scan_records
from navd.textsafe import printable

#: a gap between received GNSS fixes longer than this (s) counts as an outage
OUTAGE_GAP_S = 1.0
#: points per plotted series at most
MAX_POINTS = 4000
#: the slip-angle alert threshold drawn on the slip plot when the log's configuration does
#: not say (deg; navd.estimator.alerts' default)
SLIP_LINE_DEG = AlertConfig.slip_deg

_STATE_KEYS = ("t", "x", "y", "lat", "lon", "speed", "heading", "course", "R", "R_rel", "C_af", "C_ar",
               "alpha_f", "alpha_r", "std_x", "std_y", "std_speed", "wheel_locked")
_FIX_KEYS = ("t", "lat", "lon", "std_east", "std_north", "speed", "course", "mode")
_CAN_N = re.compile(rb'^\{"n":(\d+)')


# ------------------------------------------------------------------ what the review reads
# A log may come from anywhere: every message of a topic the review reads is checked against
# what the review needs of it (the fields it reads, their JSON types as in navd/schemas/, and
# bounds) before any of it is used. One that does not fit is skipped and counted, by topic and
# reason (``LogData.skipped``), never a traceback and never a number that distorts the facts.

#: log times and ``t`` fields (UTC epoch s) the review takes: 0 to the year 2286
MAX_TIME_S = 1e10
#: most components of one innovation (navd's kinds have 1 or 2)
MAX_INNOVATION_DIM = 16
#: most frames one /can/* batch may say it holds (navd's writer batches a few hundred)
MAX_BATCH_FRAMES = 1_000_000


@dataclass(frozen=True)
class _Field:
    """What the review takes in one field: ``kind`` (see ``_CHECKS``), whether it must be
    there (and not null), and for numbers the largest magnitude: a value beyond it is a corrupt
    record, not a drive (one speed of 1e308 makes the distance inf and flattens every plot)."""

    kind: str
    required: bool = False
    bound: float = math.inf


_JSON_TYPES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
               dict: "an object", type(None): "null"}


def _json_type(v: Any) -> str:
    """What a decoded JSON value is, in JSON's words (for a skip reason)."""
    return _JSON_TYPES.get(type(v), type(v).__name__)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_num(v: Any, bound: float) -> str | None:
    if not _is_num(v):
        return f"{_json_type(v)}, not a number"
    if v != v:  # NaN (json reads the NaN literal): not given, as null
        return None
    if not abs(v) <= bound:
        return f"beyond {bound:g}" if math.isfinite(v) else "not finite"
    return None


def _check_time(v: Any, bound: float) -> str | None:
    if not _is_num(v):
        return f"{_json_type(v)}, not a time"
    if not 0.0 <= v <= MAX_TIME_S:  # NaN too
        return f"not a time in 0..{MAX_TIME_S:g} s"
    return None


def _check_int(v: Any, bound: float) -> str | None:
    if not isinstance(v, int) or isinstance(v, bool):
        return f"{_json_type(v)}, not an integer"
    return None if abs(v) <= bound else f"beyond {bound:g}"


def _check_str(v: Any, bound: float) -> str | None:
    return None if isinstance(v, str) else f"{_json_type(v)}, not a string"


def _check_name(v: Any, bound: float) -> str | None:
    return "empty" if v == "" else _check_str(v, bound)


def _check_bool(v: Any, bound: float) -> str | None:
    return None if isinstance(v, bool) else f"{_json_type(v)}, not a boolean"


def _check_level(v: Any, bound: float) -> str | None:
    if isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool) and abs(v) <= bound):
        return None
    return f"{_json_type(v)}, not a level name or number" if not _is_num(v) else f"beyond {bound:g}"


def _check_nums(v: Any, bound: float) -> str | None:
    if not isinstance(v, list):
        return f"{_json_type(v)}, not a list"
    if not 0 < len(v) <= MAX_INNOVATION_DIM:
        return "empty" if not v else f"more than {MAX_INNOVATION_DIM} components"
    for x in v:
        if x is not None and (why := _check_num(x, bound)):
            return f"a component is {why}"
    return None


def _check_stamp(v: Any, bound: float) -> str | None:
    if not isinstance(v, dict):
        return f"{_json_type(v)}, not a {{sec, nsec}} object"
    sec, nsec = v.get("sec"), v.get("nsec")
    if _check_int(sec, MAX_TIME_S) or sec < 0 or _check_int(nsec, 999_999_999) or nsec < 0:
        return "sec or nsec missing or out of range"
    return None


def _check_flags(v: Any, bound: float) -> str | None:
    if not isinstance(v, dict) or not all(isinstance(x, bool) for x in v.values()):
        return "not an object of booleans"
    return None


def _check_counts(v: Any, bound: float) -> str | None:
    if not isinstance(v, dict) or not all(
            isinstance(c, dict) and all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= bound
                                        for n in c.values()) for c in v.values()):
        return "not an object of {verdict: count} objects"
    return None


_CHECKS = {"num": _check_num, "time": _check_time, "int": _check_int, "str": _check_str, "name": _check_name,
           "bool": _check_bool, "level": _check_level, "nums": _check_nums, "stamp": _check_stamp,
           "flags": _check_flags, "counts": _check_counts}

_T = _Field("time", required=True)
_M = 1e8  # metres: ENU offsets and std, more than the Earth's circumference
_RAD = 1e6  # angles (an unwrapped heading may run past 2 pi; 1e6 rad is 160,000 turns)
_COUNT = 1e15
#: topic -> the fields the review reads of its messages (the types are navd/schemas/' own)
SPECS: dict[str, dict[str, _Field]] = {
    "/nav/state": {  # navd.State
        "t": _T, "x": _Field("num", bound=_M), "y": _Field("num", bound=_M), "lat": _Field("num", bound=90.0),
        "lon": _Field("num", bound=180.0), "speed": _Field("num", bound=1e3), "heading": _Field("num", bound=_RAD),
        "course": _Field("num", bound=_RAD), "R": _Field("num", bound=1e3), "R_rel": _Field("num", bound=1e3),
        "C_af": _Field("num", bound=1e9), "C_ar": _Field("num", bound=1e9), "alpha_f": _Field("num", bound=_RAD),
        "alpha_r": _Field("num", bound=_RAD), "std_x": _Field("num", bound=_M), "std_y": _Field("num", bound=_M),
        "std_speed": _Field("num", bound=_M), "wheel_locked": _Field("bool")},
    "/gnss/input": {  # navd.GnssFix
        "t": _T, "lat": _Field("num", bound=90.0), "lon": _Field("num", bound=180.0),
        "std_east": _Field("num", bound=_M), "std_north": _Field("num", bound=_M),
        "speed": _Field("num", bound=1e3), "course": _Field("num", bound=_RAD), "mode": _Field("int", bound=255)},
    "/nav/alerts": {  # navd.Alert
        "t": _T, "name": _Field("name", required=True), "active": _Field("bool", required=True),
        "level": _Field("level", bound=_COUNT), "text": _Field("str")},
    "/nav/events": {  # foxglove.Log
        "timestamp": _Field("stamp", required=True), "level": _Field("int", bound=255), "message": _Field("str")},
    "/nav/status": {  # navd.Status
        "t": _T, "inputs": _Field("flags"), "rejected_by_message": _Field("counts", bound=_COUNT),
        **{k: _Field("num", bound=_COUNT) for k in ("rejected_frames", "ignored_frames", "fixes_rejected",
                                                   "gate_rejections", "resets", "reinits", "late_dropped",
                                                   "log_dropped")}},
    "/nav/diagnostics": {"t": _T, "kind": _Field("str")},  # navd.Diagnostics
}
#: what a diagnostics message must hold besides SPECS' by what it is: a fix the sanity checks
#: refused, or a measurement update (one with an innovation)
DIAGNOSTICS_SPECS: dict[str, dict[str, _Field]] = {
    "gnss_rejected": {"reason": _Field("str")},
    "update": {"kind": _Field("name", required=True), "innovation": _Field("nums", required=True, bound=1e9),
               "innovation_std": _Field("nums", bound=1e9), "verdict": _Field("str"),
               "nis": _Field("num", bound=_COUNT)},
}


def _plan(spec: dict[str, _Field]) -> tuple:
    """``spec`` as the tuple ``problem`` walks: (key, required, bound, check, is a plain number)."""
    return tuple((k, r.required, r.bound, _CHECKS[r.kind], r.kind == "num") for k, r in spec.items())


#: the plans of SPECS and DIAGNOSTICS_SPECS, made once (a 60 s drive has 3,000 states to check)
_PLANS = {id(s): _plan(s) for s in (*SPECS.values(), *DIAGNOSTICS_SPECS.values())}


def problem(msg: Any, spec: dict[str, _Field]) -> str | None:
    """Why the message ``msg`` (decoded JSON) cannot be used as ``spec`` says (``"FIELD:
    reason"``), or None when it can."""
    if not isinstance(msg, dict):
        return f"{_json_type(msg)}, not an object"
    get = msg.get
    for key, required, bound, check, plain in _PLANS.get(id(spec)) or _plan(spec):
        v = get(key)
        if v is None:
            if required:
                return f"{key}: {'null' if key in msg else 'missing'}"
            continue
        if plain and type(v) is float and -bound <= v <= bound:  # the common case, without a call
            continue
        why = check(v, bound)
        if why is not None:
            return f"{key}: {why}"
    return None


class ReviewError(LogError):
    """A log that cannot be reviewed (not an MCAP file, no navd topics)."""


@dataclass
class Innovations:
    """The innovations of one observation kind: t (s, UTC), innovation and innovation_std
    (n x k, the kind's units: m, rad, m/s), verdict (n,) str, nis (n,)."""

    t: np.ndarray
    innovation: np.ndarray
    std: np.ndarray
    verdict: np.ndarray
    nis: np.ndarray

    @property
    def gated(self) -> np.ndarray:
        return self.verdict != "accepted"


@dataclass
class LogData:
    """Everything the review needs from one log, as arrays. Times: UTC epoch seconds."""

    path: Path
    complete: bool
    error: str | None
    metadata: dict[str, str]
    attachments: dict[str, bytes]
    counts: dict[str, int]
    can_frames: dict[str, int]
    t_first: float | None
    t_last: float | None
    #: topic -> (first, last) log time
    spans: dict[str, tuple[float, float]]
    state: dict[str, np.ndarray]
    fixes: dict[str, np.ndarray]
    #: (t, reason) of fixes refused by the sanity checks
    fix_rejections: list[tuple[float, str]]
    innovations: dict[str, Innovations]
    #: (t, name, active, level, text) in log order
    alert_changes: list[tuple[float, str, bool, Any, str]]
    events: list[tuple[float, int, str]]
    status_t: np.ndarray
    status_inputs: dict[str, np.ndarray]
    last_status: dict | None
    #: messages skipped as unusable (see SPECS): topic -> reason -> count
    skipped: dict[str, dict[str, int]] = field(default_factory=dict)


def _col(rows: list[dict], key: str) -> np.ndarray:
    vals = [r.get(key) for r in rows]
    if key == "wheel_locked":
        return np.array([bool(v) for v in vals])
    return np.array([math.nan if v is None else float(v) for v in vals], dtype=float)


def load(path: str | os.PathLike) -> LogData:
    """Read ``path`` once. A file cut short (kill, power loss) is read up to its last whole chunk
    (``LogData.complete`` False, ``error`` says why reading stopped). A message the review
    cannot use (``SPECS``) is skipped and counted in ``LogData.skipped``, by topic and reason."""
    path = Path(path)
    scan = RecordScan()
    counts: dict[str, int] = {}
    can_frames: dict[str, int] = {}
    states: list[dict] = []
    fixes: list[dict] = []
    rejections: list[tuple[float, str]] = []
    diag: dict[str, list[dict]] = {}
    alerts: list[tuple[float, str, bool, Any, str]] = []
    events: list[tuple[float, int, str]] = []
    statuses: list[dict] = []
    t_first = t_last = None
    spans: dict[str, tuple[float, float]] = {}
    import json

    from mcap.records import Message

    skipped: dict[str, dict[str, int]] = {}

    def skip(topic: str, why: str) -> None:
        by = skipped.setdefault(topic, {})
        by[why] = by.get(why, 0) + 1

    def used(topic: str, log_time: int) -> None:
        # the times of the messages the review uses (a skipped one's would stretch the drive)
        nonlocal t_first, t_last
        if log_time > 0:
            t = log_time * 1e-9
            t_first = t if t_first is None else min(t_first, t)
            t_last = t if t_last is None else max(t_last, t)
            a, b = spans.get(topic, (t, t))
            spans[topic] = (min(a, t), max(b, t))

    for rec in scan_records(path, scan):
        if not isinstance(rec, Message):
            continue
        ch = scan.channels.get(rec.channel_id)
        if ch is None:
            skip("(no channel)", f"channel id {rec.channel_id} not defined before its message")
            continue
        topic = ch.topic
        counts[topic] = counts.get(topic, 0) + 1
        if topic.startswith("/can/"):
            # a batch starts with its frame count: read that, not the whole columns
            m = _CAN_N.match(rec.data)
            n = int(m.group(1)) if m else 1
            if n > MAX_BATCH_FRAMES:
                skip(topic, f"n: beyond {MAX_BATCH_FRAMES} frames")
                continue
            can_frames[topic] = can_frames.get(topic, 0) + n
            used(topic, rec.log_time)
            continue
        spec = SPECS.get(topic)
        if spec is None:
            used(topic, rec.log_time)
            continue
        try:
            msg = json.loads(rec.data)
        except (ValueError, RecursionError):  # a foreign or damaged file: the writer never writes that
            skip(topic, "not JSON")
            continue
        why = problem(msg, spec)
        if why is None and topic == "/nav/diagnostics":
            kind = msg.get("kind")
            sub = "gnss_rejected" if kind == "gnss_rejected" else "update" if "innovation" in msg else None
            if sub is not None:
                why = problem(msg, DIAGNOSTICS_SPECS[sub])
        if why is not None:
            skip(topic, why)
            continue
        used(topic, rec.log_time)
        if topic == "/nav/state":
            states.append(msg)
        elif topic == "/gnss/input":
            fixes.append(msg)
        elif topic == "/nav/diagnostics":
            kind = msg.get("kind")
            if kind == "gnss_rejected":
                rejections.append((float(msg["t"]), msg.get("reason") or ""))
            elif kind and "innovation" in msg:
                diag.setdefault(kind, []).append(msg)
        elif topic == "/nav/alerts":
            alerts.append((float(msg["t"]), msg["name"], msg["active"], msg.get("level"), msg.get("text") or ""))
        elif topic == "/nav/events":
            ts = msg["timestamp"]
            events.append((ts["sec"] + ts["nsec"] * 1e-9, msg.get("level") or 0, msg.get("message") or ""))
        else:
            statuses.append(msg)
    if scan.header is None:
        raise ReviewError(f"{printable(str(path))}: not an MCAP file (no header record): "
                          f"{printable(scan.error or 'empty')}")

    state = {k: _col(states, k) for k in _STATE_KEYS}
    fx = {k: _col(fixes, k) for k in _FIX_KEYS}
    innovations = {}
    for kind, rows in diag.items():
        k = max(len(r["innovation"]) for r in rows)
        inn = np.full((len(rows), k), np.nan)
        std = np.full((len(rows), k), np.nan)
        for i, r in enumerate(rows):
            v = [math.nan if x is None else x for x in r["innovation"]]
            s = [math.nan if x is None else x for x in r.get("innovation_std") or []]
            inn[i, :len(v)] = v
            std[i, :len(s)] = s
        innovations[kind] = Innovations(
            t=np.array([r["t"] for r in rows], dtype=float), innovation=inn, std=std,
            verdict=np.array([str(r.get("verdict")) for r in rows]),
            nis=np.array([math.nan if r.get("nis") is None else r["nis"] for r in rows], dtype=float))
    inputs: dict[str, list] = {}
    for s in statuses:
        for name, ok in (s.get("inputs") or {}).items():
            inputs.setdefault(name, []).append(bool(ok))
    md: dict[str, str] = {}
    for m in scan.metadata:
        if m.name == "navd":
            md.update(m.metadata)
    return LogData(
        path=path, complete=scan.complete, error=scan.error, metadata=md,
        attachments={a.name: a.data for a in scan.attachments}, counts=counts, can_frames=can_frames,
        t_first=t_first, t_last=t_last, spans=spans, state=state, fixes=fx, fix_rejections=rejections,
        innovations=innovations, alert_changes=alerts, events=events,
        status_t=np.array([s["t"] for s in statuses], dtype=float),
        status_inputs={k: np.array(v) for k, v in inputs.items() if len(v) == len(statuses)},
        last_status=statuses[-1] if statuses else None, skipped=skipped)


# ---------------------------------------------------------------------------------- facts
@dataclass
class AlertInterval:
    """One alert from raised to cleared (t_off None: still active at the end of the log);
    times in s since the log's start; level: the highest level seen while raised."""

    name: str
    t_on: float
    t_off: float | None
    level: Any
    text: str

    def duration(self, t_end: float) -> float:
        return (self.t_off if self.t_off is not None else t_end) - self.t_on


@dataclass
class DriveFacts:
    """The facts of one drive. Times in s since ``start_utc``; distances m; speeds m/s."""

    file: str
    complete: bool
    stop_reason: str | None
    car: str
    version: str
    config_sha256: str
    start_utc: str
    duration_s: float
    distance_m: float
    speed_min: float
    speed_max: float
    speed_mean: float
    counts: dict[str, int]
    can_frames: dict[str, int]
    alerts: list[AlertInterval]
    n_fixes: int
    fix_rate_hz: float
    fix_std_median_m: float
    fix_std_max_m: float
    outages: list[tuple[float, float]]
    fixes_rejected: int
    fixes_gated: int
    innovations: dict[str, dict[str, float]]
    #: per CAN message: frames by decoder verdict (ok, checksum, counter, ...), from the last status
    validity: dict[str, dict[str, int]]
    #: per input (steering, wheel_speeds...): % of status reports in which it was valid
    inputs_valid_pct: dict[str, float]
    status: dict[str, Any] = field(default_factory=dict)
    #: messages skipped as unusable: topic -> reason -> count (``LogData.skipped``)
    skipped: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def outage_total_s(self) -> float:
        return sum(b - a for a, b in self.outages)

    @property
    def skipped_total(self) -> int:
        return sum(n for by in self.skipped.values() for n in by.values())


def alert_intervals(changes: Iterable[tuple[float, str, bool, Any, str]], t0: float, t_end: float) -> list[AlertInterval]:
    """Pair raise/clear changes into intervals (s since t0), in order of raising."""
    on: dict[str, AlertInterval] = {}
    out: list[AlertInterval] = []
    for t, name, active, level, text in changes:
        if active:
            if name in on:  # a level change while raised
                iv = on[name]
                iv.level = max(iv.level, level) if isinstance(level, int) and isinstance(iv.level, int) else level
                continue
            iv = AlertInterval(name, t - t0, None, level, text)
            on[name] = iv
            out.append(iv)
        elif name in on:
            on.pop(name).t_off = t - t0
    return sorted(out, key=lambda a: a.t_on)


def _outages(t_fix: np.ndarray, t0: float, t_end: float) -> list[tuple[float, float]]:
    """Gaps (s since t0) longer than OUTAGE_GAP_S between fixes, and before the first / after the
    last fix; the whole drive when there is none."""
    if len(t_fix) == 0:
        return [(0.0, t_end - t0)] if t_end > t0 else []
    ts = np.concatenate([[t0], np.sort(t_fix), [t_end]])
    gaps = np.diff(ts)
    # the first fix takes a receiver a moment: a start gap counts only beyond the same threshold
    idx = np.flatnonzero(gaps > OUTAGE_GAP_S)
    return [(float(ts[i] - t0), float(ts[i + 1] - t0)) for i in idx]


def _innovation_stats(inn: Innovations) -> dict[str, float]:
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.abs(inn.innovation) / inn.std
    ok = np.isfinite(r)
    return {"n": int(len(inn.t)), "gated": int(np.count_nonzero(inn.gated)),
            "outside_2sigma_pct": float(100.0 * np.count_nonzero(r[ok] > 2.0) / max(np.count_nonzero(ok), 1)),
            "nis_mean": float(np.nanmean(inn.nis)) if len(inn.nis) and np.isfinite(inn.nis).any() else math.nan}


def _config_attachment(data: LogData) -> str | None:
    """The name of the attachment that is the log's configuration: the one its metadata names
    ("config/<file>", as the daemon and the replay write it); for a log without that name, one
    called "config", a "config/" attachment, else the first YAML."""
    atts = data.attachments
    name = data.metadata.get("config_name")
    if name in atts:
        return name
    if "config" in atts:
        return "config"
    return (next((n for n in atts if n.partition("/")[0] == "config"), None)
            or next((n for n in atts if n.endswith((".yaml", ".yml"))), None))


def _config_hash(data: LogData) -> str:
    md = data.metadata
    if md.get("config_sha256"):
        return md["config_sha256"]
    name = _config_attachment(data)
    if name is not None:
        return hashlib.sha256(data.attachments[name]).hexdigest()
    return md.get("attachments_sha256", "")


def slip_threshold_deg(data: LogData) -> float:
    """The SLIP_* threshold (deg) the log was written with: ``alerts.slip_deg`` of its attached
    configuration, else navd's default. The plot's lines must be the alerts' own threshold,
    or a drive configured at 6 deg shows slips beyond a 4 deg line that raised nothing."""
    name = _config_attachment(data)
    if name is not None:
        try:
            raw = parse_yaml(data.attachments[name], name)  # bounded: depth, size, aliases
        except ConfigError:
            raw = None
        alerts = raw.get("alerts") if isinstance(raw, dict) else None
        v = alerts.get("slip_deg") if isinstance(alerts, dict) else None
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
            return float(v)
    return SLIP_LINE_DEG


def _duration(data: LogData) -> float:
    """The drive's length (s): the span of the received CAN traffic, the car's own clock (GNSS
    arrives a receiver latency later and would lengthen it), else of the estimates, else of the
    whole log."""
    for topic in ("/can/rx", "/nav/state"):
        if topic in data.spans:
            a, b = data.spans[topic]
            return b - a
    if data.t_first is None or data.t_last is None:
        return 0.0
    return data.t_last - data.t_first


def summarize_drive(data: LogData) -> DriveFacts:
    """The facts of ``data`` (see the module docstring for how each is computed)."""
    st = data.state
    t0 = data.t_first if data.t_first is not None else 0.0
    t_end = data.t_last if data.t_last is not None else t0
    t = st["t"]
    v = st["speed"]
    ok = np.isfinite(t) & np.isfinite(v)
    if np.count_nonzero(ok) >= 2:
        distance = float(np.trapezoid(np.abs(v[ok]), t[ok]))
        vmin, vmax, vmean = float(np.min(v[ok])), float(np.max(v[ok])), float(np.mean(v[ok]))
    else:
        distance, vmin, vmax, vmean = 0.0, math.nan, math.nan, math.nan
    fx = data.fixes
    has_pos = np.isfinite(fx["lat"]) & np.isfinite(fx["lon"])
    tf = fx["t"][has_pos]
    std = np.hypot(fx["std_east"], fx["std_north"])[has_pos]
    std = std[np.isfinite(std)]
    gated = int(np.count_nonzero(data.innovations["gnss_pos"].gated)) if "gnss_pos" in data.innovations else 0
    last = data.last_status or {}
    validity: dict[str, dict[str, int]] = {}
    inputs_pct: dict[str, float] = {}
    for msg, c in (last.get("rejected_by_message") or {}).items():
        validity[msg] = {k: int(n) for k, n in c.items()}
    for name, ok_arr in data.status_inputs.items():
        inputs_pct[name] = float(100 * np.mean(ok_arr))
    status = {k: last[k] for k in ("rejected_frames", "ignored_frames", "fixes_rejected", "gate_rejections",
                                   "resets", "reinits", "late_dropped", "log_dropped") if k in last}
    span = float(tf.max() - tf.min()) if len(tf) >= 2 else 0.0
    return DriveFacts(
        file=str(data.path), complete=data.complete, stop_reason=data.error,
        car=data.metadata.get("car", ""), version=data.metadata.get("version", ""),
        config_sha256=_config_hash(data), start_utc=data.metadata.get("start_utc", ""),
        duration_s=_duration(data), distance_m=distance, speed_min=vmin, speed_max=vmax, speed_mean=vmean,
        counts=dict(sorted(data.counts.items())), can_frames=dict(sorted(data.can_frames.items())),
        alerts=alert_intervals(data.alert_changes, t0, t_end),
        n_fixes=int(len(tf)), fix_rate_hz=(len(tf) - 1) / span if span > 0 else 0.0,
        fix_std_median_m=float(np.median(std)) if len(std) else math.nan,
        fix_std_max_m=float(np.max(std)) if len(std) else math.nan,
        outages=_outages(tf, t0, t_end), fixes_rejected=len(data.fix_rejections), fixes_gated=gated,
        innovations={k: _innovation_stats(inn) for k, inn in sorted(data.innovations.items())},
        validity=validity, inputs_valid_pct=inputs_pct, status=status,
        skipped={k: dict(v) for k, v in sorted(data.skipped.items())})


def _fmt(v: Any, unit: str = "", nd: int = 2) -> str:
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.{nd}f}{(' ' + unit) if unit else ''}"
    return f"{v}{(' ' + unit) if unit else ''}"


def fact_rows(f: DriveFacts) -> list[tuple[str, str]]:
    """The header facts as (key, value) rows, shared by the text summary and the HTML header."""
    rows = [
        ("file", f.file),
        ("complete", "yes" if f.complete else f"no (cut short: {f.stop_reason})"),
        ("car", f.car or "n/a"),
        ("navd version", f.version or "n/a"),
        ("config sha256", f.config_sha256 or "n/a"),
        ("start UTC", f.start_utc or "n/a"),
        ("duration", _fmt(f.duration_s, "s")),
        ("distance", _fmt(f.distance_m, "m", 1)),
        ("speed min/mean/max", f"{_fmt(f.speed_min)} / {_fmt(f.speed_mean)} / {_fmt(f.speed_max)} m/s"),
        ("alerts raised", str(len(f.alerts))),
        ("GNSS fixes", f"{f.n_fixes} ({_fmt(f.fix_rate_hz, 'Hz', 1)})"),
        ("GNSS std median/max", f"{_fmt(f.fix_std_median_m)} / {_fmt(f.fix_std_max_m)} m"),
        ("GNSS outages", f"{len(f.outages)} ({_fmt(f.outage_total_s, 's', 1)} in all)"),
        ("GNSS fixes rejected/gated", f"{f.fixes_rejected} / {f.fixes_gated}"),
    ]
    rows += [(f"messages {k}", str(n)) for k, n in f.counts.items()]
    rows.append(("messages skipped", str(f.skipped_total)))
    rows += [(f"CAN frames {k}", str(n)) for k, n in f.can_frames.items()]
    return rows


def summary_text(f: DriveFacts) -> str:
    """The facts as aligned text, one fact a line (``key  value``), sections headed by ``[name]``.
    Every string from the log (names, levels, topics, metadata) is printed through
    ``textsafe.printable``: a log's escape sequences never reach the terminal."""
    p = printable
    lines = ["[drive]"]
    rows = [(p(k), p(v)) for k, v in fact_rows(f)]
    w = max(len(k) for k, _ in rows) + 2
    lines += [f"{k:<{w}}{v}" for k, v in rows]
    lines.append("")
    lines.append("[alerts]  name, on (s), off (s), duration (s), level")
    if not f.alerts:
        lines.append("none")
    for a in f.alerts:
        off = "active" if a.t_off is None else f"{a.t_off:.2f}"
        lines.append(f"{p(a.name, 60):<22}{a.t_on:9.2f} {off:>9} {a.duration(f.duration_s):8.2f}  {p(a.level, 60)}")
    lines.append("")
    lines.append("[gnss outages]  from (s), to (s), length (s)")
    if not f.outages:
        lines.append("none")
    for a, b in f.outages:
        lines.append(f"outage {a:9.2f} {b:9.2f} {b - a:8.2f}")
    lines.append("")
    lines.append("[innovations]  kind, n, gated, % outside 2 sigma, mean NIS")
    if not f.innovations:
        lines.append("none")
    for k, s in f.innovations.items():
        lines.append(f"{p(k, 60):<12}{s['n']:7d} {s['gated']:6d} {s['outside_2sigma_pct']:7.1f} "
                     f"{_fmt(s['nis_mean'], nd=3):>8}")
    lines.append("")
    lines.append("[input validity]  counts by verdict (last status)")
    if not f.validity and not f.status:
        lines.append("none")
    for msg, c in f.validity.items():
        lines.append(f"{p(msg, 60):<22}" + "  ".join(f"{p(k, 60)} {n}" for k, n in c.items()))
    for name, pct in f.inputs_valid_pct.items():
        lines.append(f"{'input ' + p(name, 60):<22}valid {pct:.1f} % of status reports")
    for k, n in f.status.items():
        lines.append(f"{k:<22}{n}")
    lines.append("")
    lines.append("[skipped messages]  topic, messages, why (the review cannot use them)")
    if not f.skipped:
        lines.append("none")
    for topic, by in f.skipped.items():
        for why, n in sorted(by.items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"{p(topic, 60):<22}{n:7d}  {p(why)}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------- plots
def _matplotlib():
    try:
        import matplotlib
    except ImportError as exc:
        raise ReviewError("the report's plots need matplotlib: pip install 'navd[review]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def decimate(n: int, max_points: int = MAX_POINTS) -> slice:
    """A stride slice keeping at most ``max_points`` of ``n`` samples."""
    return slice(None, None, max(1, -(-n // max_points)))


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


_ALERT_COLOURS = {"SKID": "#d62728", "SLIP_FRONT": "#ff7f0e", "SLIP_REAR": "#e377c2",
                  "TRACTION_RISK_FRONT": "#8c564b", "TRACTION_RISK_REAR": "#9467bd",
                  "GNSS_LOST": "#7f7f7f", "ESTIMATE_DEGRADED": "#9a9a00"}


def _shade_outages(ax, f: DriveFacts) -> None:
    for i, (a, b) in enumerate(f.outages):
        ax.axvspan(a, b, color="0.85", zorder=0, label="GNSS outage" if i == 0 else None)


class _Plots:
    """One method per plot; each returns a base64 PNG or None when the log has no such data."""

    def __init__(self, data: LogData, facts: DriveFacts):
        self.plt = _matplotlib()
        self.d = data
        self.f = facts
        self.t0 = data.t_first or 0.0
        st = data.state
        self.sl = decimate(len(st["t"]))
        self.ts = st["t"][self.sl] - self.t0

    def _fig(self, h: float = 3.6, rows: int = 1, sharex: bool = True):
        fig, ax = self.plt.subplots(rows, 1, figsize=(12, h), sharex=sharex, squeeze=False)
        return fig, [a[0] for a in ax]

    def _finish(self, fig, axs, ylabel=None, legend=True):
        for ax in axs:
            ax.grid(alpha=0.3)
            ax.set_xlim(0, max(self.f.duration_s, 1e-3))
            if legend and ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
        axs[-1].set_xlabel("time since start of log (s)")
        fig.tight_layout()
        return _png(fig)

    def s(self, key: str) -> np.ndarray:
        return self.d.state[key][self.sl]

    def alerts(self) -> str:
        names = list(ALERT_NAMES) + sorted({a.name for a in self.f.alerts} - set(ALERT_NAMES))
        fig, (ax,) = self._fig(h=0.45 * len(names) + 1.2)
        for a in self.f.alerts:
            y = names.index(a.name)
            ax.broken_barh([(a.t_on, a.duration(self.f.duration_s))], (y - 0.35, 0.7),
                           color=_ALERT_COLOURS.get(a.name, "C0"))
        ax.set_yticks(range(len(names)), [printable(n, 40) for n in names])  # a log's names: no control bytes
        ax.set_ylim(len(names) - 0.5, -0.5)
        ax.set_title("Alerts: raised (bar) to cleared" + ("" if self.f.alerts else " (none raised)"))
        return self._finish(fig, [ax], legend=False)

    def gnss(self) -> str | None:
        fx = self.d.fixes
        if len(fx["t"]) == 0:
            return None
        fig, (ax,) = self._fig()
        # only fixes with a position: a "no fix" report's nominal std would flatten the scale
        pos = np.isfinite(fx["lat"]) & np.isfinite(fx["lon"]) & (np.nan_to_num(fx["mode"], nan=3) >= 2)
        tf = fx["t"][pos] - self.t0
        se, sn = fx["std_east"][pos], fx["std_north"][pos]
        sl = decimate(len(tf))
        _shade_outages(ax, self.f)
        ax.plot(tf[sl], se[sl], ".", ms=3, label="std east (m)")
        ax.plot(tf[sl], sn[sl], ".", ms=3, label="std north (m)")
        top = np.nanmax(np.concatenate([se, sn, [1.0]]))
        if self.d.fix_rejections:
            tr = np.array([r[0] for r in self.d.fix_rejections]) - self.t0
            ax.plot(tr, np.full(len(tr), top * 1.05), "rx", ms=7, label="rejected (sanity)")
        g = self.d.innovations.get("gnss_pos")
        if g is not None and g.gated.any():
            tg = g.t[g.gated] - self.t0
            ax.plot(tg, np.full(len(tg), top * 1.1), "v", color="m", ms=6, label="gated by the filter")
        ax.set_ylim(0, top * 1.2)
        ax.set_ylabel("fix std (m)")
        ax.set_title(f"GNSS quality: {self.f.n_fixes} fixes, {len(self.f.outages)} outages (grey), "
                     f"{self.f.fixes_rejected} rejected, {self.f.fixes_gated} gated")
        return self._finish(fig, [ax])

    def trajectory(self) -> str | None:
        st = self.d.state
        if not np.isfinite(st["x"]).any():
            return None
        fig, ax = self.plt.subplots(figsize=(12, 7.5))
        fe, fn = fix_enu(self.d)
        if len(fe):
            sl = decimate(len(fe))
            ax.plot(fe[sl], fn[sl], ".", ms=3, color="C0", alpha=0.6, label="GNSS fixes (antenna)")
        ax.plot(self.s("x"), self.s("y"), "-", lw=1.6, color="C3", label="estimate (G)")
        named: set[str] = set()
        for a in self.f.alerts:
            i = int(np.clip(np.searchsorted(st["t"], a.t_on + self.t0), 0, len(st["t"]) - 1))
            ax.plot(st["x"][i], st["y"][i], "o", ms=8, mfc="none", mew=1.5, color=_ALERT_COLOURS.get(a.name, "k"))
            if a.name in named:  # one label per alert name: repeated labels pile up unreadably
                continue
            named.add(a.name)
            ax.annotate(printable(a.name, 40), (st["x"][i], st["y"][i]), xytext=(6, 6), textcoords="offset points", fontsize=8,
                        color=_ALERT_COLOURS.get(a.name, "k"))
        ax.plot(st["x"][0], st["y"][0], "k^", ms=8, label="start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_title("Trajectory (ENU about the estimator's origin); circles: alerts raised (first one labelled)")
        fig.tight_layout()
        return _png(fig)

    def speed(self) -> str | None:
        fig, (ax,) = self._fig()
        v = self.s("speed")
        sd = self.s("std_speed")
        fx = self.d.fixes
        if np.isfinite(fx["speed"]).any():
            sl = decimate(len(fx["t"]))
            ax.plot(fx["t"][sl] - self.t0, fx["speed"][sl], ".", ms=2.5, color="C0", alpha=0.6, label="GNSS")
        if np.isfinite(sd).any():
            ax.fill_between(self.ts, v - 2 * sd, v + 2 * sd, color="C3", alpha=0.2, lw=0, label="+-2 sigma")
        ax.plot(self.ts, v, color="C3", lw=1.3, label="estimate", zorder=3)
        _shade_outages(ax, self.f)
        ax.set_ylabel("speed (m/s)")
        ax.set_title(f"Speed: {_fmt(self.f.speed_min)} to {_fmt(self.f.speed_max)} m/s")
        return self._finish(fig, [ax])

    def heading(self) -> str | None:
        fig, (ax,) = self._fig()
        h = np.degrees(np.unwrap(np.nan_to_num(self.s("heading"))))
        ax.plot(self.ts, h, color="C3", lw=1.2, label="heading (body)")
        c = self.s("course")
        if np.isfinite(c).any():
            ax.plot(self.ts, np.degrees(np.unwrap(np.nan_to_num(c))), color="C2", lw=0.9, ls="--",
                    label="course (travel)")
        ax.set_ylabel("deg, CCW from east (unwrapped)")
        ax.set_title("Heading and course")
        _shade_outages(ax, self.f)
        return self._finish(fig, [ax])

    def radius(self) -> str | None:
        fig, (ax,) = self._fig()
        r, rel = self.d.state["R"], self.d.state["R_rel"]
        ok = np.isfinite(r) & np.isfinite(rel) & (rel > 0)
        ax.plot(self.ts, self.s("R"), color="C0", lw=1.2, label="R estimate")
        if ok.any():
            # R/nominal is R on another scale: one curve, a second axis, not two curves on top
            nominal = float(np.median(r[ok] / rel[ok]))
            ax.axhline(nominal, color="k", lw=0.8, ls=":", label=f"nominal {nominal:.4f} m")
            sec = ax.secondary_yaxis("right", functions=(lambda x: x / nominal, lambda q: q * nominal))
            sec.set_ylabel("R / nominal")
        for i, a in enumerate(x for x in self.f.alerts if x.name == "SKID"):
            ax.axvspan(a.t_on, a.t_on + a.duration(self.f.duration_s), color="#d62728", alpha=0.15,
                       label="SKID" if i == 0 else None)
        ax.set_ylabel("R (m)")
        ax.set_title("Front tyre rolling radius R (left) and R/nominal (right)")
        return self._finish(fig, [ax])

    def stiffness(self) -> str | None:
        fig, (ax,) = self._fig()
        ax.plot(self.ts, self.s("C_af") / 1e3, lw=1.2, label="C_af (front)")
        ax.plot(self.ts, self.s("C_ar") / 1e3, lw=1.2, label="C_ar (rear)")
        ax.set_ylabel("cornering stiffness (kN/rad)")
        ax.set_title("Cornering stiffnesses")
        return self._finish(fig, [ax])

    def slip(self) -> str | None:
        fig, (ax,) = self._fig()
        ax.plot(self.ts, np.degrees(self.s("alpha_f")), lw=1.0, label="alpha_f (front)")
        ax.plot(self.ts, np.degrees(self.s("alpha_r")), lw=1.0, label="alpha_r (rear)")
        thr = slip_threshold_deg(self.d)
        for y in (thr, -thr):
            ax.axhline(y, color="r", ls="--", lw=0.8, label=f"+-{thr:g} deg" if y > 0 else None)
        ax.set_ylabel("slip angle (deg)")
        ax.set_title(f"Slip angles, with the {thr:g} deg alert lines")
        return self._finish(fig, [ax])

    def innovations(self) -> str | None:
        kinds = sorted(self.d.innovations)
        if not kinds:
            return None
        rows = [(k, j) for k in kinds for j in range(self.d.innovations[k].innovation.shape[1])]
        fig, axs = self._fig(h=2.1 * len(rows) + 0.6, rows=len(rows))
        units = {"gnss_pos": "m", "speed": "m/s", "heading": "rad", "course": "rad"}
        comp = {"gnss_pos": ("east", "north")}
        for ax, (k, j) in zip(axs, rows):
            inn = self.d.innovations[k]
            sl = decimate(len(inn.t))
            t = inn.t[sl] - self.t0
            e, s, g = inn.innovation[sl, j], inn.std[sl, j], inn.gated[sl]
            ax.fill_between(t, -2 * s, 2 * s, color="0.8", lw=0, label="+-2 sigma", step="mid")
            ax.plot(t[~g], e[~g], ".", ms=2.5, color="C0", label="accepted")
            lim = 3 * np.nanpercentile(np.abs(s), 95) if np.isfinite(s).any() else 0.0
            if lim > 0:
                ax.set_ylim(-lim, lim)
            if g.any():
                # a gated innovation is often far outside the band: pin it to the edge, still seen
                eg = np.clip(e[g], -0.93 * lim, 0.93 * lim) if lim > 0 else e[g]
                ax.plot(t[g], eg, "x", ms=7, mew=1.5, color="r", label="gated", zorder=4)
            name = comp.get(k, ())[j] if j < len(comp.get(k, ())) else (str(j) if inn.innovation.shape[1] > 1 else "")
            ax.set_ylabel(f"{printable(k, 40)} {name}\n({units.get(k, '')})".replace("  ", " "), fontsize=9)
        axs[0].set_title("Innovations against +-2 sigma (innovation_std); gated ones in red (clipped)")
        return self._finish(fig, axs)


def fix_enu(data: LogData) -> tuple[np.ndarray, np.ndarray]:
    """The received fixes in the estimate's ENU frame (m): the tangent plane at a state whose
    lat/lon and x/y are both known, shifted by that state's x/y."""
    from navd.estimator.geo import LocalFrame

    st, fx = data.state, data.fixes
    ok = np.isfinite(st["lat"]) & np.isfinite(st["lon"]) & np.isfinite(st["x"])
    has = np.isfinite(fx["lat"]) & np.isfinite(fx["lon"])
    if not ok.any() or not has.any():
        return np.empty(0), np.empty(0)
    i = int(np.flatnonzero(ok)[0])
    frame = LocalFrame(st["lat"][i], st["lon"][i], 0.0)
    e = np.empty(int(has.sum()))
    n = np.empty_like(e)
    for k, (la, lo) in enumerate(zip(fx["lat"][has], fx["lon"][has])):
        e[k], n[k], _ = frame.to_enu(la, lo, 0.0)
    return e + st["x"][i], n + st["y"][i]


# ---------------------------------------------------------------------------------- HTML
_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:24px auto;max-width:1180px;color:#222;
background:#fff;line-height:1.4}
h1{font-size:24px;margin:0 0 4px}h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid #ddd;padding-bottom:4px}
table{border-collapse:collapse;font-size:14px}td,th{padding:3px 12px 3px 0;text-align:left;vertical-align:top}
th{color:#555;font-weight:600}table.facts td:first-child{color:#555;white-space:nowrap}
td.num{text-align:right;font-variant-numeric:tabular-nums}
img{width:100%;height:auto;border:1px solid #eee}.warn{color:#b00;font-weight:600}.note{color:#666}
.grid{display:grid;grid-template-columns:1fr 1fr;gap:0 40px}
"""


def _table(head: list[str], rows: list[list[Any]], cls: str = "") -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = []
    for r in rows:
        cells = []
        for c in r:
            num = isinstance(c, (int, float)) and not isinstance(c, bool)
            txt = _fmt(c) if isinstance(c, float) else str(c)
            cells.append(f"<td{' class=num' if num else ''}>{html.escape(txt)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table class='{cls}'><tr>{h}</tr>{''.join(body)}</table>"


#: (section id, title, plot method or None)
SECTIONS = (
    ("alerts", "Alert timeline", "alerts"),
    ("gnss", "GNSS quality and outages", "gnss"),
    ("trajectory", "Trajectory", "trajectory"),
    ("speed", "Speed", "speed"),
    ("heading", "Heading", "heading"),
    ("radius", "Tyre radius R and R/nominal", "radius"),
    ("stiffness", "Cornering stiffnesses", "stiffness"),
    ("slip", "Slip angles", "slip"),
    ("innovations", "Innovations", "innovations"),
    ("validity", "Input validity", None),
)


def render_html(data: LogData, facts: DriveFacts | None = None) -> str:
    """The report as one HTML document (plots inlined as base64 PNG)."""
    f = facts or summarize_drive(data)
    plots = _Plots(data, f)
    out = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
           f"<title>navd review: {html.escape(Path(f.file).name)}</title><style>{_CSS}</style></head><body>",
           f"<h1>navd review: {html.escape(Path(f.file).name)}</h1>",
           f"<p class='note'>report by navd {html.escape(__version__)}; times in s since the start of the log"
           f" ({html.escape(f.start_utc or 'n/a')}); positions ENU (m), angles CCW from east.</p>"]
    if not f.complete:
        out.append(f"<p class='warn'>This log was cut short ({html.escape(str(f.stop_reason))}): "
                   "it is shown up to its last complete chunk.</p>")
    rows = fact_rows(f)
    half = (len(rows) + 1) // 2
    out.append("<section id='facts'><h2>Facts</h2><div class='grid'>"
               + _table(["", ""], [list(r) for r in rows[:half]], "facts")
               + _table(["", ""], [list(r) for r in rows[half:]], "facts") + "</div>")
    if f.skipped:
        out.append(f"<p class='warn'>{f.skipped_total} messages of this log were skipped: the review cannot "
                   "use them (the facts and plots leave them out).</p>"
                   + _table(["topic", "messages", "why"], [[topic, n, why] for topic, by in f.skipped.items()
                                                            for why, n in sorted(by.items(), key=lambda kv: (-kv[1], kv[0]))]))
    out.append("</section>")
    for sid, title, method in SECTIONS:
        out.append(f"<section id='{sid}'><h2>{html.escape(title)}</h2>")
        if method is not None:
            png = getattr(plots, method)()
            if png is None:
                out.append(f"<p class='note'>No data for this plot in this log"
                           f"{' (no GNSS)' if sid in ('gnss',) else ''}.</p>")
            else:
                out.append(f"<img alt='{html.escape(title)}' src='data:image/png;base64,{png}'>")
        if sid == "alerts":
            out.append(_table(["alert", "on (s)", "off (s)", "duration (s)", "level", "text"],
                              [[a.name, a.t_on, "active" if a.t_off is None else a.t_off,
                                a.duration(f.duration_s), a.level, a.text] for a in f.alerts])
                       if f.alerts else "<p class='note'>No alert was raised.</p>")
        elif sid == "gnss":
            out.append(_table(["outage from (s)", "to (s)", "length (s)"], [[a, b, b - a] for a, b in f.outages])
                       if f.outages else "<p class='note'>No GNSS outage.</p>")
            if data.fix_rejections:
                reasons: dict[str, int] = {}
                for _, r in data.fix_rejections:
                    reasons[r] = reasons.get(r, 0) + 1
                out.append(_table(["rejected because", "fixes"], [[k, v] for k, v in sorted(reasons.items())]))
        elif sid == "innovations" and f.innovations:
            out.append(_table(["kind", "n", "gated", "% outside 2 sigma", "mean NIS"],
                              [[k, s["n"], s["gated"], s["outside_2sigma_pct"], s["nis_mean"]]
                               for k, s in f.innovations.items()]))
        elif sid == "validity":
            keys = sorted({k for c in f.validity.values() for k in c}, key=lambda k: (k != "ok", k))
            if f.validity:
                out.append(_table(["CAN message"] + [f"frames {k}" for k in keys],
                                  [[m] + [c.get(k, "") for k in keys] for m, c in f.validity.items()]))
            if f.inputs_valid_pct:
                out.append("<p></p>" + _table(["input", "valid (% of status reports)"],
                                              [[k, v] for k, v in f.inputs_valid_pct.items()]))
            if f.status:
                out.append("<p></p>" + _table(["counter (last status)", "value"], [[k, v] for k, v in f.status.items()]))
            if not f.validity and not f.status and not f.inputs_valid_pct:
                out.append("<p class='note'>No status message in this log.</p>")
        out.append("</section>")
    out.append("</body></html>\n")
    return "\n".join(out)


def write_report(data: LogData, out: str | os.PathLike, facts: DriveFacts | None = None) -> Path:
    """Write the HTML report of ``data`` to ``out``; returns its path."""
    out = Path(out)
    text = render_html(data, facts)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ReviewError(f"{printable(str(out))}: cannot write the report: {exc}") from exc
    return out


__all__ = ["load", "LogData", "DriveFacts", "AlertInterval", "Innovations", "summarize_drive", "summary_text",
           "render_html", "write_report", "fact_rows", "alert_intervals", "fix_enu", "decimate", "SECTIONS",
           "ReviewError", "OUTAGE_GAP_S", "MAX_POINTS"]
