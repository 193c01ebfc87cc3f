"""Reading navd's MCAP logs, complete or cut short by a crash.

Messages are read in file order (the order navd wrote them, which is the order it processed its
inputs: what a replay wants), record after record as a stream, so a file without its summary
(killed, power lost) reads up to its last complete chunk; CRCs of chunks are checked, so a torn
chunk at the end is dropped, never half-read. The records are framed and chunks opened here (mcap's
record classes parse each record), to bound them: a chunk that says it holds more than
``MAX_CHUNK_BYTES``, or that decompresses to more than it says, is refused before the memory is
taken (a 68 KB file can hold a 2 GB zstd chunk), and so is a chunk holding records other than
schemas, channels and messages.

    for topic, log_time_ns, msg in read_log(path): ...
    for frame in iter_can_frames(path): ...          # one dict per CAN frame, batches expanded
    attachments(path) -> {name: bytes};  metadata(path) -> {name: {key: value}}
    summarize(path) -> LogSummary                    # counts, times, complete or not
"""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError
from mcap.writer import MCAP0_MAGIC

from navd.errors import LogError
from navd.textsafe import printable
from navd.log.records import CAN_KEYS

try:  # zstd errors are not McapError
    import zstandard

    _DECODE_ERRORS: tuple[type[BaseException], ...] = (zstandard.ZstdError,)
except ImportError:  # pragma: no cover
    zstandard = None
    _DECODE_ERRORS = ()
try:
    import lz4.frame as lz4_frame  # type: ignore[import-untyped]
except ImportError:  # pragma: no cover - lz4 is optional
    lz4_frame = None

#: the most one chunk may hold uncompressed (bytes). navd ends a chunk at 512 KiB (the daemon)
#: or 4 MiB (a replay) of messages, plus the one message that crossed the line: 64 MiB leaves a
#: foreign writer sixteen times a replay's, and keeps a hostile file from taking gigabytes
MAX_CHUNK_BYTES = 64 * 1024 * 1024

#: a record's head (opcode, length) and a message's fields before its data (channel id,
#: sequence, log time, publish time), as the MCAP specification lays them out
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_FIELDS = struct.Struct("<HIQQ")
#: the longest record read from a file that is not a regular one (no size to check against):
#: mcap's reader's default limit
_MAX_STREAM_RECORD = 4 * 1024**3
#: the records outside chunks, by opcode (a Message is read with its length)
_READERS = {Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
            Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.MESSAGE_INDEX: MessageIndex.read,
            Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.ATTACHMENT: Attachment.read,
            Opcode.ATTACHMENT_INDEX: AttachmentIndex.read, Opcode.STATISTICS: Statistics.read,
            Opcode.METADATA: Metadata.read, Opcode.METADATA_INDEX: MetadataIndex.read,
            Opcode.SUMMARY_OFFSET: SummaryOffset.read, Opcode.DATA_END: DataEnd.read}

#: what a torn tail raises while its records are read (mcap's record classes, zstd, lz4)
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
    stops quietly at a torn tail (``scan.error`` says why, ``scan.complete`` stays False).

    The records are framed here (mcap's record classes parse each one): a record that runs past
    the end of the file is a torn tail, found from its length before anything is read, and so are
    zeros where a record should start (a tail the filesystem never wrote: mcap's reader took each
    9 zero bytes for an unknown record, 0.4 s of CPU a megabyte). The data section's CRC, where
    the file has one, is checked as mcap's reader does."""
    # long: one pass over the file's records, its framing checks beside the reads they guard
    scan = scan if scan is not None else RecordScan()
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise LogError(f"{printable(os.fspath(path))}: cannot open the log: {exc}") from exc
    with f:
        st = os.fstat(f.fileno())
        size = st.st_size if stat.S_ISREG(st.st_mode) else None
        magic = f.read(len(MCAP0_MAGIC))
        if magic != MCAP0_MAGIC:
            scan.error = f"InvalidMagic: not an MCAP file (it starts with {printable(magic, 40)})" if magic else "empty"
            return
        offset = len(magic)
        crc: int | None = zlib.crc32(magic)  # of the data section, up to its DataEnd record
        head_size = _RECORD_HEAD.size
        while True:
            head = f.read(head_size)
            if len(head) < head_size:
                scan.error = f"EndOfFile: the file ends at byte {offset + len(head)}, where a record should start"
                return
            op, length = _RECORD_HEAD.unpack(head)
            if op == 0:
                scan.error = f"zeros at byte {offset}, where a record should start (a tail never written?)"
                return
            if length > (size - offset - head_size if size is not None else _MAX_STREAM_RECORD):
                scan.error = (f"EndOfFile: the record at byte {offset} (opcode {op:#04x}, {length} bytes) runs past "
                              "the end of the file")
                return
            body = f.read(length)
            try:
                if len(body) < length:
                    raise EOFError(f"the record at byte {offset} is cut off")
                rec = _record(op, body)
                if isinstance(rec, DataEnd):
                    if rec.data_section_crc and crc is not None and rec.data_section_crc != crc:
                        raise CRCValidationError(rec.data_section_crc, crc, rec)
                    crc = None
                elif crc is not None:
                    crc = zlib.crc32(body, zlib.crc32(head, crc))
                inner = _open_chunk(path, rec, offset) if isinstance(rec, Chunk) else () if rec is None else (rec,)
            except TRUNCATION_ERRORS as exc:
                scan.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            offset += head_size + length
            for r in inner:
                if isinstance(r, Schema):
                    scan.schemas[r.id] = r
                elif isinstance(r, Channel):
                    scan.channels[r.id] = r
                elif isinstance(r, Attachment):
                    scan.attachments.append(r)
                elif isinstance(r, Metadata):
                    scan.metadata.append(r)
                elif isinstance(r, Header):
                    scan.header = r
                yield r
            if isinstance(rec, Footer):
                end = f.read(len(MCAP0_MAGIC))
                if end != MCAP0_MAGIC:
                    scan.error = f"InvalidMagic: the footer is not followed by the magic (but {printable(end, 40)})"
                    return
                scan.complete = True
                return


def _record(op: int, body: bytes) -> Any:
    """The record of opcode ``op`` whose content is ``body`` (None for an opcode MCAP does not
    define: readers skip those, as the specification says)."""
    stream = ReadDataStream(io.BytesIO(body))
    if op == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    read = _READERS.get(op)
    return read(stream) if read is not None else None


def _open_chunk(path: str | os.PathLike, chunk: Chunk, offset: int) -> list[Any]:
    """The records of ``chunk`` (CRC checked), decompressed to at most the size it declares,
    which must be at most ``MAX_CHUNK_BYTES``: else a LogError naming the file and the chunk's
    offset. A torn or corrupt chunk raises one of TRUNCATION_ERRORS, as mcap's reader would."""
    declared = chunk.uncompressed_size
    where = f"{printable(os.fspath(path))}: the chunk at byte {offset}"
    if declared > MAX_CHUNK_BYTES:
        raise LogError(f"{where} says it holds {declared} bytes uncompressed, more than the "
                       f"{MAX_CHUNK_BYTES} a log's chunk may: refused, not decompressed")
    if chunk.compression == "zstd" and zstandard is not None:
        # a frame that states its size is decompressed into that much (as mcap's reader does):
        # check the size first; one that does not is read as a stream, one byte past the cap
        size = zstandard.frame_content_size(chunk.data)
        if size > declared:
            raise LogError(f"{where} decompresses to {size} bytes, more than the {declared} it declares")
        if size >= 0:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=declared)
        else:
            parts, n = [], 0
            with zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True) as r:
                while n <= declared and (part := r.read(declared + 1 - n)):
                    parts.append(part)
                    n += len(part)
            if n > declared:
                raise LogError(f"{where} decompresses to more than the {declared} bytes it declares")
            data = b"".join(parts)
    elif chunk.compression == "lz4" and lz4_frame is not None:
        data = lz4_frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=declared + 1)
        if len(data) > declared:
            raise LogError(f"{where} decompresses to more than the {declared} bytes it declares")
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise LogError(f"{where} is compressed with {printable(repr(chunk.compression), 40)}, which this navd "
                       "cannot read (zstd, lz4 or none)")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(chunk.uncompressed_crc, zlib.crc32(data), chunk)  # torn, as before
    return _chunk_records(where, data)


def _chunk_records(where: str, data: bytes) -> list[Any]:
    """The records of a chunk's data. A chunk holds schemas, channels and messages only (the
    MCAP specification): any other record is a LogError, as is a record that runs past the end
    (its CRC was right: the chunk was written so). mcap's reader would skip an unknown record
    and go on, which a chunk of 64 MiB of zeros turns into 7 million records and 10 s."""
    out: list[Any] = []
    i, n = 0, len(data)
    head, fields = _RECORD_HEAD, _MESSAGE_FIELDS
    while i < n:
        if n - i < head.size:
            raise LogError(f"{where}: a record at byte {i} of its data is cut off")
        op, length = head.unpack_from(data, i)
        start, end = i + head.size, i + head.size + length
        if end > n:
            raise LogError(f"{where}: the record at byte {i} of its data runs past the chunk's end")
        if op == Opcode.MESSAGE:
            if length < fields.size:
                raise LogError(f"{where}: the message at byte {i} of its data is {length} bytes, shorter than "
                               "its fields")
            channel_id, sequence, log_time, publish_time = fields.unpack_from(data, start)
            out.append(Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                               publish_time=publish_time, data=data[start + fields.size:end]))
        elif op == Opcode.SCHEMA:
            out.append(Schema.read(ReadDataStream(io.BytesIO(data[start:end]))))
        elif op == Opcode.CHANNEL:
            out.append(Channel.read(ReadDataStream(io.BytesIO(data[start:end]))))
        else:
            raise LogError(f"{where} holds a record of opcode {op:#04x} and {length} bytes at byte {i} of its "
                           "data: a chunk holds only schemas, channels and messages")
        i = end
    return out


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
                raise LogError(f"{printable(os.fspath(path))}: message on unknown channel {rec.channel_id}")
            if want is not None and ch.topic not in want:
                continue
            if ch.message_encoding != "json":
                raise LogError(f"{printable(os.fspath(path))}: channel {printable(ch.topic)}: "
                               f"encoding {printable(repr(ch.message_encoding))}, not json")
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
