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
    ratio: 15.3                    # steering-wheel angle / road-wheel angle; range [5, 40]
    offset: 1.8                    # deg: the sensor reads this when driving straight; range [-1000, 1000] (steering.unit)
    sign: 1
    counter: COUNTER               # 4 bits, +1 per frame
    checksum: CHECKSUM             # last byte
    checksum_algorithm: crc8_sae_j1850
    fault_signals: [STEER_FAULT]
    period: 0.01                   # s, nominal; range [0.001, 10] s
    # timeout: null                # s, late after this long without a frame; range [0.001, 60] s; null = 10 x period
  wheel_speeds:
    message: WHEEL_SPEEDS          # 0x1A0, 100 Hz, 1/32 km/h per bit, 0 below 0.3 km/h
    signals: {fl: WHEEL_SPEED_FL, fr: WHEEL_SPEED_FR, rl: WHEEL_SPEED_RL, rr: WHEEL_SPEED_RR}
    unit: km/h
    nominal_radius: 0.316          # m; the true rolling radius is 0.3128 m (+0.2 % at 27 m/s); range [0.1, 2] m
    counter: COUNTER
    checksum: CHECKSUM
    checksum_algorithm: crc8_sae_j1850
    fault_signals: []
    period: 0.01                   # s, nominal; range [0.001, 10] s
    # timeout: null                # s, late after this long without a frame; range [0.001, 60] s; null = 10 x period
  geometry:
    a: 1.20                        # m, G to front axle; range [0.1, 10] m
    b: 1.45                        # m, G to rear axle; range [0.1, 10] m
    mass: 1500.0                   # kg; range [100, 100000] kg
    track: 1.55                    # m; range [0.5, 3] m
  gnss_antenna:                    # the GNSS antenna from G, body frame
    forward: 0.8                   # m; range [-20, 20] m; default 0
    left: 0.0                      # m; range [-5, 5] m; default 0
    stamp_latency_s: 0.0           # s the receiver stamps its fixes late (here: at their validity); range [0, 1] s; default 0
  gnss_can: null                   # a receiver that puts its fixes on CAN (gnss source type can); or:
    # message: GNSS_FIX            # DBC message name or frame id
    # lat: LAT                     # signal, deg
    # lon: LON                     # signal, deg
    # accuracy: null               # signal, m; null = gnss.default_std_m
    # period: 0.1                  # s, nominal; range [0.01, 10] s; default 0.1
    # timeout: null                # s; range [0.01, 60] s; null = 10 x period
