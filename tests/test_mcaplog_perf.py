"""The RAV4 drive's 135,468 CAN frames (60 s) through NavLog: every frame comes back exactly
(id, payload, bus, receive time), in a file of bounded size. The cost per frame is measured in
benchmarks/bench_mcaplog.py (speed belongs in benchmarks, not in timed tests)."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from navd.log import NavLog, iter_can_frames, summarize

REPO = Path(__file__).resolve().parent.parent
RAV4 = REPO.parent / "shared" / "data" / "comma2k19-rav4"


@pytest.fixture(scope="module")
def rav4_frames() -> list[can.Message]:
    path = RAV4 / "can.log"
    assert path.is_file(), f"{path}: the RAV4 recording is missing"
    frames = list(can.CanutilsLogReader(path))
    assert len(frames) == 135_468
    return frames


def _write(path: Path, frames: list[can.Message], **kw) -> tuple[NavLog, list[int], float]:
    per_call: list[int] = []
    ns = time.perf_counter_ns
    log = NavLog(path, config_files={"toyota_nodsu_pt_generated.dbc": (RAV4 / "toyota_nodsu_pt_generated.dbc").read_bytes()},
                 **kw)
    t_start = time.perf_counter()
    for m in frames:
        a = ns()
        log.can_rx(m)
        per_call.append(ns() - a)
    log.close()
    return log, per_call, time.perf_counter() - t_start


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_rav4_can_log_round_trip_and_size(tmp_path, rav4_frames, compression):
    path = tmp_path / f"rav4-{compression}.mcap"
    _write(path, rav4_frames, compression=compression)
    back = list(iter_can_frames(path))
    assert len(back) == len(rav4_frames)
    for m, f in zip(rav4_frames, back):
        assert f["t"] == m.timestamp and f["id"] == m.arbitration_id and f["channel"] == m.channel
        assert bytes.fromhex(f["data"]) == bytes(m.data) and f["dlc"] == m.dlc
    duration_min = (rav4_frames[-1].timestamp - rav4_frames[0].timestamp) / 60.0
    mb_per_min = path.stat().st_size / 1e6 / duration_min
    print(f"\n{compression}: {mb_per_min:.2f} MB/min, {summarize(path).counts['/can/rx']} batch messages")
    assert mb_per_min < {"zstd": 2.5, "lz4": 3.5}[compression]


def test_per_frame_encoding_round_trips(tmp_path, rav4_frames):
    """The per-frame encoding (navd.CanFrame, one message each) keeps every frame too. Its cost
    against the batch encoding is measured side by side in benchmarks/bench_mcaplog.py."""
    frames = rav4_frames[:30_000]
    _write(tmp_path / "f.mcap", frames, can_encoding="frame")
    back = list(iter_can_frames(tmp_path / "f.mcap"))
    assert len(back) == len(frames)
    assert all(f["t"] == m.timestamp and bytes.fromhex(f["data"]) == bytes(m.data) for m, f in zip(frames, back))
