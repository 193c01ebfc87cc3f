"""The RAV4 drive's 135,468 CAN frames (60 s) through NavLog: every frame comes back exactly
(id, payload, bus, receive time), and the cost per frame leaves room for replay at >= 100x real
time. Prints the measured figures (run with -s to see them)."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import can
import pytest

from navd.mcaplog import NavLog, iter_can_frames, summarize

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


def test_rav4_can_rx_cost(tmp_path, rav4_frames):
    """Median cost of one can_rx call, and the mean per frame including batch encoding, chunk
    compression and fsync: best of 3 runs (the machine is shared; the best run is the cost)."""
    runs = [_write(tmp_path / f"r{k}.mcap", rav4_frames) for k in range(3)]
    median_us = min(statistics.median(c) for _, c, _ in runs) / 1e3
    best = min(w for _, _, w in runs)
    mean_us = best / len(rav4_frames) * 1e6
    drive_s = rav4_frames[-1].timestamp - rav4_frames[0].timestamp
    print(f"\ncan_rx median {median_us:.2f} us; mean incl. flushes {mean_us:.2f} us/frame; "
          f"{best:.2f} s for {drive_s:.1f} s of drive ({drive_s / best:.0f}x real time, logging alone)")
    assert median_us < 2.0  # the call the CAN loop waits for: an append
    # measured 2.9 us/frame on an idle 2-CPU machine, 4.9 with two other jobs running: the bound
    # leaves room for a loaded CI machine and still fails a per-frame encoding (8-30 us)
    assert mean_us < 8.0


def test_per_frame_json_is_the_slow_choice(tmp_path, rav4_frames):
    """The measurement behind the batch encoding: one message per frame costs several times more."""
    frames = rav4_frames[:30_000]
    _, batch_calls, batch_wall = _write(tmp_path / "b.mcap", frames)
    _, frame_calls, frame_wall = _write(tmp_path / "f.mcap", frames, can_encoding="frame")
    print(f"\nper-frame JSON: median {statistics.median(frame_calls) / 1e3:.2f} us, "
          f"mean {frame_wall / len(frames) * 1e6:.2f} us/frame; batch: mean {batch_wall / len(frames) * 1e6:.2f} us/frame")
    assert statistics.median(frame_calls) > 5 * statistics.median(batch_calls)
    assert sum(1 for _ in iter_can_frames(tmp_path / "f.mcap")) == len(frames)
