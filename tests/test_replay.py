"""navd replay on the simulator's output: byte identity, /nav/state in its units against the
truth, /can/rx frame for frame, SKID in the lock-up, --to-bus on a virtual bus, a directory in
parallel with a broken file, and the candump reader against python-can's."""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import numpy as np
import pytest

from navd import cli
from navd.replay import inputs as replay_inputs
from navd.log import config_files
from navd.replay import run as R
from navd.log import iter_can_frames, read_log

REPO = Path(__file__).resolve().parents[1]
REF_CAR = REPO / "config" / "examples" / "reference-car.yaml"


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """navd sim paper, written to files, and its replay (MCAP) through the CLI."""
    from navd.sim import simulate, write

    d = tmp_path_factory.mktemp("paper")
    sim = simulate("paper", seed=0)
    paths = write(sim, d)
    out = d / "out.mcap"
    rc = cli.main(["replay", "--config", str(REF_CAR), "--can", paths["can"], "--gnss", paths["nmea"],
                   "--out", str(out), "--no-progress"])
    assert rc == 0
    return sim, paths, out


@pytest.fixture(scope="module")
def short(paper, tmp_path_factory):
    """The first 12 s of the paper drive as files (fast enough to replay four times)."""
    sim, paths, _ = paper
    d = tmp_path_factory.mktemp("short")
    t_end = sim.truth["t"][0] + 12.0
    lines = [ln for ln in Path(paths["can"]).read_text().splitlines(True) if float(ln[1:ln.index(")")]) < t_end]
    (d / "can.log").write_text("".join(lines))
    nmea = []
    for ln in Path(paths["nmea"]).read_text().splitlines(True):
        if ln.startswith(("$GPGGA", "$GPRMC", "$GPGST")):
            hh, mm, ss = ln.split(",")[1][:2], ln.split(",")[1][2:4], ln.split(",")[1][4:]
            keep = (int(hh) * 3600 + int(mm) * 60 + float(ss)) < (t_end % 86400)
        if keep:
            nmea.append(ln)
    (d / "gnss.nmea").write_text("".join(nmea))
    return d, len(lines)


def test_same_inputs_same_bytes_and_mcap_replay_reproduces_it(short):
    d, n_frames = short
    a, b, c, e = (d / f"{k}.mcap" for k in "abce")
    for out in (a, b):
        res = R.replay_files(REF_CAR, d / "can.log", d / "gnss.nmea", out)
        assert res.frames == n_frames and res.fixes > 100 and res.states > 500
    assert a.read_bytes() == b.read_bytes()
    # MCAP -> replay (config and DBCs from its attachments) -> replay again
    R.replay_mcap(a, c)
    R.replay_mcap(c, e)
    assert c.read_bytes() == e.read_bytes()
    # and since the raw inputs and attachments survive the log, the first replay of the log
    # is the file replay itself, byte for byte
    assert c.read_bytes() == a.read_bytes()


def test_mcap_replay_with_given_config_runs_the_same_estimator(short):
    d, _ = short
    a = d / "a.mcap"
    if not a.exists():
        R.replay_files(REF_CAR, d / "can.log", d / "gnss.nmea", a)
    f = d / "f.mcap"
    R.replay_mcap(a, f, config=REF_CAR)
    sa = [m for _, _, m in read_log(a, topics=("/nav/state",))]
    sf = [m for _, _, m in read_log(f, topics=("/nav/state",))]
    assert sa == sf


def test_can_rx_holds_every_input_frame_exactly(paper):
    _, paths, out = paper
    src = list(can.LogReader(paths["can"]))
    got = list(iter_can_frames(out))
    assert len(got) == len(src)
    for m, g in zip(src, got):
        assert (g["t"], g["id"], g["data"], g["dlc"], g["channel"]) == (
            m.timestamp, m.arbitration_id, m.data.hex(), m.dlc, m.channel)


def test_nav_state_fields_units_against_truth(paper):
    sim, _, out = paper
    tr = sim.truth
    states = [m for _, _, m in read_log(out, topics=("/nav/state",))]
    assert len(states) == pytest.approx(42 * 50, rel=0.02)  # output.state_hz 50 over 42 s
    schema = json.loads((REPO / "navd" / "schemas" / "navd.State.json").read_text())
    for s in states:
        assert set(schema["required"]) <= set(s)
    t = np.array([s["t"] for s in states])
    # compare after the filter settled and before the lock-up (the skid is judged elsewhere)
    lock = next(e["t_start"] for e in sim.events if e["kind"] == "front_lock")
    # (1 s before it: the brakes bite, the front wheels decelerate before they lock)
    sel = (t > t[0] + 5.0) & (t < lock - 1.0)
    get = lambda k: np.array([np.nan if s[k] is None else s[k] for s in states])[sel]  # noqa: E731
    ts = t[sel]
    speed_true = np.interp(ts, tr["t"], tr["speed"])
    assert np.max(np.abs(get("speed") - speed_true)) < 0.5  # m/s
    assert np.all(np.abs(get("heading")) <= math.pi)  # rad, wrapped
    psi_true = np.interp(ts, tr["t"], np.unwrap(tr["psi"]))
    dpsi = (get("heading") - psi_true + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(dpsi)) < math.radians(3.0)
    lat_true = np.interp(ts, tr["t"], tr["lat"])  # deg
    lon_true = np.interp(ts, tr["t"], tr["lon"])
    dn = (get("lat") - lat_true) * 111_320.0
    de = (get("lon") - lon_true) * 111_320.0 * math.cos(math.radians(lat_true[0]))
    # m: the simulated receiver has ~1.5 m noise plus a slowly varying bias of a few metres,
    # which no filter can see; a unit or frame mistake (rad, the antenna for G) is far larger
    assert np.percentile(np.hypot(de, dn), 95) < 8.0
    yaw_true = np.interp(ts, tr["t"], tr["yaw_rate"])  # rad/s
    assert np.max(np.abs(get("yaw_rate") - yaw_true)) < 0.1
    assert np.all((get("R") > 0.25) & (get("R") < 0.4))  # m, rolling radius ~0.313
    assert np.all(get("std_x") > 0) and np.all(get("std_x") < 3.0)  # m


def test_skid_alert_in_the_lock_up_window(paper):
    sim, _, out = paper
    lock = next(e for e in sim.events if e["kind"] == "front_lock")
    alerts = [m for _, _, m in read_log(out, topics=("/nav/alerts",))]
    skid_on = [a["t"] for a in alerts if a["name"] == "SKID" and a["active"]]
    assert skid_on, alerts
    assert lock["t_start"] <= skid_on[0] <= lock["t_start"] + 0.5
    assert not any(lock["t_start"] > t for t in skid_on)  # no false SKID before the lock-up


def test_to_bus_virtual_sends_every_frame_in_order(paper):
    _, paths, out = paper
    frames = R.frames_of(out)[:3000]
    with can.Bus(interface="virtual", channel="h7-replay", receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel="h7-replay") as rx:
        n = R.play_to_bus(frames, tx)
        got = []
        while len(got) < n:
            m = rx.recv(timeout=1.0)
            assert m is not None, f"received {len(got)} of {n}"
            got.append(m)
    assert n == len(frames)
    assert [(m.arbitration_id, bytes(m.data), m.dlc) for m in got] == \
        [(m.arbitration_id, bytes(m.data), m.dlc) for m in frames]


def test_to_bus_realtime_paces_by_recorded_deltas(paper):
    _, paths, _ = paper
    frames = replay_inputs.read_can_log(paths["can"])[:200]
    slept = []
    now = [0.0]

    def sleep(s):  # a clock that advances only when slept: checks the schedule exactly
        slept.append(s)
        now[0] += s

    with can.Bus(interface="virtual", channel="h7-rt") as tx:
        R.play_to_bus(frames, tx, realtime=True, sleep=sleep, clock=lambda: now[0])
    assert sum(slept) == pytest.approx(frames[-1].timestamp - frames[0].timestamp, abs=1e-6)


def test_directory_in_parallel_with_a_broken_file(short, tmp_path, capsys):
    d, _ = short
    src = tmp_path / "in"
    src.mkdir()
    R.replay_files(REF_CAR, d / "can.log", d / "gnss.nmea", src / "one.mcap")
    (src / "two.mcap").write_bytes((src / "one.mcap").read_bytes())
    (src / "bad.mcap").write_bytes(b"not an mcap file at all")
    rc = cli.main(["replay", str(src), "--out", str(tmp_path / "out"), "--jobs", "2"])
    table = capsys.readouterr().out.splitlines()
    assert rc == 1
    assert table[0].split()[:5] == ["file", "duration_s", "frames", "distance_m", "alerts"]
    rows = {ln.split()[0]: ln for ln in table[1:]}
    assert set(rows) == {"bad.mcap", "one.mcap", "two.mcap"}
    assert "Error" in rows["bad.mcap"] or "error" in rows["bad.mcap"].lower()
    assert rows["one.mcap"].split()[1:] == rows["two.mcap"].split()[1:]
    assert (tmp_path / "out" / "one.mcap").read_bytes() == (src / "one.mcap").read_bytes()
    dur = float(rows["one.mcap"].split()[1])
    assert 11.0 < dur <= 12.0


def test_candump_reader_matches_python_can(tmp_path, paper):
    _, paths, _ = paper
    keys = ("timestamp", "arbitration_id", "is_extended_id", "dlc", "data", "channel", "is_rx",
            "is_fd", "is_remote_frame", "is_error_frame")
    ours, theirs = replay_inputs.read_can_log(paths["can"]), list(can.LogReader(paths["can"]))
    assert len(ours) == len(theirs)
    assert all(all(getattr(a, k) == getattr(b, k) for k in keys) for a, b in zip(ours, theirs))
    # lines the fast reader does not know go to python-can's reader: same result
    odd = tmp_path / "odd.log"
    odd.write_text("(1.000000) vcan0 123#R\n(1.500000) vcan0 12345678#0102\n(2.000000) 0 7FF#\n")
    ours, theirs = replay_inputs.read_can_log(odd), list(can.LogReader(odd))
    assert [(m.arbitration_id, m.is_remote_frame, m.is_extended_id, m.channel) for m in ours] == \
        [(m.arbitration_id, m.is_remote_frame, m.is_extended_id, m.channel) for m in theirs]


def test_config_from_attachments_by_file_name_when_roles_are_absent(tmp_path):
    from navd.config import load_config

    cfg = load_config(REF_CAR)
    atts = {Path(n).name: data for n, data in config_files.log_attachments(cfg).items()}  # no role dirs
    rebuilt = config_files.config_from_attachments(atts, tmp_path)
    assert rebuilt.car.steering == cfg.car.steering and rebuilt.filter == cfg.filter
    assert rebuilt.car.dbc.read_bytes() == cfg.car.dbc.read_bytes()
    with pytest.raises(Exception, match="not attached"):
        config_files.config_from_attachments({k: v for k, v in atts.items() if not k.endswith(".dbc")}, tmp_path / "x")
