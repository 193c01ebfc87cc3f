"""CAN frames in the log: the rows of received and sent frames, and their columnar batches.

Measured (tests/test_mcaplog_perf.py): a message per frame costs ~4 us in mcap's writer alone,
no room at 100x real time on the RAV4 bus (2,260 frames/s). So a navd.CanFrameBatch holds the
frames within ``batch_s`` of its first frame, at most ``batch_max``, as columns: frame i is
``{key: batch[key][i]}`` for ``CAN_KEYS``, each with its own receive time; its log time is its
first frame's (``navd.log.reader.iter_can_frames`` reads them back).
"""

from __future__ import annotations

import bisect
import operator
from collections.abc import Mapping, Sequence
from typing import Any, Callable

from navd.io.candump import CanRows
from navd.log.records import CAN_KEYS, dumps, jsonable, to_ns


def step_frames(encoder: Any, state: Mapping | None, alerts: Mapping | None, t: float,
                status: Mapping | None) -> list:
    """An output step's frames as ``encoder`` (a ``navd.io.can.encoder.NavdEncoder``) makes
    them: the state's, the alerts', the status' (each None when not due), in this order. The
    pipeline's way, and a log's for a ``can_tx_of`` record (the same calls, the same frames)."""
    frames: list = []
    if state is not None:
        frames.extend(encoder.encode_state(state))
    if alerts is not None:
        frames.extend(encoder.encode_alerts(alerts, t))
    if status is not None:
        frames.extend(encoder.encode_status(status, t))
    return frames


def rx_fields(msg: Any) -> tuple:
    """A received ``can.Message``'s fields in ``CAN_KEYS`` order, as they are, the payload as
    hex (the /can/rx batch takes them so; one message per frame takes ``row_of_fields`` of
    them)."""
    return (msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.dlc, msg.data.hex(),
            msg.channel, msg.is_error_frame, msg.is_remote_frame)


#: a ``can.Message``'s fields in ``CAN_KEYS`` order, as they are (the payload a bytearray), in
#: one C call: what the log process is sent of a frame navd sent (``row_of_fields`` makes the
#: row of them)
frame_fields = operator.attrgetter("timestamp", "arbitration_id", "is_extended_id", "dlc", "data", "channel",
                                   "is_error_frame", "is_remote_frame")


def row_of_fields(f: tuple) -> tuple:
    """``frame_row`` of the message whose ``frame_fields`` (or ``rx_fields``: the payload
    already hex) are ``f``."""
    t, i, e, d, data, ch, err, rem = f
    if type(data) is not str:
        data = data.hex() if type(data) in (bytes, bytearray) else bytes(data).hex()
    return (float(t), int(i), bool(e), int(d), data, ch if ch is None or isinstance(ch, (str, int)) else None,
            bool(err), bool(rem))


def frame_row(msg: Any) -> tuple:
    """``row_of_fields(frame_fields(msg))``, written out: the in-process log's path for each
    frame navd sends (0.69 us against 0.85)."""
    # a can.Message's data is a bytearray: its hex() needs no bytes() copy; a channel is most
    # often None, checked before the isinstance (a frame costs 0.37 us so, against 0.72)
    d, ch = msg.data, msg.channel
    return (float(msg.timestamp), int(msg.arbitration_id), bool(msg.is_extended_id), int(msg.dlc),
            d.hex() if type(d) is bytearray else bytes(d).hex(),
            ch if ch is None or isinstance(ch, (str, int)) else None,
            bool(msg.is_error_frame), bool(msg.is_remote_frame))


class _Batch:
    """CAN frames waiting to be written as one navd.CanFrameBatch message: ``rows`` (tuples in
    ``CAN_KEYS`` order), or, while every frame of it is one run ``src[lo:hi]`` of a
    ``navd.io.candump.CanRows``, that span (then its columns are the message's, sliced)."""

    __slots__ = ("topic", "t0", "rows", "src", "lo", "hi")

    def __init__(self, topic: str):
        self.topic = topic
        self.t0 = 0.0
        self.rows: list[tuple] = []
        self.src: CanRows | None = None
        self.lo = self.hi = 0

    def __len__(self) -> int:
        return self.hi - self.lo if self.src is not None else len(self.rows)

    def unspan(self) -> None:
        """The span as row tuples, for a frame that is not of it to follow."""
        if self.src is not None:
            self.rows = self.src[self.lo:self.hi]
            self.src = None

    def columns(self) -> tuple[int, list]:
        """(frames, their columns in CAN_KEYS order), and the batch empty again."""
        if self.src is not None:
            src, lo, hi, self.src = self.src, self.lo, self.hi, None
            return hi - lo, src.span(lo, hi)
        rows, self.rows = self.rows, []
        return len(rows), list(zip(*rows))


class CanBatches:
    """Received and sent frames as MCAP messages (see the module docstring), handed to
    ``add(topic, t_ns, data, frames)``; ``per_frame``: one navd.CanFrame message per frame."""

    def __init__(self, add: Callable[[str, int, bytes, int], None], per_frame: bool, batch_s: float,
                 batch_max: int):
        self._add = add
        self.per_frame = per_frame
        self._batch_s = float(batch_s)
        self._batch_max = int(batch_max)
        self._rx = _Batch("/can/rx")
        self._tx = _Batch("/can/tx")
        # received(): the rows received frames are taken from by index; rows[done:mark]
        # received but not yet in the /can/rx batch (``take`` puts them there)
        self._src_rows: Sequence[tuple] = ()
        self._src_times: Sequence[float] = ()
        self._src_sorted = True
        self.done = self.mark = 0

    def received(self, rows: Sequence[tuple], upto: int) -> None:
        """``LogSink.received``: one store, the rows join their batches at ``take``, in one
        pass (found by bisection), as one call per frame would have batched them."""
        if rows is not self._src_rows:
            self.take()
            self._src_rows = rows
            if isinstance(rows, CanRows):
                self._src_times, self._src_sorted = rows.times, rows.in_time_order()
            else:
                times = [r[0] for r in rows]
                self._src_times, self._src_sorted = times, all(a <= b for a, b in zip(times, times[1:]))
            self.done = 0
        self.mark = upto

    def take(self) -> None:
        """The received rows not yet batched go to their batches, now."""
        i, j = self.done, self.mark
        if j > i:
            self.done = j  # first: the batches' own messages come back through add
            if self._src_sorted and not self.per_frame:
                self._rx_span(self._src_rows, self._src_times, i, j)
            else:
                for k in range(i, j):
                    self.rx_row(self._src_rows[k])

    def rx_row(self, row: tuple) -> None:
        """One received frame's row (``CAN_KEYS`` order) into the /can/rx batch, which is
        written first when the row would take it past its time span or size."""
        if self.per_frame:
            self._frame("/can/rx", row_of_fields(row))
            return
        b = self._rx
        t = row[0]
        if b and (t - b.t0 >= self._batch_s or len(b) >= self._batch_max):
            self.flush_batch(b)
        if not b:
            b.t0 = t
        b.unspan()
        b.rows.append(row)

    def _rx_span(self, rows: Sequence[tuple], times: Sequence[float], i: int, j: int) -> None:
        """``rx_row`` of each of ``rows[i:j]`` (times not decreasing): the same batches."""
        b = self._rx
        bs, bmax = self._batch_s, self._batch_max
        columns = isinstance(rows, CanRows)
        while i < j:
            t = times[i]
            if b and (t - b.t0 >= bs or len(b) >= bmax):
                self.flush_batch(b)
            if not b:
                b.t0 = t
            t0 = b.t0
            # rows i+1.. join while t - t0 < bs and the batch has room (t - t0 rises with t)
            lim = min(j, i + bmax - len(b))
            if lim > i + 1 and times[lim - 1] - t0 >= bs:
                e = bisect.bisect_left(times, True, i + 1, lim, key=lambda tt: tt - t0 >= bs)
            else:  # all of them (most calls: a few frames between two wanted ones)
                e = lim
            if columns and not b:  # a span of the reader's columns (no row tuples)
                b.src, b.lo, b.hi = rows, i, e  # type: ignore[assignment]
            elif columns and b.src is rows and b.hi == i:
                b.hi = e
            else:
                b.unspan()
                b.rows.extend(rows[i:e])
            i = e

    def tx_rows(self, rows: Sequence[tuple]) -> None:
        """Sent frames' rows (``frame_row``), in order, into the /can/tx batch."""
        if self.per_frame:
            for row in rows:
                self._frame("/can/tx", row)
            return
        b = self._tx
        bs, bmax = self._batch_s, self._batch_max
        for row in rows:
            t = row[0]
            if b.rows and (t - b.t0 >= bs or len(b.rows) >= bmax):
                self.flush_batch(b)
            if not b.rows:
                b.t0 = t
            b.rows.append(row)

    def flush(self) -> None:
        """Every frame waiting, in its message."""
        self.take()
        self.flush_batch(self._rx)
        self.flush_batch(self._tx)

    def _frame(self, topic: str, row: tuple) -> None:
        """One frame's row (``CAN_KEYS`` order) as a message of its own (``per_frame``)."""
        self._add(topic, to_ns(row[0]), dumps(dict(zip(CAN_KEYS, row))), 1)

    def flush_batch(self, b: _Batch) -> None:
        if not b:
            return
        n, cols = b.columns()
        body: dict[str, Any] = {"n": n}
        for k, col in zip(CAN_KEYS, cols):
            body[k] = col
        # a bus is named by a str (or an int index); check the few distinct values, not each frame
        if not all(c is None or isinstance(c, (str, int)) for c in set(body["channel"])):
            body["channel"] = [c if c is None or isinstance(c, (str, int)) else str(c) for c in body["channel"]]
        try:
            # json's C encoder: a hand-written column join measured no faster (0.96 us/frame
            # both, 200-frame batches): the cost is float repr of the epoch times (0.7 us)
            data = dumps(body)
        except ValueError:  # a NaN timestamp: rare, so pay for the slow path only then
            body["t"] = [jsonable(t) for t in body["t"]]
            data = dumps(body)
        self._add(b.topic, to_ns(b.t0), data, n)
