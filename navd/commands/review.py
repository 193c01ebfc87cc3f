"""``navd review LOG.mcap [--out report.html] [--summary]``: what a drive's log says.

Without ``--summary`` it writes one self-contained HTML report (plots inlined; needs the
``review`` extra, matplotlib) and prints its path; with ``--summary`` it prints the same facts
as aligned text. See ``navd.review``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from ..review import load, summarize_drive, summary_text, write_report

    t = time.monotonic()
    data = load(args.log)
    facts = summarize_drive(data)
    if args.summary:
        sys.stdout.write(summary_text(facts))
        if args.out is None:
            return 0
    out = Path(args.out) if args.out else Path(args.log).with_suffix(".html")
    path = write_report(data, out, facts)
    print(f"wrote {path} in {time.monotonic() - t:.1f} s", file=sys.stderr)
    print(path)
    return 0


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "review", help="report on a log: facts, alerts, GNSS, trajectory, estimates, innovations",
        description="Read one navd MCAP log (complete or cut short) and write a self-contained HTML "
                    "report with plots, or print its facts as text (--summary).")
    p.add_argument("log", metavar="LOG.mcap", help="a navd log")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="the HTML report to write (default: LOG with .html; with --summary: none)")
    p.add_argument("--summary", action="store_true", help="print the facts as text instead of a report")
    p.set_defaults(func=_run)
