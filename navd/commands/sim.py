"""``navd sim SCENARIO --out DIR [--seed N]``: simulate the reference car and write its logs."""

from __future__ import annotations

import argparse
import sys
import time


def _scenario_help() -> str:
    from navd.sim.scenarios import SCENARIOS

    lines = ["scenarios:"]
    for s in SCENARIOS.values():
        lines.append(f"  {s.name:13s} {s.duration:5.0f} s  {s.summary}")
    lines.append("")
    lines.append("writes DIR/can.log (candump -L, dbc/reference_car.dbc), gnss.nmea (GGA, RMC, GST,")
    lines.append("HDT), gnss_times.csv (emission time per sentence), truth.csv (100 Hz; columns and")
    lines.append("units in 'python -c \"import navd.sim; help(navd.sim)\"'), events.json, car.json.")
    lines.append("The car profile for these logs: config/examples/reference-car.yaml.")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from navd.sim import simulate, write

    t = time.monotonic()
    print(f"simulating {args.scenario} (seed {args.seed}) ...", file=sys.stderr)
    result = simulate(args.scenario, seed=args.seed)
    paths = write(result, args.out)
    print(f"wrote {len(result.can_frames)} CAN frames, {len(result.nmea)} NMEA sentences, "
          f"{len(result.truth['t'])} truth rows to {args.out} in {time.monotonic() - t:.1f} s",
          file=sys.stderr)
    for p in paths.values():
        print(p)
    return 0


class LazyEpilogFormatter(argparse.RawDescriptionHelpFormatter):
    """RawDescriptionHelpFormatter that accepts a callable epilog (or description), called only
    when help is printed: building the parser must not import ``navd.sim``, whose vehicle model
    imports numba, because ``navd run`` builds every command's parser and numba cannot even be
    imported under systemd's ``MemoryDenyWriteExecute=yes``."""

    def add_text(self, text):
        super().add_text(text() if callable(text) else text)


def scenario_name(name: str) -> str:
    """argparse ``type=`` for a scenario name, checked (and ``navd.sim`` imported) only when a
    scenario is actually parsed."""
    from navd.sim.scenarios import SCENARIOS

    if name not in SCENARIOS:
        raise argparse.ArgumentTypeError(
            f"invalid choice: {name!r} (choose from {', '.join(map(repr, SCENARIOS))})")
    return name


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="simulate the reference car: CAN log, NMEA and truth for a scenario",
        description="Simulate the reference car (planar dynamic bicycle, magic-formula tyres, "
                    "RK4 at 1 kHz) driving a named scenario, and write what its bus and GNSS "
                    "receiver would give, with the truth beside it.",
        epilog=_scenario_help, formatter_class=LazyEpilogFormatter)
    p.add_argument("scenario", type=scenario_name, metavar="SCENARIO",
                   help="one of the scenarios listed below")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.set_defaults(func=_run)
