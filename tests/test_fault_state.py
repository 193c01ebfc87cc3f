"""Issue 24, section 4: whatever is in the state directory, navd starts, warns and starts fresh.

Each case puts one hostile thing at ``learned.json`` or ``gnss_origin.json`` (bytes that are not
UTF-8, ``[`` x 100000, a symlink to /dev/zero, a FIFO, a directory, 50 MB, JSON too deep for the
parser, an integer beyond the floats) and asserts the loader returns "nothing" with a warning
naming the file and the reason. Before the fix these raised UnicodeDecodeError, RecursionError,
MemoryError, or blocked for ever in open() (the FIFO)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from navd.config import load_config
from navd.estimator.geo import LocalFrame
from navd.app.origin import ORIGIN_FILE, load_origin, save_origin
from navd.app.persist import LEARNED_FILE, MAX_STATE_BYTES, load_learned, read_state_json, save_learned

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "examples" / "reference-car.yaml"
GOOD = {"R": 0.3131, "C_af": 81234.5, "C_ar": 95432.25}


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


@pytest.fixture(autouse=True)
def no_hang():
    """A read that blocks (the FIFO before the fix) fails the test instead of hanging it."""
    def on_alarm(signum, frame):
        raise TimeoutError("a state file read blocked for 10 s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def _bytes(body: bytes):
    return lambda p: p.write_bytes(body)


#: what is put at the path, and a word the warning must contain
HOSTILE = {
    "non-utf8": (_bytes(b'{"format": 1, "car": "\xff\xfe"}'), "not UTF-8"),
    "brackets-100000": (_bytes(b"[" * 100_000), "more than"),
    "too-deep": (_bytes(b"[" * 60_000), "nested too deep"),  # under the size limit: the parser's recursion
    "devzero": (lambda p: os.symlink("/dev/zero", p), "character device"),
    "fifo": (lambda p: os.mkfifo(p), "FIFO"),
    "directory": (lambda p: p.mkdir(), "directory"),
    "50MB": (_bytes(b" " * 50_000_000 + b"{}"), "more than"),
    "huge-int": (_bytes(b'{"lat0": ' + b"9" * 5000 + b', "lon0": 1}'), "not valid JSON"),
    "dangling-symlink": (lambda p: os.symlink(p.parent / "nowhere", p), None),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_learned_file_is_a_warning_and_the_defaults(tmp_path, cfg, caplog, case):
    make, word = HOSTILE[case]
    make(tmp_path / LEARNED_FILE)
    with caplog.at_level(logging.WARNING):
        assert load_learned(tmp_path, cfg) is None
    if word is not None:  # a dangling symlink is no file: nothing to say
        assert word in caplog.text and LEARNED_FILE in caplog.text and "fresh" in caplog.text
        assert len(caplog.text) < 1000  # the reason is said, not the content


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_origin_file_is_a_warning_and_no_origin(tmp_path, caplog, case):
    make, word = HOSTILE[case]
    make(tmp_path / ORIGIN_FILE)
    with caplog.at_level(logging.WARNING):
        assert load_origin(tmp_path) is None
    if word is not None:
        assert word in caplog.text and ORIGIN_FILE in caplog.text and "fresh" in caplog.text
        assert len(caplog.text) < 1000


@pytest.mark.parametrize("body", [b"[1, 2]", b'"text"', b"null", b'{"lat0": true, "lon0": 1}', b'{"lat0": 1e999, "lon0": 1}',
                                  b'{"lat0": 95, "lon0": 1}', b'{"lat0": "48", "lon0": 11}', b'{"lon0": 11}'],
                         ids=["list", "string", "null", "bool", "inf", "lat-95", "lat-string", "no-lat"])
def test_origin_of_the_wrong_shape_is_a_warning(tmp_path, caplog, body):
    (tmp_path / ORIGIN_FILE).write_bytes(body)
    with caplog.at_level(logging.WARNING):
        assert load_origin(tmp_path) is None
    assert ORIGIN_FILE in caplog.text and "fresh" in caplog.text


def test_learned_values_beyond_the_floats_and_long_strings_are_named_briefly(tmp_path, cfg, caplog):
    body = {"format": 1, "car": cfg.car.name, "params": dict(GOOD, C_af=10 ** 400)}
    (tmp_path / LEARNED_FILE).write_text(json.dumps(body))
    with caplog.at_level(logging.WARNING):
        assert load_learned(tmp_path, cfg) is None
    assert "params.C_af: not finite" in caplog.text
    caplog.clear()
    (tmp_path / LEARNED_FILE).write_text(json.dumps({"format": 1, "car": "\x1b[31m" + "x" * 20000, "params": GOOD}))
    with caplog.at_level(logging.WARNING):
        assert load_learned(tmp_path, cfg) is None
    assert "saved for car" in caplog.text and "\x1b" not in caplog.text and len(caplog.text) < 1000


def test_limit_is_inclusive_and_good_files_still_load(tmp_path, cfg):
    save_learned(tmp_path, cfg, GOOD)
    assert load_learned(tmp_path, cfg) == GOOD
    save_origin(tmp_path, LocalFrame(48.1, 11.2, 520.0))
    f = load_origin(tmp_path)
    assert (f.lat0, f.lon0, f.alt0) == (48.1, 11.2, 520.0)
    p = tmp_path / "x.json"
    p.write_bytes(b"[" + b" " * (MAX_STATE_BYTES - 2) + b"]")
    assert read_state_json(p, "test") == []
    p.write_bytes(b"[" + b" " * (MAX_STATE_BYTES - 1) + b"]")
    assert read_state_json(p, "test") is None


@pytest.mark.parametrize("kind", ["fifo", "symlink", "file"])
def test_save_is_not_blocked_or_redirected_by_what_is_at_the_temporary_name(tmp_path, cfg, kind):
    """A FIFO at ``learned.json.tmp`` blocked the save (open for writing waits for a reader);
    a symlink there sent the write to its target."""
    tmp = tmp_path / (LEARNED_FILE + ".tmp")
    target = tmp_path / "elsewhere"
    target.write_text("keep me")
    {"fifo": lambda: os.mkfifo(tmp), "symlink": lambda: os.symlink(target, tmp),
     "file": lambda: tmp.write_text("half a file")}[kind]()
    save_learned(tmp_path, cfg, GOOD)
    assert load_learned(tmp_path, cfg) == GOOD
    assert target.read_text() == "keep me"
    assert not tmp.exists() and not tmp.is_symlink()
    (tmp_path / (ORIGIN_FILE + ".tmp")).symlink_to(target)
    save_origin(tmp_path, LocalFrame(1.0, 2.0))
    assert target.read_text() == "keep me" and load_origin(tmp_path).lat0 == 1.0


def test_navd_run_starts_on_a_hostile_state_directory(tmp_path):
    """The real command: learned.json a FIFO, gnss_origin.json a symlink to /dev/zero. navd
    starts, says both, runs its second and stops with 0 (before: it blocked in open())."""
    state = tmp_path / "state"
    state.mkdir()
    os.mkfifo(state / LEARNED_FILE)
    os.symlink("/dev/zero", state / ORIGIN_FILE)
    cmd = [sys.executable, "-m", "navd", "run", "--config", str(CONFIG), "--interface", "virtual",
           "--channel", "navd-fault-state", "--no-log", "--state-dir", str(state), "--max-seconds", "1", "--quiet"]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert f"{LEARNED_FILE}: learned parameters ignored (not a regular file but a FIFO)" in r.stderr
    assert f"{ORIGIN_FILE}: GNSS origin ignored (not a regular file but a character device)" in r.stderr
