"""A candump ``-L`` file read in bulk, for the replay: one compiled pass, or numpy arrays.

``regular_rows(raw)`` parses a file in bulk when every line has the one layout candump writes,
``(SECONDS.FRACTION) CHANNEL ID#HEX``, with the timestamp the same width on every line of a
block (the file is taken ``BLOCK_BYTES`` at a time, so that its arrays stay small).
It gives exactly the rows of the line-by-line reader (``navd.replay.inputs.read_can_rows``), as a
``CanRows`` sequence that keeps them in columns, and None for any file it is not sure of (a
blank line, CR, a tab, an FD or remote frame, an error frame, a timestamp of another width, an
id of neither 3 nor 8 digits ...): that reader then decides.

Why: at 100x real time the whole budget of the 60 s RAV4 replay is 0.6 s, and reading its
135,468 lines one by one cost 0.29-0.53 s. On numpy the checks and the numbers are array
operations over the file's bytes (the line reader took 0.22 s, the bulk one with a tuple per
row 0.13 s; best of 5, three times over). Compiled, one pass over the bytes
(``navd.io.candump_scan``) makes the same checks and numbers: 28 ms against numpy's 111 ms
(medians of 9, alternated). Both leave the payload strings and the buses to be made when asked for
(``CanRows``).

Exactness. A timestamp is parsed as the integer N of its digits and divided by 10**d (d
fraction digits). For N < 2**53 both N and 10**d are exact doubles, and IEEE division
rounds the exact quotient N / 10**d to the nearest double: the value ``float(text)`` gives,
which is correctly rounded too.
"""

from __future__ import annotations

import binascii
from collections.abc import Sequence
from typing import Callable

import numpy as np

from navd.io.candump_scan import HEXVAL, MAX_BUSES, compiled_scan_lines

_NL, _SP, _HASH, _DOT, _LPAR, _RPAR = (ord(c) for c in "\n #.()")

#: the bytes a regular file may hold: printable ASCII, space and newline (no CR, tab, NUL)
_ALLOWED = bytes(range(0x20, 0x7F)) + b"\n"

_MAX_DIGITS = 18  # N fits an int64; below 2**53 it is exact as a double (checked)


def bus_name(text: str) -> str | int:
    """A candump line's bus as python-can's reader gives it: an int when all digits."""
    return int(text) if text.isdigit() else text


#: the file is parsed this many bytes at a time (cut at a line's end): a block's arrays take
#: about 20 times its size. RAV4 log (6.2 MB, rows 31 MB): peak 50 MB at 1 MiB, as the line
#: reader's 44 MB, against 144 MB for the whole file at once; 0.19 s either way
BLOCK_BYTES = 1 << 20


class CanRows(Sequence):
    """``regular_rows``' rows (``navd.replay.inputs.CanRow`` tuples) kept as the columns they were
    parsed into: ``columns``, one list per field of a row (t, id, extended, dlc, data,
    channel, error, remote), ``times`` (the first) and ``ids`` (the ids as an int64 array).
    A read-only sequence of the rows: an index gives a row's tuple, a slice a list of them;
    ``span(lo, hi)`` the columns of rows lo..hi.

    Why columns: the replay's log writes the received frames as /can/rx batches of columns
    (``NavLog.received`` takes spans of these), and the replay takes the times and the
    wanted rows from them; of the 135,468 RAV4 rows it only ever looks at 13,000 one by one.
    Building every row's tuple, then transposing the batches back into columns, cost 2.7 % of
    a replay's instructions (callgrind); the two passes for the times and the wanted rows were
    about 2 % of its time.

    Why the payloads and buses wait: their 135,468 strings were 40 % of the reader's time, and
    only the log reads them all. From the reader they are offsets into the file (and, from the
    compiled reader, each row's bus as an index into the buses): a row's are made when the row
    is asked for; a span's, or the whole column's (``columns``), with the file's text
    lowercased once. A replay without a log never makes them; a replay whose log is written in
    a process of its own (``navd.log.LogProcess``) makes them there. The compiled reader's
    ids, 29-bit flags and lengths wait likewise, as arrays (``arrays``): only the log reads
    them all (their lists were 6 ms of the replay's process).

    ``data_rows(idx)`` gives the rows the replay decodes, (t, id, 29-bit flag, payload bytes),
    made in one pass: one by one, as tuples with the payload's hex, they were 18 ms of it."""

    __slots__ = ("times", "ids", "_t", "_cols", "_arrays", "_raw", "_text", "_d0", "_d1", "_chan", "_buses")

    def __init__(self, columns: tuple[list | None, ...], ids: np.ndarray, *, t: np.ndarray | None = None,
                 raw: bytes | None = None, d0: np.ndarray | None = None, d1: np.ndarray | None = None,
                 chan: np.ndarray | None = None, buses: list | None = None, arrays: tuple | None = None):
        # columns[4], the payloads, None: raw[d0[k]:d1[k]] in lowercase (offsets in arrays:
        # 270,000 int objects cost more than the strings); columns[5], the buses, None:
        # buses[chan[k]]; columns[1..3] None: ``arrays``' ids, 29-bit flags (bool) and lengths
        self._cols = list(columns)
        self.times: list[float] = columns[0]  # type: ignore[assignment]
        self.ids = ids
        self._t = t  # the times as parsed, a float64 array (or None)
        self._arrays = (None,) + tuple(arrays) if arrays is not None else (None,) * 4
        self._raw, self._d0, self._d1 = raw, d0, d1
        self._text: str | None = None
        self._chan, self._buses = chan, buses

    def time_array(self) -> np.ndarray:
        """The times as a float64 array (the parsed one where there is one: turning the 135,468
        floats of the list into one cost the replay 5 ms)."""
        return self._t if self._t is not None else np.asarray(self.times, dtype=np.float64)

    def in_time_order(self) -> bool:
        """Whether the times never decrease."""
        t = self.time_array()
        return bool(np.all(t[1:] >= t[:-1]))

    def _payloads(self, lo: int, hi: int) -> list[str]:
        col = self._cols[4]
        if col is not None:
            return col[lo:hi]
        if self._text is None:
            self._text = self._raw.lower().decode("ascii")  # type: ignore[union-attr]
        text = self._text
        return [text[i:j] for i, j in zip(self._d0[lo:hi].tolist(), self._d1[lo:hi].tolist())]  # type: ignore

    def _listed(self, c: int, lo: int, hi: int) -> list:
        """Rows lo..hi of column ``c`` (1: ids, 2: 29-bit flags, 3: lengths; 0, 6, 7: always lists)."""
        col = self._cols[c]
        return col[lo:hi] if col is not None else self._arrays[c][lo:hi].tolist()  # type: ignore[index]

    def _bus_list(self, lo: int, hi: int) -> list:
        col = self._cols[5]
        if col is not None:
            return col[lo:hi]
        buses = self._buses
        if len(buses) == 1:  # type: ignore[arg-type]
            return buses * (hi - lo)  # type: ignore[operator]
        return list(map(buses.__getitem__, self._chan[lo:hi].tolist()))  # type: ignore

    @property
    def columns(self) -> tuple[list, ...]:
        """The eight columns (the payloads' and buses' made on the first call)."""
        n = len(self.times)
        for c in (1, 2, 3):
            if self._cols[c] is None:
                self._cols[c] = self._listed(c, 0, n)
        self._arrays = (None,) * 4
        if self._cols[4] is None:
            self._cols[4] = self._payloads(0, n)
            self._raw = self._text = self._d0 = self._d1 = None
        if self._cols[5] is None:
            self._cols[5] = self._bus_list(0, n)
            self._chan = self._buses = None
        return tuple(self._cols)  # type: ignore[arg-type]

    def span(self, lo: int, hi: int) -> list[list]:
        """The columns of rows ``lo:hi`` (0 <= lo <= hi <= len), made for those rows only."""
        c = self._cols
        return [c[0][lo:hi], self._listed(1, lo, hi), self._listed(2, lo, hi), self._listed(3, lo, hi),  # type: ignore
                self._payloads(lo, hi), self._bus_list(lo, hi), c[6][lo:hi], c[7][lo:hi]]  # type: ignore[index]

    def data_rows(self, idx: np.ndarray) -> list[tuple[float, int, bool, bytes]]:
        """(t, id, 29-bit flag, payload bytes) of rows ``idx`` (an int array), in one pass: what
        the replay decodes of the rows of the ids it reads (``navd.app.pipeline.Pipeline.on_data``)."""
        idx = np.asarray(idx, dtype=np.int64)
        if not len(idx):
            return []
        t = self._t[idx].tolist() if self._t is not None else [self.times[k] for k in idx.tolist()]
        ids = self.ids[idx].tolist()
        ext = self._listed_at(2, idx)
        if self._cols[4] is None:
            raw, unhex = self._raw, binascii.unhexlify
            data = [unhex(raw[a:b]) for a, b in zip(self._d0[idx].tolist(), self._d1[idx].tolist())]  # type: ignore
        else:
            col, fromhex = self._cols[4], bytes.fromhex
            data = [fromhex(col[k]) for k in idx.tolist()]
        return list(zip(t, ids, ext, data))

    def _listed_at(self, c: int, idx: np.ndarray) -> list:
        col = self._cols[c]
        if col is None:
            return self._arrays[c][idx].tolist()  # type: ignore[index]
        return [col[k] for k in idx.tolist()]

    def __len__(self) -> int:
        return len(self.times)

    def __getitem__(self, k):  # type: ignore[override]
        if isinstance(k, slice):
            lo, hi, step = k.indices(len(self.times))
            if step != 1:
                return list(zip(*self.columns))[k]
            return list(zip(*self.span(lo, max(lo, hi))))
        t, i, e, d, x, ch, err, rem = self._cols  # type: ignore[misc]
        tk = t[k]  # type: ignore[index]  # first: a list's IndexError; numpy's ints index too
        if i is None:  # the compiled reader's arrays: the Python ints and bools of the lists
            _, ia, ea, da = self._arrays
            head = (tk, int(ia[k]), bool(ea[k]), int(da[k]))  # type: ignore[index]
        else:
            head = (tk, i[k], e[k], d[k])  # type: ignore[index]
        if x is None:
            text = self._text
            x = (text[self._d0[k]:self._d1[k]] if text is not None  # type: ignore[index]
                 else self._raw[self._d0[k]:self._d1[k]].decode("ascii").lower())  # type: ignore[index]
        else:
            x = x[k]
        ch = ch[k] if ch is not None else self._buses[self._chan[k]]  # type: ignore[index]
        return (*head, x, ch, err[k], rem[k])  # type: ignore[index]

    def __iter__(self):
        return zip(*self.columns)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, CanRows):
            return self.columns == other.columns
        if isinstance(other, Sequence) and not isinstance(other, (str, bytes)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other))
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"CanRows({len(self)} rows)"


def regular_rows(raw: bytes, *, scan: Callable | None | str = "auto") -> CanRows | None:
    """The rows (``navd.replay.inputs.CanRow``) of a candump -L file's bytes, or None when any line is
    not of the regular layout (see the module docstring). ``scan``: a compiled ``scan_lines``
    (``"auto"``: ``navd.io.candump_scan.compiled_scan_lines()``), or None for numpy's array
    operations: the same rows."""
    if not raw or raw[-1:] != b"\n" or not raw.isascii() or raw.translate(None, _ALLOWED):
        return None
    if scan == "auto":
        scan = compiled_scan_lines()
    if scan is not None:
        rows = _scanned_rows(raw, scan)
        if rows is not False:
            return rows
    columns: tuple[list, ...] = tuple([] for _ in range(8))
    d0: list[np.ndarray] = []
    d1: list[np.ndarray] = []
    ids: list[np.ndarray] = []
    for span in _blocks(raw):
        if span is None:  # a line longer than a block
            return None
        block = _block_rows(raw[span[0]:span[1]], span[0])
        if block is None:
            return None
        cols, cid, (a, b) = block
        for whole, part in zip(columns, cols):
            if part is not None:
                whole.extend(part)
        d0.append(a)
        d1.append(b)
        ids.append(cid)
    def whole(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    return CanRows(columns[:4] + (None,) + columns[5:], whole(ids), raw=raw, d0=whole(d0), d1=whole(d1))


def _blocks(raw: bytes):
    """(start, end) of each block of whole lines, ``BLOCK_BYTES`` at most (None: a line longer)."""
    start, n = 0, len(raw)
    while start < n:
        end = n if n - start <= BLOCK_BYTES else raw.rfind(b"\n", start, start + BLOCK_BYTES) + 1
        if end <= start:
            yield None
            return
        yield start, end
        start = end


def _scanned_rows(raw: bytes, scan) -> CanRows | None | bool:
    """``regular_rows`` by a compiled ``scan_lines``, a block at a time (each block's lines of
    one timestamp width, as on the numpy path); False for a file of more buses than it keeps."""
    m = raw.count(b"\n")
    buf = np.frombuffer(raw, dtype=np.uint8)
    t = np.empty(m, dtype=np.float64)
    ids, dlc, d0, d1, chan = (np.empty(m, dtype=np.int64) for _ in range(5))
    ext = np.empty(m, dtype=np.uint8)
    names = np.zeros(1 + 2 * MAX_BUSES, dtype=np.int64)
    k = 0
    for block in _blocks(raw):
        if block is None:
            return None
        got = scan(buf, block[0], block[1], HEXVAL, t[k:], ids[k:], ext[k:], dlc[k:], d0[k:], d1[k:], chan[k:],
                   names)
        if got < 0:
            return None if got == -1 else False
        k += got
    buses = [bus_name(raw[names[1 + 2 * i]:names[1 + 2 * i] + names[2 + 2 * i]].decode("ascii"))
             for i in range(int(names[0]))]
    no = [False] * m
    return CanRows((t.tolist(), None, None, None, None, None, no, no), ids, t=t, raw=raw, d0=d0, d1=d1, chan=chan,
                   buses=buses, arrays=(ids, ext.astype(bool), dlc))


def _block_rows(raw: bytes, offset: int) -> tuple[tuple[list | None, ...], np.ndarray, tuple[np.ndarray, np.ndarray]] | None:
    """``regular_rows`` of whole lines (ASCII, printable, ending in a newline: checked) that
    start at byte ``offset`` of the file: the rows' columns (lists, in a row's order; None for
    the payloads), their ids as an array, and where each payload's hex starts and ends in the
    file."""
    # long: a line's fields checked in their order (timestamp, id, payload), each a few array operations
    buf = np.frombuffer(raw, dtype=np.uint8)
    ends = np.flatnonzero(buf == _NL)  # each line's newline
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    if np.any(ends == starts):  # a blank line
        return None
    spaces = np.flatnonzero(buf == _SP)
    hashes = np.flatnonzero(buf == _HASH)
    k_sp = np.searchsorted(spaces, starts)
    k_h = np.searchsorted(hashes, starts)
    # exactly two spaces and one '#' on each line (the counts up to the next line's start)
    if not (np.array_equal(np.searchsorted(spaces, ends) - k_sp, np.full_like(k_sp, 2))
            and np.array_equal(np.searchsorted(hashes, ends) - k_h, np.ones_like(k_h))):
        return None
    s1, s2, h = spaces[k_sp], spaces[k_sp + 1], hashes[k_h]
    if np.any(h < s2) or np.any(s2 - s1 < 2):  # the '#' in the frame field; a channel name
        return None

    # the timestamp: "(" digits "." digits ")", one width for the block
    width = s1 - starts
    w = int(width[0])
    if not np.all(width == w) or w < 4:
        return None
    ts = buf[starts[:, None] + np.arange(w)]
    if np.any(ts[:, 0] != _LPAR) or np.any(ts[:, -1] != _RPAR):
        return None
    body = ts[:, 1:-1]
    dots = np.flatnonzero(body[0] == _DOT)
    if len(dots) != 1 or not np.all(body[:, dots[0]] == _DOT):
        return None
    digits = np.delete(body, dots[0], axis=1).astype(np.int64) - ord("0")
    n_frac = body.shape[1] - 1 - int(dots[0])
    if digits.shape[1] > _MAX_DIGITS or n_frac == 0 or np.any((digits < 0) | (digits > 9)):
        return None
    n = digits @ (10 ** np.arange(digits.shape[1] - 1, -1, -1, dtype=np.int64))
    if int(n.max()) >= 1 << 53:  # e.g. nanosecond stamps: float(text) rounds, so must we
        return None
    t = n.astype(np.float64) / float(10 ** n_frac)

    # the id: 3 hex digits (11-bit) or 8 (29-bit), as candump writes them
    id_len = h - s2 - 1
    if not np.all((id_len == 3) | (id_len == 8)):
        return None
    pos = np.minimum(s2[:, None] + 1 + np.arange(8), len(raw) - 1)
    nib = HEXVAL[buf[pos]]
    shift = (id_len[:, None] - 1 - np.arange(8)) * 4
    used = shift >= 0
    if np.any(nib[used] < 0):
        return None
    ids = np.where(used, nib << np.maximum(shift, 0), 0).sum(axis=1)
    extended = id_len == 8
    if np.any(extended & ((ids & 0x20000000) != 0)):  # CAN_ERR_FLAG: python-can's own handling
        return None

    # the payload: an even number of hex digits, at most 8 bytes (longer is FD: "##")
    d0, d1 = h + 1, ends
    n_hex = d1 - d0
    if np.any(n_hex % 2) or np.any(n_hex > 16):
        return None
    pos = np.minimum(d0[:, None] + np.arange(16), len(raw) - 1)
    if np.any(HEXVAL[buf[pos]][np.arange(16) < n_hex[:, None]] < 0):
        return None

    chans = _channels(buf, s1 + 1, s2)
    no = [False] * len(ends)
    return ((t.tolist(), ids.tolist(), extended.tolist(), (n_hex // 2).tolist(), None, chans, no, no), ids,
            (d0 + offset, d1 + offset))


def _channels(buf: np.ndarray, c0: np.ndarray, c1: np.ndarray):
    """Each line's bus, the bytes buf[c0:c1] (an int when all digits, as python-can gives it).
    A log holds a few buses: the distinct names are found over the bytes and the lines take
    them by index (a str sliced per line cost a fifth of the block's time). A name of up to 8
    bytes is found as one integer, its bytes zero-padded (no name holds a NUL: checked), which
    sorts in a tenth of the time of the names as strings."""
    width = c1 - c0
    if int(width.max()) <= 8:
        b = buf[np.minimum(c0[:, None] + np.arange(8), len(buf) - 1)].astype(np.uint64)
        b[np.arange(8) >= width[:, None]] = 0
        keys = (b << (np.arange(8, dtype=np.uint64) * np.uint64(8))).sum(axis=1)
        uniq, first, codes = np.unique(keys, return_index=True, return_inverse=True)
        vals = [buf[c0[k]:c1[k]].tobytes().decode("ascii") for k in first.tolist()]
    else:
        codes = np.empty(len(c0), dtype=np.int64)
        vals = []
        for w in np.unique(width).tolist():
            sel = np.flatnonzero(width == w)
            names = np.ascontiguousarray(buf[c0[sel, None] + np.arange(w)]).view(f"S{w}").ravel()
            uniq, inverse = np.unique(names, return_inverse=True)
            codes[sel] = inverse.ravel() + len(vals)
            vals.extend(u.decode("ascii") for u in uniq.tolist())
    vals = [bus_name(c) for c in vals]
    if len(vals) == 1:
        return [vals[0]] * len(c0)
    return list(map(vals.__getitem__, codes.ravel().tolist()))


__all__ = ["CanRows", "bus_name", "regular_rows"]
