"""Replay's faults (issue 24, sections 2, 3 and 6): absurd, non-finite and out-of-order times
in candump, NMEA and MCAP inputs dropped or counted per kind and said in the summary; garbled
candump lines skipped with their line number; malformed MCAP messages an ``error:`` naming
the topic and log time (exit 65); log strings escaped; the config's ``gnss.origin`` honoured.

Every input is the simulator's paper drive (its first 10 s), changed here."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from navd import cli
from navd.replay import inputs as replay_inputs
from navd.replay import run as R
from navd.replay import timescreen as T
from navd.errors import InputError
from navd.estimator.geo import LocalFrame
from navd.log import read_log

REPO = Path(__file__).resolve().parents[1]
REF_CAR = REPO / "config" / "examples" / "reference-car.yaml"
CLIP_S = 10.0


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """The first 10 s of the paper drive: candump lines, NMEA lines, the truth, and the clean
    replay (result and MCAP)."""
    from navd.sim import simulate, write

    d = tmp_path_factory.mktemp("fault_replay")
    sim = simulate("paper", seed=0)
    paths = write(sim, d / "full")
    t0 = sim.truth["t"][0]
    can = [ln for ln in Path(paths["can"]).read_text().splitlines(True) if float(ln[1:ln.index(")")]) < t0 + CLIP_S]
    nmea, keep = [], True
    for ln in Path(paths["nmea"]).read_text().splitlines(True):
        if ln.startswith(("$GPGGA", "$GPRMC", "$GPGST")):
            f = ln.split(",")[1]
            keep = int(f[:2]) * 3600 + int(f[2:4]) * 60 + float(f[4:]) < (t0 + CLIP_S) % 86400
        if keep:
            nmea.append(ln)
    (d / "can.log").write_text("".join(can))
    (d / "gnss.nmea").write_text("".join(nmea))
    out = d / "clean.mcap"
    res = R.replay_files(REF_CAR, d / "can.log", d / "gnss.nmea", out)
    return {"dir": d, "can": can, "nmea": nmea, "truth": sim.truth, "res": res, "mcap": out}


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(lines))
    return path


def _shift(line: str, dt: float) -> str:
    t = float(line[1:line.index(")")])
    return f"({t + dt:.6f}{line[line.index(')'):]}"


def _states(path: Path) -> dict[float, dict]:
    return {m["t"]: m for _, _, m in read_log(path, topics=("/nav/state",))}


def _track_gap(clean: dict[float, dict], got: dict[float, dict]) -> float:
    """m: the largest distance of ``got``'s positions from ``clean``'s track (interpolated at
    ``got``'s times, inside its span)."""
    tc = np.array(sorted(clean))
    xc, yc = (np.array([clean[t][k] for t in tc]) for k in ("x", "y"))
    tg = np.array([t for t in sorted(got) if tc[0] <= t <= tc[-1]])
    dx = np.array([got[t]["x"] for t in tg]) - np.interp(tg, tc, xc)
    dy = np.array([got[t]["y"] for t in tg]) - np.interp(tg, tc, yc)
    return float(np.hypot(dx, dy).max())


def _cli(capsys, *argv: str) -> tuple[int, str]:
    rc = cli.main(["replay", *argv, "--no-progress"])
    return rc, capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# section 2: times
# ---------------------------------------------------------------------------------------------


def test_clean_inputs_report_nothing(clip, capsys):
    res = clip["res"]
    assert res.frames == len(clip["can"]) and res.states > 400
    assert all(s.clean for s in res.times.values()) and res.notes() == []
    rc, err = _cli(capsys, "--config", str(REF_CAR), "--can", str(clip["dir"] / "can.log"),
                   "--gnss", str(clip["dir"] / "gnss.nmea"))
    assert rc == 0 and "warning" not in err


@pytest.mark.parametrize("where,dt", [("mid", 1e8), ("mid", 1e6), ("mid", -1e6), ("mid", 30.0),
                                      ("first", 1e8), ("last", 1e8), ("first", -1e8)])
def test_one_candump_line_far_off_is_dropped_and_counted(clip, tmp_path, where, dt):
    """One line with a digit changed: dropped, counted as absurd; every other frame is used and
    the estimate stays on the clean one's track (a +1e8 s line hung the replay, +1e6 s cost
    28 s; a first line +1e8 s would make every later frame late)."""
    lines = list(clip["can"])
    k = {"mid": len(lines) // 2, "first": 0, "last": len(lines) - 1}[where]
    lines[k] = _shift(lines[k], dt)
    out = tmp_path / "o.mcap"
    res = R.replay_files(REF_CAR, _write(tmp_path / "can.log", lines), clip["dir"] / "gnss.nmea", out)
    sc = res.times["can"]
    assert (sc.absurd, sc.non_finite, sc.jumps, sc.out_of_order) == (1, 0, 0, 0)
    assert sc.first_absurd[0] == k and res.frames == len(lines) - 1
    clean, got = _states(clip["mcap"]), _states(out)
    assert abs(len(got) - len(clean)) <= 1
    # the clean track within 0.25 m (0.14 m when the first frame, a steering one, is the one
    # dropped; a few mm elsewhere)
    assert _track_gap(clean, got) < 0.25
    assert any("1 with an absurd time dropped" in n for n in res.notes())


def test_a_block_of_frames_in_the_future_is_dropped_whole(clip, tmp_path):
    """300 consecutive lines (about 1 s) moved +1e8 s: an excursion, all 300 dropped."""
    lines = list(clip["can"])
    lines[1000:1300] = [_shift(ln, 1e8) for ln in lines[1000:1300]]
    res = R.replay_files(REF_CAR, _write(tmp_path / "can.log", lines), clip["dir"] / "gnss.nmea")
    assert res.times["can"].absurd == 300 and res.frames == len(lines) - 300
    # the states of that second are missing (50 Hz while frames come), no more
    assert clip["res"].states - 50 <= res.states < clip["res"].states


def test_a_clock_step_that_stays_is_kept_and_counted_as_a_jump(clip, tmp_path):
    lines = list(clip["can"])
    half = len(lines) // 2
    lines[half:] = [_shift(ln, 3600.0) for ln in lines[half:]]
    res = R.replay_files(REF_CAR, _write(tmp_path / "can.log", lines), None)
    sc = res.times["can"]
    assert (sc.absurd, sc.jumps) == (0, 1) and sc.largest_jump_s == pytest.approx(3600.0, abs=0.01)
    assert res.frames == len(lines)
    assert any("1 time jump over 1 s kept (largest +3600" in n for n in res.notes())


@pytest.mark.parametrize("stamp", ["nan", "inf", "-inf", "1e400"])
def test_a_non_finite_candump_stamp_is_dropped_and_counted(clip, tmp_path, capsys, stamp):
    """``(nan)`` / ``(inf)`` gave a traceback (the log process: cannot convert float NaN)."""
    lines = list(clip["can"])
    k = len(lines) // 3
    lines[k] = f"({stamp})" + lines[k][lines[k].index(")") + 1:]
    path = _write(tmp_path / "can.log", lines)
    rc, err = _cli(capsys, "--config", str(REF_CAR), "--can", str(path), "--gnss", str(clip["dir"] / "gnss.nmea"),
                   "--out", str(tmp_path / "o.mcap"))
    assert rc == 0 and "Traceback" not in err
    assert "warning: can: %d frames: 1 with a NaN or infinite time dropped" % len(lines) in err
    assert f"{len(lines) - 1} frames" in err


def test_a_candump_file_sorted_backwards_is_said(clip, tmp_path, capsys):
    """Reversed: 4x fewer states, silently; now the summary says the file runs backwards."""
    path = _write(tmp_path / "rev.log", clip["can"][::-1])
    res = R.replay_files(REF_CAR, path, clip["dir"] / "gnss.nmea")
    sc = res.times["can"]
    assert sc.reversed and sc.out_of_order > 0.9 * len(clip["can"]) and sc.dropped == 0
    rc, err = _cli(capsys, "--config", str(REF_CAR), "--can", str(path), "--gnss", str(clip["dir"] / "gnss.nmea"))
    assert rc == 0 and "the frames run BACKWARDS in time" in err


def _nmea_checksum(sentence: str) -> str:
    body = sentence[1:sentence.index("*")]
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}\r\n"


def test_one_rmc_dated_a_year_ahead_is_dropped_and_counted(clip, tmp_path):
    """It hung the replay (killed after 60 s)."""
    nmea = list(clip["nmea"])
    rmc = [i for i, s in enumerate(nmea) if s.startswith("$GPRMC")]
    i = rmc[len(rmc) // 2]
    date = nmea[i].split(",")[9]
    nmea[i] = _nmea_checksum(nmea[i].replace(f",{date},", f",{date[:4]}{int(date[4:]) + 1:02d},"))
    res = R.replay_files(REF_CAR, clip["dir"] / "can.log", _write(tmp_path / "g.nmea", nmea))
    sc = res.times["gnss"]
    assert (sc.absurd, sc.non_finite) == (1, 0) and res.fixes == clip["res"].fixes - 1
    assert sc.first_absurd[1] - clip["res"].t_first > 364 * 86400
    assert res.states == pytest.approx(clip["res"].states, abs=1)


def test_can_log_and_nmea_of_different_days_are_refused(clip, tmp_path, capsys):
    lines = [_shift(ln, -86400.0) for ln in clip["can"]]
    path = _write(tmp_path / "can.log", lines)
    with pytest.raises(InputError, match="not of one drive"):
        R.replay_files(REF_CAR, path, clip["dir"] / "gnss.nmea")
    rc, err = _cli(capsys, "--config", str(REF_CAR), "--can", str(path), "--gnss", str(clip["dir"] / "gnss.nmea"))
    assert rc == 65 and err.startswith("error: ") and "86390.2 s apart: not of one drive" in err


def test_screen_verdicts_on_generated_streams():
    base = 1000.0 + np.arange(3000) * 0.004
    assert T.verdicts(base, 1.0) is None
    t = base.copy()
    t[[10, 11]] += [1e8, 5e7]  # two absurd in a row
    t[2000:2200] -= 1e6  # a block in the past
    t[-1] = np.nan
    v = T.verdicts(t, 1.0)
    assert np.flatnonzero(v == T.ABSURD).tolist() == [10, 11, *range(2000, 2200)]
    assert np.flatnonzero(v == T.NON_FINITE).tolist() == [2999]
    # two samples a jump apart: nothing to tell the true one, both kept
    assert not T.verdicts([1.0, 100.0], 1.0).any()
    # a short run after a jump at the end did not stay; a long one did
    t = np.concatenate([base, base[-1] + 50 + np.arange(100) * 0.004])
    assert np.count_nonzero(T.verdicts(t, 1.0) == T.ABSURD) == 100
    t = np.concatenate([base, base[-1] + 50 + np.arange(1000) * 0.004])
    assert not T.verdicts(t, 1.0).any()
    keep, sc = T.screen("can", t)
    assert keep is None and sc.jumps == 1 and sc.largest_jump_s == pytest.approx(50.0)


# ---------------------------------------------------------------------------------------------
# MCAP inputs: absurd times, malformed messages
# ---------------------------------------------------------------------------------------------


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """``src`` copied to ``dst`` with each message's data passed through ``edit(topic, k,
    message dict) -> bytes | None`` (None: unchanged), k counting the topic's messages."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    counts: dict[str, int] = {}
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        r = make_reader(fi)
        summary = r.get_summary()
        w = Writer(fo)
        w.start(profile=r.get_header().profile, library="test")
        schemas = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        chans = {c.id: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
                 for c in summary.channels.values()}
        for a in r.iter_attachments():
            w.add_attachment(a.log_time, a.create_time, edit.name(a.name) if hasattr(edit, "name") else a.name,
                             a.media_type, edit.data(a.name, a.data) if hasattr(edit, "data") else a.data)
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for _, ch, msg in r.iter_messages(log_time_order=False):
            k = counts.get(ch.topic, 0)
            counts[ch.topic] = k + 1
            data = edit(ch.topic, k, json.loads(msg.data)) if callable(edit) else None
            w.add_message(chans[ch.id], msg.log_time, data if data is not None else msg.data, msg.publish_time)
        w.finish()
    return dst


def _on(topic: str, k: int, change):
    def edit(t, i, m):
        return json.dumps(change(m)).encode() if (t, i) == (topic, k) else None
    return edit


def _log_time_of(path: Path, topic: str, k: int) -> int:
    return [lt for t, lt, _ in read_log(path, topics=(topic,))][k]


@pytest.mark.parametrize("what", ["batch", "fix", "fix_validity_only", "batch_1e308", "batch_null_t"])
def test_mcap_input_far_off_is_dropped_and_counted(clip, tmp_path, what):
    """A /can/rx batch +1e8 s or a fix a year ahead (its validity, or validity and arrival)
    hung the replay; a batch at 1e308 s ended in exit 74 from the log writer."""
    year = 365 * 86400.0

    def fut_fix(m, arrival=True):
        m = dict(m, t=m["t"] + year)
        if arrival:
            m["extra"] = dict(m["extra"], t_arrival=m["extra"]["t_arrival"] + year)
        return m

    change = {"batch": ("/can/rx", lambda m: dict(m, t=[x + 1e8 for x in m["t"]])),
              "batch_1e308": ("/can/rx", lambda m: dict(m, t=[1e308] * m["n"])),
              "batch_null_t": ("/can/rx", lambda m: dict(m, t=[None] * m["n"])),
              "fix": ("/gnss/input", fut_fix),
              "fix_validity_only": ("/gnss/input", lambda m: fut_fix(m, False))}[what]
    topic = change[0]
    k = 20 if topic == "/gnss/input" else 40
    src = _rewrite(clip["mcap"], tmp_path / "in.mcap", _on(topic, k, change[1]))
    n_batch = [m for t, _, m in read_log(clip["mcap"], topics=("/can/rx",))][k]["n"]
    res = R.replay_mcap(src, tmp_path / "out.mcap")
    kind = "can" if topic == "/can/rx" else "gnss"
    sc = res.times[kind]
    if what == "batch_null_t":
        assert (sc.non_finite, sc.absurd) == (n_batch, 0)
    else:
        assert (sc.absurd, sc.non_finite) == ((n_batch if kind == "can" else 1), 0)
    # a batch is 0.1 s of frames: its 5 states (50 Hz) at most are missing
    assert clip["res"].states - 6 <= res.states <= clip["res"].states
    assert res.frames + res.fixes == clip["res"].frames + clip["res"].fixes - (n_batch if kind == "can" else 1)


MALFORMED = {
    "rx_not_json": ("/can/rx", None, "Expecting"),
    "rx_list": ("/can/rx", lambda m: [1, 2], "not an object but list"),
    "rx_bad_hex": ("/can/rx", lambda m: dict(m, data=["zz"] * m["n"]), "data: zz is not hex"),
    "rx_missing_column": ("/can/rx", lambda m: {k: v for k, v in m.items() if k != "id"}, "column 'id' missing"),
    "rx_short_column": ("/can/rx", lambda m: dict(m, dlc=m["dlc"][:-1]), "column 'dlc' of"),
    "rx_time_string": ("/can/rx", lambda m: dict(m, t=["abc"] * m["n"]), "t: abc is not a number"),
    "rx_bus_too_big": ("/can/rx", lambda m: dict(m, channel=[10 ** 30] * m["n"]), "is not a bus name"),
    "rx_id_too_big": ("/can/rx", lambda m: dict(m, id=[1 << 40] * m["n"]), "is not a CAN id"),
    "fix_list": ("/gnss/input", lambda m: [], "not an object but list"),
    "fix_lat_string": ("/gnss/input", lambda m: dict(m, lat="abc"), "lat: abc is not a number"),
    "fix_mode_string": ("/gnss/input", lambda m: dict(m, mode="x"), "mode: x is not a fix mode (0-3)"),
    "fix_mode_huge": ("/gnss/input", lambda m: dict(m, mode=10 ** 30), "mode: 1000000000000000000000000000000 is"),
    "fix_extra_huge_int": ("/gnss/input", lambda m: dict(m, extra=dict(m["extra"], nsat=10 ** 30)),
                           "extra.nsat: 1000000000000000000000000000000 is beyond 64 bits"),
    "fix_lat_int_overflow": ("/gnss/input", lambda m: dict(m, lat=10 ** 400), "int too large to convert to float"),
    "rx_time_int_overflow": ("/can/rx", lambda m: dict(m, t=[10 ** 400] * m["n"]), "int too large to convert to float"),
    "fix_raw_number": ("/gnss/input", lambda m: dict(m, raw=5), "raw: 5 is not text"),
    "fix_arrival_string": ("/gnss/input", lambda m: dict(m, extra=dict(m["extra"], t_arrival="x")),
                           "extra.t_arrival: x is not a number"),
    "fix_extra_string": ("/gnss/input", lambda m: dict(m, extra="abc"), "extra: not an object"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_mcap_message_is_an_error_naming_topic_and_log_time(clip, tmp_path, capsys, case):
    """Each ended in a traceback (JSONDecodeError, ValueError, KeyError, AttributeError, the
    sanity check's TypeError for an arrival "x"), or for a mode of 10**30 in exit 74 from the
    log process without the topic."""
    topic, change, words = MALFORMED[case]
    k = 15
    if change is None:
        def edit(t, i, m):
            return b"{not json" if (t, i) == (topic, k) else None
    else:
        edit = _on(topic, k, change)
    src = _rewrite(clip["mcap"], tmp_path / "bad.mcap", edit)
    ns = _log_time_of(clip["mcap"], topic, k)
    rc, err = _cli(capsys, str(src), "--out", str(tmp_path / "o.mcap"))
    assert rc == 65 and "Traceback" not in err
    assert err.startswith(f"error: {src}: {topic} at log time ") and f"({ns} ns)" in err and words in err
    assert not (tmp_path / "o.mcap").exists()


def test_a_state_of_1e308_in_the_log_does_not_matter_to_the_replay(clip, tmp_path):
    """The replay reads only the raw inputs: a /nav/state of 1e308 changes nothing."""
    src = _rewrite(clip["mcap"], tmp_path / "in.mcap", _on("/nav/state", 5, lambda m: dict(m, x=1e308)))
    R.replay_mcap(src, tmp_path / "out.mcap")
    assert (tmp_path / "out.mcap").read_bytes() == clip["mcap"].read_bytes()


class _AnsiConfigName:
    """An edit that renames the config attachment with an ANSI escape and gives it ``text``."""

    def __init__(self, text: bytes):
        self.text = text

    def __call__(self, t, i, m):
        return None

    def name(self, n):
        return n.replace("config/", "config/\x1b[2J\x1b[31m") if n.startswith("config/") else n

    def data(self, n, d):
        return self.text if n.startswith("config/") else d


@pytest.mark.parametrize("text", [b"car: 5\n", b"car: [unclosed\n"])
def test_ansi_escapes_in_attachment_names_do_not_reach_the_terminal(clip, tmp_path, capsys, text):
    """``car: 5`` under such a name printed the escape as it was."""
    src = _rewrite(clip["mcap"], tmp_path / "ansi.mcap", _AnsiConfigName(text))
    rc, err = _cli(capsys, str(src), "--out", str(tmp_path / "o.mcap"))
    assert rc == 78 and err.startswith(f"error: {src}: ")
    assert "\x1b" not in err and "\\x1b[2J" in err


# ---------------------------------------------------------------------------------------------
# candump lines
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["garbage line here", "(1780315203.5) vcan0 1A0#Z011", "(abc) vcan0 120#00",
                                 "(1780315203.500000) vcan0 120#0", "1780315203.500000 vcan0 120#00",
                                 "(1780315203.500000) vcan0 12G#00"])
def test_a_garbled_candump_line_is_skipped_with_its_line_number(clip, tmp_path, capsys, bad):
    """It refused the whole file (exit 74, no line number)."""
    lines = list(clip["can"])
    k = 700
    lines[k] = bad + "\n"
    path = _write(tmp_path / "can.log", lines)
    res = R.replay_files(REF_CAR, path, clip["dir"] / "gnss.nmea")
    assert res.lines_skipped == 1 and res.first_skipped == (k + 1, bad) and res.frames == len(lines) - 1
    assert res.states == clip["res"].states
    rc, err = _cli(capsys, "--config", str(REF_CAR), "--can", str(path), "--gnss", str(clip["dir"] / "gnss.nmea"))
    assert rc == 0 and f"warning: can: 1 line that is no candump frame skipped, the first line {k + 1}: {bad}" in err


def test_several_garbled_lines_are_counted_and_the_first_named(clip, tmp_path):
    lines = list(clip["can"])
    for k in (900, 300, 1800):
        lines[k] = "(1780315203.500000) vcan0 120#0\n"
    lines.append("(1780315209.9999")  # a last line torn by a crash
    res = R.replay_files(REF_CAR, _write(tmp_path / "can.log", lines), None)
    assert res.lines_skipped == 4 and res.first_skipped[0] == 301 and res.frames == len(lines) - 4
    assert res.notes()[0].startswith("can: 4 lines that are no candump frame skipped, the first line 301: ")


def test_a_file_of_mostly_garbage_is_refused_naming_the_file_and_line(clip, tmp_path, capsys):
    lines = list(clip["can"][:50]) + ["\x1b[31mnot candump at all\n"] * 20
    path = _write(tmp_path / "junk.log", lines)
    rc, err = _cli(capsys, "--config", str(REF_CAR), "--can", str(path))
    assert rc == 65 and err.startswith(f"error: {path}: line 51: not a candump frame: ")
    assert "\x1b" not in err and "(20 of 70 lines are not" in err


def test_special_candump_lines_still_go_through_python_can(tmp_path):
    """FD, remote and error frames and direction markers are frames, not garbage."""
    import can

    path = _write(tmp_path / "odd.log", ["(1.000000) vcan0 123#R\n", "(1.500000) vcan0 12345678#0102\n",
                                         "(1.600000) vcan0 123##10102\n", "(1.700000) vcan0 123#0102 R\n",
                                         "(2.000000) 0 7FF#\n"])
    skipped: list = []
    ours = replay_inputs.read_can_log(path, skipped)
    theirs = list(can.LogReader(path))
    assert skipped == [] and len(ours) == len(theirs) == 5
    assert [(m.timestamp, m.arbitration_id, m.is_remote_frame, m.is_fd, bytes(m.data)) for m in ours] == \
        [(m.timestamp, m.arbitration_id, m.is_remote_frame, m.is_fd, bytes(m.data)) for m in theirs]


# ---------------------------------------------------------------------------------------------
# section 3: the configured origin
# ---------------------------------------------------------------------------------------------


def test_replay_honours_the_configured_gnss_origin(clip, tmp_path):
    """The state's x/y are on the plane of ``gnss.origin`` (here 1.1 km south and 0.7 km west
    of the start), as in the daemon; before, the replay took the first fix as its origin."""
    raw = yaml.safe_load(REF_CAR.read_text())
    raw["car"]["dbc"] = str((REF_CAR.parent / raw["car"]["dbc"]).resolve())
    lat0, lon0 = 51.742, -1.2677
    raw.setdefault("gnss", {})["origin"] = {"lat": lat0, "lon": lon0, "alt": 0.0}
    cfg = tmp_path / "navd.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    out = tmp_path / "o.mcap"
    R.replay_files(cfg, clip["dir"] / "can.log", clip["dir"] / "gnss.nmea", out)
    truth = clip["truth"]
    frame = LocalFrame(lat0, lon0, 0.0)
    states = list(_states(out).values())[-200:]  # the last 4 s, converged
    errs = []
    for st in states:
        i = int(np.searchsorted(truth["t"], st["t"]))
        e, n, _ = frame.to_enu(truth["lat"][i], truth["lon"][i], 0.0)
        errs.append(math.hypot(st["x"] - e, st["y"] - n))
    # the estimate's own error on this clip is 3.5-4.2 m, on either plane
    assert np.median(errs) < 5.0
    assert min(math.hypot(s["x"], s["y"]) for s in states) > 1000.0
    # and it is the same estimate: the same lat/lon as on the first fix's plane
    clean = _states(clip["mcap"])
    gap = [LocalFrame(c["lat"], c["lon"]).to_enu(s["lat"], s["lon"], 0.0) for s in states
           for c in (clean.get(s["t"]),) if c is not None]
    assert len(gap) > 150 and max(math.hypot(e, n) for e, n, _ in gap) < 0.5


# ---------------------------------------------------------------------------------------------
# --to-bus and directories
# ---------------------------------------------------------------------------------------------


def test_to_bus_realtime_does_not_wait_for_an_absurd_time(clip, tmp_path):
    """A line +1e8 s would have made --realtime sleep 1e8 s before its frame: frames_of drops
    it and says so; the pacing then sleeps the clip's own 10 s."""
    import can

    lines = list(clip["can"])
    lines[500] = _shift(lines[500], 1e8)
    notes: list[str] = []
    frames = R.frames_of(_write(tmp_path / "can.log", lines), notes)
    assert len(frames) == len(lines) - 1 and len(notes) == 1 and "1 with an absurd time dropped" in notes[0]
    slept, now = [], [0.0]

    def sleep(s):  # a clock that advances only when slept
        slept.append(s)
        now[0] += s

    with can.Bus(interface="virtual", channel="fault-rt") as tx:
        R.play_to_bus(frames, tx, realtime=True, sleep=sleep, clock=lambda: now[0])
    assert sum(slept) == pytest.approx(frames[-1].timestamp - frames[0].timestamp, abs=1e-6) and sum(slept) < CLIP_S


def test_a_directory_replay_says_what_each_file_dropped(clip, tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    (src / "a.mcap").write_bytes(clip["mcap"].read_bytes())
    _rewrite(clip["mcap"], src / "b.mcap", _on("/can/rx", 30, lambda m: dict(m, t=[x + 1e8 for x in m["t"]])))
    rc = cli.main(["replay", str(src), "--out", str(tmp_path / "out"), "--jobs", "1"])
    err = capsys.readouterr().err
    assert rc == 0
    warned = [ln for ln in err.splitlines() if ln.startswith("warning: ")]
    assert len(warned) == 1 and warned[0].startswith("warning: b.mcap: can: ") and "with an absurd time dropped" in warned[0]
