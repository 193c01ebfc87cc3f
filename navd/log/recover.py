"""Finding and repairing MCAP logs left unfinished by a crash (kill -9, power loss, full disk).

An unfinished file has no footer and no closing magic: its summary (statistics, chunk and
message indexes) was never written, so indexed readers refuse it, but every chunk that reached
the disk is whole (NavLog fsyncs at each chunk boundary). ``repair(path)`` reads it with the
stream reader up to the last whole chunk and writes a finalised file with every recoverable
schema, channel, message (log/publish time and sequence kept), attachment and metadata record,
plus a metadata record ``navd.repair`` saying what was done.

The repaired file is written beside the original as ``<name>.repair`` (not matched by
``*.mcap``), fsync'ed, then renamed over the original with ``os.replace``: at every instant the
path holds either the broken file or the whole repaired one, never a mix. A file with no MCAP
magic at all (killed before its first write) holds nothing and is removed.

The daemon calls ``for p in find_unfinished(log_dir): repair(p)`` at start; no external tool.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message
from mcap.writer import CompressionType, Writer

from navd.errors import LogError
from navd.log.reader import RecordScan, scan_records

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
#: footer record: opcode 0x02, length 20, summary_start, summary_offset_start, summary_crc
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4


@dataclass
class RepairReport:
    """What ``repair`` did to one file."""

    path: Path
    #: "repaired", "removed" (nothing recoverable) or "none" (already finalised)
    action: str
    messages: int
    attachments: int
    metadata: int
    channels: int
    bytes_before: int
    bytes_after: int
    #: why the stream reader stopped (the torn tail)
    reason: str | None


def is_finalised(path: str | os.PathLike) -> bool:
    """True if ``path`` starts with the MCAP magic and ends with a footer record + magic."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < 8 + _FOOTER_LEN + 8:
                return False
            f.seek(size - 8 - _FOOTER_LEN)
            tail = f.read(_FOOTER_LEN + 8)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc}") from exc
    return (head == MAGIC and tail[-8:] == MAGIC and tail[0] == 0x02
            and int.from_bytes(tail[1:9], "little") == 20)


def find_unfinished(directory: str | os.PathLike) -> list[Path]:
    """The ``*.mcap`` files of ``directory`` that are not finalised, oldest name first."""
    d = Path(directory)
    if not d.is_dir():
        return []
    return [p for p in sorted(d.glob("*.mcap")) if p.is_file() and not is_finalised(p)]


def _compression_of(path: Path) -> CompressionType:
    """The compression of the file's first chunk (zstd if none is found)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from navd.log.reader import TRUNCATION_ERRORS

    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, emit_chunks=True).records:
                if isinstance(rec, Chunk):
                    return {"lz4": CompressionType.LZ4, "": CompressionType.NONE}.get(
                        rec.compression, CompressionType.ZSTD)
    except TRUNCATION_ERRORS:
        pass
    return CompressionType.ZSTD


def repair(path: str | os.PathLike) -> RepairReport:
    """Rewrite the unfinished MCAP file ``path`` as a finalised one, in place (atomically)."""
    # long: the repair's steps in order (read what is whole, write it anew, swap), each with its error
    path = Path(path)
    try:
        before = path.stat().st_size
    except OSError as exc:
        raise LogError(f"{path}: cannot repair: {exc}") from exc
    if is_finalised(path):
        return RepairReport(path, "none", 0, 0, 0, 0, before, before, None)
    with open(path, "rb") as f:
        head = f.read(8)
    if head != MAGIC:
        path.unlink()
        return RepairReport(path, "removed", 0, 0, 0, 0, before, 0, "no MCAP magic")

    tmp = path.with_name(path.name + ".repair")
    scan = RecordScan()
    n = 0
    try:
        with open(tmp, "wb") as out:
            w = Writer(out, compression=_compression_of(path))
            started = False
            schema_map: dict[int, int] = {}
            channel_map: dict[int, int] = {}

            def copy_channel(ch: Channel) -> None:
                """Register a channel of the scan (and its schema, once) with the new file."""
                if ch.schema_id and ch.schema_id not in schema_map:
                    s = scan.schemas[ch.schema_id]
                    schema_map[s.id] = w.register_schema(s.name, s.encoding, s.data)
                channel_map[ch.id] = w.register_channel(
                    ch.topic, ch.message_encoding, schema_map.get(ch.schema_id, 0), dict(ch.metadata))

            for rec in scan_records(path, scan):
                if not started and scan.header is not None:
                    w.start(profile=scan.header.profile, library=scan.header.library)
                    started = True
                if isinstance(rec, Message):
                    ch = scan.channels[rec.channel_id]
                    if ch.id not in channel_map:
                        copy_channel(ch)
                    w.add_message(channel_map[ch.id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    n += 1
            if not started:
                w.start()
            # channels with no recovered message are kept too, so the topic list stays whole
            for ch in scan.channels.values():
                if ch.id not in channel_map:
                    copy_channel(ch)
            for a in scan.attachments:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
            for m in scan.metadata:
                w.add_metadata(m.name, dict(m.metadata))
            w.add_metadata("navd.repair", {"bytes_before": str(before), "messages": str(n),
                                           "reason": scan.error or ""})
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise LogError(f"{path}: cannot write the repaired log: {exc}") from exc
    return RepairReport(path, "repaired", n, len(scan.attachments), len(scan.metadata), len(scan.channels),
                        before, path.stat().st_size, scan.error)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
