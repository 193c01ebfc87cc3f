"""navd sim: scenarios' truth flags, the CAN log and NMEA read back by real readers."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from navd.gnss.sentences import nmea_checksum
from navd.io.can.checksums import crc8_sae_j1850, toyota_checksum
from navd.sim import T0, load_dbc, simulate, write
from navd.sim import core as C
from navd.sim.scenarios import PAPER_BRAKE_T, SCENARIOS
from navd.sim.vehicle import DT, RC

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def runs():
    return {name: simulate(name, seed=0) for name in SCENARIOS}


@pytest.fixture(scope="module")
def paper_dir(runs, tmp_path_factory):
    d = tmp_path_factory.mktemp("paper")
    write(runs["paper"], d)
    return d


def _digest(d: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}


def test_deterministic_given_seed(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    write(simulate("wet-slide", seed=7), a)
    write(simulate("wet-slide", seed=7), b)
    write(simulate("wet-slide", seed=8), c)
    assert _digest(a) == _digest(b)
    da, dc = _digest(a), _digest(c)
    assert da["truth.csv"] == dc["truth.csv"]  # the seed drives the sensors, not the car
    assert da["can.log"] != dc["can.log"] and da["gnss.nmea"] != dc["gnss.nmea"]


def test_paper_track_and_front_lock(runs):
    tr = runs["paper"].truth
    t = tr["t"] - T0
    assert tr["speed"].max() == pytest.approx(26.8, abs=0.1)
    assert math.degrees(tr["psi"][t > 30].mean()) == pytest.approx(90.0, abs=5.0)
    lock = tr["wheel_locked_f"] > 0
    onset = t[lock][0]
    assert PAPER_BRAKE_T < onset < PAPER_BRAKE_T + 0.4
    assert not lock[t < PAPER_BRAKE_T].any()
    k = np.flatnonzero(lock)[0]
    # at the onset the front wheel has (nearly) stopped while the car runs at speed
    assert tr["omega_f"][k] * tr["R_roll"][k] < 0.1 * tr["speed"][k] and tr["speed"][k] > 20
    assert tr["skid"][k] == 1.0 and tr["wheel_locked_r"].max() == 0.0
    assert tr["speed"][-1] < 0.05  # a halt
    assert np.degrees(np.abs(tr["alpha_f"][t < PAPER_BRAKE_T])).max() < 4.0


@pytest.mark.parametrize("name", ["slalom", "urban", "gnss-trouble"])
def test_no_slide_no_lock(runs, name):
    tr = runs[name].truth
    assert np.degrees(np.abs(tr["alpha_f"])).max() < 2.5
    assert np.degrees(np.abs(tr["alpha_r"])).max() < 2.5
    assert tr["wheel_locked"].max() == 0.0 and tr["skid"].max() == 0.0


def test_urban_standstills(runs):
    tr = runs["urban"].truth
    still = tr["speed"] < 0.01
    assert still.mean() > 0.15  # stops at junctions and a parked end
    assert tr["speed"].max() == pytest.approx(14.0, abs=0.2)


def test_wet_slide_front_then_rear(runs):
    tr = runs["wet-slide"].truth
    t = tr["t"] - T0
    front = (t > 18) & (t < 24)
    rear = (t > 28) & (t < 33)
    assert np.degrees(np.abs(tr["alpha_f"][front])).max() > 6.0
    assert np.degrees(np.abs(tr["alpha_r"][front])).max() < np.degrees(np.abs(tr["alpha_f"][front])).max()
    assert np.degrees(np.abs(tr["alpha_r"][rear])).max() > 6.0
    assert tr["skid"][front].any() and tr["skid"][rear].any()
    assert tr["mu"].max() == pytest.approx(0.35)


def test_can_log_reads_back_with_python_can(runs, paper_dir):
    frames = runs["paper"].can_frames
    back = list(can.LogReader(str(paper_dir / "can.log")))
    assert len(back) == len(frames)
    for m, b in zip(frames[::97], back[::97]):
        assert b.arbitration_id == m.arbitration_id and bytes(b.data) == bytes(m.data)
        assert b.timestamp == pytest.approx(m.timestamp, abs=1e-6) and b.channel == "vcan0"
    ts = np.array([b.timestamp for b in back])
    assert (np.diff(ts) >= 0).all() and ts[0] >= T0 and ts[-1] <= T0 + SCENARIOS["paper"].duration


def test_decoded_signals_match_truth(runs):
    r = runs["paper"]
    db = load_dbc()
    ws, st = db.get_message_by_name("WHEEL_SPEEDS"), db.get_message_by_name("STEERING")
    errs_w, errs_s, n_zero_at_rest = [], [], 0
    for m in r.can_frames:
        k = int(math.floor((m.timestamp - T0 - C.SENSOR_DELAY) / DT + 1e-9))
        f = r.fine[max(k, 0)]
        if m.arbitration_id == ws.frame_id:
            d = ws.decode(m.data)
            front = 0.5 * (d["WHEEL_SPEED_FL"] + d["WHEEL_SPEED_FR"])
            truth = f[RC["omega_f"]] * C.NOMINAL_RADIUS * 3.6
            if truth > 1.0:
                errs_w.append(front - truth)
            if f[RC["vx"]] == 0.0:
                n_zero_at_rest += d["WHEEL_SPEED_FL"] == 0 and d["WHEEL_SPEED_RR"] == 0
        elif m.arbitration_id == st.frame_id:
            d = st.decode(m.data)
            delta = math.radians((d["STEER_ANGLE"] - C.STEER_OFFSET_DEG) / C.STEER_RATIO)
            errs_s.append(delta - f[RC["delta"]])
    errs_w, errs_s = np.array(errs_w), np.array(errs_s)
    # quantisation 1/32 km/h and noise 0.03 km/h per wheel (0.021 on the mean of two)
    assert np.abs(errs_w).max() < 0.03125 / 2 + 5 * 0.03 / math.sqrt(2)
    assert abs(errs_w.mean()) < 0.005 and 0.015 < errs_w.std() < 0.03
    q = math.radians(0.1 / C.STEER_RATIO)
    assert np.abs(errs_s).max() < q / 2 + math.radians(5 * C.STEER_NOISE_DEG / C.STEER_RATIO)
    assert n_zero_at_rest >= 190  # the 2 s at rest read exactly 0


def test_counters_and_checksums(runs):
    db = load_dbc()
    by_id: dict[int, list] = {}
    for m in runs["slalom"].can_frames:
        by_id.setdefault(m.arbitration_id, []).append(bytes(m.data))
    for name in ("STEERING", "WHEEL_SPEEDS", "ENGINE"):
        msg = db.get_message_by_name(name)
        data = by_id[msg.frame_id]
        counters = [msg.decode(d)["COUNTER"] for d in data]
        assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
        assert all(d[-1] == crc8_sae_j1850(msg.frame_id.to_bytes(2, "big") + d[:-1]) for d in data)
    brake = db.get_message_by_name("BRAKE")
    assert all(d[-1] == toyota_checksum(brake.frame_id, d) for d in by_id[brake.frame_id])
    assert len(by_id) == 6 and len(by_id[0x120]) == pytest.approx(100 * 62, abs=2)


def _parse_gga(s: str):
    f = s.split("*")[0].split(",")
    if f[6] == "0":
        return None
    lat = (int(f[2][:2]) + float(f[2][2:]) / 60) * (1 if f[3] == "N" else -1)
    lon = (int(f[4][:3]) + float(f[4][3:]) / 60) * (1 if f[5] == "E" else -1)
    return lat, lon


def test_nmea_file_checksums_and_times(runs, paper_dir):
    lines = (paper_dir / "gnss.nmea").read_text().splitlines()
    times = (paper_dir / "gnss_times.csv").read_text().splitlines()[1:]
    assert len(lines) == len(times) == len(runs["paper"].nmea)
    kinds = set()
    for line, row in zip(lines, times):
        body, cs = line[1:].split("*")
        assert line[0] == "$" and int(cs, 16) == nmea_checksum(body)
        te, tv, kind = row.split(",")
        assert kind == body[:5]
        kinds.add(kind)
        assert 0.100 <= float(te) - float(tv) < 0.11  # the receiver's latency
        if kind in ("GPGGA", "GPRMC"):  # the sentence's own time is the time of validity
            hms = body.split(",")[1]
            tod = (float(tv) - T0) + 12 * 3600
            assert int(hms[:2]) * 3600 + int(hms[2:4]) * 60 + float(hms[4:]) == pytest.approx(tod, abs=0.006)
    assert kinds == {"GPGGA", "GPRMC", "GPGST", "GPHDT"}
    te = [float(r.split(",")[0]) for r in times]
    assert all(b >= a for a, b in zip(te, te[1:]))


def _gga_errors(r):
    """Per fix: (time of validity - T0, east error, north error) of GGA against the antenna."""
    lat0, lon0, _ = C.ORIGIN
    out = []
    tr = r.truth
    for (te, s), tv in zip(r.nmea, r.nmea_valid):
        if not s.startswith("$GPGGA"):
            continue
        p = _parse_gga(s)
        k = int(round((tv - T0) * 100))
        if p is None:
            out.append((tv - T0, math.nan, math.nan))
            continue
        # small-area inverse: accurate to mm over a few hundred metres
        e = math.radians(p[1] - lon0) * 6378137.0 / math.sqrt(1 - 0.00669438 * math.sin(math.radians(lat0)) ** 2) * math.cos(math.radians(lat0))
        n = math.radians(p[0] - lat0) * 6335439.0 / (1 - 0.00669438 * math.sin(math.radians(lat0)) ** 2) ** 1.5
        out.append((tv - T0, e - tr["x_ant"][k], n - tr["y_ant"][k]))
    return np.array(out)


def test_gnss_noise_outage_and_jumps(runs):
    r = runs["gnss-trouble"]
    e = _gga_errors(r)
    t = e[:, 0]
    out = np.isnan(e[:, 1])
    assert t[out].min() == pytest.approx(40.0, abs=0.06) and t[out].max() == pytest.approx(54.9, abs=0.06)
    assert out.sum() == 150  # 15 s at 10 Hz
    jump = np.zeros(len(t), bool)
    for t1, t2, de, dn in SCENARIOS["gnss-trouble"].jumps:
        w = (t >= t1) & (t < t2)
        jump |= w
        assert np.nanmean(e[w, 1]) == pytest.approx(de, abs=3.0)
        assert np.nanmean(e[w, 2]) == pytest.approx(dn, abs=3.0)
        assert 8.0 <= math.hypot(de, dn) <= 15.0
    ok = ~out & ~jump
    rms = math.sqrt(np.nanmean(e[ok, 1] ** 2 + e[ok, 2] ** 2) / 2)
    assert 0.6 < rms < 2.5  # about 1.4 m per axis: white 0.7 m + Gauss-Markov bias 1.2 m
    tr = r.truth
    assert tr["gnss_outage"].sum() == 1500 and tr["gnss_jump"].max() == pytest.approx(15.0, abs=0.05)


def test_cli_help_lists_scenarios_and_writes(tmp_path):
    env_root = str(REPO)
    h = subprocess.run([sys.executable, "-m", "navd", "sim", "--help"], capture_output=True,
                       text=True, cwd=env_root)
    assert h.returncode == 0
    for name in SCENARIOS:
        assert name in h.stdout
    p = subprocess.run([sys.executable, "-m", "navd", "sim", "slalom", "--out", str(tmp_path),
                        "--seed", "2"], capture_output=True, text=True, cwd=env_root)
    assert p.returncode == 0, p.stderr
    header = (tmp_path / "truth.csv").read_text().split("\n", 1)[0].split(",")
    for col in ("t", "x", "y", "lat", "lon", "psi", "nu", "speed", "yaw_rate", "alpha_f",
                "alpha_r", "F_yf", "F_yr", "wheel_locked", "skid"):
        assert col in header
    bad = subprocess.run([sys.executable, "-m", "navd", "sim", "nowhere", "--out", str(tmp_path)],
                         capture_output=True, text=True, cwd=env_root)
    assert bad.returncode != 0
