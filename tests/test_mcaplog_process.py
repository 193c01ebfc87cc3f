"""The log written by a process of its own (``navd.log.LogProcess``): the file is the
in-process ``NavLog``'s, byte for byte, for the same calls; its errors reach the parent as
``LogError`` naming the file; a parent that goes away leaves a finished file behind.

Real parts: a real fork, a real pipe, the real ``NavLog`` in the child; the files are read
back by the mcap library's reader, which is not our writer."""

from __future__ import annotations

import os
import random
import signal
import threading
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from navd.io.candump import CanRows
from navd.config import load_config
from navd.errors import LogError
from navd.log import LogProcess, NavLog
import navd.replay.run as run_module
from navd.app.pipeline import Pipeline
from navd.replay.inputs import read_can_log, read_can_rows, read_nmea
from navd.replay.run import run_events

from test_mcaplog import T0, _rows_drive, frame, received_rows, state_at

REPO = Path(__file__).resolve().parents[1]
RAV4 = REPO.parent / "shared" / "data" / "comma2k19-rav4"


class _Encoding(Pipeline):
    """A pipeline that makes its frames itself (``can_tx`` records), as the daemon's does."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **{**kw, "encode": True})


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.parametrize("source", ["list", "columns"])
def test_the_same_calls_make_the_same_file(tmp_path, source):
    """``_rows_drive`` (received rows by index and one by one, states with numpy values, sent
    frames, status reading the flags, flushes, diagnostics, frames from elsewhere) through a
    LogProcess is the in-process file, byte for byte, and so are the flags read on the way,
    each a round trip to the child. With the rows inherited and with the rows sent."""
    rows = received_rows(3000, source)
    times = [r[0] for r in rows]
    kw = dict(can_batch_s=0.05, can_batch_max=64, chunk_bytes=64 * 1024)
    with NavLog(tmp_path / "in.mcap", **kw) as log:
        want = _rows_drive(log, rows, True, random.Random(5), times=times)
    for inherit in (rows, None):
        out = tmp_path / f"proc-{inherit is None}.mcap"
        lp = LogProcess.start(NavLog(out, **kw), inherit=inherit)
        assert lp is not None
        got = _rows_drive(lp, rows, True, random.Random(5), times=times)
        lp.close()
        assert got == want
        assert out.read_bytes() == (tmp_path / "in.mcap").read_bytes()
        assert lp.summary["messages"] == log.messages and lp.summary["cpu_s"] > 0
        assert len(_messages(out)) == log.messages


def test_messages_received_as_can_message_and_fixes(tmp_path):
    """``can_rx`` records of ``can.Message`` objects (the daemon's way), in both CAN encodings,
    states, fixes, alerts and events: the in-process file."""
    from navd.estimator.inputs import GnssFix

    def drive(log):
        for i in range(1500):
            t = T0 + i * 1e-3
            log.write([("can_rx", (frame(t, i, "can0" if i % 3 else "can1"),))])
            if i % 20 == 0:
                log.write([("state", (state_at(t, i) if i % 200 else {**state_at(t, i), "extra": [1, 2]},))])
            if i % 100 == 0:
                log.write([("gnss_fix", (GnssFix(t=t - 0.1, lat=37.4, lon=-122.2, alt=12.5, std_east=1.5,
                                                 std_north=2.0, speed=15.0, course=0.12, mode=3, source="nmea"),
                                         "$GPGGA,...")),
                           ("can_tx", ([can.Message(timestamp=t, arbitration_id=0x3A0, data=bytes([i % 256, 1]))],))])
            if i == 700:
                log.write([("alert", (t, "SKID", True, 2, "a lock-up")), ("event", (t, "warning", "a reset", "navd.core"))])
        log.close()

    for enc in ("batch", "frame"):
        a, b = tmp_path / f"a-{enc}.mcap", tmp_path / f"b-{enc}.mcap"
        drive(NavLog(a, can_encoding=enc))
        lp = LogProcess.start(NavLog(b, can_encoding=enc))
        drive(lp)
        assert b.read_bytes() == a.read_bytes(), enc


@pytest.mark.shared_data
def test_the_rav4_replay_with_its_log_in_a_process_is_the_inline_replay(tmp_path):
    """The real drive (135,468 frames, 579 fixes), through ``run_events`` with the log in a
    process and in this one: the same file, byte for byte, from the bulk reader's rows (the
    child inherits them) and from python-can's messages (sent through the pipe)."""
    cfg = load_config(REPO / "config" / "examples" / "toyota-rav4.yaml")
    fixes = read_nmea(RAV4 / "gnss_ublox.nmea", cfg)
    rows = read_can_rows(RAV4 / "can.log")
    assert isinstance(rows, CanRows)
    a, b = tmp_path / "inline.mcap", tmp_path / "process.mcap"
    ra = run_events(cfg, rows, fixes, a, log_process=False)
    rb = run_events(cfg, rows, fixes, b)
    assert ra.log_cpu_s == 0 and rb.log_cpu_s > 0  # the second did run a log process
    assert a.read_bytes() == b.read_bytes()
    msgs = read_can_log(RAV4 / "can.log")[:20000]
    c, d = tmp_path / "msg-inline.mcap", tmp_path / "msg-process.mcap"
    run_events(cfg, msgs, fixes[:80], c, log_process=False)
    assert run_events(cfg, msgs, fixes[:80], d).log_cpu_s > 0
    assert c.read_bytes() == d.read_bytes()


def test_an_error_in_the_child_is_a_log_error_naming_the_file_which_is_finished(tmp_path):
    """A call the child's NavLog refuses (a state without its time): the parent raises
    LogError naming the file and the child's error; what came before is in a whole file."""
    out = tmp_path / "err.mcap"
    lp = LogProcess.start(NavLog(out))
    for i in range(50):
        lp.write([("state", (state_at(T0 + 0.02 * i, i),))])
    with pytest.raises(KeyError):
        NavLog(tmp_path / "inline.mcap").state({"x": 1.0})  # as the in-process log
    lp.write([("state", ({"x": 1.0},))])
    with pytest.raises(LogError, match=rf"{out}: the log process failed: KeyError"):
        lp.close()
    assert [t for t, _, _ in _messages(out)].count("/nav/state") == 50


def test_a_killed_child_is_a_log_error(tmp_path):
    out = tmp_path / "killed.mcap"
    lp = LogProcess.start(NavLog(out))
    lp.write([("state", (state_at(T0, 0),))])
    os.kill(lp._proc.pid, signal.SIGKILL)
    lp._proc.join(5)
    with pytest.raises(LogError, match=rf"{out}: the log process died \(exit code -9\)"):
        for i in range(2000):  # a batch is sent, or close() waits for the word
            lp.write([("state", (state_at(T0 + 0.02 * i, i),))])
        lp.close()


def test_a_parent_gone_leaves_a_finished_file_and_sigint_is_the_parents(tmp_path):
    """The child ignores SIGINT (the parent closes the log in order); when the pipe ends
    without a close (the parent died), it finishes the file with the batches that came."""
    out = tmp_path / "orphan.mcap"
    lp = LogProcess.start(NavLog(out))
    os.kill(lp._proc.pid, signal.SIGINT)
    for i in range(600):
        lp.write([("state", (state_at(T0 + 0.02 * i, i),))])
    sent = 600 - len(lp._calls)
    assert sent > 0
    lp._conn.close()  # as a dead parent's end of the pipe
    lp._proc.join(10)
    assert lp._proc.exitcode == 0
    assert [t for t, _, _ in _messages(out)].count("/nav/state") == sent


def test_no_process_with_another_thread_running_or_a_log_that_wrote(tmp_path):
    stop = threading.Event()
    th = threading.Thread(target=stop.wait)
    th.start()
    try:
        assert LogProcess.start(NavLog(tmp_path / "t.mcap")) is None
    finally:
        stop.set()
        th.join()
    log = NavLog(tmp_path / "w.mcap")
    log.state(state_at(T0, 0))
    with pytest.raises(LogError, match="has written nothing"):
        LogProcess.start(log)
    log.close()


def test_the_frames_made_in_the_child_are_the_frames_made_here(tmp_path, monkeypatch):
    """run_events' pipeline leaves its frames to the log (``can_tx_of`` records) and hands it its
    encoder: the state, alert and status frames are then made in the child, from the state and
    status it was sent. Over the simulator's paper drive (its SKID lock-up raises and clears alerts, its
    GNSS outage changes the status), from python-can's messages and from the bulk reader's
    rows: the file of the pipeline that makes the frames itself, byte for byte, and every
    /can/tx frame's counter and CRC checks."""
    from navd.io.can.encoder import NavdDecoder
    from navd.log import read_log
    from navd.sim import simulate, write

    paths = write(simulate("paper", seed=0), tmp_path / "sim")
    cfg = load_config(REPO / "config" / "examples" / "reference-car.yaml")
    fixes = read_nmea(paths["nmea"], cfg)
    for name, frames in (("messages", read_can_log(paths["can"])), ("rows", read_can_rows(paths["can"]))):
        a, b = tmp_path / f"{name}-here.mcap", tmp_path / f"{name}-child.mcap"
        with monkeypatch.context() as m:
            m.setattr(run_module, "Pipeline", _Encoding)  # the frames made by the pipeline
            run_events(cfg, frames, fixes, a, log_process=False)
        res = run_events(cfg, frames, fixes, b)
        assert res.log_cpu_s > 0, name
        assert b.read_bytes() == a.read_bytes(), name
    alerts = [m for _, _, m in read_log(b, topics=["/nav/alerts"])]
    assert any(m["name"] == "SKID" and m["active"] for m in alerts)
    dec = NavdDecoder(cfg.output)  # raises ChecksumError on a bad CRC
    names = []
    for m in (m for _, _, m in read_log(b, topics=["/can/tx"])):
        for t, i, ext, data in zip(m["t"], m["id"], m["extended"], m["data"]):
            got = dec.decode(can.Message(timestamp=t, arbitration_id=i, is_extended_id=ext, data=bytes.fromhex(data)))
            assert got is not None and got.counter_ok, (hex(i), t)
            names.append(got.name)
    assert len(names) > 7 * 1000 and dec.counter_errors == 0
    assert {"NAVD_ALERTS", "NAVD_STATUS"} <= set(names)
