"""``navd replay``: the estimator over recorded inputs, as fast as it can (``navd.replay.run``).

    navd replay --config FILE --can LOG [--gnss NMEA] --out OUT.mcap
    navd replay LOG.mcap --out NEW.mcap [--config FILE]
    navd replay LOG.mcap --to-bus vcan0 [--interface socketcan] [--realtime]
    navd replay DIR --out OUTDIR [--jobs N] [--config FILE]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from navd.errors import ConfigError, NavdError
from navd.textsafe import printable


def _run(args: argparse.Namespace) -> int:
    try:
        return _replay(args)
    except NavdError as exc:
        # the message may carry a log's strings (attachment names, payloads): no control
        # characters to the terminal
        exc.args = (printable(str(exc), 1000),)
        raise


def _replay(args: argparse.Namespace) -> int:
    from navd.replay import run as R

    progress = None if args.no_progress else R.tty_progress(sys.stderr)
    if args.to_bus:
        src = args.log or args.can
        if src is None:
            raise ConfigError("--to-bus needs a LOG (navd .mcap or a python-can log) or --can", key="replay")
        return _to_bus(R, src, args)
    if args.log is not None and Path(args.log).is_dir():
        if args.out is None:
            raise ConfigError("a directory needs --out OUTDIR", key="replay")
        results = R.replay_dir(args.log, args.out, jobs=args.jobs, config=args.config)
        print(R.summary_table(results))
        for r in results:
            for note in r.notes():
                print(f"warning: {printable(Path(r.source).name)}: {note}", file=sys.stderr)
        return 1 if any(r.error for r in results) else 0
    if args.log is not None:
        if args.can or args.gnss:
            raise ConfigError("give either LOG.mcap or --can/--gnss, not both", key="replay")
        res = R.replay_mcap(args.log, args.out, args.config, progress=progress, log_process=not args.one_process)
    else:
        if args.can is None or args.config is None:
            raise ConfigError("give LOG.mcap, a directory, or --config FILE --can LOG", key="replay")
        res = R.replay_files(args.config, args.can, args.gnss, args.out, progress=progress,
                             log_process=not args.one_process)
    print(f"{res.frames} frames, {res.fixes} fixes, {res.states} states, {res.alerts_raised} alerts raised, "
          f"{res.duration_s:.1f} s of drive in {res.wall_s:.2f} s ({res.speed_x:.0f}x real time)"
          + (f" -> {res.out}" if res.out else ""), file=sys.stderr)
    for note in res.notes():
        print(f"warning: {note}", file=sys.stderr)
    return 0


def _to_bus(R, src: str, args: argparse.Namespace) -> int:
    import can

    from navd.errors import BusError

    notes: list[str] = []
    frames = R.frames_of(src, notes)
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)
    try:
        bus = can.Bus(channel=args.to_bus, interface=args.interface)
    except (can.CanError, OSError, ValueError) as exc:
        raise BusError(f"{args.interface} {args.to_bus}: cannot open the bus: {exc}") from exc
    try:
        n = R.play_to_bus(frames, bus, realtime=args.realtime)
    except (can.CanError, OSError) as exc:
        raise BusError(f"{args.interface} {args.to_bus}: send failed: {exc}") from exc
    finally:
        bus.shutdown()
    print(f"sent {n} frames on {args.to_bus}", file=sys.stderr)
    return 0


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="re-run the estimator over recorded CAN/NMEA files or navd MCAP logs",
        description="Run navd's pipeline over recorded inputs as fast as it can, writing the same "
                    "MCAP log navd run writes (same inputs, same bytes). Fix arrival times in an "
                    "NMEA file are taken as the sentence UTC (time of validity + gnss.latency_s).",
        epilog=__doc__.split("\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", nargs="?", metavar="LOG",
                   help="a navd .mcap log (its config and DBCs are used unless --config), or a directory of them")
    p.add_argument("--config", metavar="FILE", help="navd configuration (required with --can)")
    p.add_argument("--can", metavar="LOG", help="CAN log file: candump -L, ASC, BLF, ... (python-can)")
    p.add_argument("--gnss", metavar="NMEA", help="NMEA 0183 file")
    p.add_argument("--out", metavar="OUT", help="output .mcap file (a directory for a directory)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="processes for a directory (default: cores)")
    p.add_argument("--to-bus", metavar="CHANNEL", help="send the log's received frames on this CAN channel")
    p.add_argument("--interface", default="socketcan", help="python-can interface for --to-bus (default socketcan)")
    p.add_argument("--realtime", action="store_true", help="with --to-bus: pace frames by their recorded times")
    p.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    p.add_argument("--one-process", action="store_true",
                   help="write the MCAP log in this process (default: in a process of its own, on another "
                        "core, where one can run; the same bytes either way)")
    p.set_defaults(func=_run)
