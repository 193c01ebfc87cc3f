"""navd's MCAP writer (``navd.log.chunked.ChunkedWriter``) against the mcap library's:
the same calls give the same file, byte for byte, and the library's reader reads it back."""

from __future__ import annotations

import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from navd.log.chunked import ChunkedWriter

NEVER = 1 << 62  # NavLog's chunk size: chunks end at flush() only


def _script(rng: random.Random) -> list[tuple]:
    """A random sequence of writer calls, as NavLog makes them: schemas and channels first,
    then attachments and metadata, then messages with flushes between (times not sorted)."""
    calls: list[tuple] = [("start", "", f"test {rng.random()}")]
    n_schemas = rng.randint(1, 4)
    for s in range(n_schemas):
        calls.append(("register_schema", f"s{s}", "jsonschema", rng.randbytes(rng.randint(0, 300))))
    n_channels = rng.randint(1, 8)
    for c in range(n_channels):
        meta = {"k": "v" * rng.randint(0, 3)} if rng.random() < 0.3 else {}
        calls.append(("register_channel", f"/t{c}", "json", rng.randint(1, n_schemas), meta))
    for a in range(rng.randint(0, 3)):
        calls.append(("add_attachment", 0, rng.getrandbits(60), f"a{a}.yaml", "application/yaml",
                      rng.randbytes(rng.randint(0, 500))))
    if rng.random() < 0.8:
        calls.append(("add_metadata", "navd", {"version": "1", "x": "é" * rng.randint(0, 3)}))
    if rng.random() < 0.5:
        calls.append(("flush",))  # NavLog's flush before any message: no chunk
    t = 1_700_000_000 * 10**9
    seq = [0] * (n_channels + 1)
    for _ in range(rng.randint(0, 400)):
        r = rng.random()
        if r < 0.05:
            calls.append(("flush",))
            continue
        ch = rng.randint(1, n_channels)
        t += rng.randint(-10**6, 10**8)  # a message may be older than the one before
        calls.append(("add_message", ch, t, rng.randbytes(rng.randint(0, 200)), t, seq[ch]))
        seq[ch] += 1
        if r > 0.995:
            calls.append(("add_metadata", "late", {"a": "b"}))  # between chunks, as a rotation could
    calls.append(("finish",))
    return calls


def _write(writer_cls, calls, compression, **kw) -> bytes:
    buf = io.BytesIO()
    w = writer_cls(buf, compression=compression, **kw) if writer_cls is ChunkedWriter else \
        writer_cls(buf, chunk_size=NEVER, compression=compression)
    for name, *args in calls:
        getattr(w, name)(*args)
    return buf.getvalue()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_the_same_calls_write_the_bytes_of_mcaps_writer(compression):
    rng = random.Random(int(compression.value))
    for trial in range(40):
        calls = _script(rng)
        # at mcap's zstd level (zstd's default, 3): navd's own level 1 packs the same records
        # into other bytes (read back below and in the tests of NavLog)
        ours, theirs = _write(ChunkedWriter, calls, compression, zstd_level=3), _write(Writer, calls, compression)
        assert ours == theirs, f"trial {trial}: {len(ours)} bytes against {len(theirs)}"


def test_the_library_reads_back_every_message_and_the_summary():
    rng = random.Random(3)
    calls = _script(rng)
    while sum(c[0] == "add_message" for c in calls) < 100:
        calls = _script(rng)
    data = _write(ChunkedWriter, calls, CompressionType.ZSTD)
    reader = make_reader(io.BytesIO(data))
    got = [(ch.id, m.log_time, m.data, m.sequence) for _, ch, m in reader.iter_messages(log_time_order=False)]
    sent = [(c[1], c[2], c[3], c[5]) for c in calls if c[0] == "add_message"]
    assert got == sent
    summary = reader.get_summary()
    assert summary.statistics.message_count == len(sent)
    assert summary.statistics.message_start_time == min(s[1] for s in sent)
    assert summary.statistics.message_end_time == max(s[1] for s in sent)
    assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 1
    names = [c[3] for c in calls if c[0] == "add_attachment"]
    assert [a.name for a in summary.attachment_indexes] == names
