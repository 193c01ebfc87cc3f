"""The compiled encoder (shift-and-mask packing, table CRC) against cantools' own encoding:
the same bytes, the same clipping record, for any value, in range or not, NaN included."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navd.estimator.backends import compiled
from navd.config import OutputConfig
from navd.io.can import canpack, encoder
from navd.io.can.encoder import ALERTS, STATE_SIGNALS, NavdEncoder, frame_crc

OUT = OutputConfig()
#: the compiled pack_frames of numba's JIT and of navd build-kernels (None where not there)
PACK_FRAMES = {"numba": compiled.jit(canpack.pack_frames), "aot": compiled.aot("pack_frames"), "numpy": None}


def _pair() -> tuple[NavdEncoder, NavdEncoder]:
    """The generated packers (fast) and cantools (ref)."""
    fast, ref = NavdEncoder(OUT, pack_frames=None), NavdEncoder(OUT, pack_frames=None)
    for o in ref._out.values():
        o.sigs = None  # the reference: every frame through cantools' Message.encode
    assert all(o.sigs is not None for o in fast._out.values())
    return fast, ref


def _value(lo: float, hi: float):
    span = hi - lo
    return st.one_of(st.floats(lo, hi), st.floats(lo - span, hi + span), st.just(math.nan),
                     st.sampled_from([lo, hi, 0.0, lo - 1e-9, hi + 1e-9]))


ENC = NavdEncoder(OUT)
STATE_KEYS = {}
for _msg, _sigs in STATE_SIGNALS.items():
    for _sig, _key in _sigs.items():
        STATE_KEYS[_key] = _value(*ENC._out[_msg].ranges[_sig])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.fixed_dictionaries(STATE_KEYS), min_size=1, max_size=20))
def test_state_frames_are_cantools_bytes(states):
    fast, ref = _pair()
    for i, est in enumerate(states):
        est = dict(est, t=1000.0 + i * 0.02)
        a, b = fast.encode_state(est), ref.encode_state(est)
        assert [bytes(m.data) for m in a] == [bytes(m.data) for m in b]
        assert [(m.arbitration_id, m.timestamp, m.dlc, m.is_extended_id) for m in a] == \
               [(m.arbitration_id, m.timestamp, m.dlc, m.is_extended_id) for m in b]
        for m in a:
            assert m.data[7] == frame_crc(m.arbitration_id, m.data)
    assert fast.clipped == ref.clipped and fast.clipped_total == ref.clipped_total


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(ALERTS), st.tuples(st.booleans(), st.integers(0, 3))),
       st.fixed_dictionaries({"health": st.integers(0, 2), "gnss_state": st.integers(0, 3),
                              "inputs_valid": st.integers(0, 15), "rejected_frames": st.integers(0, 10**6),
                              "gate_rejections": st.integers(0, 10**6), "resets": st.integers(0, 300),
                              "uptime": st.floats(0, 1e6)}))
def test_alerts_and_status_are_cantools_bytes(alerts, status):
    fast, ref = _pair()
    for _ in range(3):  # the counter advances the same way
        assert bytes(fast.encode_alerts(alerts, 5.0)[0].data) == bytes(ref.encode_alerts(alerts, 5.0)[0].data)
        assert bytes(fast.encode_status(status, 5.0)[0].data) == bytes(ref.encode_status(status, 5.0)[0].data)


def test_missing_keys_go_as_nan_and_are_clipped():
    fast, ref = _pair()
    a, b = fast.encode_state({"t": 1.0}), ref.encode_state({"t": 1.0})
    assert [bytes(m.data) for m in a] == [bytes(m.data) for m in b]
    assert len(fast.clipped) == sum(len(s) for s in STATE_SIGNALS.values())


@pytest.mark.parametrize("backend", ["numba", "aot"])
@settings(max_examples=200, deadline=None)
@given(states=st.lists(st.fixed_dictionaries(STATE_KEYS), min_size=1, max_size=20))
def test_compiled_state_frames_are_the_packers_bytes(backend, states):
    """``navd.io.can.canpack.pack_frames`` on a compiled backend (what a Pipeline on numba or aot
    encodes the state with) against the generated packers: the same seven frames, counters
    and clipping record, step after step (the counters roll over at 16)."""
    compiled = NavdEncoder(OUT, pack_frames=PACK_FRAMES[backend])
    packers = NavdEncoder(OUT, pack_frames=None)
    # the built module holds pack_frames when navd build-kernels built it (aot.build alone is
    # the estimator's kernels)
    assert compiled._batch is not None and packers._batch is None
    for i, est in enumerate(states * 2):
        est = dict(est, t=1000.0 + i * 0.02)
        a, b = compiled.encode_state(est), packers.encode_state(est)
        assert [bytes(m.data) for m in a] == [bytes(m.data) for m in b]
        assert [(m.arbitration_id, m.timestamp, m.dlc, m.is_extended_id) for m in a] == \
               [(m.arbitration_id, m.timestamp, m.dlc, m.is_extended_id) for m in b]
    assert compiled.clipped == packers.clipped and compiled.clipped_total == packers.clipped_total


def test_numpy_backend_keeps_the_packers(monkeypatch):
    """Under CPython the generated packers are the faster form: no batch on numpy (nothing
    compiled there)."""
    assert NavdEncoder(OUT, pack_frames=None)._batch is None
    monkeypatch.setattr(encoder, "compiled_pack_frames", lambda: None)
    assert NavdEncoder(OUT)._batch is None


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_frames_are_plain_data_frames(backend):
    """The encoder builds its messages with positional arguments (python-can's keywords cost
    more than the packing): each field lands where python-can's keywords would put it."""
    enc = NavdEncoder(OUT, pack_frames=PACK_FRAMES[backend])
    for m in enc.encode_state({"t": 12.5, "x": 1.0}) + enc.encode_alerts({}, 12.5) + \
            enc.encode_status({"health": 1}, 12.5):
        ref = can.Message(timestamp=12.5, arbitration_id=m.arbitration_id, is_extended_id=OUT.extended,
                          dlc=8, data=bytes(m.data))
        assert m.equals(ref, timestamp_delta=0.0) and type(m.data) is bytearray and len(m.data) == 8
        assert (m.is_remote_frame, m.is_error_frame, m.channel, m.is_fd, m.is_rx) == (False, False, None, False, True)
