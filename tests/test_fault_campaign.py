"""The fault campaign (``benchmarks/fault_campaign.py``, issue 24): its classifier sees each
outcome, its clean inputs are what navd reads, and a small slice of it ends with no traceback,
hang or over-memory.

The slice is the campaign's first cases of each kind at seed 0 (scale 0.01: 10 CAN drives of
1,000 frames, 10 NMEA streams of 10 hostile sentences, 5 configs, 2 logs), run once by worker
subprocesses under the campaign's wall-time and memory limits; each case is a test of its own.
A case that fails on today's code is marked ``xfail(strict=True)`` naming the failure: when it is
fixed the test turns red, and the mark must go.
"""

from __future__ import annotations

import importlib.util
import math
import random
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("fault_campaign", REPO / "benchmarks" / "fault_campaign.py")
F = importlib.util.module_from_spec(_spec)
sys.modules["fault_campaign"] = F
_spec.loader.exec_module(F)

SEED = 0
SLICE = F.plan_for(0.01, ["can", "nmea", "config", "mcap"])


# ---------------------------------------------------------------------------------------------
# the classifier
# ---------------------------------------------------------------------------------------------


def test_the_classifier_sees_a_traceback_a_hang_and_an_over_memory():
    """The probe kind's cases do, one each: a clean result, a NavdError, an uncaught KeyError, a
    busy loop, an allocation past the address-space limit, four CLI subprocesses (an exit
    without an ``error:`` line, a traceback, ``error:`` with 78, a sleep forever) and a worker
    killed by SIGSEGV."""
    assert F.PROBES == ("result", "clear-error", "traceback", "hang", "over-memory", "exit-no-error",
                        "cli-traceback", "cli-clear", "crash", "cli-hang")
    c = F.Campaign(SEED, 2, None, None, progress=False, timeouts={"probe": 2.0})
    c.run({"probe": 10})
    got = {i: outcome for _, i, outcome, _, _ in c.failures}
    assert got == {2: "traceback", 3: "hang", 4: "over-memory", 5: "traceback", 6: "traceback",
                   8: "traceback", 9: "hang"}
    assert c.counts["probe"] == {"result": 1, "clear-error": 2, "traceback": 4, "hang": 2, "over-memory": 1}
    assert c.n_failures == 7
    detail = {i: d for _, i, _, d, _ in c.failures}
    assert detail[2].startswith("KeyError: 'no such key'")
    assert "without an error: line" in detail[5]
    assert "ValueError: probe" in detail[6]
    assert detail[3] == "over 2 s of CPU"  # busy
    assert "exit -11" in detail[8]
    assert detail[9].endswith("of wall time (a subprocess)")  # asleep


def test_the_campaign_exits_1_and_says_the_failures_when_there_are_any():
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "fault_campaign.py"), "--kinds", "probe"],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert p.returncode == 1, p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    assert lines[-1] == "fault_campaign_failures: 7"
    row = next(ln.split() for ln in lines if ln.startswith("probe "))
    assert row[1:] == ["10", "10", "1", "2", "4", "2", "1"]  # cases, inputs, then OUTCOMES
    assert "--case probe:3" in p.stderr  # each failure with its reproducer


def test_the_verdict_of_an_exit_status():
    assert F._verdict("x", 0, "")[0] == "result"
    assert F._verdict("x", 78, "error: f.yaml: car: required key missing\n")[0] == "clear-error"
    assert F._verdict("x", 78, "")[0] == "traceback"  # no error: line
    assert F._verdict("x", 1, "error: something\n")[0] == "traceback"  # not a sysexits status
    tb = 'Traceback (most recent call last):\n  File "/a/navd/review.py", line 174, in load\n    x\nValueError: x\n'
    assert F._verdict("x", 1, tb) == ("traceback", "x: ValueError: x [navd/review.py:174 in load]")
    tb = ('Traceback (most recent call last):\n  File "/a/navd/config.py", line 9, in f\n    x\n'
          'yaml.reader.ReaderError: bad byte\n  in "<byte string>", position 4\n')
    assert F._verdict("x", 1, tb) == ("traceback", "x: ReaderError: bad byte [navd/config.py:9 in f]")
    assert F._verdict("x", 1, "Traceback (most recent call last):\nMemoryError\n")[0] == "over-memory"
    assert F._verdict("x", -9, "")[0] == "over-memory"


# ---------------------------------------------------------------------------------------------
# the clean inputs: what navd reads, with the values they were made from
# ---------------------------------------------------------------------------------------------


def test_the_clean_drive_decodes_to_its_own_values_with_cantools_and_navd():
    from navd.io.can.decoder import CarDecoder
    from navd.config import load_config, load_dbc

    cfg = load_config(F.CONFIG)
    db = load_dbc(cfg.car.dbc)
    dec = CarDecoder(cfg.car)
    # a steer angle and a wheel speed of known value, and the drive's own frames
    d = db.decode_message(F.STEER_ID, bytes(F.steer_frame(3, deg=-123.4)))
    assert d["STEER_ANGLE"] == pytest.approx(-123.4) and d["COUNTER"] == 3
    w = db.decode_message(F.WHEELS_ID, bytes(F.wheels_frame(9, [10.0, 20.0, 30.5, 255.0])))
    assert [w[f"WHEEL_SPEED_{k}"] for k in ("FL", "FR", "RL", "RR")] == [10.0, 20.0, 30.5, 255.0]
    assert w["COUNTER"] == 9
    drive = F.clean_drive(random.Random(1), 5.0, 10.0)
    assert len(drive.frames) == 1000 and len(drive.fixes) == 50
    out = [dec.feed_data(t, cid, False, bytes(data)) for t, cid, data in drive.frames]
    assert dec.counts == {"STEERING": {"ok": 500, "length": 0, "checksum": 0, "counter": 0, "range": 0, "fault": 0},
                          "WHEEL_SPEEDS": {"ok": 500, "length": 0, "checksum": 0, "counter": 0, "range": 0,
                                           "fault": 0}}
    speed = drive.fixes[0][3]
    wheels = [o for o in out if hasattr(o, "fl")]
    assert max(abs(o.fl - speed) for o in wheels) < 0.5 / 32 / 3.6 + 1e-9  # 1/32 km/h steps
    steers = [o.delta for o in out if hasattr(o, "delta")]
    assert max(abs(s) for s in steers) < math.radians(3.0) + 1e-3


def test_a_hostile_frame_is_what_it_says():
    rng = random.Random(5)
    seen = set()
    from navd.io.can.decoder import CarDecoder
    from navd.config import load_config

    dec = CarDecoder(load_config(F.CONFIG).car)
    for k in range(400):
        clean = F.steer_frame(k, 1.8)
        t, cid, ext, remote, error, data = F._mutate_frame(rng, F.T0 + 0.01 * k, F.STEER_ID, clean, k)
        if not (ext or remote or error):
            dec.feed_data(t, cid, ext, data)
        seen.add(len(data))
    counts = dec.counts["STEERING"]
    # every reason the decoder has for STEERING comes up (its angle's 16 bits span the DBC's
    # whole range: no raw value is out of it), and a share of the hostile frames are valid
    assert all(counts[r] > 0 for r in ("ok", "length", "checksum", "counter", "fault")), counts
    assert counts["ok"] > 100
    assert {0, 8, 16} <= seen


def test_the_clean_nmea_stream_gives_its_fixes():
    from navd.gnss.nmea import NmeaParser

    p = NmeaParser()
    lines = F.clean_epoch(F.T0 + 7.25, 48.5, -11.25, 10.0, 45.0)
    assert [s[3:6] for s in lines] == ["GGA", "RMC", "GST", "HDT", "VTG"]
    fixes = p.feed_lines([s + "\r\n" for s in lines])
    assert len(fixes) == 1 and p.dropped == 0
    f = fixes[0]
    assert f.t == pytest.approx(F.T0 + 7.25)
    assert f.lat == pytest.approx(48.5, abs=1e-6) and f.lon == pytest.approx(-11.25, abs=1e-6)
    assert f.speed == pytest.approx(10.0, abs=0.01) and f.std_east == pytest.approx(0.6)
    case = F.gen_nmea(SEED, 0)
    assert len(case["lines"]) == 5 * F.NMEA_EPOCHS and case["what"].count(";") == F.NMEA_PER_CASE - 1


def test_a_config_case_is_the_shipped_config_with_one_thing_changed():
    import yaml

    base = F.base_config_tree()
    assert yaml.safe_load(yaml.safe_dump(base)) == base
    from navd.config.loader import _load_raw

    cfg = _load_raw(base, None, F.REPO)
    assert cfg.car.steering.ratio == 15.3 and cfg.filter.max_step_s == 0.05
    cases = [F.gen_config(SEED, i)["yaml"] for i in range(60)]
    assert yaml.safe_dump(base, sort_keys=False).encode() not in cases
    assert len(set(cases)) >= 50  # a few repeat (the empty file, the duplicate key)


# ---------------------------------------------------------------------------------------------
# the slice
# ---------------------------------------------------------------------------------------------

#: the slice's cases that fail on today's code, with their failure (kind, index): reason
KNOWN = {
}


@pytest.fixture(scope="module")
def slice_results(tmp_path_factory):
    base = F.make_base_log(tmp_path_factory.mktemp("fault-base"))
    c = F.Campaign(SEED, 2, base, None, progress=False)
    c.run(SLICE)
    return {(k, i): (o, d) for k, i, o, d, _ in c.failures}, c


def _params():
    out = []
    for kind, n in SLICE.items():
        for i in range(n):
            reason = KNOWN.get((kind, i))
            marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
            out.append(pytest.param(kind, i, marks=marks, id=f"{kind}-{i}"))
    return out


@pytest.mark.parametrize("kind,index", _params())
def test_a_slice_case_ends_with_a_result_or_a_clear_error(slice_results, kind, index):
    failures, _ = slice_results
    assert (kind, index) not in failures, failures.get((kind, index))


def test_the_slice_ran_every_case(slice_results):
    _, c = slice_results
    for kind, n in SLICE.items():
        assert sum(c.counts[kind].values()) == n
    assert SLICE == {"can": 10, "nmea": 10, "config": 5, "mcap": 2}
