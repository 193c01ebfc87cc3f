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
from navd.daemon import Daemon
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

        feed(frames[:200])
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
