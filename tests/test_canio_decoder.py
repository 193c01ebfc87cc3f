"""CarDecoder: validation order and counts on a synthetic car, and the real RAV4 drive."""

from __future__ import annotations

import bisect
import csv
import math
from pathlib import Path

import can
import pytest

from navd.io.can.decoder import CarDecoder
from navd.io.can.checksums import crc8_sae_j1850, toyota_checksum
from navd.config import Config, load_config
from navd.estimator.inputs import SteerAngle, WheelSpeeds

REPO = Path(__file__).resolve().parents[1]
RAV4 = REPO.parent / "shared" / "data" / "comma2k19-rav4"

# A small car with everything the profile can ask for: a big-endian steering message with
# counter, CRC and fault bit, and a little-endian wheel-speed message with a toyota checksum.
TEST_DBC = """\
VERSION ""
NS_ :
BS_:
BU_: CAR
BO_ 256 STEERING: 8 CAR
 SG_ STEER_ANGLE : 7|16@0- (0.1,0) [-780|780] "deg" Vector__XXX
 SG_ STEER_FAULT : 16|1@0+ (1,0) [0|1] "" Vector__XXX
 SG_ COUNTER : 51|4@0+ (1,0) [0|15] "" Vector__XXX
 SG_ CHECKSUM : 63|8@0+ (1,0) [0|255] "" Vector__XXX
BO_ 257 WHEEL_SPEEDS: 6 CAR
 SG_ WS_FL : 0|12@1+ (0.05,0) [0|200] "km/h" Vector__XXX
 SG_ WS_FR : 12|12@1+ (0.05,0) [0|200] "km/h" Vector__XXX
 SG_ WS_RL : 24|12@1+ (0.05,0) [0|200] "km/h" Vector__XXX
 SG_ CHECKSUM : 40|8@1+ (1,0) [0|255] "" Vector__XXX
"""


@pytest.fixture
def car(tmp_path: Path):
    (tmp_path / "test.dbc").write_text(TEST_DBC)
    car = {
        "name": "test car",
        "dbc": str(tmp_path / "test.dbc"),
        "steering": {
            "message": "STEERING", "signal": "STEER_ANGLE", "ratio": 16.0, "offset": 2.0,
            "sign": -1, "counter": "COUNTER", "checksum": "CHECKSUM",
            "checksum_algorithm": "crc8_sae_j1850", "fault_signals": ["STEER_FAULT"],
            "period": 0.01,
        },
        "wheel_speeds": {
            "message": 257, "signals": {"fl": "WS_FL", "fr": "WS_FR", "rl": "WS_RL"},
            "unit": "km/h", "nominal_radius": 0.3, "checksum": "CHECKSUM",
            "checksum_algorithm": "toyota", "period": 0.02, "timeout": 0.5,
        },
        "geometry": {"a": 1.2, "b": 1.4, "mass": 1400},
    }
    return Config.default(car=car).car


def steering_frame(db, t: float, angle: float, counter: int, fault: int = 0, crc_ok: bool = True):
    m = db.get_message_by_name("STEERING")
    data = bytearray(m.encode({"STEER_ANGLE": angle, "STEER_FAULT": fault, "COUNTER": counter,
                               "CHECKSUM": 0}, strict=False))
    data[7] = crc8_sae_j1850((256).to_bytes(2, "big") + bytes(data[:7])) ^ (0 if crc_ok else 1)
    return can.Message(timestamp=t, arbitration_id=256, is_extended_id=False, data=bytes(data))


def wheel_frame(db, t: float, kmh: tuple[float, float, float]):
    m = db.get_message_by_name("WHEEL_SPEEDS")
    data = bytearray(m.encode({"WS_FL": kmh[0], "WS_FR": kmh[1], "WS_RL": kmh[2], "CHECKSUM": 0}))
    data[5] = toyota_checksum(257, bytes(data))
    return can.Message(timestamp=t, arbitration_id=257, is_extended_id=False, data=bytes(data))


def test_steering_conversion_and_each_rejection_reason(car):
    dec = CarDecoder(car)
    db = dec.db
    out = dec.feed(steering_frame(db, 10.00, 34.0, counter=14))
    # delta = sign * (angle - offset) / ratio = -(34 - 2) / 16 deg
    assert isinstance(out, SteerAngle) and out.t == 10.0
    assert out.delta == pytest.approx(-math.radians(2.0), abs=1e-12)
    assert dec.feed(steering_frame(db, 10.01, 34.0, counter=15)) is not None
    assert dec.feed(steering_frame(db, 10.02, 34.0, counter=0)) is not None  # wraps mod 16
    assert dec.feed(steering_frame(db, 10.03, 34.0, counter=2)) is None  # frame 1 lost
    assert dec.feed(steering_frame(db, 10.04, 34.0, counter=3)) is not None  # resynchronised
    assert dec.feed(steering_frame(db, 10.05, 34.0, counter=4, crc_ok=False)) is None
    assert dec.feed(steering_frame(db, 10.06, 34.0, counter=5, fault=1)) is None
    assert dec.feed(steering_frame(db, 10.07, 790.0, counter=6)) is None  # > 780 deg
    short = can.Message(timestamp=10.08, arbitration_id=256, data=bytes(7), is_extended_id=False)
    assert dec.feed(short) is None
    # more than 10 x period without a valid frame: any counter is accepted again
    assert dec.feed(steering_frame(db, 10.30, 0.0, counter=11)) is not None
    counts = dec.counts["STEERING"]
    assert counts == {"ok": 5, "length": 1, "checksum": 1, "counter": 1, "range": 1, "fault": 1}
    assert dec.rejected == 5


def test_wheel_speeds_units_missing_wheel_and_toyota_checksum(car):
    dec = CarDecoder(car)
    ws = dec.feed(wheel_frame(dec.db, 1.0, (36.0, 72.0, 18.0)))
    assert isinstance(ws, WheelSpeeds)
    assert (ws.fl, ws.fr, ws.rl) == pytest.approx((10.0, 20.0, 5.0), abs=1e-9)
    assert math.isnan(ws.rr)
    bad = wheel_frame(dec.db, 1.02, (36.0, 72.0, 18.0))
    bad.data[0] ^= 0x10  # a flipped bit the sum catches
    assert dec.feed(bad) is None and dec.counts["WHEEL_SPEEDS"]["checksum"] == 1


def test_unknown_ids_ignored_filters_and_timeouts(car):
    dec = CarDecoder(car)
    for fid in (0x25, 0x7FF, 0x100 | 0x800):
        assert dec.feed(can.Message(timestamp=0.0, arbitration_id=fid, data=bytes(8),
                                    is_extended_id=fid > 0x7FF)) is None
    assert dec.ignored == 3 and dec.rejected == 0
    assert sorted(f["can_id"] for f in dec.can_filters) == [256, 257]
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in dec.can_filters)
    assert dec.check_timeouts(0.0) == {"STEERING": True, "WHEEL_SPEEDS": True}
    dec.feed(steering_frame(dec.db, 5.0, 0.0, counter=0))
    dec.feed(wheel_frame(dec.db, 5.0, (1.0, 1.0, 1.0)))
    # steering: 10 x 0.01 s; wheel speeds: configured 0.5 s
    assert dec.check_timeouts(5.09) == {"STEERING": False, "WHEEL_SPEEDS": False}
    assert dec.check_timeouts(5.2) == {"STEERING": True, "WHEEL_SPEEDS": False}
    assert dec.status(5.09).inputs_valid == 0b11
    assert dec.status(5.6).inputs_valid == 0
    assert dec.status(5.6).ignored == 3


def test_filters_pass_only_wanted_ids_on_a_bus(car):
    dec = CarDecoder(car)
    with can.Bus(interface="virtual", channel="navd-test-filters", receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel="navd-test-filters", can_filters=dec.can_filters) as rx:
        for fid in (0x24, 0x100, 0x2C1, 0x101, 0x6A0):
            tx.send(can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False))
        got = []
        while (m := rx.recv(timeout=0.05)) is not None:
            got.append(m.arbitration_id)
    assert got == [0x100, 0x101]


# ------------------------------------------------------------------------------------------
# The real RAV4 drive
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rav4_frames():
    return [m for m in can.LogReader(str(RAV4 / "can.log")) if m.channel == "can0"]


@pytest.fixture(scope="module")
def rav4_car():
    return load_config(REPO / "config" / "examples" / "toyota-rav4.yaml").car


def test_rav4_decodes_every_input_frame_like_cantools(rav4_frames, rav4_car):
    dec = CarDecoder(rav4_car)
    steer, wheels = [], []
    for m in rav4_frames:
        out = dec.feed(m)
        if out is None:
            continue
        ref = dec.db.decode_message(m.arbitration_id, m.data, decode_choices=False)
        if isinstance(out, SteerAngle):
            angle = ref["STEER_ANGLE"] + ref["STEER_FRACTION"]
            assert out.delta == pytest.approx(math.radians(angle) / 15.5, abs=1e-12)
            steer.append(angle)
        else:
            assert out.fl == pytest.approx(ref["WHEEL_SPEED_FL"] / 3.6, abs=1e-12)
            assert out.rr == pytest.approx(ref["WHEEL_SPEED_RR"] / 3.6, abs=1e-12)
            wheels.append(out)
    assert dec.rejected == 0
    assert dec.counts["STEER_ANGLE_SENSOR"]["ok"] == 4974 == dec.counts["WHEEL_SPEEDS"]["ok"]
    assert dec.ignored == len(rav4_frames) - 2 * 4974
    # README: gentle steering, -4.6 to +2.5 degrees of steering-wheel angle
    assert min(steer) == pytest.approx(-4.6, abs=1e-9) and max(steer) == pytest.approx(2.5, abs=1e-9)


def test_rav4_wheel_speeds_match_ground_truth(rav4_frames, rav4_car):
    dec = CarDecoder(rav4_car)
    ws = [o for o in map(dec.feed, rav4_frames) if isinstance(o, WheelSpeeds)]
    with open(RAV4 / "ground_truth.csv") as f:
        rows = [(float(r["t_utc_s"]), float(r["speed_mps"])) for r in csv.DictReader(f)]
    tt = [r[0] for r in rows]
    pairs = []
    for w in ws:
        i = bisect.bisect_left(tt, w.t)
        if 0 < i < len(tt):
            (t0, v0), (t1, v1) = rows[i - 1], rows[i]
            pairs.append(((w.fl + w.fr + w.rl + w.rr) / 4, v0 + (v1 - v0) * (w.t - t0) / (t1 - t0)))
    assert len(pairs) > 4500
    ratio = sum(p[0] for p in pairs) / sum(p[1] for p in pairs)
    # README: the mean wheel speed reads about 0.8 % below the reference
    assert abs(ratio - 1) < 0.02
    assert ratio == pytest.approx(0.992, abs=0.003)


def test_rav4_toyota_checksums_on_real_frames(rav4_frames, rav4_car):
    db = CarDecoder(rav4_car).db
    checked: dict[str, int] = {}
    bad: dict[str, int] = {}
    for m in rav4_frames:
        try:
            msg = db.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            continue
        if any(s.name == "CHECKSUM" for s in msg.signals):
            checked[msg.name] = checked.get(msg.name, 0) + 1
            if toyota_checksum(m.arbitration_id, bytes(m.data)) != m.data[-1]:
                bad[msg.name] = bad.get(msg.name, 0) + 1
    # neither input carries a checksum on this car (0x25, 0xAA); the others that do all match,
    # except EPS_STATUS: the car sends it as 5 bytes (sum in byte 4) and the log padded it to
    # the DBC's 8, so its sum checks over the first 5 bytes
    assert set(checked) == {"STEER_TORQUE_SENSOR", "SPEED", "GAS_PEDAL", "PCM_CRUISE",
                            "PCM_CRUISE_2", "EPS_STATUS"}
    assert bad == {"EPS_STATUS": checked["EPS_STATUS"]}
    eps = [bytes(m.data) for m in rav4_frames if m.arbitration_id == 0x262]
    assert all(toyota_checksum(0x262, d[:5]) == d[4] for d in eps) and len(eps) == 1499


def test_rav4_wheel_speed_offset_at_rest(rav4_car):
    # WHEEL_SPEEDS has offset -67.67 km/h: raw 6767 is standstill, one bit less is outside
    # the DBC's [0, 250] and rejected (a rolling-back car reads negative)
    dec = CarDecoder(rav4_car)
    for raw, expect in ((6767, 0.0), (6767 + 100, 1.0 / 3.6), (6766, None)):
        data = raw.to_bytes(2, "big") * 4
        out = dec.feed(can.Message(timestamp=1.0, arbitration_id=0xAA, data=data, is_extended_id=False))
        if expect is None:
            assert out is None
        else:
            assert out.fl == pytest.approx(expect, abs=1e-12) and out.rl == out.fl
    assert dec.counts["WHEEL_SPEEDS"]["range"] == 1


def test_reference_car_simulator_frames():
    """The simulator's CAN traffic for the reference car (CRC-8, counters, fault bit) passes
    every check, and the decoded road-wheel angle follows the simulated truth."""
    import numpy as np

    from navd.sim.core import simulate

    car = load_config(REPO / "config" / "examples" / "reference-car.yaml").car
    sim = simulate("paper", seed=1)
    dec = CarDecoder(car)
    steer = [o for o in map(dec.feed, sim.can_frames) if isinstance(o, SteerAngle)]
    assert dec.rejected == 0 and dec.ignored > 0
    assert dec.counts["STEERING"]["ok"] == len(steer) > 1000
    t = np.array([s.t for s in steer])
    truth = np.interp(t, sim.truth["t"], sim.truth["delta"])
    err = np.array([s.delta for s in steer]) - truth
    # the simulator adds 0.04 deg of steering-wheel noise and quantises to 0.1 deg (ratio 15.3)
    assert abs(err.mean()) < math.radians(0.01) / car.steering.ratio
    assert err.std() < math.radians(0.1) / car.steering.ratio
