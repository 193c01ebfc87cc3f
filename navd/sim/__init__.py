"""navd's driving simulator: a truth to test the filter against, and a car to put on the bus.

The car (``vehicle``) is a planar dynamic bicycle with yaw inertia, magic-formula tyres with
combined slip (friction ellipse), slip relaxation, wheel spin and lock-up under drive and brake
torque, load transfer, road friction, and a rolling radius that grows with speed; RK4 at 1 kHz,
deterministic. ``seed`` drives only the sensor noise. Scenarios: ``scenarios.SCENARIOS``.

Python API::

    from navd.sim import simulate, write
    r = simulate("paper", seed=0)      # SimResult: truth (100 Hz), can_frames, nmea, events, car
    write(r, "out/paper")              # can.log, gnss.nmea, gnss_times.csv, truth.csv, ...

Files written by ``write`` / ``navd sim``:

* ``can.log``: candump ``-L`` format ``(epoch) vcan0 ID#DATA``, the reference car
  (``dbc/reference_car.dbc``): STEERING and WHEEL_SPEEDS 100 Hz, ENGINE and BRAKE 50 Hz,
  GEAR and BODY 10 Hz.
* ``gnss.nmea``: GGA, RMC, GST (and HDT where the scenario has a dual antenna), one sentence
  per line, CRLF; ``gnss_times.csv``: per sentence, in the same order, ``t_emit`` (when it left
  the receiver, UTC epoch s, the can.log clock), ``t_valid`` (its fix time) and the type.
* ``truth.csv`` at 100 Hz; ``events.json`` (lock-ups, skids, GNSS outages and jumps with
  start/end UTC epoch s); ``car.json`` (the car's true parameters and the sensor set-up).

truth.csv columns (ENU about ``core.ORIGIN``; angles counter-clockwise from east):

    t             s      UTC epoch seconds, the clock of can.log
    x, y          m      ENU position of the centre of mass G
    lat, lon      deg    WGS84 position of G
    psi           rad    body heading (unwrapped)
    nu            rad    course: direction of travel of G (psi + beta)
    beta          rad    body side-slip angle atan2(vy, vx) (0 below 0.2 m/s)
    speed         m/s    speed of G
    vx, vy        m/s    velocity of G in the body frame (forward, left)
    yaw_rate      rad/s
    delta         rad    road-wheel steer angle (+ left)
    omega_f/_r    rad/s  front / rear wheel angular speed (axle mean)
    R_roll        m      true rolling radius
    kappa_f/_r    -      slip ratio (omega R - v)/v of the wheel (0 below 0.5 m/s); -1 = locked
    alpha_f/_r    rad    kinematic slip angle of the axle (+ gives + lateral force; 0 < 0.5 m/s)
    F_xf, F_yf    N      front axle tyre forces in the wheel frame (long., lateral, + left)
    F_xr, F_yr    N      rear axle
    F_zf, F_zr    N      axle loads
    ax, ay        m/s^2  body-frame acceleration from the tyre forces and drag
    mu            -      road friction
    T_drive       N m    drive torque at the front axle; T_brake_f, T_brake_r: brake torques
    wheel_locked  0/1    a wheel locked (slip < -0.9) while the car moves (> 1 m/s);
                         wheel_locked_f / wheel_locked_r per axle
    wheel_spin    0/1    front slip ratio > 0.3
    skid          0/1    car sliding: a wheel locked, or |alpha_f| or |alpha_r| > 6 deg moving
    gnss_outage   0/1    the receiver has no fix (time of validity)
    gnss_jump     m      size of the multipath jump added to the fix (0 = none)
    x_ant, y_ant  m      ENU position of the GNSS antenna (the lever arm applied)
"""

from navd.sim.core import (ORIGIN, T0, TRUTH_COLUMNS, SimResult, load_dbc, simulate, write)
from navd.sim.scenarios import SCENARIOS
from navd.sim.vehicle import CarParams

__all__ = ["simulate", "write", "SimResult", "SCENARIOS", "CarParams", "T0", "ORIGIN",
           "TRUTH_COLUMNS", "load_dbc"]
