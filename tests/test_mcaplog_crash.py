"""Crash safety: a real kill -9 of a process writing a log, then the Python reader and the Node
@mcap/core reader read every message of the fsync'ed chunks, and repair() makes a finalised file
that both read with its summary and the same counts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from harness.mcapjs import node_read

from navd.log import attachments, find_unfinished, is_finalised, iter_can_frames, read_log, repair, summarize
from navd.log.reader import RecordScan

REPO = Path(__file__).resolve().parent.parent

CHILD = r"""
import sys, can
from navd.log import NavLog
log = NavLog(sys.argv[1], chunk_s=0.05, config_files={"navd.yaml": b"car: rav4\n", "car.dbc": b"VERSION \"\"\n"})
t0 = 1533199488.0
last = -1
i = 0
while True:
    t = t0 + i * 1e-3
    log.can_rx(can.Message(timestamp=t, arbitration_id=0x25, data=i.to_bytes(4, "little"), channel="can0"))
    if i % 10 == 0:
        log.state({"t": t, "i": i})
    if log.flushed_messages != last:
        last = log.flushed_messages
        print(last, flush=True)
    i += 1
"""




def kill_mid_drive(path: Path, after_messages: int) -> list[int]:
    """Run CHILD writing ``path``; SIGKILL it once it reports ``after_messages`` on disk.
    Returns the flushed counts it reported."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    reported: list[int] = []
    deadline = time.monotonic() + 30
    try:
        for line in proc.stdout:  # type: ignore[union-attr]
            reported.append(int(line))
            if reported[-1] >= after_messages or time.monotonic() > deadline:
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
        proc.stdout.close()  # type: ignore[union-attr]
    assert proc.returncode == -signal.SIGKILL
    assert reported and reported[-1] >= after_messages, "the child did not get far enough"
    return reported


def test_kill_9_then_read_and_repair(tmp_path):
    path = tmp_path / "killed.mcap"
    reported = kill_mid_drive(path, after_messages=400)
    assert not is_finalised(path) and find_unfinished(tmp_path) == [path]

    # Python: the messages of every fsync'ed chunk, in order, nothing torn
    scan = RecordScan()
    msgs = list(read_log(path, scan=scan))
    assert not scan.complete and scan.error
    n = len(msgs)
    assert n >= reported[-1]
    frames = list(iter_can_frames(path))
    ids = [int.from_bytes(bytes.fromhex(f["data"]), "little") for f in frames]
    assert ids == list(range(len(ids)))  # a prefix of what was written: contiguous from 0
    states = [m["i"] for topic, _, m in msgs if topic == "/nav/state"]
    assert states == list(range(0, 10 * len(states), 10))
    assert attachments(path) == {"navd.yaml": b"car: rav4\n", "car.dbc": b'VERSION ""\n'}

    # Node @mcap/core, stream reader: the same messages; indexed reader refuses the torn file
    js = node_read(path)
    assert js["stream"]["complete"] is False
    assert js["stream"]["messages"] == n
    assert js["stream"]["can_frames"]["/can/rx"] == len(frames)
    assert js["indexed"] is None and js["indexed_error"]

    # repair in place: finalised, same messages, readable by both with the summary
    rep = repair(path)
    assert rep.action == "repaired" and rep.messages == n and rep.attachments == 2
    assert is_finalised(path) and find_unfinished(tmp_path) == []
    assert not list(tmp_path.glob("*.repair"))
    s = summarize(path)
    assert s.complete and sum(s.counts.values()) == n
    assert [m for _, _, m in read_log(path)] == [m for _, _, m in msgs]
    js2 = node_read(path)
    assert js2["stream"]["complete"] is True and js2["stream"]["messages"] == n
    assert js2["indexed"]["messages"] == n and js2["indexed"]["statistics_message_count"] == str(n)
    assert js2["indexed"]["can_frames"]["/can/rx"] == len(frames)
    assert {a["name"] for a in js2["indexed"]["attachments"]} == {"navd.yaml", "car.dbc"}
    assert repair(path).action == "none"


def test_any_cut_reads_a_prefix_and_repairs(tmp_path):
    """Cut a complete file at many offsets (what a crash mid-write leaves): never an error,
    always a prefix of whole chunks, always repairable."""
    from navd.log import NavLog
    import can

    full = tmp_path / "full.mcap"
    with NavLog(full, chunk_s=0.02, config_files={"a.yaml": b"x: 1\n"}) as log:
        for i in range(2000):
            log.can_rx(can.Message(timestamp=1533199488.0 + i * 1e-3, arbitration_id=1, data=i.to_bytes(2, "little")))
    data = full.read_bytes()
    all_frames = list(iter_can_frames(full))
    assert len(all_frames) == 2000
    prev = -1
    for cut in list(range(0, len(data), max(1, len(data) // 37))) + [len(data) - 1]:
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        got = list(iter_can_frames(p))
        assert got == all_frames[: len(got)]
        assert len(got) >= prev  # more bytes never read fewer frames
        prev = len(got)
        rep = repair(p)
        if cut < 8:
            assert rep.action == "removed" and not p.exists()
        else:
            assert rep.action == "repaired" and is_finalised(p)
            assert list(iter_can_frames(p)) == got
    assert prev >= 2000 - 40  # the last cut loses at most the last chunk (20 ms = 20 frames + batch)


@pytest.mark.parametrize("signame", ["SIGKILL"])
def test_kill_before_first_chunk_keeps_attachments(tmp_path, signame):
    """Killed right after start: no message, but the file still holds config and metadata."""
    path = tmp_path / "early.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    code = ("import sys, time; from navd.log import NavLog; "
            "log = NavLog(sys.argv[1], config_files={'navd.yaml': b'car: x\\n'}); "
            "log.state({'t': 1533199488.0}); log.flush(); "
            "log.state({'t': 1533199488.1}); print('ok', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout.readline().strip() == "ok"  # type: ignore[union-attr]
    os.kill(proc.pid, getattr(signal, signame))
    proc.wait(timeout=10)
    proc.stdout.close()  # type: ignore[union-attr]
    assert [m["t"] for _, _, m in read_log(path)] == [1533199488.0]
    rep = repair(path)
    assert rep.messages == 1 and attachments(path) == {"navd.yaml": b"car: x\n"}
    assert node_read(path)["indexed"]["messages"] == 1
