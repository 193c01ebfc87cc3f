"""navd's output frames: encode -> python-can virtual bus -> NavdDecoder, within half a bit."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navd.io.can.encoder import (ALERTS, STATE_SIGNALS, NavdDecoder, NavdEncoder, OutputSchedule,
                                frame_crc)
from navd.io.can.checksums import crc8_sae_j1850
from navd.config import OUTPUT_MESSAGES, OutputConfig
from navd.errors import ChecksumError

OUT = OutputConfig()
ENC_DB = NavdEncoder(OUT).db


def _range(msg: str, sig: str) -> tuple[float, float, float]:
    s = ENC_DB.get_message_by_name(msg).get_signal_by_name(sig)
    return float(s.minimum), float(s.maximum), float(s.scale)


def _state_strategy():
    keys = {}
    for msg, sigs in STATE_SIGNALS.items():
        for sig, key in sigs.items():
            lo, hi, _ = _range(msg, sig)
            if key in ("heading", "course"):
                lo, hi = -math.pi + 1e-3, math.pi
            keys[key] = st.floats(lo, hi, allow_nan=False)
    return st.fixed_dictionaries(keys)


def _half_bit(msg: str, sig: str) -> float:
    return 0.5 * _range(msg, sig)[2] * (1 + 1e-9) + 1e-12


def _roundtrip(frames: list[can.Message], dec: NavdDecoder, channel: str):
    with can.Bus(interface="virtual", channel=channel) as tx, \
            can.Bus(interface="virtual", channel=channel) as rx:
        for f in frames:
            tx.send(f)
        got = []
        for _ in frames:
            m = rx.recv(timeout=1.0)
            assert m is not None
            got.append(dec.decode(m))
    return got


@settings(max_examples=60, deadline=None)
@given(_state_strategy())
def test_state_roundtrip_within_half_a_bit(est):
    enc, dec = NavdEncoder(OUT), NavdDecoder(OUT)
    frames = enc.encode_state(dict(est, t=12.5))
    assert [f.arbitration_id for f in frames] == list(range(0x6A0, 0x6A7))
    assert all(len(f.data) == 8 and not f.is_extended_id for f in frames)
    got = _roundtrip(frames, dec, "navd-test-state")
    by_name = {g.name: g for g in got}
    for msg, sigs in STATE_SIGNALS.items():
        g = by_name[msg]
        assert g.counter == 0 and g.counter_ok
        for sig, key in sigs.items():
            assert abs(g.values[sig] - est[key]) <= _half_bit(msg, sig), (msg, sig)
    assert enc.clipped == set()


def test_lat_lon_resolution_and_pairing():
    enc, dec = NavdEncoder(OUT), NavdDecoder(OUT)
    for i in range(20):
        frames = enc.encode_state({"t": i * 0.02, "lat": 37.721000009, "lon": -122.472299089})
        got = {g.name: g for g in map(dec.decode, frames)}
        assert got["NAVD_POS_LAT"].counter == got["NAVD_POS_LON"].counter == i % 16
        assert abs(got["NAVD_POS_LAT"].values["LAT"] - 37.721000009) <= 0.5e-7 + 1e-12
        assert abs(got["NAVD_POS_LON"].values["LON"] + 122.472299089) <= 0.5e-7 + 1e-12
    assert dec.counter_errors == 0


def test_alerts_and_status_roundtrip_and_clip_flag():
    enc, dec = NavdEncoder(OUT), NavdDecoder(OUT)
    alerts = {a: (i % 2 == 0, i % 4) for i, a in enumerate(ALERTS)}
    (fa,) = enc.encode_alerts(alerts)
    assert fa.arbitration_id == 0x6A7
    g = dec.decode(fa)
    for a, (active, level) in alerts.items():
        assert g.values[a] == int(active) and g.values[f"{a}_LEVEL"] == level
    status = {"health": 1, "gnss_state": 3, "inputs_valid": 0b0111, "rejected_frames": 4096 + 17,
              "gate_rejections": 5, "resets": 2, "uptime": 40000}
    (fs,) = enc.encode_status(status)
    s = dec.decode(fs).values
    assert (s["HEALTH"], s["GNSS_STATE"], s["INPUTS_VALID"], s["CLIPPED"]) == (1, 3, 7, 0)
    # counts go modulo 2^bits, not clipped
    assert (s["REJECTED_FRAMES"], s["GATE_REJECTIONS"], s["RESETS"], s["UPTIME"]) == (17, 5, 2, 40000 - 32768)
    # out of range and NaN values are clipped, never raise, and flag the next status frame
    frames = enc.encode_state({"speed": -3.0, "x": 2e5, "lat": math.nan, "F_yf": -1e6})
    got = {g.name: g.values for g in map(dec.decode, frames)}
    assert got["NAVD_MOTION"]["SPEED"] == 0.0
    assert got["NAVD_POS_LOCAL"]["X"] == pytest.approx(167772.15, abs=0.005)
    assert got["NAVD_POS_LAT"]["LAT"] == 0.0
    assert got["NAVD_TYRE_FORCES"]["F_YF"] == -40960
    assert ("NAVD_MOTION", "SPEED") in enc.clipped and ("NAVD_POS_LAT", "LAT") in enc.clipped
    assert dec.decode(enc.encode_status(status)[0]).values["CLIPPED"] == 1
    assert dec.decode(enc.encode_status(status)[0]).values["CLIPPED"] == 0
    with pytest.raises(KeyError, match="SKIDD"):
        enc.encode_alerts({"SKIDD": (True, 1)})


def test_heading_wraps_to_pi():
    enc, dec = NavdEncoder(OUT), NavdDecoder(OUT)
    frames = enc.encode_state({"heading": 3 * math.pi / 2, "course": -7.0})
    m = {g.name: g.values for g in map(dec.decode, frames)}["NAVD_MOTION"]
    assert m["HEADING"] == pytest.approx(-math.pi / 2, abs=0.0005)
    assert m["COURSE"] == pytest.approx(-7.0 + 2 * math.pi, abs=0.0005)


def test_crc_definition_counter_and_every_single_bit_flip_caught():
    enc, dec = NavdEncoder(OUT), NavdDecoder(OUT)
    (f,) = enc.encode_status({"health": 0})
    data = bytes(f.data)
    assert data[7] == crc8_sae_j1850(b"\x06\xa8" + data[:7])
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the CRC-8/SAE-J1850 check value
    for byte in range(8):
        for bit in range(8):
            bad = bytearray(data)
            bad[byte] ^= 1 << bit
            with pytest.raises(ChecksumError, match="NAVD_STATUS"):
                dec.decode(can.Message(arbitration_id=f.arbitration_id, data=bytes(bad), is_extended_id=False))
    # the same payload on another id fails: the id is covered
    assert frame_crc(0x6A9, data) != data[7]
    assert dec.decode(f).counter_ok
    enc.encode_status({})  # lost on the way
    g = dec.decode(enc.encode_status({})[0])
    assert g.counter == 2 and not g.counter_ok and dec.counter_errors == 1


def test_configured_ids_and_extended():
    out = OutputConfig(base_id=0x18FF0000, extended=True, ids={"NAVD_STATUS": 0x18FE0001})
    enc, dec = NavdEncoder(out), NavdDecoder(out)
    frames = enc.encode_state({}) + enc.encode_alerts({}) + enc.encode_status({})
    ids = [f.arbitration_id for f in frames]
    assert ids == [0x18FF0000 + i for i in range(8)] + [0x18FE0001]
    assert all(f.is_extended_id for f in frames)
    assert [g.name for g in map(dec.decode, frames)] == list(OUTPUT_MESSAGES)
    # navd's default decoder ignores them: other ids, other id type
    assert NavdDecoder(OUT).decode(frames[0]) is None


def test_schedule_rates_and_alerts_on_change():
    sched = OutputSchedule(OUT)
    t = [i * 0.001 for i in range(10_000)]  # 10 s at 1 kHz
    assert sum(sched.state_due(x) for x in t) == pytest.approx(500, abs=1)
    assert sum(sched.status_due(x) for x in t) == 10
    sched = OutputSchedule(OUT)
    sent = [i for i in range(10_000) if sched.alerts_due(t[i], {"SKID": (5000 <= i < 5010, 2)})]
    assert 5000 in sent and 5010 in sent  # both changes sent at once, between the 10 Hz slots
    assert len(sent) == pytest.approx(100 + 2, abs=2)
