"""Disk full, on a real small filesystem (a 1 MiB tmpfs mounted for the test): NavLog never
raises, raises its flag, drops and counts, and resumes in a new file when space returns; the
file cut by ENOSPC reads up to its last chunk and repairs."""

from __future__ import annotations

import os
import subprocess

import can
import pytest

from navd.log import NavLog, find_unfinished, iter_can_frames, repair, summarize


def _ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes", "on")


@pytest.fixture
def small_fs(tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        msg = f"cannot mount a small tmpfs (needs root): {r.stderr.strip()}"
        pytest.fail(msg) if _ci() else pytest.skip(msg)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.parametrize("min_free", [0, 128 * 1024], ids=["ENOSPC", "threshold"])
def test_disk_full_then_space_returns(small_fs, min_free):
    ballast = small_fs / "ballast.bin"
    ballast.write_bytes(os.urandom(600 * 1024))  # incompressible, so the log fills the rest fast
    log = NavLog(small_fs, chunk_s=0.1, min_free_bytes=min_free, retry_s=1.0, compression="none",
                 config_files={"navd.yaml": b"car: rav4\n"})
    t0 = 1533199488.0
    full_at = resumed_at = None
    statuses = []
    i = 0
    while i < 60_000:
        t = t0 + i * 1e-3
        # never an exception into the navigation loop
        log.can_rx(can.Message(timestamp=t, arbitration_id=0x25, data=i.to_bytes(8, "little"), channel="can0"))
        if i % 500 == 0:
            log.status(t, {"mode": "fused"})
            statuses.append(log.flags())
        if full_at is None and log.disk_full:
            full_at = i
            ballast.unlink()  # space comes back: NavLog must notice by itself
        if full_at is not None and resumed_at is None and not log.disk_full:
            resumed_at = i
        if resumed_at is not None and i > resumed_at + 2000:
            break
        i += 1
    log.close()
    assert full_at is not None, "the disk never filled"
    assert resumed_at is not None, "logging never resumed"
    # resumed within the retry period (1 s of message time = 1000 frames) plus one batch
    assert 0 < resumed_at - full_at <= 1000 + 20
    assert log.dropped > 0 and any(s["log_disk_full"] for s in statuses)
    if min_free == 0:
        assert log.last_error is not None and log.flags()["log_error"] == "ENOSPC"
    assert len(log.files) >= 2
    first, last = log.files[0], log.files[-1]

    # the new file is whole and holds the frames after the resume, contiguous
    s = summarize(last)
    assert s.complete and s.attachments == ["navd.yaml"]
    ids = [int.from_bytes(bytes.fromhex(f["data"]), "little") for f in iter_can_frames(last)]
    assert ids == list(range(ids[0], ids[0] + len(ids))) and ids[0] >= full_at and ids[-1] == i

    # the first file: everything up to its last chunk on disk, contiguous from 0
    before = [int.from_bytes(bytes.fromhex(f["data"]), "little") for f in iter_can_frames(first)]
    assert before == list(range(len(before))) and len(before) > 1000
    # frames lost = those dropped while full (plus the torn chunk): counted, never silent
    written = len(before) + sum(1 for p in log.files[1:] for _ in iter_can_frames(p))
    assert written + log.dropped_frames == i + 1  # every frame written or counted as dropped
    if min_free == 0:
        assert find_unfinished(small_fs) == [first]  # cut by ENOSPC
        for p in log.files[1:]:  # repair writes a whole copy: make room for it
            p.unlink()
        rep = repair(first)
        assert rep.action == "repaired" and find_unfinished(small_fs) == []
        assert [int.from_bytes(bytes.fromhex(f["data"]), "little") for f in iter_can_frames(first)] == before
    else:
        assert find_unfinished(small_fs) == []  # stopped cleanly before the disk was full
