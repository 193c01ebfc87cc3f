"""The timestamped inputs of the estimator core: frozen values the CAN and GNSS layers, the
replay and the tests build. ``t`` is the time of validity in UTC epoch seconds on navd's clock
(a CAN frame's receive time; a fix's own time, mapped onto navd's clock, less the receiver's
latency), never the time it was processed.

The controls, at 80-100 Hz each, are named tuples: 0.35 us to build a ``WheelSpeeds`` against
1.2 us for a frozen dataclass. The fixes and poses, at 10 Hz, are dataclasses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

#: m, the per-axis 1-sigma of a fix that claims none (the ``gnss.default_std_m`` default, with
#: which the parsers fill in a fix without accuracy or HDOP)
DEFAULT_FIX_STD_M = 2.5


class SteerAngle(NamedTuple):
    """Road-wheel steer angle (rad, positive = left), already converted from the
    steering-wheel angle with the car profile's offset and ratio."""

    t: float
    delta: float


class WheelSpeeds(NamedTuple):
    """The four wheel speeds in m/s, as the car computes them with its own nominal radius
    (``omega = v / nominal_radius``). ``nan`` for a wheel the car does not report."""

    t: float
    fl: float
    fr: float
    rl: float = math.nan
    rr: float = math.nan

    @property
    def front(self) -> float:
        return 0.5 * (self.fl + self.fr)

    @property
    def rear(self) -> float:
        return 0.5 * (self.rl + self.rr)


@dataclass(frozen=True, slots=True)
class GnssFix:
    """One GNSS fix at its time of validity.

    lat, lon in degrees (WGS84), alt in metres; std_east/std_north: 1-sigma horizontal
    accuracy (m) of the antenna position; speed (m/s) and course (rad, counter-clockwise from
    east, i.e. ENU, *not* the NMEA clockwise-from-north track) over ground where given;
    heading (rad, ENU convention) only from dual-antenna receivers. ``nan`` = not given.
    mode: 0 no fix, 1 no fix (NMEA/gpsd "1"), 2 = 2D, 3 = 3D.
    """

    t: float
    lat: float
    lon: float
    alt: float = math.nan
    std_east: float = math.nan
    std_north: float = math.nan
    speed: float = math.nan
    course: float = math.nan
    heading: float = math.nan
    std_speed: float = math.nan
    std_course: float = math.nan
    std_heading: float = math.nan
    mode: int = 3
    source: str = "gnss"
    extra: dict = field(default_factory=dict, compare=False, hash=False)


@dataclass(frozen=True, slots=True)
class PoseObservation:
    """A direct observation of the pose of G, as in the paper's experiments: position (m, ENU)
    and heading psi (rad, counter-clockwise from east), with 1-sigma noise figures."""

    t: float
    x: float
    y: float
    psi: float
    std_xy: float
    std_psi: float


Input = SteerAngle | WheelSpeeds | GnssFix | PoseObservation
