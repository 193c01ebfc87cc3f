"""NavLog: a navd run's log records as MCAP files (what is logged, and how: ``navd.log.records``).

Files: in directory mode a new file ``navd-YYYYmmddTHHMMSSZ-NNNN.mcap`` (UTC of its first
message, NNNN a sequence number) is started when the current one exceeds ``max_file_bytes`` or
``max_file_s``; each file is self-contained (header, every schema and channel, the attachments:
configuration, car profile, DBCs; metadata record ``navd``: version, config_sha256, start_utc,
plus what the caller gives). After each rotation the oldest ``navd-*.mcap`` files of the directory
are removed until the directory holds at most ``retention_bytes``. Given a path ending in
``.mcap``, NavLog writes exactly that one file (no rotation, no retention). The records are
written by ``navd.log.chunked.ChunkedWriter``: the bytes of the mcap library's writer, with a
message path a fifth of its cost.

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

import errno
import hashlib
import json
import logging
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType

from navd import __version__
from navd.errors import LogError
from navd.log.chunked import ChunkedWriter
from navd.log.canframes import CanBatches, frame_row, rx_fields, step_frames
from navd.log.records import (
    TOPICS,
    Record,
    alert_messages,
    diagnostics_message,
    event_message,
    fix_messages,
    jsonable,
    load_schema_bytes,
    state_messages,
    status_message,
    update_record,
)

log = logging.getLogger(__name__)

_MEDIA_TYPES = {".yaml": "application/yaml", ".yml": "application/yaml", ".json": "application/json",
                ".dbc": "text/plain", ".toml": "application/toml"}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                "": CompressionType.NONE}


class NavLog:
    """The MCAP log of one navd run, a ``navd.log.records.LogSink`` (see the module docstring).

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
    can_batch_s, can_batch_max: a CAN batch's time span and size (``navd.log.canframes``).
    encoder: what makes the frames of ``can_tx_of`` records (a ``navd.io.can.encoder.NavdEncoder``:
        a replay's, whose pipeline leaves its frames to the log).
    """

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
        encoder: Any = None,
    ):
        # long: every setting, counter and piece of file state of the log, each set once here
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
        per_frame = can_encoding == "frame"
        self._topics = dict(TOPICS)
        if per_frame:
            self._topics["/can/rx"] = self._topics["/can/tx"] = "navd.CanFrame"
        self._can = CanBatches(self._add, per_frame, can_batch_s, can_batch_max)
        self._encoder = encoder
        # a record's kind -> the method that writes it (records.KINDS)
        self._kinds = {"can_rx": self.can_rx, "can_tx": self.can_tx, "can_tx_of": self.can_tx_of,
                       "state": self.state, "alert": self.alert,
                       "status": self.status, "gnss_fix": self.gnss_fix, "diagnostics": self.diagnostics,
                       "update_diagnostics": self.update_diagnostics, "event": self.event}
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
    # ---- the records ----------------------------------------------------------------------
    def write(self, records: Iterable[Record]) -> None:
        """Each record (``(kind, args)``, ``navd.log.records.KINDS``), in order."""
        kinds = self._kinds
        for kind, args in records:
            kinds[kind](*args)

    def received(self, rows: Sequence[tuple], upto: int) -> None:
        """``LogSink.received``: rows[:upto] were received (they join their batches when the
        log next writes anything else, or flushes, or closes, or is asked its ``flags()``; only
        the counters read as attributes leave them out until then)."""
        self._can.received(rows, upto)

    def can_rx(self, msg: Any) -> None:
        """One received CAN frame (``can.Message``; its timestamp in UTC epoch seconds)."""
        can = self._can  # can_rx_fields written out: a call less for each frame the daemon gets
        if can.mark > can.done:
            can.take()
        can.rx_row(rx_fields(msg))

    def can_rx_fields(self, row: tuple) -> None:
        """``can_rx`` of the message whose fields are ``row`` (``rx_fields``: what the log
        process is sent of a received frame)."""
        self._can.take()
        self._can.rx_row(row)

    def can_tx(self, frames: Sequence[Any]) -> None:
        """The CAN frames an output step sent (``can.Message``, timestamp = time sent), in order."""
        self._can.tx_rows([frame_row(msg) for msg in frames])

    def can_tx_of(self, state: Any, alerts: Any, t: float, status: Any) -> None:
        """The frames of an output step, made here of what they are made of (``step_frames``)."""
        if self._encoder is None:
            raise LogError(f"{self._path or self.directory}: a can_tx_of record, and no encoder to make its frames")
        self.can_tx(step_frames(self._encoder, state, alerts, t, status))

    def gnss_fix(self, fix: Any, raw: str | None = None) -> None:
        """A GNSS fix (``navd.estimator.inputs.GnssFix``) and the raw sentence/report it came
        from: /gnss/input, and /gnss/fix for a fix with a position."""
        for m in fix_messages(fix, raw):
            self._add(*m)

    def state(self, est: Mapping[str, Any]) -> None:
        """One output step: /nav/state, /nav/fix, /nav/pose (``records.state_messages``)."""
        for m in state_messages(est):
            self._add(*m)

    def alert(self, t: float, name: str, active: bool, level: str | int, text: str = "") -> None:
        """A change of alert ``name``: /nav/alerts (navd.Alert) and /nav/events (foxglove.Log)."""
        for m in alert_messages(t, name, active, level, text):
            self._add(*m)

    def event(self, t: float, level: str | int, message: str, name: str = "navd") -> None:
        """A free-form event (reset, mode change) on /nav/events as foxglove.Log."""
        self._add(*event_message(t, level, message, name))

    def diagnostics(self, t: float, d: Mapping[str, Any]) -> None:
        """Innovations, gate verdicts, rejected inputs, resets at time t (/nav/diagnostics)."""
        self._add(*diagnostics_message(t, d))

    def update_diagnostics(self, u: Any) -> None:
        """One measurement update's diagnostics (``navd.estimator.ekf.UpdateResult``) on
        /nav/diagnostics: kind, verdict, NIS, gate, the innovation and its standard deviations."""
        self.diagnostics(u.t, update_record(u.kind, u.verdict, u.nis, u.gate, u.innovation, u.S_diag))

    def status(self, t: float, d: Mapping[str, Any]) -> None:
        """A status report at time t (/nav/status); the log's own flags are added as log_*."""
        self._add(*status_message(t, d, self.flags()))

    def flags(self) -> dict[str, Any]:
        """The log's status: log_disk_full, log_dropped, log_error (errno name or None)."""
        self._can.take()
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
        self._can.flush()
        if self._w is not None and self._pending:
            self._sync()

    def close(self) -> None:
        """Write everything pending and finalise the file (summary, indexes, footer)."""
        if self._closed:
            return
        self._can.flush()
        self._finish()
        self._closed = True

    def __enter__(self) -> NavLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- the file -------------------------------------------------------------------------
    def _add(self, topic: str, t_ns: int, data: bytes, frames: int = 0) -> None:
        """Hand one message to the writer; ``frames``: CAN frames it holds (for the counts)."""
        if self._closed:
            raise LogError(f"{self._path or self.directory}: message on {topic} after close()")
        can = self._can
        if can.mark > can.done:  # received frames come before this message
            can.take()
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

