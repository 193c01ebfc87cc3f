"""Reading navd's MCAP logs, complete or cut short by a crash.

Messages are read in file order (the order navd wrote them, which is the order it processed its
inputs: what a replay wants), with mcap's stream reader, so a file without its summary (killed,
power lost) reads up to its last complete chunk; CRCs of chunks are checked, so a torn chunk at
the end is dropped, never half-read.

    for topic, log_time_ns, msg in read_log(path): ...
    for frame in iter_can_frames(path): ...          # one dict per CAN frame, batches expanded
    attachments(path) -> {name: bytes};  metadata(path) -> {name: {key: value}}
    summarize(path) -> LogSummary                    # counts, times, complete or not
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from ..errors import LogError
from .writer import CAN_KEYS

try:  # zstd errors are not McapError
    import zstandard

    _DECODE_ERRORS: tuple[type[BaseException], ...] = (zstandard.ZstdError,)
except ImportError:  # pragma: no cover
    _DECODE_ERRORS = ()

#: what a torn tail raises inside mcap's stream reader
TRUNCATION_ERRORS = (McapError, EOFError, struct.error, ValueError, RuntimeError) + _DECODE_ERRORS


@dataclass
class RecordScan:
    """Everything read from one file by ``scan_records``."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False
    #: why reading stopped early (None for a complete file)
    error: str | None = None


def scan_records(path: str | os.PathLike, scan: RecordScan | None = None) -> Iterator[Any]:
    """Yield the records of ``path`` in file order (chunks opened), filling ``scan`` as it goes;
    stops quietly at a torn tail (``scan.error`` says why, ``scan.complete`` stays False)."""
    scan = scan if scan is not None else RecordScan()
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise LogError(f"{path}: cannot open the log: {exc}") from exc
    with f:
        records = StreamReader(f, validate_crcs=True).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                scan.complete = True
                return
            except TRUNCATION_ERRORS as exc:
                scan.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            if isinstance(rec, Schema):
                scan.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                scan.channels[rec.id] = rec
            elif isinstance(rec, Attachment):
                scan.attachments.append(rec)
            elif isinstance(rec, Metadata):
                scan.metadata.append(rec)
            elif isinstance(rec, Header):
                scan.header = rec
            elif isinstance(rec, Footer):
                pass
            yield rec


def read_log(path: str | os.PathLike, topics: Iterable[str] | None = None,
             scan: RecordScan | None = None) -> Iterator[tuple[str, int, dict]]:
    """Yield ``(topic, log_time_ns, message)`` for each message of ``path`` in file order.

    topics: only these topics (None = all). A file cut short yields up to its last whole chunk.
    """
    want = set(topics) if topics is not None else None
    scan = scan if scan is not None else RecordScan()
    for rec in scan_records(path, scan):
        if isinstance(rec, Message):
            ch = scan.channels.get(rec.channel_id)
            if ch is None:
                raise LogError(f"{path}: message on unknown channel {rec.channel_id}")
            if want is not None and ch.topic not in want:
                continue
            if ch.message_encoding != "json":
                raise LogError(f"{path}: channel {ch.topic}: encoding {ch.message_encoding!r}, not json")
            yield ch.topic, rec.log_time, json.loads(rec.data)


def expand_can(msg: dict) -> list[dict]:
    """The frames of one /can/rx or /can/tx message (navd.CanFrameBatch or navd.CanFrame)."""
    if "n" not in msg:
        return [msg]
    cols = [msg[k] for k in CAN_KEYS]
    return [dict(zip(CAN_KEYS, row)) for row in zip(*cols)]


def iter_can_frames(path: str | os.PathLike, topic: str = "/can/rx") -> Iterator[dict]:
    """Every CAN frame of ``topic`` as {t, id, extended, dlc, data (hex), channel, error,
    remote}, in the order received."""
    for _, _, msg in read_log(path, topics=(topic,)):
        yield from expand_can(msg)


def attachments(path: str | os.PathLike) -> dict[str, bytes]:
    """The attachments of ``path``: name -> data (config, car profile, DBCs)."""
    scan = RecordScan()
    for _ in scan_records(path, scan):
        pass
    return {a.name: a.data for a in scan.attachments}


def metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records of ``path``: name -> {key: value} (``navd``: version, config_sha256,
    start_utc...)."""
    scan = RecordScan()
    for _ in scan_records(path, scan):
        pass
    return {m.name: dict(m.metadata) for m in scan.metadata}


@dataclass
class LogSummary:
    """What one file holds. Times in ns since the UTC epoch."""

    path: Path
    complete: bool
    error: str | None
    counts: dict[str, int]
    can_frames: dict[str, int]
    first_ns: int | None
    last_ns: int | None
    attachments: list[str]
    metadata: dict[str, dict[str, str]]
    schemas: dict[str, str]  # topic -> schema name


def summarize(path: str | os.PathLike) -> LogSummary:
    """Message counts per topic, CAN frames per CAN topic, first/last log time, attachments,
    metadata, and whether the file ended with its footer."""
    scan = RecordScan()
    counts: dict[str, int] = {}
    frames: dict[str, int] = {}
    first = last = None
    for topic, t, msg in read_log(path, scan=scan):
        counts[topic] = counts.get(topic, 0) + 1
        if topic.startswith("/can/"):
            frames[topic] = frames.get(topic, 0) + int(msg.get("n", 1))
        first = t if first is None else min(first, t)
        last = t if last is None else max(last, t)
    schemas = {c.topic: scan.schemas[c.schema_id].name if c.schema_id in scan.schemas else ""
               for c in scan.channels.values()}
    return LogSummary(Path(path), scan.complete, scan.error, counts, frames, first, last,
                      [a.name for a in scan.attachments], {m.name: dict(m.metadata) for m in scan.metadata},
                      schemas)
