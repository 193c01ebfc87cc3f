"""``navd run`` on a real vcan0 (User-Mode Linux) while canplayer plays a simulated drive.

paper (one boot, the whole 42 s drive): canplayer plays onto vcan1, can-gw forwards to vcan0;
vcan0 is taken down for 1.5 s at 6 s (straight, accelerating) and raised again. NMEA is paced
into a FIFO navd reads as its GNSS source, at the receiver's own emission times. Asserted from
candump's capture of vcan0, decoded with dbc/navd.dbc: CRC of every navd frame, counters
continuous except across the outage, no frame on an id that is neither played nor navd's, the
position error against truth at each state's time of validity (navd's MCAP log: mean < 2x
what the same filter reaches off-line on the same drive, ``navd.analysis.evaluate.gnss_experiment``),
the same states on the bus (median error < 2x, median latency < 10 ms), state frames again within 1 s of link-up, SKID raised within
0.3 s of the front lock-up and not before, a final status frame after SIGTERM and exit 0.

slalom (cut to 10..45 s: the slalom and the double lane change): no SKID/SLIP/TRACTION alert,
position error bounded the same way.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from e2e import common as C

pytestmark = [pytest.mark.uml, pytest.mark.slow]

LINK_DOWN_AT, LINK_DOWN_FOR = 6.0, 1.5  # s after canplayer's start
NO_SLIDE_ALERTS = ("SKID", "SLIP_FRONT", "SLIP_REAR", "TRACTION_RISK_FRONT", "TRACTION_RISK_REAR")


def _drive(uml, tmp: Path, scenario: str, t_from: float, t_to: float, events=(), gateway=False):
    from navd.config import load_config

    sim = C.sim_files(scenario, tmp / "sim")
    # inside UML only the run folder (hostfs) is visible of the host's /tmp: everything navd and
    # canplayer read goes there
    tmp = tmp / "run"
    tmp.mkdir()
    played, lo, hi = C.write_played(sim, tmp, t_from, t_to)
    cfg_path = C.write_config(
        tmp / "navd.yaml", C.REFERENCE_CAR,
        can={"channel": "vcan0"},
        gnss={"sources": [{"type": "nmea", "path": "/tmp/nmea.fifo"}], "origin": C.origin_of(sim)},
        log={"dir": str(tmp / "log")}, state_dir="/tmp/navd-state")
    spec = {
        # with its MCAP log, as deployed: the log gives each state's time of validity
        "navd": C.navd_argv(cfg_path, ("--state-dir", "/tmp/navd-state")),
        "can_log": str(tmp / "play.log"),
        "map": "vcan1=vcan0" if gateway else "vcan0=vcan0",
        "gateway": gateway,
        "nmea_fifo": "/tmp/nmea.fifo",
        "nmea_lines": C.nmea_schedule(sim, lo, hi),
        "t_log0": played[0].timestamp,
        "first_frame": [played[0].arbitration_id, bytes(played[0].data).hex()],
        "events": [list(e) for e in events],
        "tail_s": 1.0,
    }
    uml_res, res = C.run_drive(uml, tmp, spec, timeout=240)
    cfg = load_config(cfg_path)
    cap = C.capture(tmp / "candump.log", played, cfg.output)
    err = tmp / "navd-stderr.txt"
    res["navd_stderr"] = err.read_text(errors="replace") if err.exists() else ""
    return sim, cap, res, C.logged_states(tmp / "log")


def _counter_breaks(cap: C.Capture, max_gap: float = 0.5) -> int:
    """Counter breaks between successive frames of one navd message closer than ``max_gap`` s
    (frames navd could not send while the link was down leave gaps longer than that)."""
    breaks = 0
    for name, rows in cap.decoded.items():
        for (ta, va), (tb, vb) in zip(rows, rows[1:]):
            if tb - ta < max_gap and int(vb["COUNTER"]) != (int(va["COUNTER"]) + 1) % 16:
                breaks += 1
    return breaks


@pytest.fixture(scope="module")
def paper(uml_navd, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e-paper")
    events = [(LINK_DOWN_AT, "link_down"), (LINK_DOWN_AT + LINK_DOWN_FOR, "link_up")]
    return _drive(uml_navd, tmp, "paper", 0.0, 42.0, events=events, gateway=True)


@pytest.fixture(scope="module")
def offline():
    from navd.analysis.evaluate import gnss_experiment

    return {s: gnss_experiment(s) for s in ("paper", "slalom")}


def test_paper_frames_crc_counters_ids(paper):
    sim, cap, res, _ = paper
    assert res["navd_rc"] == 0, res
    # on SocketCAN navd reads and writes the socket itself, a batch of frames a system call
    # (navd.io.can.rawio), and says so at every bus open (twice: the link goes down and up)
    assert res["navd_stderr"].count("raw socket I/O (recvmmsg, sendmmsg)") >= 2, res["navd_stderr"][-2000:]
    assert cap.crc_errors == 0
    assert cap.foreign == {}, {hex(k): v for k, v in cap.foreign.items()}
    assert _counter_breaks(cap) == 0
    n_state = len(cap.decoded.get("NAVD_POS_LOCAL", []))
    # 50 Hz over 42 s less the 1.5 s outage; allow start-up (first fix) and UML's stalls
    assert n_state > 0.85 * 50 * (42.0 - LINK_DOWN_FOR - 1.0), n_state
    # NAVD_POS_LAT and _LON carry the same counter, frame for frame
    lat = [int(v["COUNTER"]) for _, v in cap.decoded["NAVD_POS_LAT"]]
    lon = [int(v["COUNTER"]) for _, v in cap.decoded["NAVD_POS_LON"]]
    assert lat == lon


def test_paper_link_down_and_up(paper):
    sim, cap, res, _ = paper
    ev = {e[1]: e for e in res["events"]}  # [before, action, after]
    t_down = ev["link_down"][2] - cap.offset  # certainly down from here
    t_up0 = ev["link_up"][0] - cap.offset  # ... to here
    t_up = ev["link_up"][2] - cap.offset  # certainly up from here
    t, _ = cap.series("NAVD_POS_LOCAL", "X")
    during = t[(t > t_down + 0.05) & (t < t_up0 - 0.05)]
    assert len(during) == 0, during  # nothing crosses a downed link
    after = t[t > t_up0]
    print(f"paper e2e: link down {t_up0 - t_down:.2f} s; first state frame "
          f"{after[0] - t_up:+.3f} s after link-up")
    assert len(after) and after[0] - t_up < 1.0, (after[:3], t_up)
    # and it goes on at the state rate: 5 s after recovery, >= 90 % of 50 Hz
    n5 = int(np.sum((t > t_up + 1.0) & (t < t_up + 6.0)))
    assert n5 >= 0.9 * 250, n5


def _accuracy(name: str, sim, cap, logged, ref: float, res: dict, exclude=None) -> None:
    """The estimate against the truth at its time of validity (navd's log) and as seen on the
    bus at the frames' arrival (candump: includes navd's latency), and that latency."""
    t, err = C.logged_errors(logged, cap.offset, sim.truth)
    ok = t > t[0] + 3.0
    if exclude is not None:
        ok &= ~((t > exclude[0]) & (t < exclude[1]))
    mean = float(np.mean(err[ok]))
    tb, errb = C.position_errors(cap, sim.truth)
    okb = tb > tb[0] + 3.0
    if exclude is not None:
        okb &= ~((tb > exclude[0]) & (tb < exclude[1]))
    lat = C.state_latency(cap, logged) * 1e3
    print(f"{name} e2e: position error mean {mean:.2f} m at validity (off-line {ref:.2f} m), "
          f"p95 {np.percentile(err[ok], 95):.2f} m; on the bus median {np.median(errb[okb]):.2f} m; "
          f"latency validity->bus p50 {np.percentile(lat, 50):.1f} ms p99 {np.percentile(lat, 99):.1f} ms "
          f"max {lat.max():.0f} ms ({len(lat)} frames); {C.host_text(res)}")
    assert mean < 2.0 * ref, (mean, ref)
    # every logged state that went out is on the bus with the same numbers
    assert len(lat) == len(cap.decoded["NAVD_POS_LOCAL"])
    # median: a loaded host can starve UML for a while (navd then runs behind and catches up)
    assert np.median(errb[okb]) < 2.0 * ref, (np.median(errb[okb]), ref, C.host_text(res))
    assert np.median(lat) < 10.0, (np.median(lat), C.host_text(res))


def test_paper_position_vs_truth(paper, offline):
    sim, cap, res, logged = paper
    ev = {e[1]: e for e in res["events"]}
    _accuracy("paper", sim, cap, logged, offline["paper"].mean_err_m, res,
              exclude=(ev["link_down"][0] - cap.offset, ev["link_up"][2] - cap.offset + 3.0))


def test_paper_skid_timing(paper):
    sim, cap, res, _ = paper
    events = sim.events
    lock = min(e["t_start"] for e in events if e["kind"] == "front_lock")
    edges = C.alert_edges(cap, "SKID")
    on = [t for t, a in edges if a]
    assert on, edges
    print(f"paper e2e: SKID raised {on[0] - lock:+.3f} s after the lock-up onset")
    # "not before it" to within one truth sample: the onset comes from the 100 Hz truth, the
    # wheel frames sample the wheel at their own phase, and the bus-to-log clock offset is
    # estimated from the frames' delays (measured: -2 ms once, +14 to +19 ms otherwise)
    assert lock - 0.01 <= on[0] <= lock + 0.3, (on[0] - lock, edges, C.host_text(res))


def test_paper_shutdown(paper):
    sim, cap, res, _ = paper
    assert res["navd_rc"] == 0
    status = [m for m in cap.frames if m.arbitration_id == cap.navd_ids["NAVD_STATUS"]]
    assert any(res["t_sigterm"] <= m.timestamp <= res["t_navd_exit"] + 0.3 for m in status), \
        ([m.timestamp for m in status[-3:]], res["t_sigterm"], res["t_navd_exit"])
    print(f"paper e2e: exit {res['t_navd_exit'] - res['t_sigterm']:.2f} s after SIGTERM; "
          f"{C.host_text(res)}")


@pytest.fixture(scope="module")
def slalom(uml_navd, tmp_path_factory):
    return _drive(uml_navd, tmp_path_factory.mktemp("e2e-slalom"), "slalom", 10.0, 45.0)


def test_slalom_no_slide_alerts(slalom, offline):
    sim, cap, res, logged = slalom
    assert res["navd_rc"] == 0
    assert cap.crc_errors == 0 and _counter_breaks(cap) == 0
    assert cap.foreign == {}
    for name in NO_SLIDE_ALERTS:
        assert not any(a for _, a in C.alert_edges(cap, name)), (name, C.alert_edges(cap, name))
    _accuracy("slalom", sim, cap, logged, offline["slalom"].mean_err_m, res)
