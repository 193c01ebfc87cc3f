"""ESTIMATE_DEGRADED says why when the CAN inputs are stale (issue 24, section 5): the fault
drives of ``tests/test_fault_estimator.py``, read for the alert and its reason."""

from __future__ import annotations

import numpy as np
import pytest

from test_fault_estimator import control_ids, run_drive, sim  # noqa: F401 - fixtures

pytestmark = pytest.mark.slow


def test_can_silent_raises_estimate_degraded_with_its_reason(sim):  # noqa: F811
    """CAN silent from 5 to 9 s: ESTIMATE_DEGRADED with "can inputs stale" exactly while the
    inputs are stale (it cleared 1 s after, its min_off), never that reason otherwise."""
    t0 = sim.truth["t"][0]
    run = run_drive(sim, [m for m in sim.can_frames if not t0 + 5.0 <= m.timestamp < t0 + 9.0])
    stale = np.array([bool(s) for s in run.stale])
    assert stale.sum() > 30
    assert all("can inputs stale" in run.reasons[i] for i in np.flatnonzero(stale))
    assert run.degraded[stale].all()
    assert not any("can inputs stale" in r for r, s in zip(run.reasons, stale) if not s)
    assert not run.degraded[run.t > t0 + 9.0 + 1.2].any()


def test_no_can_raises_estimate_degraded_all_along(sim, control_ids):  # noqa: F811
    run = run_drive(sim, [m for m in sim.can_frames if m.arbitration_id not in control_ids])
    assert all("can inputs stale" in r for r in run.reasons) and run.degraded.all()


def test_the_reason_is_in_the_logs_event_and_the_daemons_alert_line(tmp_path):
    """The reason reaches the user: the paper's drive with its steer and wheel frames cut over
    5-9 s, through the pipeline with its MCAP log as the daemon runs it: the log's event of
    ESTIMATE_DEGRADED going on says "can inputs stale" (it said only "std 0.2 m")."""
    import json

    from mcap.reader import make_reader

    from navd.app.statustext import _alert_detail
    from navd.analysis.evaluate import _frame, reference_config
    from navd.gnss.nmea import NmeaParser
    from navd.log.writer import NavLog
    from navd.app.pipeline import Pipeline
    from navd.sim import load_dbc, simulate

    sim = simulate("paper", seed=0)
    t0 = sim.truth["t"][0]
    ids = {m.name: m.frame_id for m in load_dbc().messages}
    cut = {ids["STEERING"], ids["WHEEL_SPEEDS"]}
    cfg = reference_config()
    path = tmp_path / "silent.mcap"
    log = NavLog(path, config_files=cfg.source_files, metadata={"car": cfg.car.name})
    pipe = Pipeline(cfg, frame=_frame(sim), gnss_expected=True)
    parser = NmeaParser(uere_m=cfg.gnss.uere_m, default_std_m=cfg.gnss.default_std_m, source="nmea")
    frames = [m for m in sim.can_frames if not (m.arbitration_id in cut and t0 + 5.0 <= m.timestamp < t0 + 9.0)]
    lines = [(float(t), ln) for t, ln in sim.nmea]
    i = j = 0
    reasons_on = []
    while i < len(frames) or j < len(lines):
        if j >= len(lines) or (i < len(frames) and frames[i].timestamp <= lines[j][0]):
            out = pipe.on_frame(frames[i])
            log.write((("can_rx", (frames[i],)), *out.records))  # the frame, then its step's records
            i += 1
        else:
            t, line = lines[j]
            j += 1
            out = None
            for fix in parser.feed_line(line, t):
                out = pipe.on_fix(fix, line, t_now=t)
                log.write(out.records)
        for name, active, _ in (out.alert_changes if out is not None else ()):
            if name == "ESTIMATE_DEGRADED" and active:
                reasons_on.append((out.state["t"] - t0, _alert_detail(name, out.state,
                                                                      pipe.estimator.alerts.degraded_reasons)))
    log.close()
    alerts, events = [], []
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/nav/alerts", "/nav/events"]):
            d = json.loads(msg.data)
            (alerts if ch.topic == "/nav/alerts" else events).append(
                (msg.log_time / 1e9 - t0, d["text"] if ch.topic == "/nav/alerts" else d["message"]))
    on = [(t, m) for t, m in alerts if m.startswith("ESTIMATE_DEGRADED:")]
    # on at the start (the first fix's std), then within 1 s of the silence, saying why
    assert [m.split(", std")[0] for _, m in on] == ["ESTIMATE_DEGRADED: position std",
                                                    "ESTIMATE_DEGRADED: can inputs stale"], alerts
    assert 5.0 < on[1][0] < 6.0, on
    assert any(m.startswith("ESTIMATE_DEGRADED raised: ESTIMATE_DEGRADED: can inputs stale") for _, m in events)
    assert [d for t, d in reasons_on if 5.0 <= t < 9.0][0].startswith(": can inputs stale, "), reasons_on


@pytest.mark.parametrize("stamp", [float("nan"), float("inf"), float("-inf")])
def test_a_frame_without_a_finite_time_is_counted_and_changes_nothing(sim, stamp):  # noqa: F811
    """Found by benchmarks/fault_campaign.py: a frame stamped NaN or inf reached the status
    encoder (``int(nan)``: a ValueError traceback). It is counted as rejected and applies
    nothing: the drive's states are those of the drive without it."""
    import can

    from navd.analysis.evaluate import _frame, reference_config
    from navd.app.pipeline import Pipeline

    def states(frames):
        pipe = Pipeline(reference_config(), frame=_frame(sim), gnss_expected=False)
        out = [o.state for o in map(pipe.on_frame, frames) if o.state is not None]
        return pipe, out

    frames = sim.can_frames[:2000]
    bad = can.Message(timestamp=stamp, arbitration_id=frames[500].arbitration_id, data=frames[500].data,
                      is_extended_id=False)
    pipe, with_bad = states(frames[:1000] + [bad] + frames[1000:])
    _, clean = states(frames)
    assert pipe.frames_bad_time == 1
    assert pipe.status(frames[-1].timestamp)["rejected_frames"] >= 1
    assert len(with_bad) == len(clean) > 0
    assert [s["x"] for s in with_bad] == [s["x"] for s in clean]
