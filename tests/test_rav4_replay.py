"""The real RAV4 drive (comma2k19, ../shared/data/comma2k19-rav4) through navd replay, against
comma's reference pose: looser versions of the goals (mean 0.6 m, outage max 3 m), measured
by ``benchmarks/eval_rav4.py``. Skipped outside CI when the data is missing; in CI it must run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "comma2k19-rav4"


def _eval_module():
    spec = importlib.util.spec_from_file_location("eval_rav4", REPO / "benchmarks" / "eval_rav4.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["eval_rav4"] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def figures():
    if not (DATA / "can.log").exists():
        from conftest import need_or_skip

        need_or_skip(f"{DATA}: the comma2k19 RAV4 data is not there")
    return _eval_module().evaluate(DATA)


@pytest.mark.slow
def test_antenna_estimate_near_the_reference(figures):
    assert figures.mean_m < 0.9  # goal 0.6 m
    assert figures.p95_m < 1.5  # goal 1.2 m
    # and better than the raw fixes at their time of validity
    assert figures.mean_m < figures.raw_mean_m


@pytest.mark.slow
def test_dead_reckoning_through_a_10_s_outage(figures):
    assert figures.outage[1] - figures.outage[0] == pytest.approx(10.0)
    assert figures.outage_max_m < 5.0  # goal 3 m
    assert figures.reconverge_s < 3.0  # goal 2 s


def test_replay_of_the_rav4_log_keeps_every_frame(tmp_path):
    if not (DATA / "can.log").exists():
        from conftest import need_or_skip

        need_or_skip(f"{DATA}: the comma2k19 RAV4 data is not there")
    from navd.log import summarize
    from navd.replay.run import replay_files

    out = tmp_path / "rav4.mcap"
    res = replay_files(REPO / "config" / "examples" / "toyota-rav4.yaml", DATA / "can.log",
                       DATA / "gnss_ublox.nmea", out)
    assert res.frames == 135_468 and res.fixes == 579
    s = summarize(out)
    assert s.complete and s.can_frames["/can/rx"] == 135_468
    assert s.counts["/nav/state"] == res.states == pytest.approx(60 * 50, rel=0.01)
    assert s.counts["/gnss/input"] == 579
