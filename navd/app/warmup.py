"""The estimator's compiled kernels loaded before the bus opens (``warm_up_estimator``)."""

from __future__ import annotations

import math

from navd.app.pipeline import Pipeline
from navd.config import Config


def warm_up_estimator(config: Config, seconds: float = 3.0) -> None:
    """Run a throwaway pipeline over a synthetic drive (steering and wheels at 100 Hz, fixes
    with speed, course and heading at 10 Hz, ``seconds`` long, 10 m/s east with a gentle
    weave) so that the filter's compiled kernels are loaded before the first real frame.

    Why: numba loads each kernel from its on-disk cache at its first call (and compiles it
    when the cache does not match). That is ~0.6 s on a PC, ~5 s inside User-Mode Linux from
    a matching cache and ~70 s there without one (measured by the test harness's
    ``warm_numba_cache``), and a daemon that stalls on its first inputs overflows its socket's
    receive queue and then runs seconds behind the bus. Nothing of the throwaway pipeline is
    kept: the real estimator starts fresh."""
    from navd.estimator.geo import LocalFrame
    from navd.estimator.inputs import GnssFix, SteerAngle, WheelSpeeds

    pipe = Pipeline(config, frame=LocalFrame(48.0, 11.0, 500.0), learned=None,
                    gnss_expected=True)
    est = pipe.estimator
    frame = est.frame
    v, t0 = 10.0, 1.0e9
    n = int(round(seconds * 100))
    for i in range(n + 1):
        t = t0 + 0.01 * i
        delta = 0.03 * math.sin(0.5 * (t - t0))
        est.process(SteerAngle(t, delta))
        est.process(WheelSpeeds(t, v, v, v, v))
        if i % 10 == 0:
            x = v * (t - t0)
            lat, lon, _ = frame.to_wgs84(x, 0.0, 0.0)
            fix = GnssFix(t, lat, lon, 500.0, std_east=1.0, std_north=1.0, speed=v, course=0.0,
                          heading=0.0, std_speed=0.1, std_course=0.05, std_heading=0.05,
                          source="warm-up")
            pipe.on_fix(fix, None, t_now=t)
    pipe.tick(t0 + seconds + 1.0)
    pipe.status(t0 + seconds + 1.0)
