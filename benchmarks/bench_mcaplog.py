"""Cost of logging CAN frames to MCAP: the RAV4 drive's 135,468 frames (60 s) through NavLog.

Side by side in one run: the batch encoding navd uses (navd.CanFrameBatch) and one message per
frame (navd.CanFrame): median cost of one ``can_rx`` call (what the receive loop waits for) and
the mean per frame including batch encoding, compression and fsync; median of 3 runs each.
Last line: ``can_rx_mean_us_per_frame: N`` (batch encoding).

    python benchmarks/bench_mcaplog.py [DATA_DIR]
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import can

from navd.log import NavLog

REPO = Path(__file__).resolve().parents[1]


def run(path: Path, frames, **kw) -> tuple[float, float]:
    ns = time.perf_counter_ns
    per = []
    log = NavLog(path, **kw)
    t0 = time.process_time()
    for m in frames:
        a = ns()
        log.can_rx(m)
        per.append(ns() - a)
    log.close()
    cpu = time.process_time() - t0
    return statistics.median(per) / 1e3, cpu / len(frames) * 1e6


def main() -> None:
    data = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO.parent / "shared" / "data" / "comma2k19-rav4"
    frames = list(can.CanutilsLogReader(data / "can.log"))
    drive = frames[-1].timestamp - frames[0].timestamp
    with tempfile.TemporaryDirectory() as d:
        rows = {}
        for enc in ("batch", "frame"):
            res = [run(Path(d) / f"{enc}{k}.mcap", frames, can_encoding=enc) for k in range(3)]
            rows[enc] = (statistics.median(r[0] for r in res), statistics.median(r[1] for r in res))
    print(f"{len(frames)} frames, {drive:.1f} s of drive; medians of 3 runs (CPU time)")
    for enc, (med, mean) in rows.items():
        print(f"  {enc:6s} can_rx median {med:6.2f} us   mean incl. encoding+compression+fsync {mean:6.2f} us/frame"
              f"   ({drive / (mean * len(frames) / 1e6):.0f}x real time, logging alone)")
    print(f"ratio frame/batch mean cost: {rows['frame'][1] / rows['batch'][1]:.1f}")
    print(f"can_rx_mean_us_per_frame: {rows['batch'][1]:.2f}")


if __name__ == "__main__":
    main()
