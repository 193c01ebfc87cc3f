"""Issue 24, section 4: two ``navd run`` on the same state or log directory, as real processes.

Before: the second one took the first one's open log for a crashed one and "repaired" it
(rewrote it in place); the first one's 20 s log then ended at 5 s and read complete. Now the
second one stops at once with exit 75 and an error naming the first one's pid, and touches
nothing; once the first one is gone (even by kill -9) a new one starts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from navd.app.lock import LOCK_FILE, lock_dirs
from navd.errors import InstanceError

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "examples" / "reference-car.yaml"


def _navd(state: Path, log: Path | None, *args: str) -> subprocess.Popen:
    logargs = ["--no-log"] if log is None else ["--log-dir", str(log)]
    cmd = [sys.executable, "-m", "navd", "run", "--config", str(CONFIG), "--interface", "virtual",
           "--channel", "navd-lock", *logargs, "--state-dir", str(state), "--status-every", "0.5", *args]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(cond, seconds: float, what: str) -> None:
    end = time.monotonic() + seconds
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {seconds} s: {what}")
        time.sleep(0.05)


def _started(p: subprocess.Popen, state: Path, log: Path):
    """Wait until the daemon holds its locks and has its log file open with its header written
    (a file killed before its first bytes holds nothing to repair: the next start removes it)."""
    def ok():
        assert p.poll() is None, p.communicate()[1][-2000:]
        lf = state / LOCK_FILE
        return (lf.exists() and lf.read_text().strip() == str(p.pid)
                and any(f.read_bytes()[:8] == b"\x89MCAP0\r\n" for f in log.glob("*.mcap")))
    _wait_for(ok, 60, "the first navd locked its directories and opened its log")


def test_second_daemon_on_the_same_directories_exits_75_and_leaves_the_first_alone(tmp_path):
    from navd.log import is_finalised, read_log
    from navd.analysis.review import load, summarize_drive

    state, log = tmp_path / "state", tmp_path / "log"
    a = _navd(state, log)
    try:
        _started(a, state, log)
        (first,) = log.glob("*.mcap")
        ino = first.stat().st_ino
        # same state and log; same state, own log; own state, same log
        cases = [(state, log, "state directory"), (state, tmp_path / "log-b", "state directory"),
                 (tmp_path / "state-b", log, "log directory")]
        for st, lg, named in cases:
            b = _navd(st, lg, "--max-seconds", "5")
            out, err = b.communicate(timeout=120)
            assert b.returncode == 75, err[-2000:]
            assert err.strip().splitlines()[-1].startswith("error: "), err[-2000:]
            assert f"in use by another navd (pid {a.pid}," in err and named in err, err[-2000:]
            assert "Traceback" not in err
            # it touched nothing: the first one's log is the very file it writes, still unfinished
            assert first.stat().st_ino == ino and not is_finalised(first)
            assert sorted(log.glob("*.mcap")) == [first]
            assert not list((tmp_path / "log-b").glob("*.mcap"))
        t_b_gone = time.time()
        time.sleep(1.0)
        a.send_signal(signal.SIGTERM)
        out, err = a.communicate(timeout=60)
    finally:
        a.kill()
    assert a.returncode == 0, err[-2000:]
    assert is_finalised(first) and first.stat().st_ino == ino
    assert "navd.repair" not in _metadata_names(first)  # nobody rewrote it
    # the first one's log goes on past the second ones (a repaired copy ended where the second
    # one started) to its own shutdown
    status = [(t, m) for _, t, m in read_log(first, topics=("/nav/status",))]
    assert status[-1][1]["stopping"] is True
    assert status[-1][0] / 1e9 > t_b_gone
    assert summarize_drive(load(first)).complete


def _metadata_names(path) -> set[str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {m.name for m in make_reader(f).iter_metadata()}


def test_a_killed_daemon_leaves_no_lock_behind(tmp_path):
    """kill -9: the kernel drops the flock with the process; the next navd starts (and now, the
    first one being dead, repairs its unfinished log: the repair is right for a crashed log)."""
    state, log = tmp_path / "state", tmp_path / "log"
    a = _navd(state, log)
    try:
        _started(a, state, log)
        a.send_signal(signal.SIGKILL)
        a.wait(timeout=30)
    finally:
        a.kill()
        a.communicate()
    assert (state / LOCK_FILE).read_text().strip() == str(a.pid)  # the file stays, the lock does not
    b = _navd(state, log, "--max-seconds", "1")
    out, err = b.communicate(timeout=120)
    assert b.returncode == 0, err[-2000:]
    assert "unfinished log repaired" in err, err[-2000:]


def test_lock_in_process_names_the_holder_and_one_lock_for_one_directory(tmp_path):
    with lock_dirs({"state directory": tmp_path, "log directory": tmp_path}) as held:
        assert len(held.fds) == 1  # the same directory twice: one lock, not a conflict with itself
        assert (tmp_path / LOCK_FILE).read_text() == f"{os.getpid()}\n"
        # another open file description of the lock file conflicts even in this process
        with pytest.raises(InstanceError, match=rf"in use by another navd \(pid {os.getpid()},") as e:
            lock_dirs({"state directory": tmp_path})
        assert e.value.exit_code == 75
    with lock_dirs({"state directory": tmp_path}):  # released
        pass


def test_a_hostile_lock_file_is_refused_not_followed(tmp_path, caplog):
    """A symlink at the lock's name is not followed (O_NOFOLLOW: a warning, no lock, the target
    untouched); a FIFO there is refused without blocking."""
    target = tmp_path / "elsewhere"
    target.write_text("keep me")
    d = tmp_path / "state"
    d.mkdir()
    (d / LOCK_FILE).symlink_to(target)
    with caplog.at_level("WARNING"):
        held = lock_dirs({"state directory": d})
    assert held.fds == {} and "cannot make the lock file" in caplog.text
    assert target.read_text() == "keep me"
    (d / LOCK_FILE).unlink()
    os.mkfifo(d / LOCK_FILE)
    with pytest.raises(InstanceError, match="not a regular file"):
        lock_dirs({"state directory": d})
