"""The daemon loop's clock (navd.app.loopclock): few real reads while frames flow, and against a
true monotonic clock never off by more than a frame's wait, never going back, whatever the
frames' stamps do."""

from __future__ import annotations

import math

import pytest

from navd.app.loopclock import MAX_SPAN_S, READ_EVERY, LoopClock


class FakeClock:
    """A monotonic clock the test moves; counts its reads."""

    def __init__(self, t: float = 1000.0):
        self.t = t
        self.reads = 0

    def __call__(self) -> float:
        self.reads += 1
        return self.t


WALL = 1.78e9  # the frames' clock (UTC seconds) at the fake monotonic clock's 1000 s


def drive(clock: LoopClock, mono: FakeClock, n: int, true_at, stamp_at):
    """The daemon's loop for ``n`` iterations: ``now()`` at the top, then frame k is in, the
    true time ``true_at(k)`` (its arrival plus its wait in the socket and its handling) and its
    stamp ``stamp_at(k)``. Returns the (now, true monotonic time) pairs."""
    got = []
    for k in range(n):
        got.append((clock.now(), mono.t))
        mono.t = true_at(k)
        clock.frame(stamp_at(k))
    return got


def never_back(got) -> bool:
    return all(b[0] >= a[0] for a, b in zip(got, got[1:]))


def test_while_frames_flow_few_reads_and_the_time_within_a_frames_wait():
    mono = FakeClock()
    clock = LoopClock(mono)
    n = 2000  # 10 s of two 100 Hz inputs
    waits = [0.0002 + 0.0003 * ((k * 7919) % 11) / 10 for k in range(n)]  # 0.2-0.5 ms, spread
    got = drive(clock, mono, n, lambda k: 1000.0 + 0.005 * k + waits[k], lambda k: WALL + 0.005 * k)
    errors = [abs(now - true) for now, true in got]
    assert max(errors) <= 0.0005  # the spread of the waits, at most
    assert never_back(got)
    # one read per READ_EVERY estimates (and the first), not one per iteration
    assert mono.reads == clock.reads <= n / (READ_EVERY + 1) + 2
    assert clock.reads >= n / (READ_EVERY + 1) - 1


def test_an_iteration_without_a_frame_reads_the_clock():
    mono = FakeClock()
    clock = LoopClock(mono)
    drive(clock, mono, 5, lambda k: 1000.0 + 0.005 * k + 0.0003, lambda k: WALL + 0.005 * k)
    before = clock.reads
    mono.t += 0.04  # a receive that timed out
    assert clock.read() == mono.t and clock.reads == before + 1
    # no frame since: the next now() cannot estimate, and reads
    mono.t += 0.001
    assert clock.now() == mono.t and clock.reads == before + 2


@pytest.mark.parametrize("step_s", [-30.0, -0.002, +30.0])
def test_a_stepped_wall_clock_costs_a_read_not_a_wrong_time(step_s):
    """The frames' stamps jump (an NTP or GNSS step of the system clock): the first estimate
    after the jump is implausible (before the last time given, or past MAX_SPAN_S after the
    last read), so the clock is read; the loop's time stays true and never goes back."""
    mono = FakeClock()
    clock = LoopClock(mono)
    got = drive(clock, mono, 400, lambda k: 1000.0 + 0.005 * k + 0.0003,  # the true time does not jump
                lambda k: WALL + 0.005 * k + (step_s if k >= 200 else 0.0))
    errors = [abs(now - true) for now, true in got]
    if step_s < 0 and step_s > -MAX_SPAN_S:
        # a small step back: estimates that would go back are refused; one behind by less than
        # the step may pass until the next read recalibrates
        assert max(errors) <= abs(step_s) + 0.0005
    else:
        assert max(errors) <= 0.0005
    assert never_back(got)


def test_stamps_of_another_epoch_serve_as_well_and_stamps_that_do_not_move_cost_reads():
    """A CAN adapter that stamps with its own clock (seconds since it powered up) gives the
    same estimates (the offset is measured at each read); an interface that stamps every frame
    0 gives none: every iteration reads, and the time is the true time."""
    for stamp_of, exact in ((lambda k: 5.0 + 0.005 * k, False), (lambda k: 0.0, True)):
        mono = FakeClock()
        clock = LoopClock(mono)
        got = drive(clock, mono, 200, lambda k: 1000.0 + 0.005 * k + 0.0003, stamp_of)
        if exact:
            assert all(now == true for now, true in got) and clock.reads == 200
        else:
            assert max(abs(now - true) for now, true in got) <= 1e-9 and clock.reads <= 200 / READ_EVERY + 2


def test_a_loop_behind_the_bus_is_late_by_what_it_falls_behind_over_read_every_frames():
    """Each frame takes the loop 10 ms while they come every 5 ms: the loop runs on the stamps
    of the frames it handles, behind the true time by at most what it lost since the last read
    (READ_EVERY frames), and catches up at each read."""
    mono = FakeClock()
    clock = LoopClock(mono)
    got = drive(clock, mono, 500, lambda k: 1000.0 + 0.010 * k + 0.0003, lambda k: WALL + 0.005 * k)
    lag = [true - now for now, true in got]
    assert min(lag) >= 0.0  # the estimate is behind, never ahead
    assert max(lag) <= (READ_EVERY + 1) * 0.005 + 0.001
    assert never_back(got)


def test_an_estimate_never_runs_past_max_span_after_a_read():
    """Frames 1 ms apart and their stamps far ahead of the loop's reads (a burst of frames
    queued for the loop): no estimate is more than MAX_SPAN_S past the last read."""
    mono = FakeClock()
    clock = LoopClock(mono, read_every=10_000)
    reads_at = []
    for k in range(3000):
        r = clock.reads
        now = clock.now()
        if clock.reads != r:
            reads_at.append(now)
        assert now - reads_at[-1] <= MAX_SPAN_S + 1e-9
        mono.t = 1000.0 + 0.001 * k + 0.0003
        clock.frame(WALL + 0.001 * k)
    assert len(reads_at) >= 3000 * 0.001 / MAX_SPAN_S - 1  # a read every MAX_SPAN_S of stamps
    assert not math.isnan(now)


def test_stamps_on_a_fast_clock_run_ahead_by_at_most_max_span_and_read_every_0_reads_always():
    """Stamps that run 20 times faster than the loop's clock (the demo's scaled clock): an
    estimate is never more than MAX_SPAN_S ahead of the true time. With ``read_every=0`` (what
    the daemon asks for then) every call reads."""
    for read_every in (READ_EVERY, 0):
        mono = FakeClock()
        clock = LoopClock(mono, read_every=read_every)
        got = drive(clock, mono, 2000, lambda k: 1000.0 + 0.00025 * k + 0.0001, lambda k: WALL + 0.005 * k)
        ahead = [now - true for now, true in got]
        assert max(ahead) <= MAX_SPAN_S + 1e-9
        assert never_back(got)
        if read_every == 0:
            assert clock.reads == 2000 and max(ahead) == 0.0
