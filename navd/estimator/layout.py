"""The state and control layout, named once.

State x (8), in the local ENU plane (x east, y north; angles counter-clockwise from +x):

    X    x_G    m       east position of the centre of mass G
    Y    y_G    m       north position of G
    NU   nu     rad     course: direction of travel of G
    R    R      m       mean front tyre rolling radius
    FYF  F_yf   N       lateral force of the front (mean) tyre
    FYR  F_yr   N       lateral force of the rear (mean) tyre
    CAF  C_af   N/rad   front cornering stiffness
    CAR  C_ar   N/rad   rear cornering stiffness

Controls u (2):

    DELTA  delta  rad    road-wheel steer angle of the front wheel
    OMEGA  omega  rad/s  angular speed of the front wheel

Every module indexes the state through these names; no bare ``x[5]``.
"""

from __future__ import annotations

from typing import Final

X: Final = 0
Y: Final = 1
NU: Final = 2
R: Final = 3
FYF: Final = 4
FYR: Final = 5
CAF: Final = 6
CAR: Final = 7
N_STATE: Final = 8

#: position block, for 2x2 sub-matrices of P
POS: Final = slice(X, Y + 1)
#: tyre force block
FORCES: Final = slice(FYF, FYR + 1)

STATE_NAMES: Final = ("x", "y", "nu", "R", "F_yf", "F_yr", "C_af", "C_ar")
STATE_UNITS: Final = ("m", "m", "rad", "m", "N", "N", "N/rad", "N/rad")

DELTA: Final = 0
OMEGA: Final = 1
N_CONTROL: Final = 2

# The held controls and wheel-slip state (``Estimator.held``, see ``navd.estimator.control``): what a
# steer angle or wheel speeds input changes, and what the prediction reads. One flat float
# vector (flags as 0.0 / 1.0) so that a compiled step can take it and a rewind can copy it.
H_DELTA: Final = 0  # rad, the last steer angle
H_WHEEL: Final = 1  # m/s at nominal radius, the front wheels' mean speed
H_REAR: Final = 2  # m/s, the rear wheels' mean speed (NaN: not measured)
H_LOCKED: Final = 3  # 1.0 while the front wheels are locked
H_SPINNING: Final = 4  # 1.0 while the driven front wheels spin
H_REF_SPEED: Final = 5  # m/s, the reference speed while locked
H_GOOD_SPEED: Final = 6  # m/s, the last speed estimate outside a slip
H_GOOD_T: Final = 7  # s, its time
H_R_SAVED: Final = 8  # m, R when the slip began (restored when it ends)
H_RVAR_SAVED: Final = 9  # m^2, its variance
H_GNSS_SPEED: Final = 10  # m/s, the last GNSS speed (NaN: none)
H_GNSS_SPEED_T: Final = 11  # s, its time of validity
# the staleness of the control inputs (``navd.estimator.control.predict_stale``): a steer angle or wheel
# speeds older than K_STALE_S no longer drive the model
H_WHEEL_T: Final = 12  # s, the last valid wheel speeds (NaN: no time base yet, never stale)
H_STEER_T: Final = 13  # s, the last valid steer angle (NaN: as H_WHEEL_T)
H_STALE: Final = 14  # STALE_WHEELS + STALE_STEER bits of what is stale now
H_STALE_R: Final = 15  # m, R when the wheels went stale (restored when they are back)
H_STALE_RVAR: Final = 16  # m^2, its variance
H_STALE_CAF: Final = 17  # N/rad, C_af when the steer went stale (restored when it is back)
H_STALE_CAFVAR: Final = 18
H_STALE_CAR: Final = 19  # N/rad, C_ar likewise
H_STALE_CARVAR: Final = 20
H_GNSS_ACC: Final = 21  # m/s^2, the GNSS speed's rate between its last two values (stale wheels)
H_GNSS_PREV: Final = 22  # m/s, the GNSS speed before the last, and its time (s)
H_GNSS_PREV_T: Final = 23
N_HELD: Final = 24

# The constants of the control step (``navd.estimator.control``), from the car and the filter config,
# packed once into a float vector (``Estimator._k``): one argument for the compiled step.
K_MAX_STEP: Final = 0  # s, longest prediction step
K_RADIUS: Final = 1  # m, nominal wheel radius
K_LOCK_RATIO: Final = 2
K_LOCK_DECEL: Final = 3  # m/s^2
K_LOCK_MIN_SPEED: Final = 4  # m/s
K_SPIN_RATIO: Final = 5
K_SPIN_MARGIN: Final = 6  # m/s
K_SLIP_HANDLING: Final = 7  # 1.0: watch for lock and spin
K_C_MIN: Final = 8  # N/rad
K_C_MAX: Final = 9  # N/rad
K_MAX_SLIP: Final = 10  # rad
K_R_REL_MIN: Final = 11
K_R_REL_MAX: Final = 12
K_RESET_INFLATION: Final = 13
K_MAX_GAP: Final = 14  # s, a longer gap is not predicted across: the filter re-initialises
K_STALE_S: Final = 15  # s, a control input older than this is stale
K_Q_ACC: Final = 16  # m/s^2 per sqrt(s), the speed's random walk while no input tells it
K_Q_FORCE_STALE: Final = 17  # N per sqrt(s), the tyre forces' random walk while the steer is stale
K_GAP_VAR_POS: Final = 18  # m^2, the position variance after a gap (as at the start)
K_GAP_VAR_FORCE: Final = 19  # N^2, the tyre forces' variance after a gap
N_K: Final = 20
