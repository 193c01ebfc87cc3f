"""``navd evaluate``: the filter against the simulator's truth (the paper's Results, and more).

    navd evaluate paper [--seed N] [--plots DIR]     the paper's experiment + realistic GNSS
    navd evaluate SCENARIO [--seed N]                 realistic GNSS on any scenario

Prints the figures the tests assert (``tests/test_results.py``) and, with ``--plots``, writes
the paper's Figures 4 and 5 (state errors with 2-sigma bounds; R, forces, stiffnesses).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

SCENARIO_NAMES = ("paper", "slalom", "wet-slide", "gnss-trouble", "urban")


def _alerts(rep, t0: float) -> str:
    if not rep.alerts:
        return "  (none)"
    return "\n".join(f"  {n:20s} {a - t0:7.2f} s .. {b - t0:7.2f} s" for n, a, b in rep.alerts)


def _run(args: argparse.Namespace) -> int:
    from navd.analysis.evaluate import gnss_experiment, paper_experiment, plot_paper
    from navd.sim import simulate

    print(f"simulating {args.scenario} (seed {args.seed}) ...", file=sys.stderr)
    sim = simulate(args.scenario, seed=args.seed)
    t0 = float(sim.truth["t"][0])
    if args.scenario == "paper":
        rep = paper_experiment(seed=args.seed, sigma_xy=args.sigma_xy, sigma_psi=math.radians(args.sigma_psi_deg),
                               sim=sim)
        print("== the paper's experiment: position and heading observed every step")
        print("\n".join(rep.lines()))
        print("alerts:")
        print(_alerts(rep, t0))
        if args.plots:
            for p in plot_paper(rep, Path(args.plots)):
                print(f"wrote {p}")
        print()
    g = gnss_experiment(args.scenario, args.seed, sim=sim)
    print("== realistic GNSS through NMEA")
    print("\n".join(g.lines()))
    print("alerts:")
    print(_alerts(g, t0))
    print("the truth, for comparison (slip beyond the alerts' 4 deg for over 0.2 s; wheel locked):")
    print(_truth_events(sim.truth, t0))
    return 0


def _truth_events(tr, t0: float) -> str:
    """The simulator's slides and lock-ups, as the alerts' spans are printed."""
    import numpy as np

    from navd.analysis.evaluate import truth_spans

    rows = []
    for name, on in (("front slip > 4 deg", np.degrees(np.abs(tr["alpha_f"])) > 4.0),
                     ("rear slip > 4 deg", np.degrees(np.abs(tr["alpha_r"])) > 4.0),
                     ("wheel locked", np.asarray(tr["wheel_locked"]) > 0)):
        for a, b in truth_spans(tr["t"], on):
            if name == "wheel locked" or b - a > 0.2:
                rows.append(f"  {name:20s} {a - t0:7.2f} s .. {b - t0:7.2f} s")
    return "\n".join(rows) if rows else "  (none)"


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="run the filter over a simulated drive and compare it with the truth",
        description="Run navd's pipeline over a simulated drive of the reference car and compare "
                    "the estimate with the simulator's truth. For 'paper', first the paper's own "
                    "experiment (position and heading observed every 10 ms with white noise: RMS "
                    "error and filter std as fractions of the noise, NEES, the SKID alert against "
                    "the lock-up), then a realistic receiver (10 Hz NMEA, 0.7 m white noise and a 1.2 m bias per axis, "
                    "100 ms latency).",
        epilog="The figures are asserted in tests/test_results.py.")
    p.add_argument("scenario", choices=SCENARIO_NAMES, metavar="SCENARIO", help="one of: " + ", ".join(SCENARIO_NAMES))
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    p.add_argument("--plots", metavar="DIR", help="paper only: write the Figure 4 and 5 plots (PNG) here")
    p.add_argument("--sigma-xy", type=float, default=1.0, help="paper only: position noise, m (default 1.0)")
    p.add_argument("--sigma-psi-deg", type=float, default=2.0, help="paper only: heading noise, deg (default 2)")
    p.set_defaults(func=_run)
