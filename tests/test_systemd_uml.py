"""navd.service under a real systemd 252 as PID 1 (User-Mode Linux, vcan0 for can0), one boot.

Inside, as a person would: ``navd install-service --channel vcan0 --no-network`` (the shipped
config, its gpsd source refused: gpsd is masked), ``systemctl enable --now navd``. Then:

* READY: ``enable --now`` of a ``Type=notify`` unit returns when navd sent READY=1, and the
  unit is active/running; the BindsTo= device unit of vcan0 is active (udev runs in UML);
* STATUS: navd's bus/GNSS/alerts text is in ``systemctl status navd``;
* a 6 s slice of a simulated drive (``navd sim paper``) played with canplayer onto vcan0 makes
  navd send its 9 messages, every frame with a valid CRC-8 and counter, at their rates;
* ``kill -USR2`` (the hang hook, ``NAVD_TEST_HOOKS=1`` in a test-only drop-in) stops the main
  loop; the watchdog (WatchdogSec=5 as shipped) kills it and systemd restarts it;
* ``systemctl stop navd`` leaves finalised MCAP files in /var/log/navd (the restarted navd
  repaired the watchdog-killed run's file), read back with navd's reader, state messages in.

The test-only drop-in only sets ``NAVD_TEST_HOOKS=1``: every other setting is the shipped one,
``PrivateUsers=yes`` (the harness hands PID 1 over switch_root-style, so user namespaces work;
navd's uid_map holds root and its dynamic user only) and ``MemoryDenyWriteExecute=yes`` (no
numba/llvmlite mapped in navd's process: it runs the kernels ``navd build-kernels`` compiled
ahead of time, mapped from their file).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import can
import pytest

from harness.systemd_uml import run_systemd_uml
from navd.io.can.encoder import NavdDecoder
from navd.config import OUTPUT_MESSAGES, OutputConfig
from navd.errors import ChecksumError
from navd.log.reader import summarize
from navd.log.recover import is_finalised

pytestmark = [pytest.mark.uml, pytest.mark.slow]

DRIVE_S = 6.0  # s of simulated drive played onto vcan0 per run

TEST_SCRIPT = r'''
set -u
log() { echo "$1 $(date +%s.%N)" >> steps.txt; }
show() { systemctl show -p Type -p ActiveState -p SubState -p Result -p StatusText -p MainPID \
    -p NRestarts -p WatchdogUSec -p User -p DynamicUser -p ExecMainStatus -p PrivateUsers \
    -p MemoryDenyWriteExecute navd > "$1"; }
restarted() {
    [ "$(systemctl show -p NRestarts --value navd)" -ge 1 ] &&
    [ "$(systemctl show -p SubState --value navd)" = running ] &&
    [ "$(systemctl show -p MainPID --value navd)" != "$PID1" ]
}
has_status() { [ -n "$(systemctl show -p StatusText --value navd)" ]; }
wait_for() {  # seconds, command...
    n=$(($1 * 10)); shift; i=0
    while [ $i -lt $n ]; do "$@" && return 0; sleep 0.1; i=$((i + 1)); done; return 1
}
finish() {
    journalctl --no-pager -o short-unix -u navd > journal.txt 2>&1
    find /var/log/navd/ -name '*.mcap*' > mcap-list.txt 2>&1
    mkdir -p mcap && cp /var/log/navd/*.mcap mcap/ 2>/dev/null
    cp /etc/systemd/system/navd.service installed.service
}
trap finish EXIT

navd install-service --channel vcan0 --no-network > install.txt 2>&1 || exit 11
mkdir -p /etc/systemd/system/navd.service.d
cat > /etc/systemd/system/navd.service.d/50-test.conf <<EOF
[Service]
Environment=NAVD_TEST_HOOKS=1
EOF
systemctl daemon-reload
systemctl show -p ActiveState -p SubState sys-subsystem-net-devices-vcan0.device > device.txt
log enable
systemctl enable --now navd > enable.txt 2>&1 || exit 12
log ready
show show-ready.txt
PID0=$(systemctl show -p MainPID --value navd)
cat /proc/"$PID0"/uid_map > uid_map.txt
grep -c -e llvmlite -e numba /proc/"$PID0"/maps > jit-maps.txt
grep -c _kernels_aot /proc/"$PID0"/maps > aot-maps.txt
wait_for 20 has_status || exit 13
systemctl status --no-pager -l navd > status.txt 2>&1

candump -L vcan0 > candump1.log & CD=$!
sleep 0.3
log play1
canplayer -I drive.log
sleep 1
kill $CD
log played1

PID1=$(systemctl show -p MainPID --value navd)
log usr2
kill -USR2 "$PID1"
wait_for 60 restarted || { show show-restart.txt; exit 14; }
log restarted
show show-restart.txt

candump -L vcan0 > candump2.log & CD=$!
sleep 0.3
canplayer -I drive.log
sleep 1
kill $CD

log stop
systemctl stop navd
log stopped
show show-stop.txt
'''


def _slice(src: Path, dst: Path, seconds: float) -> int:
    """The first ``seconds`` of a candump -L file; returns the number of frames."""
    out, t0 = [], None
    for line in src.read_text().splitlines():
        t = float(line.split()[0].strip("()"))
        t0 = t if t0 is None else t0
        if t - t0 > seconds:
            break
        out.append(line)
    dst.write_text("\n".join(out) + "\n")
    return len(out)


def _props(path: Path) -> dict[str, str]:
    return dict(line.split("=", 1) for line in path.read_text().splitlines() if "=" in line)


def _candump(path: Path) -> list[can.Message]:
    msgs = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 3 or "#" not in parts[2]:
            continue
        fid, data = parts[2].split("#", 1)
        msgs.append(can.Message(timestamp=float(parts[0].strip("()")), arbitration_id=int(fid, 16),
                                data=bytes.fromhex(data), is_extended_id=len(fid) > 3))
    return msgs


@pytest.fixture(scope="module")
def boot(tmp_path_factory, uml):
    outdir = tmp_path_factory.mktemp("systemd_navd")
    sim = outdir / "sim"
    subprocess.run([sys.executable, "-m", "navd", "sim", "paper", "--out", str(sim)], check=True,
                   capture_output=True, timeout=120)
    n_in = _slice(sim / "can.log", outdir / "drive.log", DRIVE_S)
    result = run_systemd_uml({}, [], TEST_SCRIPT, outdir, timeout=300)
    steps = {}
    for line in (outdir / "steps.txt").read_text().splitlines():
        k, v = line.split()
        steps[k] = float(v)
    print(f"systemd UML with navd: boot {result.boot_s:.1f} s, script {result.script_s:.1f} s, "
          f"total {result.elapsed_s:.1f} s; steps {steps}")
    if result.status != 0:
        journal = (outdir / "journal.txt").read_text()[-3000:] if (outdir / "journal.txt").exists() else ""
        raise AssertionError(f"script exited {result.status} ({outdir})\n{result.stderr[-2000:]}\n{journal}")
    return outdir, steps, n_in


def test_navd_reaches_ready_under_the_hardened_unit(boot):
    outdir, steps, _ = boot
    ready = _props(outdir / "show-ready.txt")
    assert ready["Type"] == "notify"
    assert (ready["ActiveState"], ready["SubState"]) == ("active", "running")
    assert ready["DynamicUser"] == "yes" and ready["WatchdogUSec"] == "5s"
    assert ready["PrivateUsers"] == "yes" and ready["MemoryDenyWriteExecute"] == "yes"
    # a private user namespace: root and the dynamic user mapped one to one, nothing else
    uid_map = [l.split() for l in (outdir / "uid_map.txt").read_text().splitlines()]
    print(f"navd's uid_map: {uid_map}")
    assert len(uid_map) == 2 and all(l[2] == "1" and l[0] == l[1] for l in uid_map), uid_map
    assert {l[0] for l in uid_map} >= {"0"}
    # no JIT in the process MDWE protects (numba would not even import), but numba's code
    # all the same: the kernels navd build-kernels compiled ahead of time (conftest builds
    # them), mapped from their file
    assert (outdir / "jit-maps.txt").read_text().strip() == "0"
    assert int((outdir / "aot-maps.txt").read_text().strip()) >= 1
    journal = (outdir / "journal.txt").read_text()
    assert "(kernels: aot)" in journal
    assert "numba" not in journal and "Failed at step" not in journal
    assert _props(outdir / "device.txt") == {"ActiveState": "active", "SubState": "plugged"}
    unit = (outdir / "installed.service").read_text()
    assert "BindsTo=sys-subsystem-net-devices-vcan0.device" in unit
    print(f"enable --now -> READY: {steps['ready'] - steps['enable']:.1f} s")


def test_status_text_in_systemctl_status(boot):
    outdir, _, _ = boot
    status = (outdir / "status.txt").read_text()
    assert "active (running)" in status
    # the shipped config's gpsd source is refused (gpsd masked): GNSS is named, not hidden
    line = next(l for l in status.splitlines() if l.strip().startswith("Status:"))
    print(line.strip())
    assert "bus vcan0 ok" in line and "GNSS" in line and "alerts:" in line


def test_drive_on_vcan0_gets_navd_frames_with_valid_crcs(boot):
    outdir, steps, n_in = boot
    dec = NavdDecoder(OutputConfig())
    ids = OutputConfig().frame_ids
    by_name: dict[str, list[float]] = {n: [] for n in OUTPUT_MESSAGES}
    bad = 0
    for msg in _candump(outdir / "candump1.log"):
        if msg.arbitration_id not in ids.values():
            continue
        try:
            f = dec.decode(msg)
        except ChecksumError:
            bad += 1
            continue
        by_name[f.name].append(f.t)
    counts = {n: len(v) for n, v in by_name.items()}
    print(f"{n_in} frames played in {DRIVE_S} s; navd sent {counts}, bad CRC {bad}, "
          f"counter errors {dec.counter_errors}")
    assert bad == 0 and dec.counter_errors == 0
    assert all(counts[n] > 0 for n in OUTPUT_MESSAGES), counts
    # state messages at 50 Hz while the drive plays (-20 %: start-up of the stream)
    assert counts["NAVD_MOTION"] >= 0.8 * 50 * DRIVE_S
    t = by_name["NAVD_MOTION"]
    assert steps["play1"] - 1 < t[0] and t[-1] < steps["played1"] + 1


def test_hung_main_loop_is_killed_by_the_watchdog_and_restarted(boot):
    outdir, steps, _ = boot
    ready = _props(outdir / "show-ready.txt")
    after = _props(outdir / "show-restart.txt")
    assert int(after["NRestarts"]) >= 1 and after["MainPID"] != ready["MainPID"]
    assert (after["ActiveState"], after["SubState"]) == ("active", "running")
    journal = (outdir / "journal.txt").read_text()
    assert "navd.service: Watchdog timeout (limit 5s)!" in journal
    assert "SIGABRT" in journal
    took = steps["restarted"] - steps["usr2"]
    print(f"SIGUSR2 -> restarted and READY again: {took:.1f} s")
    assert 5.0 <= took < 40.0
    # and the restarted navd handles a drive again
    ids = set(OutputConfig().frame_ids.values())
    assert sum(m.arbitration_id in ids for m in _candump(outdir / "candump2.log")) > 100


def test_stop_leaves_finalised_mcap_logs(boot):
    outdir, _, _ = boot
    stop = _props(outdir / "show-stop.txt")
    assert stop["ActiveState"] == "inactive" and stop["Result"] == "success"
    files = sorted((outdir / "mcap").glob("navd-*.mcap"))
    assert len(files) >= 2, (outdir / "mcap-list.txt").read_text()
    for f in files:  # the watchdog-killed run's file was repaired by the next start
        assert is_finalised(f), f
    last = summarize(files[-1])
    print(f"{files[-1].name}: {last.counts}")
    assert last.complete and last.error is None
    assert last.counts.get("/nav/state", 0) >= 0.8 * 50 * DRIVE_S
    assert last.can_frames.get("/can/rx", 0) > 0
