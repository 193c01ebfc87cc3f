"""Fewer system calls per CAN frame on SocketCAN: the daemon's hot path past python-can's
``recv``/``send``.

python-can opens the bus (the socket, the kernel receive filters, the error-frame mask, the
receive timestamps); this only reads and writes its socket. Why: on a car computer every system
call costs, and under User-Mode Linux (where navd's SocketCAN tests run) each is a trap to the
host kernel, 30-46 µs of the host's CPU (``benchmarks/bench_busload.py`` measures one per boot).
``BusABC.recv(timeout)`` makes four per frame (two ``clock_gettime`` for its timeout
bookkeeping, a ``select``, the ``recvmsg``) and ``SocketcanBus.send(msg, timeout)`` three (a
clock read, a ``select``, the ``sendto``). Measured with ``strace -c`` on ``navd run`` in UML
(``benchmarks/bench_busload.py --profile``): 26,473 ``clock_gettime`` and 7,593 ``pselect6``
of 43,803 calls, for 1,513 frames received and 6,057 sent.

Receive: one ``recvmmsg(MSG_WAITFORONE)`` waits for a frame, bounded by the socket's own
``SO_RCVTIMEO`` (the kernel keeps the time), and takes with it whatever else is already queued,
up to ``BATCH`` frames; ``recv`` hands them out one by one. It is called through ``ctypes``
with no source address: CPython's ``socket.recvmsg`` turns the AF_CAN address into a Python
tuple and for that asks the kernel the interface's name (``ioctl(SIOCGIFNAME)``) on every frame
(seen with ``strace`` on ``navd run`` in UML: one ``ioctl`` per ``recvmsg``). The frame, its
flags and its ``SO_TIMESTAMPNS`` stamp become a ``can.Message`` exactly as python-can's
``capture_message`` makes it (``tests/test_canio_rawio.py`` compares the two on vcan0).

Send: ``send_many`` hands an output step's frames (navd's 7 state frames, an alerts and a status
frame) to the kernel in one ``sendmmsg`` with ``MSG_DONTWAIT``: a full transmit queue gives
EAGAIN/ENOBUFS at once, which the daemon counts as a dropped frame, where waiting would hold up
the inputs behind it. The standard library's ``socket`` has neither call; ``ctypes`` reaches
libc's (glibc and musl have both). Where it cannot, ``RawSocketIO`` falls back to
``socket.recvmsg`` and one ``send`` per frame.
"""

from __future__ import annotations

import ctypes
import errno
import os
import socket
import struct
from collections import deque
from typing import Callable, Sequence

import can

try:  # python-can's SocketCAN frame codec (Linux only)
    from can.interfaces.socketcan import SocketcanBus
    from can.interfaces.socketcan.constants import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, CANFD_BRS, \
        CANFD_ESI, CANFD_MTU, SO_TIMESTAMPNS
    from can.interfaces.socketcan.socketcan import build_can_frame, capture_message, dissect_can_frame
except ImportError:  # pragma: no cover - not Linux
    SocketcanBus = None  # type: ignore[assignment,misc]

#: errno of a receive that timed out (SO_RCVTIMEO) rather than failed
_TIMED_OUT = {errno.EAGAIN, errno.EWOULDBLOCK}
#: frames one receive or send call takes at most: more than an output step's 9 frames, and
#: than the ~2 input frames a 100 Hz pair of messages queues between two receives
BATCH = 16
#: linux/socket.h: return once one message is in, with whatever else is queued (no name in Python)
MSG_WAITFORONE = 0x10000


class _MsgHdr(ctypes.Structure):
    """struct msghdr (the pointers as integers: the buffers are bytearrays of ours)."""

    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.c_void_p), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    """struct mmsghdr: a msghdr and the length the call received or sent."""

    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


_MM = ctypes.sizeof(_MMsgHdr)
_IOV = ctypes.sizeof(_IoVec)
_OFF_LEN = _MMsgHdr.msg_len.offset
_OFF_CTRLLEN = _MMsgHdr.msg_hdr.offset + _MsgHdr.msg_controllen.offset
_OFF_FLAGS = _MMsgHdr.msg_hdr.offset + _MsgHdr.msg_flags.offset
_OFF_IOVLEN_OF_IOV = _IoVec.iov_len.offset
_U32 = struct.Struct("@I")
_INT = struct.Struct("@i")
_SIZE = struct.Struct("@N")
_CMSG = struct.Struct("@Nii")  # struct cmsghdr: cmsg_len, cmsg_level, cmsg_type
_TIMESPEC = struct.Struct("@ll")
_CTRL = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
_CMSG_DATA = socket.CMSG_LEN(0) if hasattr(socket, "CMSG_LEN") else 0
_CMSG_FULL = socket.CMSG_LEN(_TIMESPEC.size) if hasattr(socket, "CMSG_LEN") else 0


def _address(buf: bytearray) -> int:
    """The address of a bytearray's storage (fixed: none of ours is ever resized)."""
    return ctypes.addressof((ctypes.c_char * len(buf)).from_buffer(buf))


def _libc_mmsg():
    """libc's ``recvmmsg`` and ``sendmmsg``, or None where ctypes cannot reach them."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        recvmmsg, sendmmsg = libc.recvmmsg, libc.sendmmsg
    except (OSError, AttributeError):
        return None
    recvmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    recvmmsg.restype = ctypes.c_int
    sendmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
    sendmmsg.restype = ctypes.c_int
    return recvmmsg, sendmmsg


_MMSG = _libc_mmsg() if SocketcanBus is not None else None


class _Batch:
    """``n`` message headers, each with one frame buffer (CANFD_MTU) and, to receive, a control
    buffer (one timestamp), in bytearrays whose addresses the headers hold."""

    def __init__(self, n: int, control: bool):
        self.n = n
        self.hdrs = bytearray(n * _MM)
        self.iovs = bytearray(n * _IOV)
        self.frames = bytearray(n * CANFD_MTU)
        self.ctrl = bytearray(max(1, n * _CTRL))
        self.addr = _address(self.hdrs)
        iov0, frame0, ctrl0 = _address(self.iovs), _address(self.frames), _address(self.ctrl)
        hdrs = (_MMsgHdr * n).from_buffer(self.hdrs)
        iovs = (_IoVec * n).from_buffer(self.iovs)
        for i in range(n):
            iovs[i].iov_base = frame0 + i * CANFD_MTU
            iovs[i].iov_len = CANFD_MTU
            h = hdrs[i].msg_hdr
            h.msg_iov = iov0 + i * _IOV
            h.msg_iovlen = 1
            if control:
                h.msg_control = ctrl0 + i * _CTRL
                h.msg_controllen = _CTRL
        del hdrs, iovs  # the views would pin the bytearrays' size, which never changes anyway


class RawSocketIO:
    """Receive and send on a python-can ``SocketcanBus``'s socket (see the module docstring).

    ``recv()`` returns a ``can.Message`` or None when ``timeout_s`` passed with no frame (or a
    signal came: the caller's loop then runs the handler and checks its stop flag); it raises
    ``can.CanOperationError`` (with ``error_code``, the errno) as ``bus.recv`` does when the
    interface fails. ``send_many(msgs)`` returns how many frames the kernel took, and the error
    of the next one when it refused it (EAGAIN/ENOBUFS: the transmit queue is full).
    """

    def __init__(self, bus: can.BusABC, timeout_s: float, batch: bool = True):
        self.sock: socket.socket = bus.socket  # type: ignore[attr-defined]
        self.fd = self.sock.fileno()
        self.channel = bus.channel if isinstance(getattr(bus, "channel", None), str) else None
        sec = int(timeout_s)
        usec = int(round((timeout_s - sec) * 1e6))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
        #: whether the batched calls are in use (False: libc has none, or the caller said so)
        self.batched = batch and _MMSG is not None and _CTRL > 0
        self._pending: deque[can.Message] = deque()
        if self.batched:
            self._rx, self._tx = _Batch(BATCH, control=True), _Batch(BATCH, control=False)

    @staticmethod
    def usable(bus: can.BusABC) -> bool:
        """A SocketCAN bus whose socket blocks (python-can's default): then a receive can wait
        in the kernel instead of in ``select``."""
        if SocketcanBus is None or not isinstance(bus, SocketcanBus):
            return False
        sock = getattr(bus, "socket", None)
        return isinstance(sock, socket.socket) and sock.gettimeout() is None

    def recv(self) -> can.Message | None:
        if self._pending:
            return self._pending.popleft()
        if not self.batched:
            try:
                msg = capture_message(self.sock, False)
            except can.CanOperationError as exc:
                if exc.error_code in _TIMED_OUT:
                    return None
                raise
            if msg is not None and not msg.channel:
                msg.channel = self.channel
            return msg
        rx = self._rx
        n = _MMSG[0](self.fd, rx.addr, rx.n, MSG_WAITFORONE, None)
        if n < 0:
            code = ctypes.get_errno()
            if code in _TIMED_OUT or code == errno.EINTR:
                return None
            raise can.CanOperationError(f"Error receiving: {os.strerror(code)}", code)
        hdrs, frames, ctrl, pending = rx.hdrs, rx.frames, rx.ctrl, self._pending
        for i in range(n):
            h = i * _MM
            length = _U32.unpack_from(hdrs, h + _OFF_LEN)[0]
            flags = _INT.unpack_from(hdrs, h + _OFF_FLAGS)[0]
            ctrl_len = _SIZE.unpack_from(hdrs, h + _OFF_CTRLLEN)[0]
            _SIZE.pack_into(hdrs, h + _OFF_CTRLLEN, _CTRL)  # the kernel wrote the length it used
            c = i * _CTRL
            _, level, kind = _CMSG.unpack_from(ctrl, c)
            if ctrl_len < _CMSG_FULL or level != socket.SOL_SOCKET or kind != SO_TIMESTAMPNS:
                raise can.CanOperationError("a received frame came without its SO_TIMESTAMPNS stamp")
            sec, nsec = _TIMESPEC.unpack_from(ctrl, c + _CMSG_DATA)
            if nsec >= 1_000_000_000:
                raise can.CanOperationError(
                    f"Timestamp nanoseconds field was out of range: {nsec} not less than 1e9")
            f = i * CANFD_MTU
            pending.append(_message(bytes(frames[f:f + length]), sec + nsec * 1e-9, flags, self.channel))
        return pending.popleft()

    def send(self, msg: can.Message) -> None:
        self.sock.send(build_can_frame(msg), socket.MSG_DONTWAIT)

    def send_many(self, msgs: Sequence[can.Message]) -> tuple[int, Exception | None]:
        """Send from the start of ``msgs``: (frames the kernel took, None) when it took them
        all, else (k, the error of ``msgs[k]``). At most BATCH frames per system call."""
        if not self.batched:
            return send_each(self.send, msgs)
        tx = self._tx
        done = 0
        while done < len(msgs):
            chunk = msgs[done:done + tx.n]
            for i, m in enumerate(chunk):
                frame = build_can_frame(m)
                f = i * CANFD_MTU
                tx.frames[f:f + len(frame)] = frame
                _SIZE.pack_into(tx.iovs, i * _IOV + _OFF_IOVLEN_OF_IOV, len(frame))
            n = _MMSG[1](self.fd, tx.addr, len(chunk), socket.MSG_DONTWAIT)
            if n < 0:
                code = ctypes.get_errno()
                return done, OSError(code, os.strerror(code))
            # fewer than the chunk: the kernel stopped at a frame, and the next call says why
            done += n
        return done, None


def send_each(send: Callable[[can.Message], None], msgs: Sequence[can.Message]) -> tuple[int, Exception | None]:
    """``send_many``'s contract over a one-frame ``send`` (this socket's unbatched, or a
    python-can bus's): (frames sent, None), or (k, the error ``send(msgs[k])`` raised)."""
    for k, m in enumerate(msgs):
        try:
            send(m)
        except (can.CanError, OSError) as exc:
            return k, exc
    return len(msgs), None


def _message(frame: bytes, timestamp: float, msg_flags: int, channel: str | None) -> can.Message:
    """A received frame as python-can's ``capture_message`` makes it."""
    can_id, dlc, flags, data = dissect_can_frame(frame)
    extended = bool(can_id & CAN_EFF_FLAG)
    return can.Message(
        timestamp=timestamp,
        channel=channel,
        arbitration_id=can_id & (0x1FFFFFFF if extended else 0x000007FF),
        is_extended_id=extended,
        is_remote_frame=bool(can_id & CAN_RTR_FLAG),
        is_error_frame=bool(can_id & CAN_ERR_FLAG),
        is_fd=len(frame) == CANFD_MTU,
        # MSG_DONTROUTE: the frame was sent from this host (python-can's rule)
        is_rx=not bool(msg_flags & socket.MSG_DONTROUTE),
        bitrate_switch=bool(flags & CANFD_BRS),
        error_state_indicator=bool(flags & CANFD_ESI),
        dlc=dlc,
        data=data,
    )
