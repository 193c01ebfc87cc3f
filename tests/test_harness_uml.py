"""Real SocketCAN inside User-Mode Linux: python-can's socketcan bus on vcan0, candump, and what
python-can does when the interface goes down, comes back, or is deleted and re-added.

One UML boot (module fixture) runs both parts; the tests assert on what it wrote. The
down/up/delete semantics asserted here are what the daemon's CAN layer must handle.
"""

from __future__ import annotations

import errno
import json

import pytest

pytestmark = [pytest.mark.uml, pytest.mark.slow]

N_FRAMES = 1000


def expected_frames() -> list[tuple[int, bool, bytes]]:
    """(arbitration id, extended?, data) of the frames sent: every 5th one has a 29-bit id, the
    lengths cycle through 0..8 bytes, the data differ frame to frame."""
    frames = []
    for i in range(N_FRAMES):
        ext = i % 5 == 0
        can_id = (0x18DA0000 | i) if ext else (i * 37) % 0x800
        data = bytes((i * 7 + j * 31) & 0xFF for j in range(i % 9))
        frames.append((can_id, ext, data))
    return frames


# Runs inside UML with the test's Python; argv[1] is the results folder.
IN_UML = r'''
import json, subprocess, sys, time
from pathlib import Path
import can

out = Path(sys.argv[1])
res = {}

# --- part 1: 1000 frames sent by python-can, recorded by candump -L ---------------------------
frames = json.loads((out / "frames.json").read_text())

def softnet_dropped():
    # second column of each CPU's line: packets dropped because the input backlog was full
    return sum(int(line.split()[1], 16)
               for line in Path("/proc/net/softnet_stat").read_text().splitlines())

# vcan hands every sent frame to netif_rx(): the per-CPU input backlog (default 1000 packets)
# overflows when the sender outruns the softirq, as on a slow or loaded machine; a real kernel
# drops those frames the same way. Room for all 1000 makes the count exact.
Path("/proc/sys/net/core/netdev_max_backlog").write_text("10000")
res["softnet_dropped_before"] = softnet_dropped()
log = open(out / "candump.log", "w")
# a 4 MiB receive buffer (SO_RCVBUFFORCE, root) holds all 1000 frames even when candump is
# descheduled: with the default 208 KiB a slow, loaded UML loses frames, as a real kernel would
dump = subprocess.Popen(["candump", "-L", "-r", "4194304", "-n", str(len(frames)), "vcan0"],
                        stdout=log)
# candump must have its CAN_RAW socket registered before the first frame goes out: wait until
# the kernel's receive list has an entry row for vcan0 (an empty list says "(vcan0: no entry)")
def registered():
    rows = Path("/proc/net/can/rcvlist_all").read_text().splitlines()
    return any(row.split()[:1] == ["vcan0"] for row in rows)

deadline = time.monotonic() + 10
while time.monotonic() < deadline:
    if registered():
        break
    time.sleep(0.01)
else:
    res["candump_not_registered"] = True
bus = can.Bus(interface="socketcan", channel="vcan0")
t0 = time.monotonic()
for can_id, ext, data_hex in frames:
    bus.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=bytes.fromhex(data_hex)))
res["send_s"] = time.monotonic() - t0
try:
    res["candump_rc"] = dump.wait(timeout=15)
except subprocess.TimeoutExpired:
    dump.send_signal(2)  # SIGINT: candump flushes what it has and exits
    res["candump_rc"] = dump.wait(timeout=10)
    res["candump_timed_out"] = True
log.close()
bus.shutdown()
res["softnet_dropped_after"] = softnet_dropped()

# --- part 2: interface down / up / deleted / re-added -----------------------------------------
def attempt(fn):
    try:
        value = fn()
    except Exception as exc:  # record exactly what python-can raised
        cause = exc.__cause__ or exc.__context__
        return {"raised": type(exc).__module__ + "." + type(exc).__qualname__,
                "is_oserror": isinstance(exc, OSError),
                "errno": getattr(exc, "errno", None),
                "error_code": getattr(exc, "error_code", None),
                "cause_errno": getattr(cause, "errno", None), "text": str(exc)}
    if isinstance(value, can.Message):
        return {"message": [value.arbitration_id, value.data.hex()]}
    return {"value": None if value is None else repr(value)}

def ip(*args):
    subprocess.run(["ip", "link", *args], check=True)

msg = can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
old = can.Bus(interface="socketcan", channel="vcan0")
ip("set", "vcan0", "down")
res["recv_down_1"] = attempt(lambda: old.recv(timeout=0.5))
res["recv_down_2"] = attempt(lambda: old.recv(timeout=0.5))
res["send_down_1"] = attempt(lambda: old.send(msg))
res["send_down_2"] = attempt(lambda: old.send(msg))
ip("set", "vcan0", "up")
peer = can.Bus(interface="socketcan", channel="vcan0")
res["send_after_up"] = attempt(lambda: old.send(msg))
res["peer_recv_after_up"] = attempt(lambda: peer.recv(timeout=1))
peer.send(can.Message(arbitration_id=0x124, data=b"\x03", is_extended_id=False))
res["recv_after_up"] = attempt(lambda: old.recv(timeout=1))
peer.shutdown()
ip("del", "vcan0")
res["recv_deleted_1"] = attempt(lambda: old.recv(timeout=0.5))
res["recv_deleted_2"] = attempt(lambda: old.recv(timeout=0.5))
res["send_deleted"] = attempt(lambda: old.send(msg))
res["new_bus_deleted"] = attempt(lambda: can.Bus(interface="socketcan", channel="vcan0"))
ip("add", "dev", "vcan0", "type", "vcan")
ip("set", "vcan0", "up")
fresh = can.Bus(interface="socketcan", channel="vcan0")
res["send_readded_old"] = attempt(lambda: old.send(msg))
fresh.send(can.Message(arbitration_id=0x125, data=b"\x04", is_extended_id=False))
res["recv_readded_old"] = attempt(lambda: old.recv(timeout=0.5))
other = can.Bus(interface="socketcan", channel="vcan0")
other.send(can.Message(arbitration_id=0x126, data=b"\x05", is_extended_id=False))
res["recv_readded_fresh"] = attempt(lambda: fresh.recv(timeout=1))
for b in (old, fresh, other):
    b.shutdown()
(out / "results.json").write_text(json.dumps(res, indent=1))
'''


def parse_candump_l(text: str) -> list[tuple[int, bool, bytes]]:
    """Frames of a ``candump -L`` log: ``(sec.usec) IFACE ID#DATA``; a 29-bit id has 8 hex
    digits, an 11-bit one 3."""
    frames = []
    for line in text.splitlines():
        _ts, _iface, frame = line.split()
        can_id, data = frame.split("#", 1)
        frames.append((int(can_id, 16), len(can_id) == 8, bytes.fromhex(data)))
    return frames


@pytest.fixture(scope="module")
def uml_run(tmp_path_factory, uml):
    outdir = tmp_path_factory.mktemp("uml_socketcan")
    frames = [[i, e, d.hex()] for i, e, d in expected_frames()]
    (outdir / "frames.json").write_text(json.dumps(frames))
    (outdir / "in_uml.py").write_text(IN_UML)
    result = uml('python3 in_uml.py "$PWD"', outdir=outdir, timeout=240).check()
    res = json.loads((outdir / "results.json").read_text())
    print(f"UML boot {result.boot_s:.2f} s, script {result.script_s:.2f} s, "
          f"1000 frames sent in {res['send_s']:.3f} s")
    return result, res


def test_uml_boots_quickly(uml_run):
    result, _ = uml_run
    # measured here: about 2.5-3 s from the host's Popen to the script's first line
    assert 0 < result.boot_s < 60


def test_all_1000_frames_reach_candump_exactly(uml_run):
    result, res = uml_run
    assert "candump_not_registered" not in res
    got = parse_candump_l((result.outdir / "candump.log").read_text())
    dropped = res["softnet_dropped_after"] - res["softnet_dropped_before"]
    assert (len(got), dropped) == (N_FRAMES, 0)
    assert got == expected_frames()
    assert "candump_timed_out" not in res
    assert res["candump_rc"] == 0


def _raised_errno(r: dict, code: int) -> None:
    # python-can wraps the socket's OSError in CanOperationError (not an OSError itself), with
    # the errno in .error_code and the OSError as __cause__
    assert r.get("raised") == "can.exceptions.CanOperationError", r
    assert r["is_oserror"] is False
    assert r["error_code"] == code, r
    assert r["cause_errno"] == code, r


def test_link_down_raises_enetdown_once_on_recv(uml_run):
    _, res = uml_run
    _raised_errno(res["recv_down_1"], errno.ENETDOWN)
    # the kernel reports a socket error once: the next recv just times out
    assert res["recv_down_2"] == {"value": None}


def test_link_down_send_raises_enetdown_every_time(uml_run):
    _, res = uml_run
    _raised_errno(res["send_down_1"], errno.ENETDOWN)
    _raised_errno(res["send_down_2"], errno.ENETDOWN)


def test_same_socket_works_again_after_link_up(uml_run):
    _, res = uml_run
    assert res["send_after_up"] == {"value": None}
    assert res["peer_recv_after_up"] == {"message": [0x123, "0102"]}
    assert res["recv_after_up"] == {"message": [0x124, "03"]}


def test_deleted_interface_needs_a_new_bus(uml_run):
    _, res = uml_run
    _raised_errno(res["recv_deleted_1"], errno.ENODEV)
    assert res["recv_deleted_2"] == {"value": None}
    # the kernel unbinds the socket from the vanished interface: send says ENXIO
    _raised_errno(res["send_deleted"], errno.ENXIO)
    # opening a bus on a missing interface raises a plain OSError, not a CanError
    assert res["new_bus_deleted"]["raised"] == "builtins.OSError"
    assert res["new_bus_deleted"]["errno"] == errno.ENODEV
    # after the interface is re-added, the old socket stays unbound: it can neither send nor
    # receive; only a new bus works
    _raised_errno(res["send_readded_old"], errno.ENXIO)
    assert res["recv_readded_old"] == {"value": None}
    assert res["recv_readded_fresh"] == {"message": [0x126, "05"]}


def test_status_output_and_concurrent_runs(tmp_path, uml):
    """Two UML runs at once (own umid, uml_dir, memory file): each gets its own status and
    output back, and the script sees the environment the harness promises."""
    import threading

    results = {}

    def run(name, script):
        results[name] = uml(script, outdir=tmp_path / name, timeout=120, mem="512M",
                            vcan=("vcan0", "vcan1"))

    a = ('echo "$HOME $NAVD_IN_UML"; python3 -c "import sys; print(sys.prefix)"; '
         'ip -o link show vcan1 | grep -q UP && exit 7')
    b = 'echo out-b; echo err-b >&2; touch "$PWD/made-in-uml"; exit 0'
    threads = [threading.Thread(target=run, args=(n, s)) for n, s in (("a", a), ("b", b))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results["a"].status == 7
    home, flag = results["a"].stdout.splitlines()[0].split()
    assert (home, flag) == ("/tmp/home", "1")
    import sys
    assert results["a"].stdout.splitlines()[1] == sys.prefix
    assert results["b"].status == 0
    assert results["b"].stdout == "out-b\n" and results["b"].stderr == "err-b\n"
    assert (tmp_path / "b" / "made-in-uml").is_file()
    with pytest.raises(AssertionError, match="exited 7"):
        results["a"].check()


def test_timeout_kills_uml_and_shows_console(tmp_path, uml):
    from harness import UmlTimeout
    import time

    t0 = time.monotonic()
    with pytest.raises(UmlTimeout, match="console tail") as info:
        uml("echo started; sleep 600", outdir=tmp_path, timeout=10, mem="256M")
    assert time.monotonic() - t0 < 20
    assert "Run " in str(info.value)  # the kernel's "Run /path/uml-init.sh as init process"
    assert "started" in str(info.value)  # the script's stdout tail
    assert not (tmp_path / "uml-status").exists()


def test_writable_folder_outlives_the_boot_and_hostfs_shows_the_host_mtime(tmp_path, uml):
    """A ``writable`` folder keeps what one boot wrote for the next (the numba cache of the e2e
    boots lives in one); and hostfs shows a host file's modification time: Debian 12's UML
    (6.1) truncates it to whole seconds, which is why the host's numba cache, keyed on the
    source's mtime, never matches inside it; the 7.x kernel fetched for hosts that 6.1 cannot
    boot on (``harness.umlfetch``) shows it to the nanosecond."""
    import os

    from harness.uml import kernel_version, uml_kernel

    shared = tmp_path / "shared"
    probe = tmp_path / "probe.txt"
    probe.write_text("x")
    os.utime(probe, ns=(1_700_000_000_250_000_000, 1_700_000_000_750_000_000))  # .75 s
    first = uml(f'echo boot-1 > "{shared}/kept"; stat -c %.9Y "{probe}"',
                outdir=tmp_path / "one", timeout=120, mem="256M", vcan=(),
                writable=(shared,)).check()
    second = uml(f'cat "{shared}/kept"', outdir=tmp_path / "two", timeout=120, mem="256M",
                 vcan=(), writable=(shared,)).check()
    assert second.stdout == "boot-1\n"
    assert (shared / "kept").read_text() == "boot-1\n"
    truncates = kernel_version(uml_kernel()).startswith("6.1.")
    assert first.stdout.strip() == ("1700000000.000000000" if truncates else "1700000000.750000000")
    assert os.stat(probe).st_mtime_ns == 1_700_000_000_750_000_000


def test_host_cpu_sampler_splits_the_host_between_uml_and_others(tmp_path, uml):
    """``uml-host-cpu.jsonl`` (harness.uml.HostCpuSampler) and ``host_cpu_share``: a busy loop
    inside UML is the boot's one core, and a busy process of the host's own is "others"."""
    import subprocess
    import sys

    from harness.uml import busiest_guest_process, host_cpu_share

    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        # the loop starts a second before t0: its host process (made at its exec) is in the
        # sampler's file before the span, as navd is before a play
        uml('sh -c "while :; do :; done" & loop=$!; sleep 1; date +%s.%N > t0; sleep 4; '
            'date +%s.%N > t1; kill $loop', outdir=tmp_path, timeout=120, mem="256M").check()
    finally:
        hog.kill()
        hog.wait()
    t0, t1 = (float((tmp_path / n).read_text()) for n in ("t0", "t1"))
    h = host_cpu_share(tmp_path / "uml-host-cpu.jsonl", t0 + 0.5, t1 - 0.5)
    print(f"host cpu share over the busy loop: {h}")
    assert 0.6 < h["uml"] <= 1.1, h  # UML has one CPU
    assert h["others"] > 0.8, h  # the host's hog had the other core
    assert h["free_for_uml"] == pytest.approx(h["ncores"] - h["others"] - h["steal"])
    # the loop is a guest process: the host process that runs it counts it as user time
    busiest = busiest_guest_process(tmp_path / "uml-host-cpu.jsonl", t0 + 0.5, t1 - 0.5)
    print(f"busiest guest process over the loop: {busiest}")
    assert busiest is not None and 0.6 < busiest["user"] <= 1.1, busiest
    assert busiest["user"] + busiest["system"] <= h["uml"] + 0.05, (busiest, h)


def test_modules_are_taken_beside_an_unpacked_kernel_and_by_its_version(tmp_path, monkeypatch):
    """``uml_modules``: a kernel unpacked as a Debian package's tree (``harness.umlfetch``) takes
    the modules of its own tree, the version folder it names; ``NAVD_UML_KERNEL`` picks it."""
    from harness.uml import uml_kernel, uml_modules

    root = tmp_path / "root"
    (root / "usr" / "bin").mkdir(parents=True)
    kernel = root / "usr" / "bin" / "linux.uml"
    kernel.write_text("#!/bin/sh\necho 7.2.7\n")  # what a real linux.uml --version prints
    kernel.chmod(0o755)
    for ver in ("6.9.1", "7.2.7", "7.3.0"):
        (root / "usr" / "lib" / "uml" / "modules" / ver / "kernel").mkdir(parents=True)
    monkeypatch.setenv("NAVD_UML_KERNEL", str(kernel))
    assert uml_kernel() == str(kernel)
    assert uml_modules() == root / "usr" / "lib" / "uml" / "modules" / "7.2.7" / "kernel"
    monkeypatch.setenv("NAVD_UML_KERNEL", str(tmp_path / "missing"))
    assert uml_kernel() is None


def test_umlfetch_names_the_line_that_says_why_a_boot_failed():
    """What ``./dev setup`` prints when Debian 12's UML dies on an AVX-512/AMX host: the ptrace
    and panic lines of the console, not its stack frames or its harmless complaints."""
    from harness.umlfetch import _why

    console = """Checking PROT_EXEC mmap in /dev/shm...OK
mmapper_init - find_iomem failed
Failed to initialize ubd device 0 :Couldn't determine size of device's file
Run /tmp/x/uml-init.sh as init process
userspace - ptrace set fp regs failed, errno = 14
Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b
 [<606931e5>] panic+0x197/0x376
"""
    assert _why(console) == ("userspace - ptrace set fp regs failed, errno = 14; "
                             "Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b")
    assert _why("a\nmodprobe: module vcan not found\nlast\n") == "modprobe: module vcan not found"
    assert _why("booting\nhalted\n") == "halted"
