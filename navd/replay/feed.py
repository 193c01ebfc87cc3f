"""The replay's loop: recorded frames and fixes through a ``Pipeline``, each step's records to the log.

Order: a frame arrives at its receive time, a fix at its arrival; on a tie the frame goes first
(``navd.replay.inputs.merge``'s order, inlined: a generator's yield per frame was 6 % of the
loop). The log (a ``navd.log.records.LogSink``) is told the received frames by index
(``received``) before each step's records, as the daemon writes a frame's record before its
step's. Time-ordered rows (a candump file almost always is) take the bulk path: the runs of
frames of ids navd does not read go to ``Pipeline.skip``, the others one by one to ``on_data``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from navd.app.pipeline import NO_ID, NO_OUTPUTS, Outputs, Pipeline
from navd.io.candump import CanRows
from navd.log.records import LogSink

#: events between two calls of the progress callback
STEP = 4096


def data_of(row: tuple) -> tuple[float, int, bool, bytes]:
    """``Pipeline.on_data``'s arguments for a ``CanRow`` (a remote or error frame: no data)."""
    t, can_id, extended, _, data, _, error, remote = row
    if error or remote:
        return t, NO_ID, False, b""
    return t, can_id, extended, bytes.fromhex(data)


class Feed:
    """One replay: its pipeline, its log (or None) and the rows the log takes the received
    frames from, the fixes (arrival, fix, raw) still to come, and the counts of its outputs."""

    def __init__(self, pipe: Pipeline, log: LogSink | None, rows: Sequence[tuple], fixes: list,
                 total: int, progress: Callable[[int, int], None] | None,
                 on_state: Callable[[dict], None] | None):
        self.pipe, self.log, self.rows = pipe, log, rows
        self.fixes, self.fi = fixes, 0
        self.t_fix = fixes[0][0] if fixes else math.inf
        self.total, self.progress, self.on_state = total, progress, on_state
        self.done = self.states = self.raised = 0
        self.dist, self.last_t, self.last_v = 0.0, None, 0.0
        self.alert_changes: list = []  # (t, name, active)

    def outputs(self, o: Outputs, k: int) -> None:
        """A step's outputs, ``k`` the frames received by its end: its records to the log after
        them, its state and alert changes counted."""
        if o.records and self.log is not None:
            self.log.received(self.rows, k)
            self.log.write(o.records)
        st = o.state
        if st is None:
            return
        self.states += 1
        t, v = st["t"], st["speed"]
        if self.last_t is not None and math.isfinite(v):
            self.dist += 0.5 * (v + self.last_v) * (t - self.last_t)
        self.last_t, self.last_v = t, (v if math.isfinite(v) else 0.0)
        for name, active, _ in o.alert_changes:
            self.alert_changes.append((t, name, active))
            self.raised += bool(active)
        if self.on_state is not None:
            self.on_state(st)

    def fixes_before(self, t: float | None, k: int) -> None:
        """Feed the fixes arriving strictly before ``t`` (called only when one does), ``k``
        frames received; ``t`` None: all that are left, whatever their arrival (NaN too)."""
        fixes, on_fix, progress = self.fixes, self.pipe.on_fix, self.progress
        nfix = len(fixes)
        while self.fi < nfix and (t is None or self.t_fix < t):
            fx = fixes[self.fi]
            self.outputs(on_fix(fx[1], fx[2], fx[0]), k)
            self.fi += 1
            self.t_fix = fixes[self.fi][0] if self.fi < nfix else math.inf
            self.done += 1
            if progress is not None and self.done % STEP == 0:
                progress(self.done, self.total)

    def each(self, frames: Sequence[Any], rows: bool) -> None:
        """Every frame one call each (``can.Message`` objects, or ``CanRow`` tuples: ``rows``)."""
        on_frame, on_data, progress = self.pipe.on_frame, self.pipe.on_data, self.progress
        for k, ev in enumerate(frames):
            t = ev[0] if rows else ev.timestamp
            if self.t_fix < t:
                self.fixes_before(t, k)
            o = on_data(*data_of(ev)) if rows else on_frame(ev)
            if o is not NO_OUTPUTS:
                self.outputs(o, k + 1)
            self.done += 1
            if progress is not None and self.done % STEP == 0:
                progress(self.done, self.total)

    def bulk(self, frames: Sequence[tuple], times: Sequence[float]) -> None:
        """Rows in time order: between two frames of an id navd reads (or a remote or error
        frame), the ignored ones go to ``Pipeline.skip`` by runs, each run up to the next fix's
        arrival (a frame at its time goes first) or output deadline."""
        pipe, progress = self.pipe, self.progress
        n = len(frames)
        wanted = pipe.decoder.wanted_ids
        if isinstance(frames, CanRows):  # regular rows are data frames: no error or remote flag
            at = np.flatnonzero(np.isin(frames.ids, np.array(sorted(wanted), dtype=np.int64)))
            data = frames.data_rows(at)  # (t, id, extended, payload) of each, in one pass
            marks = at.tolist()
        else:
            data = None
            marks = [k for k, r in enumerate(frames) if r[1] in wanted or r[6] or r[7]]
        marks.append(n)
        skip, on_data, bisect_right = pipe.skip, pipe.on_data, bisect.bisect_right
        i = 0
        for m, w in enumerate(marks):
            while i < w:  # the ignored frames before the next wanted one
                if self.t_fix < times[i]:
                    self.fixes_before(times[i], i)
                j = w if self.t_fix >= times[w - 1] else bisect_right(times, self.t_fix, i, w)
                k = skip(times, i, j)
                if k < j:  # the first frame at or past an output deadline (its id is not read)
                    o = on_data(times[k], NO_ID, False, b"")
                    if o is not NO_OUTPUTS:
                        self.outputs(o, k + 1)
                    k += 1
                if progress is not None and (self.done + k - i) // STEP != self.done // STEP:
                    progress(self.done + k - i, self.total)
                self.done += k - i
                i = k
            if w < n:
                if self.t_fix < times[w]:
                    self.fixes_before(times[w], w)
                o = on_data(*data[m]) if data is not None else on_data(*data_of(frames[w]))
                if o is not NO_OUTPUTS:
                    self.outputs(o, w + 1)
                i = w + 1
                self.done += 1
                if progress is not None and self.done % STEP == 0:
                    progress(self.done, self.total)
