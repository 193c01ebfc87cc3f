"""The times of a replay's input streams, screened before they are fed.

One absurd time must not steer a replay: a candump line with one digit changed (+1e8 s), an
RMC dated a year ahead, a ``/can/rx`` batch stamped in the future made the estimator integrate
the gap step by step (a +1e6 s line cost 28 s; +1e8 s hung). A stream (the CAN frames, the
GNSS fixes) is taken in the order it was recorded, and its times are cut into segments where
one time is more than ``jump_s`` from the one before. A segment is an outlier, dropped and
counted as ``absurd``,

* when the stream comes back after it to where it was before it (an excursion: the time after
  it within ``jump_s`` of the time before it, plus the excursion's own span), or
* when it does not stay: it spans less than ``stay_s`` and holds fewer samples than the
  segment it jumped from (at the start of the stream: the one that follows it).

A jump that stays (a log of two drives, a clock stepped and left there) is kept and counted as
a ``jump``. Of what is kept, a time earlier than the one before it is ``out_of_order`` (fed:
the estimator re-applies or drops late inputs, as live); when most of a stream goes backwards
it is ``reversed`` (a file sorted backwards), which the replay says. A NaN or infinite time is
``non_finite`` and dropped. A stream in order, without a gap over ``jump_s``, is all kept and
costs one pass of numpy (about 1 ms for the 135,468 frames of the RAV4 log).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: s: the largest step between two consecutive times of a stream that is not a jump. CAN
#: frames of a running car come every few ms (the RAV4's largest gap is 16 ms, the
#: simulator's 6 ms); fixes every 0.1-1 s, a receiver in a tunnel reports at least its
#: no-fix sentences (the simulator's largest gap, through its 15 s outage, is 0.1 s)
JUMP_S = {"can": 1.0, "gnss": 5.0}
#: s: a segment after a jump that spans less than this did not stay there
STAY_S = 2.0
#: segments looked at for the stream's return after a jump
LOOK_AHEAD = 16

#: a sample's verdict
KEPT, NON_FINITE, ABSURD = 0, 1, 2


@dataclass
class TimeScreen:
    """What the screen found in one stream (``kind``: "can" or "gnss"); counts of samples."""

    kind: str
    n: int = 0
    non_finite: int = 0
    absurd: int = 0
    out_of_order: int = 0
    jumps: int = 0
    #: s: the largest kept jump, by its size, with its sign (0 when none)
    largest_jump_s: float = 0.0
    #: the first sample dropped as absurd: its index in the stream and its time (None when none)
    first_absurd: tuple[int, float] | None = None

    @property
    def dropped(self) -> int:
        return self.non_finite + self.absurd

    @property
    def reversed(self) -> bool:
        """Most of the kept times go backwards: the stream runs in reverse time order."""
        kept = self.n - self.dropped
        return kept > 2 and 2 * self.out_of_order > kept - 1

    @property
    def clean(self) -> bool:
        return not (self.dropped or self.out_of_order or self.jumps)

    def describe(self, unit: str) -> str | None:
        """One line for the replay's summary (``unit``: "frames", "fixes"), None when clean."""
        if self.clean:
            return None
        parts = []
        if self.non_finite:
            parts.append(f"{self.non_finite} with a NaN or infinite time dropped")
        if self.absurd:
            where = ""
            if self.first_absurd is not None:
                verb = "received" if self.kind == "can" else "arriving"
                where = f", the first #{self.first_absurd[0] + 1} {verb} at {_fmt_t(self.first_absurd[1])}"
            parts.append(f"{self.absurd} with an absurd time dropped{where}")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} out of time order")
        if self.jumps:
            parts.append(f"{self.jumps} time jump{'s' if self.jumps > 1 else ''} over {JUMP_S[self.kind]:g} s kept "
                         f"(largest {self.largest_jump_s:+.6g} s)")
        text = f"{self.kind}: {self.n} {unit}: " + ", ".join(parts)
        if self.reversed:
            text += f"; the {unit} run BACKWARDS in time (a file in reverse order?): few of them can be used"
        return text


def _fmt_t(t: float) -> str:
    return f"t={t:.6f}" if abs(t) < 1e12 else f"t={t:.6g}"


def verdicts(times: Sequence[float] | np.ndarray, jump_s: float, stay_s: float = STAY_S) -> np.ndarray | None:
    """Each time's verdict (``KEPT``, ``NON_FINITE``, ``ABSURD``) as an int8 array, or None
    when every time is kept and in order without a jump (the common case, one numpy pass)."""
    # long: the verdicts' numpy passes in order, each reading the one before
    t = np.asarray(times, dtype=np.float64)
    if len(t) == 0:
        return None
    d = np.diff(t)
    if bool(np.isfinite(t).all()) and (len(d) == 0 or (d.min() >= 0.0 and d.max() <= jump_s)):
        return None
    out = np.zeros(len(t), dtype=np.int8)
    fin = np.isfinite(t)
    out[~fin] = NON_FINITE
    idx = np.flatnonzero(fin)
    tt = t[idx]
    if len(tt) < 2:
        return out
    cuts = (np.flatnonzero(np.abs(np.diff(tt)) > jump_s) + 1).tolist()
    edges = [0, *cuts, len(tt)]
    segs = list(zip(edges[:-1], edges[1:]))  # [a, b) in tt
    if len(segs) == 1:
        return out
    first = [float(tt[a]) for a, _ in segs]
    last = [float(tt[b - 1]) for _, b in segs]
    span = [float(tt[a:b].max() - tt[a:b].min()) for a, b in segs]
    count = [b - a for a, b in segs]
    drop = [False] * len(segs)

    def stays(k: int, other: int) -> bool:
        return span[k] >= stay_s or count[k] >= count[other]

    # the start: a short first segment before a jump is an outlier (the ones after it decide)
    s0 = 0
    while s0 + 1 < len(segs) and not stays(s0, s0 + 1):
        drop[s0] = True
        s0 += 1
    ref = s0
    k = s0 + 1
    while k < len(segs):
        gap = first[k] - last[ref]
        if -jump_s <= gap <= jump_s:  # back where the stream was (after an excursion)
            ref = k
            k += 1
            continue
        # does the stream come back after k (an excursion: segments k..m-1)?
        away = 0.0
        back = None
        for m in range(k + 1, min(len(segs), k + 1 + LOOK_AHEAD)):
            away += span[m - 1]
            if -jump_s <= first[m] - last[ref] <= jump_s + away:
                back = m
                break
        if back is not None:
            for j in range(k, back):
                drop[j] = True
            ref = back
            k = back + 1
        elif stays(k, ref):  # a jump that stays
            ref = k
            k += 1
        else:
            drop[k] = True
            k += 1
    for s, (a, b) in enumerate(segs):
        if drop[s]:
            out[idx[a:b]] = ABSURD
    return out


def summarize(kind: str, times: Sequence[float] | np.ndarray, verdict: np.ndarray | None) -> TimeScreen:
    """The ``TimeScreen`` of a stream's ``times`` given their ``verdicts``."""
    n = len(times)
    res = TimeScreen(kind=kind, n=n)
    if verdict is None:
        return res
    t = np.asarray(times, dtype=np.float64)
    res.non_finite = int(np.count_nonzero(verdict == NON_FINITE))
    res.absurd = int(np.count_nonzero(verdict == ABSURD))
    bad = np.flatnonzero(verdict == ABSURD)
    if len(bad):
        res.first_absurd = (int(bad[0]), float(t[bad[0]]))
    kept = t[verdict == KEPT]
    d = np.diff(kept)
    jump = np.abs(d) > JUMP_S[kind]
    res.jumps = int(np.count_nonzero(jump))
    res.out_of_order = int(np.count_nonzero((d < 0) & ~jump))
    if res.jumps:
        dj = d[jump]
        res.largest_jump_s = float(dj[np.argmax(np.abs(dj))])
    return res


def screen(kind: str, times: Sequence[float] | np.ndarray,
           flags: np.ndarray | None = None) -> tuple[np.ndarray | None, TimeScreen]:
    """(indices of the samples to keep, or None for all of them; the ``TimeScreen``).
    ``flags``: verdicts the caller found itself (``NON_FINITE``, ``ABSURD``; a fix's time of
    validity far after its arrival), combined with the screen's."""
    v = verdicts(times, JUMP_S[kind])
    if flags is not None and flags.any():
        v = flags.astype(np.int8) if v is None else np.maximum(v, flags.astype(np.int8))
    res = summarize(kind, times, v)
    return (None if v is None or not res.dropped else np.flatnonzero(v == KEPT)), res


__all__ = ["JUMP_S", "STAY_S", "KEPT", "NON_FINITE", "ABSURD", "TimeScreen", "verdicts", "summarize", "screen"]
