"""NavLog: everything that entered navd and everything it concluded, as MCAP files.

Topics (message encoding ``json`` everywhere, schema encoding ``jsonschema``; the schema files
are in ``navd/schemas/``):

    topic              schema                 one message per
    /can/rx            navd.CanFrameBatch     up to 10 ms (or 256 frames) of received frames
    /can/tx            navd.CanFrameBatch     the same, for frames navd sent
    /gnss/fix          foxglove.LocationFix   GNSS fix with a position (map display)
    /gnss/input        navd.GnssFix           GNSS fix exactly as navd got it (+ raw sentence)
    /nav/state         navd.State             output step of the estimator
    /nav/fix           foxglove.LocationFix   output step (the estimate on Foxglove's map)
    /nav/pose          foxglove.PoseInFrame   output step (pose in frame "enu")
    /nav/alerts        navd.Alert             change of an alert
    /nav/events        foxglove.Log           alert change or event, for Foxglove's log panel
    /nav/diagnostics   navd.Diagnostics       innovations, gate verdicts, rejections, resets
    /nav/status        navd.Status            status report

CAN encoding (measured, see tests/test_mcaplog_perf.py): one JSON message per frame costs about
4 us per frame in mcap's writer alone (its per-message bookkeeping), which leaves no room for the
estimator at 100x real time on the RAV4 log (2,260 frames/s). Frames are therefore written in
columnar batches: one ``navd.CanFrameBatch`` message holds the frames received within
``can_batch_s`` (10 ms) of the batch's first frame, at most ``can_batch_max``; frame i is
``{key: batch[key][i]}`` for the keys of ``navd.CanFrame`` (t, id, extended, dlc, data as hex,
channel, error, remote), so every received frame is recoverable with its own receive time
(``navd.log.reader.iter_can_frames``). A batch's log time is its first frame's time.
``can_encoding="frame"`` writes one ``navd.CanFrame`` message per frame instead.

Times: a message's log time and publish time are both the message's own ``t`` (UTC epoch
seconds, rounded to ns). No wall clock is read anywhere, so replaying the same inputs gives a
byte-identical file. JSON is written with a fixed key order, floats as ``repr`` and NaN/inf as
``null`` (JSON has no NaN; the schemas allow null).

Files: in directory mode a new file ``navd-YYYYmmddTHHMMSSZ-NNNN.mcap`` (UTC of its first
message, NNNN a sequence number) is started when the current one exceeds ``max_file_bytes`` or
``max_file_s``; each file is self-contained (header, every schema and channel, the attachments:
configuration, car profile, DBCs; metadata record ``navd``: version, config_sha256, start_utc,
plus what the caller gives). After each rotation the oldest ``navd-*.mcap`` files of the directory
are removed until the directory holds at most ``retention_bytes``. Given a path ending in
``.mcap``, NavLog writes exactly that one file (no rotation, no retention).

The file's records are written by ``navd.log.chunked.ChunkedWriter``: the bytes of the mcap
library's writer, with a message path a fifth of its cost.

Crash safety: chunks are bounded by ``chunk_s`` of message time and ``chunk_bytes`` of
uncompressed data; at each chunk boundary the chunk and its message indexes are written, the
file flushed and fsync'ed, so a kill -9 loses at most the chunk in progress
(``navd.log.recover`` repairs such a file at start).

Disk full: on ENOSPC (or free space below ``min_free_bytes``) the current file is abandoned as
it is on disk (everything up to its last chunk readable, repaired at the next start), messages
are dropped and counted (``dropped``), ``disk_full`` is set, and every ``retry_s`` of message
time NavLog checks the free space again and resumes in a new file. No OSError ever reaches the
caller: the navigation loop must go on.
"""

from __future__ import annotations

import bisect
import errno
import hashlib
import json
import logging
import math
import operator
import os
import time
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType

from navd import __version__
from navd.io.candump import CanRows
from navd.errors import LogError
from navd.log.chunked import ChunkedWriter

log = logging.getLogger(__name__)

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"

#: topic -> schema name (file ``navd/schemas/<schema>.json``)
TOPICS: dict[str, str] = {
    "/can/rx": "navd.CanFrameBatch",
    "/can/tx": "navd.CanFrameBatch",
    "/gnss/fix": "foxglove.LocationFix",
    "/gnss/input": "navd.GnssFix",
    "/nav/state": "navd.State",
    "/nav/fix": "foxglove.LocationFix",
    "/nav/pose": "foxglove.PoseInFrame",
    "/nav/alerts": "navd.Alert",
    "/nav/events": "foxglove.Log",
    "/nav/diagnostics": "navd.Diagnostics",
    "/nav/status": "navd.Status",
}

#: keys of one CAN frame, in the order written (navd.CanFrame)
CAN_KEYS = ("t", "id", "extended", "dlc", "data", "channel", "error", "remote")

#: foxglove.LogLevel numbers
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4,
              "critical": 5, "fatal": 5}

_MEDIA_TYPES = {".yaml": "application/yaml", ".yml": "application/yaml", ".json": "application/json",
                ".dbc": "text/plain", ".toml": "application/toml"}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                "": CompressionType.NONE}

@lru_cache(maxsize=None)
def load_schema_bytes(name: str) -> bytes:
    """The JSON schema ``navd/schemas/<name>.json`` as stored in the log."""
    path = SCHEMA_DIR / f"{name}.json"
    try:
        return path.read_bytes()
    except OSError as exc:
        raise LogError(f"{path}: schema {name} cannot be read: {exc}") from exc


def load_schema(name: str) -> dict:
    """The JSON schema ``name`` (e.g. ``"foxglove.LocationFix"``) as a dict."""
    return json.loads(load_schema_bytes(name))


def to_ns(t: float) -> int:
    """UTC epoch seconds -> integer ns (MCAP log time); negative or NaN times become 0."""
    if not t > 0.0 or t == math.inf:
        return 0
    # whole seconds apart, so that the ns are those of the float itself (t * 1e9 would round
    # to a multiple of 256 ns at today's epoch)
    sec = int(t)
    return sec * 1_000_000_000 + round((t - sec) * 1e9)  # round() of a float is an int


def jsonable(v: Any) -> Any:
    """A JSON-ready copy of v: NaN/inf -> None, numpy scalars and arrays -> Python values."""
    tv = type(v)
    if tv is float:  # the common cases first, by exact type (a state is ~40 floats per output)
        return v if v - v == 0.0 else None
    if tv is str or tv is bool or tv is int or v is None:
        return v
    if tv is dict:
        out = {}
        for k, x in v.items():
            tx = type(x)
            if tx is float:
                out[k if type(k) is str else str(k)] = x if x - x == 0.0 else None
            elif tx is str or tx is bool or tx is int or x is None:
                out[k if type(k) is str else str(k)] = x
            else:
                out[k if type(k) is str else str(k)] = jsonable(x)
        return out
    if isinstance(v, float):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, (bool, int, str)):
        return v if not isinstance(v, int) or isinstance(v, bool) else int(v)
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, (bytes, bytearray)):
        return bytes(v).hex()
    tolist = getattr(v, "tolist", None)  # numpy scalar or array
    if tolist is not None:
        return jsonable(tolist())
    if hasattr(v, "__float__"):
        return jsonable(float(v))
    return str(v)


try:
    from json.encoder import c_make_encoder as _c_make_encoder
except ImportError:  # pragma: no cover - CPython always has it
    _c_make_encoder = None

# json.dumps with options builds a JSONEncoder and a C encoder per call: ~4 us of a state's
# 23 us. Built once: no circular check (navd's messages are trees), NaN refused as before.
_ENCODE = (_c_make_encoder(None, None, json.encoder.encode_basestring_ascii, None, ":", ",", False, False, False)
           if _c_make_encoder is not None else None)


try:
    import orjson as _orjson
except ImportError:  # pragma: no cover - a dependency of navd; json below gives the same data
    _orjson = None


def dumps(obj: Any) -> bytes:
    """Deterministic compact JSON of an already jsonable object (NaN/inf: null with orjson).

    orjson when installed (a dependency): the JSON encoding was the largest single cost of a
    replay with its log (0.29 s of 1.46 s for the 60 s RAV4 drive), and orjson is ~20x faster
    than the standard library on navd's messages. Keys keep their insertion order and floats
    their shortest round-trip form, so the output stays deterministic."""
    if _orjson is not None:
        return _orjson.dumps(obj)
    if _ENCODE is not None:
        return "".join(_ENCODE(obj, 0)).encode()
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _stamp(t_ns: int) -> dict:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _finite(*vals: Any) -> bool:
    for v in vals:  # a loop, not all() over a generator: 0.4 of its 1 us, and it runs per step
        if type(v) is float:
            if v - v != 0.0:  # NaN or inf
                return False
        elif not (isinstance(v, (int, float)) and math.isfinite(v)):
            return False
    return True


def _num(v: Any) -> Any:
    """v, or None for a NaN or infinite float (as ``jsonable`` gives it)."""
    return None if type(v) is float and v - v != 0.0 else v


def _dumps_native(obj: Any) -> bytes | None:
    """``dumps(jsonable(obj))`` for an object of Python's own types (str keys; float, int,
    bool, str, None, lists, tuples, dicts of them), straight from orjson, which writes a
    NaN or an infinity as null as ``jsonable`` does; None for anything else (a numpy value,
    a key that is not a str: orjson refuses those), or without orjson."""
    if _orjson is None:
        return None
    try:
        return _orjson.dumps(obj)
    except TypeError:
        return None


def _json_of(obj: Any) -> bytes:
    """``dumps(jsonable(obj))``: straight from orjson when it takes obj as it is
    (``_dumps_native``), through jsonable's copy only when it does not."""
    data = _dumps_native(obj)
    return data if data is not None else dumps(jsonable(obj))


#: the fields of a ``navd.estimator.inputs.GnssFix`` on /gnss/input, in this order (then raw, extra)
_FIX_KEYS = ("t", "lat", "lon", "alt", "std_east", "std_north", "speed", "course", "heading",
             "std_speed", "std_course", "std_heading", "mode", "source")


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


def update_record(kind: str, verdict: str, nis: Any, gate: Any, innovation: Any, s_diag: Any) -> dict:
    """/nav/diagnostics' record of an update (``NavLog.update_diagnostics``), its innovation and
    innovation variances as sequences of numbers (arrays or lists: the same record)."""
    return {"kind": kind, "verdict": verdict, "nis": nis, "gate": gate,
            "innovation": [float(v) for v in innovation],
            "innovation_std": [math.sqrt(v) if v >= 0 else math.nan for v in s_diag]}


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
    """``_frame_row`` of the message whose ``frame_fields`` (or ``rx_fields``: the payload
    already hex) are ``f``."""
    t, i, e, d, data, ch, err, rem = f
    if type(data) is not str:
        data = data.hex() if type(data) in (bytes, bytearray) else bytes(data).hex()
    return (float(t), int(i), bool(e), int(d), data, ch if ch is None or isinstance(ch, (str, int)) else None,
            bool(err), bool(rem))


def _frame_row(msg: Any) -> tuple:
    """``row_of_fields(frame_fields(msg))``, written out: the in-process log's path for each
    frame navd sends (0.69 us against 0.85)."""
    # a can.Message's data is a bytearray: its hex() needs no bytes() copy; a channel is most
    # often None, checked before the isinstance (a frame costs 0.37 us so, against 0.72)
    d, ch = msg.data, msg.channel
    return (float(msg.timestamp), int(msg.arbitration_id), bool(msg.is_extended_id), int(msg.dlc),
            d.hex() if type(d) is bytearray else bytes(d).hex(),
            ch if ch is None or isinstance(ch, (str, int)) else None,
            bool(msg.is_error_frame), bool(msg.is_remote_frame))


class NavLog:
    """The MCAP log of one navd run (see the module docstring for topics and files).

    target: a directory (rotation, retention) or a ``.mcap`` path (one file).
    config_files: attachments, name -> bytes (configuration YAML, car profile, each DBC).
    metadata: extra string fields of the ``navd`` metadata record (e.g. car).
    compression: "zstd", "lz4" or "none" (per chunk).
    chunk_bytes, chunk_s: a chunk ends (and is fsync'ed) at this much uncompressed data or
        message time, whichever first.
    max_file_bytes, max_file_s: rotation (directory mode only).
    retention_bytes: at most this many bytes of ``navd-*.mcap`` in the directory (None = no limit).
    min_free_bytes: below this much free space on the log's filesystem, stop writing.
    retry_s: while the disk is full, check again every retry_s seconds of message time.
    can_encoding: "batch" (navd.CanFrameBatch) or "frame" (navd.CanFrame, one per frame).
    """

    #: whether the log makes the output frames itself (``navd.log.LogProcess`` does; see
    #: ``Pipeline._outputs``): a NavLog is handed them
    encodes = False

    def __init__(
        self,
        target: str | os.PathLike,
        *,
        config_files: Mapping[str, bytes] | None = None,
        metadata: Mapping[str, Any] | None = None,
        compression: str = "zstd",
        chunk_bytes: int = 512 * 1024,
        chunk_s: float = 1.0,
        max_file_bytes: int = 256 * 1024 * 1024,
        max_file_s: float = 3600.0,
        retention_bytes: int | None = None,
        min_free_bytes: int = 4 * 1024 * 1024,
        retry_s: float = 5.0,
        can_encoding: str = "batch",
        can_batch_s: float = 0.010,
        can_batch_max: int = 256,
        config_name: str | None = None,
    ):
        target = Path(target)
        if target.suffix == ".mcap":
            self.directory = target.parent
            self._single: Path | None = target
        else:
            self.directory = target
            self._single = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogError(f"{self.directory}: cannot create the log directory: {exc}") from exc
        if compression not in _COMPRESSION:
            raise LogError(f"compression: {compression!r} is not one of zstd, lz4, none")
        if can_encoding not in ("batch", "frame"):
            raise LogError(f"can_encoding: {can_encoding!r} is not 'batch' or 'frame'")
        self._compression = _COMPRESSION[compression]
        self._config_files = {str(k): bytes(v) for k, v in (config_files or {}).items()}
        self._metadata = self._make_metadata(metadata or {}, config_name)
        self._chunk_bytes = int(chunk_bytes)
        self._chunk_ns = int(chunk_s * 1e9)
        self._max_file_bytes = int(max_file_bytes)
        self._max_file_ns = int(max_file_s * 1e9)
        self._retention = retention_bytes
        self._min_free = int(min_free_bytes)
        self._retry_ns = int(retry_s * 1e9)
        self._per_frame = can_encoding == "frame"
        self._batch_s = float(can_batch_s)
        self._batch_max = int(can_batch_max)
        self._topics = dict(TOPICS)
        if self._per_frame:
            self._topics["/can/rx"] = self._topics["/can/tx"] = "navd.CanFrame"

        self._rx = _Batch("/can/rx")
        self._tx = _Batch("/can/tx")
        # can_rx_source: the rows received frames are taken from by index, rows[_src_done:
        # _src_mark] received but not yet in the /can/rx batch (see can_rx_upto)
        self._src_rows: list = []
        self._src_times: list[float] = []
        self._src_done = self._src_mark = 0
        self._f: Any = None
        self._w: ChunkedWriter | None = None
        self._path: Path | None = None
        self._channels: dict[str, list[int]] = {}  # topic -> [channel id, next sequence]
        self._file_t0 = 0
        self._chunk_t0 = 0
        self._chunk_len = 0
        self._pending = 0
        self._pending_frames = 0
        self._seq = 0
        self._next_try = 0
        self._suspended = False
        self._closed = False

        #: paths of every file this NavLog started, in order
        self.files: list[Path] = []
        #: True while messages are being dropped for lack of disk space
        self.disk_full = False
        #: messages not written (disk full or write error)
        self.dropped = 0
        #: CAN frames among them (a batch message holds many)
        self.dropped_frames = 0
        #: messages known to be on disk (fsync'ed chunks), over all files
        self.flushed_messages = 0
        #: messages handed to the MCAP writer, over all files
        self.messages = 0
        #: the last OSError met while writing (None if none)
        self.last_error: OSError | None = None

    # ---- metadata -------------------------------------------------------------------------
    def _make_metadata(self, extra: Mapping[str, Any], config_name: str | None) -> dict[str, str]:
        md = {"version": __version__}
        if config_name is None:
            config_name = next((n for n in self._config_files if n.endswith((".yaml", ".yml"))), None)
        if config_name is not None:
            if config_name not in self._config_files:
                raise LogError(f"config_name: {config_name!r} is not among the attachments")
            md["config_name"] = config_name
            md["config_sha256"] = hashlib.sha256(self._config_files[config_name]).hexdigest()
        h = hashlib.sha256()
        for name in sorted(self._config_files):
            data = self._config_files[name]
            h.update(name.encode() + b"\0" + str(len(data)).encode() + b"\0" + data)
        md["attachments_sha256"] = h.hexdigest()
        for k, v in extra.items():
            md[str(k)] = v if isinstance(v, str) else json.dumps(jsonable(v))
        return md

    # ---- public API: inputs ---------------------------------------------------------------
    def can_rx_source(self, rows: list, times: list[float]) -> None:
        """Received frames to come from ``rows`` (rows in ``CAN_KEYS`` order, as
        ``navd.replay.run.read_can_rows`` gives them; ``times`` their receive times, not
        decreasing) by index: ``can_rx_upto(k)`` says rows[:k] have been received.

        Why: the replay hands NavLog every received frame, 2,260 a second of the RAV4 drive,
        and a call per frame (or per run of ignored frames between two wanted ones) cost 0.08 s
        of its 0.6 s budget. ``can_rx_upto`` is one store; the rows join their /can/rx batches
        only when the log next writes anything else (or flushes, or closes, or is asked its
        counts: ``flags()``), in one ``can_rx_rows`` call. The batches, the order of the file's
        messages and the counts are those of a ``can_rx_row`` call per frame at the time it was
        received; only the counters read as attributes (``messages``, ``dropped``) leave the
        waiting rows out until then."""
        self._take_rx()
        self._src_rows, self._src_times = rows, times
        self._src_done = self._src_mark = 0

    def can_rx_upto(self, k: int) -> None:
        """Rows ``[:k]`` of the ``can_rx_source`` have been received (k never goes back)."""
        self._src_mark = k

    def _take_rx(self) -> None:
        """The source's received rows not yet batched go to their batches, now."""
        i, j = self._src_done, self._src_mark
        if j > i:
            self._src_done = j  # first: the batches' own messages come back through _add
            self.can_rx_rows(self._src_rows, self._src_times, i, j)

    def can_rx(self, msg: Any) -> None:
        """One received CAN frame (``can.Message``; its timestamp in UTC epoch seconds)."""
        self.can_rx_fields(rx_fields(msg))

    def can_rx_fields(self, row: tuple) -> None:
        """``can_rx`` of the message whose fields are ``row`` (``rx_fields``): the log process
        (``navd.log.LogProcess``) is handed the fields, not the message."""
        self._take_rx()
        if self._per_frame:
            self._frame("/can/rx", row_of_fields(row))
            return
        self._rx_row(row)

    def can_rx_row(self, t: float, can_id: int, extended: bool, dlc: int, data_hex: str,
                   channel: str | int | None = None, error: bool = False, remote: bool = False) -> None:
        """One received CAN frame given by its fields (``data_hex``: the payload as lowercase
        hex), as the replay reads them from a candump file without building a ``can.Message``;
        logged exactly as ``can_rx`` logs the message with those fields."""
        self._take_rx()
        if self._per_frame:
            self._frame("/can/rx", (t, can_id, extended, dlc, data_hex, channel, error, remote))
            return
        self._rx_row((t, can_id, extended, dlc, data_hex, channel, error, remote))

    def _rx_row(self, row: tuple) -> None:
        """One received frame's row (``CAN_KEYS`` order) into the /can/rx batch, which is
        written first when the row would take it past its time span or size."""
        b = self._rx
        t = row[0]
        if b and (t - b.t0 >= self._batch_s or len(b) >= self._batch_max):
            self._flush_batch(b)
        if not b:
            b.t0 = t
        b.unspan()
        b.rows.append(row)

    def can_rx_rows(self, rows: list, times: list[float], i: int, j: int) -> None:
        """Frames ``rows[i:j]`` (rows in ``CAN_KEYS`` order, as ``navd.replay.run.read_can_rows``
        gives them; ``times`` their receive times, not decreasing), logged exactly as
        ``can_rx_row`` logs each: the same batches, found by bisection instead of a check per
        frame."""
        self._take_rx()
        if self._per_frame:
            for k in range(i, j):
                self.can_rx_row(*rows[k])
            return
        b = self._rx
        bs, bmax = self._batch_s, self._batch_max
        columns = isinstance(rows, CanRows)
        while i < j:
            t = times[i]
            if b and (t - b.t0 >= bs or len(b) >= bmax):
                self._flush_batch(b)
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

    def can_tx(self, msg: Any) -> None:
        """One CAN frame navd sent (``can.Message``, timestamp = time sent, UTC epoch s)."""
        self.can_tx_many((msg,))

    def can_tx_many(self, msgs: Sequence[Any]) -> None:
        """``can_tx`` for each of ``msgs`` in order (an output step's frames): one call, not
        seven, for the 150,000 frames navd sends an hour at its default rates."""
        self.can_tx_rows([_frame_row(msg) for msg in msgs])

    def can_tx_rows(self, rows: Sequence[tuple]) -> None:
        """``can_tx_many`` of the messages whose rows (``_frame_row``) are ``rows``."""
        if self._per_frame:
            for row in rows:
                self._frame("/can/tx", row)
            return
        b = self._tx
        bs, bmax = self._batch_s, self._batch_max
        for row in rows:
            t = row[0]
            if b.rows and (t - b.t0 >= bs or len(b.rows) >= bmax):
                self._flush_batch(b)
            if not b.rows:
                b.t0 = t
            b.rows.append(row)

    def gnss_fix(self, fix: Any, raw: str | None = None) -> None:
        """A GNSS fix (``navd.estimator.inputs.GnssFix``) and the raw sentence/report it came from.

        Writes /gnss/input (every field, for replay) and, for a fix with a position (mode >= 2),
        /gnss/fix as foxglove.LocationFix (covariance: diagonal std_east^2, std_north^2 in ENU).
        """
        t_ns = to_ns(fix.t)
        d = {k: getattr(fix, k) for k in _FIX_KEYS}
        d["raw"] = raw
        if fix.extra:
            d["extra"] = fix.extra
        self._add("/gnss/input", t_ns, _json_of(d))
        if fix.mode >= 2 and _finite(fix.lat, fix.lon):
            loc = self._location(t_ns, "gnss", fix.lat, fix.lon, fix.alt, fix.std_east, fix.std_north,
                                 None, (0.0, 0.8, 1.0, 1.0))
            if _finite(fix.heading):
                loc["heading"] = (math.pi / 2 - fix.heading) % (2 * math.pi)
            if _finite(fix.speed, fix.course):
                loc["velocity"] = {"x": fix.speed * math.cos(fix.course),
                                   "y": fix.speed * math.sin(fix.course), "z": 0.0}
            self._add("/gnss/fix", t_ns, dumps(loc))

    # ---- public API: conclusions ----------------------------------------------------------
    def state(self, est: Mapping[str, Any]) -> None:
        """One output step: /nav/state (navd.State: every key of est, NaN as null), and where
        lat/lon are known /nav/fix (foxglove.LocationFix) and /nav/pose (foxglove.PoseInFrame,
        frame "enu": x east, y north in m; yaw = heading, rad counter-clockwise from east)."""
        t_ns = to_ns(est["t"])
        # the estimator's dict holds only Python floats, ints and bools: orjson takes it as it
        # is (jsonable's copy cost 4 us of a step's ~25)
        d = est
        data = _dumps_native(est)
        if data is None:  # numpy values, or keys that are not str
            d = jsonable(est)
            data = dumps(d)
        self._add("/nav/state", t_ns, data)
        get = d.get
        lat, lon = _num(get("lat")), _num(get("lon"))
        if lat is not None and lon is not None:
            loc = self._location(t_ns, "enu", lat, lon, get("alt"), get("std_x"), get("std_y"),
                                 get("cov_xy"), (1.0, 0.3, 0.0, 1.0))
            self._add("/nav/fix", t_ns, dumps(loc))
        x, y, h = _num(get("x")), _num(get("y")), _num(get("heading"))
        if h is None:
            h = _num(get("course"))
        if x is not None and y is not None and h is not None:
            pose = {"timestamp": _stamp(t_ns), "frame_id": "enu",
                    "pose": {"position": {"x": x, "y": y, "z": 0.0},
                             "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(h / 2),
                                             "w": math.cos(h / 2)}}}
            self._add("/nav/pose", t_ns, dumps(pose))

    def alert(self, t: float, name: str, active: bool, level: str | int, text: str = "") -> None:
        """A change of alert ``name``: /nav/alerts (navd.Alert) and /nav/events (foxglove.Log)."""
        t_ns = to_ns(t)
        self._add("/nav/alerts", t_ns, dumps({"t": jsonable(t), "name": name, "active": bool(active),
                                              "level": level, "text": text}))
        verb = "raised" if active else "cleared"
        self.event(t, level, f"{name} {verb}" + (f": {text}" if text else ""), name="navd.alerts")

    def event(self, t: float, level: str | int, message: str, name: str = "navd") -> None:
        """A free-form event (reset, mode change) on /nav/events as foxglove.Log."""
        lvl = level if isinstance(level, int) and 0 <= level <= 5 else LOG_LEVELS.get(str(level).lower(), 0)
        t_ns = to_ns(t)
        self._add("/nav/events", t_ns, dumps({"timestamp": _stamp(t_ns), "level": lvl, "message": message,
                                              "name": name, "file": "", "line": 0}))

    def diagnostics(self, t: float, d: Mapping[str, Any]) -> None:
        """Innovations, gate verdicts, rejected inputs, resets at time t (/nav/diagnostics)."""
        self._add("/nav/diagnostics", to_ns(t), _json_of({"t": t, **d}))

    def update_diagnostics(self, u: Any) -> None:
        """One measurement update's diagnostics (``navd.estimator.ekf.UpdateResult``) on /nav/diagnostics:
        kind, verdict, NIS, gate, the innovation and its standard deviations."""
        self.diagnostics(u.t, update_record(u.kind, u.verdict, u.nis, u.gate, u.innovation, u.S_diag))

    def status(self, t: float, d: Mapping[str, Any]) -> None:
        """A status report at time t (/nav/status); the log's own flags are added as log_*."""
        body = {"t": t, **d}
        body.update(self.flags())
        self._add("/nav/status", to_ns(t), _json_of(body))

    def flags(self) -> dict[str, Any]:
        """The log's status: log_disk_full, log_dropped, log_error (errno name or None)."""
        self._take_rx()
        err = self.last_error
        return {"log_disk_full": self.disk_full, "log_dropped": self.dropped,
                "log_dropped_frames": self.dropped_frames,
                "log_error": errno.errorcode.get(err.errno, str(err.errno)) if err and err.errno else None}

    @property
    def path(self) -> Path | None:
        """The file being written now (None between files or while the disk is full)."""
        return self._path

    def flush(self) -> None:
        """Write the pending CAN batches and end the chunk in progress (fsync'ed)."""
        self._take_rx()
        self._flush_batch(self._rx)
        self._flush_batch(self._tx)
        if self._w is not None and self._pending:
            self._sync()

    def close(self) -> None:
        """Write everything pending and finalise the file (summary, indexes, footer)."""
        if self._closed:
            return
        self._take_rx()
        self._flush_batch(self._rx)
        self._flush_batch(self._tx)
        self._finish()
        self._closed = True

    def __enter__(self) -> NavLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- message building -----------------------------------------------------------------
    @staticmethod
    def _location(t_ns: int, frame: str, lat: float, lon: float, alt: Any, sx: Any, sy: Any, cxy: Any,
                  color: tuple) -> dict:
        cov = [0.0] * 9
        ctype = 0
        if _finite(sx, sy):
            cov[0], cov[4] = sx * sx, sy * sy
            ctype = 2  # DIAGONAL_KNOWN
            if _finite(cxy):
                cov[1] = cov[3] = cxy
                ctype = 3  # KNOWN (the up variance stays 0: navd estimates no height)
        return {"timestamp": _stamp(t_ns), "frame_id": frame, "latitude": lat, "longitude": lon,
                "altitude": alt if _finite(alt) else 0.0, "position_covariance": cov,
                "position_covariance_type": ctype,
                "color": {"r": color[0], "g": color[1], "b": color[2], "a": color[3]}}

    def _frame(self, topic: str, row: tuple) -> None:
        """One frame's row (``CAN_KEYS`` order) as a message of its own (``can_encoding="frame"``)."""
        self._add(topic, to_ns(row[0]), dumps(dict(zip(CAN_KEYS, row))), 1)

    def _flush_batch(self, b: _Batch) -> None:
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

    # ---- the file -------------------------------------------------------------------------
    def _add(self, topic: str, t_ns: int, data: bytes, frames: int = 0) -> None:
        """Hand one message to the writer; ``frames``: CAN frames it holds (for the counts)."""
        if self._closed:
            raise LogError(f"{self._path or self.directory}: message on {topic} after close()")
        if self._src_mark > self._src_done:  # received frames come before this message
            self._take_rx()
        if self._w is None and not self._open(t_ns):
            self.dropped += 1
            self.dropped_frames += frames
            return
        ch = self._channels[topic]
        try:
            self._w.add_message(ch[0], t_ns, data, t_ns, ch[1])  # type: ignore[union-attr]
        except OSError as exc:
            self._abandon(exc, t_ns)
            self.dropped += 1
            self.dropped_frames += frames
            return
        ch[1] += 1
        self.messages += 1
        self._pending += 1
        self._pending_frames += frames
        self._chunk_len += len(data) + 31
        if self._pending == 1:
            self._chunk_t0 = t_ns
        elif t_ns - self._chunk_t0 >= self._chunk_ns or self._chunk_len >= self._chunk_bytes:
            self._sync(t_ns)

    def _sync(self, t_ns: int | None = None) -> None:
        """End the chunk, fsync; then rotate or stop if the file is too big, too long or the
        disk is nearly full."""
        w, f = self._w, self._f
        assert w is not None
        try:
            w.flush()
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        except OSError as exc:
            self._abandon(exc, t_ns if t_ns is not None else self._chunk_t0)
            return
        self.flushed_messages += self._pending
        self._pending = self._pending_frames = 0
        self._chunk_len = 0
        t = t_ns if t_ns is not None else self._chunk_t0
        if self._free_bytes() < self._min_free:
            log.warning("%s: less than %d bytes free: logging stops until space returns",
                        self.directory, self._min_free)
            self._finish()
            self._set_disk_full(t)
        elif self._single is None and (size >= self._max_file_bytes or t - self._file_t0 >= self._max_file_ns):
            self._finish()

    def _free_bytes(self) -> int:
        try:
            st = os.statvfs(self.directory)
        except OSError:
            return 1 << 62
        return st.f_bavail * st.f_frsize

    def _set_disk_full(self, t_ns: int) -> None:
        self.disk_full = True
        self._suspend(t_ns)

    def _suspend(self, t_ns: int) -> None:
        self._suspended = True
        self._next_try = t_ns + self._retry_ns

    def _next_name(self, t_ns: int) -> Path:
        if self._single is not None:
            return self._single
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_ns // 1_000_000_000))
        # the names sort in the order the files were written (retention removes the first in
        # that order): never before the newest log there, even on a clock behind it (stepped
        # back, or a restart on a clock behind the last run's); the file's own times stay true
        newest = max((p.name for p in self.directory.glob("navd-*.mcap")), default="")
        if len(newest) == 31 and newest[21] == "-" and newest[22:26].isdigit() and "navd-" + stamp <= newest[:21]:
            stamp = newest[5:21]
            self._seq = max(self._seq, int(newest[22:26]))
        while True:
            self._seq += 1
            p = self.directory / f"navd-{stamp}-{self._seq:04d}.mcap"
            if not p.exists():
                return p

    def _open(self, t_ns: int) -> bool:
        if self._suspended:
            if t_ns < self._next_try:
                return False
            if self._free_bytes() < self._min_free:
                self._next_try = t_ns + self._retry_ns
                return False
            log.info("%s: logging resumes", self.directory)
        elif self._free_bytes() < self._min_free:
            self._set_disk_full(t_ns)
            return False
        if self._single is not None and self.files:
            # one-file mode after a disk-full: never overwrite the first part
            first = self.files[0]
            self._single = first.with_name(f"{first.stem}-{len(self.files):04d}.mcap")
        path = self._next_name(t_ns)
        try:
            f = open(path, "wb")
        except OSError as exc:
            self._abandon(exc, t_ns)
            return False
        self._f, self._path = f, path
        self.files.append(path)
        try:
            # NavLog ends the chunks itself (each is fsync'ed), so the writer has no chunk size
            w = ChunkedWriter(f, compression=self._compression)
            w.start(profile="", library=f"navd {__version__}")
            schema_ids: dict[str, int] = {}
            self._channels = {}
            for topic, schema in self._topics.items():
                if schema not in schema_ids:
                    schema_ids[schema] = w.register_schema(schema, "jsonschema", load_schema_bytes(schema))
                self._channels[topic] = [w.register_channel(topic, "json", schema_ids[schema]), 0]
            for name, data in self._config_files.items():
                media = _MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")
                w.add_attachment(create_time=0, log_time=t_ns, name=name, media_type=media, data=data)
            md = dict(self._metadata)
            md["start_utc"] = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t_ns // 1_000_000_000)) + (
                f".{t_ns % 1_000_000_000:09d}Z")
            md["file_index"] = str(len(self.files) - 1)
            w.add_metadata("navd", md)
            # schemas and channels sit in the first chunk; put them on disk with the attachments
            w.flush()
            f.flush()
            os.fsync(f.fileno())
        except OSError as exc:
            self._w = w if "w" in locals() else None
            self._abandon(exc, t_ns)
            return False
        self._w = w
        self._file_t0 = t_ns
        self._pending = self._pending_frames = 0
        self._chunk_len = 0
        self.disk_full = self._suspended = False
        return True

    def _finish(self) -> None:
        w, f, path = self._w, self._f, self._path
        if w is None:
            return
        self._w = self._f = self._path = None
        try:
            w.finish()
            f.flush()
            os.fsync(f.fileno())
            f.close()
        except OSError as exc:
            self.last_error = exc
            log.warning("%s: cannot finalise the log (%s): it will be repaired at the next start", path, exc)
            self._close_quietly(f)
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                self._set_disk_full(self._file_t0)
            return
        self.flushed_messages += self._pending
        self._pending = self._pending_frames = 0
        if self._single is None:
            self._enforce_retention()

    def _abandon(self, exc: OSError, t_ns: int) -> None:
        """A write failed: keep what is on disk, drop the chunk in memory, retry later."""
        self.last_error = exc
        self.dropped += self._pending
        self.dropped_frames += self._pending_frames
        self._pending = self._pending_frames = 0
        self._chunk_len = 0
        if self._f is not None:
            self._close_quietly(self._f)
        log.warning("%s: log write failed (%s): messages are dropped until it works again",
                    self._path or self.directory, exc)
        self._w = self._f = self._path = None
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            self._set_disk_full(t_ns)
        else:  # EIO, a removed directory...: the same back-off, without the disk-full flag
            self._suspend(t_ns)

    @staticmethod
    def _close_quietly(f: Any) -> None:
        try:
            f.close()
        except OSError:
            try:
                os.close(f.fileno())
            except (OSError, ValueError):
                pass

    def _enforce_retention(self) -> None:
        if self._retention is None:
            return
        logs = sorted(self.directory.glob("navd-*.mcap"))
        sizes = []
        for p in logs:
            try:
                sizes.append(p.stat().st_size)
            except OSError:
                sizes.append(0)
        total = sum(sizes)
        for p, size in zip(logs, sizes):
            if total <= self._retention:
                break
            if p == self._path:
                continue
            try:
                p.unlink()
                total -= size
                log.info("%s: removed by retention (%d bytes kept at most)", p, self._retention)
            except OSError as exc:
                log.warning("%s: cannot remove for retention: %s", p, exc)
