"""navd's state frames packed in one call, compiled where it can be: seven frames a step.

``NavdEncoder`` packs a frame with a packer generated per message (``encoder._make_packer``):
unrolled Python, the fastest form under CPython, and the reference. Compiled (``compiled_pack_frames()``:
numba's JIT, else the module ``navd build-kernels`` built), ``pack_frames`` packs every state
frame of an output step at once: the seven packers' rounding, shifts and 49 CRC lookups in the
interpreter made ``encode_state`` 24 us a step, against 14 so (20,000 steps, quiet host). Same
bytes, clipping and counters (tests/test_canio_encoder_fast.py).

Tables (built by ``NavdEncoder`` from the DBC; little-endian integer signals only, byte 7 the
CRC, as ``encoder``'s docstring lays navd's frames out):

    vals  float64[n]      each signal's physical value, message by message
    sigf  float64[n, 5]   per signal: scale, offset, lo, hi, the value NaN is sent as
    sigi  int64[n, 2]     per signal: shift (its start bit), mask ((1 << length) - 1)
    msgi  int64[m, 5]     per message: first signal, number of signals, counter shift,
                          counter mask, CRC register after the frame id's bytes
    crc   int64[256]      CRC-8/SAE-J1850's table
    counters int64[m]     each message's rolling counter: the one sent, then advanced
    out   uint8[8 m]      the frames' payloads, message by message

and it returns a bit mask of the signals that were clipped (or NaN): bit i for signal i.
"""

from __future__ import annotations

import functools
from typing import Callable

from navd.estimator.backends import compiled

#: ``pack_frames``' argument types for the ahead-of-time build (the tables above)
ARGS = ("float64[::1]", "float64[:, ::1]", "int64[:, ::1]", "int64[:, ::1]", "int64[::1]", "int64[::1]",
        "uint8[::1]")


@functools.cache
def compiled_pack_frames() -> Callable | None:
    """``pack_frames`` compiled (numba's JIT, else the ahead-of-time build's), or None."""
    fn = compiled.jit(pack_frames)
    return fn if fn is not None else compiled.aot("pack_frames")


def pack_frames(vals, sigf, sigi, msgi, crc, counters, out):
    """Pack ``msgi.shape[0]`` frames into ``out`` (see the module docstring); the clip mask.
    Pure, in the subset of Python that numba compiles."""
    clipped = 0
    for m in range(msgi.shape[0]):
        first = msgi[m, 0]
        le = 0
        for s in range(first, first + msgi[m, 1]):
            v = vals[s]
            lo = sigf[s, 2]
            hi = sigf[s, 3]
            if not (lo <= v <= hi):  # NaN fails both comparisons
                if v != v:
                    v = sigf[s, 4]
                elif v < lo:
                    v = lo
                else:
                    v = hi
                clipped |= 1 << s
            # round() rounds half to even, in CPython and numba alike: cantools' rounding
            raw = round((v - sigf[s, 1]) / sigf[s, 0])
            le |= (raw & sigi[s, 1]) << sigi[s, 0]
        c = counters[m]
        le |= (c & msgi[m, 3]) << msgi[m, 2]
        counters[m] = (c + 1) & 0xF
        # bytes 0..6, then the CRC over them (continuing the register after the id) in byte 7:
        # whatever a signal put in byte 7 gives way to it, as in the generated packers
        r = msgi[m, 4]
        base = 8 * m
        for k in range(7):
            b = (le >> (8 * k)) & 0xFF
            out[base + k] = b
            r = crc[r ^ b]
        out[base + 7] = r ^ 0xFF
    return clipped
