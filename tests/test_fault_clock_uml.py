"""The system clock stepped under ``navd run``, for real: User-Mode Linux, vcan0, ``date -s``.

One boot plays the simulated 'paper' drive (42 s) twice onto vcan0, each time to a fresh
``navd run``: once as it is, and once while the clock is stepped six times, 1 s, 1 hour and
1 year, each way (``tests/e2e/clockstep.py``; its players pace on CLOCK_MONOTONIC, which no
step moves). navd's states are taken where a car's other computers take them: NAVD_POS_LOCAL
frames on vcan0, timed by the receiving socket's monotonic clock, and compared with the
simulator's truth at that time. Asserted: with the steps, the position error (mean and
worst) and the state rate are those of the run without them, within what two runs of the
same drive differ by in UML; each step is an event in navd's MCAP log; the log's state times
never go back and its file names are in the order the files were written. A run whose player
UML could not run in time (over 10 % of the frames sent 20 ms late: the host's other jobs)
runs once more, as the e2e drives do.
"""

from __future__ import annotations

import json
import math
import shlex
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from e2e import common as C

pytestmark = [pytest.mark.uml, pytest.mark.slow]

YEAR = 365 * 86400.0
#: [s after the drive's first frame, step in s]: both ways, 1 s to 1 year, the last ones
#: undoing the first (the boot's clock ends where it was)
STEPS = [(5.0, -1.0), (9.0, +1.0), (13.0, -3600.0), (18.0, +3600.0), (23.0, +YEAR), (29.0, -YEAR)]
SKIP_START_S = 3.0  # s: the first fix and the filter's convergence (the same in both runs)


def _bus(out: Path, name: str, res: dict, cfg) -> dict:
    """The run's states as the bus carried them: NAVD_POS_LOCAL frames timed by the receiving
    socket's monotonic clock, during the drive."""
    from navd.io.can.encoder import NavdDecoder

    dec = NavdDecoder(cfg.output)
    pid = cfg.output.frame_ids["NAVD_POS_LOCAL"]
    m = []
    for line in (out / f"{name}-pos.jsonl").read_text().splitlines():
        t, data = json.loads(line)
        dec.decode(can.Message(arbitration_id=pid, data=bytes.fromhex(data), is_extended_id=False))  # CRC
        m.append(t)
    m = np.array(m)
    m = m[(m >= res["m_first_frame"] + SKIP_START_S) & (m <= res["m_last_frame"])]
    span = res["m_last_frame"] - res["m_first_frame"] - SKIP_START_S
    return {"bus_rate_hz": len(m) / span, "bus_max_gap_s": float(np.diff(m).max()) if len(m) > 1 else math.inf}


def _log(out: Path, name: str, res: dict, sim, played: list) -> dict:
    """The run's states in navd's MCAP log, each at its time of validity (navd's clock, put on
    the drive's by the receive times of the first played frames, before any step), against the
    simulator's truth; the alerts raised; the step events."""
    from navd.log.reader import expand_can, read_log

    states, rx, alerts, events = [], [], set(), []
    for p in sorted((out / f"log-{name}").glob("*.mcap")):
        for topic, _, msg in read_log(p, topics=("/nav/state", "/can/rx", "/nav/alerts", "/nav/events")):
            if topic == "/nav/state":
                states.append(msg)
            elif topic == "/can/rx":
                rx.extend(expand_can(msg))
            elif topic == "/nav/alerts":
                alerts.update([msg["name"]] if msg["active"] else [])
            elif msg.get("name") == "navd.clock":
                events.append(msg["message"])
    t_log0 = played[0].timestamp
    early = [f for f in played if f.timestamp < t_log0 + STEPS[0][0] - 0.5]
    diffs, j = [], 0
    for r in rx:
        while j < len(early) and (early[j].arbitration_id != r["id"] or bytes(early[j].data).hex() != r["data"]):
            j += 1
        if j >= len(early):
            break
        diffs.append(r["t"] - early[j].timestamp)
        j += 1
    offset = float(np.percentile(diffs, 10))  # the player sends late, never early
    t = np.array([s["t"] for s in states])
    tv = t - offset
    tr = sim.truth
    sel = (tv >= tr["t"][0] + SKIP_START_S) & (tv <= tr["t"][-1])
    x, y = np.array([s["x"] for s in states])[sel], np.array([s["y"] for s in states])[sel]
    err = np.hypot(x - np.interp(tv[sel], tr["t"], tr["x"]), y - np.interp(tv[sel], tr["t"], tr["y"]))
    return {"log_rate_hz": len(states) / (res["m_last_frame"] - res["m_first_frame"]),
            "log_max_gap_s": float(np.diff(t).max()), "log_min_gap_s": float(np.diff(t).min()),
            "log_span_s": float(t[-1] - t[0]),
            "mean_err_m": float(err.mean()) if len(err) else math.inf,
            "p95_err_m": float(np.percentile(err, 95)) if len(err) else math.inf,
            "max_err_m": float(err.max()) if len(err) else math.inf,
            "alerts": sorted(alerts), "events": events}


def figures(out: Path, name: str, res: dict, sim, played: list, cfg) -> dict:
    return {**_bus(out, name, res, cfg), **_log(out, name, res, sim, played),
            "player_late_frames": res.get("player_late_frames"), "navd_rc": res.get("navd_rc")}


@pytest.fixture(scope="module")
def stepped(uml_navd, tmp_path_factory):
    from navd.config import load_config

    tmp = tmp_path_factory.mktemp("fault-clock")
    sim = C.sim_files("paper", tmp / "sim")
    run = tmp / "run"  # the only host folder UML sees of the test's (hostfs, writable)
    run.mkdir()
    played, lo, hi = C.write_played(sim, run, 0.0, 42.0)
    runs, cfgs = [], {}
    for name, steps in (("plain", []), ("stepped", STEPS)):
        cfg_path = C.write_config(
            run / f"{name}.yaml", C.REFERENCE_CAR, can={"channel": "vcan0"},
            gnss={"sources": [{"type": "nmea", "path": f"/tmp/{name}.fifo"}], "origin": C.origin_of(sim)},
            # files of 5 s: the steps fall in rotations
            log={"dir": str(run / f"log-{name}"), "max_file_s": 5.0}, state_dir=f"/tmp/state-{name}")
        cfgs[name] = load_config(cfg_path)
        runs.append({"name": name, "navd": C.navd_argv(cfg_path, ("--state-dir", f"/tmp/state-{name}")),
                     "fifo": f"/tmp/{name}.fifo", "steps": [list(s) for s in steps],
                     "state_dir": f"/tmp/state-{name}"})
    spec = {"outdir": str(run), "frames": str(run / "play.log"), "t_log0": played[0].timestamp,
            "nmea_lines": C.nmea_schedule(sim, lo, hi), "pos_id": cfgs["plain"].output.frame_ids["NAVD_POS_LOCAL"],
            "runs": runs, "tail_s": 1.0}
    (run / "spec.json").write_text(json.dumps(spec))
    script = (f"exec {shlex.quote(sys.executable)} {shlex.quote(str(C.E2E / 'clockstep.py'))} "
              f"{shlex.quote(str(run / 'spec.json'))}\n")
    r = uml_navd(script, outdir=run, timeout=900)
    r.check()
    res = json.loads((run / "result.json").read_text())
    fig = {name: figures(run, name, res[name], sim, played, cfgs[name]) for name in res}
    for name, f in fig.items():
        print(f"clock steps e2e, {name}: states on the bus {f['bus_rate_hz']:.1f} Hz, longest gap "
              f"{f['bus_max_gap_s']:.3f} s; in the log {f['log_rate_hz']:.1f} Hz, longest gap {f['log_max_gap_s']:.3f} s; "
              f"position error at validity mean {f['mean_err_m']:.2f} m, p95 {f['p95_err_m']:.2f} m, max "
              f"{f['max_err_m']:.2f} m; alerts {f['alerts']}; {len(f['events'])} clock events; player late "
              f"(>20 ms) {f['player_late_frames']} of {res[name].get('frames')} frames, attempt {res[name].get('attempt')}; "
              f"navd exit {f['navd_rc']}")
    return {"run": run, "res": res, "fig": fig, "sim": sim}


def test_the_steps_were_made(stepped):
    steps = stepped["res"]["stepped"]["steps"]
    assert [s["asked"] for s in steps] == [d for _, d in STEPS]
    for s in steps:  # the clock did step, by what was asked
        assert abs(s["step"] - s["asked"]) < 0.05, s


def test_both_runs_ended_cleanly(stepped):
    assert {n: f["navd_rc"] for n, f in stepped["fig"].items()} == {"plain": 0, "stepped": 0}


def test_a_stepped_clock_changes_neither_the_error_nor_the_state_rate(stepped):
    plain, step = stepped["fig"]["plain"], stepped["fig"]["stepped"]
    # the estimate at its time of validity does not depend on the host's load: two plain runs
    # of this drive in UML had means of 3.36 and 3.54 m, worst 4.45 and 4.23 m (the bounds
    # are a few times that spread); the unchanged daemon's stepped run: mean 18.7 m, worst 33 m
    assert step["mean_err_m"] < 1.2 * plain["mean_err_m"] + 0.2, (step, plain)
    assert step["max_err_m"] < 1.3 * plain["max_err_m"] + 0.5, (step, plain)
    # the rate depends on it: a player UML cannot run in time sends in bursts (fewer 20 ms
    # slots with an input), and navd runs behind. Two plain runs: 47.6 and 41.8 Hz in the
    # log, gaps on the bus up to 0.39 s; the unchanged daemon's stepped run: 19.6 Hz, 4.9 s
    assert step["log_rate_hz"] > 0.8 * plain["log_rate_hz"], (step, plain)
    assert step["log_max_gap_s"] < 0.5 and step["bus_max_gap_s"] < 1.0, (step, plain)
    assert step["bus_rate_hz"] > 0.8 * plain["bus_rate_hz"], (step, plain)
    # no alert the plain run did not raise (GNSS_LOST, ESTIMATE_DEGRADED after a jump)
    assert set(step["alerts"]) <= set(plain["alerts"]), (step["alerts"], plain["alerts"])


def test_each_step_is_an_event_in_the_log(stepped):
    events = stepped["fig"]["stepped"]["events"]
    made = [s["step"] for s in stepped["res"]["stepped"]["steps"]]
    deltas = [float(e.split("stepped by ")[1].split(" s")[0]) for e in events]
    assert len(deltas) == len(made), events
    for got, want in zip(deltas, made):
        assert abs(got - want) < 0.05, (events, made)
    assert stepped["fig"]["plain"]["events"] == []


def test_log_times_and_file_names_stay_in_order(stepped):
    files = sorted((stepped["run"] / "log-stepped").glob("*.mcap"))
    assert len(files) >= 6, files  # 42 s in files of 5 s
    seq = [int(p.stem.rsplit("-", 1)[1]) for p in files]
    assert seq == sorted(seq), [p.name for p in files]  # the name order is the write order
    f = stepped["fig"]["stepped"]
    # the states' times never go back, and they are one drive's: 42 s, not an hour or a year
    assert f["log_min_gap_s"] >= 0.0 and f["log_span_s"] < 50.0, f
