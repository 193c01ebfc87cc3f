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

import numpy as np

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

DTYPE: Final = np.float64


def check_state(x: np.ndarray, name: str = "x") -> np.ndarray:
    """Assert the fixed shape and dtype of a state vector at a boundary."""
    if x.shape != (N_STATE,) or x.dtype != DTYPE:
        raise ValueError(f"{name} must be float64 of shape ({N_STATE},), got {x.dtype} {x.shape}")
    return x


def check_cov(p: np.ndarray, name: str = "P") -> np.ndarray:
    if p.shape != (N_STATE, N_STATE) or p.dtype != DTYPE:
        raise ValueError(f"{name} must be float64 of shape ({N_STATE}, {N_STATE}), got {p.dtype} {p.shape}")
    return p
