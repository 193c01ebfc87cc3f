"""``navd review LOG.mcap [--out report.html] [--summary]``: what a drive's log says.

Without ``--summary`` it writes one self-contained HTML report (plots inlined; needs the
``review`` extra, matplotlib) and prints its path; with ``--summary`` it prints the same facts
as aligned text. See ``navd.analysis.review``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from navd.errors import UsageError
from navd.textsafe import printable


def _is_same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether ``a`` and ``b`` are one file (device and inode: through a symlink, a hard link
    or another spelling of the path); False when either does not exist."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _run(args: argparse.Namespace) -> int:
    from navd.analysis.review import load, summarize_drive, summary_text, write_report

    t = time.monotonic()
    if args.out:
        out: Path | None = Path(args.out)
    else:  # --summary alone writes no report
        out = None if args.summary else Path(args.log).with_suffix(".html")
    if out is not None and _is_same_file(out, args.log):
        raise UsageError(f"{printable(str(out))}: the report would overwrite the log it reads ({printable(args.log)}): "
                         "give --out another file")
    data = load(args.log)
    facts = summarize_drive(data)
    if args.summary:
        sys.stdout.write(summary_text(facts))
    if out is None:
        return 0
    path = write_report(data, out, facts)
    print(f"wrote {printable(str(path))} in {time.monotonic() - t:.1f} s", file=sys.stderr)
    print(printable(str(path)))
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
