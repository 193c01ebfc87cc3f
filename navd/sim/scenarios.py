"""The named driving scenarios: the driver's inputs at the integration rate, and GNSS events.

Each scenario gives, on the 1 kHz grid ``t = k*DT`` (s from the start):

* ``delta``: road-wheel steer angle (rad, + left), open loop;
* ``v_target`` and ``a_ff``: the speed the driver aims at (m/s) and its derivative;
* ``brake_f``, ``brake_r``, ``drive``: open-loop torques (N m) overriding the driver where >= 0;
* ``mu``: road friction;
* ``cs_gain``: the driver's counter-steer gain (delta += cs_gain * body slip angle).

and the GNSS receiver's trouble: outages ``(t_start, t_end)`` (s) and multipath jumps
``(t_start, t_end, d_east, d_north)`` (s, s, m, m). Times are seconds from the start of the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from navd.sim.vehicle import DT


@dataclass(frozen=True)
class Scenario:
    name: str
    summary: str                    # one line, for ``navd sim --help``
    duration: float                 # s
    build: Callable[[np.ndarray], dict]
    hdt: bool = False               # the receiver has a dual antenna and emits HDT heading
    outages: tuple = ()             # ((t_start, t_end), ...) s
    jumps: tuple = ()               # ((t_start, t_end, d_east, d_north), ...) s, s, m, m
    notes: dict = field(default_factory=dict)


def smooth(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """0 before t0, 1 after t1, a raised cosine between (continuous first derivative)."""
    x = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def speed_profile(t: np.ndarray, knots: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Target speed through knots [(t_i, v_i)], raised-cosine between consecutive knots;
    returns (v, dv/dt)."""
    v = np.full_like(t, knots[0][1])
    for (ta, va), (tb, vb) in zip(knots[:-1], knots[1:]):
        if vb != va:
            v += (vb - va) * smooth(t, ta, tb)
    return v, np.gradient(v, t)


def pulse(t: np.ndarray, start: float, ramp: float, hold: float, amp: float) -> np.ndarray:
    """A plateau of height amp: ramps up over ``ramp`` s from ``start``, holds, ramps down."""
    return amp * (smooth(t, start, start + ramp) - smooth(t, start + ramp + hold, start + 2 * ramp + hold))


def sine_steer(t: np.ndarray, start: float, period: float, cycles: float, amp: float) -> np.ndarray:
    """amp * sin(2 pi (t - start)/period) over ``cycles`` periods, zero elsewhere."""
    x = (t - start) / period
    on = (x >= 0) & (x <= cycles)
    return np.where(on, amp * np.sin(2 * np.pi * x), 0.0)


def _base(t: np.ndarray, mu: float = 1.0) -> dict:
    neg = -np.ones_like(t)
    return {"delta": np.zeros_like(t), "brake_f": neg.copy(), "brake_r": neg.copy(),
            "drive": neg.copy(), "mu": np.full_like(t, mu), "cs_gain": np.zeros_like(t)}


# --- paper ------------------------------------------------------------------------------------
PAPER_BRAKE_T = 33.0  # s: the emergency stop that locks the front wheels


def _paper(t: np.ndarray) -> dict:
    d = _base(t, mu=1.0)
    d["v_target"], d["a_ff"] = speed_profile(
        t, [(0, 0), (2, 0), (15, 26.8), (PAPER_BRAKE_T, 26.8), (PAPER_BRAKE_T + 0.01, 0.0)])
    d["a_ff"][t >= PAPER_BRAKE_T] = 0.0
    # the sharp left turn at 60 mph: about 5.5 m/s^2, roughly 90 degrees of heading
    d["delta"] = pulse(t, 18.0, 1.5, 6.2, 0.029)
    # emergency stop: the front brake demand exceeds the front grip, the fronts lock
    on = smooth(t, PAPER_BRAKE_T, PAPER_BRAKE_T + 0.15)
    d["brake_f"] = np.where(t >= PAPER_BRAKE_T, 5000.0 * on, -1.0)
    d["brake_r"] = np.where(t >= PAPER_BRAKE_T, 1100.0 * on, -1.0)
    return d


# --- slalom -----------------------------------------------------------------------------------
def _slalom(t: np.ndarray) -> dict:
    d = _base(t)
    d["v_target"], d["a_ff"] = speed_profile(t, [(0, 0), (1, 0), (11, 20.0), (52, 20.0), (60, 0.0)])
    d["delta"] = (sine_steer(t, 14.0, 2.5, 5, 0.022)
                  # double lane change: over to the left lane, on, and back
                  + sine_steer(t, 32.0, 2.6, 1, 0.020) + sine_steer(t, 37.0, 2.6, 1, -0.020))
    return d


# --- wet-slide --------------------------------------------------------------------------------
def _wet_slide(t: np.ndarray) -> dict:
    d = _base(t, mu=0.35)
    d["v_target"], d["a_ff"] = speed_profile(t, [(0, 0), (1, 0), (16, 16.0), (38, 16.0), (48, 0.0)])
    # front slide: far more steer than the wet road can take (the limit is near 0.03 rad)
    d["delta"] = pulse(t, 18.0, 1.0, 3.0, 0.10)
    # rear slide: a turn-in with a pull on the rear brake (handbrake), caught by counter-steer
    d["delta"] += pulse(t, 28.0, 0.6, 1.2, 0.06)
    d["brake_r"] = np.where((t >= 28.6) & (t < 29.2), 600.0, -1.0)
    d["drive"] = np.where((t >= 28.5) & (t < 32.0), 0.0, -1.0)  # off the throttle in the slide
    d["cs_gain"] = np.where(t >= 28.6, 1.5, 0.0)
    return d


# --- gnss-trouble -----------------------------------------------------------------------------
GNSS_OUTAGE = ((40.0, 55.0),)
GNSS_JUMPS = ((20.0, 23.0, 8.0, 0.0), (62.0, 64.0, -6.0, 10.4), (78.0, 82.0, 9.2, -11.8))


def _gnss_trouble(t: np.ndarray) -> dict:
    d = _base(t)
    d["v_target"], d["a_ff"] = speed_profile(t, [(0, 0), (2, 0), (10, 15.0), (90, 15.0), (98, 0.0)])
    # gentle curves (about 2 m/s^2), also through the outage, so dead reckoning has work to do
    d["delta"] = (pulse(t, 15.0, 1.5, 5.0, 0.028) + pulse(t, 45.0, 1.5, 6.0, -0.028)
                  + pulse(t, 70.0, 1.5, 4.0, 0.02))
    return d


# --- urban ------------------------------------------------------------------------------------
def _urban(t: np.ndarray) -> dict:
    d = _base(t)
    d["v_target"], d["a_ff"] = speed_profile(t, [
        (0, 0), (2, 0), (9, 13.0), (16, 13.0), (22, 0.0),     # to the first junction, stop
        (26, 0.0), (29, 5.0), (35, 5.0), (41, 14.0), (46, 14.0),  # right turn, away
        (50, 4.0), (54, 12.0), (58, 12.0), (63, 0.0),          # stop-and-go in traffic
        (70, 0.0), (73, 4.5), (80, 4.5), (86, 11.0), (92, 11.0), (98, 0.0), (105, 0.0)])
    d["delta"] = pulse(t, 29.3, 1.0, 2.6, -0.21) + pulse(t, 73.3, 1.0, 3.0, 0.21)
    return d


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("paper", "the paper's track: from rest to 60 mph (26.8 m/s), one sharp left turn "
             "(~5.5 m/s^2), then an emergency stop that locks the front wheels (skid) to a halt",
             42.0, _paper, hdt=True, notes={"brake_t": PAPER_BRAKE_T}),
    Scenario("slalom", "20 m/s: a five-cone slalom (2.5 s period), then a double lane change; "
             "slip angles stay under 2 deg, no wheel lock", 62.0, _slalom),
    Scenario("wet-slide", "wet road (mu 0.35), 16 m/s: an over-steered turn slides the front "
             "(understeer), then a handbrake turn slides the rear (oversteer)", 50.0, _wet_slide,
             hdt=True),
    Scenario("gnss-trouble", "15 m/s with gentle curves; GNSS outage of 15 s (40-55 s) and "
             "three multipath jumps of 8, 12 and 15 m lasting 2-4 s", 100.0, _gnss_trouble,
             outages=GNSS_OUTAGE, jumps=GNSS_JUMPS),
    Scenario("urban", "stop-and-go: stops at junctions, a right and a left turn at ~5 m/s, "
             "traffic waves, standstills; no slide, no lock", 106.0, _urban),
)}


INPUT_KEYS = ("delta", "v_target", "a_ff", "brake_f", "brake_r", "drive", "mu", "cs_gain")


def build_inputs(scenario: Scenario) -> tuple[np.ndarray, dict]:
    n = int(round(scenario.duration / DT))
    t = np.arange(n + 1) * DT
    d = scenario.build(t)
    for key in INPUT_KEYS:
        d[key] = np.ascontiguousarray(d[key], dtype=np.float64)
    return t, d
