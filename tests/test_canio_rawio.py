"""``navd.io.can.rawio.RawSocketIO`` on a real vcan0 inside User-Mode Linux, against python-can.

One boot: three receivers on vcan0 (python-can's ``bus.recv``, RawSocketIO batched, RawSocketIO
unbatched) take the same frames from a fourth socket, and must give the same ``can.Message``s,
field for field. Then RawSocketIO's ``send_many`` sends more frames than one call takes, a
receive times out on the socket's own SO_RCVTIMEO, and the interface goes down under both.
"""

from __future__ import annotations

import errno
import json

import pytest

pytestmark = [pytest.mark.uml, pytest.mark.slow]

# Runs inside UML with the test's Python; argv[1] is the results folder.
IN_UML = r'''
import json, subprocess, sys, time
from pathlib import Path
import can
from navd.io.can.rawio import BATCH, RawSocketIO

out = Path(sys.argv[1])
res = {}

def bus():
    return can.Bus(interface="socketcan", channel="vcan0")

def fields(m):
    return [m.timestamp, m.channel, m.arbitration_id, m.is_extended_id, m.is_remote_frame,
            m.is_error_frame, m.is_fd, m.is_rx, m.bitrate_switch, m.error_state_indicator, m.dlc,
            bytes(m.data).hex()]

ref, a, b, tx = bus(), bus(), bus(), bus()
batched, single = RawSocketIO(a, 0.5), RawSocketIO(b, 0.5, batch=False)
res["batched_in_use"], res["single_in_use"] = batched.batched, single.batched

# 1. the same 60 frames for everyone: 11- and 29-bit ids, 0..8 bytes, remote frames
sent = []
for i in range(60):
    ext = i % 4 == 0
    rtr = i % 7 == 3
    n = i % 9
    m = can.Message(arbitration_id=(0x1ABC000 | i) if ext else (i * 29) % 0x800, is_extended_id=ext,
                    is_remote_frame=rtr, dlc=n, data=None if rtr else bytes((i + 3 * j) & 0xFF for j in range(n)))
    tx.send(m)
    sent.append(m)
res["ref"] = [fields(ref.recv(2.0)) for _ in sent]
first = batched.recv()
res["pending_after_first"] = len(batched._pending)  # one system call took a batch
res["batched"] = [fields(first)] + [fields(batched.recv()) for _ in sent[1:]]
res["single"] = [fields(single.recv()) for _ in sent]

# 2. send_many: more frames than one call takes; python-can's bus receives them in order
many = [can.Message(arbitration_id=0x500 + k, data=bytes([k] * (k % 9)), is_extended_id=False)
        for k in range(2 * BATCH + 5)]
res["send_many"] = list(batched.send_many(many))
res["send_many"][1] = None if res["send_many"][1] is None else res["send_many"][1].errno
got = [ref.recv(2.0) for _ in many]
res["sent_back"] = [[m.arbitration_id, bytes(m.data).hex()] if m else None for m in got]
res["sent_expected"] = [[m.arbitration_id, bytes(m.data).hex()] for m in many]
res["own_not_echoed"] = batched.recv() is None  # navd does not receive its own frames

# 3. nothing on the bus: a receive returns None after the socket's 0.5 s
t0 = time.monotonic()
res["idle"] = [batched.recv() is None, time.monotonic() - t0]

# 4. the interface goes down: the receive raises ENETDOWN, as python-can's, and a send fails
subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
def errno_of(f):
    try:
        f()
    except can.CanOperationError as exc:
        return exc.error_code
    except OSError as exc:
        return exc.errno
    return None
res["down_ref_recv"] = errno_of(lambda: ref.recv(0.5))
res["down_batched_recv"] = errno_of(batched.recv)
res["down_single_recv"] = errno_of(single.recv)
n, exc = batched.send_many(many[:3])
res["down_send_many"] = [n, None if exc is None else exc.errno]
for x in (ref, a, b, tx):
    x.shutdown()
(out / "results.json").write_text(json.dumps(res))
'''


@pytest.fixture(scope="module")
def results(tmp_path_factory, uml):
    outdir = tmp_path_factory.mktemp("uml_rawio")
    (outdir / "in_uml.py").write_text(IN_UML)
    uml('python3 in_uml.py "$PWD"', outdir=outdir, timeout=240, mem="512M").check()
    return json.loads((outdir / "results.json").read_text())


def test_batched_receive_gives_python_cans_messages(results):
    assert results["batched_in_use"] is True and results["single_in_use"] is False
    ref = results["ref"]
    assert len(ref) == 60 and all(r is not None for r in ref)
    # timestamps included: the three sockets got the same kernel stamp for each frame
    assert results["batched"] == ref
    assert results["single"] == ref
    # the frames were as sent: remote frames, both id widths, every length
    assert sum(r[4] for r in ref) == sum(1 for i in range(60) if i % 7 == 3)
    assert sum(r[3] for r in ref) == 15
    assert {r[10] for r in ref} == set(range(9))
    assert all(r[7] is False for r in ref)  # sent from this host: not "rx" (MSG_DONTROUTE)


def test_one_receive_call_takes_a_batch(results):
    from navd.io.can.rawio import BATCH

    # all 60 frames were queued before the first receive: one call took BATCH of them
    assert results["pending_after_first"] == BATCH - 1


def test_send_many_sends_every_frame_in_order(results):
    assert results["send_many"] == [len(results["sent_expected"]), None]
    assert results["sent_back"] == results["sent_expected"]
    assert results["own_not_echoed"] is True


def test_receive_times_out_on_the_socket(results):
    none, waited = results["idle"]
    assert none is True
    assert 0.45 <= waited < 2.0, waited


def test_interface_down_is_an_error_for_both(results):
    assert results["down_ref_recv"] == errno.ENETDOWN
    assert results["down_batched_recv"] == errno.ENETDOWN
    assert results["down_single_recv"] == errno.ENETDOWN
    assert results["down_send_many"] == [0, errno.ENETDOWN]
