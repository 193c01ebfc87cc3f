"""The bulk candump reader (``navd.io.candump.regular_rows``) against the line-by-line one and
python-can's: the same rows for every regular file, None (the line reader decides) for any
other. Truth: python-can's ``CanutilsLogReader`` and ``float()`` of the timestamp text."""

from __future__ import annotations

import random
from pathlib import Path

import can
import numpy as np
import pytest

from navd.estimator.backends import compiled
from navd.io import candump, candump_scan
from navd.replay import inputs as replay_inputs

#: the scanners: numpy's array operations (None), and the compiled ``scan_lines`` of numba
#: and of navd build-kernels, where they are there
SCANS = {"numpy": None, "numba": compiled.jit(candump_scan.scan_lines), "aot": compiled.aot("scan_candump")}
BACKENDS = [name for name, scan in SCANS.items() if name == "numpy" or scan is not None]


@pytest.fixture(autouse=True, params=BACKENDS)
def backend(request, monkeypatch):
    """Every test of the bulk reader on each backend: numpy's array operations, and the
    compiled ``scan_lines`` of numba and of navd build-kernels (the same rows, the same None)."""
    scan = SCANS[request.param]
    plain = candump.regular_rows

    def regular_rows(raw, *, scan=scan):
        return plain(raw, scan=scan)

    monkeypatch.setattr(candump, "regular_rows", regular_rows)  # the replay's readers look it up there
    return scan

RAV4 = Path(__file__).resolve().parents[2] / "shared" / "data" / "comma2k19-rav4" / "can.log"


def _python_can(path: Path) -> list[tuple]:
    return [(m.timestamp, m.arbitration_id, m.is_extended_id, m.dlc, m.data.hex(), m.channel, False, False)
            for m in can.LogReader(str(path))]


def _same(a: list[tuple], b: list[tuple]) -> bool:
    """Equal rows, each field of the same type (True == 1, but a bool is not an int here)."""
    return a == b and all(tuple(map(type, x)) == tuple(map(type, y)) for x, y in zip(a, b))


def test_the_rav4_log_is_read_in_bulk_to_the_same_rows():
    if not RAV4.exists():
        from conftest import need_or_skip

        need_or_skip(f"{RAV4}: the comma2k19 RAV4 data is not there")
    raw = RAV4.read_bytes()
    bulk = candump.regular_rows(raw)
    assert bulk is not None, "the RAV4 log is candump's regular layout"
    assert len(bulk) == 135_468
    assert _same(bulk, replay_inputs._line_rows(raw))
    assert bulk[0] == (1533226488.23093, 0x260, False, 8, "08fffb0000001884", "can0", False, False)
    # four buses, counted as `awk '{print $2}' can.log | sort | uniq -c` counts them
    chans = {}
    for r in bulk:
        chans[r[5]] = chans.get(r[5], 0) + 1
    assert chans == {"can0": 53_800, "can1": 45_000, "can128": 12_434, "can129": 24_234}


def test_random_regular_files_give_python_cans_rows(tmp_path):
    rng = random.Random(7)
    for trial in range(20):
        t = rng.uniform(0, 2e9) if trial % 2 else rng.uniform(0, 100)
        width = rng.choice((10, 9)) if trial % 2 else 1  # one timestamp width per file
        lines = []
        for _ in range(300):
            t += rng.expovariate(1000.0)
            sec = int(t)
            ts = f"({sec:0{width}d}.{int((t - sec) * 1e6):06d})"
            chan = rng.choice(("can0", "vcan0", "3", "can128", "x-bus"))
            if rng.random() < 0.3:
                cid = f"{rng.getrandbits(28):08X}"  # 29-bit, below the error flag
            else:
                cid = f"{rng.getrandbits(11):03x}"
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8))).hex()
            if rng.random() < 0.5:
                data = data.upper()
            lines.append(f"{ts} {chan} {cid}#{data}")
        path = tmp_path / f"r{trial}.log"
        path.write_text("\n".join(lines) + "\n")
        raw = path.read_bytes()
        bulk = candump.regular_rows(raw)
        assert bulk is not None, lines[:3]
        assert _same(bulk, _python_can(path)), trial
        assert _same(bulk, replay_inputs._line_rows(raw)), trial
        assert replay_inputs.read_can_rows(path) == bulk
        # the columns read beside the rows (navd.io.candump.CanRows) are the rows' own
        assert bulk.times == [r[0] for r in bulk] and all(type(v) is float for v in bulk.times)
        assert bulk.ids.dtype == np.int64 and bulk.ids.tolist() == [r[1] for r in bulk]


def test_a_short_timestamp_of_one_width_is_regular_too(tmp_path):
    path = tmp_path / "short.log"
    path.write_text("(1.0) vcan0 123#01\n(1.5) vcan0 124#02\n")
    assert _same(candump.regular_rows(path.read_bytes()), _python_can(path))


@pytest.mark.parametrize("text", [
    "(1.000000) vcan0 123#01\n(10.000000) vcan0 124#02\n",          # the width changes
    "(1.000000) vcan0 123#01\r\n(1.000100) vcan0 124#02\r\n",       # CR LF
    "(1.000000) vcan0 123#01\n\n(1.000100) vcan0 124#02\n",         # a blank line
    "(1.000000)\tvcan0 123#01\n",                                   # a tab
    "(1.000000) vcan0 123#01",                                      # no final newline
    "(1.000000) vcan0 1#01\n",                                      # a 1-digit id
    "(1.000000) vcan0 0x123#01\n",                                  # int(..., 16) takes it
    "(1533226488.123456789) vcan0 123#01\n",                        # ns: N is past 2**53
    "(1.000000) vcan0 123#0102030405060708090A\n",                  # more than 8 bytes
])
def test_other_layouts_go_to_the_line_reader_which_agrees_with_python_can(tmp_path, text):
    path = tmp_path / "odd.log"
    path.write_bytes(text.encode())
    raw = path.read_bytes()
    assert candump.regular_rows(raw) is None
    rows = replay_inputs.read_can_rows(path)
    assert rows is not None and rows == replay_inputs._line_rows(raw)
    if "0x" not in text:  # python-can's reader does not take "0x"
        assert _same(rows, _python_can(path))


@pytest.mark.parametrize("line", [
    "(1.000000) vcan0 123#R", "(1.000000) vcan0 123##10102", "(1.000000) vcan0 20000080#0000000000000000",
    "(1.000000) vcan0 123#0", "(1.000000) vcan0 123#0102 R", "(1.000000) vcan0 123#0G",
    "1.0000000 vcan0 123#01", "(1.000000) vcan0 12G#01",
])
def test_frames_navd_does_not_take_from_rows_give_none(tmp_path, line):
    """Remote, FD, error frames and broken lines: not the regular layout, and the line reader
    then says None (read_can_log with python-can's reader is the way for such a file)."""
    raw = f"(0.500000) vcan0 100#00\n{line}\n".encode()
    assert candump.regular_rows(raw) is None
    assert replay_inputs._line_rows(raw) is None


def test_blocks_cut_at_line_ends_give_the_same_rows(tmp_path, monkeypatch):
    """The file is parsed BLOCK_BYTES at a time: any block size gives the rows of the whole."""
    rng = random.Random(11)
    lines = [f"({1_700_000_000 + k * 0.000731:.6f}) can{k % 3} {rng.getrandbits(11):03X}#"
             f"{rng.getrandbits(32):08X}" for k in range(2000)]
    raw = ("\n".join(lines) + "\n").encode()
    whole = candump.regular_rows(raw)
    assert whole is not None and len(whole) == 2000
    for size in (len(lines[0]) + 1, 97, 1000, 4096, len(raw) - 1, len(raw)):
        monkeypatch.setattr(candump, "BLOCK_BYTES", size)
        assert _same(candump.regular_rows(raw), whole), size
    monkeypatch.setattr(candump, "BLOCK_BYTES", len(lines[0]) - 1)  # no line fits in a block
    assert candump.regular_rows(raw) is None
    path = tmp_path / "b.log"
    path.write_bytes(raw)
    assert _same(replay_inputs.read_can_rows(path), whole)  # the line reader then gives the same


def test_canrows_is_a_read_only_sequence_of_the_rows(tmp_path):
    """The bulk reader's ``CanRows``: the rows as the line reader's list gives them, by index
    (negative too), slice, iteration and comparison; its columns and ids are the rows' own;
    it cannot be changed in place (a caller wanting to edit takes a list)."""
    path = tmp_path / "c.log"
    path.write_text("(1.000000) can0 1A2#DEADbeef\n(1.500000) can1 12345678#\n(2.000000) can0 100#01\n")
    raw = path.read_bytes()
    rows, want = candump.regular_rows(raw), replay_inputs._line_rows(raw)
    assert isinstance(rows, candump.CanRows) and len(rows) == 3 and rows
    assert rows == want and want == rows and rows == candump.regular_rows(raw) and rows != want[:2]
    assert rows[0] == want[0] and rows[-1] == want[-1] and rows[1:] == want[1:] and list(rows) == want
    assert rows.times == [1.0, 1.5, 2.0] and rows.ids.tolist() == [0x1A2, 0x12345678, 0x100]
    assert [list(c) for c in rows.columns] == [list(c) for c in zip(*want)]
    with pytest.raises(TypeError):
        rows[0] = want[1]  # type: ignore[index]
    with pytest.raises(IndexError):
        rows[3]


def test_data_rows_are_the_rows_decoded_fields(tmp_path):
    """``CanRows.data_rows`` (what the replay decodes) gives each asked row's time, id, 29-bit
    flag and payload bytes, of the types the rows hold, whether the columns are made yet or
    not, and from a CanRows built of lists; the rows by index and by span stay the rows."""
    raw = (b"(1.000000) can0 1A2#DEADbeef\n(1.500000) can1 12345678#\n(2.000000) can0 100#01\n"
           b"(2.500000) can0 7FF#0001020304050607\n")
    want = replay_inputs._line_rows(raw)
    idx = np.array([3, 0, 1], dtype=np.int64)
    expect = [(want[k][0], want[k][1], want[k][2], bytes.fromhex(want[k][4])) for k in idx.tolist()]
    fresh, whole = candump.regular_rows(raw), candump.regular_rows(raw)
    whole.columns  # every column made
    plain = candump.CanRows(tuple(list(c) for c in zip(*want)), np.array([r[1] for r in want], dtype=np.int64))
    for rows in (fresh, whole, plain):
        got = rows.data_rows(idx)
        assert _same(got, expect) and rows.data_rows(idx[:0]) == []
        assert _same([rows[k] for k in range(4)], want) and _same(list(zip(*rows.span(1, 3))), want[1:3])


def test_a_file_of_more_buses_than_the_scan_keeps_is_read_by_the_numpy_path(tmp_path, backend):
    """``scan_lines`` keeps MAX_BUSES buses; a file naming more is parsed by the numpy path:
    the same rows on every backend."""
    n = candump.MAX_BUSES + 3
    raw = "".join(f"({1.0 + k * 0.001:.6f}) bus{k} {k:03x}#{k:02x}\n" for k in range(n)).encode()
    rows = candump.regular_rows(raw)
    assert rows is not None and len(rows) == n
    assert [r[5] for r in rows] == [f"bus{k}" for k in range(n)] and _same(rows, replay_inputs._line_rows(raw))


def test_in_time_order_from_the_parsed_times(tmp_path):
    """``CanRows.in_time_order`` (the replay's choice of its bulk path) says whether the times
    never decrease: ties are in order, one step back is not; built from columns alike."""
    ok = b"(1.000000) can0 100#01\n(1.000000) can0 101#02\n(1.500000) can0 102#03\n"
    back = b"(1.000000) can0 100#01\n(1.600000) can0 101#02\n(1.500000) can0 102#03\n"
    a, b = candump.regular_rows(ok), candump.regular_rows(back)
    assert a.in_time_order() and not b.in_time_order()
    plain = candump.CanRows(tuple(list(c) for c in zip(*list(b))), b.ids)
    assert not plain.in_time_order() and candump.CanRows(tuple(list(c) for c in zip(*list(a))), a.ids).in_time_order()
