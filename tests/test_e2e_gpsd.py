"""``navd run`` on vcan0 with its GNSS from a real gpsd, inside User-Mode Linux (its own loopback).

One boot: the simulated ``gnss-trouble`` drive cut to 10..90 s (the multipath jumps at 20, 62
and 78 s, the outage 40..55 s) is played by canplayer while a private gpsd inside UML gets the
receiver's NMEA and navd reads gpsd (``gnss.sources: [{type: gpsd, port: ...}]``). gpsd is
killed (SIGKILL) 20 s into the drive (log 30 s) and started again 3 s later.

gpsd's input: UDP datagrams (``gpsd udp://``), each sentence at the simulated receiver's own
emission time, paced from canplayer's first frame (``drive.UdpGpsd``). Not gpsfake: it sleeps
``-c`` after every sentence and has no clock; measured inside UML (cycle 33.3 ms for the 3
sentences of a 10 Hz epoch, corrected from a calibration run and again before the restart)
its loop added 0.9 to 1.5 ms per sentence as the load changed and its start-up (spawn to
first TPV) took 3.3 to 4.7 s, so its fixes ran from 0.9 s early to 0.3 s late against the
CAN stream: 15 m at 15 m/s, against the 1 m this test must resolve.

Asserted from navd's MCAP log (states at their time of validity, against truth.csv) and the bus:
the GNSS-vs-CAN time error as a gpsd client sees it and navd's mapping of fix times onto its
clock (both median < 20 ms); GNSS_LOST raised 1.5-2.5 s into the outage and cleared within
1 s after it; the error grows by < 1 m over each jump (off-line,
``navd.analysis.evaluate.gnss_experiment``: < 0.4 m); < 3 m through the outage; the gpsd source lost
after the kill and back after the restart (``/nav/status`` ``gnss_source``), fixes resume,
state frames never stop (largest gap). This test found two defects of navd's gpsd source,
since fixed in ``navd/gnss/gpsd.py``: gpsd's DOP-based eph used instead of the receiver's GST
(7 m instead of 1.39 m per axis, so 12-15 m jumps passed the gate: +5.6 m and +11.8 m at 62 and
78 s, 3.8 m in the outage), and the GGA-only first TPV of an epoch kept after a gap (its speed
differenced from positions) with the complete one rejected as time-backwards.
"""

from __future__ import annotations

import numpy as np
import pytest

from e2e import common as C

pytestmark = [pytest.mark.uml, pytest.mark.gpsd, pytest.mark.slow]

T_FROM, T_TO = 10.0, 90.0  # s of the scenario played
OUTAGE = (40.0, 55.0)
JUMPS = ((20.0, 23.0), (62.0, 64.0), (78.0, 82.0))
KILL_AT, RESTART_AFTER = 20.0, 3.0  # s after canplayer's start (log 30 s), s later
PORT = 2950  # gpsd's; its UDP input on PORT + 1


def last_emit_by_fix(sim) -> dict[float, float]:
    """{fix time (UTC s, 10 ms): emission time of the epoch's last sentence}: gpsd reports the
    TPV at the end of the receiver's cycle."""
    day = sim.t0 - (sim.t0 % 86400.0)
    out: dict[float, float] = {}
    for t, s in sim.nmea:
        hms = s.split(",")[1]
        t_fix = round(day + int(hms[0:2]) * 3600 + int(hms[2:4]) * 60 + float(hms[4:]), 2)
        out[t_fix] = max(out.get(t_fix, -1.0), float(t))
    return out


@pytest.fixture(scope="module")
def trouble(uml_navd, gpsfake, tmp_path_factory):
    from navd.config import load_config

    tmp = tmp_path_factory.mktemp("e2e-gpsd")
    sim = C.sim_files("gnss-trouble", tmp / "sim")
    run = tmp / "run"
    run.mkdir()
    t0 = sim.truth["t"][0]
    played, lo, hi = C.write_played(sim, run, T_FROM, T_TO)
    cfg_path = C.write_config(
        run / "navd.yaml", C.REFERENCE_CAR,
        can={"channel": "vcan0"},
        gnss={"sources": [{"type": "gpsd", "port": PORT}], "origin": C.origin_of(sim)},
        log={"dir": str(run / "log")}, state_dir="/tmp/navd-state")
    spec = {
        "navd": C.navd_argv(cfg_path, ("--state-dir", "/tmp/navd-state")),
        "can_log": str(run / "play.log"),
        "map": "vcan0=vcan0",
        "nmea_fifo": None,
        "gpsd": {"port": PORT, "udp_port": PORT + 1, "lines": C.nmea_schedule(sim, lo, hi)},
        "t_log0": played[0].timestamp,
        "first_frame": [played[0].arbitration_id, bytes(played[0].data).hex()],
        "events": [[KILL_AT, "gpsd_kill"], [KILL_AT + RESTART_AFTER, "gpsd_start"]],
        "tail_s": 1.0,
    }
    _, res = C.run_drive(uml_navd, run, spec, timeout=300)
    cfg = load_config(cfg_path)
    cap = C.capture(run / "candump.log", played, cfg.output)
    return {"sim": sim, "cap": cap, "res": res, "log": run / "log", "cfg": cfg, "t0": t0}


def _gnss_time_error(d) -> tuple[np.ndarray, np.ndarray]:
    """(log time, s): arrival of each TPV at a gpsd client minus when the receiver sent the
    epoch's last sentence, on the CAN stream's clock (positive: GNSS late)."""
    sim, cap, res = d["sim"], d["cap"], d["res"]
    emit = last_emit_by_fix(sim)
    rows = [(f, a) for a, f, _ in res["gpsd_tpvs"] if round(f, 2) in emit]
    f = np.array([r[0] for r in rows])
    a = np.array([r[1] for r in rows])
    return f, a - cap.offset - np.array([emit[round(x, 2)] for x in f])


def test_gpsd_pacing_and_clock(trouble):
    res, log, cap = trouble["res"], trouble["log"], trouble["cap"]
    assert res["navd_rc"] == 0, res
    print(f"gpsd e2e: gpsd start-up {res['gpsd_startup_s']} s; {res['gpsd_sent']} sentences sent, "
          f"{res['gpsd_dropped']} refused while gpsd was away")
    f, err = _gnss_time_error(trouble)
    assert len(f) > 500, len(f)
    p = np.percentile(err, [1, 50, 99])
    print(f"gpsd e2e: GNSS vs CAN time error (gpsd client): p1 {p[0] * 1e3:+.0f} ms, median "
          f"{p[1] * 1e3:+.0f} ms, p99 {p[2] * 1e3:+.0f} ms over {len(f)} TPVs")
    # navd's own mapping of the fix times onto its clock (min delay over a window)
    inputs = [m for m in C.read_topic(log, "/gnss/input") if (m.get("extra") or {}).get("t_gnss") is not None]
    eps = np.array([m["t"] - (m["extra"]["t_gnss"] + cap.offset) for m in inputs])
    q = np.percentile(eps, [1, 50, 99])
    print(f"gpsd e2e: navd's fix time mapping error: p1 {q[0] * 1e3:+.0f} ms, median "
          f"{q[1] * 1e3:+.0f} ms, p99 {q[2] * 1e3:+.0f} ms ({len(eps)} fixes)")
    # 20 ms at 15 m/s is 0.3 m, well inside the 1 m the accuracy asserts below resolve
    assert abs(p[1]) < 0.02 and abs(q[1]) < 0.02, (p, q)


def test_gpsd_outage_alert(trouble):
    log, cap, t0 = trouble["log"], trouble["cap"], trouble["t0"]
    edges = [(a["t"] - cap.offset - t0, a["active"]) for a in C.read_topic(log, "/nav/alerts")
             if a["name"] == "GNSS_LOST"]
    on = [t for t, a in edges if a and OUTAGE[0] - 1.0 < t < OUTAGE[1]]
    off = [t for t, a in edges if not a and OUTAGE[0] < t < OUTAGE[1] + 5.0]
    print(f"gpsd e2e: GNSS_LOST edges (scenario s): {[(round(t, 2), a) for t, a in edges]}")
    assert on, edges
    assert 1.5 <= on[0] - OUTAGE[0] <= 2.5, (on[0] - OUTAGE[0], edges)
    assert off and 0.0 <= off[0] - OUTAGE[1] <= 1.0, (off, edges)
    # and on the bus
    bus = [(t - t0, a) for t, a in C.alert_edges(cap, "GNSS_LOST")]
    assert any(a and OUTAGE[0] + 1.4 < t < OUTAGE[0] + 2.7 for t, a in bus), bus


def _errors(d):
    t, err = C.logged_errors(C.logged_states(d["log"]), d["cap"].offset, d["sim"].truth)
    return t - d["t0"], err


def _jump_growth(s, err, a: float, b: float) -> float:
    before = err[(s > a - 2.0) & (s <= a)]
    during = err[(s > a) & (s < b + 2.0)]
    assert len(before) > 50 and len(during) > 100, (a, len(before), len(during))
    growth = float(during.max() - before.mean())
    print(f"gpsd e2e: jump at {a:.0f} s: error {before.mean():.2f} m before, max {during.max():.2f} m "
          f"during (+{growth:.2f} m)")
    return growth


def test_gpsd_jump_before_outage(trouble):
    s, err = _errors(trouble)
    assert _jump_growth(s, err, *JUMPS[0]) < 1.0


@pytest.mark.parametrize("jump", JUMPS[1:], ids=("62s", "78s"))
def test_gpsd_jumps_after_outage(trouble, jump):
    s, err = _errors(trouble)
    assert _jump_growth(s, err, *jump) < 1.0


def test_gpsd_outage_error(trouble):
    s, err = _errors(trouble)
    out = err[(s > OUTAGE[0]) & (s < OUTAGE[1] + 1.0)]
    print(f"gpsd e2e: outage: max error {out.max():.2f} m ({len(out)} states)")
    assert len(out) > 0.85 * 50 * (OUTAGE[1] - OUTAGE[0]), len(out)
    assert out.max() < 3.0, out.max()


def test_gpsd_kill_restart(trouble):
    res, log, cap = trouble["res"], trouble["log"], trouble["cap"]
    ev = {e[1]: e for e in res["events"]}
    t_kill, t_start = ev["gpsd_kill"][2], ev["gpsd_start"][2]  # wall = bus clock
    status = C.read_topic(log, "/nav/status")
    src = [(m["t"], m["gnss_source"]) for m in status]
    before = [g for t, g in src if t_kill - 3.0 < t < t_kill]
    gap = [g for t, g in src if t_kill + 0.5 < t < t_start]
    after = [(t, g) for t, g in src if t > t_start]
    print(f"gpsd e2e: gnss_source before the kill {sorted(set(before))}, while gpsd is away "
          f"{sorted(set(gap))}, after {sorted(set(g for _, g in after))}")
    # the source's states: connecting, connected, fix, no-fix, lost
    assert before and all(g == "gpsd:fix" for g in before), before
    assert gap and all(g == "gpsd:lost" for g in gap), gap
    back = [t for t, g in after if g in ("gpsd:connected", "gpsd:fix")]
    assert back, after
    print(f"gpsd e2e: source connected again {back[0] - t_start:.2f} s after gpsd's restart")
    # GNSS_LOST over the gap: raised lost_after_s (2 s) after the last fix, cleared by the first
    lost = [(a["t"], a["active"]) for a in C.read_topic(log, "/nav/alerts") if a["name"] == "GNSS_LOST"]
    raised = [t for t, a in lost if a and t_kill < t < t_start + 5.0]
    cleared = [t for t, a in lost if not a and raised and t > raised[0]]
    assert raised and 1.5 <= raised[0] - t_kill <= 2.5, (lost, t_kill)
    assert cleared and cleared[0] - t_start < 5.0, (lost, t_start)
    fixes = [m["t"] for m in C.read_topic(log, "/gnss/input")]
    assert any(t > t_start for t in fixes), "no fix after gpsd's restart"
    first_after = min(t for t in fixes if t > t_kill + 1.0)
    print(f"gpsd e2e: first fix after the kill at {first_after - t_kill:.2f} s (gpsd restarted at "
          f"{t_start - t_kill:.2f} s)")
    # the state goes on through it all: no gap in NAVD_POS_LOCAL
    tb, _ = cap.series("NAVD_POS_LOCAL", "X")
    gaps = np.diff(tb)
    print(f"gpsd e2e: {len(tb)} state frames, largest gap {gaps.max() * 1e3:.0f} ms")
    assert gaps.max() < 0.5, gaps.max()
    assert len(tb) > 0.85 * 50 * (T_TO - T_FROM - 2.0), len(tb)
