"""``navd sim SCENARIO --out DIR [--seed N]``: simulate the reference car and write its logs."""

from __future__ import annotations

import argparse
import sys
import time


def _scenario_help() -> str:
    from ..sim.scenarios import SCENARIOS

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
    from ..sim import simulate, write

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


def add_subparser(subparsers) -> None:
    from ..sim.scenarios import SCENARIOS

    p = subparsers.add_parser(
        "sim", help="simulate the reference car: CAN log, NMEA and truth for a scenario",
        description="Simulate the reference car (planar dynamic bicycle, magic-formula tyres, "
                    "RK4 at 1 kHz) driving a named scenario, and write what its bus and GNSS "
                    "receiver would give, with the truth beside it.",
        epilog=_scenario_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", choices=list(SCENARIOS), metavar="SCENARIO",
                   help="one of: " + ", ".join(SCENARIOS))
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.set_defaults(func=_run)
