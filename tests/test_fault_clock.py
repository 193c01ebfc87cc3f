"""The system clock steps under the daemon: navd's time base is monotonic (navd.app.loopclock.TimeBase).

The frames' stamps are the wall clock's, as SocketCAN's kernel receive stamps are. A step of the
wall clock of any size or sign, with frames from before it still queued in the socket, must
leave every frame at its monotonic time, be recorded with its size, and change nothing of the
daemon's estimate; a daemon whose inputs decode but which can produce no state must stop
feeding the systemd watchdog.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import socket
import threading
import time
from pathlib import Path

import can
import pytest

from navd.app.loopclock import AHEAD_S, STEP_S, LoopClock, TimeBase

REPO = Path(__file__).resolve().parents[1]
YEAR = 365 * 86400.0


class Clocks:
    """A monotonic clock the test moves and a wall clock that is it plus an offset the test
    steps (as ``date -s`` does: the offset jumps, the rate stays)."""

    def __init__(self, m: float = 1000.0, offset: float = 1.78e9):
        self.m, self.offset = m, offset

    def mono(self) -> float:
        return self.m

    def wall(self) -> float:
        return self.m + self.offset


def loop(tb: TimeBase, clocks: Clocks, frames, handle_at):
    """The daemon's loop over ``frames`` [(true monotonic receive time, stamp)]: ``now()`` at
    the top, the frame handled at monotonic ``handle_at(k)`` and its stamp mapped. Returns the
    mapped times."""
    lc = LoopClock(tb.sample)
    out = []
    for k, (_, stamp) in enumerate(frames):
        lc.now()
        clocks.m = handle_at(k)
        t = tb.map(stamp)
        lc.frame(t)
        out.append(t)
    return out


def stepped_stream(clocks: Clocks, n: int, step_at: int, delta: float, lag: float, period: float = 0.005):
    """``n`` frames every ``period`` s, received at m0 + k * period and stamped with the wall
    clock then, which steps by ``delta`` just before frame ``step_at``; each is handled
    ``lag`` s after it was received (the loop behind the bus: frames from before the step are
    still queued when it happens). Returns (frames, handle_at, true times)."""
    m0, off0 = clocks.m, clocks.offset
    recv = [m0 + k * period for k in range(n)]
    stamps = [r + off0 + (delta if k >= step_at else 0.0) for k, r in enumerate(recv)]
    t_step = recv[step_at] - period / 2 if step_at < n else math.inf

    def handle_at(k):
        m = recv[k] + lag
        # the wall clock as the handling sees it: stepped once its time is past the step
        clocks.offset = off0 + (delta if m >= t_step else 0.0)
        return m

    return list(zip(recv, stamps)), handle_at, recv


@pytest.mark.parametrize("delta", [1.0, -1.0, 3600.0, -3600.0, YEAR, -YEAR, 1e5, -0.5, 0.5])
@pytest.mark.parametrize("lag", [0.0003, 0.12, 0.8])
def test_a_step_leaves_every_frame_at_its_monotonic_time(delta, lag):
    clocks = Clocks()
    tb = TimeBase(clocks.mono, clocks.wall)
    zero = tb.zero
    frames, handle_at, recv = stepped_stream(clocks, 4000, 2000, delta, lag)
    got = loop(tb, clocks, frames, handle_at)
    err = [abs(t - (r + zero)) for t, r in zip(got, recv)]
    # every frame, those queued from before the step and those after it, at its own time
    assert max(err) < 1e-6, (max(err), err.index(max(err)))
    assert tb.unmapped == 0
    assert len(tb.steps) == 1 and tb.steps[0][1] == pytest.approx(delta, abs=1e-6)
    # navd's clock itself never moved: still the monotonic one
    assert tb.now() == pytest.approx(clocks.m + zero)
    assert tb.wall_minus_navd() == pytest.approx(delta, abs=1e-6)


@pytest.mark.parametrize("delta", [0.02, -0.02, 0.2, -0.2])
def test_a_small_step_forward_costs_at_most_its_size_on_the_frames_around_it(delta):
    """Below AHEAD_S a forward step is seen at the loop's next read of the clocks, not at the
    first frame after it: the frames between are off by the step at most."""
    clocks = Clocks()
    tb = TimeBase(clocks.mono, clocks.wall)
    frames, handle_at, recv = stepped_stream(clocks, 2000, 1000, delta, 0.0003)
    got = loop(tb, clocks, frames, handle_at)
    err = [abs(t - (r + tb.zero)) for t, r in zip(got, recv)]
    assert max(err) <= abs(delta) + 1e-6
    assert sum(e > 1e-6 for e in err) <= AHEAD_S / 0.005 + 2  # only frames within a read's span
    assert all(e < 1e-6 for e in err[1200:])
    assert [round(d, 6) for _, d in tb.steps] == [delta]


def test_no_step_no_change_and_the_offset_is_read_beside_the_loops_reads():
    clocks = Clocks()
    tb = TimeBase(clocks.mono, clocks.wall)
    frames, handle_at, recv = stepped_stream(clocks, 3000, 3000, 0.0, 0.0003)
    got = loop(tb, clocks, frames, handle_at)
    # until the wall clock steps, navd's time is the stamps themselves, exactly
    assert got == [s for _, s in frames]
    assert tb.steps == [] and tb.unmapped == 0
    assert tb.reads <= 3000 / 16 + 3  # one pair per LoopClock read, none per frame


def test_stamps_of_no_clock_navd_knows_get_the_time_read():
    """An adapter stamping 0, or a clock of another epoch: the frames get the loop's time."""
    clocks = Clocks()
    tb = TimeBase(clocks.mono, clocks.wall)
    got = []
    for k in range(100):
        clocks.m = 1000.0 + 0.01 * k
        got.append(tb.map(0.0))
    assert got == pytest.approx([1000.0 + 0.01 * k + tb.zero for k in range(100)])
    assert tb.unmapped >= 99


def test_a_step_below_the_bound_is_no_step():
    clocks = Clocks()
    tb = TimeBase(clocks.mono, clocks.wall)
    clocks.offset += 0.5 * STEP_S
    clocks.m += 1.0
    tb.sample()
    assert tb.steps == []


# ---------------------------------------------------------------------------------- the daemon
@pytest.fixture(scope="module")
def frames():
    from navd.sim import simulate

    sim = simulate("paper", seed=0)
    # 5 s into the drive the car is moving; the inputs only, in time order
    return [m for m in sim.can_frames if m.arbitration_id in (0x120, 0x1A0) and m.timestamp >= sim.t0 + 5.0]


def _run_daemon(tmp: Path, frames, steps: dict[int, float], *, seconds: float = 3.0):
    """The daemon on a virtual bus with its own TimeBase whose wall clock is the system's plus
    an offset; the feeder stamps every frame with that wall clock (as the kernel would) and
    steps it by ``steps[k]`` before frame k. Dead reckoning from the inputs alone (no GNSS),
    with its MCAP log. Returns (daemon, log dir, [monotonic send time of each frame])."""
    from navd.config import load_config
    from navd.app.daemon import Daemon

    cfg = load_config(REPO / "config" / "examples" / "reference-car.yaml")
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, sources=()), state_dir=tmp,
                              log=dataclasses.replace(cfg.log, dir=tmp / "log"))
    channel = f"navd-test-clock-{os.getpid()}-{tmp.name}"
    offset = [0.0]

    def wall():
        return time.time() + offset[0]

    d = Daemon(cfg, bus_factory=lambda: can.Bus(interface="virtual", channel=channel), quiet=False,
               out=io.StringIO(), status_every=0.5, timebase=TimeBase(wall=wall), warm_up=False)
    feeder = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    th = threading.Thread(target=d.run, daemon=True)
    th.start()
    sent = []
    try:
        deadline = time.monotonic() + 20
        while d.bus is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert d.bus is not None
        chunk = [m for m in frames if m.timestamp < frames[0].timestamp + seconds]
        t0 = time.monotonic()
        for k, m in enumerate(chunk):
            dt = (m.timestamp - chunk[0].timestamp) - (time.monotonic() - t0)
            if dt > 0:
                time.sleep(dt)
            if k in steps:
                offset[0] += steps[k]
            sent.append(time.monotonic())
            feeder.send(can.Message(timestamp=wall(), arbitration_id=m.arbitration_id, data=m.data,
                                    is_extended_id=False))
        time.sleep(0.3)
    finally:
        d.request_stop("test")
        th.join(20)
        feeder.shutdown()
    assert not th.is_alive()
    return d, tmp / "log", sent


@pytest.mark.parametrize("delta", [-3600.0, 3600.0, 1e5])
def test_the_daemon_through_a_step_as_without_it(tmp_path, frames, delta):
    from navd.log import read_log

    def states(log_dir):
        return [m for p in sorted(log_dir.glob("*.mcap")) for _, _, m in read_log(p, topics=("/nav/state",))]

    ref_d, ref_log, ref_sent = _run_daemon(tmp_path / "plain", frames, {})
    n = len(ref_sent)
    d, log_dir, sent = _run_daemon(tmp_path / "stepped", frames, {n // 2: delta})
    ref, got = states(ref_log), states(log_dir)
    # the state rate: 50 Hz in both, and the states' times never jump (nor go back)
    assert len(got) >= 0.95 * len(ref) > 100
    dts = [b["t"] - a["t"] for a, b in zip(got, got[1:])]
    ref_dts = [b["t"] - a["t"] for a, b in zip(ref, ref[1:])]
    # a gap of 0.1 s more than the unstepped run's worst: the step (>= an hour) would show whole,
    # while a loaded host's scheduling (which delays both runs' feeders alike) does not fail it
    assert min(dts) > 0 and max(dts) < max(ref_dts) + 0.1, (min(dts), max(dts), max(ref_dts))
    # the same dead reckoning: the final estimates agree to what real-time jitter gives
    # (frames' stamps within a few ms of the plain run's, at about 20 m/s)
    moved = math.hypot(got[-1]["x"] - got[0]["x"], got[-1]["y"] - got[0]["y"])
    assert moved > 20.0
    assert math.hypot(got[-1]["x"] - ref[-1]["x"], got[-1]["y"] - ref[-1]["y"]) < 0.5
    assert max(s["std_x"] for s in got) < 2.0 * max(s["std_x"] for s in ref) + 0.1
    # the step: an event in the log, a line on the terminal, the status line
    events = [m for p in sorted(log_dir.glob("*.mcap")) for _, _, m in read_log(p, topics=("/nav/events",))
              if m.get("name") == "navd.clock"]
    assert len(events) == 1 and f"stepped by {delta:+.3f} s" in events[0]["message"], events
    assert d.counters["clock_steps"] == 1 and d.timebase.unmapped == 0
    text = d.out.getvalue()
    assert f"CLOCK system clock stepped by {delta:+.3f} s" in text
    assert f"clock: stepped 1x, wall {delta:+.3f} s from navd's" in d.status_line()
    assert "clock:" not in ref_d.status_line()
    # log file names in the order of their times: no file named after the stepped clock
    names = sorted(p.name for p in log_dir.glob("*.mcap"))
    assert len(names) == 1, names


def _notify_socket(tmp: Path) -> tuple[socket.socket, str]:
    path = str(tmp / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(0.05)
    return s, path


def _datagrams(s: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(s.recv(4096).decode())
        except (socket.timeout, BlockingIOError):
            return out


def test_no_watchdog_ping_while_the_inputs_decode_but_no_state_goes_out(tmp_path, frames):
    """Frames whose stamps stop moving (a clock that stands still, on a bus whose stamps
    navd takes as its clock): the inputs still decode, the estimator can output no state."""
    from navd.config import load_config
    from navd.app.daemon import Daemon
    from navd.app.upkeep import STALL_S
    from navd.app.notify import Notifier

    cfg = load_config(REPO / "config" / "examples" / "reference-car.yaml")
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, sources=()), state_dir=tmp_path)
    sock, path = _notify_socket(tmp_path)
    notifier = Notifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"})  # a ping every 0.2 s
    channel = f"navd-test-wd-{os.getpid()}"
    t_frozen = [None]

    def clock():  # the bus's clock: the stamps' (preserve_timestamps), frozen when the test says
        return time.time() if t_frozen[0] is None else t_frozen[0]

    d = Daemon(cfg, logging_enabled=False, bus_factory=lambda: can.Bus(interface="virtual", channel=channel),
               quiet=True, out=io.StringIO(), notifier=notifier, clock=clock, warm_up=False)
    feeder = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    th = threading.Thread(target=d.run, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 20
        while d.bus is None and time.monotonic() < deadline:
            time.sleep(0.01)
        t0 = time.monotonic()
        phases = {}
        for k, m in enumerate(frames[:1400]):  # 7 s
            if k == 400:  # 2 s of a normal drive, then the stamps stand still
                phases["normal"] = _datagrams(sock)
                t_frozen[0] = time.time()
            dt = 0.005 * k - (time.monotonic() - t0)
            if dt > 0:
                time.sleep(dt)
            feeder.send(can.Message(timestamp=clock(), arbitration_id=m.arbitration_id, data=m.data,
                                    is_extended_id=False))
            if k == 400 + int((STALL_S + 1.0) / 0.005):
                _datagrams(sock)  # the pings up to the stall's detection
                line = d.status_line()
        phases["stalled"] = _datagrams(sock)
    finally:
        d.request_stop("test")
        th.join(20)
        feeder.shutdown()
        sock.close()
    assert not th.is_alive()
    assert phases["normal"].count("WATCHDOG=1") >= 5, phases["normal"]
    # the last ~2.5 s: inputs decoding, no state, no ping, and the status says why
    assert "WATCHDOG=1" not in phases["stalled"], phases["stalled"]
    assert d.counters["watchdog_withheld"] >= 5
    assert "STALLED" in line and "STALLED" in [s for s in phases["stalled"] if s.startswith("STATUS=")][-1]


def test_log_file_names_keep_the_order_they_were_written_in_on_a_clock_behind(tmp_path):
    """A log directory holding a file named for tomorrow (the last run's clock was ahead, or a
    stepped one named it): the next files sort after it, and after each other, while their own
    times stay what the clock said."""
    from navd.log import NavLog, read_log

    d = tmp_path / "log"
    d.mkdir()
    (d / "navd-20261223T080000Z-0007.mcap").write_bytes(b"")  # tomorrow's, from a run before
    t0 = 1797897600.0  # 2026-12-22T00:00:00Z
    log = NavLog(d, max_file_s=5.0)
    for k in range(30):  # 30 s of status at 1 Hz, in files of 5 s; the clock steps back at 12 s
        t = t0 + k - (3600.0 if k >= 12 else 0.0)
        log.status(t, {"t": t, "k": k})
    log.close()
    names = [p.name for p in log.files]
    assert len(names) >= 4
    assert names == sorted(names) and names[0] > "navd-20261223T080000Z-0007.mcap", names
    # what the files hold is the clock's time, not the name's
    first = next(m for _, _, m in read_log(log.files[0], topics=("/nav/status",)))
    assert first["t"] == t0


def test_stamps_that_jump_1e5_s_for_half_a_second_while_the_clock_does_not_step():
    """The frames' stamps, not the clock, jump (an adapter, a driver): those frames get the
    time read, no step is recorded, and the frames after are their stamps again."""
    clocks = Clocks()
    tb = TimeBase(clocks.mono, clocks.wall)
    recv = [1000.0 + 0.005 * k for k in range(1000)]
    spiked = range(400, 500)  # 0.5 s
    frames = [(r, r + clocks.offset + (1e5 if k in spiked else 0.0)) for k, r in enumerate(recv)]
    got = loop(tb, clocks, frames, lambda k: recv[k] + 0.0003)
    err = [abs(t - (r + tb.zero)) for t, r in zip(got, recv)]
    assert max(err) < 0.001  # the spiked ones: the handling's time, 0.3 ms after the receive
    assert all(e < 1e-6 for k, e in enumerate(err) if k not in spiked)
    assert tb.steps == [] and tb.unmapped == len(spiked)
