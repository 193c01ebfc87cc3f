"""A ``NavLog`` written by a process of its own: the replay's log on the machine's second core.

    log = NavLog(out, ...)                      # checked and built here, as always
    pipe = Pipeline(config, log=log, ...)
    log = pipe.log = LogProcess.start(log, inherit=(rows, times), encoder=pipe.encoder) or log
    ... pipe.on_row(k) ...
    log.close()                                 # the file is whole when this returns

``LogProcess`` has the calls of ``NavLog`` that ``Pipeline`` makes. Each call is recorded (its
name and arguments) and the records go to the child in batches, pickled, through a pipe; the
child makes the same calls, in the same order, on the ``NavLog`` it inherited by ``fork()``,
so the file is byte for byte the file of the in-process log (tests/test_mcaplog_process.py).

Why: a replay's log (JSON of every message, zstd, the MCAP records) took 0.26 s of the RAV4
replay's 0.82 s, a third; the replay's own work cannot overlap it in one interpreter (the
GIL), and the goal is 100 times real time, 0.6 s. Handing the calls over costs the replay
about a tenth of what making them did. The CPU time is not less (more, by the pickling on
both sides): the wall time is, on a machine with a core to spare.

The output frames too. In a replay they only go to the log, so the child makes them: it is
handed the pipeline's encoder with the rest (``start(encoder=...)``), and the pipeline sends
``encode_state``, ``encode_alerts`` and ``encode_status`` calls, as it would its encoder,
and then ``can_tx_many`` of no frames (``Pipeline.frame_maker``, ``encodes``). The encoder makes the same calls in the same
order there, so the frames, counters and CRCs are the same. The replay's process then runs
fewer instructions than without a log (2,258 M against 2,361 M for the RAV4 replay,
callgrind, aot).

Memory: the child's pages are the parent's until either writes to them. For the RAV4 replay
the parent's peak RSS was 199 MB (211 MB with the log in it), the child's 130 MB, most of it
shared.

What the child needs and does not get through the pipe, it inherits: the ``NavLog`` itself
(built but not yet writing: a ``NavLog`` opens its file at its first message) and the rows of
the CAN log (``inherit``), whose received frames the log writes by index
(``NavLog.can_rx_source``). Nothing the child does comes back but its word at the end.

Errors. The child's first error stops its calls; it finishes the file with what it had and
says so, and the parent raises ``LogError`` at its next batch or at ``close()``. A child that
dies (killed) makes the parent raise ``LogError`` naming the file. A parent that dies leaves
the child an end of file on the pipe: it finishes the file with what came. SIGINT is the
parent's to handle (it closes the log in order); the child ignores it.

Where it does not run (``start`` returns None, and the log stays in the process): without
``fork`` (not Linux, not macOS), in a daemonic process (a worker of ``replay_dir --jobs``,
whose cores are taken already), with another Python thread running (a fork copies the
locks that thread may hold). numpy's BLAS keeps threads of its own, which a fork does not
copy: the child never calls BLAS.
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
from typing import Any, Sequence

import numpy as np

from navd.errors import LogError
from navd.estimator.inputs import GnssFix
from navd.log.writer import NavLog, frame_fields, row_of_fields, rx_fields, update_record

#: calls per batch: a batch is pickled and sent when it holds this many (the RAV4 replay
#: makes 8,700 calls: 34 batches; the child then lags the replay by at most one)
BATCH_CALLS = 256

_SOURCE = "_inherited_source"  # can_rx_source of the inherited rows
_CLOSE = "_close"
_FLAGS = "_flags"
_STATE = "_state"  # state(dict(zip(keys, values))), keys those of the last given when None
_TX = "_tx"  # can_tx_rows of the frame_fields of the frames sent
_FIX = "_fix"  # gnss_fix(GnssFix(*fields), raw)
_UPDATE = "_update"  # diagnostics(t, update_record(...)) of an update's fields, arrays as lists
# the output frames made in the child (LogProcess.encodes): the encoder's calls on the last
# state and status given, and the frames made since the last _SENT logged as can_tx_many
# logs them
_ENC_STATE, _ENC_ALERTS, _ENC_STATUS, _SENT = "_enc_state", "_enc_alerts", "_enc_status", "_sent"
_FIX_FIELDS = tuple(f.name for f in dataclasses.fields(GnssFix))


class LogProcess:
    """``NavLog``'s calls, made by a child process on its copy of ``log`` (see the module)."""

    def __init__(self, log: NavLog, conn: Any, proc: Any, inherit: tuple | None, encodes: bool = False):
        self._name = str(log._single or log.directory)
        #: the child makes the output frames (``start``'s encoder): see ``Pipeline._outputs``
        self.encodes = encodes
        self._conn = conn
        self._proc = proc
        self._inherit = inherit
        self._calls: list[tuple[str, tuple]] = []
        self._mark = self._sent_mark = 0
        self._state_keys: tuple = ()
        self._made = False  # the child made frames that no can_tx_many has logged yet
        self._closed = False
        #: after close(): the child's counts (NavLog's messages, dropped, dropped_frames,
        #: flushed_messages, files, disk_full) and its CPU time, s
        self.summary: dict[str, Any] = {}

    @classmethod
    def start(cls, log: NavLog, *, inherit: tuple | None = None, encoder: Any = None) -> LogProcess | None:
        """A child process that will write ``log`` (a ``NavLog`` that has written nothing yet),
        or None where one cannot run (see the module docstring). ``inherit``: ``(rows,
        times)`` of the CAN log, for ``can_rx_source`` to name without sending them.
        ``encoder``: the pipeline's ``NavdEncoder``, before its first frame: the child then
        makes the output frames with its copy (``encodes``; the Pipeline makes its encoder's
        calls on this object instead, which returns no frames), and the same frames they are,
        counters and all, as the encoder makes the same calls in the same order."""
        if not hasattr(os, "fork") or "fork" not in multiprocessing.get_all_start_methods():
            return None
        if multiprocessing.current_process().daemon or threading.active_count() > 1:
            return None
        if log.messages or log.files:
            raise LogError(f"{log._single or log.directory}: a log process takes a NavLog that has written nothing")
        ctx = multiprocessing.get_context("fork")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_serve, args=(child, parent, log, inherit, encoder), name="navd-log", daemon=True)
        # the child reads the inherited objects but never frees them: with the collector's
        # objects frozen, its passes do not touch (and so copy) their pages
        gc.freeze()
        try:
            proc.start()
        finally:
            gc.unfreeze()
        child.close()
        return cls(log, parent, proc, inherit, encoder is not None)

    # ---- the calls (NavLog's, as Pipeline makes them) -------------------------------------------
    def _call(self, name: str, args: tuple) -> None:
        if self._closed:
            raise LogError(f"{self._name}: message after close()")
        calls = self._calls
        if self._mark != self._sent_mark:  # frames received before this call
            self._sent_mark = self._mark
            calls.append(("can_rx_upto", (self._mark,)))
        calls.append((name, args))
        if len(calls) >= BATCH_CALLS:
            self._send()

    def can_rx_source(self, rows: Sequence, times: list[float]) -> None:
        if self._inherit is not None and rows is self._inherit[0] and times is self._inherit[1]:
            self._call(_SOURCE, ())
        else:
            self._call("can_rx_source", (list(rows), list(times)))
        self._mark = self._sent_mark = 0

    def can_rx_upto(self, k: int) -> None:
        self._mark = k

    def can_rx_rows(self, rows: Sequence, times: list[float], i: int, j: int) -> None:
        self._call("can_rx_rows", (list(rows[i:j]), list(times[i:j]), 0, j - i))

    def can_rx(self, msg: Any) -> None:
        self._call("can_rx_fields", (rx_fields(msg),))

    def can_rx_row(self, *fields: Any) -> None:
        self._call("can_rx_row", fields)

    def can_tx(self, msg: Any) -> None:
        self.can_tx_many((msg,))

    def can_tx_many(self, msgs: Sequence[Any]) -> None:
        """The frames of an output step: those the child made since the last call (its
        ``encode_*``), then ``msgs``."""
        if self._made:
            self._made = False
            self._call(_SENT, ())
        if msgs:
            self._call(_TX, (list(map(frame_fields, msgs)),))

    def state(self, est: dict) -> None:
        # the keys, the same at every output step, go once: a dict's pickle repeats each key
        keys = tuple(est)
        if keys == self._state_keys:
            self._call(_STATE, (None, tuple(est.values())))
        else:
            self._state_keys = keys
            self._call(_STATE, (keys, tuple(est.values())))

    def gnss_fix(self, fix: Any, raw: str | None = None) -> None:
        if type(fix) is GnssFix:
            self._call(_FIX, (tuple(getattr(fix, f) for f in _FIX_FIELDS), raw))
        else:
            self._call("gnss_fix", (fix, raw))

    def alert(self, t: float, name: str, active: bool, level: str | int, text: str = "") -> None:
        self._call("alert", (t, name, active, level, text))

    def event(self, t: float, level: str | int, message: str, name: str = "navd") -> None:
        self._call("event", (t, level, message, name))

    def diagnostics(self, t: float, d: dict) -> None:
        self._call("diagnostics", (t, d))

    def update_diagnostics(self, u: Any) -> None:
        self._call(_UPDATE, (u.t, u.kind, u.verdict, u.nis, u.gate, _listed(u.innovation), _listed(u.S_diag)))

    def status(self, t: float, d: dict) -> None:
        self._call("status", (t, d))

    # the encoder's calls (``encodes``): the child makes the frames, so none are made here
    def encode_state(self, est: dict) -> tuple:
        """The output frames of ``est``, made in the child from the state it was just given."""
        self._call(_ENC_STATE, ())
        self._made = True
        return ()

    def encode_alerts(self, alerts: dict, t: float) -> tuple:
        self._call(_ENC_ALERTS, (alerts, t))
        self._made = True
        return ()

    def encode_status(self, status: dict, t: float) -> tuple:
        """The status frame, made in the child from the status it was just given."""
        self._call(_ENC_STATUS, ())
        self._made = True
        return ()

    def flush(self) -> None:
        self._call("flush", ())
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


def _serve(conn: Any, parents: Any, log: NavLog, inherit: tuple | None, encoder: Any) -> None:
    """The child: the recorded calls, on ``log``, until close (or the parent's end)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parents.close()  # the fork's copy of the parent's end: else the pipe never ends here
    keys: tuple = ()
    state: dict = {}
    status: tuple = ()
    made: list = []  # the frames encoded since the last _SENT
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
                    status = args
                    log.status(*args)
                elif name == _ENC_STATE:
                    made.extend(encoder.encode_state(state))
                elif name == _ENC_ALERTS:
                    made.extend(encoder.encode_alerts(*args))
                elif name == _ENC_STATUS:
                    made.extend(encoder.encode_status(status[1], status[0]))
                elif name == _SENT:
                    log.can_tx_many(made)
                    made = []
                elif name == _UPDATE:
                    log.diagnostics(args[0], update_record(*args[1:]))
                elif name == _TX:
                    log.can_tx_rows([row_of_fields(f) for f in args[0]])
                elif name == _FIX:
                    log.gnss_fix(GnssFix(*args[0]), args[1])
                elif name == _SOURCE:
                    log.can_rx_source(*inherit)  # type: ignore[misc]
                elif name == _FLAGS:
                    conn.send((_FLAGS, log.flags()))
                elif name == _CLOSE:
                    log.close()
                    conn.send((_CLOSE, {
                        "messages": log.messages, "dropped": log.dropped, "dropped_frames": log.dropped_frames,
                        "flushed_messages": log.flushed_messages, "files": [str(p) for p in log.files],
                        "disk_full": log.disk_full, "cpu_s": time.process_time()}))
                    return
                else:
                    getattr(log, name)(*args)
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
