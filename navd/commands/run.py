"""``navd run --config FILE``: the daemon (``navd.app.daemon.Daemon``) on the configured bus.

Exit status: 0 after SIGTERM/SIGINT or ``--max-seconds`` (ordered shutdown); 78 on a
configuration error; 69 when the bus cannot be opened at start and ``--exit-on-bus-error``
is given (without it navd keeps retrying with back-off and says so in its status); 75 when
another navd holds the state or the log directory (``navd.lock``).
"""

from __future__ import annotations

import argparse
import sys


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _run(args: argparse.Namespace) -> int:
    from navd.config import load_config
    from navd.app.daemon import Daemon, apply_overrides
    from navd.app.lock import lock_dirs

    config = load_config(args.config)
    config = apply_overrides(config, interface=args.interface, channel=args.channel,
                             log_dir=args.log_dir, state_dir=args.state_dir)
    # before anything reads the state or repairs a log: those of another navd are not ours
    dirs = {"state directory": config.state_dir}
    if not args.no_log:
        dirs["log directory"] = config.log.dir
    with lock_dirs(dirs):
        daemon = Daemon(config, logging_enabled=not args.no_log, status_every=args.status_every,
                        quiet=args.quiet, max_seconds=args.max_seconds,
                        exit_on_bus_error=args.exit_on_bus_error, out=sys.stdout)
        daemon.install_signal_handlers()
        return daemon.run()


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the navigation daemon on a CAN bus",
        description="Read steering and wheel speeds from CAN and fixes from GNSS, fuse them, and "
                    "write navd's state, alerts and status on the bus (dbc/navd.dbc), with an MCAP "
                    "log. The flags override the config file.",
        epilog="exit status: 0 after SIGTERM/SIGINT (ordered shutdown), 78 config error, 69 bus "
               "not available at start with --exit-on-bus-error, 75 another navd holds the state or "
               "log directory. Under systemd (Type=notify) it "
               "sends READY=1, STATUS= and WATCHDOG=1.")
    p.add_argument("--config", required=True, metavar="FILE", help="navd configuration (YAML)")
    p.add_argument("--interface", metavar="NAME", help="python-can interface (overrides can.interface)")
    p.add_argument("--channel", metavar="NAME", help="CAN channel, e.g. can0 (overrides can.channel)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--log-dir", metavar="DIR", help="MCAP log directory (overrides log.dir)")
    g.add_argument("--no-log", action="store_true", help="write no MCAP log")
    p.add_argument("--state-dir", metavar="DIR", help="learned parameters and GNSS origin (overrides state_dir)")
    p.add_argument("--status-every", type=_positive, metavar="S",
                   help="seconds between status lines (default 1 on a terminal, 10 otherwise)")
    p.add_argument("--quiet", action="store_true", help="no status or alert lines on stdout")
    p.add_argument("--max-seconds", type=_positive, metavar="S", help="stop (ordered shutdown) after S seconds")
    p.add_argument("--exit-on-bus-error", action="store_true",
                   help="exit 69 if the bus cannot be opened at start (default: retry with back-off)")
    p.set_defaults(func=_run)
