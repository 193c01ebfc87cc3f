"""navd: a navigation daemon for road vehicles.

CAN (steering angle, wheel speeds) and GNSS fused in an extended Kalman filter built on
Julier & Durrant-Whyte's 8-state vehicle process model (ICRA 1995).
"""

__version__ = "0.1.0"
