"""The daemon's bus failure handling: back-off while the bus cannot be opened, recovery after a
bus that fails under it, the estimate kept through the outage, and no spinning meanwhile."""

from __future__ import annotations

import dataclasses
import errno
import io
import threading
import time
from pathlib import Path

import can
import pytest

from navd.config import load_config
from navd.app.daemon import Daemon
from navd.sim import simulate

REPO = Path(__file__).resolve().parents[1]
CHANNEL = "navd-test-bus"


@pytest.fixture(scope="module")
def frames():
    sim = simulate("paper", seed=0)
    # 5 s into the drive the car is moving; keep the inputs only, in time order
    ids = {0x120, 0x1A0}
    return [m for m in sim.can_frames if m.arbitration_id in ids and m.timestamp >= sim.t0 + 5.0]


def test_backoff_recovery_and_estimate_kept(tmp_path, frames):
    cfg = load_config(REPO / "config" / "examples" / "reference-car.yaml")
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, sources=()), state_dir=tmp_path)
    calls = []

    def factory():
        calls.append(time.monotonic())
        if len(calls) <= 5:  # the interface is missing for the first five attempts
            raise OSError(errno.ENODEV, "No such device")
        return can.Bus(interface="virtual", channel=CHANNEL)

    d = Daemon(cfg, logging_enabled=False, bus_factory=factory, quiet=True, out=io.StringIO(),
               max_seconds=30.0, status_every=0.5)
    feeder = can.Bus(interface="virtual", channel=CHANNEL)
    th = threading.Thread(target=d.run, daemon=True)
    cpu0, wall0 = time.process_time(), time.monotonic()
    th.start()
    try:
        # 1. while the bus cannot be opened: back-off 0.1, 0.2, 0.4, 0.8, 1.6 s
        deadline = time.monotonic() + 10
        while d.bus is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert d.bus is not None and d.ready_sent
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        gaps = [b - a for a, b in zip(calls, calls[1:])]
        for gap, want in zip(gaps, (0.1, 0.2, 0.4, 0.8, 1.6)):
            assert want - 0.01 <= gap <= want + 0.15, gaps
        assert wall >= 3.0
        # no spinning: the loop slept between attempts (25 Hz at most) and used little CPU
        assert d.iterations <= 30 * wall, d.iterations
        assert cpu <= 0.25 * wall, (cpu, wall)

        # 2. inputs flow: 1 s of the drive at real time
        def feed(chunk):
            t0 = time.monotonic()
            for m in chunk:
                dt = (m.timestamp - chunk[0].timestamp) - (time.monotonic() - t0)
                if dt > 0:
                    time.sleep(dt)
                feeder.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))

        it0, reads0 = d.iterations, d.loop_clock.reads
        feed(frames[:200])
        it1, reads1 = d.iterations, d.loop_clock.reads
        # while frames flow the loop's time comes from their stamps (navd.app.loopclock): a real
        # read of the clock per READ_EVERY frames or MAX_SPAN_S, plus one after each idle spell
        assert it1 - it0 >= 190
        assert reads1 - reads0 <= (it1 - it0) / 8, (reads1 - reads0, it1 - it0)
        time.sleep(0.2)
        est = d.pipeline.estimator
        t_before, x_before = est.t, est.estimate()
        resets_before = est.health()["resets"]
        assert d.bus_state == "ok" and x_before["speed"] > 5.0

        # 3. the bus fails under the daemon (closed: recv raises CanOperationError)
        d.bus.shutdown()
        deadline = time.monotonic() + 5
        while d.counters["bus_opens"] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert d.counters["bus_failures"] == 1 and d.counters["bus_opens"] == 2
        assert calls[-1] - calls[-2] >= 0.09  # re-opened after reconnect_min_s, not at once

        # 4. inputs return: the estimate continues from where it was (no reset, no reinit)
        feed(frames[200:400])
        time.sleep(0.2)
        after = est.estimate()
        assert est.t > t_before + 1.0
        assert est.health()["resets"] == resets_before and est.health()["reinits"] == 0
        moved = ((after["x"] - x_before["x"]) ** 2 + (after["y"] - x_before["y"]) ** 2) ** 0.5
        # about 2 s at the drive's speed (the outage itself is a gap in time, not a jump)
        assert moved > 5.0
        assert d.bus_state == "ok"
    finally:
        d.request_stop("test")
        th.join(10)
        feeder.shutdown()
    assert not th.is_alive()
    assert d.final_status is not None and d.final_status["stopping"] is True


def test_a_steps_log_waits_for_a_frame_that_sends_nothing_and_is_never_lost(tmp_path, frames, monkeypatch):
    """After an output step's frames are sent, its log records wait: for the next frame that
    sends nothing, whose handling writes them (its own record queued behind them), or for a
    receive that times out (a quiet bus), or not at all once more than MAX_DEFERRED_LOG
    records wait. Every record reaches the log, in order."""
    import navd.app.daemon as daemon_mod
    from navd.app.daemon import LOOP_S
    from navd.log import read_log
    from navd.replay.inputs import read_mcap_inputs

    cfg = load_config(REPO / "config" / "examples" / "reference-car.yaml")
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, sources=()), state_dir=tmp_path,
                              log=dataclasses.replace(cfg.log, dir=tmp_path / "log"))
    channel = "navd-test-quiet"
    d = Daemon(cfg, bus_factory=lambda: can.Bus(interface="virtual", channel=channel), quiet=True,
               out=io.StringIO())
    feeder = can.Bus(interface="virtual", channel=channel)
    d._build()
    assert d._try_open(time.monotonic())
    pipe, log = d.pipeline, d.navlog
    inputs = iter(frames)
    fed = []

    def step():
        """The next input through the daemon's path: receive, handle, emit."""
        m = next(inputs)
        feeder.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
        got = d._recv()
        assert got is not None and got.arbitration_id == m.arbitration_id
        fed.append(got)
        out = pipe.on_frame(got)
        d._emit(out, got)
        return out

    def until_a_step_sends() -> None:
        while True:
            out = step()
            if out.frames and out.state is not None:
                return

    try:
        # 1. the frames that follow: those that send keep the records waiting (theirs join
        # the queue); the first that sends nothing writes them all
        until_a_step_sends()
        waiting = len(d.log_waiting)
        assert waiting >= 3  # the frame's record, the state, the sent frames
        n0 = log.messages
        while step().frames:
            assert len(d.log_waiting) > waiting and log.messages == n0
            waiting = len(d.log_waiting)
        assert not len(d.log_waiting)
        assert log.messages >= n0 + 3  # the state (state, pose) and the step's other records
        # 2. a quiet bus: the receive times out after LOOP_S, then the records are written
        until_a_step_sends()
        assert len(d.log_waiting)
        n1 = log.messages
        t0 = time.monotonic()
        assert d._recv() is None
        assert time.monotonic() - t0 >= 0.9 * LOOP_S
        assert not len(d.log_waiting) and log.messages >= n1 + 3
        # 3. past MAX_DEFERRED_LOG waiting records they are written at once
        monkeypatch.setattr(daemon_mod, "MAX_DEFERRED_LOG", 0)
        until_a_step_sends()
        assert not len(d.log_waiting)
    finally:
        feeder.shutdown()
        d._shutdown()
    (path,) = sorted((tmp_path / "log").glob("*.mcap"))
    states = [m["t"] for _, _, m in read_log(path, topics=("/nav/state",))]
    assert len(states) == 3 and states == sorted(states)
    rx, _ = read_mcap_inputs(path)
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rx] == \
        [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in fed]
