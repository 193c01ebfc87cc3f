"""One end-to-end drive inside User-Mode Linux: ``navd run`` on vcan0 while canplayer plays a
log, candump records the bus, NMEA is paced into a FIFO or over UDP into a private gpsd (or
gpsfake feeds one), and scheduled faults happen (link down/up, gpsd killed and restarted).

Run inside UML by ``tests/e2e/common.py`` as ``python drive.py SPEC.json``. The spec (JSON)::

    outdir        folder for every result (the hostfs folder of the run)
    navd          argv of navd, e.g. [python, -m, navd, run, --config, FILE, ...]
    can_log       candump -L file to play; map      canplayer mapping, e.g. "vcan0=vcan0"
    nmea_fifo     FIFO path navd reads (config gnss.sources: [{type: nmea, path: ...}]) or null
    nmea_lines    [[t_emit_log_s, line], ...] written to the FIFO at their log time
    gpsfake       null or {"log": FILE, "port": N, "cycle": s, "start_s": s}
    gpsd          null or {"port": N, "udp_port": M, "lines": [[t_emit_log_s, sentence], ...]}:
                  a private gpsd fed NMEA over UDP, paced like the FIFO (``UdpGpsd``); the
                  events gpsd_kill/gpsd_start act on it; a gpsd client of this script records
                  every TPV (``gpsd_tpvs`` in result.json: [arrival, fix time, mode])
    t_log0        log time (s) that maps to the start of canplayer (its first frame)
    first_frame   [id, data hex] of that first frame: NMEA is paced from its arrival
    events        [[at_s, action], ...]: link_down, link_up, gpsd_kill, gpsd_start; at_s after
                  the start of canplayer (wall clock)
    tail_s        s to keep navd running after canplayer ends, then SIGTERM

Writes ``candump.log`` (every frame on vcan0, candump's log format),
``navd-stdout.txt``/``navd-stderr.txt``, and ``result.json`` (navd's exit status, the wall times
of the start and of every event as ``[before, action, after]``, in UTC epoch s: the clock
candump stamps with).
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path


SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29)  # asm-generic/socket.h (Python has no name)


def rcvlist_count(iface: str = "vcan0") -> int:
    """Receive filters registered on ``iface``: lets the driver wait until candump and navd
    listen before playing. candump's catch-all filter is in ``rcvlist_all``; navd's exact-id
    filters (its input ids) are in ``rcvlist_sff`` (``_fil``/``_eff`` for masks, 29-bit)."""
    n = 0
    for name in ("rcvlist_all", "rcvlist_fil", "rcvlist_sff", "rcvlist_eff"):
        try:
            text = Path("/proc/net/can", name).read_text()
        except OSError:
            continue
        n += sum(1 for line in text.splitlines() if line.strip().startswith(iface))
    return n


def wait_for(cond, timeout: float, what: str) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return time.monotonic() - t0
        time.sleep(0.02)
    raise SystemExit(f"drive.py: timed out after {timeout} s waiting for {what}")


class Recorder:
    """candump of vcan0 into ``path`` (``-L`` format), for the whole drive.

    candump runs with ``-l``, which writes its own log file through stdio's buffer; with ``-L``
    to stdout it flushes stdout after every frame, one more system call per frame (on hostfs:
    the host's too), and inside UML every one is CPU that navd does not get. ``-l`` names its
    file after the second it started in the current folder, so each start gets a folder of its
    own, and ``stop`` joins the files in order. ``-D`` keeps candump through vcan0 going down;
    should it exit all the same, it is started again at once (the new socket blocks until the
    link is back: nothing is lost that the bus carried)."""

    def __init__(self, path: Path, iface: str = "vcan0"):
        self.path, self.iface = path, iface
        self.parts = path.parent / (path.name + ".d")
        self.parts.mkdir()
        self.proc: subprocess.Popen | None = None
        self.stopping = False
        self.restarts = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        base = rcvlist_count(self.iface)
        self.thread.start()
        wait_for(lambda: rcvlist_count(self.iface) > base, 10, "candump's socket on vcan0")

    def _run(self) -> None:
        while not self.stopping:
            cwd = self.parts / str(self.restarts)
            cwd.mkdir()
            # 8 MiB receive buffer: candump must not lose frames while UML deschedules it
            self.proc = subprocess.Popen(["candump", "-l", "-D", "-r", str(8 << 20), self.iface],
                                         cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            self.proc.wait()
            if self.stopping:
                break
            self.restarts += 1
            time.sleep(0.02)

    def stop(self) -> None:
        self.stopping = True
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # candump closes (flushes) its file on SIGINT
        self.thread.join(timeout=10)
        with open(self.path, "wb") as out:
            for i in range(self.restarts + 1):
                for part in sorted((self.parts / str(i)).glob("candump-*.log")):
                    out.write(part.read_bytes())


class FirstFrame:
    """The kernel receive time of the first frame canplayer puts on ``iface``. canplayer keeps
    its log's spacing from its own first frame, but starts tens of ms (varying) after it is
    spawned inside UML: NMEA paced from the spawn time would run that much ahead of the CAN
    stream, a constant GNSS-vs-CAN time error (0.75 m at 15 m/s per 50 ms)."""

    def __init__(self, iface: str, can_id: int, data: bytes):
        self.can_id, self.data = can_id, data
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMP, 1)
        self.sock.bind((iface,))  # before canplayer starts: its first frame is not missed
        self.sock.settimeout(60)
        self.t: float | None = None
        self.done = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        try:
            while True:  # navd's own frames are on the bus too: wait for the played one
                raw, anc, _, _ = self.sock.recvmsg(16, socket.CMSG_SPACE(16))
                can_id, dlc = struct.unpack("=IB3x", raw[:8])
                if can_id & 0x1FFFFFFF == self.can_id and raw[8:8 + dlc] == self.data:
                    break
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMP:
                    sec, usec = struct.unpack("qq", data[:16])
                    self.t = sec + usec * 1e-6
            if self.t is None:
                self.t = time.time()
        except OSError:
            pass
        finally:
            self.sock.close()
            self.done.set()


def parse_gpsd_time(text: str) -> float:
    """gpsd's ``2026-06-01T12:00:00.100Z`` as UTC epoch s."""
    import calendar

    date, clock = text.rstrip("Z").split("T")
    y, mo, d = (int(v) for v in date.split("-"))
    hh, mm, ss = clock.split(":")
    return calendar.timegm((y, mo, d, int(hh), int(mm), 0)) + float(ss)


class GpsdWatch:
    """A gpsd client of its own on ``port`` (reconnecting while gpsd is away): every TPV with a
    time as ``[arrival (wall, epoch s), fix time (UTC epoch s), mode]``. It measures gpsfake's
    real pace: gpsfake sleeps ``-c`` after every sentence and its own loop adds to that."""

    def __init__(self, port: int):
        self.port = port
        self.rows: list[list[float]] = []
        self.stopping = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stopping:
            try:
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=0.5)
            except OSError:
                time.sleep(0.05)
                continue
            try:
                sock.sendall(b'?WATCH={"enable":true,"json":true}\n')
                sock.settimeout(0.5)
                buf = b""
                while not self.stopping:
                    try:
                        chunk = sock.recv(65536)
                    except socket.timeout:
                        continue
                    if not chunk:
                        break
                    t = time.time()
                    buf += chunk
                    *lines, buf = buf.split(b"\n")
                    for line in lines:
                        try:
                            r = json.loads(line)
                        except ValueError:
                            continue
                        if r.get("class") == "TPV" and r.get("time"):
                            self.rows.append([t, parse_gpsd_time(r["time"]), int(r.get("mode", 0))])
            except OSError:
                pass
            finally:
                sock.close()

    def stop(self) -> None:
        self.stopping = True
        self.thread.join(timeout=5)


class UdpGpsd:
    """A private gpsd (``gpsd -N -n -b -S PORT udp://127.0.0.1:UDP_PORT``) fed NMEA datagrams
    by this script at the receiver's own emission times, paced from canplayer's first frame
    like the FIFO: the real gpsd with a receiver on the wire, GNSS and CAN on one clock.

    gpsfake cannot be paced from a clock (it sleeps ``-c`` after each sentence; measured inside
    UML: its loop adds 0.9-1.5 ms per sentence as the load changes, and its start-up, spawn to
    first TPV, took 3.3-4.7 s): over a drive its fixes ran 0.9 s early to 0.3 s late against
    the CAN stream. While gpsd is killed the datagrams find no socket and are lost, as a serial
    line's bytes with no reader."""

    def __init__(self, g: dict, out: Path):
        self.port, self.udp_port = int(g["port"]), int(g["udp_port"])
        self.lines = g["lines"]
        self.out = out
        self.proc: subprocess.Popen | None = None
        self.sent = self.dropped = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def start(self, timeout: float = 30.0) -> float:
        """Start gpsd and wait until it listens; the s that took."""
        t0 = time.monotonic()
        self.proc = subprocess.Popen(["gpsd", "-N", "-n", "-b", "-S", str(self.port),
                                      f"udp://127.0.0.1:{self.udp_port}"],
                                     stdout=open(self.out / "gpsd.log", "a"), stderr=subprocess.STDOUT,
                                     start_new_session=True)

        def listening() -> bool:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return True
            except OSError:
                return self.proc.poll() is not None

        wait_for(listening, timeout, f"gpsd on port {self.port}")
        if self.proc.poll() is not None:
            raise SystemExit(f"drive.py: gpsd exited with {self.proc.returncode} (see gpsd.log)")
        return time.monotonic() - t0

    def kill(self) -> None:
        """SIGKILL: a crash, not a shutdown."""
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait()
            self.proc = None

    def send(self, line: str) -> None:
        try:
            self.sock.sendto((line + "\r\n").encode(), ("127.0.0.1", self.udp_port))
            self.sent += 1
        except OSError:  # ECONNREFUSED from an earlier datagram while gpsd was away
            self.dropped += 1

    def feed(self, first: "FirstFrame", t_log0: float, t_default: float, res: dict) -> None:
        i = 0
        while i < len(self.lines) and self.lines[i][0] < t_log0:
            self.send(self.lines[i][1])
            i += 1
        first.done.wait(60)
        t0 = first.t if first.t is not None else t_default
        for t_emit, line in self.lines[i:]:
            delay = t0 + (t_emit - t_log0) - time.time()
            if delay > 0:
                time.sleep(delay)
            self.send(line)
        res["gpsd_feed_done"] = time.time()


def main() -> int:
    spec = json.loads(Path(sys.argv[1]).read_text())
    out = Path(spec["outdir"])
    res: dict = {"events": []}
    dump = Recorder(out / "candump.log")
    dump.start()

    gpsfake = None

    def start_gpsfake():
        g = spec["gpsfake"]
        return subprocess.Popen(
            ["gpsfake", "-q", "-n", "-1", "-P", str(g["port"]), "-c", repr(float(g["cycle"])),
             g["log"]], stdout=open(out / "gpsfake.log", "a"), stderr=subprocess.STDOUT,
            start_new_session=True)

    if spec.get("nmea_fifo"):
        os.mkfifo(spec["nmea_fifo"])
    n_before = rcvlist_count()
    t_navd = time.time()
    navd = subprocess.Popen(spec["navd"], stdout=open(out / "navd-stdout.txt", "w"),
                            stderr=open(out / "navd-stderr.txt", "w"))
    # navd is ready when its CAN socket is registered (numba's cache makes start-up a few s)
    res["navd_ready_s"] = wait_for(lambda: rcvlist_count() > n_before or navd.poll() is not None,
                                   90, "navd's socket on vcan0")
    if navd.poll() is not None:
        res["navd_rc"] = navd.returncode
        res["error"] = "navd exited before listening"
        dump.stop()
        (out / "result.json").write_text(json.dumps(res, indent=1))
        return 1
    res["t_navd_start"] = t_navd

    fifo_thread = None
    t_start = time.time() + 0.2
    udp_gpsd = UdpGpsd(spec["gpsd"], out) if spec.get("gpsd") else None
    watch = None
    if udp_gpsd is not None:
        res["gpsd_startup_s"] = [udp_gpsd.start()]
        watch = GpsdWatch(udp_gpsd.port)
        t_start = time.time() + 0.2
    t_log0 = float(spec["t_log0"])

    first = FirstFrame(spec["map"].split("=")[0], int(spec["first_frame"][0]),
                       bytes.fromhex(spec["first_frame"][1]))

    def feed_fifo():
        # opening blocks until navd's source opened its end
        with open(spec["nmea_fifo"], "w") as f:
            lines = spec["nmea_lines"]
            # what the receiver sent before the first frame goes out at once; from the first
            # frame on, the CAN stream's own time is the clock
            i = 0
            while i < len(lines) and lines[i][0] < t_log0:
                f.write(lines[i][1] + "\r\n")
                i += 1
            f.flush()
            first.done.wait(60)
            t0 = first.t if first.t is not None else t_start
            res["t_first_frame"] = first.t
            for t_emit, line in lines[i:]:
                delay = t0 + (t_emit - t_log0) - time.time()
                if delay > 0:
                    time.sleep(delay)
                f.write(line + "\r\n")
                f.flush()

    if spec.get("nmea_fifo"):
        fifo_thread = threading.Thread(target=feed_fifo, daemon=True)
        fifo_thread.start()
    if udp_gpsd is not None:
        threading.Thread(target=udp_gpsd.feed, args=(first, t_log0, t_start, res), daemon=True).start()
    if spec.get("gpsfake") and spec["gpsfake"].get("start_s", 0) <= 0:
        gpsfake = start_gpsfake()
    if spec.get("gateway"):
        # canplayer plays onto vcan1 and can-gw forwards to vcan0 (echo on, so local sockets see
        # it): taking vcan0 down then drops frames as a cut bus would, and canplayer, which
        # stops at its first failed write, keeps going
        subprocess.run(["cangw", "-A", "-s", "vcan1", "-d", "vcan0", "-e"], check=True)
    time.sleep(max(0.0, t_start - time.time()))
    res["t_start"] = time.time()
    player = subprocess.Popen(["canplayer", "-I", spec["can_log"], spec["map"]],
                              stdout=open(out / "canplayer.log", "w"), stderr=subprocess.STDOUT)
    pending = sorted(spec.get("events", []))
    if spec.get("gpsfake") and spec["gpsfake"].get("start_s", 0) > 0:
        pending = sorted(pending + [[spec["gpsfake"]["start_s"], "gpsd_start"]])
    # the loop sleeps until the next event or canplayer's exit, whichever comes first: every
    # wake-up of this script inside UML is CPU that navd does not get
    player_exit = os.pidfd_open(player.pid)
    while player.poll() is None or pending:
        if pending and time.time() - res["t_start"] >= pending[0][0]:
            _, action = pending.pop(0)
            t = time.time()
            if action == "link_down":
                subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
            elif action == "link_up":
                subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
            elif action == "gpsd_kill" and udp_gpsd is not None:
                udp_gpsd.kill()
            elif action == "gpsd_start" and udp_gpsd is not None:
                res["gpsd_startup_s"].append(udp_gpsd.start())
            elif action == "gpsd_kill" and gpsfake is not None:
                os.killpg(gpsfake.pid, signal.SIGKILL)  # gpsfake and its gpsd: a crash
                gpsfake.wait()
                gpsfake = None
            elif action == "gpsd_start":
                gpsfake = start_gpsfake()
            # [before, action, after]: the link state changed somewhere in between (an `ip`
            # command inside UML takes tens of ms)
            res["events"].append([t, action, time.time()])
            continue
        if player.poll() is not None and pending and pending[0][0] > time.time() - res["t_start"] + 30:
            break
        wait = max(0.0, pending[0][0] - (time.time() - res["t_start"])) if pending else None
        if player.returncode is None:
            select.select([player_exit], [], [], wait)
        else:
            time.sleep(wait or 0.0)
    os.close(player_exit)
    res["t_player_end"] = time.time()
    res["canplayer_rc"] = player.returncode
    time.sleep(float(spec.get("tail_s", 1.0)))
    res["t_sigterm"] = time.time()
    navd.send_signal(signal.SIGTERM)
    try:
        res["navd_rc"] = navd.wait(timeout=30)
    except subprocess.TimeoutExpired:
        navd.kill()
        res["navd_rc"] = "killed after 30 s"
    res["t_navd_exit"] = time.time()
    if gpsfake is not None:
        os.killpg(gpsfake.pid, signal.SIGKILL)
    if udp_gpsd is not None:
        udp_gpsd.kill()
        watch.stop()
        res["gpsd_sent"], res["gpsd_dropped"] = udp_gpsd.sent, udp_gpsd.dropped
        res["gpsd_tpvs"] = watch.rows  # [arrival, fix time, mode] as a gpsd client saw them
        res["t_first_frame"] = first.t
    time.sleep(0.3)  # candump reads what is still queued
    dump.stop()
    res["candump_restarts"] = dump.restarts
    (out / "result.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
