"""Replay speed on the real RAV4 log (60 s, 135,468 frames, 579 fixes), x real time.

    python benchmarks/bench_replay.py [DATA_DIR] [--runs 3] [--profile]

Each run reads the files as ``navd replay`` does (``navd.replay.read_can_rows``, else
``read_can_log``; ``read_nmea``) and runs the Pipeline, with the MCAP output and without it (to
show the log's share); the figure is the median of ``--runs`` runs, after one warm-up run
(numba's compiled kernels load on first use). Wall time and process CPU time are both
reported. The last line is ``replay_speed_x_realtime: N``, drive time over the median *CPU*
time with MCAP output: on a shared machine the wall time is hostage to the other jobs (it was
twice the CPU time under a load of 3.6 on 2 CPUs), the CPU time much less so. ``--profile``
prints the top functions (cProfile) of one run with MCAP output.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "comma2k19-rav4"
CONFIG = REPO / "config" / "examples" / "toyota-rav4.yaml"


def one(cfg, data: Path, out: Path | None) -> tuple[float, float, float]:
    """(wall s, cpu s, drive s) of reading the inputs and replaying them."""
    from navd.replay import read_can_log, read_can_rows, read_nmea, run_events

    w0, c0 = time.perf_counter(), time.process_time()
    frames = read_can_rows(data / "can.log") or read_can_log(data / "can.log")
    fixes = read_nmea(data / "gnss_ublox.nmea", cfg)
    res = run_events(cfg, frames, fixes, out)
    return time.perf_counter() - w0, time.process_time() - c0, res.duration_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args(argv)
    from navd.config import load_config

    cfg = load_config(CONFIG)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        one(cfg, args.data, None)  # warm-up
        res = {}
        for label, target in (("without MCAP", None), ("with MCAP", out)):
            runs = [one(cfg, args.data, target) for _ in range(args.runs)]
            wall = statistics.median(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            drive = runs[0][2]
            res[label] = (wall, cpu, drive)
            print(f"{label:13s}: {drive:.1f} s of drive in {wall:.2f} s wall ({drive / wall:.1f}x), "
                  f"{cpu:.2f} s CPU ({drive / cpu:.1f}x)  [median of {args.runs}]")
        w_log = res["with MCAP"][1] - res["without MCAP"][1]
        print(f"MCAP log share: {w_log:.2f} s CPU of {res['with MCAP'][1]:.2f} s")
        if args.profile:
            import cProfile
            import pstats

            from navd.replay import read_can_log, read_can_rows, read_nmea, run_events

            frames = read_can_rows(args.data / "can.log") or read_can_log(args.data / "can.log")
            fixes = read_nmea(args.data / "gnss_ublox.nmea", cfg)
            pr = cProfile.Profile()
            pr.enable()
            run_events(cfg, frames, fixes, out)
            pr.disable()
            pstats.Stats(pr).sort_stats("tottime").print_stats(20)
    _, cpu, drive = res["with MCAP"]
    print(f"replay_speed_x_realtime: {drive / cpu:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
