"""A real systemd 252 as PID 1 in User-Mode Linux: a ``Type=notify`` service that speaks the
sd_notify protocol over ``$NOTIFY_SOCKET`` by hand reaches READY=1, shows its STATUS= text in
``systemctl status``, and is killed and restarted by ``WatchdogSec=2`` when it stops pinging.
"""

from __future__ import annotations

import json
import sys

import pytest

from harness.systemd_uml import run_systemd_uml

pytestmark = [pytest.mark.uml, pytest.mark.slow]

# sd_notify by hand: one datagram per message to the AF_UNIX socket systemd names in
# $NOTIFY_SOCKET (a leading '@' means the abstract namespace). Run 1 pings the watchdog 4 times
# and then hangs; run 2 pings forever, so the end state is deterministic.
NOTIFY_DEMO = r'''
import json, os, socket, sys, time
from pathlib import Path

out = Path(sys.argv[1])
runs = out / "notify-runs.jsonl"
n = 1 + (len(runs.read_text().splitlines()) if runs.exists() else 0)

def notify(text):
    addr = os.environ["NOTIFY_SOCKET"]
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(text.encode())

with runs.open("a") as f:
    f.write(json.dumps({"run": n, "pid": os.getpid(), "t_start": time.time(),
                        "watchdog_usec": os.environ.get("WATCHDOG_USEC")}) + "\n")
notify(f"READY=1\nSTATUS=run {n}: ready, pinging the watchdog")
pings = 4 if n == 1 else 10**9
for _ in range(pings):
    notify("WATCHDOG=1")
    last_ping = time.time()
    time.sleep(0.5)
(out / f"notify-run{n}-last-ping").write_text(repr(last_ping))
notify(f"STATUS=run {n}: stopped pinging")
time.sleep(3600)
'''

TEST_SCRIPT = r'''
set -u
S=notify-demo.service
# wait (up to 60 s, wall clock: each systemctl call is slow in UML) for the restart after
# the watchdog fired
end=$(( $(date +%s) + 60 ))
while [ "$(date +%s)" -lt $end ]; do
    n=$(systemctl show -p NRestarts --value $S)
    st=$(systemctl show -p ActiveState --value $S)
    [ "${n:-0}" -ge 1 ] && [ "$st" = active ] && break
    sleep 0.2
done
systemctl status --no-pager -l $S > status.txt 2>&1
systemctl show -p NRestarts -p ActiveState -p SubState -p StatusText -p Result -p WatchdogUSec \
    -p Type -p MainPID $S > show.txt
journalctl --no-pager -o cat -u $S > journal.txt 2>&1
ip -details link show vcan0 > vcan0.txt
systemctl is-system-running > system-state.txt 2>&1 || true
'''


def notify_unit(outdir) -> str:
    return f"""[Unit]
Description=sd_notify demo for the harness

[Service]
Type=notify
ExecStart={sys.executable} {outdir}/notify_demo.py {outdir}
WatchdogSec=2
Restart=on-failure
RestartSec=200ms

[Install]
WantedBy=multi-user.target
"""


@pytest.fixture(scope="module")
def systemd_run(tmp_path_factory, uml):
    outdir = tmp_path_factory.mktemp("systemd_uml")
    (outdir / "notify_demo.py").write_text(NOTIFY_DEMO)
    result = run_systemd_uml({"notify-demo.service": notify_unit(outdir)},
                             ["notify-demo.service"], TEST_SCRIPT, outdir, timeout=240)
    result.check()
    show = dict(line.split("=", 1) for line in (outdir / "show.txt").read_text().splitlines())
    runs = [json.loads(x) for x in (outdir / "notify-runs.jsonl").read_text().splitlines()]
    print(f"systemd UML: boot to test script {result.boot_s:.1f} s, start to halt "
          f"{result.elapsed_s:.1f} s")
    return result, show, runs


def test_notify_service_reaches_ready_and_shows_status(systemd_run):
    result, show, runs = systemd_run
    assert show["Type"] == "notify"
    # a Type=notify unit is 'active (running)' only after READY=1
    assert show["ActiveState"] == "active" and show["SubState"] == "running"
    assert show["StatusText"].startswith("run 2: ready")
    status = (result.outdir / "status.txt").read_text()
    assert 'Status: "run 2: ready, pinging the watchdog"' in status
    assert "active (running)" in status


def test_watchdog_kills_and_restarts_the_silent_service(systemd_run):
    result, show, runs = systemd_run
    assert int(show["NRestarts"]) >= 1
    assert show["WatchdogUSec"] == "2s"
    assert [r["run"] for r in runs][:2] == [1, 2]
    assert runs[0]["watchdog_usec"] == "2000000"
    assert runs[0]["pid"] != runs[1]["pid"]
    journal = (result.outdir / "journal.txt").read_text()
    assert "notify-demo.service: Watchdog timeout (limit 2s)!" in journal
    assert "Killing process" in journal and "SIGABRT" in journal
    # the restart comes WatchdogSec (2 s) after the last ping, plus the kill, RestartSec and
    # Python's start-up inside UML. The lower bound is the property (not before the limit);
    # the upper one only says "soon": 6.3 s was measured in a full CI run (UML start-up of the
    # second Python varies with the machine's load), so it is 10 s, not the 6 s first chosen.
    last_ping = float((result.outdir / "notify-run1-last-ping").read_text())
    gap = runs[1]["t_start"] - last_ping
    assert 2.0 <= gap < 10.0, gap


def test_vcan0_is_up_for_units(systemd_run):
    result, _, _ = systemd_run
    text = (result.outdir / "vcan0.txt").read_text()
    assert "vcan0" in text and "UP" in text and "link/can" in text
