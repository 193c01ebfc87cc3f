"""``navd review``: what one MCAP log says about a drive, as a report or as text.

    data = load(path)                  # the log's series, read once (a torn tail is tolerated)
    facts = summarize_drive(data)      # DriveFacts: duration, distance, speeds, alerts, GNSS, counts
    print(summary_text(facts))         # aligned "key  value" lines, for a terminal and grep
    write_report(data, "report.html")  # one self-contained HTML file, plots as base64 PNG

Units and frames: times in the report are seconds since the log's first message (the header gives
that instant in UTC); positions are ENU metres about the estimator's origin (x east, y north);
headings are degrees counter-clockwise from east, as navd's state (``navd.State``); slip angles in
degrees; stiffnesses in N/rad; R in metres and as R/nominal (``R_rel``). Strings from the log reach
the terminal only through ``textsafe.printable``.

The work is done by job in ``specs`` (what is read of each message), ``logdata`` (``load``),
``summary`` (the facts), ``plots`` and ``report`` (the HTML); this module is their front.
"""

from __future__ import annotations

from navd.analysis.logdata import Innovations, LogData, ReviewError, load
from navd.analysis.plots import MAX_POINTS, decimate, fix_enu
from navd.analysis.report import SECTIONS, render_html, write_report
from navd.analysis.specs import DIAGNOSTICS_SPECS, SPECS, problem
from navd.analysis.summary import (OUTAGE_GAP_S, SLIP_LINE_DEG, AlertInterval, DriveFacts, alert_intervals,
                                   fact_rows, slip_threshold_deg, summarize_drive, summary_text)

__all__ = ["load", "LogData", "DriveFacts", "AlertInterval", "Innovations", "summarize_drive", "summary_text",
           "render_html", "write_report", "fact_rows", "alert_intervals", "fix_enu", "decimate", "SECTIONS",
           "ReviewError", "OUTAGE_GAP_S", "MAX_POINTS", "SPECS", "DIAGNOSTICS_SPECS", "problem",
           "slip_threshold_deg", "SLIP_LINE_DEG"]
