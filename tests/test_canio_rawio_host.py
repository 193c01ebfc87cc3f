"""``navd.io.can.rawio``'s batched calls on this host's kernel, on an AF_UNIX datagram socket pair:
what vcan0 cannot show (tests/test_canio_rawio.py has the real CAN socket). A send buffer
fills, so ``send_many`` meets EAGAIN part-way through a call; and SO_TIMESTAMPNS works there as
on CAN, so frames sent by ``send_many`` come back through ``recvmmsg`` into the Messages
python-can's ``capture_message`` makes of the same bytes.
"""

from __future__ import annotations

import errno
import socket
import time
from types import SimpleNamespace

import can
import pytest
from can.interfaces.socketcan.constants import SO_TIMESTAMPNS
from can.interfaces.socketcan.socketcan import capture_message

from navd.io.can.rawio import BATCH, RawSocketIO


def frames(n: int) -> list[can.Message]:
    return [can.Message(arbitration_id=(0x1ABC000 | i) if i % 4 == 0 else (i * 29) % 0x800,
                        is_extended_id=i % 4 == 0, is_remote_frame=i % 7 == 3, dlc=i % 9,
                        data=None if i % 7 == 3 else bytes((i + 3 * j) & 0xFF for j in range(i % 9)))
            for i in range(n)]


def fields(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.is_fd,
            m.is_rx, m.dlc, bytes(m.data))


@pytest.fixture
def pair():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    b.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    tx = RawSocketIO(SimpleNamespace(socket=a, channel="pair-a"), 0.2)
    rx = RawSocketIO(SimpleNamespace(socket=b, channel="pair-b"), 0.2)
    yield tx, rx, b
    a.close()
    b.close()


def test_send_many_stops_at_a_full_queue_and_says_why(pair):
    tx, rx, b = pair
    assert tx.batched and rx.batched
    # the smallest send buffer the kernel allows: a few datagrams' worth stay unread at most
    tx.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1)
    sent = frames(3 * BATCH)
    n, exc = tx.send_many(sent)
    # the unread datagrams filled the send buffer: the kernel took the first n, in one call or
    # more, and the call after them gave EAGAIN for sent[n]
    assert 0 < n < len(sent)
    assert isinstance(exc, OSError) and exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK)
    got = [rx.recv() for _ in range(n)]
    assert [fields(m) for m in got] == [fields(m) for m in sent[:n]]
    assert rx.recv() is None  # nothing beyond them was queued
    # the queue drained: the rest goes, and arrives after them in order
    rest, exc2 = tx.send_many(sent[n:])
    assert rest > 0 and (exc2 is None) == (rest == len(sent) - n)
    assert [fields(rx.recv()) for _ in range(rest)] == [fields(m) for m in sent[n:n + rest]]


def test_recvmmsg_gives_capture_messages_message(pair):
    tx, rx, b = pair
    sent = frames(8)
    t0 = time.time()
    for m in sent:  # the reference: python-can's parser over the same bytes
        tx.send(m)
    ref = [capture_message(b) for _ in sent]
    assert tx.send_many(sent) == (len(sent), None)
    first = rx.recv()
    assert len(rx._pending) == len(sent) - 1  # one call took all that was queued
    got = [first] + [rx.recv() for _ in sent[1:]]
    t1 = time.time()
    assert [fields(m) for m in got] == [fields(m) for m in ref] == [fields(m) for m in sent]
    assert all(m.channel == "pair-b" for m in got)
    # the kernel's SO_TIMESTAMPNS stamp of each datagram, in order, within the test's span
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps) and t0 <= stamps[0] and stamps[-1] <= t1
    assert rx.recv() is None


def test_a_frame_without_its_timestamp_is_an_error():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)  # no SO_TIMESTAMPNS on b
    try:
        tx = RawSocketIO(SimpleNamespace(socket=a, channel=None), 0.2)
        rx = RawSocketIO(SimpleNamespace(socket=b, channel=None), 0.2)
        tx.send_many(frames(1))
        with pytest.raises(can.CanOperationError, match="SO_TIMESTAMPNS"):
            rx.recv()
    finally:
        a.close()
        b.close()
