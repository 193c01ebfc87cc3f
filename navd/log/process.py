"""A ``NavLog`` written by a process of its own: the replay's log on the machine's second core.

    log = LogProcess.start(NavLog(out, ...), inherit=rows) or NavLog(...)   # None: no fork here
    log.received(rows, k); log.write(out.records) ...                       # a LogSink, as NavLog
    log.close()                                 # the file is whole when this returns

The records go to the child in batches, pickled, through a pipe; the child writes them, in the
same order, to the ``NavLog`` it inherited by ``fork()``, so the file is byte for byte the
in-process log's (tests/test_mcaplog_process.py). Why: the log (JSON of every message, zstd, the
MCAP records) took 0.26 s of the RAV4 replay's 0.82 s, and the GIL keeps it from overlapping the
replay in one interpreter; handing the records over costs a tenth of writing them. The child
inherits the ``NavLog`` (built but not yet writing) and the CAN log's rows (``inherit``: the
received frames go by index), and sends nothing back but its word at the end. Its pages are the
parent's until either writes them (RAV4: parent 199 MB peak RSS, child 130 MB, mostly shared).

Errors: the child's first error stops it; it finishes the file with what it had, and the parent
raises ``LogError`` at its next batch or at ``close()``; a child killed is a ``LogError`` naming
the file; a parent gone leaves the child an end of file: it finishes the file with what came.
SIGINT is the parent's (it closes the log in order). No process (``start`` returns None) without
``fork``, in a daemonic process (``replay_dir --jobs``' workers), or with another thread running
(a fork copies the locks it may hold); numpy's BLAS threads are not copied: the child never uses BLAS.
"""

from __future__ import annotations

import dataclasses
import gc
import multiprocessing
import os
import pickle
import signal
import threading
import time
from typing import Any, Iterable, Sequence

import numpy as np

from navd.errors import LogError
from navd.estimator.inputs import GnssFix
from navd.log.canframes import frame_fields, row_of_fields, rx_fields
from navd.log.records import Record, update_record
from navd.log.writer import NavLog

#: calls per batch: a batch is pickled and sent when it holds this many (the RAV4 replay
#: makes 12,700 calls: 64 batches; the child then lags the replay by at most one, and what it
#: has left at the end, the replay's wait, is a sixty-fourth of its work)
BATCH_CALLS = 200

# what crosses the pipe beside the records that go as they are: the received rows (inherited,
# or sent) and how far they were received; the records whose objects pickle slowly, as fields
_SOURCE, _ROWS, _UPTO = "_source", "_rows", "_upto"
_STATE = "_state"  # state(dict(zip(keys, values))), keys those of the last given when None
_TX = "_tx"  # can_tx of the frame_fields of the frames sent
_RX = "_rx"  # can_rx of a received frame's rx_fields
_FIX = "_fix"  # gnss_fix(GnssFix(*fields), raw)
_UPDATE = "_update"  # diagnostics(t, update_record(...)) of an update's fields, arrays as lists
_TX_OF = "_tx_of"  # can_tx_of, its state and status _LAST when they are the last state and status written
_LAST = "_last"
_FLUSH, _FLAGS, _CLOSE = "_flush", "_flags", "_close"
_FIX_FIELDS = tuple(f.name for f in dataclasses.fields(GnssFix))


class LogProcess:
    """A ``LogSink`` whose ``NavLog`` a child process writes (see the module docstring)."""

    def __init__(self, log: NavLog, conn: Any, proc: Any, inherit: Sequence | None):
        self._name = str(log._single or log.directory)
        self._conn = conn
        self._proc = proc
        self._inherit = inherit
        self._calls: list[tuple[str, tuple]] = []
        self._rows: Sequence | None = None
        self._mark = self._sent_mark = 0
        self._state_keys: tuple = ()
        self._state: Any = None  # the last state and status records' objects
        self._status: Any = None
        self._closed = False
        # how each record kind crosses the pipe when not as it is (see the constants)
        self._packers = {"state": self._pack_state, "status": self._pack_status, "can_tx_of": self._pack_tx_of,
                         "gnss_fix": _pack_fix, "update_diagnostics": _pack_update, "can_tx": _pack_tx,
                         "can_rx": _pack_rx}
        #: after close(): the child's counts (NavLog's messages, dropped, dropped_frames,
        #: flushed_messages, files, disk_full) and its CPU time, s
        self.summary: dict[str, Any] = {}

    @classmethod
    def start(cls, log: NavLog, *, inherit: Sequence | None = None) -> LogProcess | None:
        """A child process that will write ``log`` (a ``NavLog`` that has written nothing yet),
        or None where one cannot run (see the module docstring). ``inherit``: the rows of the
        CAN log, for ``received`` to name without sending them."""
        if not hasattr(os, "fork") or "fork" not in multiprocessing.get_all_start_methods():
            return None
        if multiprocessing.current_process().daemon or threading.active_count() > 1:
            return None
        if log.messages or log.files:
            raise LogError(f"{log._single or log.directory}: a log process takes a NavLog that has written nothing")
        ctx = multiprocessing.get_context("fork")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_serve, args=(child, parent, log, inherit), name="navd-log", daemon=True)
        # the child reads the inherited objects but never frees them: with the collector's
        # objects frozen, its passes do not touch (and so copy) their pages
        gc.freeze()
        try:
            proc.start()
        finally:
            gc.unfreeze()
        child.close()
        return cls(log, parent, proc, inherit)

    # ---- the LogSink ------------------------------------------------------------------------
    def write(self, records: Iterable[Record]) -> None:
        calls = self._calls
        if self._closed:
            raise LogError(f"{self._name}: message after close()")
        if self._mark != self._sent_mark:  # frames received before these records
            self._sent_mark = self._mark
            calls.append((_UPTO, (self._mark,)))
        packers = self._packers
        for rec in records:
            pack = packers.get(rec[0])
            calls.append(rec if pack is None else pack(rec[1]))
        if len(calls) >= BATCH_CALLS:
            self._send()

    def received(self, rows: Sequence[tuple], upto: int) -> None:
        if rows is not self._rows:  # after the last rows' mark
            self._call(_SOURCE, ()) if rows is self._inherit else self._call(_ROWS, (list(rows),))
            self._rows = rows
            self._mark = self._sent_mark = 0
        self._mark = upto

    def _call(self, name: str, args: tuple) -> None:
        self.write(((name, args),))

    def _pack_state(self, args: tuple) -> tuple:
        # the keys, the same at every output step, go once: a dict's pickle repeats each key
        est = self._state = args[0]
        keys = tuple(est)
        if keys == self._state_keys:
            return (_STATE, (None, tuple(est.values())))
        self._state_keys = keys
        return (_STATE, (keys, tuple(est.values())))

    def _pack_status(self, args: tuple) -> tuple:
        self._status = args[1]
        return ("status", args)

    def _pack_tx_of(self, args: tuple) -> tuple:
        # the frames' state and status are those just written (the records of the same step):
        # sent once
        state, alerts, t, status = args
        return (_TX_OF, (_LAST if state is self._state and state is not None else state, alerts, t,
                         _LAST if status is self._status and status is not None else status))

    def flush(self) -> None:
        """NavLog's ``flush()`` in the child (the CAN batches written, the chunk ended)."""
        self._call(_FLUSH, ())
        self._send()

    def flags(self) -> dict[str, Any]:
        """NavLog's ``flags()`` as the child has them after every call made so far (a round trip)."""
        self._call(_FLAGS, ())
        self._send()
        return self._reply(_FLAGS)

    def close(self) -> None:
        """Every call made goes to the child, which finishes the file; returns when it has."""
        if self._closed:
            return
        try:
            self._call(_CLOSE, ())
            self._send()
            self.summary = self._reply(_CLOSE)
        finally:
            self._closed = True
            self._conn.close()
            self._proc.join(10.0)
            if self._proc.is_alive():  # pragma: no cover - a child that hangs
                self._proc.kill()
                self._proc.join()

    def __enter__(self) -> LogProcess:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- the pipe ---------------------------------------------------------------------------------
    def _send(self) -> None:
        calls, self._calls = self._calls, []
        if self._conn.poll():  # the child has spoken before its time: an error
            self._reply(None)
        try:
            self._conn.send_bytes(_pack(calls))
        except (BrokenPipeError, ConnectionResetError) as exc:
            self._closed = True
            raise LogError(f"{self._name}: the log process died (exit code {self._exitcode()})") from exc

    def _reply(self, want: str | None) -> Any:
        try:
            kind, body = self._conn.recv()
        except (EOFError, ConnectionResetError) as exc:
            self._closed = True
            raise LogError(f"{self._name}: the log process died (exit code {self._exitcode()})") from exc
        if kind == "error":
            self._closed = True
            raise LogError(f"{self._name}: the log process failed: {body}")
        if kind != want:  # pragma: no cover - a protocol error: a bug
            raise LogError(f"{self._name}: the log process answered {kind!r} to {want!r}")
        return body

    def _exitcode(self) -> Any:
        self._proc.join(1.0)
        return self._proc.exitcode


def _listed(v: Any) -> list:
    """An array's numbers as a list (what crosses the pipe fastest)."""
    return v.tolist() if isinstance(v, np.ndarray) else list(v)


def _pack(calls: list) -> bytes:
    """The batch's bytes. Pickle, not marshal, which is a third faster but takes a float's
    subclass for a float (numpy's float64): the child's log would then see other types than
    the caller gave, and may write other bytes."""
    return pickle.dumps(calls, protocol=pickle.HIGHEST_PROTOCOL)


def _unpack(blob: bytes) -> list:
    return pickle.loads(blob)


def _pack_fix(args: tuple) -> tuple:
    fix, raw = args
    if type(fix) is GnssFix:
        return (_FIX, (tuple(getattr(fix, f) for f in _FIX_FIELDS), raw))
    return ("gnss_fix", args)


def _pack_update(args: tuple) -> tuple:
    u = args[0]
    return (_UPDATE, (u.t, u.kind, u.verdict, u.nis, u.gate, _listed(u.innovation), _listed(u.S_diag)))


def _pack_tx(args: tuple) -> tuple:
    return (_TX, (list(map(frame_fields, args[0])),))


def _pack_rx(args: tuple) -> tuple:
    return (_RX, (rx_fields(args[0]),))


def _serve(conn: Any, parents: Any, log: NavLog, inherit: Sequence | None) -> None:
    """The child: the calls, on ``log``, until close (or the parent's end)."""
    # long: one dispatch over what crosses the pipe, the frequent first; split, it is a call more per record
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parents.close()  # the fork's copy of the parent's end: else the pipe never ends here
    keys: tuple = ()
    state: Any = None
    status: Any = None
    rows: Sequence = ()
    write = log.write
    try:
        while True:
            try:
                calls = _unpack(conn.recv_bytes())
            except EOFError:  # the parent is gone: the file ends with what came
                log.close()
                return
            for name, args in calls:
                if name == _STATE:
                    if args[0] is not None:
                        keys = args[0]
                    state = dict(zip(keys, args[1]))
                    log.state(state)
                elif name == "status":
                    status = args[1]
                    log.status(*args)
                elif name == _TX_OF:
                    st, alerts, t, stat = args
                    log.can_tx_of(state if isinstance(st, str) else st, alerts, t,
                                  status if isinstance(stat, str) else stat)
                elif name == _UPTO:
                    log.received(rows, args[0])
                elif name == _TX:
                    log._can.tx_rows([row_of_fields(f) for f in args[0]])
                elif name == _RX:
                    log.can_rx_fields(args[0])
                elif name == _UPDATE:
                    log.diagnostics(args[0], update_record(*args[1:]))
                elif name == _FIX:
                    log.gnss_fix(GnssFix(*args[0]), args[1])
                elif name in (_SOURCE, _ROWS):
                    rows = inherit if name == _SOURCE else args[0]  # type: ignore[assignment]
                    log.received(rows, 0)
                elif name == _FLUSH:
                    log.flush()
                elif name == _FLAGS:
                    conn.send((_FLAGS, log.flags()))
                elif name == _CLOSE:
                    log.close()
                    conn.send((_CLOSE, {
                        "messages": log.messages, "dropped": log.dropped, "dropped_frames": log.dropped_frames,
                        "flushed_messages": log.flushed_messages, "files": [str(p) for p in log.files],
                        "disk_full": log.disk_full, "cpu_s": time.process_time()}))
                    return
                else:  # a record as it is
                    write(((name, args),))
    except BaseException as exc:  # noqa: BLE001 - said to the parent, whatever it is
        try:
            log.close()
        except BaseException:  # noqa: BLE001 - the first error is the one to tell
            pass
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except OSError:
            pass


__all__ = ["LogProcess", "BATCH_CALLS"]
