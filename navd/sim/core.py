"""simulate(): the car's truth, the reference car's CAN traffic and the receiver's NMEA."""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
import numpy as np

from navd.io.can.checksums import crc8_sae_j1850, toyota_checksum
from navd.errors import DbcError, NavdError
from navd.sim import gnss as G
from navd.sim.scenarios import SCENARIOS, Scenario, build_inputs
from navd.sim.vehicle import DT, N_S, RC, REC_COLS, CarParams, integrate

#: start of every run: 2026-06-01T12:00:00Z (UTC epoch seconds); the clock of can.log
T0 = 1780315200.0
#: ENU origin: a road near Oxford (the paper's lab), WGS84 degrees and metres
ORIGIN = (51.7520, -1.2577, 60.0)
CHANNEL = "vcan0"
TRUTH_RATE = 100.0  # Hz

#: the reference car's sensors and the beliefs it computes its CAN signals with
STEER_RATIO = 15.3
STEER_OFFSET_DEG = 1.8       # sensor reads this at straight-ahead
STEER_NOISE_DEG = 0.04       # 1 sigma, before 0.1 deg quantisation
NOMINAL_RADIUS = 0.316       # m: the car's radius for wheel speeds (true R0 0.3128 m)
WHEEL_NOISE_KMH = 0.03       # 1 sigma, before 1/32 km/h quantisation
WHEEL_CUTOFF_KMH = 0.3       # the ABS sensor reads 0 below this
ANTENNA = (0.8, 0.0)         # m, (forward, left) of G
SENSOR_DELAY = 0.002         # s, sensor sample to frame on the bus
LOCK_SLIP = -0.9             # slip ratio beyond which a wheel counts as locked
SKID_ALPHA = math.radians(6.0)

DBC_PATH = Path(__file__).resolve().parents[2] / "dbc" / "reference_car.dbc"

TRUTH_COLUMNS = (
    "t", "x", "y", "lat", "lon", "psi", "nu", "beta", "speed", "vx", "vy", "yaw_rate",
    "delta", "omega_f", "omega_r", "R_roll", "kappa_f", "kappa_r", "alpha_f", "alpha_r",
    "F_xf", "F_yf", "F_xr", "F_yr", "F_zf", "F_zr", "ax", "ay", "mu", "T_drive",
    "T_brake_f", "T_brake_r", "wheel_locked", "wheel_locked_f", "wheel_locked_r",
    "wheel_spin", "skid", "gnss_outage", "gnss_jump", "x_ant", "y_ant")


@dataclass
class SimResult:
    """One simulated run.

    truth: column -> float64 array at 100 Hz (names and units: ``navd.sim`` docstring);
    fine: the 1 kHz record (rows, columns ``vehicle.REC_COLS``, t from 0);
    can_frames: the bus traffic in time order (timestamps on the truth clock);
    nmea: (emission time, sentence) in emission order; nmea_valid: the fix's time of
    validity for each sentence; events: scenario events (lock-up, GNSS outage/jumps);
    car: the reference car's true parameters and the sensor set-up."""

    scenario: str
    seed: int
    t0: float
    origin: tuple
    truth: dict
    fine: np.ndarray
    can_frames: list
    nmea: list
    nmea_valid: list
    events: list
    car: dict = field(default_factory=dict)


def load_dbc() -> cantools.database.can.Database:
    try:
        return cantools.database.load_file(str(DBC_PATH))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise DbcError(f"{DBC_PATH}: cannot load the reference car's DBC: {exc}") from exc


def _rng(seed: int, stream: int) -> np.random.Generator:
    # one stream per sensor, so adding a sensor never changes another's noise
    return np.random.default_rng([seed, stream])


def _frame_times(t_end: float, period: float, phase: float, rng: np.random.Generator) -> np.ndarray:
    n = int(math.floor((t_end - phase) / period)) + 1
    jitter = np.clip(rng.normal(0.0, 5e-5, n), -2e-4, 2e-4)
    return phase + np.arange(n) * period + jitter


def _idx(fine_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the 1 kHz sample a sensor reading at time t (s from start) was taken from."""
    return np.clip(np.floor((t - SENSOR_DELAY) / DT + 1e-9).astype(int), 0, len(fine_t) - 1)


def _wheel_omegas(f: np.ndarray, track: float) -> np.ndarray:
    """(n, 4) angular speeds of fl, fr, rl, rr (rad/s): the axle speed spread by the yaw rate."""
    r = f[:, RC["yaw_rate"]]
    vx = np.maximum(f[:, RC["vx"]], 0.5)
    half = 0.5 * track * r / vx
    wf, wr = f[:, RC["omega_f"]], f[:, RC["omega_r"]]
    return np.clip(np.stack([wf * (1 - half), wf * (1 + half), wr * (1 - half), wr * (1 + half)], 1),
                   0.0, None)


def _can_frames(fine: np.ndarray, duration: float, seed: int, db, track: float) -> list:
    """The car's bus from the fine-step truth: each message at its own rate, with its noise."""
    # long: one block per message of the reference bus (its rate, noise stream and checksum); split,
    # each would be a function of one call
    msgs = {m.name: m for m in db.messages}
    frames: list[tuple[float, int, bytes]] = []
    ft = fine[:, 0]

    def emit(name, times, rows, counter: bool, csum: str | None):
        m = msgs[name]
        for i, (ts, raw) in enumerate(zip(times, rows)):
            if counter:
                raw["COUNTER"] = i % 16
            if csum is not None:
                raw["CHECKSUM"] = 0
            data = bytearray(m.encode(raw, scaling=False, strict=False))
            if csum == "crc8":
                data[-1] = crc8_sae_j1850(m.frame_id.to_bytes(2, "big") + bytes(data[:-1]))
            elif csum == "toyota":
                data[-1] = toyota_checksum(m.frame_id, bytes(data))
            frames.append((float(ts), m.frame_id, bytes(data)))

    # STEERING, 100 Hz
    rng = _rng(seed, 1)
    ts = _frame_times(duration, 0.01, 0.0013, rng)
    k = _idx(ft, ts)
    swa = np.degrees(fine[k, RC["delta"]]) * STEER_RATIO + STEER_OFFSET_DEG
    swa_m = swa + rng.normal(0.0, STEER_NOISE_DEG, len(k))
    rate = np.gradient(np.degrees(fine[:, RC["delta"]]) * STEER_RATIO, DT)[k]
    emit("STEERING", ts, [{"STEER_ANGLE": int(round(a / 0.1)), "STEER_RATE": int(round(r)),
                           "STEER_FAULT": 0} for a, r in zip(swa_m, rate)], True, "crc8")
    # WHEEL_SPEEDS, 100 Hz: the car's own nominal radius
    rng = _rng(seed, 2)
    ts = _frame_times(duration, 0.01, 0.0057, rng)
    k = _idx(ft, ts)
    kmh = _wheel_omegas(fine[k], track) * NOMINAL_RADIUS * 3.6
    kmh = kmh + rng.normal(0.0, WHEEL_NOISE_KMH, kmh.shape) * (kmh > WHEEL_CUTOFF_KMH)
    kmh[kmh < WHEEL_CUTOFF_KMH] = 0.0
    raw = np.clip(np.round(kmh / 0.03125), 0, 8191).astype(int)
    emit("WHEEL_SPEEDS", ts, [{"WHEEL_SPEED_FL": int(a), "WHEEL_SPEED_FR": int(b),
                               "WHEEL_SPEED_RL": int(c), "WHEEL_SPEED_RR": int(d)}
                              for a, b, c, d in raw], True, "crc8")
    # ENGINE, 50 Hz (unrelated traffic)
    rng = _rng(seed, 3)
    ts = _frame_times(duration, 0.02, 0.0031, rng)
    k = _idx(ft, ts)
    td = fine[k, RC["T_drive"]]
    rpm = 800.0 + 28.0 * fine[k, RC["omega_f"]] + rng.normal(0, 5, len(k))
    emit("ENGINE", ts, [{"ENGINE_RPM": int(np.clip(r / 0.25, 0, 65535)),
                         "ACCEL_PEDAL": int(np.clip(t_ / 3000.0 * 100 / 0.5, 0, 255)),
                         "WHEEL_TORQUE": int(round(t_))} for r, t_ in zip(rpm, td)], True, "crc8")
    # BRAKE, 50 Hz: pressure ~ brake torque, Toyota checksum
    ts = _frame_times(duration, 0.02, 0.0113, _rng(seed, 4))
    k = _idx(ft, ts)
    tb = fine[k, RC["T_brake_f"]] + fine[k, RC["T_brake_r"]]
    emit("BRAKE", ts, [{"BRAKE_PRESSURE": int(np.clip(b / 40.0 / 0.1, 0, 4095)),
                        "BRAKE_PRESSED": int(b > 1.0), "ABS_ACTIVE": 0} for b in tb], False, "toyota")
    # GEAR and BODY, 10 Hz
    ts = _frame_times(duration, 0.1, 0.0371, _rng(seed, 5))
    emit("GEAR", ts, [{"GEAR": 3} for _ in ts], False, None)
    ts = _frame_times(duration, 0.1, 0.0593, _rng(seed, 6))
    k = _idx(ft, ts)
    dist = np.cumsum(np.hypot(fine[:, RC["vx"]], fine[:, RC["vy"]])) * DT
    emit("BODY", ts, [{"AMBIENT_TEMP": 2 * (18 + 40), "DOOR_OPEN": 0, "SEATBELT_UNLATCHED": 0,
                       "ODOMETER": int(120345.6 / 0.1 + d / 100.0)} for d in dist[k]], False, None)
    frames.sort(key=lambda f: (f[0], f[1]))
    return frames


def _antenna(f: np.ndarray):
    """Antenna ENU position (m) and velocity (m/s) from 1 kHz rows."""
    fwd, left = ANTENNA
    psi, r = f[:, RC["psi"]], f[:, RC["yaw_rate"]]
    c, s = np.cos(psi), np.sin(psi)
    xa = f[:, RC["x"]] + fwd * c - left * s
    ya = f[:, RC["y"]] + fwd * s + left * c
    vx, vy = f[:, RC["vx"]], f[:, RC["vy"]]
    ve = vx * c - vy * s - r * (fwd * s + left * c)
    vn = vx * s + vy * c + r * (fwd * c - left * s)
    return xa, ya, ve, vn


def _jump_at(sc: Scenario, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    de = np.zeros_like(t)
    dn = np.zeros_like(t)
    for t1, t2, e, n in sc.jumps:
        on = (t >= t1) & (t < t2)
        de[on] += e
        dn[on] += n
    return de, dn


def _outage_at(sc: Scenario, t: np.ndarray) -> np.ndarray:
    out = np.zeros(t.shape, bool)
    for t1, t2 in sc.outages:
        out |= (t >= t1) & (t < t2)
    return out


def _nmea(sc: Scenario, fine: np.ndarray, seed: int) -> tuple[list, list]:
    rng = _rng(seed, 10)
    step = int(round(1.0 / G.RATE / DT))
    kk = np.arange(step, len(fine), step)  # fixes valid at 0.1, 0.2, ... s
    tv = kk * DT
    f = fine[kk]
    xa, ya, ve, vn = _antenna(f)
    n = len(kk)
    dt = 1.0 / G.RATE
    be = G.gauss_markov(rng, n, G.SIGMA_BIAS, G.TAU_BIAS, dt)
    bn = G.gauss_markov(rng, n, G.SIGMA_BIAS, G.TAU_BIAS, dt)
    bu = G.gauss_markov(rng, n, G.SIGMA_UP, G.TAU_BIAS, dt)
    je, jn = _jump_at(sc, tv)
    e = xa + be + rng.normal(0, G.SIGMA_WHITE, n) + je
    nn = ya + bn + rng.normal(0, G.SIGMA_WHITE, n) + jn
    lat, lon, h = G._enu_to_wgs84(e, nn, bu, *ORIGIN)
    vem = ve + rng.normal(0, G.SIGMA_VEL, n)
    vnm = vn + rng.normal(0, G.SIGMA_VEL, n)
    hdg = (90.0 - np.degrees(f[:, RC["psi"]])) % 360.0 + rng.normal(0, G.SIGMA_HDT, n)
    sats = 9 + rng.integers(0, 3, n)
    lat_rate = rng.uniform(0.0, 0.004, n)  # receiver's processing jitter
    out = _outage_at(sc, tv)
    lines: list[tuple[float, str]] = []
    valid: list[float] = []
    for i in range(n):
        t_fix = T0 + tv[i]
        te = t_fix + G.LATENCY + lat_rate[i]
        ok = not out[i]
        spd = math.hypot(vem[i], vnm[i])
        trk = math.degrees(math.atan2(vem[i], vnm[i])) % 360.0 if spd > 0.1 else None
        sent = [G.gga(t_fix, lat[i], lon[i], ORIGIN[2] + bu[i], 1 if ok else 0, int(sats[i]), 0.9),
                G.rmc(t_fix, lat[i], lon[i], spd, trk, ok)]
        if ok:
            sent.append(G.gst(t_fix, G.REPORTED_STD, G.REPORTED_STD, G.SIGMA_UP))
            if sc.hdt:
                sent.append(G.hdt(hdg[i]))
        for j, s in enumerate(sent):
            lines.append((te + 0.001 * j, s))
            valid.append(t_fix)
    return lines, valid


def simulate(scenario: str, seed: int = 0, car: CarParams | None = None) -> SimResult:
    """Run a named scenario (``SCENARIOS``). The dynamics are deterministic; ``seed`` drives
    only the sensor noise. Raises NavdError for an unknown scenario."""
    if scenario not in SCENARIOS:
        raise NavdError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    sc = SCENARIOS[scenario]
    car = car or CarParams()
    t, d = build_inputs(sc)
    n = len(t) - 1
    fine = integrate(np.zeros(N_S), n, d["delta"], d["v_target"], d["a_ff"], d["brake_f"],
                     d["brake_r"], d["drive"], d["mu"], d["cs_gain"], car.vector(), 0.0)
    if not np.isfinite(fine).all():
        raise NavdError(f"scenario {scenario}: the integration diverged")
    db = load_dbc()
    frames = _can_frames(fine, sc.duration, seed, db, car.track)
    can_frames = [can.Message(timestamp=T0 + ts, arbitration_id=fid, data=data,
                              is_extended_id=False, channel=CHANNEL) for ts, fid, data in frames]
    nmea, nmea_valid = _nmea(sc, fine, seed)
    truth = _truth(sc, fine)
    events = _events(sc, truth)
    cd = car.as_dict()
    cd.update(steer_ratio=STEER_RATIO, steer_offset_deg=STEER_OFFSET_DEG,
              nominal_radius=NOMINAL_RADIUS, gnss_antenna={"forward": ANTENNA[0], "left": ANTENNA[1]},
              rolling_radius_at={str(v): float(car.rolling_radius(v)) for v in (0, 10, 20, 30)},
              gnss={"rate": G.RATE, "latency": G.LATENCY, "sigma_white": G.SIGMA_WHITE,
                    "sigma_bias": G.SIGMA_BIAS, "tau_bias": G.TAU_BIAS, "hdt": sc.hdt})
    return SimResult(scenario, seed, T0, ORIGIN, truth, fine, can_frames, nmea, nmea_valid,
                     events, cd)


def _truth(sc: Scenario, fine: np.ndarray) -> dict:
    step = int(round(1.0 / TRUTH_RATE / DT))
    f = fine[::step]
    tr = {name: f[:, RC[name]].copy() for name in REC_COLS if name in TRUTH_COLUMNS}
    t = f[:, 0]
    tr["t"] = T0 + t
    vx, vy = f[:, RC["vx"]], f[:, RC["vy"]]
    spd = np.hypot(vx, vy)
    beta = np.where(spd > 0.2, np.arctan2(vy, np.maximum(vx, 1e-9)), 0.0)
    tr["beta"] = beta
    tr["nu"] = f[:, RC["psi"]] + beta
    tr["speed"] = spd
    lat, lon, _ = G._enu_to_wgs84(f[:, RC["x"]], f[:, RC["y"]], np.zeros_like(t), *ORIGIN)
    tr["lat"], tr["lon"] = lat, lon
    moving = spd > 1.0
    lf = moving & (f[:, RC["kappa_f"]] < LOCK_SLIP)
    lr = moving & (f[:, RC["kappa_r"]] < LOCK_SLIP)
    tr["wheel_locked_f"] = lf.astype(float)
    tr["wheel_locked_r"] = lr.astype(float)
    tr["wheel_locked"] = (lf | lr).astype(float)
    tr["wheel_spin"] = (f[:, RC["kappa_f"]] > 0.3).astype(float)
    slide = (np.abs(f[:, RC["alpha_f"]]) > SKID_ALPHA) | (np.abs(f[:, RC["alpha_r"]]) > SKID_ALPHA)
    tr["skid"] = (lf | lr | (slide & moving)).astype(float)
    tr["gnss_outage"] = _outage_at(sc, t).astype(float)
    je, jn = _jump_at(sc, t)
    tr["gnss_jump"] = np.hypot(je, jn)
    xa, ya, _, _ = _antenna(f)
    tr["x_ant"], tr["y_ant"] = xa, ya
    return {name: np.asarray(tr[name], dtype=np.float64) for name in TRUTH_COLUMNS}


def _spans(t: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    f = np.concatenate([[0], flag.astype(int), [0]])
    starts = np.flatnonzero(np.diff(f) == 1)
    ends = np.flatnonzero(np.diff(f) == -1)
    return [(float(t[a]), float(t[min(b, len(t) - 1)])) for a, b in zip(starts, ends)]


def _events(sc: Scenario, tr: dict) -> list:
    t = tr["t"]
    ev = []
    for kind, col in (("front_lock", "wheel_locked_f"), ("rear_lock", "wheel_locked_r"),
                      ("skid", "skid"), ("wheel_spin", "wheel_spin")):
        ev += [{"kind": kind, "t_start": a, "t_end": b} for a, b in _spans(t, tr[col] > 0)]
    ev += [{"kind": "gnss_outage", "t_start": T0 + a, "t_end": T0 + b} for a, b in sc.outages]
    ev += [{"kind": "gnss_jump", "t_start": T0 + a, "t_end": T0 + b, "d_east": e, "d_north": n}
           for a, b, e, n in sc.jumps]
    return sorted(ev, key=lambda e: e["t_start"])


def write(result: SimResult, out_dir: str | os.PathLike) -> dict:
    """Write can.log (candump -L), gnss.nmea (one sentence a line), gnss_times.csv (emission
    and validity time per sentence, same order), truth.csv, events.json, car.json. Returns the
    paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / v for k, v in (("can", "can.log"), ("nmea", "gnss.nmea"),
                                     ("nmea_times", "gnss_times.csv"), ("truth", "truth.csv"),
                                     ("events", "events.json"), ("car", "car.json"))}
    with open(paths["can"], "w", newline="\n") as fh:
        for m in result.can_frames:
            fh.write(f"({m.timestamp:.6f}) {m.channel} {m.arbitration_id:03X}#{m.data.hex().upper()}\n")
    with open(paths["nmea"], "w", newline="") as fh:
        for _, s in result.nmea:
            fh.write(s + "\r\n")
    with open(paths["nmea_times"], "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["t_emit", "t_valid", "sentence"])
        for (te, s), tv in zip(result.nmea, result.nmea_valid):
            w.writerow([f"{te:.6f}", f"{tv:.3f}", s[1:6]])
    cols = list(result.truth)
    arr = np.column_stack([result.truth[c] for c in cols])
    with open(paths["truth"], "w", newline="") as fh:
        fh.write(",".join(cols) + "\n")
        fmt = {"t": "%.3f", "lat": "%.9f", "lon": "%.9f"}
        fmts = [fmt.get(c, "%.9g") for c in cols]
        np.savetxt(fh, arr, fmt=fmts, delimiter=",")
    paths["events"].write_text(json.dumps(result.events, indent=1) + "\n")
    paths["car"].write_text(json.dumps({"scenario": result.scenario, "seed": result.seed,
                                        "t0": result.t0, "origin": list(result.origin),
                                        "car": result.car}, indent=1) + "\n")
    return {k: str(v) for k, v in paths.items()}
