"""``navd run`` as a process: SIGTERM, sd_notify and the watchdog test hook, exit statuses.

The bus is python-can's ``virtual`` interface (no SocketCAN here; the UML tests run the same
command on a real vcan0). systemd's side is an AF_UNIX datagram socket of the test's own,
given as NOTIFY_SOCKET, exactly what systemd hands a Type=notify service.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "examples" / "reference-car.yaml"


def _navd(tmp_path, *args, env=None):
    log = [] if "--no-log" in args else ["--log-dir", str(tmp_path / "log")]
    cmd = [sys.executable, "-m", "navd", "run", "--config", str(CONFIG), "--interface", "virtual",
           "--channel", "navd-proc", *log, "--state-dir", str(tmp_path / "state"), "--status-every", "0.2", *args]
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.Popen(cmd, cwd=REPO, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(0.05)
    yield s, path
    s.close()


def _collect(sock, seconds, until=None):
    got = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            got.append((time.monotonic(), sock.recv(4096).decode()))
        except socket.timeout:
            continue
        if until is not None and until(got[-1][1]):
            break
    return got


def test_sigterm_ordered_shutdown(tmp_path, notify_socket):
    from navd.config import OutputConfig
    from navd.log import is_finalised, iter_can_frames, read_log

    sock, path = notify_socket
    p = _navd(tmp_path, env={"NOTIFY_SOCKET": path})
    try:
        got = _collect(sock, 20, until=lambda m: m == "READY=1")
        assert got and got[-1][1] == "READY=1", got
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
    finally:
        p.kill()
    assert p.returncode == 0, err
    msgs = [m for _, m in _collect(sock, 0.3)]
    assert "STOPPING=1" in msgs
    files = sorted((tmp_path / "log").glob("*.mcap"))
    assert len(files) == 1 and is_finalised(files[0])
    status = [m for _, _, m in read_log(files[0], topics=("/nav/status",))]
    assert status[-1]["stopping"] is True and status[-1]["bus"] == "ok"
    # the final NAVD_STATUS went out on the bus after the last periodic one
    tx = list(iter_can_frames(files[0], topic="/can/tx"))
    assert tx and tx[-1]["id"] == OutputConfig().frame_ids["NAVD_STATUS"]
    assert "| stopped" in out.splitlines()[-1]
    assert "shutting down (SIGTERM)" in err
    # and the status lines came at the asked 0.2 s period
    assert out.count("bus navd-proc ok") >= 2


def test_watchdog_pings_stop_when_the_loop_hangs(tmp_path, notify_socket):
    sock, path = notify_socket
    p = _navd(tmp_path, "--no-log", env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000",
                                         "NAVD_TEST_HOOKS": "1"})
    try:
        got = _collect(sock, 20, until=lambda m: m == "READY=1")
        assert got and got[-1][1] == "READY=1"
        before = _collect(sock, 1.0)
        pings = [t for t, m in before if m == "WATCHDOG=1"]
        # every 0.1 s (half of WATCHDOG_USEC): about 10 in a second
        assert 6 <= len(pings) <= 14, len(pings)
        status = [m for _, m in before if m.startswith("STATUS=")]
        assert status and status[-1].startswith("STATUS=bus navd-proc ok | GNSS ")
        assert "alerts: none" in status[-1]
        p.send_signal(signal.SIGUSR2)
        time.sleep(0.3)
        after = _collect(sock, 1.0)
        assert [m for _, m in after if m == "WATCHDOG=1"] == []
        assert p.poll() is None  # hung, not dead: systemd's watchdog is what kills it
    finally:
        p.kill()
        p.communicate(timeout=10)


def test_sigusr2_is_ignored_without_the_test_hook(tmp_path, notify_socket):
    sock, path = notify_socket
    p = _navd(tmp_path, "--no-log", env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    try:
        assert _collect(sock, 20, until=lambda m: m == "READY=1")[-1][1] == "READY=1"
        p.send_signal(signal.SIGUSR2)
        time.sleep(0.3)
        assert len([m for _, m in _collect(sock, 0.6) if m == "WATCHDOG=1"]) >= 3
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=20)
        assert p.returncode == 0
    finally:
        p.kill()


def test_bus_error_at_start_exits_69_only_when_asked(tmp_path):
    # socketcan on an interface that does not exist (no SocketCAN at all on this host: the
    # same path, OSError from the socket)
    args = [sys.executable, "-m", "navd", "run", "--config", str(CONFIG), "--interface", "socketcan",
            "--channel", "nosuch0", "--no-log", "--state-dir", str(tmp_path)]
    r = subprocess.run(args + ["--exit-on-bus-error"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 69, r.stderr
    assert "error: socketcan nosuch0: cannot open the bus" in r.stderr
    # without the flag: keeps retrying with back-off (0.1, 0.2, 0.4, 0.8, 1.6 s), never spins
    t0 = time.monotonic()
    r = subprocess.run(args + ["--max-seconds", "3", "--status-every", "1"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "retrying in 0.1 s (attempt 1)" in r.stderr
    assert "bus nosuch0 down (" in r.stdout
    assert time.monotonic() - t0 < 30


def test_config_error_exits_78(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(CONFIG.read_text().replace("ratio: 15.3", "ratio: -15.3"))
    r = subprocess.run([sys.executable, "-m", "navd", "run", "--config", str(bad), "--no-log"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 78
    assert "car.steering.ratio: must be in [5, 40], got -15.3" in r.stderr
