"""A private gpsd fed by gpsfake, for tests of navd's gpsd client.

``GpsFake(logfile)`` starts ``gpsfake`` (which starts its own ``gpsd -N -S PORT`` and feeds it
the log through a pty) on a free loopback port and stops both on exit::

    with GpsFake(nmea_file, cycle=0.05) as gf:
        reports = read_reports(gf.host, gf.port, until=lambda r: ...)

Observed with gpsd/gpsfake 3.22 (Debian 12), as root:

- gpsfake needs no ``-S``/``-u`` as root; gpsd drops to the ``gpsd`` user itself.
- ``-o`` is broken in 3.22: gpsfake iterates the option *string* character by character, so
  ``--options=-n`` reaches gpsd as ``- n`` (two bogus device names). This class therefore passes
  ``-n`` through gpsfake's own ``-n`` (``nowait``) and has no free-form gpsd options.
- with ``-1`` gpsfake does not exit when the log is used up (it spins on the CPU); SIGTERM makes
  it kill gpsd but may leave gpsfake running, so :meth:`GpsFake.stop` ends the whole process
  group, SIGTERM then SIGKILL, and removes the control socket ``/tmp/gpsfake-PID.sock``.
- ``-c CYCLE`` is a sleep after each sentence (line), not per epoch.

The same class works inside User-Mode Linux (it has its own loopback; devpts is mounted by the
init script), e.g. from a Python script run by :func:`harness.uml.run_in_uml`;
:func:`gpsfake_shell` gives the same as shell lines.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from . import GpsFakeError

WATCH_JSON = b'?WATCH={"enable":true,"json":true}\n'


def gpsfake_unavailable_reason() -> str | None:
    """None when gpsfake and gpsd are installed, else why not (for a skip message)."""
    for prog in ("gpsfake", "gpsd"):
        if shutil.which(prog) is None and not os.access(f"/usr/sbin/{prog}", os.X_OK):
            return f"{prog} not found (apt-get install gpsd gpsd-clients, or ./dev setup as root)"
    return None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class GpsFake:
    """gpsfake + its private gpsd, listening on ``host:port`` (loopback).

    ``cycle``: seconds gpsfake sleeps after each sentence. ``once``: play the log once (``-1``)
    instead of looping. ``nowait``: gpsd opens the fake device at once (gpsd ``-n``).
    ``debug``: gpsd debug level (``-D``). ``startup_timeout``: seconds to wait for the port.
    """

    host = "127.0.0.1"

    def __init__(self, logfile: Path | str, *, cycle: float = 0.1, once: bool = True,
                 nowait: bool = True, port: int | None = None, debug: int | None = None,
                 startup_timeout: float = 20.0):
        self.logfile = Path(logfile).resolve()
        if not self.logfile.is_file():
            raise GpsFakeError(f"gpsfake log {self.logfile} not found")
        self.cycle = cycle
        self.once = once
        self.nowait = nowait
        self.port = port or free_port()
        self.debug = debug
        self.startup_timeout = startup_timeout
        self.proc: subprocess.Popen | None = None
        self._logdir: str | None = None

    def command(self) -> list[str]:
        cmd = ["gpsfake", "-q", "-P", str(self.port), "-c", repr(float(self.cycle))]
        if self.once:
            cmd.append("-1")
        if self.nowait:
            cmd.append("-n")
        if self.debug is not None:
            cmd += ["-D", str(self.debug)]
        return cmd + [str(self.logfile)]

    def __enter__(self) -> "GpsFake":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self._logdir = tempfile.mkdtemp(prefix="gpsfake-")
        out = open(Path(self._logdir) / "gpsfake.log", "wb")
        self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL, stdout=out,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        out.close()
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                text = self.output()
                self.stop()
                raise GpsFakeError(f"gpsfake exited with {self.proc.returncode} before gpsd "
                                   f"listened on port {self.port}:\n{text}")
            try:
                socket.create_connection((self.host, self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.05)
        text = self.output()
        self.stop()
        raise GpsFakeError(f"gpsd from gpsfake did not listen on {self.host}:{self.port} within "
                           f"{self.startup_timeout:.0f} s:\n{text}")

    def output(self) -> str:
        """gpsfake's and gpsd's stdout/stderr so far."""
        if not self._logdir:
            return ""
        p = Path(self._logdir) / "gpsfake.log"
        return p.read_text(errors="replace") if p.is_file() else ""

    def stop(self) -> None:
        """End gpsfake and its gpsd (process group: SIGTERM, 3 s grace, SIGKILL)."""
        proc, self.proc = self.proc, None
        if proc is not None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=3.0)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
            # gpsfake may ignore SIGTERM, and gpsd may outlive gpsfake in the group
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=5.0)
            Path(f"/tmp/gpsfake-{proc.pid}.sock").unlink(missing_ok=True)
        if self._logdir:
            shutil.rmtree(self._logdir, ignore_errors=True)
            self._logdir = None


def read_reports(host: str, port: int, *, until: Callable[[list[dict]], bool],
                 timeout: float = 20.0, watch: bytes = WATCH_JSON) -> list[dict]:
    """Connect to gpsd with a raw socket, send ``watch``, collect JSON reports (one per line)
    until ``until(reports)`` is true; raise TimeoutError naming what arrived after ``timeout``
    seconds."""
    reports: list[dict] = []
    deadline = time.monotonic() + timeout
    with socket.create_connection((host, port), timeout=5) as sock:
        sock.sendall(watch)
        sock.settimeout(0.5)
        buf = b""
        while not until(reports):
            if time.monotonic() > deadline:
                classes = [r.get("class") for r in reports]
                raise TimeoutError(f"gpsd {host}:{port}: condition not met in {timeout} s; "
                                   f"got {len(reports)} reports {classes}")
            try:
                chunk = sock.recv(65536)
            except socket.timeout:
                continue
            if not chunk:
                raise ConnectionError(f"gpsd {host}:{port} closed the connection")
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                if line.strip():
                    report = json.loads(line)
                    report["_t_rx"] = time.monotonic()
                    reports.append(report)
    return reports


def gpsfake_shell(logfile: str, *, port: int = 2947, cycle: float = 0.1, once: bool = True) -> str:
    """Shell lines (POSIX sh) that start gpsfake+gpsd in the background on 127.0.0.1:``port``
    and wait up to 20 s until it listens; ``$GPSFAKE_PID`` is set; ``kill $GPSFAKE_PID`` (or
    the end of the UML run) stops it. For scripts run inside UML."""
    q = shlex.quote
    flags = "-1 " if once else ""
    return (
        f"gpsfake -q -n {flags}-P {int(port)} -c {float(cycle)!r} {q(logfile)} "
        f"> gpsfake.log 2>&1 &\n"
        "GPSFAKE_PID=$!\n"
        f"python3 -c 'import socket,sys,time\n"
        f"for _ in range(400):\n"
        f"    try: socket.create_connection((\"127.0.0.1\", {int(port)}), 0.5).close(); sys.exit(0)\n"
        f"    except OSError: time.sleep(0.05)\n"
        f"sys.exit(\"gpsd not listening on port {int(port)}\")' || exit 1\n"
    )
