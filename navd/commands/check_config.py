"""``navd check-config FILE``: load and validate a config file, print a summary, do nothing else.

Exit status 0 when the file is valid; on an error prints ``error: FILE: KEY: reason`` and exits
78 (EX_CONFIG), like navd itself does at start.
"""

from __future__ import annotations

import argparse

from navd.config import Config, find_message, load_config, load_dbc
from navd.textsafe import printable


def summary(cfg: Config) -> str:
    """One paragraph: car, DBC, input and output ids, GNSS sources."""
    car = cfg.car
    db = load_dbc(car.dbc)
    steer = find_message(db, car.steering.message)
    wheels = find_message(db, car.wheel_speeds.message)
    out = cfg.output
    ids = out.frame_ids
    sources = ", ".join(
        f"gpsd {s.host}:{s.port}" if s.type == "gpsd"
        else f"nmea {s.device or s.path}" if s.type == "nmea" else "can"
        for s in cfg.gnss.sources
    ) or "none"
    sources = printable(sources)
    return (
        f"{printable(str(cfg.file))}: valid (sha256 {cfg.hash[:12]}). Car {printable(repr(car.name), 80)}, "
        f"DBC {printable(car.dbc.name)}: "
        f"steering {steer.name} 0x{steer.frame_id:X} (ratio {car.steering.ratio:g}), "
        f"wheel speeds {wheels.name} 0x{wheels.frame_id:X} ({car.wheel_speeds.unit}, "
        f"nominal radius {car.wheel_speeds.nominal_radius:g} m). "
        f"CAN {cfg.can.interface}:{cfg.can.channel}. Output {'on' if out.enabled else 'off'}, "
        f"ids 0x{min(ids.values()):X}..0x{max(ids.values()):X} from {out.dbc_path.name} "
        f"(state {out.state_hz:g} Hz, alerts {out.alerts_hz:g} Hz, status {out.status_hz:g} Hz). "
        f"GNSS sources: {sources}."
    )


def _run(args: argparse.Namespace) -> int:
    cfg = load_config(args.file)
    print(summary(cfg))
    return 0


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "check-config",
        help="validate a navd config file and exit",
        description="Load and validate FILE as navd does at start; exit 0 if valid, 78 if not.",
    )
    parser.add_argument("file", metavar="FILE", help="navd YAML config file")
    parser.set_defaults(func=_run)
