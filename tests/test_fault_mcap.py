"""A decompression bomb in an MCAP log: a chunk that holds (or says it holds) far more than a
log's chunk may is refused before its memory is taken, with an error naming the file and the
chunk's offset; review and replay exit with it, without a traceback.

The files are crafted here with the mcap library's record classes: a header, one chunk, the
data end and the footer. The 2 GiB zeros compress to 64 KiB with zstd.
"""

from __future__ import annotations

import subprocess
import sys
import zlib
from pathlib import Path

import lz4.frame
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, DataEnd, Footer, Header
from mcap.writer import MCAP0_MAGIC

from navd.errors import LogError
from navd.log.reader import MAX_CHUNK_BYTES, RecordScan, read_log, scan_records

GIB = 1 << 30
ZEROS = bytes(1 << 24)


def zstd_zeros(n: int, *, content_size: bool = True) -> bytes:
    """n zero bytes as one zstd frame (its header states n unless content_size is False)."""
    c = zstandard.ZstdCompressor(level=1, write_content_size=content_size).compressobj(
        size=n if content_size else -1)
    parts = [c.compress(ZEROS[:min(len(ZEROS), n - i)]) for i in range(0, n, len(ZEROS))]
    return b"".join(parts) + c.flush()


def write_chunk_file(path: Path, compression: str, data: bytes, declared: int, crc: int = 0) -> int:
    """A file of one chunk; returns the chunk's offset."""
    rb = RecordBuilder()
    Header("", "test_fault_mcap").write(rb)
    offset = len(MCAP0_MAGIC) + rb.count
    Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0,
          uncompressed_crc=crc, uncompressed_size=declared).write(rb)
    DataEnd(0).write(rb)
    Footer(0, 0, 0).write(rb)
    path.write_bytes(MCAP0_MAGIC + rb.end() + MCAP0_MAGIC)
    return offset


@pytest.fixture(scope="module")
def bomb(tmp_path_factory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("bomb") / "bomb.mcap"
    offset = write_chunk_file(path, "zstd", zstd_zeros(2 * GIB), 2 * GIB)
    return path, offset


def _refused(path: Path) -> str:
    with pytest.raises(LogError) as exc:
        for _ in scan_records(path, RecordScan()):
            pass
    return str(exc.value)


def test_a_2_gib_zstd_chunk_in_a_small_file_is_refused_unopened(bomb):
    path, offset = bomb
    assert path.stat().st_size < 70_000
    msg = _refused(path)
    assert msg == (f"{path}: the chunk at byte {offset} says it holds {2 * GIB} bytes uncompressed, more than "
                   f"the {MAX_CHUNK_BYTES} a log's chunk may: refused, not decompressed")
    with pytest.raises(LogError, match=f"chunk at byte {offset}"):
        list(read_log(path))


def _cli_peak(argv: list[str]) -> tuple[int, str, int]:
    """Run ``navd ARGV`` in a child Python; its exit status, stderr and peak RSS (KiB).

    The peak is the child's VmHWM, its own address space's: getrusage's ru_maxrss survives exec
    and so starts at the forking test process's size (700 MB late in a full suite)."""
    code = ("import re, sys\nfrom navd.cli import main\nrc = main(sys.argv[1:])\n"
            "hwm = re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)\n"
            "print('maxrss', hwm, file=sys.stderr)\nsys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300)
    *lines, last = p.stderr.strip().splitlines()
    assert last.startswith("maxrss ")
    return p.returncode, "\n".join(lines), int(last.split()[1])


@pytest.mark.parametrize("command", ["review", "replay"])
def test_review_and_replay_exit_74_naming_the_chunk_and_stay_small(bomb, tmp_path, command):
    path, offset = bomb
    argv = ["review", str(path), "--summary"] if command == "review" else \
        ["replay", str(path), "--out", str(tmp_path / "out.mcap")]
    rc, err, peak_kib = _cli_peak(argv)
    assert rc == 74, err
    assert "Traceback" not in err
    assert f"error: {path}: the chunk at byte {offset} says it holds {2 * GIB} bytes" in err
    # before the bound, a 1 GiB chunk of this kind took review to 1.09 GB; navd itself (numpy,
    # mcap, numba's import) is about 150 MB
    assert peak_kib < 400 * 1024, peak_kib


def test_a_zstd_frame_bigger_than_its_chunk_declares_is_refused(tmp_path):
    path = tmp_path / "lie.mcap"
    offset = write_chunk_file(path, "zstd", zstd_zeros(2 * GIB), 1 << 20)
    assert _refused(path) == (f"{path}: the chunk at byte {offset} decompresses to {2 * GIB} bytes, more than the "
                              f"{1 << 20} it declares")


def test_a_zstd_frame_without_its_size_is_cut_at_the_declared_size(tmp_path):
    path = tmp_path / "lie-unsized.mcap"
    data = zstd_zeros(64 << 20, content_size=False)
    assert zstandard.frame_content_size(data) == -1
    offset = write_chunk_file(path, "zstd", data, 1 << 20)
    assert _refused(path) == (f"{path}: the chunk at byte {offset} decompresses to more than the "
                              f"{1 << 20} bytes it declares")


def test_an_lz4_chunk_bigger_than_it_declares_is_refused(tmp_path):
    path = tmp_path / "lie.lz4.mcap"
    offset = write_chunk_file(path, "lz4", lz4.frame.compress(bytes(64 << 20)), 1 << 20)
    assert _refused(path) == (f"{path}: the chunk at byte {offset} decompresses to more than the "
                              f"{1 << 20} bytes it declares")


@pytest.mark.parametrize("compression", ["zstd", "zstd-unsized", "lz4", ""])
def test_a_chunk_of_the_size_it_declares_reads_in_every_compression(tmp_path, compression):
    """The bound refuses nothing honest: one message record of 1 MiB, exactly declared, read back
    byte for byte (CRC checked) whatever the compression."""
    from mcap.records import Channel, Message, Schema

    rb = RecordBuilder()
    Schema(id=1, name="s", encoding="jsonschema", data=b"{}").write(rb)
    Channel(id=1, topic="/t", message_encoding="json", schema_id=1, metadata={}).write(rb)
    payload = b'"' + b"x" * ((1 << 20) - 2) + b'"'
    Message(channel_id=1, sequence=0, log_time=5, publish_time=5, data=payload).write(rb)
    raw = rb.end()
    data = {"zstd": lambda: zstandard.ZstdCompressor().compress(raw),
            "zstd-unsized": lambda: zstandard.ZstdCompressor(write_content_size=False).compress(raw),
            "lz4": lambda: lz4.frame.compress(raw), "": lambda: raw}[compression]()
    path = tmp_path / "honest.mcap"
    write_chunk_file(path, compression.split("-")[0], data, len(raw), crc=zlib.crc32(raw))
    assert [(topic, t, len(msg)) for topic, t, msg in read_log(path)] == [("/t", 5, len(payload) - 2)]


def test_a_corrupt_chunk_is_still_the_end_of_a_torn_file_not_an_error(tmp_path):
    """A chunk whose CRC does not match (a torn write) ends the reading quietly, as before."""
    path = tmp_path / "torn.mcap"
    write_chunk_file(path, "zstd", zstandard.ZstdCompressor().compress(b"\x00" * 100), 100, crc=12345)
    scan = RecordScan()
    assert list(scan_records(path, scan))[0].library == "test_fault_mcap"
    assert not scan.complete and "crc validation failed" in scan.error


def test_a_chunk_of_zeros_within_the_bound_is_refused_at_its_first_record(tmp_path):
    """64 MiB of zeros (CRC right) in 2 KB: to mcap's reader 7.5 million empty records of an
    unknown type, skipped one by one (10 s of CPU, and the log said to be fine); a chunk holds
    only schemas, channels and messages."""
    path = tmp_path / "zeros.mcap"
    n = MAX_CHUNK_BYTES
    offset = write_chunk_file(path, "zstd", zstd_zeros(n), n, crc=zlib.crc32(bytes(n)))
    assert path.stat().st_size < 4096
    assert _refused(path) == (f"{path}: the chunk at byte {offset} holds a record of opcode 0x00 and 0 bytes at "
                              "byte 0 of its data: a chunk holds only schemas, channels and messages")


def test_a_chunk_holding_another_record_or_a_cut_one_is_refused(tmp_path):
    from mcap.records import Attachment

    rb = RecordBuilder()
    Attachment(create_time=0, log_time=0, name="a", media_type="", data=b"x").write(rb)
    raw = rb.end()
    path = tmp_path / "att.mcap"
    offset = write_chunk_file(path, "", raw, len(raw), crc=zlib.crc32(raw))
    assert _refused(path) == (f"{path}: the chunk at byte {offset} holds a record of opcode 0x09 and "
                              f"{len(raw) - 9} bytes at byte 0 of its data: a chunk holds only schemas, channels "
                              "and messages")
    cut = raw[:-1]
    offset = write_chunk_file(path, "", cut, len(cut), crc=zlib.crc32(cut))
    assert _refused(path) == f"{path}: the chunk at byte {offset}: the record at byte 0 of its data runs past the chunk's end"


def test_a_chunk_in_an_unknown_compression_is_refused(tmp_path):
    path = tmp_path / "brotli.mcap"
    offset = write_chunk_file(path, "brotli", b"\x1b\x00", 100)
    assert _refused(path) == (f"{path}: the chunk at byte {offset} is compressed with 'brotli', which this navd "
                              "cannot read (zstd, lz4 or none)")


def test_zeros_where_a_record_should_start_end_the_reading_there(tmp_path):
    """A log whose tail the filesystem never wrote (power lost): 20 MiB of zeros after a whole
    chunk. The chunk's message is read; the zeros are said, not read as 2.3 million empty
    records (mcap's reader: 8 s of CPU, then 'unpack requires a buffer of 8 bytes')."""
    from mcap.records import Channel, Message, Schema

    rb = RecordBuilder()
    Schema(id=1, name="s", encoding="jsonschema", data=b"{}").write(rb)
    Channel(id=1, topic="/t", message_encoding="json", schema_id=1, metadata={}).write(rb)
    Message(channel_id=1, sequence=0, log_time=5, publish_time=5, data=b'{"a": 1}').write(rb)
    raw = rb.end()
    rb = RecordBuilder()
    Header("", "test_fault_mcap").write(rb)
    Chunk(compression="", data=raw, message_start_time=5, message_end_time=5, uncompressed_crc=zlib.crc32(raw),
          uncompressed_size=len(raw)).write(rb)
    data = MCAP0_MAGIC + rb.end()
    path = tmp_path / "zero-tail.mcap"
    path.write_bytes(data + bytes(20 << 20))
    scan = RecordScan()
    assert [(t, m) for _, t, m in read_log(path, scan=scan)] == [(5, {"a": 1})]
    assert not scan.complete
    assert scan.error == f"zeros at byte {len(data)}, where a record should start (a tail never written?)"


def test_a_record_longer_than_the_file_is_a_torn_tail_found_before_reading(tmp_path):
    rb = RecordBuilder()
    Header("", "test_fault_mcap").write(rb)
    data = MCAP0_MAGIC + rb.end()
    path = tmp_path / "long.mcap"
    path.write_bytes(data + bytes([0x06]) + (1 << 62).to_bytes(8, "little") + b"x" * 100)
    scan = RecordScan()
    assert [type(r).__name__ for r in scan_records(path, scan)] == ["Header"]
    assert scan.error == (f"EndOfFile: the record at byte {len(data)} (opcode 0x06, {1 << 62} bytes) runs past the "
                          "end of the file")


def test_a_wrong_data_section_crc_and_a_missing_end_magic_are_said(tmp_path):
    rb = RecordBuilder()
    Header("", "test_fault_mcap").write(rb)
    DataEnd(12345).write(rb)
    path = tmp_path / "crc.mcap"
    path.write_bytes(MCAP0_MAGIC + rb.end())
    scan = RecordScan()
    list(scan_records(path, scan))
    assert not scan.complete and scan.error.startswith("CRCValidationError: crc validation failed in DataEnd")
    rb = RecordBuilder()
    Header("", "test_fault_mcap").write(rb)
    DataEnd(0).write(rb)
    Footer(0, 0, 0).write(rb)
    records = rb.end()
    path.write_bytes(MCAP0_MAGIC + records + b"MCAP")
    scan = RecordScan()
    assert [type(r).__name__ for r in scan_records(path, scan)] == ["Header", "DataEnd", "Footer"]
    assert not scan.complete and scan.error == "InvalidMagic: the footer is not followed by the magic (but MCAP)"
    path.write_bytes(MCAP0_MAGIC + records + MCAP0_MAGIC)
    scan = RecordScan()
    list(scan_records(path, scan))
    assert scan.complete and scan.error is None
