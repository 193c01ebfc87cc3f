"""Fewer system calls per CAN frame on SocketCAN: the daemon's hot path past python-can's
``recv``/``send``.

python-can opens the bus (the socket, the kernel receive filters, the error-frame mask); this
only reads and writes its socket. Why: on a car computer every system call costs, and under
User-Mode Linux (where navd's SocketCAN tests run) each is a trap to the host kernel.
``BusABC.recv(timeout)`` makes four per frame (two ``clock_gettime`` for its timeout
bookkeeping, a ``select``, the ``recvmsg``) and ``SocketcanBus.send(msg, timeout)`` three (a
clock read, a ``select``, the ``sendto``). Measured with ``strace -c`` on ``navd run`` in UML
(``benchmarks/bench_busload.py --profile``): 26,473 ``clock_gettime`` and 7,593 ``pselect6``
of 43,803 calls, for 1,513 frames received and 6,057 sent.

Here a receive is one blocking ``recvmsg`` bounded by the socket's own ``SO_RCVTIMEO`` (the
kernel keeps the time), parsed by python-can's ``capture_message`` (timestamps, flags, error
frames exactly as its ``recv`` gives them); a send is one ``send`` with ``MSG_DONTWAIT``: a full
transmit queue gives EAGAIN/ENOBUFS at once, which the daemon counts as a dropped frame, where
waiting would hold up the inputs behind it.

A receive still costs two calls: CPython's ``socket.recvmsg`` turns the AF_CAN source address
into a Python tuple, and for that asks the kernel the interface's name (``ioctl(SIOCGIFNAME)``)
on every frame (seen with ``strace -e trace=ioctl,recvmsg`` on ``navd run`` in UML). The
standard library has no ``recvmsg`` without the address, and the kernel's receive timestamp
comes only with ``recvmsg`` (ancillary data) or another call (``SIOCGSTAMP``), so it stays.
"""

from __future__ import annotations

import errno
import select
import socket
import struct

import can

try:  # python-can's SocketCAN frame codec (Linux only)
    from can.interfaces.socketcan import SocketcanBus
    from can.interfaces.socketcan.socketcan import build_can_frame, capture_message
except ImportError:  # pragma: no cover - not Linux
    SocketcanBus = None  # type: ignore[assignment,misc]

#: errno of a receive that timed out (SO_RCVTIMEO) rather than failed
_TIMED_OUT = {errno.EAGAIN, errno.EWOULDBLOCK}


class RawSocketIO:
    """Receive and send on a python-can ``SocketcanBus``'s socket: a send in one system call, a
    receive in two (see the module docstring).

    ``recv()`` returns a ``can.Message`` or None when ``timeout_s`` passed with no frame; it
    raises ``can.CanOperationError`` (with ``error_code``, the errno) as ``bus.recv`` does when
    the interface fails. ``send(msg)`` raises OSError as the socket does (EAGAIN/ENOBUFS: the
    transmit queue is full).
    """

    def __init__(self, bus: can.BusABC, timeout_s: float):
        self.sock: socket.socket = bus.socket  # type: ignore[attr-defined]
        self.channel = bus.channel if isinstance(getattr(bus, "channel", None), str) else None
        sec = int(timeout_s)
        usec = int(round((timeout_s - sec) * 1e6))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))

    @staticmethod
    def usable(bus: can.BusABC) -> bool:
        """A SocketCAN bus whose socket blocks (python-can's default): then a receive can wait
        in the kernel instead of in ``select``."""
        if SocketcanBus is None or not isinstance(bus, SocketcanBus):
            return False
        sock = getattr(bus, "socket", None)
        return isinstance(sock, socket.socket) and sock.gettimeout() is None

    def recv(self) -> can.Message | None:
        try:
            msg = capture_message(self.sock, False)
        except can.CanOperationError as exc:
            if exc.error_code in _TIMED_OUT:
                return None
            raise
        if msg is not None and not msg.channel:
            msg.channel = self.channel
        return msg

    def readable(self, timeout_s: float) -> bool:
        """Whether a frame (or an error) is waiting, after at most ``timeout_s`` (one ``select``)."""
        return bool(select.select((self.sock,), (), (), timeout_s)[0])

    def send(self, msg: can.Message) -> None:
        self.sock.send(build_can_frame(msg), socket.MSG_DONTWAIT)
