"""navd on the real RAV4 drive (comma2k19, 60 s): antenna position against comma's reference.

    python benchmarks/eval_rav4.py [DATA_DIR] [--config FILE] [--outage-s 10]

DATA_DIR defaults to ``../shared/data/comma2k19-rav4`` beside the repository. Two replays of
the drive through ``navd.replay.run`` (the daemon's Pipeline), with the RAV4 profile
``config/examples/toyota-rav4.yaml``:

1. every fix: the horizontal distance (m) between navd's antenna estimate (``antenna_lat/lon``
   of each state output) and the reference pose interpolated at the state's time, over the
   states after the filter settled (``SETTLE_S`` after the first state), and the same for the
   raw fixes at their time of validity;
2. the fixes cut for ``--outage-s`` seconds in the middle of the drive: the largest error
   during the gap (dead reckoning on CAN only) and the time after the gap until the error is
   back under ``CONVERGED_M``.

The reference (ground_truth.csv) is the pose of the camera; the profile puts navd's antenna
at the same point (see its ``gnss_antenna``), so the two compare directly. The last two lines
are ``mean_error_m: N.NN`` and ``outage_max_error_m: N.NN``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "comma2k19-rav4"
DEFAULT_CONFIG = REPO / "config" / "examples" / "toyota-rav4.yaml"
SETTLE_S = 5.0  # s after the first state output before errors count (the filter converging)
CONVERGED_M = 1.2  # m: the outage is over when the error is back under this (the p95 goal)


@dataclass
class Reference:
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(t, self.t, self.lat), np.interp(t, self.t, self.lon)


def load_reference(data: Path) -> Reference:
    arr = np.genfromtxt(data / "ground_truth.csv", delimiter=",", names=True)
    return Reference(arr["t_utc_s"], arr["lat_deg"], arr["lon_deg"])


def errors_m(frame, ref: Reference, t: np.ndarray, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) between (lat, lon) at times t and the reference at t."""
    rlat, rlon = ref.at(t)
    e1, n1, _ = frame.to_enu(lat, lon, 0.0)
    e0, n0, _ = frame.to_enu(rlat, rlon, 0.0)
    return np.hypot(np.asarray(e1) - np.asarray(e0), np.asarray(n1) - np.asarray(n0))


def run(data: Path, config_path: Path, cut: tuple[float, float] | None = None):
    """Replay the drive (fixes with time of validity in ``cut`` removed); returns arrays t,
    antenna lat, lon of the state outputs and the fixes fed."""
    from navd.config import load_config
    from navd.replay.inputs import read_can_log, read_nmea
    from navd.replay.run import run_events

    cfg = load_config(config_path)
    frames = read_can_log(data / "can.log")
    fixes = read_nmea(data / "gnss_ublox.nmea", cfg)
    if cut is not None:
        fixes = [f for f in fixes if not cut[0] <= f[1].t < cut[1]]
    rows: list[tuple[float, float, float]] = []
    run_events(cfg, frames, fixes, None,
               on_state=lambda s: rows.append((s["t"], s["antenna_lat"], s["antenna_lon"])))
    a = np.array(rows, dtype=float)
    return a[:, 0], a[:, 1], a[:, 2], fixes


@dataclass
class Figures:
    raw_mean_m: float
    mean_m: float
    median_m: float
    p95_m: float
    max_m: float
    outage: tuple[float, float]
    outage_max_m: float
    reconverge_s: float  # s after the gap until the error is under CONVERGED_M (nan: never)


def evaluate(data: Path = DEFAULT_DATA, config_path: Path = DEFAULT_CONFIG, outage_s: float = 10.0) -> Figures:
    from navd.estimator.geo import LocalFrame

    ref = load_reference(data)
    frame = LocalFrame(float(ref.lat[0]), float(ref.lon[0]), 0.0)

    t, lat, lon, fixes = run(data, config_path)
    ok = (t >= t[0] + SETTLE_S) & np.isfinite(lat) & (t <= ref.t[-1])
    err = errors_m(frame, ref, t[ok], lat[ok], lon[ok])
    ft = np.array([f[1].t for f in fixes])
    fl = np.array([f[1].lat for f in fixes])
    fo = np.array([f[1].lon for f in fixes])
    inside = (ft >= ref.t[0]) & (ft <= ref.t[-1]) & np.isfinite(fl)
    raw = errors_m(frame, ref, ft[inside], fl[inside], fo[inside])

    mid = 0.5 * (ref.t[0] + ref.t[-1])
    cut = (mid - outage_s / 2, mid + outage_s / 2)
    t2, lat2, lon2, _ = run(data, config_path, cut)
    ok2 = np.isfinite(lat2) & (t2 <= ref.t[-1])
    t2, lat2, lon2 = t2[ok2], lat2[ok2], lon2[ok2]
    err2 = errors_m(frame, ref, t2, lat2, lon2)
    gap = (t2 >= cut[0]) & (t2 < cut[1])
    after = t2 >= cut[1]
    bad = np.nonzero(after & (err2 >= CONVERGED_M))[0]
    if not np.any(after):
        reconv = math.nan
    else:
        # the last sample after the gap still over the threshold (within 10 s of the gap)
        late = bad[t2[bad] < cut[1] + 10.0]
        reconv = float(t2[late[-1] + 1] - cut[1]) if late.size and late[-1] + 1 < t2.size else 0.0
    return Figures(float(raw.mean()), float(err.mean()), float(np.median(err)), float(np.percentile(err, 95)),
                   float(err.max()), cut, float(err2[gap].max()), reconv)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA, help="comma2k19-rav4 directory")
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    ap.add_argument("--outage-s", type=float, default=10.0)
    args = ap.parse_args(argv)
    if not (args.data / "can.log").exists():
        print(f"error: {args.data}: no can.log (give the comma2k19-rav4 directory)", file=sys.stderr)
        return 2
    f = evaluate(args.data, args.config, args.outage_s)
    print(f"raw fixes vs reference:        mean {f.raw_mean_m:.2f} m")
    print(f"navd antenna vs reference:     mean {f.mean_m:.2f} m, median {f.median_m:.2f}, "
          f"p95 {f.p95_m:.2f}, max {f.max_m:.2f} (after the first {SETTLE_S:.0f} s)")
    print(f"fixes cut for {args.outage_s:.0f} s ({f.outage[0] % 60:.1f} .. {f.outage[1] % 60:.1f} s of the minute): "
          f"max error in the gap {f.outage_max_m:.2f} m, back under {CONVERGED_M} m "
          f"{f.reconverge_s:.2f} s after it")
    print(f"p95_error_m: {f.p95_m:.2f}")
    print(f"reconverge_s: {f.reconverge_s:.2f}")
    print(f"mean_error_m: {f.mean_m:.2f}")
    print(f"outage_max_error_m: {f.outage_max_m:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
