# navd configuration. Every key is listed with its unit and default; every section but `car`
# may be left out. Relative paths are relative to the file that contains them. An unknown key,
# a wrong type or an impossible value stops navd with `error: FILE: KEY: reason`, exit status 78;
# `navd check-config FILE` checks a file and does nothing else.
# Every number has a physical range, written beside it as `range [lo, hi] unit` (both included):
# a value outside it, or infinite, is refused the same way. A config or car file must be a
# regular file of at most 256 KiB (a FIFO or a device is refused, not waited on); YAML anchors
# and aliases may be used, but a document may not expand beyond 2 x 256 Ki nodes and scalar
# characters (aliases counted at each use) nor nest deeper than 64 levels.

# The car profile: a mapping (schema in config/examples/reference-car.yaml) or the path of a
# YAML file whose top-level `car:` mapping is used. No default.
car: examples/reference-car.yaml

can:
  interface: socketcan         # python-can interface name; default socketcan
  channel: can0                # default can0
  bitrate: null                # bit/s; null = leave the interface as the system set it; range [5000, 1e6] bit/s; default null
  receive_own_messages: false  # default false
  reconnect_min_s: 0.1         # s, first retry after the bus fails; range [0.01, 60] s; default 0.1
  reconnect_max_s: 5.0         # s, retry interval doubles up to this; range [0.01, 3600] s; default 5.0

gnss:
  sources:                     # default: one gpsd source on 127.0.0.1:2947
    - type: gpsd               # gpsd | nmea | can (can: fixes in car.gnss_can)
      host: 127.0.0.1          # gpsd host; default 127.0.0.1
      port: 2947               # gpsd port; range [1, 65535]; default 2947
      # device: /dev/ttyACM0   # nmea: serial device; default null
      # baudrate: 9600         # nmea: bit/s; range [300, 4e6] bit/s; default 9600
      # path: null             # nmea: read this file instead of a device; default null
      min_std_m: 0.5           # m per axis, the best horizontal std this receiver may claim; range [0.001, 100] m; default 0.5
                               # (a smaller GST std or HDOP figure is raised to it; 0.5 standalone, ~0.02 RTK)
  latency_s: 0.1               # s, delay from a fix's time of validity to its arrival; range [0, 2] s; default 0.1
                               # (how late the receiver stamps: car.gnss_antenna.stamp_latency_s)
  uere_m: 3.0                  # m, position std = uere_m x HDOP when no accuracy is given; range [0.01, 100] m; default 3.0
  default_std_m: 2.5           # m, std when neither accuracy nor HDOP is given; range [0.01, 1000] m; default 2.5
  origin: null                 # origin of the local plane; null = the first good fix (default); or:
    # lat: 51.752              # deg; range [-90, 90] deg; no default
    # lon: -1.2577             # deg; range [-180, 180] deg; no default
    # alt: 0.0                 # m; range [-1000, 10000] m; default 0.0
  max_speed: 100.0             # m/s, fixes implying a faster speed are rejected; range [1, 200] m/s; default 100.0
  lost_after_s: 2.0            # s without a fix before GNSS is lost; range [0.1, 60] s; default 2.0

filter:                        # the estimator (navd.estimator.core.FilterConfig)
  backend: auto                # auto (numba when installed, else navd build-kernels' aot) | numba | aot | numpy; default auto
  relax: 0.5                   # relaxation gain lambda of the tyre-force update; range [0.01, 1]; default 0.5
  history_s: 1.0               # s, how late a measurement may be and still be applied at its own time; range [0.05, 10] s; default 1.0
  max_step_s: 0.05             # s, longest single prediction step (longer gaps are split); range [0.001, 0.5] s; default 0.05
  c_af: 100000.0               # N/rad, initial front cornering stiffness (axle); range [1000, 5e6] N/rad; default 100000
  c_ar: 110000.0               # N/rad, initial rear cornering stiffness (axle); range [1000, 5e6] N/rad; default 110000
  init_std_pos: 10.0           # m, initial position std (before the first fix); range [0.01, 10000] m; default 10
  init_std_nu: 0.5             # rad, initial course std once observed; range [0.001, 3.2] rad; default 0.5
  init_std_r_rel: 0.02         # initial std of R as a fraction of the nominal radius; range [0.001, 0.5]; default 0.02
  init_std_force: 500.0        # N, initial std of the lateral forces; range [1, 100000] N; default 500
  init_std_c_rel: 0.15         # initial std of the stiffnesses as a fraction; range [0.001, 1]; default 0.15
  q_pos: 0.05                  # m/sqrt(s), process noise on position; range [0, 10] m/sqrt(s); default 0.05
  q_nu: 0.02                   # rad/sqrt(s), process noise on course; range [0, 1] rad/sqrt(s); default 0.02
  q_r: 0.003                   # m/sqrt(s), random walk of R (acceleration shows as R drift); range [0, 0.1] m/sqrt(s); default 0.003
  q_force: 3000.0              # N/sqrt(s), process noise on the lateral forces; range [0, 100000] N/sqrt(s); default 3000
  q_c: 1000.0                  # (N/rad)/sqrt(s), random walk of the stiffnesses; range [0, 100000] (N/rad)/sqrt(s); default 1000
  q_r_lock: 0.3                # m/sqrt(s), R's noise in a lock-up with no rolling wheel; range [0, 1] m/sqrt(s); default 0.3
  slip_handling: true          # detect wheel lock/spin and drive the model with the rolling wheels; default true
  lock_ratio: 0.5              # wheel lock: front speed below this fraction of the reference; range [0.05, 0.95]; default 0.5
  lock_min_speed: 2.0          # m/s, wheel lock judged only above this reference speed; range [0.1, 20] m/s; default 2.0
  lock_max_decel: 10.0         # m/s^2, fastest plausible deceleration of a sliding car; range [1, 30] m/s^2; default 10
  spin_ratio: 1.15             # wheel spin: front above spin_ratio x rear + spin_margin; range [1.01, 3]; default 1.15
  spin_margin: 0.5             # m/s; range [0, 10] m/s; default 0.5
  gate_gnss_pos: 0.9999        # chi-square gate probability, GNSS position (1.0 = no gate); range [0.5, 1]; default 0.9999
  gate_course: 0.999           # ... course over ground; range [0.5, 1]; default 0.999
  gate_speed: 0.999            # ... speed over ground; range [0.5, 1]; default 0.999
  gate_heading: 0.999          # ... dual-antenna heading; range [0.5, 1]; default 0.999
  gate_pose: 0.99999           # ... direct pose observations (the paper's experiment); range [0.5, 1]; default 0.99999
  min_speed_for_course: 3.0    # m/s, course over ground used only above; range [0, 30] m/s; default 3.0
  min_speed_for_speed: 1.0     # m/s, GNSS speed used only above; range [0, 30] m/s; default 1.0
  gnss_std_course: 0.02        # rad, course std when the receiver gives none; range [0.001, 3.2] rad; default 0.02
  gnss_std_speed: 0.2          # m/s, speed std when the receiver gives none; range [0.01, 10] m/s; default 0.2
  reinit_after_gated: 10       # re-initialise position after this many consecutive gated fixes ...; range [1, 10000]; default 10
  reinit_after_s: 10.0         # s, ... spanning at least this long (shorter spells are multipath); range [0.1, 600] s; default 10
  reinit_max_jump_m: 100.0     # m, ... unless the jump is over this + reinit_max_jump_frac x the path; range [1, 10000] m; default 100
  reinit_max_jump_frac: 0.2    # the wheels drove since the last accepted fix (+ 5 sigma); range [0, 10]; default 0.2
                               # (a suspected spoof: ESTIMATE_DEGRADED at level 3, dead reckoning on)
  reinit_confirm_s: 30.0       # s, such a jump is made only after the fixes kept its offset this long; range [1, 3600] s; default 30
  c_min: 15000.0               # N/rad, lower bound of the stiffnesses; range [1000, 5e6] N/rad; default 15000
  c_max: 1000000.0             # N/rad, upper bound; range [1000, 5e6] N/rad; default 1000000
  max_slip: 0.3                # rad, largest slip angle the state may express (|F| <= C max_slip); range [0.01, 1.5] rad; default 0.3
  r_rel_min: 0.5               # lower bound of R / nominal radius; range [0.1, 1]; default 0.5
  r_rel_max: 5.0               # upper bound of R / nominal radius; range [1, 10]; default 5.0
  max_gap_s: 5.0               # s, a gap between inputs longer than this is not predicted across: the filter re-initialises (position and heading from the next fixes, R and stiffnesses kept); one input this far from the others' time is dropped, two are a step of the time; range [0.5, 60] s; default 5.0
  control_stale_s: 0.5         # s, a steer angle or wheel speeds older than this no longer drives the model (ESTIMATE_DEGRADED: can inputs stale); range [0.02, 10] s; default 0.5
  q_acc_stale: 1.0             # m/s^2/sqrt(s), the speed's random walk while the wheel speeds are stale and no GNSS speed is fresh; range [0, 20] m/s^2/sqrt(s); default 1.0
  q_force_stale: 3000.0        # N/sqrt(s), the tyre forces' random walk while the steer angle is stale; range [0, 100000] N/sqrt(s); default 3000
  gnss_bias_std_m: 1.0         # m per axis, the slowly varying part of the receiver's error that no filter averages away (multipath, atmosphere): added to the reported position std, never above the std the fixes claim; range [0, 100] m; default 1.0

alerts:                        # alert thresholds (navd.estimator.alerts.AlertConfig); times in s
  min_speed: 3.0               # m/s, slip and traction alerts judged only above; range [0.1, 50] m/s; default 3.0
  skid_r_rel: 1.3              # SKID when R / nominal exceeds this (the paper's signature); range [1.01, 10]; default 1.3
  skid_r_rate: 1.0             # 1/s, ... or when R / nominal rises faster than this; range [0.01, 100] 1/s; default 1.0
  skid_min_on_s: 0.02          # s, SKID raised after this long (or on a detected wheel lock); range [0, 10] s; default 0.02
  skid_min_off_s: 0.5          # s, SKID cleared after this long without; range [0, 60] s; default 0.5
  slip_deg: 4.0                # deg, SLIP_FRONT/REAR beyond this slip angle; range [0.1, 45] deg; default 4.0
  slip_hysteresis_deg: 0.5     # deg, cleared below slip_deg minus this; range [0, 10] deg; default 0.5
  slip_min_on_s: 0.2           # s; range [0, 10] s; default 0.2
  slip_min_off_s: 0.5          # s; range [0, 60] s; default 0.5
  slip_gnss_max_age_s: 0.3     # s, SLIP_* judge a dual-antenna fix's measured slip angle while this fresh, else the estimate's; range [0, 5] s; default 0.3
  traction_ratio: 0.5          # TRACTION_RISK when a stiffness is below this fraction of its learned value ...; range [0.01, 0.99]; default 0.5
  traction_min_lat_acc: 2.0    # m/s^2, ... judged only above this lateral acceleration; range [0.1, 20] m/s^2; default 2.0
  traction_min_on_s: 0.5       # s; range [0, 10] s; default 0.5
  traction_min_off_s: 1.0      # s; range [0, 60] s; default 1.0
  traction_learn_tau_s: 30.0   # s, time constant of the learned stiffness average; range [1, 3600] s; default 30
  gnss_lost_s: 2.0             # s without a fix before GNSS_LOST; range [0.1, 60] s; default 2.0
  degraded_std_m: 5.0          # m, ESTIMATE_DEGRADED above this position std; range [0.1, 1000] m; default 5.0
  degraded_gated: 5            # ... or after this many consecutive gated GNSS positions; range [1, 1000]; default 5
  degraded_reset_hold_s: 5.0   # s, ... or this long after a filter reset; range [0, 600] s; default 5.0

output:
  enabled: true                # transmit navd's messages; default true
  dbc: null                    # navd's output DBC; null = dbc/navd.dbc shipped with navd (default)
  base_id: 0x6A0               # frame id of NAVD_POS_LOCAL, the others follow; range [0, 0x1FFFFFFF]; default 0x6A0
                               # (in dbc/navd.dbc order: POS_LAT, POS_LON, MOTION, TYRE_PARAMS,
                               # TYRE_FORCES, UNCERTAINTY, ALERTS, STATUS = 0x6A1..0x6A8)
  ids: {}                      # per-message override, e.g. {NAVD_STATUS: 0x6B0}; range [0, 0x1FFFFFFF]; default {}
  extended: false              # 29-bit identifiers; default false
  state_hz: 50.0               # Hz, position/motion/tyres/uncertainty; range [0.1, 200] Hz; default 50
  alerts_hz: 10.0              # Hz, alerts (also sent at once on a change); range [0.1, 200] Hz; default 10
  status_hz: 1.0               # Hz, status; range [0.1, 100] Hz; default 1

log:
  dir: /var/log/navd           # MCAP log directory; default /var/log/navd
  max_file_mb: 256             # MB, start a new file beyond; range [0.1, 1e6] MB; default 256
  max_file_s: 3600             # s, start a new file beyond; range [1, 604800] s; default 3600
  retention_mb: 4096           # MB, delete the oldest files beyond; range [0.1, 1e8] MB; default 4096
  compression: zstd            # zstd | lz4 | none; default zstd

state_dir: /var/lib/navd       # persistent state (learned tyre radius, ...); default /var/lib/navd
