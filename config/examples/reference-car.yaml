# navd's reference car: the simulated car of `navd sim` (dbc/reference_car.dbc).
# Schema: the navd car profile (see the config loader); paths relative to this file.
car:
  name: navd reference car
  dbc: ../../dbc/reference_car.dbc
  steering:
    message: STEERING              # 0x120, 100 Hz
    signal: STEER_ANGLE            # steering-wheel angle, 0.1 deg/bit, + left
    extra_signals: []
    unit: deg
    ratio: 15.3                    # steering-wheel angle / road-wheel angle
    offset: 1.8                    # deg: the sensor reads this when driving straight
    sign: 1
    counter: COUNTER               # 4 bits, +1 per frame
    checksum: CHECKSUM             # last byte
    checksum_algorithm: crc8_sae_j1850
    fault_signals: [STEER_FAULT]
    period: 0.01                   # s
  wheel_speeds:
    message: WHEEL_SPEEDS          # 0x1A0, 100 Hz, 1/32 km/h per bit, 0 below 0.3 km/h
    signals: {fl: WHEEL_SPEED_FL, fr: WHEEL_SPEED_FR, rl: WHEEL_SPEED_RL, rr: WHEEL_SPEED_RR}
    unit: km/h
    nominal_radius: 0.316          # m; the true rolling radius is 0.3128 m (+0.2 % at 27 m/s)
    counter: COUNTER
    checksum: CHECKSUM
    checksum_algorithm: crc8_sae_j1850
    fault_signals: []
    period: 0.01
  geometry:
    a: 1.20                        # m, G to front axle
    b: 1.45                        # m, G to rear axle
    mass: 1500.0                   # kg
    track: 1.55                    # m
  gnss_antenna: {forward: 0.8, left: 0.0, stamp_latency_s: 0.0}   # m from G, body frame; fixes stamped at their validity
  gnss_can: null
