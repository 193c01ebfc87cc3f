"""The review as one self-contained HTML page: the facts, then a section per ``SECTIONS`` entry
with its plot (inlined as base64 PNG) and its table."""

from __future__ import annotations

import html
import os
from pathlib import Path
from typing import Any

from navd import __version__
from navd.analysis.logdata import LogData, ReviewError
from navd.analysis.plots import Plots
from navd.analysis.summary import DriveFacts, fact_rows, fmt, summarize_drive
from navd.textsafe import printable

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
            txt = fmt(c) if isinstance(c, float) else str(c)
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
    plots = Plots(data, f)
    out = _head(f)
    for sid, title, method in SECTIONS:
        out.append(f"<section id='{sid}'><h2>{html.escape(title)}</h2>")
        if method is not None:
            png = getattr(plots, method)()
            if png is None:
                out.append(f"<p class='note'>No data for this plot in this log"
                           f"{' (no GNSS)' if sid in ('gnss',) else ''}.</p>")
            else:
                out.append(f"<img alt='{html.escape(title)}' src='data:image/png;base64,{png}'>")
        out += _tables(sid, data, f)
        out.append("</section>")
    out.append("</body></html>\n")
    return "\n".join(out)


def _head(f: DriveFacts) -> list[str]:
    """The page up to the sections: title, a cut-short warning, the facts and what was skipped."""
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
    return out


def _tables(sid: str, data: LogData, f: DriveFacts) -> list[str]:
    """The tables (or the note that there is nothing) under section ``sid``'s plot."""
    out = []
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
    return out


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
