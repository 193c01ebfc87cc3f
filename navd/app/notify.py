"""sd_notify(3) without libsystemd: datagrams to ``$NOTIFY_SOCKET``.

systemd (``Type=notify``) passes the path of an AF_UNIX datagram socket in ``NOTIFY_SOCKET``;
a leading ``@`` means the Linux abstract namespace (the ``@`` stands for a NUL byte). Every
call here is a no-op when the variable is unset (navd run by hand), and never raises: a
notification that cannot be sent is logged once and counted in ``errors``, because the
navigation loop must not stop over it.

``WATCHDOG_USEC`` (set with ``WatchdogSec=``) is the watchdog timeout in microseconds;
``watchdog_interval()`` returns half of it in seconds, the interval systemd recommends
between two ``WATCHDOG=1``. ``WATCHDOG_PID``, when set, names the process the watchdog is
meant for: another process (a child) ignores it.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("navd.notify")


class Notifier:
    """One process's connection to systemd's notification socket (a no-op outside systemd)."""

    def __init__(self, env: dict | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET") or None
        if addr and addr.startswith("@"):
            addr = "\0" + addr[1:]
        self.address: str | None = addr
        self._sock: socket.socket | None = None
        self.errors = 0
        self.sent = 0
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        self._watchdog_usec: int | None = None
        try:
            if usec and (not pid or int(pid) == os.getpid()):
                self._watchdog_usec = int(usec) if int(usec) > 0 else None
        except ValueError:
            log.warning("ignoring WATCHDOG_USEC=%r / WATCHDOG_PID=%r: not integers", usec, pid)

    @property
    def enabled(self) -> bool:
        """True when running under systemd with a notification socket."""
        return self.address is not None

    def notify(self, text: str) -> bool:
        """Send one notification (``KEY=VALUE`` lines); False when not sent."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(text.encode("utf-8", "replace"), self.address)
            self.sent += 1
            return True
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                log.warning("sd_notify to %r failed: %s", self.address, exc)
            return False

    def ready(self) -> bool:
        return self.notify("READY=1")

    def status(self, text: str) -> bool:
        # one line: systemctl status shows STATUS= as is, a newline would cut it
        return self.notify("STATUS=" + text.replace("\n", " "))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def watchdog_interval(self) -> float | None:
        """Seconds between two watchdog pings (half of ``WATCHDOG_USEC``), None without one."""
        if self._watchdog_usec is None or self.address is None:
            return None
        return self._watchdog_usec / 2e6

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


_default: Notifier | None = None


def _n() -> Notifier:
    global _default
    if _default is None:
        _default = Notifier()
    return _default


def ready() -> bool:
    """``READY=1`` on the process's default notifier (from the environment at first use)."""
    return _n().ready()


def status(text: str) -> bool:
    return _n().status(text)


def watchdog() -> bool:
    return _n().watchdog()


def stopping() -> bool:
    return _n().stopping()


def watchdog_interval() -> float | None:
    return _n().watchdog_interval()


__all__ = ["Notifier", "ready", "status", "watchdog", "stopping", "watchdog_interval"]
