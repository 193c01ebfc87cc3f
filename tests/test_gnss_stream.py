"""navd.gnss.stream.NmeaStreamSource on a real pty (through pyserial), a FIFO and a file:
garbage and bad checksums are counted and dropped, the source survives, stop() is prompt."""

from __future__ import annotations

import os
import queue
import time
from pathlib import Path

import pytest

from navd.gnss.stream import NmeaStreamSource

REPO = Path(__file__).resolve().parents[1]
RAV4_NMEA = REPO.parent / "shared" / "data" / "comma2k19-rav4" / "gnss_ublox.nmea"
needs_rav4 = pytest.mark.shared_data  # skipped without the data, except in CI (fails)


def rav4_lines(n: int) -> list[bytes]:
    return [ln.encode() + b"\r\n" for ln in RAV4_NMEA.read_text().splitlines()[:n]]


def corrupt(line: bytes) -> bytes:
    """Flip one digit of the body: the checksum no longer matches."""
    i = line.index(b",") + 3
    c = b"1" if line[i:i + 1] != b"1" else b"2"
    return line[:i] + c + line[i + 1:]


JUNK = [
    b"\x00\xff\xfe garbage \x80\r\n",
    b"random text\r\n",
    b"$GPGGA,161448.29,3743.2\r\n",  # truncated
    b"\xb5b\x01\x07\x5c\x00binary ubx\r\n",
    b"$GPGGA,1614*ZZ\r\n",
]


def drain(q: queue.Queue, n: int, timeout: float) -> list:
    out, deadline = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        try:
            out.append(q.get(timeout=0.05))
        except queue.Empty:
            pass
    return out


@needs_rav4
def test_pty_garbage_and_bad_checksums_counted_dropped():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    q: queue.Queue = queue.Queue()
    src = NmeaStreamSource(path, q, baudrate=115200).start()
    try:
        good = rav4_lines(40)  # 20 epochs
        stream = []
        for k, ln in enumerate(good):
            if k % 8 == 3:
                stream += JUNK  # noise between sentences
            if k == 10:
                stream.append(corrupt(ln))  # this GGA goes; its RMC alone still makes the epoch
            else:
                stream.append(ln)
        stream.append(corrupt(good[-1]))
        # write only once the source has the tty open and configured: bytes written before
        # that may be flushed by the open (a fixed sleep raced with a loaded machine)
        deadline = time.monotonic() + 10.0
        while src.state == "connecting" and time.monotonic() < deadline:
            time.sleep(0.02)
        assert src.state != "connecting"
        time.sleep(0.1)
        for chunk in stream:
            os.write(master, chunk)
        # the last epoch is complete once the parser learned the set {GGA, RMC}
        fixes = drain(q, 20, 5.0)
        assert len(fixes) == 20
        p = src.parser
        # the corrupt line written after the last epoch comes after its fix: on a loaded host
        # the reader thread may not have got to it when the fix is out (a race seen in CI)
        deadline = time.monotonic() + 5.0
        while p.counts["checksum"] < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert p.counts["checksum"] == 2
        assert p.counts["non-ascii"] == 2 * 5  # the two binary junk lines, five times
        assert p.counts["garbage"] == 2 * 5 and p.counts["truncated"] == 5  # text, bad "*ZZ"
        assert p.counts["malformed"] == 0 and p.dropped == 2 + 10 + 10 + 5
        first = fixes[0]
        assert first.lat == pytest.approx(37 + 43.25986 / 60, abs=1e-12)
        assert fixes[5].extra["sentences"] == ["RMC"]  # epoch 5 lost its GGA to the checksum
        assert src.state == "fix" and src.running
        assert src.status()["dropped_checksum"] == 2
        # the far side hangs up: read fails with EIO, the source says lost and keeps trying
        os.close(master)
        master = None
        deadline = time.monotonic() + 3.0
        while src.state != "lost" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert src.state == "lost" and src.running
    finally:
        t0 = time.monotonic()
        src.stop()
        assert time.monotonic() - t0 < 0.5
        assert not src.running
        if master is not None:
            os.close(master)
        os.close(slave)


@needs_rav4
def test_fifo_writer_comes_and_goes(tmp_path):
    fifo = tmp_path / "gnss.fifo"
    os.mkfifo(fifo)
    q: queue.Queue = queue.Queue()
    src = NmeaStreamSource(fifo, q).start()
    try:
        lines = rav4_lines(20)
        for part in (lines[:10], lines[10:]):
            fd = os.open(fifo, os.O_WRONLY)  # blocks until the source has it open for reading
            os.write(fd, b"".join(part) + b"$GPXXX,bad*00\r\n")
            os.close(fd)
            time.sleep(0.3)
        fixes = drain(q, 10, 3.0)
        assert len(fixes) == 10  # every epoch, the one cut by the writer leaving flushed
        assert [f.t for f in fixes] == sorted(f.t for f in fixes)
        assert src.parser.counts["checksum"] == 2
        assert src.counters["opens"] >= 2
    finally:
        src.stop()


@needs_rav4
def test_file_fast_and_paced(tmp_path):
    lines = rav4_lines(42)  # 21 epochs over 2.0 s of sentence time
    f = tmp_path / "g.nmea"
    f.write_bytes(b"".join(lines))
    q: queue.Queue = queue.Queue()
    t0 = time.monotonic()
    src = NmeaStreamSource(f, q).start()
    fixes = drain(q, 21, 3.0)
    fast = time.monotonic() - t0
    assert len(fixes) == 21
    deadline = time.monotonic() + 2
    while src.state != "eof" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert src.state == "eof"
    src.stop()

    q2: queue.Queue = queue.Queue()
    t0 = time.monotonic()
    src2 = NmeaStreamSource(f, q2, pace=True, speed=4.0).start()
    fixes2 = drain(q2, 21, 5.0)
    paced = time.monotonic() - t0
    src2.stop()
    assert len(fixes2) == 21 and [x.t for x in fixes2] == [x.t for x in fixes]
    assert fast < 0.4
    assert 0.45 < paced < 1.0  # 2.0 s of sentence time at 4x: 0.5 s
    # arrival times follow the pacing: about 0.1 s / 4 apart
    arr = [x.extra["t_arrival"] for x in fixes2]
    gaps = [b - a for a, b in zip(arr, arr[1:])]
    assert sum(gaps) / len(gaps) == pytest.approx(0.025, abs=0.01)


def test_missing_device_backs_off_without_spinning(tmp_path):
    q: queue.Queue = queue.Queue()
    src = NmeaStreamSource(tmp_path / "ttyNOPE", q)
    src.reconnect_min_s, src.reconnect_max_s = 0.05, 0.2
    src.start()
    time.sleep(1.0)
    n = src.counters["open_failures"]
    t0 = time.monotonic()
    src.stop()
    assert time.monotonic() - t0 < 0.5
    # back-off 0.05, 0.1, 0.2, 0.2, ...: about 6 attempts in 1 s, never hundreds
    assert 3 <= n <= 10
    assert "ttyNOPE" in src.last_error
