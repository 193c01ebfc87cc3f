"""NMEA line endings and inputs without a sentence: CR, LF and CR LF all give every fix, in the
file parser, in the replay's reader and in the stream source; a file or stream without one
valid sentence says so in a warning.

The sentences are made here: 20 epochs of GGA + RMC, one a second, on a line of known
latitudes (51.75 deg N + k * 1e-4 deg, 1.25 deg W).
"""

from __future__ import annotations

import calendar
import logging
import queue
import random
import time
from pathlib import Path

import pytest

from navd.gnss.sentences import nmea_checksum
from navd.gnss.nmea import NmeaParser, iter_lines, parse_file, split_lines

DAY = calendar.timegm((2026, 12, 22, 0, 0, 0))
N = 20
LATS = [51.75 + k * 1e-4 for k in range(N)]


def _s(body: str) -> str:
    return f"${body}*{nmea_checksum(body):02X}"


def sentences() -> list[str]:
    out = []
    for k, lat in enumerate(LATS):
        tod = f"10{k // 60:02d}{k % 60:02d}.00"
        deg = int(lat)
        ll = f"{deg:02d}{(lat - deg) * 60:08.5f},N,00115.00000,W"
        out.append(_s(f"GPGGA,{tod},{ll},1,08,0.9,60.0,M,47.0,M,,"))
        out.append(_s(f"GPRMC,{tod},A,{ll},10.0,90.0,221226,,,A"))
    return out


def write(path: Path, eol: str | list[str]) -> Path:
    lines = sentences()
    ends = eol if isinstance(eol, list) else [eol] * len(lines)
    path.write_bytes("".join(ln + e for ln, e in zip(lines, ends)).encode())
    return path


EOLS = {"LF": "\n", "CRLF": "\r\n", "CR": "\r"}


def assert_the_known_fixes(fixes):
    assert len(fixes) == N
    assert [f.lat for f in fixes] == pytest.approx(LATS, abs=1e-9)
    assert all(f.lon == pytest.approx(-1.25, abs=1e-12) and f.mode == 3 for f in fixes)
    assert [f.t - DAY for f in fixes] == pytest.approx([10 * 3600 + k for k in range(N)], abs=1e-6)


@pytest.mark.parametrize("eol", list(EOLS), ids=list(EOLS))
def test_parse_file_reads_every_line_ending(tmp_path, eol, caplog):
    fixes, p = parse_file(write(tmp_path / "f.nmea", EOLS[eol]))
    assert_the_known_fixes(fixes)
    assert p.dropped == 0 and p.accepted == {"GGA": N, "RMC": N} and p.lines == 2 * N
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_mixed_line_endings_in_one_file(tmp_path):
    rnd = random.Random(7)
    fixes, p = parse_file(write(tmp_path / "mixed.nmea", [rnd.choice(list(EOLS.values())) for _ in range(2 * N)]))
    assert_the_known_fixes(fixes)
    assert p.dropped == 0


@pytest.mark.parametrize("eol", list(EOLS), ids=list(EOLS))
def test_feed_lines_over_a_file_iterated_by_lf(tmp_path, eol):
    """What the replay does with --gnss: iterate the binary file (Python splits it at LF only)."""
    path = write(tmp_path / "f.nmea", EOLS[eol])
    p = NmeaParser()
    with open(path, "rb") as fh:
        fixes = p.feed_lines(fh, DAY + 10 * 3600)
    assert_the_known_fixes(fixes)


@pytest.mark.parametrize("eol", list(EOLS), ids=list(EOLS))
def test_the_replays_nmea_reader(tmp_path, eol):
    from navd.analysis.evaluate import reference_config
    from navd.replay.inputs import read_nmea

    cfg = reference_config()
    out = read_nmea(write(tmp_path / "f.nmea", EOLS[eol]), cfg)
    assert [fix.lat for _, fix, _ in out] == pytest.approx(LATS, abs=1e-9)


def test_split_lines_over_pieces_of_any_size():
    """A stream read in pieces, cut anywhere (inside a CR LF too), gives the lines of the whole."""
    rnd = random.Random(3)
    lines = sentences()
    data = "".join(ln + rnd.choice(list(EOLS.values())) for ln in lines).encode()
    for _ in range(50):
        got, buf, i = [], b"", 0
        while i < len(data):
            n = rnd.randint(1, 90)
            more, buf = split_lines(buf + data[i:i + n])
            got += more
            i += n
        assert got == [ln.encode() for ln in lines] and buf == b""
    assert split_lines(b"$A\r\r\n\n$B\r$C") == ([b"$A", b"$B"], b"$C")
    assert list(iter_lines(_Pieces(data, 5))) == [ln.encode() for ln in lines]


class _Pieces:
    """A binary file that returns at most ``n`` bytes a read (as a pipe may)."""

    def __init__(self, data: bytes, n: int):
        self.data, self.n, self.i = data, n, 0

    def read(self, size: int) -> bytes:
        out = self.data[self.i:self.i + min(size, self.n)]
        self.i += len(out)
        return out


def _stream_fixes(path: Path) -> tuple[list, object]:
    from navd.gnss.stream import NmeaStreamSource

    q: queue.Queue = queue.Queue(maxsize=10_000)
    src = NmeaStreamSource(path, q).start()
    deadline = time.monotonic() + 30
    while src.state != "eof" and time.monotonic() < deadline:
        time.sleep(0.02)
    src.stop()
    assert src.state in ("eof", "stopped")
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return [getattr(x, "fix", x) for x in out], src


@pytest.mark.parametrize("eol", list(EOLS), ids=list(EOLS))
def test_the_stream_source_reads_every_line_ending(tmp_path, eol):
    fixes, src = _stream_fixes(write(tmp_path / "f.nmea", EOLS[eol]))
    assert_the_known_fixes(fixes)
    assert src.counters["lines"] == 2 * N and src.counters.get("overlong", 0) == 0


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "navd.gnss.nmea"]


def test_a_file_without_a_sentence_says_so(tmp_path, caplog):
    path = tmp_path / "noise.nmea"
    path.write_bytes(b"hello world\n" * 70 + b"$GPGGA,1*00\r\n" * 30)
    fixes, p = parse_file(path)
    assert fixes == []
    assert _warnings(caplog) == [f"{path}: no valid NMEA sentence in 100 lines (checksum 30, garbage 70): 0 fixes "
                                 "(the receiver's baud rate, or not NMEA?)"]


def test_an_empty_file_says_so(tmp_path, caplog):
    path = tmp_path / "empty.nmea"
    path.write_bytes(b"\n\r\n")
    assert parse_file(path)[0] == []
    assert _warnings(caplog) == [f"{path}: no valid NMEA sentence in it: empty: 0 fixes "
                                 "(the receiver's baud rate, or not NMEA?)"]


def test_a_file_with_sentences_but_no_fix_does_not_warn_of_no_sentence(tmp_path, caplog):
    path = tmp_path / "gsv.nmea"
    path.write_text("".join(_s(f"GPGSV,3,{k},11,01,40,083,46") + "\r\n" for k in range(1, 4)))
    fixes, p = parse_file(path)
    assert fixes == [] and p.ignored == {"GSV": 3} and _warnings(caplog) == []


def test_a_stream_without_a_sentence_says_so_once(tmp_path, caplog):
    """A receiver at the wrong baud rate sends noise forever: the stream warns after 50 lines."""
    path = tmp_path / "noise.nmea"
    path.write_bytes(b"\xff\x13garbage\n" * 200)
    fixes, src = _stream_fixes(path)
    assert fixes == []
    assert _warnings(caplog) == [f"nmea:{path}: no valid NMEA sentence in 50 lines (non-ascii 50): 0 fixes "
                                 "(the receiver's baud rate, or not NMEA?)"]
