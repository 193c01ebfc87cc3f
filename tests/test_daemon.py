"""The daemon on a python-can virtual channel fed the simulated 'paper' drive at 20x real time
(``navd demo``'s machinery: player thread, NMEA through a FIFO, scaled clock), with a second bus
on the channel recording everything navd transmits."""

from __future__ import annotations

import io
import math
import threading

import can
import numpy as np
import pytest

from navd.io.can.encoder import NavdDecoder
from navd.commands.demo import run_demo
from navd.config import OUTPUT_MESSAGES, OutputConfig
from navd.analysis.evaluate import gnss_experiment
from navd.sim import simulate

SPEED = 20.0


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    sim = simulate("paper", seed=0)
    channel = "navd-test-daemon"
    rx = can.Bus(interface="virtual", channel=channel)
    got: list[can.Message] = []
    stop = threading.Event()

    def listen():
        # after the stop, take what is still queued: on a busy machine this thread runs behind
        while True:
            m = rx.recv(0.05)
            if m is not None:
                got.append(m)
            elif stop.is_set():
                break

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    out = tmp_path_factory.mktemp("demo")
    res = run_demo(sim=sim, speed=SPEED, out=out, quiet=False, status_every=0.5, stream=io.StringIO(),
                   channel=channel)
    stop.set()
    th.join(30)
    assert not th.is_alive()
    rx.shutdown()
    res["received"] = got
    res["reference"] = gnss_experiment(sim=sim)  # the same pipeline without sockets
    return res


def _navd_frames(res):
    player_ids = {m.arbitration_id for m in res["sim"].can_frames}
    return [m for m in res["received"] if m.arbitration_id not in player_ids]


def test_sends_only_on_its_own_ids(drive):
    own = set(OutputConfig().frame_ids.values())
    ids = {m.arbitration_id for m in _navd_frames(drive)}
    assert ids and ids <= own, sorted(map(hex, ids - own))
    assert ids == own  # and every one of its nine messages went out
    assert drive["daemon"].counters["tx_refused"] == 0


def test_frames_decode_with_valid_crc_and_counters(drive):
    dec = NavdDecoder(OutputConfig())
    names = [dec.decode(m).name for m in _navd_frames(drive)]  # ChecksumError on a bad CRC
    assert set(names) == set(OUTPUT_MESSAGES)
    assert dec.counter_errors == 0


def _series(res, name):
    dec = NavdDecoder(OutputConfig())
    return [f for f in (dec.decode(m) for m in _navd_frames(res)) if f is not None and f.name == name]


def test_state_rate_50hz_and_status_1hz(drive):
    # rates on the drive's clock (the frames carry the CAN receive time they answer)
    pos = _series(drive, "NAVD_POS_LOCAL")
    t = np.array([f.t for f in pos])
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert 45.0 <= rate <= 55.0, rate
    st = _series(drive, "NAVD_STATUS")
    # during the drive (after it, the bus is quiet and the status runs on the demo's clock)
    ts = np.array([f.t for f in st if t[0] - 1.0 <= f.t <= t[-1]])
    srate = (len(ts) - 1) / (ts[-1] - ts[0])
    assert 0.9 <= srate <= 1.1, srate
    # and the drive (42 s) was covered from start to end
    assert t[-1] - t[0] == pytest.approx(42.0, abs=1.0)


def test_positions_on_the_bus_match_the_truth(drive):
    sim, ref = drive["sim"], drive["reference"]
    shift = drive["t0"] - drive["drive_t0"]
    pos = _series(drive, "NAVD_POS_LOCAL")
    t = np.array([f.t for f in pos]) - shift
    x = np.array([f.values["X"] for f in pos])
    y = np.array([f.values["Y"] for f in pos])
    tr = sim.truth
    sel = t >= float(sim.nmea_valid[0]) + 2.0
    err = np.hypot(x[sel] - np.interp(t[sel], tr["t"], tr["x"]), y[sel] - np.interp(t[sel], tr["t"], tr["y"]))
    # the socket-less pipeline on the same drive (navd.analysis.evaluate) is the yardstick: the daemon
    # may lose a little to quantised output and thread timing, not more
    assert np.mean(err) <= 1.15 * ref.mean_err_m + 0.3, (np.mean(err), ref.mean_err_m)
    assert np.percentile(err, 95) <= 1.15 * ref.p95_err_m + 0.5
    assert drive["mean_err_m"] == pytest.approx(np.mean(err), abs=0.5)  # the log says the same


def test_skid_alert_follows_the_lock_up(drive):
    assert drive["lock_t"] is not None and drive["skid_t"] is not None
    assert 0.0 <= drive["skid_t"] - drive["lock_t"] <= 0.5


def test_gnss_clock_mapped_the_replayed_nmea(drive):
    d = drive["daemon"]
    # the NMEA carries 2026-06-01 times, the bus "now": one mapping, offset = the shift
    assert not d.gnss_clock.synced and d.gnss_clock.resyncs == 1
    assert d.gnss_clock.offset == pytest.approx(drive["t0"] - drive["drive_t0"], abs=0.05 * SPEED)
    assert d.pipeline.fixes_rejected == 0, dict(d.pipeline.sanity.counts)


def test_ordered_shutdown_left_a_finalised_log(drive):
    from navd.log import is_finalised, read_log

    files = drive["log_files"]
    assert len(files) == 1 and is_finalised(files[0])
    last = [m for _, _, m in read_log(files[0], topics=("/nav/status",))][-1]
    assert last["stopping"] is True
    assert not math.isnan(drive["mean_err_m"])


def test_the_log_holds_every_frame_sent_in_order(drive):
    """The daemon writes an output step's log records once its frames are out and the bus is
    next quiet (or before the next frame's): none is lost or reordered. The log's /can/tx is
    exactly what the listener took off the bus from navd, in order, and /nav/state has one
    record per NAVD_MOTION frame."""
    from navd.log import read_log
    from navd.log.reader import iter_can_frames

    (path,) = drive["log_files"]
    sent = _navd_frames(drive)
    logged = list(iter_can_frames(path, "/can/tx"))
    assert len(sent) > 1000
    assert [(f["id"], f["data"]) for f in logged] == [(m.arbitration_id, bytes(m.data).hex()) for m in sent]
    motion = OutputConfig().frame_ids["NAVD_MOTION"]
    states = list(read_log(path, topics=("/nav/state",)))
    assert len(states) == sum(m.arbitration_id == motion for m in sent)


def test_the_daemons_log_replays_from_its_own_attachments(drive, tmp_path):
    """``navd replay LOG`` without ``--config``: the configuration, the car's DBC and navd's DBC
    attached to the daemon's log rebuild its pipeline, which runs the log's inputs to the
    daemon's estimates (not to its exact floats: the daemon hands a fix over when the bus has
    reached it, the replay at its arrival time, so the outputs fall at other instants)."""
    from navd.log import read_log
    from navd.log.reader import attachments
    from navd.replay.run import replay_mcap

    (path,) = drive["log_files"]
    assert {n.partition("/")[0] for n in attachments(path)} == {"config", "car_dbc", "output_dbc"}
    res = replay_mcap(path, tmp_path / "replayed.mcap")
    from navd.log.reader import iter_can_frames

    frame_t = [f["t"] for f in iter_can_frames(path)]
    assert res.frames == len(frame_t) > 8000
    assert res.fixes == sum(1 for _ in read_log(path, topics=("/gnss/input",))) > 400
    # over the CAN stream's span: a fix that arrived outside it (after the last frame: 2-6 of
    # them here, how many is the machine's doing, the NMEA feeder running ahead of the player)
    # the daemon never handed over, as the bus never reached it, and the replay gives it at its
    # arrival, with a state (a loaded CI run replayed 13 states more than the daemon's 2,101,
    # where 0-1 more is the rule here)
    lo, hi = frame_t[0], frame_t[-1]
    ours = [m for _, _, m in read_log(path, topics=("/nav/state",)) if lo <= m["t"] <= hi]
    theirs = [m for _, _, m in read_log(tmp_path / "replayed.mcap", topics=("/nav/state",)) if lo <= m["t"] <= hi]
    assert abs(len(theirs) - len(ours)) <= 5, (len(theirs), len(ours))
    t = np.array([m["t"] for m in ours])
    tr = np.array([m["t"] for m in theirs])
    lat0 = math.radians(ours[len(ours) // 2]["lat"])
    d = []
    for key, scale in (("lat", 111_320.0), ("lon", 111_320.0 * math.cos(lat0))):
        a = np.array([np.nan if m[key] is None else m[key] for m in ours])
        b = np.interp(t, tr, np.array([np.nan if m[key] is None else m[key] for m in theirs]))
        d.append((a - b) * scale)
    dist = np.hypot(*d)
    dist = dist[np.isfinite(dist)]
    assert dist.size > 1900
    # at most instants the same estimate; around a fix's hand-over they differ by a part of
    # its correction: a daemon behind the bus hands a fix over at its time of validity, before
    # its arrival (p99 0.3 m on a quiet machine, p95 3.2 m in a loaded CI run), never by a
    # divergence (a wrong configuration would move the median by metres)
    assert np.median(dist) < 0.5 and np.percentile(dist, 99) < 10.0, (np.median(dist), np.percentile(dist, 99))
