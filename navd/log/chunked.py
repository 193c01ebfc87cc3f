"""An MCAP writer with a fast message path: the bytes of ``mcap.writer.Writer``, faster.

``ChunkedWriter`` writes exactly the file ``mcap.writer.Writer`` writes with the options
``NavLog`` uses (chunked; zstd, lz4 or no compression; every index; schemas, channels and
statistics repeated in the summary; summary offsets; chunk and summary CRCs, no data-section
CRC), byte for byte: tests/test_mcaplog_chunked.py compares the two on random sequences of
records. Every record but the message is written by the mcap library's own record classes.

Why: for a message the library builds a ``Message`` dataclass and makes a dozen Python calls
(a struct.pack and a write for each field, seeks to patch the length): 8.8 us a message, and a
60 s RAV4 replay writes 13,000. Here a message is one struct.pack and two appends to the
chunk's bytearray: 1.7 us (13,000 900-byte messages, median of 7 runs each).

Chunks end only when ``flush()`` or ``finish()`` is called: NavLog decides where a chunk ends
(and fsyncs it), so there is no size limit here.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO, Any

from mcap.data_stream import RecordBuilder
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
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC, CompressionType

try:
    import zstandard
except ImportError:  # pragma: no cover - a dependency of mcap's zstd support
    zstandard = None
try:
    import lz4.frame as lz4_frame  # type: ignore[import-untyped]
except ImportError:  # pragma: no cover - lz4 is optional
    lz4_frame = None

from navd.errors import LogError

#: zstd's level for the chunks. navd's chunks are JSON full of floats: level 1 compressed the
#: RAV4 replay's 16.6 MB of chunks to 2.89 MB in 35 ms, the library's default level 3 to
#: 3.06 MB in 61 ms (lz4: 5.07 MB in 24 ms), so the fastest level is also the smallest here
ZSTD_LEVEL = 1

#: a Message record's head: opcode, record length, channel id, sequence, log and publish time
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
#: a MessageIndex record's head: opcode, record length, channel id, byte length of its entries
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")


class ChunkedWriter:
    """``mcap.writer.Writer``'s interface as NavLog uses it (see the module docstring).

    stream: a binary file open for writing (its ``tell()`` gives the record offsets).
    compression: ``mcap.writer.CompressionType`` of every chunk.
    zstd_level: zstd's level (``ZSTD_LEVEL``; mcap's writer uses zstd's default, 3).
    """

    def __init__(self, stream: IO[bytes], compression: CompressionType = CompressionType.ZSTD,
                 zstd_level: int = ZSTD_LEVEL):
        if compression == CompressionType.ZSTD and zstandard is None:
            raise LogError("zstd compression needs the zstandard package")
        if compression == CompressionType.LZ4 and lz4_frame is None:
            raise LogError("lz4 compression needs the lz4 package")
        self._stream = stream
        self._compression = compression
        self._zstd = zstandard.ZstdCompressor(level=zstd_level) if compression == CompressionType.ZSTD else None
        self._records = RecordBuilder()  # records outside chunks, written at each _flush
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_indexes: list[ChunkIndex] = []
        # the chunk in progress: its records, and per channel (log time, offset) of its messages
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        # the file's statistics
        self._message_count = 0
        self._message_start = 0
        self._message_end = 0
        self._channel_counts: dict[int, int] = {}
        self._chunk_count = 0

    # ---- the records -----------------------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MCAP0_MAGIC)
        Header(profile, library).write(self._records)
        self._flush()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, data=data, encoding=encoding, name=name)
        self._schemas[schema_id] = schema
        self._in_chunk(schema)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel_id = len(self._channels) + 1
        channel = Channel(id=channel_id, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels[channel_id] = channel
        self._in_chunk(channel)
        return channel_id

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._flush()
        offset = self._stream.tell()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._records)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=self._records.count, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))
        self._flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._flush()
        offset = self._stream.tell()
        Metadata(name=name, metadata=data).write(self._records)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._records.count, name=name))
        self._flush()

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """One message into the chunk in progress (the fast path: see the module docstring)."""
        chunk = self._chunk
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index.append((log_time, len(chunk)))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence,
                                    log_time, publish_time)
        chunk += data
        # start and end times of the chunk and of the file (mcap's: the first message's time,
        # then the least; the end starts at 0)
        if not self._chunk_messages or log_time < self._chunk_start:
            self._chunk_start = log_time
        if not self._message_count or log_time < self._message_start:
            self._message_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        if log_time > self._message_end:
            self._message_end = log_time
        self._chunk_messages += 1
        self._message_count += 1
        counts = self._channel_counts
        counts[channel_id] = counts.get(channel_id, 0) + 1

    def flush(self) -> None:
        """End the chunk in progress (if it holds a message) and flush the stream (no fsync)."""
        self._end_chunk()
        self._flush()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer (the stream stays open)."""
        self._end_chunk()
        DataEnd(0).write(self._records)
        self._flush()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Any) -> None:
            start = summary.count
            for r in records:
                r.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=len(self._attachment_indexes), channel_count=len(self._channels),
            channel_message_counts=self._channel_counts, chunk_count=self._chunk_count,
            message_count=self._message_count, metadata_count=len(self._metadata_indexes),
            message_start_time=self._message_start, message_end_time=self._message_end,
            schema_count=len(self._schemas))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        data = summary.end()
        crc = zlib.crc32(data)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start if data else 0, offset_start),
                         crc)
        self._stream.write(data)
        Footer(summary_start=summary_start if data else 0, summary_offset_start=offset_start,
               summary_crc=crc).write(self._records)
        self._flush()
        self._stream.write(MCAP0_MAGIC)

    # ---- inside -------------------------------------------------------------------------------
    def _in_chunk(self, record: Any) -> None:
        """A schema or channel record, written into the chunk in progress (as mcap's writer does)."""
        rb = RecordBuilder()
        record.write(rb)
        self._chunk += rb.end()

    def _flush(self) -> None:
        self._stream.write(self._records.end())

    def _end_chunk(self) -> None:
        if not self._chunk_messages:
            return
        self._chunk_count += 1
        raw = self._chunk  # compressed and summed as it is: a bytes copy of it cost 2 ms a chunk
        if self._compression == CompressionType.ZSTD:
            name, packed = "zstd", self._zstd.compress(raw)
        elif self._compression == CompressionType.LZ4:
            name, packed = "lz4", lz4_frame.compress(raw)
        else:
            name, packed = "", bytes(raw)
        chunk = Chunk(compression=name, data=packed, message_start_time=self._chunk_start,
                      message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(raw),
                      uncompressed_size=len(raw))
        self._flush()
        start = self._stream.tell()
        chunk.write(self._records)
        index = ChunkIndex(message_start_time=self._chunk_start, message_end_time=self._chunk_end,
                           chunk_start_offset=start, chunk_length=self._records.count, message_index_offsets={},
                           message_index_length=0, compression=name, compressed_size=len(packed),
                           uncompressed_size=len(raw))
        self._flush()
        index_start = self._stream.tell()
        # the MessageIndex records, each packed whole: mcap's record class makes two calls per
        # message (a 60 s RAV4 replay's log holds 13,000 messages)
        parts = []
        length = 0
        for channel_id, records in self._chunk_index.items():
            index.message_index_offsets[channel_id] = index_start + length
            n = len(records)
            part = _MESSAGE_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 16 * n, channel_id, 16 * n) + \
                struct.pack(f"<{2 * n}Q", *[v for pair in records for v in pair])
            parts.append(part)
            length += len(part)
        index.message_index_length = length
        self._stream.write(b"".join(parts))
        self._chunk_indexes.append(index)
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0


__all__ = ["ChunkedWriter"]
