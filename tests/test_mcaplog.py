"""NavLog: what goes in comes out (Python reader and @mcap/core via Node), messages validate
against their JSON schemas (Foxglove's and navd's), files are deterministic, rotate, obey
retention and carry config, profile, DBCs and metadata."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import can
import jsonschema
import pytest
from harness.mcapjs import node_read
from mcap.reader import make_reader

from navd import __version__
from navd.io.candump import CanRows
from navd.estimator.inputs import GnssFix
from navd.log import (
    TOPICS, NavLog, attachments, find_unfinished, iter_can_frames, load_schema, metadata, read_log, summarize,
)

T0 = 1533199488.25  # 2018-08-02 08:44:48.25 UTC, the RAV4 drive's day

CONFIG = {"navd.yaml": b"car: rav4\ngnss: {source: nmea}\n", "rav4.yaml": b"wheelbase: 2.66\n",
          "toyota.dbc": b'VERSION ""\n\nBO_ 37 STEER_ANGLE_SENSOR: 8 XXX\n'}




def state_at(t: float, i: int) -> dict:
    return {"t": t, "x": 0.5 * i, "y": -0.25 * i, "lat": 37.4 + 1e-6 * i, "lon": -122.2 - 1e-6 * i,
            "heading": 0.1 + 0.001 * i, "course": 0.12, "speed": 15.0, "yaw_rate": 0.01, "R": 0.352,
            "C_af": 9.0e4, "C_ar": 1.1e5, "F_yf": 120.0, "F_yr": -80.0, "alpha_f": 0.001, "alpha_r": -0.0007,
            "std_x": 0.8, "std_y": 0.9, "std_heading": math.nan, "R_rel": 1.002, "std_speed": 0.05}


def frame(t: float, i: int, channel: str = "can0") -> can.Message:
    ext = i % 7 == 0
    return can.Message(timestamp=t, arbitration_id=(0x18DAF110 + i % 3) if ext else 0x25 + i % 4,
                       is_extended_id=ext, data=bytes((i + k) % 256 for k in range(i % 9)), channel=channel)


def write_drive(target: Path, seconds: float = 3.0, **kw) -> NavLog:
    """A synthetic drive: CAN at 1 kHz on two buses, GNSS at 10 Hz, state at 50 Hz, alerts."""
    log = NavLog(target, config_files=CONFIG, metadata={"car": "rav4"}, **kw)
    n = int(seconds * 1000)
    for i in range(n):
        t = T0 + i * 1e-3
        log.can_rx(frame(t, i, "can0" if i % 5 else "can1"))
        if i % 20 == 0:
            log.state(state_at(t, i))
        if i % 100 == 0:
            log.gnss_fix(GnssFix(t=t - 0.1, lat=37.4, lon=-122.2, alt=12.5, std_east=1.5, std_north=2.0,
                                 speed=15.0, course=0.12, mode=3, source="nmea"),
                         raw="$GPGGA,084448.15,3724.0000,N,12212.0000,W,1,08,,12.5,M,,M,,*4A")
            tx = can.Message(timestamp=t, arbitration_id=0x3A0, data=bytes([i % 256, 1, 2, 3]), channel="can0")
            log.can_tx([tx])
        if i == 1500:
            log.alert(t, "gnss_jump", True, "warning", "fix 40 m from the estimate")
            log.diagnostics(t, {"kind": "gnss", "innovation": [1.0, -2.0], "mahalanobis": 31.2, "accepted": False})
        if i == 1800:
            log.alert(t, "gnss_jump", False, "warning")
        if i % 1000 == 0:
            log.status(t, {"mode": "fused", "gnss_ok": True})
    log.close()
    return log


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> tuple[NavLog, Path]:
    d = tmp_path_factory.mktemp("drive")
    log = write_drive(d / "drive.mcap")
    return log, log.files[0]


def test_every_topic_validates_against_its_schema(drive):
    _, path = drive
    validators = {name: jsonschema.Draft7Validator(load_schema(name)) for name in set(TOPICS.values())}
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.name == TOPICS[channel.topic]
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            validators[schema.name].validate(json.loads(message.data))
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            # the log and publish times are the message's own time: no wall clock
            assert message.publish_time == message.log_time
    assert set(seen) == set(TOPICS)
    assert seen["/nav/state"] == 150 and seen["/nav/fix"] == 150 and seen["/nav/pose"] == 150
    assert seen["/gnss/input"] == 30 and seen["/gnss/fix"] == 30
    assert seen["/nav/alerts"] == 2 and seen["/nav/events"] == 2


def test_foxglove_schemas_are_the_published_ones():
    loc = load_schema("foxglove.LocationFix")
    assert loc["title"] == "foxglove.LocationFix"
    assert loc["required"] == ["timestamp", "frame_id", "latitude", "longitude", "altitude",
                               "position_covariance", "position_covariance_type"]
    assert [e["const"] for e in loc["properties"]["position_covariance_type"]["oneOf"]] == [0, 1, 2, 3]
    cov = loc["properties"]["position_covariance"]
    assert cov["minItems"] == cov["maxItems"] == 9
    pose = load_schema("foxglove.PoseInFrame")
    assert pose["required"] == ["timestamp", "frame_id", "pose"]
    assert pose["properties"]["pose"]["properties"]["orientation"]["required"] == ["x", "y", "z", "w"]
    lg = load_schema("foxglove.Log")
    assert lg["required"] == ["timestamp", "level", "message", "name", "file", "line"]
    assert [e["title"] for e in lg["properties"]["level"]["oneOf"]] == [
        "UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]
    # a wrong message is refused: the validation in the test above is not vacuous
    bad = {"timestamp": {"sec": 1, "nsec": 2_000_000_000}, "frame_id": "enu", "latitude": 1.0, "longitude": 2.0,
           "altitude": 0.0, "position_covariance": [0.0] * 8, "position_covariance_type": 7}
    errors = list(jsonschema.Draft7Validator(loc).iter_errors(bad))
    assert len(errors) == 3


def test_state_round_trip_with_nan_as_null(drive):
    _, path = drive
    states = [(t, m) for topic, t, m in read_log(path, topics=["/nav/state"])]
    assert len(states) == 150
    for k, (t_ns, m) in enumerate(states):
        want = state_at(T0 + 20 * k * 1e-3, 20 * k)
        assert m["std_heading"] is None
        for key, v in want.items():
            if key != "std_heading":
                assert m[key] == v, key  # floats are written as repr: exact
        assert t_ns == int(m["t"]) * 1_000_000_000 + round((m["t"] - int(m["t"])) * 1e9)


def test_estimate_on_map_and_pose(drive):
    _, path = drive
    fixes = [m for _, _, m in read_log(path, topics=["/nav/fix"])]
    poses = [m for _, _, m in read_log(path, topics=["/nav/pose"])]
    s = state_at(T0 + 20e-3, 20)
    assert fixes[1]["latitude"] == s["lat"] and fixes[1]["longitude"] == s["lon"]
    assert fixes[1]["position_covariance"][0] == pytest.approx(0.8**2)
    assert fixes[1]["position_covariance"][4] == pytest.approx(0.9**2)
    assert fixes[1]["position_covariance_type"] == 2
    ts = fixes[1]["timestamp"]
    assert ts["sec"] * 1_000_000_000 + ts["nsec"] == pytest.approx((T0 + 20e-3) * 1e9, abs=300)
    q = poses[1]["pose"]["orientation"]
    assert poses[1]["frame_id"] == "enu"
    assert 2 * math.atan2(q["z"], q["w"]) == pytest.approx(s["heading"], abs=1e-12)
    assert q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0, abs=1e-12)
    assert poses[1]["pose"]["position"] == {"x": s["x"], "y": s["y"], "z": 0.0}


def test_gnss_input_keeps_every_field(drive):
    _, path = drive
    inputs = [m for _, _, m in read_log(path, topics=["/gnss/input"])]
    fixes = [m for _, _, m in read_log(path, topics=["/gnss/fix"])]
    g = GnssFix(**{k: inputs[3][k] if inputs[3][k] is not None else math.nan
                   for k in GnssFix.__dataclass_fields__ if k not in ("extra",)})
    assert g.t == T0 + 300e-3 - 0.1 and g.std_north == 2.0 and g.source == "nmea" and math.isnan(g.heading)
    assert inputs[3]["raw"].startswith("$GPGGA,084448.15")
    v = fixes[3]["velocity"]
    assert math.hypot(v["x"], v["y"]) == pytest.approx(15.0) and math.atan2(v["y"], v["x"]) == pytest.approx(0.12)
    assert fixes[3]["altitude"] == 12.5 and fixes[3]["frame_id"] == "gnss"


def test_every_can_frame_recoverable(drive):
    _, path = drive
    frames = list(iter_can_frames(path))
    assert len(frames) == 3000
    for i, fr in enumerate(frames):
        m = frame(T0 + i * 1e-3, i, "can0" if i % 5 else "can1")
        assert fr["t"] == m.timestamp
        assert fr["id"] == m.arbitration_id and fr["extended"] == m.is_extended_id
        assert bytes.fromhex(fr["data"]) == bytes(m.data) and fr["dlc"] == m.dlc
        assert fr["channel"] == m.channel and fr["error"] is False and fr["remote"] is False
    tx = list(iter_can_frames(path, "/can/tx"))
    assert [bytes.fromhex(f["data"])[0] for f in tx] == [(100 * k) % 256 for k in range(30)]
    # a batch spans less than 10 ms of receive time
    for _, t_ns, m in read_log(path, topics=["/can/rx"]):
        assert m["n"] == len(m["t"]) and max(m["t"]) - m["t"][0] < 0.010
        assert t_ns == pytest.approx(m["t"][0] * 1e9, abs=300)


def test_attachments_and_metadata(drive):
    log, path = drive
    assert attachments(path) == CONFIG
    md = metadata(path)["navd"]
    assert md["version"] == __version__ and md["car"] == "rav4"
    assert md["config_sha256"] == hashlib.sha256(CONFIG["navd.yaml"]).hexdigest()
    assert md["start_utc"] == "2018-08-02T08:44:48.250000000Z"
    assert log.dropped == 0 and log.flushed_messages == log.messages and not log.disk_full


def test_node_reader_agrees(drive):
    log, path = drive
    py = summarize(path)
    js = node_read(path)
    assert py.complete and js["stream"]["complete"] and js["stream"]["error"] is None
    for part in ("stream", "indexed"):
        r = js[part]
        assert r["counts"] == py.counts
        assert r["can_frames"] == {"/can/rx": 3000, "/can/tx": 30}
        assert r["json_errors"] == 0
        assert r["messages"] == log.messages
        assert int(r["first_log_time"]) == py.first_ns and int(r["last_log_time"]) == py.last_ns
        assert {a["name"]: a["sha256"] for a in r["attachments"]} == {
            k: hashlib.sha256(v).hexdigest() for k, v in CONFIG.items()}
        assert r["metadata"][0]["metadata"]["config_sha256"] == hashlib.sha256(CONFIG["navd.yaml"]).hexdigest()
        assert {c["topic"]: c["schema"] for c in r["channels"]} == TOPICS
    assert js["indexed"]["statistics_message_count"] == str(log.messages)


def test_replay_is_byte_identical(tmp_path):
    a = write_drive(tmp_path / "a.mcap", seconds=1.0).files[0]
    b = write_drive(tmp_path / "b.mcap", seconds=1.0).files[0]
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_read_by_both(tmp_path, compression):
    log = write_drive(tmp_path / "c.mcap", seconds=1.0, compression=compression)
    js = node_read(log.files[0])
    assert js["indexed"]["messages"] == js["stream"]["messages"] == log.messages
    assert js["stream"]["can_frames"]["/can/rx"] == 1000


def test_per_frame_encoding(tmp_path):
    log = write_drive(tmp_path / "f.mcap", seconds=0.5, can_encoding="frame")
    v = jsonschema.Draft7Validator(load_schema("navd.CanFrame"))
    msgs = [m for _, _, m in read_log(log.files[0], topics=["/can/rx"])]
    assert len(msgs) == 500
    for m in msgs:
        v.validate(m)
    assert list(iter_can_frames(log.files[0])) == msgs


def test_rotation_by_duration_and_retention(tmp_path):
    d = tmp_path / "logs"
    log = write_drive(d, seconds=6.0, max_file_s=2.0, chunk_s=0.5)
    names = [p.name for p in log.files]
    # a new file once 2 s of messages are in the current one (checked at chunk ends, 0.5 s)
    assert len(names) == 3
    assert names[0] == "navd-20180802T084448Z-0001.mcap" and names[1].startswith("navd-20180802T084450Z-0002")
    assert find_unfinished(d) == []
    total = 0
    for p in log.files:
        s = summarize(p)
        assert s.complete and set(s.attachments) == set(CONFIG)  # each file self-contained
        assert s.metadata["navd"]["version"] == __version__
        assert set(s.schemas) == set(TOPICS)
        total += s.can_frames["/can/rx"]
    assert total == 6000

    # retention: keep at most about two files' worth
    keep = sum(p.stat().st_size for p in log.files[1:]) + 1
    log2 = write_drive(d, seconds=6.0, max_file_s=2.0, chunk_s=0.5, retention_bytes=keep)
    left = sorted(p.name for p in d.glob("navd-*.mcap"))
    assert sum((d / n).stat().st_size for n in left) <= keep
    assert left[-1] == log2.files[-1].name  # newest kept, oldest removed first
    assert names[0] not in left


def test_rotation_by_size(tmp_path):
    log = write_drive(tmp_path / "logs", seconds=4.0, max_file_bytes=20_000, chunk_s=0.25)
    sizes = [p.stat().st_size for p in log.files]
    assert len(log.files) >= 3
    # a file ends at the first chunk end past the limit: over by at most one chunk + summary
    assert all(s < 20_000 + 25_000 for s in sizes)
    assert sum(sum(1 for _ in iter_can_frames(p)) for p in log.files) == 4000


def test_nan_numpy_and_flags(tmp_path):
    import numpy as np

    with NavLog(tmp_path / "n.mcap") as log:
        # not yet initialised: no position, so nothing on the map topics, and NaN as null
        log.state({**state_at(T0, 0), "lat": math.nan, "lon": math.nan, "x": math.nan})
        log.diagnostics(T0, {"innovation": np.array([1.5, np.nan]), "nis": np.float64(3.25),
                             "count": np.int64(7), "gate": np.bool_(True)})
        log.status(T0 + 0.5, {"mode": "init"})
    got = {topic: m for topic, _, m in read_log(log.files[0])}
    assert set(got) == {"/nav/state", "/nav/diagnostics", "/nav/status"}
    assert got["/nav/state"]["lat"] is None and got["/nav/state"]["x"] is None
    jsonschema.validate(got["/nav/state"], load_schema("navd.State"))
    assert got["/nav/diagnostics"] == {"t": T0, "innovation": [1.5, None], "nis": 3.25, "count": 7, "gate": True}
    assert got["/nav/status"]["log_disk_full"] is False and got["/nav/status"]["log_dropped"] == 0
    assert got["/nav/status"]["mode"] == "init"


def test_every_record_kind_has_its_writer(tmp_path):
    """``navd.log.records.KINDS`` are the kinds ``NavLog.write`` takes, and no other."""
    from navd.log.records import KINDS

    with NavLog(tmp_path / "k.mcap") as log:
        assert set(log._kinds) == set(KINDS)
        with pytest.raises(KeyError):
            log.write([("no_such_kind", ())])


def received_rows(n: int, source: str) -> list | CanRows:
    """``n`` received frames' rows (``CAN_KEYS`` order) 0.7 ms apart on two buses, in a list
    (``source`` "list") or as the bulk reader's columns ("columns": ``navd.io.candump.CanRows``)."""
    import numpy as np

    rows = []
    for i in range(n):
        f = frame(T0 + i * 7e-4, i, "can0" if i % 5 else "can1")
        rows.append((f.timestamp, f.arbitration_id, f.is_extended_id, f.dlc, f.data.hex(), f.channel, False, False))
    if source == "columns":
        return CanRows(tuple(list(c) for c in zip(*rows)), np.array([r[1] for r in rows], dtype=np.int64))
    return rows


def _rows_drive(log: NavLog, rows: list, by_index: bool, rng, times: list | None = None) -> list:
    """Rows received in runs of random length, between the other records of a drive; by index
    (``received``; ``times`` the rows' times) or one ``can_rx_fields`` call each at the same
    points. Returns the log's flags as read after each run."""
    import numpy as np

    flags = []
    times = times if times is not None else [r[0] for r in rows]
    k = 0
    step = 0
    while k < len(rows):
        n = rng.choice((0, 1, 1, 3, 40, 300))
        if by_index:
            log.received(rows, min(len(rows), k + n))
        else:
            for r in rows[k:k + n]:
                log.can_rx_fields(r)
        k = min(len(rows), k + n)
        t = times[k - 1] if k else T0
        step += 1
        what = rng.random()
        if what < 0.5:
            st = state_at(t, step)
            if step % 7 == 0:  # numpy values: the copy through jsonable, not orjson straight
                st = {**st, "speed": np.float64(st["speed"]), "lat": np.float64(math.nan)}
            elif step % 5 == 0:
                st = {**st, "heading": math.inf, "x": math.nan}
            log.write([("state", (st,))])
        elif what < 0.7:
            log.write([("can_tx", ([can.Message(timestamp=t, arbitration_id=0x3A0 + j, data=bytes([step % 256, j]))
                                    for j in range(rng.randint(1, 7))],))])
        elif what < 0.8:
            log.write([("status", (t, {"mode": "fused", "log_check": log.flags()["log_dropped"]}))])
        elif what < 0.85:
            log.flush()
        elif what < 0.95:
            log.write([("diagnostics", (t, {"kind": "gnss", "nis": 1.5}))])
        else:  # a frame from elsewhere, between the source's: it joins the batch in progress
            log.write([("can_rx", (can.Message(timestamp=t, arbitration_id=0x7FF, is_extended_id=False, dlc=1,
                                               data=b"\xff", channel="can2"),))])
        flags.append(log.flags())
    return flags


@pytest.mark.parametrize("source", ["list", "columns"])
@pytest.mark.parametrize("encoding", ["batch", "frame"])
def test_rows_by_index_are_a_call_per_frame_byte_for_byte(tmp_path, encoding, source):
    """``received`` (the replay's way: the rows join their batches only
    when the log next writes something else) write the file of one ``can_rx_fields`` call per
    frame, whatever falls between: states (orjson straight, or numpy values through jsonable),
    sent frames, status with the log's flags, flushes ending chunks, diagnostics, frames from
    elsewhere. The flags read between are the same too, and so they are with the disk full
    from the start (every message dropped and counted). So for rows in a list and for the
    bulk reader's columns (``navd.io.candump.CanRows``: the batches are spans of them)."""
    import random

    rows = received_rows(6000, source)
    paths, flags, full = {}, {}, {}
    for by_index in (False, True):
        p = tmp_path / f"{encoding}-{by_index}.mcap"
        with NavLog(p, can_encoding=encoding, can_batch_s=0.05, can_batch_max=64, chunk_bytes=64 * 1024) as log:
            flags[by_index] = _rows_drive(log, rows, by_index, random.Random(11))
        paths[by_index] = p
        with NavLog(tmp_path / f"full-{by_index}" / "x.mcap", can_encoding=encoding, min_free_bytes=1 << 62) as log:
            full[by_index] = _rows_drive(log, rows, by_index, random.Random(11))
        assert log.dropped_frames > len(rows) and not log.files  # the sent frames too
    assert paths[True].read_bytes() == paths[False].read_bytes()
    assert flags[True] == flags[False] and full[True] == full[False]
    assert full[True][-1]["log_disk_full"] and full[True][-1]["log_dropped"] > 100
    frames = [m for _, _, m in read_log(paths[True], topics=["/can/rx"])]
    got = [g for g in iter_can_frames(paths[True]) if g["id"] != 0x7FF]
    assert len(got) == len(rows) and [(g["t"], g["id"], g["data"]) for g in got] == [(r[0], r[1], r[4]) for r in rows]
    assert frames


def test_state_straight_through_orjson_is_the_jsonable_copy():
    """``NavLog.state`` gives the estimator's dict (Python floats, ints, bools) to orjson as it
    is: the bytes of ``dumps(jsonable(...))``, NaN and inf as null; numpy values and keys that
    are not str go through the copy."""
    import numpy as np

    from navd.log.records import _dumps_native, dumps, jsonable

    st = {**state_at(T0, 3), "x": math.nan, "heading": -math.inf, "wheel_locked": True, "gnss_mode": 3,
          "cov": (1.0, 2.5), "none": None, "tiny": 1e-300, "neg": -0.0}
    assert _dumps_native(st) == dumps(jsonable(st))
    assert b'"x":null' in _dumps_native(st) and b'"heading":null' in _dumps_native(st)
    assert _dumps_native({"a": np.float64(1.0)}) is None and _dumps_native({1: 2.0}) is None


def test_fixes_and_diagnostics_straight_through_orjson_are_the_jsonable_copy(tmp_path):
    """/gnss/input and /nav/diagnostics take orjson straight too: each message's bytes are
    ``dumps(jsonable(...))`` of its fields, for plain values (NaN and inf as null) and, through
    the copy, for numpy values, an int key and bytes in ``extra``."""
    import numpy as np

    from navd.log.records import _FIX_KEYS, dumps, jsonable

    fixes = [GnssFix(t=T0, lat=37.4, lon=-122.2, speed=math.inf, mode=2, source="nmea"),
             GnssFix(t=T0 + 0.1, lat=37.4, lon=-122.2, std_east=np.float64(1.5),
                     extra={"t_arrival": T0 + 0.25, "sats": np.int64(9), 3: b"\x01\xff"})]
    diags = [{"kind": "gnss_pos", "nis": math.nan, "innovation": [1.0, -math.inf], "verdict": "gated"},
             {"kind": "speed", "nis": np.float64(0.5), "innovation": np.array([0.25])}]
    with NavLog(tmp_path / "x.mcap") as log:
        for k, fx in enumerate(fixes):
            log.gnss_fix(fx, raw=None if k else "$GPGGA,...")
        for k, d in enumerate(diags):
            log.diagnostics(T0 + k, d)
    want_fix = []
    for k, fx in enumerate(fixes):
        d = {key: getattr(fx, key) for key in _FIX_KEYS}
        d["raw"] = None if k else "$GPGGA,..."
        if fx.extra:
            d["extra"] = fx.extra
        want_fix.append(dumps(jsonable(d)))
    want_diag = [dumps(jsonable({"t": T0 + k, **d})) for k, d in enumerate(diags)]
    with open(tmp_path / "x.mcap", "rb") as f:
        got = {}
        for _, channel, message in make_reader(f).iter_messages(topics=["/gnss/input", "/nav/diagnostics"]):
            got.setdefault(channel.topic, []).append(message.data)
    assert got["/gnss/input"] == want_fix and got["/nav/diagnostics"] == want_diag
    assert b'"speed":null' in want_fix[0] and b'"3":"01ff"' in want_fix[1] and b'"nis":null' in want_diag[0]
