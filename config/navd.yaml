# navd configuration. Every key is listed with its unit and default; every section but `car`
# may be left out. Relative paths are relative to the file that contains them. An unknown key,
# a wrong type or an impossible value stops navd with `error: FILE: KEY: reason`, exit status 78;
# `navd check-config FILE` checks a file and does nothing else.

# The car profile: a mapping (schema in config/examples/reference-car.yaml) or the path of a
# YAML file whose top-level `car:` mapping is used. No default.
car: examples/reference-car.yaml

can:
  interface: socketcan         # python-can interface name; default socketcan
  channel: can0                # default can0
  bitrate: null                # bit/s; null = leave the interface as the system set it (default)
  receive_own_messages: false  # default false
  reconnect_min_s: 0.1         # s, first retry after the bus fails; default 0.1
  reconnect_max_s: 5.0         # s, retry interval doubles up to this; default 5.0

gnss:
  sources:                     # default: one gpsd source on 127.0.0.1:2947
    - type: gpsd               # gpsd | nmea | can (can: fixes in car.gnss_can)
      host: 127.0.0.1          # gpsd host; default 127.0.0.1
      port: 2947               # gpsd port; default 2947
      # device: /dev/ttyACM0   # nmea: serial device; default null
      # baudrate: 9600         # nmea: bit/s; default 9600
      # path: null             # nmea: read this file instead of a device; default null
  latency_s: 0.1               # s, receiver latency taken off fix times; default 0.1
  uere_m: 3.0                  # m, position std = uere_m x HDOP when no accuracy is given; default 3.0
  default_std_m: 2.5           # m, std when neither accuracy nor HDOP is given; default 2.5
  min_speed_for_course: 3.0    # m/s, course over ground not used below; default 3.0
  origin: null                 # {lat: deg, lon: deg, alt: m} of the local plane; null = first fix (default)
  max_speed: 100.0             # m/s, fixes implying a faster speed are rejected; default 100.0
  lost_after_s: 2.0            # s without a fix before GNSS is lost; default 2.0

# filter: {}    # the estimator (navd.core.FilterConfig); defaults documented there
# alerts: {}    # the alert thresholds (navd.alerts.AlertConfig); defaults documented there

output:
  enabled: true                # transmit navd's messages; default true
  dbc: null                    # navd's output DBC; null = dbc/navd.dbc shipped with navd (default)
  base_id: 0x6A0               # frame id of NAVD_POS_LOCAL; the others follow in dbc/navd.dbc order
                               # (POS_LAT, POS_LON, MOTION, TYRE_PARAMS, TYRE_FORCES, UNCERTAINTY,
                               # ALERTS, STATUS = 0x6A1..0x6A8); default 0x6A0
  ids: {}                      # per-message override, e.g. {NAVD_STATUS: 0x6B0}; default {}
  extended: false              # 29-bit identifiers; default false
  state_hz: 50.0               # Hz, position/motion/tyres/uncertainty; default 50
  alerts_hz: 10.0              # Hz, alerts (also sent at once on a change); default 10
  status_hz: 1.0               # Hz, status; default 1

log:
  dir: /var/log/navd           # MCAP log directory; default /var/log/navd
  max_file_mb: 256             # MB, start a new file beyond; default 256
  max_file_s: 3600             # s, start a new file beyond; default 3600
  retention_mb: 4096           # MB, delete the oldest files beyond; default 4096
  compression: zstd            # zstd | lz4 | none; default zstd

state_dir: /var/lib/navd       # persistent state (learned tyre radius, ...); default /var/lib/navd
