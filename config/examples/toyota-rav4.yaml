# navd car profile: 2017/18 Toyota RAV4 (non-DSU), as in the comma2k19 drive in
# ../shared/data/comma2k19-rav4/. Usable as a car file (car: examples/toyota-rav4.yaml in a
# navd config) or on its own as a config with every other section at its default.
car:
  name: Toyota RAV4 2017 (comma2k19)
  dbc: ../../dbc/toyota_nodsu_pt_generated.dbc   # opendbc, MIT (dbc/LICENSE-opendbc)
  steering:
    message: STEER_ANGLE_SENSOR      # 0x25, about 83 Hz
    signal: STEER_ANGLE              # deg, 1.5 deg per bit, positive = left
    extra_signals: [STEER_FRACTION]  # deg, 0.1 deg per bit, added to STEER_ANGLE (as openpilot does)
    unit: deg
    ratio: 15.5                      # steering-wheel / road-wheel angle; a RAV4 is about 15 to 16
    offset: 0.0                      # deg
    sign: 1
    counter: null                    # 0x25 carries neither a counter nor a checksum
    checksum: null
    checksum_algorithm: none
    fault_signals: []
    period: 0.012                    # s
  wheel_speeds:
    message: WHEEL_SPEEDS            # 0xAA, about 83 Hz; 0.01 km/h per bit, offset -67.67 km/h
    signals: {fl: WHEEL_SPEED_FL, fr: WHEEL_SPEED_FR, rl: WHEEL_SPEED_RL, rr: WHEEL_SPEED_RR}
    unit: km/h
    nominal_radius: 0.355            # m, 225/65R17 rolling radius (the car's own constant is unknown)
    counter: null
    checksum: null
    checksum_algorithm: none
    fault_signals: []
    period: 0.012                    # s
  geometry:
    a: 1.18                          # m, G to front axle (wheelbase 2.66 m, 44 % of it)
    b: 1.48                          # m, G to rear axle
    mass: 1720.0                     # kg, kerb mass plus driver
    track: 1.60                      # m
  # m, the u-blox of the comma device near the windscreen; its fixes are stamped 0.1 s after
  # their time of validity (the data README: shifted by 0.1 s they are 0.54 m from the reference)
  gnss_antenna: {forward: 0.5, left: 0.0, stamp_latency_s: 0.1}
  gnss_can: null
