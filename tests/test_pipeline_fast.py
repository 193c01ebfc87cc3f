"""The pipeline's fast paths give exactly what the full path gives.

* ``Pipeline.on_frame`` skips the output checks before ``OutputSchedule.next_due`` and the alert
  change check between evaluations: against a pipeline that runs every check on every frame
  (the behaviour before the fast path), every output frame's bytes and time, every state and
  alert change are the same, on the simulator's paper drive (a SKID, GNSS outage).
* ``read_can_rows`` + ``Pipeline.on_data`` (no ``can.Message`` per frame) against
  ``read_can_log`` + ``on_frame``: the same rows as python-can's reader, a byte-identical MCAP
  log, and None (python-can's reader) for FD, remote and error frames.
"""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from navd.replay import inputs as replay_inputs
from navd.replay import run as R
from navd.config import load_config
from navd.app.pipeline import NO_OUTPUTS, Pipeline

REPO = Path(__file__).resolve().parents[1]
REF_CAR = REPO / "config" / "examples" / "reference-car.yaml"


class FullPathPipeline(Pipeline):
    """Every frame through the decoder and every output check, as before the fast path."""

    def on_frame(self, msg):
        self.frames_in += 1
        inp = self.decoder.feed(msg)
        records = []
        if inp is not None:
            if hasattr(inp, "lat"):
                records = self._fix(inp, None)
            else:
                self.estimator.process(inp)
        self._alerts_dirty = True  # the snapshot comparison on every call
        return self._outputs(msg.timestamp, records)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from navd.sim import simulate, write

    d = tmp_path_factory.mktemp("fast")
    sim = simulate("paper", seed=0)
    paths = write(sim, d)
    cfg = load_config(REF_CAR)
    frames = replay_inputs.read_can_log(paths["can"])
    fixes = replay_inputs.read_nmea(paths["nmea"], cfg)
    return cfg, paths, frames, fixes


def _run(pipe, frames, fixes):
    out = []
    for is_frame, ev in replay_inputs.merge(frames, fixes):
        o = pipe.on_frame(ev) if is_frame else pipe.on_fix(ev[1], ev[2], ev[0])
        out.append(([(m.timestamp, m.arbitration_id, bytes(m.data)) for m in o.frames],
                    None if o.state is None else sorted(o.state.items()), list(o.alert_changes)))
    return out


def _same(a, b):
    """Exact equality, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_fast_path_outputs_are_the_full_paths(drive):
    cfg, _, frames, fixes = drive
    fast, full = Pipeline(cfg), FullPathPipeline(cfg)
    a, b = _run(fast, frames, fixes), _run(full, frames, fixes)
    assert len(a) == len(b) == len(frames) + len(fixes)
    n_frames = sum(len(x[0]) for x in a)
    n_states = sum(x[1] is not None for x in a)
    n_changes = sum(len(x[2]) for x in a)
    assert n_states > 1000 and n_frames > 7 * n_states and n_changes >= 2  # the SKID raised and cleared
    assert all(_same(x, y) for x, y in zip(a, b))
    assert fast.decoder.ignored == full.decoder.ignored and fast.decoder.counts == full.decoder.counts
    assert fast.t_last == full.t_last and fast.t_start == full.t_start
    s_fast, s_full = fast.status(fast.t_last), full.status(full.t_last)
    assert s_fast == s_full
    # the shared empty result is what most frames get, and it stays empty
    assert NO_OUTPUTS.frames == [] and NO_OUTPUTS.state is None and NO_OUTPUTS.alert_changes == []


def test_candump_rows_are_python_cans_frames(drive, tmp_path):
    _, paths, _, _ = drive
    rows = replay_inputs.read_can_rows(paths["can"])
    theirs = list(can.LogReader(paths["can"]))
    assert rows is not None and len(rows) == len(theirs)
    assert rows == [(m.timestamp, m.arbitration_id, m.is_extended_id, m.dlc, m.data.hex(), m.channel, False, False)
                    for m in theirs]
    mixed = tmp_path / "mixed.log"
    mixed.write_text("(1.000000) can0 1A2#DEADbeef\n\n(1.500000) 3 12345678#\n")
    assert replay_inputs.read_can_rows(mixed) == [(1.0, 0x1A2, False, 4, "deadbeef", "can0", False, False),
                                     (1.5, 0x12345678, True, 0, "", 3, False, False)]
    for line in ("(1.0) vcan0 123#R", "(1.0) vcan0 123##10102", "(1.0) vcan0 20000080#0000000000000000",
                 "(1.0) vcan0 123#0", "(1.0) vcan0 123#0102 R", "1.0 vcan0 123#01"):
        odd = tmp_path / "odd.log"
        odd.write_text("(0.5) vcan0 100#00\n" + line + "\n")
        assert replay_inputs.read_can_rows(odd) is None, line


def test_rows_replay_is_the_message_replay_byte_for_byte(drive, tmp_path):
    cfg, paths, frames, fixes = drive
    rows = replay_inputs.read_can_rows(paths["can"])
    a, b = tmp_path / "msgs.mcap", tmp_path / "rows.mcap"
    ra = R.run_events(cfg, frames, fixes, a)
    rb = R.run_events(cfg, rows, fixes, b)
    assert a.read_bytes() == b.read_bytes()
    assert (ra.frames, ra.states, ra.alerts_raised, ra.t_first, ra.t_last, ra.distance_m) == \
        (rb.frames, rb.states, rb.alerts_raised, rb.t_first, rb.t_last, rb.distance_m)


def test_run_events_order_is_merges_even_for_ties_and_unsorted_frames(drive, monkeypatch):
    """run_events inlines merge(): the real Pipeline, recording the order of its calls, sees
    merge()'s order, with a fix tied to a frame's time and frames out of order."""
    cfg, paths, _, fixes = drive
    rows = replay_inputs.read_can_rows(paths["can"])[:20000]
    rows[100], rows[101] = rows[101], rows[100]  # out of order, as a multi-bus capture can be
    rows[5000], rows[5100] = rows[5100], rows[5000]
    fixes = [f for f in fixes if f[0] < rows[-1][0]]
    tied = [(rows[3000][0], fixes[10][1], fixes[10][2]), (rows[5100][0], fixes[12][1], fixes[12][2])]
    fixes = sorted(fixes[:10] + tied + fixes[11:], key=lambda e: e[0])
    seen: list = []

    class Recording(Pipeline):
        def on_data(self, t, can_id, *rest):
            seen.append(("frame", t, can_id))
            return super().on_data(t, can_id, *rest)

        def on_fix(self, fix, raw=None, t_now=None):
            seen.append(("fix", t_now, None))
            return super().on_fix(fix, raw, t_now)

    monkeypatch.setattr(R, "Pipeline", Recording)
    R.run_events(cfg, rows, fixes, None)
    want = [("frame", ev[0], ev[1]) if is_frame else ("fix", ev[0], None) for is_frame, ev in replay_inputs.merge(rows, fixes)]
    assert len(want) == len(rows) + len(fixes) and seen == want


def test_bulk_rows_path_is_the_message_path_with_ties_and_progress(drive, tmp_path):
    """Time-ordered rows take the bulk path (runs of ignored frames to ``Pipeline.skip``): with fixes
    tied to frame times, to a wanted frame's and an ignored one's, the log is byte for byte the
    message path's (one call per frame), and so is every state; progress reaches the total."""
    cfg, paths, frames, fixes = drive
    rows = replay_inputs.read_can_rows(paths["can"])
    msgs = frames
    wanted = Pipeline(cfg).decoder.wanted_ids
    iw = next(k for k in range(4000, len(rows)) if rows[k][1] in wanted)
    ii = next(k for k in range(6000, len(rows)) if rows[k][1] not in wanted)
    fixes = [f for f in fixes if f[0] < rows[-1][0]]
    tied = [(rows[iw][0], fixes[10][1], fixes[10][2]), (rows[ii][0], fixes[12][1], fixes[12][2])]
    fixes = sorted(fixes[:10] + tied + fixes[11:], key=lambda e: e[0])
    a, b = tmp_path / "msgs.mcap", tmp_path / "rows.mcap"
    sa: list = []
    sb: list = []
    seen: list = []
    R.run_events(cfg, msgs, fixes, a, on_state=lambda st: sa.append(sorted(st.items())))
    rb = R.run_events(cfg, rows, fixes, b, on_state=lambda st: sb.append(sorted(st.items())),
                      progress=lambda d, n: seen.append((d, n)))
    assert a.read_bytes() == b.read_bytes()
    assert len(sa) > 300 and _same(sa, sb)
    total = len(rows) + len(fixes)
    assert rb.frames == len(rows) > 10000 and seen[-1] == (total, total)
    assert len(seen) > 3 and all(x[0] <= y[0] for x, y in zip(seen, seen[1:]))


@pytest.mark.parametrize("kind", ["messages", "rows"])
def test_deferred_log_is_the_immediate_log_byte_for_byte(drive, tmp_path, kind):
    """The daemon sends a step's frames before it logs (``Daemon._emit``): the records of a step
    that sent frames wait in its log's queue, written after the next step that sends nothing
    (its own records queued behind them): during a step that sends frames nothing reaches the
    log; in the end the log is the immediate log (each step's records written at once) byte
    for byte. For python-can's messages and for the bulk reader's rows made messages."""
    from navd.app.daemon import MAX_DEFERRED_LOG, Daemon
    from navd.log import NavLog

    cfg, paths, msgs, fixes = drive
    if kind == "rows":  # the daemon takes can.Message objects
        msgs = [can.Message(timestamp=r[0], arbitration_id=r[1], is_extended_id=r[2], dlc=r[3],
                            data=bytes.fromhex(r[4]), channel=r[5]) for r in replay_inputs.read_can_rows(paths["can"])]
    events = list(replay_inputs.merge(msgs, fixes))
    a, b = tmp_path / "immediate.mcap", tmp_path / "deferred.mcap"
    pipe = Pipeline(cfg, defer_controls=True)
    with NavLog(a) as log:
        for is_frame, ev in events:
            if is_frame:
                log.write([("can_rx", (ev,)), *pipe.on_frame(ev).records])
            else:
                log.write(pipe.on_fix(ev[1], ev[2], ev[0]).records)
    checked = {"states": 0, "waited_over_a_frame": 0, "most_waiting": 0}
    d = Daemon(cfg, logging_enabled=False, warm_up=False, quiet=True)
    d.pipeline = pipe = Pipeline(cfg, defer_controls=True)
    d.navlog = log = NavLog(b)
    d._send = lambda frames: None
    for is_frame, ev in events:
        waiting, written = len(d.log_waiting), log.messages
        out = pipe.on_frame(ev) if is_frame else pipe.on_fix(ev[1], ev[2], ev[0])
        queued = waiting + is_frame + len(out.records)
        d._emit(out, ev if is_frame else None)
        if out.frames:  # the frames go out, the records wait
            checked["most_waiting"] = max(checked["most_waiting"], queued)
            if queued <= MAX_DEFERRED_LOG:
                assert log.messages == written and len(d.log_waiting) == queued
                checked["states"] += out.state is not None
                checked["waited_over_a_frame"] += is_frame and waiting > 0
        else:
            assert not d.log_waiting
    d._write_log()  # the daemon's shutdown writes what still waits, then closes
    log.close()
    assert checked["states"] > 1000
    assert 0 < checked["most_waiting"] <= MAX_DEFERRED_LOG + 8
    if kind == "messages":  # two output steps in a row: the first's records waited over the second
        assert checked["waited_over_a_frame"] > 0
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize("kind", ["messages", "rows"])
def test_replay_with_controls_deferred_is_the_eager_log_byte_for_byte(drive, tmp_path, monkeypatch, kind):
    """The replay's pipeline defers the controls between output steps (``defer_controls``):
    its log (states, alerts, frames, diagnostics) is that of a pipeline applying every
    control on arrival, byte for byte, over the paper drive (its SKID and GNSS outage)."""
    cfg, paths, msgs, fixes = drive
    rows = msgs if kind == "messages" else replay_inputs.read_can_rows(paths["can"])
    seen = {"deferred": 0}

    class Eager(Pipeline):
        def __init__(self, *a, **kw):
            assert kw.pop("defer_controls") is True  # what the replay asks for
            super().__init__(*a, defer_controls=False, **kw)

    class Watched(Pipeline):
        def _outputs(self, now, records=None):
            seen["deferred"] = max(seen["deferred"], self.estimator._deferred)
            return super()._outputs(now, records)

    a, b = tmp_path / "deferred.mcap", tmp_path / "eager.mcap"
    monkeypatch.setattr(R, "Pipeline", Watched)
    ra = R.run_events(cfg, rows, fixes, a)
    monkeypatch.setattr(R, "Pipeline", Eager)
    rb = R.run_events(cfg, rows, fixes, b)
    assert seen["deferred"] >= 2 and ra.states == rb.states > 1000
    assert a.read_bytes() == b.read_bytes()
