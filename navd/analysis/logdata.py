"""One navd MCAP log read once into the arrays the review works on (``load``).

A file cut short is read up to its last whole chunk; a message that does not fit
``navd.analysis.specs.SPECS`` is skipped and counted. Times are UTC epoch seconds.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navd.analysis.specs import DIAGNOSTICS_SPECS, MAX_BATCH_FRAMES, SPECS, problem
from navd.errors import LogError
from navd.log.reader import RecordScan, scan_records
from navd.textsafe import printable

_STATE_KEYS = ("t", "x", "y", "lat", "lon", "speed", "heading", "course", "R", "R_rel", "C_af", "C_ar",
               "alpha_f", "alpha_r", "std_x", "std_y", "std_speed", "wheel_locked")
_FIX_KEYS = ("t", "lat", "lon", "std_east", "std_north", "speed", "course", "mode")
_CAN_N = re.compile(rb'^\{"n":(\d+)')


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
    from mcap.records import Message

    path = Path(path)
    scan = RecordScan()
    got = _Messages()
    for rec in scan_records(path, scan):
        if not isinstance(rec, Message):
            continue
        ch = scan.channels.get(rec.channel_id)
        if ch is None:
            got.skip("(no channel)", f"channel id {rec.channel_id} not defined before its message")
            continue
        got.take(ch.topic, rec.data, rec.log_time)
    if scan.header is None:
        raise ReviewError(f"{printable(str(path))}: not an MCAP file (no header record): "
                          f"{printable(scan.error or 'empty')}")
    return got.log_data(path, scan)


class _Messages:
    """What ``load`` keeps of the log's messages, in log order, until ``log_data`` makes arrays."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.can_frames: dict[str, int] = {}
        self.states: list[dict] = []
        self.fixes: list[dict] = []
        self.rejections: list[tuple[float, str]] = []
        self.diag: dict[str, list[dict]] = {}
        self.alerts: list[tuple[float, str, bool, Any, str]] = []
        self.events: list[tuple[float, int, str]] = []
        self.statuses: list[dict] = []
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.spans: dict[str, tuple[float, float]] = {}
        self.skipped: dict[str, dict[str, int]] = {}

    def skip(self, topic: str, why: str) -> None:
        by = self.skipped.setdefault(topic, {})
        by[why] = by.get(why, 0) + 1

    def used(self, topic: str, log_time: int) -> None:
        # the times of the messages the review uses (a skipped one's would stretch the drive)
        if log_time > 0:
            t = log_time * 1e-9
            self.t_first = t if self.t_first is None else min(self.t_first, t)
            self.t_last = t if self.t_last is None else max(self.t_last, t)
            a, b = self.spans.get(topic, (t, t))
            self.spans[topic] = (min(a, t), max(b, t))

    def take(self, topic: str, data: bytes, log_time: int) -> None:
        """One message: counted, then checked against ``SPECS`` and kept, or skipped."""
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if topic.startswith("/can/"):
            # a batch starts with its frame count: read that, not the whole columns
            m = _CAN_N.match(data)
            n = int(m.group(1)) if m else 1
            if n > MAX_BATCH_FRAMES:
                self.skip(topic, f"n: beyond {MAX_BATCH_FRAMES} frames")
                return
            self.can_frames[topic] = self.can_frames.get(topic, 0) + n
            self.used(topic, log_time)
            return
        spec = SPECS.get(topic)
        if spec is None:
            self.used(topic, log_time)
            return
        try:
            msg = json.loads(data)
        except (ValueError, RecursionError):  # a foreign or damaged file: the writer never writes that
            self.skip(topic, "not JSON")
            return
        why = problem(msg, spec)
        if why is None and topic == "/nav/diagnostics":
            kind = msg.get("kind")
            sub = "gnss_rejected" if kind == "gnss_rejected" else "update" if "innovation" in msg else None
            if sub is not None:
                why = problem(msg, DIAGNOSTICS_SPECS[sub])
        if why is not None:
            self.skip(topic, why)
            return
        self.used(topic, log_time)
        self._keep(topic, msg)

    def _keep(self, topic: str, msg: dict) -> None:
        if topic == "/nav/state":
            self.states.append(msg)
        elif topic == "/gnss/input":
            self.fixes.append(msg)
        elif topic == "/nav/diagnostics":
            kind = msg.get("kind")
            if kind == "gnss_rejected":
                self.rejections.append((float(msg["t"]), msg.get("reason") or ""))
            elif kind and "innovation" in msg:
                self.diag.setdefault(kind, []).append(msg)
        elif topic == "/nav/alerts":
            self.alerts.append((float(msg["t"]), msg["name"], msg["active"], msg.get("level"), msg.get("text") or ""))
        elif topic == "/nav/events":
            ts = msg["timestamp"]
            self.events.append((ts["sec"] + ts["nsec"] * 1e-9, msg.get("level") or 0, msg.get("message") or ""))
        else:
            self.statuses.append(msg)

    def log_data(self, path: Path, scan: RecordScan) -> LogData:
        """The messages kept, as ``LogData``'s arrays, with what ``scan`` read of the file."""
        statuses = self.statuses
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
            attachments={a.name: a.data for a in scan.attachments}, counts=self.counts, can_frames=self.can_frames,
            t_first=self.t_first, t_last=self.t_last, spans=self.spans,
            state={k: _col(self.states, k) for k in _STATE_KEYS}, fixes={k: _col(self.fixes, k) for k in _FIX_KEYS},
            fix_rejections=self.rejections, innovations={k: _innovations(rows) for k, rows in self.diag.items()},
            alert_changes=self.alerts, events=self.events,
            status_t=np.array([s["t"] for s in statuses], dtype=float),
            status_inputs={k: np.array(v) for k, v in inputs.items() if len(v) == len(statuses)},
            last_status=statuses[-1] if statuses else None, skipped=self.skipped)


def _innovations(rows: list[dict]) -> Innovations:
    """The update diagnostics of one kind as arrays (a missing component NaN)."""
    k = max(len(r["innovation"]) for r in rows)
    inn = np.full((len(rows), k), np.nan)
    std = np.full((len(rows), k), np.nan)
    for i, r in enumerate(rows):
        v = [math.nan if x is None else x for x in r["innovation"]]
        s = [math.nan if x is None else x for x in r.get("innovation_std") or []]
        inn[i, :len(v)] = v
        std[i, :len(s)] = s
    return Innovations(
        t=np.array([r["t"] for r in rows], dtype=float), innovation=inn, std=std,
        verdict=np.array([str(r.get("verdict")) for r in rows]),
        nis=np.array([math.nan if r.get("nis") is None else r["nis"] for r in rows], dtype=float))
