"""A candump ``-L`` file's lines parsed in one compiled pass (``navd.io.candump`` uses it):
28 ms for the RAV4 log against the numpy path's 111 ms (medians of 9, alternated). Compiled by
numba's JIT where navd may run it, else taken from the module ``navd build-kernels`` built;
neither there: the numpy path (a loop over the bytes would be slow under CPython)."""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np

from navd.estimator.backends import compiled

#: hex digit values, -1 for any other byte
HEXVAL = np.full(256, -1, dtype=np.int64)
for _i, _c in enumerate("0123456789abcdef"):
    HEXVAL[ord(_c)] = _i
    HEXVAL[ord(_c.upper())] = _i

#: the most distinct buses a file may name for ``scan_lines`` (more: the numpy path decides)
MAX_BUSES = 64

#: ``scan_lines``' argument types for the ahead-of-time build: buf, lo, hi, hexval, t, ids,
#: ext, dlc, d0, d1, chan, names
ARGS = ("uint8[::1]", "int64", "int64", "int64[::1]", "float64[::1]", "int64[::1]", "uint8[::1]", "int64[::1]",
        "int64[::1]", "int64[::1]", "int64[::1]", "int64[::1]")


@functools.cache
def compiled_scan_lines() -> Callable | None:
    """``scan_lines`` compiled (numba's JIT, else the ahead-of-time build's), or None."""
    fn = compiled.jit(scan_lines)
    return fn if fn is not None else compiled.aot("scan_candump")


def scan_lines(buf, lo, hi, hexval, t, ids, ext, dlc, d0, d1, chan, names):
    """The lines ``buf[lo:hi]`` parsed in one pass with the numpy path's checks and numbers
    (``navd.io.candump._block_rows``; tests/test_candump.py compares the two). ``buf``: the
    file's bytes as uint8, printable ASCII and newlines (checked by the caller), ``buf[hi - 1]``
    a newline; ``hexval``: ``HEXVAL``. Line k's time, id, 29-bit flag, length, payload's first
    and past-last byte and bus go to ``t[k]`` .. ``chan[k]``, a bus as its index in ``names``
    (``names[0]`` their count, then each one's offset and length). Returns the lines' count;
    -1: a line not of the regular layout (timestamps as wide as the first), -2: > MAX_BUSES buses."""
    # long: one compiled pass over the bytes, a line's fields in their order; numba makes it one loop
    k = 0
    pos = lo
    w = -1
    dot = -1
    p10 = 1.0
    nnames = names[0]
    while pos < hi:
        # the line's two spaces, its '#' and its newline
        s1 = -1
        s2 = -1
        h = -1
        q = pos
        while buf[q] != 10:
            c = buf[q]
            if c == 32:
                if s1 < 0:
                    s1 = q
                elif s2 < 0:
                    s2 = q
                else:
                    return -1
            elif c == 35:
                if h >= 0:
                    return -1
                h = q
            q += 1
        nl = q
        if nl == pos or s2 < 0 or h < s2 or s2 - s1 < 2:
            return -1
        # the timestamp: "(" digits "." digits ")", its width and dot those of the first line
        if w < 0:
            w = s1 - pos
            if w < 4 or w - 3 > 18:
                return -1
            for j in range(pos + 1, s1 - 1):
                if buf[j] == 46:
                    if dot >= 0:
                        return -1
                    dot = j - pos
            if dot < 0 or w - 2 - dot < 1:
                return -1
            for _ in range(w - 2 - dot):
                p10 *= 10.0  # 10**n, exact as a double up to n = 22
        elif s1 - pos != w:
            return -1
        if buf[pos] != 40 or buf[s1 - 1] != 41:
            return -1
        n = 0
        for j in range(pos + 1, s1 - 1):
            c = buf[j]
            if j - pos == dot:
                if c != 46:
                    return -1
            elif c < 48 or c > 57:
                return -1
            else:
                n = n * 10 + (c - 48)
        if n >= 9007199254740992:  # 2**53
            return -1
        t[k] = n / p10
        # the id: 3 hex digits or 8, not the error flag
        id_len = h - s2 - 1
        if id_len != 3 and id_len != 8:
            return -1
        v = 0
        for j in range(s2 + 1, h):
            x = hexval[buf[j]]
            if x < 0:
                return -1
            v = v * 16 + x
        if id_len == 8 and (v & 0x20000000) != 0:
            return -1
        ids[k] = v
        ext[k] = 1 if id_len == 8 else 0
        # the payload: an even number of hex digits, at most 16
        nh = nl - h - 1
        if nh % 2 != 0 or nh > 16:
            return -1
        for j in range(h + 1, nl):
            if hexval[buf[j]] < 0:
                return -1
        dlc[k] = nh // 2
        d0[k] = h + 1
        d1[k] = nl
        # the bus, by its bytes
        cs = s1 + 1
        cl = s2 - cs
        code = -1
        for m in range(nnames):
            if names[2 + 2 * m] == cl:
                ms = names[1 + 2 * m]
                j = 0
                while j < cl and buf[ms + j] == buf[cs + j]:
                    j += 1
                if j == cl:
                    code = m
                    break
        if code < 0:
            if nnames == (len(names) - 1) // 2:
                return -2
            names[1 + 2 * nnames] = cs
            names[2 + 2 * nnames] = cl
            code = nnames
            nnames += 1
        chan[k] = code
        k += 1
        pos = nl + 1
    names[0] = nnames
    return k
