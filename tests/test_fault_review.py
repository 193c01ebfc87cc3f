"""``navd review`` on hostile logs: a malformed message is skipped and counted, by topic and
reason, and the facts are those of the good messages, exactly.

Each log is a drive the test writes with ``NavLog`` whose truth is known (states at 10 Hz, 5 m/s
for 10 s: 50 m; one SLIP_FRONT from 2 s to 4 s), plus bad messages written through the same
writer's message path at t = 3 s. Also: a log's escape sequences never reach the terminal
(``--summary``), and ``--out`` never writes over the log it reads.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from navd.cli import main
from navd.log import NavLog
from navd.log.records import SCHEMA_DIR, to_ns
from navd.log.records import TOPICS
from navd.analysis.review import DIAGNOSTICS_SPECS, SPECS, load, render_html, summarize_drive, summary_text

T0 = 1_780_315_200.0
ESC = "\x1b[2J\x1b]0;owned\x07"


def write_drive(path: Path, bad: list[tuple[str, bytes]] = (), **meta) -> Path:
    """The known drive, and each (topic, raw message bytes) of ``bad`` at T0 + 3 s."""
    log = NavLog(path, config_files={"config.yaml": b"filter: {}\n"}, metadata={"car": "known", **meta},
                 chunk_s=0.5)
    for i in range(101):
        t = T0 + i / 10
        log.state({"t": t, "x": 5.0 * i / 10, "y": 0.0, "lat": 51.75, "lon": -1.25, "heading": 0.0,
                   "course": 0.0, "speed": 5.0, "R": 0.316, "R_rel": 1.0, "C_af": 9e4, "C_ar": 1e5,
                   "alpha_f": 0.01, "alpha_r": 0.0, "std_x": 1.0, "std_y": 1.0, "std_speed": 0.1,
                   "wheel_locked": False})
        if i == 20:
            log.alert(t, "SLIP_FRONT", True, 2, "alpha_f 5.0 deg")
        if i == 40:
            log.alert(t, "SLIP_FRONT", False, 0)
        if i == 30:
            for topic, data in bad:
                log._add(topic, to_ns(T0 + 3.0), data)
    log.close()
    return path


def _j(d) -> bytes:
    return json.dumps(d).encode()


UPDATE = {"t": T0 + 3, "kind": "gnss_pos", "verdict": "accepted", "nis": 1.0, "innovation": [0.5, 0.5],
          "innovation_std": [1.0, 1.0]}
#: (topic, message, the reason review gives)
CASES = [
    ("/nav/alerts", b"{}", "t: missing"),
    ("/nav/alerts", b"[1, 2]", "a list, not an object"),
    ("/nav/alerts", _j({"t": T0 + 3, "name": "SKID", "active": "yes", "level": 3}), "active: a string, not a boolean"),
    ("/nav/alerts", _j({"t": T0 + 3, "name": "", "active": True, "level": 3}), "name: empty"),
    ("/nav/alerts", _j({"t": T0 + 3, "name": "SKID", "active": True, "level": [3]}),
     "level: a list, not a level name or number"),
    ("/nav/alerts", b"{not json", "not JSON"),
    ("/nav/events", _j({"level": 2, "message": "x", "name": "n", "file": "", "line": 0}), "timestamp: missing"),
    ("/nav/events", _j({"timestamp": {"sec": -1, "nsec": 0}, "level": 2, "message": "x"}),
     "timestamp: sec or nsec missing or out of range"),
    ("/nav/state", _j({"t": "abc", "x": "1", "y": "2", "speed": "fast"}), "t: a string, not a time"),
    ("/nav/state", _j({"t": T0 + 3, "x": 1.0, "y": 0.0, "speed": "fast"}), "speed: a string, not a number"),
    ("/nav/state", _j({"t": T0 + 3.05, "x": 15.0, "y": 0.0, "speed": 1e308}), "speed: beyond 1000"),
    ("/nav/state", _j({"t": T0 + 3.05, "x": 1e308, "y": 1e308, "heading": 1e308}), "x: beyond 1e+08"),
    ("/nav/state", b'{"t": 1780315203.05, "x": 15.0, "speed": Infinity}', "speed: not finite"),
    ("/nav/state", b'{"t": NaN, "x": 15.0}', "t: not a time in 0..1e+10 s"),
    ("/nav/state", _j({"t": T0 + 3.05, "x": 15.0, "speed": True}), "speed: a boolean, not a number"),
    ("/nav/diagnostics", _j({**UPDATE, "innovation": "abc"}), "innovation: a string, not a list"),
    ("/nav/diagnostics", _j({**UPDATE, "innovation": [], "innovation_std": []}), "innovation: empty"),
    ("/nav/diagnostics", _j({**UPDATE, "innovation": ["abc", 1.0]}), "innovation: a component is a string, not a number"),
    ("/nav/diagnostics", _j({**UPDATE, "nis": "big"}), "nis: a string, not a number"),
    ("/nav/diagnostics", _j({"t": T0 + 3, "kind": "gnss_rejected", "reason": 7}), "reason: an integer, not a string"),
    ("/nav/diagnostics", _j({"kind": "gnss_pos"}), "t: missing"),
    ("/nav/status", b"[]", "a list, not an object"),
    ("/nav/status", _j({"t": T0 + 3, "inputs": {"steering": "yes"}}), "inputs: not an object of booleans"),
    ("/nav/status", _j({"t": T0 + 3, "rejected_by_message": {"STEERING": {"ok": "many"}}}),
     "rejected_by_message: not an object of {verdict: count} objects"),
    ("/nav/status", _j({"t": T0 + 3, "resets": "none"}), "resets: a string, not a number"),
    ("/gnss/input", _j({"t": T0 + 3, "lat": "x", "lon": None, "mode": "3", "source": "nmea"}),
     "lat: a string, not a number"),
    ("/gnss/input", _j({"t": T0 + 3, "lat": 91.0, "lon": 0.0, "mode": 3, "source": "nmea"}), "lat: beyond 90"),
    ("/can/rx", b'{"n":99999999999999999999,"t":[]}', "n: beyond 1000000 frames"),
]


def assert_facts_of_the_known_drive(f):
    assert f.duration_s == pytest.approx(10.0, abs=1e-6)
    assert f.distance_m == pytest.approx(50.0, rel=1e-9)
    assert (f.speed_min, f.speed_mean, f.speed_max) == (5.0, 5.0, 5.0)
    assert [(a.name, a.t_on, a.t_off) for a in f.alerts] == [("SLIP_FRONT", pytest.approx(2.0), pytest.approx(4.0))]


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return write_drive(tmp_path_factory.mktemp("clean") / "clean.mcap")


def test_the_known_drive_reads_with_nothing_skipped(clean):
    d = load(clean)
    assert d.skipped == {}
    f = summarize_drive(d)
    assert_facts_of_the_known_drive(f)
    assert f.skipped_total == 0
    text = summary_text(f)
    assert text.endswith("[skipped messages]  topic, messages, why (the review cannot use them)\nnone\n")


@pytest.mark.parametrize("topic, data, why", CASES, ids=[f"{c[0]}:{c[2]}" for c in CASES])
def test_a_malformed_message_is_skipped_and_counted(tmp_path, topic, data, why):
    path = write_drive(tmp_path / "bad.mcap", [(topic, data)])
    d = load(path)
    assert d.skipped == {topic: {why: 1}}
    f = summarize_drive(d)
    assert_facts_of_the_known_drive(f)
    assert f.skipped_total == 1
    lines = summary_text(f).splitlines()
    assert lines[lines.index("[skipped messages]  topic, messages, why (the review cannot use them)") + 1].split(
        None, 2) == [topic, "1", why]
    assert next(ln for ln in lines if ln.startswith("messages skipped")).split()[-1] == "1"


def test_every_malformed_message_at_once_report_and_cli(tmp_path, capsys):
    """All the cases in one log, three times each: the report renders with every plot of the
    known drive (a 1e308 would have broken the scale), says what was skipped, and the CLI exits 0."""
    path = write_drive(tmp_path / "all.mcap", [(t, b) for t, b, _ in CASES] * 3)
    d = load(path)
    want: dict[str, dict[str, int]] = {}
    for topic, _, why in CASES:
        want.setdefault(topic, {})[why] = want.get(topic, {}).get(why, 0) + 3
    assert d.skipped == want
    f = summarize_drive(d)
    assert_facts_of_the_known_drive(f)
    assert f.skipped_total == 3 * len(CASES)
    doc = render_html(d, f)
    # no GNSS in this drive: every plot but GNSS quality and innovations
    assert doc.count("<img ") == 7
    assert f"{3 * len(CASES)} messages of this log were skipped" in doc
    assert "<td>innovation: empty</td>" in doc
    assert main(["review", str(path), "--summary"]) == 0
    out = capsys.readouterr().out
    assert "/nav/state                  3  x: beyond 1e+08" in out


def test_a_message_on_an_undefined_channel_is_skipped(tmp_path):
    """A chunk whose message names a channel that no Channel record defined (crafted with the
    mcap library's own writer, which does not check)."""
    from mcap.writer import Writer

    path = tmp_path / "nochannel.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("navd.State", "jsonschema", (SCHEMA_DIR / "navd.State.json").read_bytes())
        cid = w.register_channel("/nav/state", "json", sid)
        for i, t in enumerate((T0, T0 + 1)):
            w.add_message(cid, to_ns(t), _j({"t": t, "x": float(i), "y": 0.0, "speed": 1.0}), to_ns(t))
        w.add_message(cid + 7, to_ns(T0 + 0.5), b"{}", to_ns(T0 + 0.5))
        w.finish()
    d = load(path)
    assert d.skipped == {"(no channel)": {f"channel id {cid + 7} not defined before its message": 1}}
    assert summarize_drive(d).distance_m == pytest.approx(1.0)


def test_specs_agree_with_the_logged_schemas():
    """Every field the review reads is one of its schema's, and the review takes no JSON type
    the schema does not allow there (the review may be stricter, never looser)."""
    allowed = {"num": {"number", "null"}, "time": {"number"}, "int": {"integer", "null"}, "str": {"string", "null"},
               "name": {"string"}, "bool": {"boolean", "null"}, "level": {"string", "integer"}}
    for topic, spec in SPECS.items():
        schema = json.loads((SCHEMA_DIR / f"{TOPICS[topic]}.json").read_text())
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", {})
        for key, rule in spec.items():
            if key in props:
                types = props[key].get("type")
            elif isinstance(extra, dict) and extra:
                types = extra.get("type")
            else:
                assert schema.get("additionalProperties", True) is not False, (topic, key)
                continue  # navd.Status, navd.Diagnostics: free-form beyond t
            types = {types} if isinstance(types, str) else set(types or [])
            if rule.kind in allowed and types:
                assert allowed[rule.kind] - {"null"} <= types | ({"number"} if "integer" in types else set()) | (
                    {"integer"} if "number" in types else set()), (topic, key, rule.kind, types)
            if key in schema.get("required", []) and key == "t":
                assert rule.required, (topic, key)
    assert set(DIAGNOSTICS_SPECS) == {"gnss_rejected", "update"}


def test_a_logs_escape_sequences_never_reach_the_terminal(tmp_path, capsys):
    path = tmp_path / "ansi.mcap"
    log = NavLog(path, config_files={f"config{ESC}.yaml": b"filter: {}\n"},
                 metadata={"car": f"car{ESC}", "version": f"v{ESC}", "config_sha256": f"h{ESC}"})
    log.state({"t": T0, "x": 0.0, "y": 0.0, "speed": 1.0})
    log.alert(T0 + 1, f"SKID{ESC}", True, f"lvl{ESC}", f"text{ESC}<script>alert(1)</script>")
    log.diagnostics(T0 + 1, {"kind": f"k{ESC}", "verdict": "accepted", "innovation": [1.0], "innovation_std": [1.0]})
    log.status(T0 + 1, {"inputs": {f"in{ESC}": True}, "rejected_by_message": {f"M{ESC}": {f"ok{ESC}": 3}}})
    log.state({"t": T0 + 2, "x": 0.0, "y": 0.0, "speed": 1.0})
    log.close()
    assert main(["review", str(path), "--summary"]) == 0
    out = capsys.readouterr().out
    assert not any(ord(c) < 0x20 and c != "\n" or 0x7f <= ord(c) <= 0x9f for c in out)
    lines = out.splitlines()
    esc = "\\x1b[2J\\x1b]0;owned\\x07"
    assert next(ln for ln in lines if ln.startswith("car ")).split()[-1] == f"car{esc}"
    assert next(ln for ln in lines if ln.startswith("navd version")).split()[-1] == f"v{esc}"
    assert next(ln for ln in lines if ln.startswith("config sha256")).split()[-1] == f"h{esc}"
    assert next(ln for ln in lines if ln.startswith("SKID")).split()[0] == f"SKID{esc}"
    assert next(ln for ln in lines if ln.startswith("SKID")).split()[-1] == f"lvl{esc}"
    assert any(ln.startswith(f"k{esc}") for ln in lines)
    assert f"M{esc}" in out and f"ok{esc} 3" in out and f"input in{esc}" in out
    # the HTML page keeps escaping the log's strings as markup
    doc = render_html(load(path))
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in doc and "<script" not in doc


@pytest.mark.parametrize("how", ["same path", "symlink", "hard link", "relative path", "default of a .html log"])
def test_review_refuses_to_write_its_report_over_the_log(clean, tmp_path, capsys, how):
    log = tmp_path / ("drive.html" if how.startswith("default") else "drive.mcap")
    log.write_bytes(clean.read_bytes())
    before = log.read_bytes()
    if how == "same path":
        out = str(log)
    elif how == "symlink":
        (tmp_path / "link.mcap").symlink_to(log)
        out = str(tmp_path / "link.mcap")
    elif how == "hard link":
        os.link(log, tmp_path / "hard.mcap")
        out = str(tmp_path / "hard.mcap")
    elif how == "relative path":
        out = os.path.relpath(log)
    else:  # no --out: the log's name with .html, which is the log's own
        out = str(log)
    assert main(["review", str(log)] + ([] if how.startswith("default") else ["--out", out])) == 64  # EX_USAGE
    err = capsys.readouterr().err
    assert err == f"error: {out}: the report would overwrite the log it reads ({log}): give --out another file\n"
    assert log.read_bytes() == before


def test_review_writes_its_report_beside_the_log_as_before(clean, tmp_path):
    out = tmp_path / "r.html"
    assert main(["review", str(clean), "--out", str(out)]) == 0
    assert out.read_text().startswith("<!DOCTYPE html>")
