"""Inside User-Mode Linux: ``navd run`` on vcan0 while this script plays a drive, once as it is
and once with the system clock stepped (``date -s``) several times during the drive.

Run by ``tests/test_fault_clock_uml.py`` as ``python clockstep.py SPEC.json``. Every schedule
here runs on CLOCK_MONOTONIC, which a step of the system clock does not move: canplayer and the
e2e driver (``drive.py``) pace on the wall clock, and a step of an hour back would stall them
for that hour. The spec (JSON)::

    outdir       folder for the results (the run's hostfs folder)
    frames       candump -L file of the drive's input frames (log clock)
    t_log0       log time of the first frame (the drive's start)
    nmea_lines   [[t_emit_log_s, sentence], ...], written into the FIFO at their log time
    pos_id       NAVD_POS_LOCAL's frame id: navd's states as they reach the bus
    runs         [{"name", "navd": argv, "fifo": path, "steps": [[at_s, delta_s], ...]}, ...]
    tail_s       s navd runs on after the last frame, then SIGTERM

For each run it writes ``<name>-pos.jsonl`` (every NAVD_POS_LOCAL frame: the monotonic time it
was received here, its payload), ``<name>-stdout.txt``/``-stderr.txt``; and ``result.json``:
per run navd's exit status, the monotonic time of the first frame played, how late the
player ran, and each step: the size asked, the monotonic time after it, and the size it had
(the wall clock's move less the monotonic clock's around ``date``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from drive import rcvlist_count, wait_for  # noqa: E402

CAN_FRAME = struct.Struct("=IB3x8s")
CAN_EFF_FLAG = 0x80000000


def read_frames(path: str) -> list[tuple[float, int, bytes]]:
    """(log time, id with CAN_EFF_FLAG for 29-bit ids, data) of a candump -L file."""
    out = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        stamp, _, frame = line.split()
        fid, data = frame.split("#")
        can_id = int(fid, 16) | (CAN_EFF_FLAG if len(fid) > 3 else 0)
        out.append((float(stamp.strip("()")), can_id, bytes.fromhex(data)))
    return out


def sleep_until(t_mono: float) -> None:
    d = t_mono - time.monotonic()
    if d > 0:
        time.sleep(d)


class PosRecorder:
    """Every frame of one id on vcan0 with the monotonic time this socket got it."""

    def __init__(self, can_id: int, path: Path):
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", can_id, 0x7FF))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("vcan0",))
        self.sock.settimeout(0.2)
        self.rows: list[list] = []
        self.path = path
        self.stopping = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stopping:
            try:
                raw = self.sock.recv(16)
            except socket.timeout:
                continue
            _, dlc, data = CAN_FRAME.unpack(raw)
            self.rows.append([time.monotonic(), data[:dlc].hex()])

    def stop(self) -> None:
        self.stopping = True
        self.thread.join(5)
        self.sock.close()
        self.path.write_text("".join(json.dumps(r) + "\n" for r in self.rows))


def play(spec: dict, run: dict, out: Path) -> dict:
    frames = read_frames(spec["frames"])
    t_log0 = float(spec["t_log0"])
    lines = spec["nmea_lines"]
    res: dict = {"steps": []}
    if os.path.exists(run["fifo"]):
        os.unlink(run["fifo"])
    os.mkfifo(run["fifo"])
    # date runs from a shell of its own: a fork of this process (its player thread) in UML
    # stalls it for up to 2 s
    shell = subprocess.Popen(["sh"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    n_before = rcvlist_count()
    navd = subprocess.Popen(run["navd"], stdout=open(out / f"{run['name']}-stdout.txt", "w"),
                            stderr=open(out / f"{run['name']}-stderr.txt", "w"))
    # the first run of a boot may compile the estimator's kernels (a source that is not the
    # one the session's cache holds): minutes, not seconds
    res["navd_ready_s"] = wait_for(lambda: rcvlist_count() > n_before or navd.poll() is not None,
                                   300, "navd's socket on vcan0")
    if navd.poll() is not None:
        res["navd_rc"] = navd.returncode
        return res
    pos = PosRecorder(int(spec["pos_id"]), out / f"{run['name']}-pos.jsonl")
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    sock.bind(("vcan0",))
    m0 = time.monotonic() + 0.3

    def feed() -> None:
        with open(run["fifo"], "w") as f:  # blocks until navd's source opened it
            i = 0
            while i < len(lines) and lines[i][0] < t_log0:
                f.write(lines[i][1] + "\r\n")
                i += 1
            f.flush()
            for t_emit, line in lines[i:]:
                sleep_until(m0 + (t_emit - t_log0))
                f.write(line + "\r\n")
                f.flush()

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()

    def stepper() -> None:
        for at, delta in run.get("steps", []):
            sleep_until(m0 + at)
            m_before, before = time.monotonic(), time.time()
            # date -s as an administrator (or ntpdate, chronyd's makestep) steps the clock; by
            # date's own reading of it, whenever date gets to run
            shell.stdin.write(f"date -u -s '{delta:+.0f} seconds' >/dev/null && echo ok || echo failed\n")
            shell.stdin.flush()
            said = shell.stdout.readline().strip()
            after, m_after = time.time(), time.monotonic()
            if said != "ok":
                raise SystemExit(f"clockstep.py: date -s {delta:+.0f} s: {said or 'no answer'}")
            res["steps"].append({"asked": delta, "m": m_after, "step": (after - before) - (m_after - m_before)})

    steps = threading.Thread(target=stepper, daemon=True)
    steps.start()
    res["m_first_frame"] = m0
    late, n_late = 0.0, 0
    for t, can_id, data in frames:
        target = m0 + (t - t_log0)
        sleep_until(target)
        d = time.monotonic() - target
        late = max(late, d)
        n_late += d > 0.02
        sock.send(CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\0")))
    # a player that UML could not run in time sends in bursts: fewer 20 ms slots with inputs
    res["player_max_late_s"], res["player_late_frames"], res["frames"] = late, n_late, len(frames)
    res["m_last_frame"] = time.monotonic()
    steps.join(60)
    shell.stdin.close()
    shell.wait(10)
    time.sleep(float(spec.get("tail_s", 1.0)))
    navd.send_signal(signal.SIGTERM)
    try:
        res["navd_rc"] = navd.wait(timeout=60)
    except subprocess.TimeoutExpired:
        navd.kill()
        res["navd_rc"] = "killed after 60 s"
    time.sleep(0.3)
    pos.stop()
    sock.close()
    feeder.join(5)
    return res


#: a run whose player sent more than this share of the frames over 20 ms late runs once more:
#: UML did not get the CPU to play the drive in real time (the host's other jobs), and navd's
#: real-time figures would measure the host (as tests/e2e/common.py does for a starved drive)
STARVED_LATE_SHARE = 0.1


def main() -> int:
    spec = json.loads(Path(sys.argv[1]).read_text())
    out = Path(spec["outdir"])
    result = {}
    for run in spec["runs"]:
        name = run["name"]
        for attempt in (1, 2):
            res = play(spec, run, out)
            res["attempt"] = attempt
            result[name] = res
            if attempt == 2 or res.get("player_late_frames", 0) <= STARVED_LATE_SHARE * res.get("frames", 1):
                break
            keep = out / f"{name}-starved-{attempt}"  # kept for a look; the run starts afresh
            keep.mkdir()
            for p in list(out.glob(f"{name}-*.txt")) + list(out.glob(f"{name}-*.jsonl")) + [out / f"log-{name}"]:
                if p.exists():
                    p.rename(keep / p.name)
            (keep / "result.json").write_text(json.dumps(res, indent=1))
            state = run.get("state_dir")  # navd's state: a fresh start, as the first run's
            if state and os.path.isdir(state):
                shutil.rmtree(state)
        (out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
