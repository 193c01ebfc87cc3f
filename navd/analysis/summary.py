"""The facts of one drive (``summarize_drive``) and their text (``summary_text``).

The duration is the span of the received CAN traffic (the car's clock; GNSS arrives a receiver
latency later), else of the estimates. Facts come from the estimate (``/nav/state``): distance is
the integral of the estimated speed over time (a sum of noisy positions would grow with the
noise), the speed range its min and max. GNSS outages are gaps between received fixes longer than
``OUTAGE_GAP_S`` (and a drive with no fix at all); a rejected fix is one the sanity checks refused
(``gnss_rejected``) or the filter gated (``gnss_pos`` with a verdict other than ``accepted``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from navd.analysis.logdata import Innovations, LogData
from navd.config import parse_yaml
from navd.errors import ConfigError
from navd.estimator.alerts import AlertConfig
from navd.textsafe import printable

#: a gap between received GNSS fixes longer than this (s) counts as an outage
OUTAGE_GAP_S = 1.0
#: the slip-angle alert threshold drawn on the slip plot when the log's configuration does
#: not say (deg; navd.estimator.alerts' default)
SLIP_LINE_DEG = AlertConfig.slip_deg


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


def fmt(v: Any, unit: str = "", nd: int = 2) -> str:
    """A value for the summary, the report and a plot title: a float to ``nd`` places ("n/a"
    when not finite), then its unit."""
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
        ("duration", fmt(f.duration_s, "s")),
        ("distance", fmt(f.distance_m, "m", 1)),
        ("speed min/mean/max", f"{fmt(f.speed_min)} / {fmt(f.speed_mean)} / {fmt(f.speed_max)} m/s"),
        ("alerts raised", str(len(f.alerts))),
        ("GNSS fixes", f"{f.n_fixes} ({fmt(f.fix_rate_hz, 'Hz', 1)})"),
        ("GNSS std median/max", f"{fmt(f.fix_std_median_m)} / {fmt(f.fix_std_max_m)} m"),
        ("GNSS outages", f"{len(f.outages)} ({fmt(f.outage_total_s, 's', 1)} in all)"),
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
                     f"{fmt(s['nis_mean'], nd=3):>8}")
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
