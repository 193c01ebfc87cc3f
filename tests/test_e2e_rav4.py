"""``navd run`` on a real vcan0 (User-Mode Linux) while canplayer plays the real RAV4 drive.

One boot, the whole 60 s comma2k19 segment (``<repo>/../shared/data/comma2k19-rav4``):
canplayer plays ``can.log`` with ``vcan0=can0`` (only the powertrain bus reaches vcan0), navd
runs with the Toyota profile ``config/examples/toyota-rav4.yaml`` and its MCAP log, the u-blox
NMEA goes into a FIFO navd reads, each sentence ``gnss.latency_s`` after its own UTC time,
paced from canplayer's first frame (the two logs share the UTC clock of the recording).

Asserted: navd exits 0; its decoder rejected < 0.1 % of the input frames it received (final
``/nav/status``; received = ``/can/rx`` of its log); no SKID/SLIP/TRACTION alert raised, neither
in ``/nav/alerts`` nor on the bus (NAVD_ALERTS); state frames (NAVD_POS_LOCAL) at >= 85 % of
50 Hz from the first one to the end of the drive, every navd frame's CRC good; the antenna
position (``antenna_lat/lon`` of ``/nav/state`` at its time of validity) against comma's
reference pose (``ground_truth.csv``, the camera: the profile's lever arm puts the antenna
there): mean < 2x the off-line figure (``benchmarks/eval_rav4.py``: 0.55 m) after the first
5 s; this caught navd's GNSS clock taking the fixes' arrival delay without the receiver's
stamping latency (every fix 0.1 s late: mean 1.38 m).
"""

from __future__ import annotations

import numpy as np
import pytest

from e2e import common as C

pytestmark = [pytest.mark.uml, pytest.mark.slow]

NO_SLIDE_ALERTS = ("SKID", "SLIP_FRONT", "SLIP_REAR", "TRACTION_RISK_FRONT", "TRACTION_RISK_REAR")
SETTLE_S = 5.0  # s after the first state before position errors count (as eval_rav4.py)
OFFLINE_MEAN_M = 0.55  # benchmarks/eval_rav4.py, navd.replay.run of the same drive
STATE_HZ = 50.0


@pytest.fixture(scope="module")
def rav4(uml_navd, shared_data, tmp_path_factory):
    from navd.config import load_config

    tmp = tmp_path_factory.mktemp("e2e-rav4")
    can_log = shared_data / "can.log"
    # what canplayer puts on vcan0: the can0 frames, on the recording's clock
    played = [m for m in C.read_candump(can_log) if m.channel == "can0"]
    cfg_path = C.write_config(
        tmp / "navd.yaml", C.TOYOTA_CAR,
        can={"channel": "vcan0"},
        gnss={"sources": [{"type": "nmea", "path": "/tmp/nmea.fifo"}]},
        log={"dir": str(tmp / "log")}, state_dir="/tmp/navd-state")
    cfg = load_config(cfg_path)
    spec = {
        "navd": C.navd_argv(cfg_path, ("--state-dir", "/tmp/navd-state")),
        # the host's root is visible read-only inside UML: canplayer reads the data in place
        "can_log": str(can_log),
        "map": "vcan0=can0",
        "nmea_fifo": "/tmp/nmea.fifo",
        "nmea_lines": C.nmea_file_schedule(shared_data / "gnss_ublox.nmea", cfg.gnss.latency_s),
        "t_log0": played[0].timestamp,
        "first_frame": [played[0].arbitration_id, bytes(played[0].data).hex()],
        "events": [],
        "tail_s": 1.0,
    }
    _, res = C.run_drive(uml_navd, tmp, spec, timeout=300)
    cap = C.capture(tmp / "candump.log", played, cfg.output)
    truth = np.genfromtxt(shared_data / "ground_truth.csv", delimiter=",", names=True)
    return {"cap": cap, "res": res, "log": tmp / "log", "played": played, "truth": truth, "cfg": cfg}


def test_rav4_exit_and_rejections(rav4):
    res, log = rav4["res"], rav4["log"]
    assert res["navd_rc"] == 0, res
    rx = C.read_topic(log, "/can/rx")
    wanted = {rav4["cfg"].car.steering.message, rav4["cfg"].car.wheel_speeds.message}
    status = C.read_topic(log, "/nav/status")
    assert status, "no /nav/status in navd's log"
    last = status[-1]
    n_in = len(rx)
    # the drive has ~10,000 frames of 0x25 + 0xAA on can0; navd's filter lets only those in
    n_played = sum(1 for m in rav4["played"] if m.arbitration_id in (0x25, 0xAA))
    print(f"rav4 e2e: navd received {n_in} frames ({n_played} of its inputs played), rejected "
          f"{last['rejected_frames']} {last['rejected_by_message']}, fixes rejected "
          f"{last['fixes_rejected']}; {C.host_text(res)}")
    assert wanted == {"STEER_ANGLE_SENSOR", "WHEEL_SPEEDS"}
    assert n_in >= 0.99 * n_played, (n_in, n_played)
    assert last["rejected_frames"] < 0.001 * n_in, (last["rejected_frames"], n_in, last["rejected_by_message"])


def test_rav4_no_false_alerts(rav4):
    cap, log = rav4["cap"], rav4["log"]
    raised = [a for a in C.read_topic(log, "/nav/alerts") if a["name"] in NO_SLIDE_ALERTS and a["active"]]
    assert raised == [], raised
    assert cap.decoded.get("NAVD_ALERTS"), "no NAVD_ALERTS frame on the bus"
    for name in NO_SLIDE_ALERTS:
        edges = C.alert_edges(cap, name)
        assert not any(a for _, a in edges), (name, edges)


def test_rav4_state_rate_and_frames(rav4):
    cap, res, played = rav4["cap"], rav4["res"], rav4["played"]
    assert cap.crc_errors == 0
    assert cap.foreign == {}, {hex(k): v for k, v in cap.foreign.items()}
    t, _ = cap.series("NAVD_POS_LOCAL", "X")
    assert len(t) > 0, "no state frame on the bus"
    t_end = min(res["t_player_end"] - cap.offset, played[-1].timestamp)
    span = t_end - t[0]
    n = int(np.sum(t <= t_end))
    rate = n / span
    print(f"rav4 e2e: {n} state frames over {span:.1f} s ({rate:.1f} Hz), first "
          f"{t[0] - played[0].timestamp:.2f} s into the drive")
    # states start at the first fix (~0.3 s in); the segment is 60 s
    assert span > 55.0, span
    assert rate >= 0.85 * STATE_HZ, (rate, C.host_text(res))


def test_rav4_antenna_vs_reference(rav4):
    from navd.estimator.geo import LocalFrame

    cap, truth = rav4["cap"], rav4["truth"]
    states = [s for s in C.read_topic(rav4["log"], "/nav/state")
              if s.get("antenna_lat") is not None and s.get("antenna_lon") is not None]
    assert states, "no /nav/state with an antenna position"
    t = np.array([s["t"] for s in states]) - cap.offset  # validity, on the recording's clock
    lat = np.array([s["antenna_lat"] for s in states])
    lon = np.array([s["antenna_lon"] for s in states])
    ok = (t >= t[0] + SETTLE_S) & (t >= truth["t_utc_s"][0]) & (t <= truth["t_utc_s"][-1])
    frame = LocalFrame(float(truth["lat_deg"][0]), float(truth["lon_deg"][0]), 0.0)
    e1, n1, _ = frame.to_enu(lat[ok], lon[ok], 0.0)
    e0, n0, _ = frame.to_enu(np.interp(t[ok], truth["t_utc_s"], truth["lat_deg"]),
                             np.interp(t[ok], truth["t_utc_s"], truth["lon_deg"]), 0.0)
    err = np.hypot(np.asarray(e1) - np.asarray(e0), np.asarray(n1) - np.asarray(n0))
    print(f"rav4 e2e: antenna vs reference at validity: mean {err.mean():.2f} m, median "
          f"{np.median(err):.2f}, p95 {np.percentile(err, 95):.2f}, max {err.max():.2f} "
          f"({len(err)} states; off-line eval_rav4: mean 0.55 m)")
    assert len(err) > 0.85 * STATE_HZ * 50.0, (len(err), C.host_text(rav4["res"]))
    assert err.mean() < 2.0 * OFFLINE_MEAN_M, err.mean()
    assert np.percentile(err, 95) < 4.0 * OFFLINE_MEAN_M
