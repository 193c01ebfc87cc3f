"""Hostile config files (issue 24, section 4): a YAML "billion laughs", nesting, cycles, a
FIFO, a device, a directory, a file over the size limit, and values whose repr is unbounded.
Each must end in ``error: FILE: ...`` and exit status 78, at once and in little memory, both
through ``navd check-config`` and through a log's config attachment in ``navd replay LOG.mcap``
(one loader, navd.config.parse_yaml, reads both)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from navd import cli
from navd.log import config_files
from navd.config import MAX_YAML_BYTES, MAX_YAML_DEPTH, MAX_YAML_EXPANDED, load_config, parse_yaml
from navd.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
REF_CAR = REPO / "config" / "examples" / "reference-car.yaml"
#: bytes of address space for the child processes: the billion laughs took 3.4 GB before
MEMORY_LIMIT = 1 << 30


def car_text() -> str:
    """config/examples/reference-car.yaml with its DBC path absolute (so it can be moved)."""
    return REF_CAR.read_text().replace("../../dbc/", f"{REPO / 'dbc'}/")


def laughs(levels: int = 9) -> str:
    """The classic YAML bomb, nine lists of nine aliases of the previous: 9**9 = 387 million
    strings once expanded, in about 450 bytes."""
    rows = ['x0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    rows += [f"x{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "{" + ", ".join(rows) + "}"


def with_mass(value: str) -> str:
    text = car_text()
    assert "    mass: 1500.0" in text
    return text.replace("    mass: 1500.0", f"    mass: {value}", 1)


def navd(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``python -m navd ARGS`` in a child with its address space limited to MEMORY_LIMIT."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               NAVD_NO_NUMBA="1")

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))

    return subprocess.run([sys.executable, "-m", "navd", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, preexec_fn=limit)


def test_billion_laughs_under_mass_is_refused_by_check_config(tmp_path):
    path = tmp_path / "laughs.yaml"
    path.write_text(with_mass(laughs()))
    assert len(laughs()) < 500  # the bomb; the rest is the reference car
    r = navd("check-config", str(path))
    assert r.returncode == 78, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr
    assert r.stderr.startswith(f"error: {path}: invalid YAML: expands to more than {MAX_YAML_EXPANDED} ")
    assert len(r.stderr) < 800


def test_aliases_that_do_not_blow_up_still_work(tmp_path):
    """Anchors as a shorthand are kept: the same config as written out in full."""
    plain = tmp_path / "plain.yaml"
    plain.write_text(car_text())
    text = car_text().replace("    period: 0.01 ", "    period: &p 0.01 ", 1)
    text = text.replace("    fault_signals: []\n    period: 0.01 ", "    fault_signals: []\n    period: *p ", 1)
    assert "*p" in text and "&p" in text
    short = tmp_path / "alias.yaml"
    short.write_text(text)
    a, b = load_config(plain), load_config(short)
    assert a.car.steering.period == b.car.steering.period == b.car.wheel_speeds.period == 0.01
    assert a.car == b.car
    # a merge key, one key overridden (before: "could not determine a constructor for the tag
    # 'tag:yaml.org,2002:merge'")
    merged = tmp_path / "merge.yaml"
    merged.write_text(car_text() + "gnss:\n  sources:\n    - &g {type: gpsd, host: 10.0.0.2, port: 2947}\n"
                                   "    - {<<: *g, port: 2948}\n")
    cfg = load_config(merged)
    assert [(s.host, s.port) for s in cfg.gnss.sources] == [("10.0.0.2", 2947), ("10.0.0.2", 2948)]
    with pytest.raises(ConfigError, match="duplicate key 'port'"):
        parse_yaml(b"a: &g {port: 1}\nb: {<<: *g, port: 2, port: 3}\n", "dup.yaml")


def test_expansion_is_counted_at_each_use_of_an_alias():
    """Just under and just over the limit, with one big string used n times."""
    s = "x" * 1000
    n_ok = MAX_YAML_EXPANDED // 1001 - 2  # each use: 1 node + 1000 characters
    ok = f"a: &s {s}\nb: [" + ", ".join(["*s"] * n_ok) + "]\n"
    assert len(parse_yaml(ok.encode(), "ok.yaml")["b"]) == n_ok
    over = f"a: &s {s}\nb: [" + ", ".join(["*s"] * (n_ok + 10)) + "]\n"
    with pytest.raises(ConfigError, match="expands to more than"):
        parse_yaml(over.encode(), "over.yaml")


def test_a_plain_document_at_the_size_limit_is_under_the_expansion_limit():
    """Without aliases, the expansion limit never refuses what the size limit lets in: the
    densest document (one-character scalars) of MAX_YAML_BYTES loads."""
    n = (MAX_YAML_BYTES - 2) // 2
    doc = ("[" + ",".join(["a"] * n) + "]").encode()
    assert len(doc) <= MAX_YAML_BYTES
    assert len(parse_yaml(doc, "dense.yaml")) == n
    # a mapping of keys with null values, the most nodes per byte
    doc = ("{" + ",".join(f"k{i}" for i in range(MAX_YAML_BYTES // 8)) + "}").encode()
    assert len(doc) <= MAX_YAML_BYTES
    assert len(parse_yaml(doc, "keys.yaml")) == MAX_YAML_BYTES // 8


@pytest.mark.parametrize("text,words", [
    ("car: &a [*a]\n", "refers to a collection that contains it"),
    ("car: &a {b: *a}\n", "refers to a collection that contains it"),
    ("car: " + "[" * 100_000 + "]" * 100_000 + "\n", f"nested deeper than {MAX_YAML_DEPTH} levels"),
    ("car: " + "{a: " * 5_000 + "1" + "}" * 5_000 + "\n", f"nested deeper than {MAX_YAML_DEPTH} levels"),
    ("car: {a: 1, a: 2}\n", "duplicate key 'a'"),
    # found by benchmarks/fault_campaign.py: a TypeError traceback before
    ("car:\n  ? [a, b]\n  : 1\n", "a key must be a plain value, not list"),
], ids=["self-alias-list", "self-alias-map", "deep-lists", "deep-maps", "duplicate", "list-as-key"])
def test_cycles_deep_nesting_and_duplicates_are_invalid_yaml(tmp_path, text, words, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert cli.main(["check-config", str(path)]) == 78
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: invalid YAML: ") and words in err, err[:500]
    assert len(err) < 800


def test_nesting_up_to_the_limit_loads():
    deep = "[" * (MAX_YAML_DEPTH - 1) + "1" + "]" * (MAX_YAML_DEPTH - 1)
    v = parse_yaml(deep.encode(), "deep.yaml")
    for _ in range(MAX_YAML_DEPTH - 2):
        v = v[0]
    assert v == [1]


def test_fifo_as_config_or_car_file_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "navd.yaml"
    os.mkfifo(fifo)
    car = tmp_path / "uses-fifo.yaml"
    car.write_text(f"car: {fifo}\n")
    for path, key in ((fifo, ""), (car, "car: ")):
        r = navd("check-config", str(path), timeout=30)  # before: waited for a writer for ever
        assert r.returncode == 78, r.stderr
        assert r.stderr == f"error: {path}: {key}cannot read {fifo}: a FIFO, not a regular file\n"


@pytest.mark.parametrize("target,kind", [("/dev/zero", "a device"), ("/dev/null", "a device"), (".", "a directory")])
def test_device_or_directory_as_config_is_refused(tmp_path, target, kind, capsys):
    link = tmp_path / "navd.yaml"
    link.symlink_to(tmp_path if target == "." else target)
    assert cli.main(["check-config", str(link)]) == 78  # /dev/zero: before, MemoryError at 1.9 GB
    err = capsys.readouterr().err
    real = link.resolve()
    assert err == f"error: {real}: cannot read {real}: {kind}, not a regular file\n"


def test_config_over_the_size_limit_is_refused_and_at_the_limit_loads(tmp_path, capsys):
    text = car_text()
    path = tmp_path / "navd.yaml"
    pad = MAX_YAML_BYTES - len(text.encode()) - 2
    path.write_text(text + "#" + "x" * pad + "\n")
    assert path.stat().st_size == MAX_YAML_BYTES
    assert load_config(path).car.geometry.mass == 1500.0
    path.write_text(text + "#" + "x" * (pad + 1) + "\n")
    assert cli.main(["check-config", str(path)]) == 78
    err = capsys.readouterr().err
    assert err == (f"error: {path}: cannot read {path}: {MAX_YAML_BYTES + 1} bytes, more than the "
                   f"{MAX_YAML_BYTES} a config file may have\n")


def test_a_car_dbc_that_is_a_fifo_is_refused(tmp_path, capsys):
    fifo = tmp_path / "car.dbc"
    os.mkfifo(fifo)
    path = tmp_path / "navd.yaml"
    path.write_text(car_text().replace(f"{REPO / 'dbc'}/reference_car.dbc", str(fifo)))
    assert cli.main(["check-config", str(path)]) == 78  # before: cantools waited on it
    assert f"car.dbc: cannot load DBC {fifo}: not a regular file" in capsys.readouterr().err


#: a YAML double-quoted string: two ANSI escapes (clear the screen, red) and 80 000 digits
HUGE = '"\\e[2J\\e[31m' + "9" * 80_000 + '"'


@pytest.mark.parametrize("edit,key", [
    (lambda t: t.replace("    ratio: 15.3 ", f"    ratio: {HUGE} ", 1), "car.steering.ratio"),
    (lambda t: t.replace("    unit: km/h", f"    unit: {HUGE}", 1), "car.wheel_speeds.unit"),
    (lambda t: t.replace("    mass: 1500.0", f"    mass: [{HUGE}, {HUGE}, {HUGE}]", 1), "car.geometry.mass"),
    (lambda t: t.replace("    signal: STEER_ANGLE ", f"    signal: {HUGE} ", 1), "car.steering.signal"),
    (lambda t: t.replace("    mass: 1500.0", f"    mass: 1500.0\n    ? {HUGE}\n    : 1", 1), None),
], ids=["number", "literal", "list", "signal", "unknown-key"])
def test_error_messages_show_a_bounded_escaped_value(tmp_path, edit, key, capsys):
    path = tmp_path / "navd.yaml"
    path.write_text(edit(car_text()))
    assert HUGE in path.read_text()
    assert cli.main(["check-config", str(path)]) == 78
    err = capsys.readouterr().err
    assert "\x1b" not in err and len(err) < 1000, len(err)
    if key is not None:
        assert err.startswith(f"error: {path}: {key}: ")
    assert "\\x1b[2J" in err


def test_check_config_summary_escapes_and_bounds_the_car_name(tmp_path, capsys):
    path = tmp_path / "navd.yaml"
    path.write_text(car_text().replace("  name: navd reference car", '  name: "\\e]0;pwned\\a' + "n" * 100_000 + '"'))
    assert load_config(path).car.name.startswith("\x1b]0;pwned\x07")
    assert cli.main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out and len(out) < 1000
    assert "Car '\\x1b]0;pwned\\x07nnn" in out


# --- the same file through a log's config attachment ----------------------------------------


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A navd log of the first 2 s of the simulated paper drive."""
    from navd.sim import simulate, write

    d = tmp_path_factory.mktemp("log")
    sim = simulate("paper", seed=0)
    paths = write(sim, d)
    t_end = sim.truth["t"][0] + 2.0
    lines = [ln for ln in Path(paths["can"]).read_text().splitlines(True) if float(ln[1:ln.index(")")]) < t_end]
    (d / "short.log").write_text("".join(lines))
    out = d / "good.mcap"
    assert cli.main(["replay", "--config", str(REF_CAR), "--can", str(d / "short.log"), "--out", str(out),
                     "--no-progress"]) == 0
    return out


def with_config_attachment(src: Path, dst: Path, data: bytes) -> None:
    """Copy the MCAP ``src`` to ``dst`` with the data of its ``config/`` attachment replaced."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        h = r.get_header()
        w.start(h.profile, h.library)
        summary = r.get_summary()
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
                    for cid, c in summary.channels.items()}
        for _, c, m in r.iter_messages(log_time_order=False):
            w.add_message(channels[c.id], m.log_time, m.data, m.publish_time, m.sequence)
        replaced = 0
        for a in r.iter_attachments():
            if a.name.startswith("config/"):
                replaced += 1
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type,
                             data if a.name.startswith("config/") else a.data)
        for md in r.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()
    assert replaced == 1


def test_billion_laughs_in_a_logs_config_attachment(log, tmp_path):
    bomb = tmp_path / "laughs.mcap"
    with_config_attachment(log, bomb, with_mass(laughs()).encode())
    r = navd("replay", str(bomb), "--out", str(tmp_path / "out.mcap"))
    assert r.returncode == 78, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1
    assert "config/reference-car.yaml: invalid YAML: expands to more than" in r.stderr
    assert not (tmp_path / "out.mcap").exists()
    # the unchanged config in the same copy replays (the copy itself is sound)
    same = tmp_path / "same.mcap"
    with_config_attachment(log, same, car_text().encode())
    assert cli.main(["replay", str(same), "--out", str(tmp_path / "same-out.mcap"), "--no-progress"]) == 0


@pytest.mark.parametrize("data,words", [
    (b"car: &a [*a]\n", "refers to a collection that contains it"),
    (b"car: " + b"[" * 50_000 + b"]" * 50_000, "nested deeper than"),
    (b"# " + b"x" * MAX_YAML_BYTES + b"\ncar: {}\n", f"more than the {MAX_YAML_BYTES}"),
], ids=["cycle", "deep", "oversize"])
def test_hostile_config_attachment_is_a_config_error(tmp_path, data, words):
    """config_from_attachments, with and without a role directory (the fallback that looks for
    the YAML which is not a bare car file parses every attachment)."""
    for name in ("config/navd.yaml", "navd.yaml"):
        with pytest.raises(ConfigError) as exc:
            config_files.config_from_attachments({name: data}, tmp_path / "w")
        if name.startswith("config/"):
            assert words in str(exc.value) and str(exc.value).startswith(f"{name}: ")


def test_review_reads_a_hostile_config_attachment_with_the_same_loader(log, tmp_path):
    """navd review takes alerts.slip_deg from the log's config: a nesting bomb there ended the
    review in a RecursionError traceback; now the attachment is skipped (navd's default line)
    and a sound one is still read."""
    from navd.analysis import review

    deep = tmp_path / "deep.mcap"
    with_config_attachment(log, deep, b"car: " + b"[" * 100_000 + b"]" * 100_000)
    assert review.slip_threshold_deg(review.load(deep)) == review.SLIP_LINE_DEG
    six = tmp_path / "six.mcap"
    with_config_attachment(log, six, (car_text() + "alerts: {slip_deg: 6.0}\n").encode())
    assert review.slip_threshold_deg(review.load(six)) == 6.0 != review.SLIP_LINE_DEG


def test_unknown_message_lists_a_dozen_of_the_dbcs_names_and_their_count(tmp_path, capsys):
    import cantools

    dbc = REPO / "dbc" / "toyota_nodsu_pt_generated.dbc"
    n = len(cantools.database.load_file(str(dbc), strict=False).messages)
    assert n > 12
    car = yaml.safe_load((REPO / "config" / "examples" / "toyota-rav4.yaml").read_text())["car"]
    car["dbc"] = str(dbc)
    car["steering"]["message"] = "ZZZZZZZZZZZZQ"  # close to no name: the known ones are listed
    path = tmp_path / "navd.yaml"
    path.write_text(yaml.safe_dump({"car": car}))
    assert cli.main(["check-config", str(path)]) == 78
    err = capsys.readouterr().err
    listed = err.split("; known: ")[1].split(", ... (")[0].split(", ")
    assert len(listed) == 12 and err.endswith(f", ... ({n} in all)\n")


@pytest.mark.parametrize("data", [b"car:\n  name: \"\xff\"\n", b"car:\n  name: a\x00b\n"], ids=["non-utf8", "nul"])
def test_bytes_yaml_cannot_decode_are_invalid_yaml_not_a_traceback(tmp_path, data, capsys):
    """Found by the fault campaign: the loader decoded its input outside its error handling, so
    a non-UTF-8 byte or a NUL in a config (or a log's config attachment) was a ReaderError
    traceback."""
    path = tmp_path / "bad.yaml"
    path.write_bytes(data)
    assert cli.main(["check-config", str(path)]) == 78
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: invalid YAML: ") and "Traceback" not in err, err[:500]
    with pytest.raises(ConfigError, match="invalid YAML"):
        parse_yaml(data, "attachment car.yaml")


def test_an_integer_too_large_for_a_float_is_a_config_error(tmp_path, capsys):
    """Found by the fault campaign: ``mass: 999...9`` (500 digits) was an OverflowError traceback."""
    path = tmp_path / "big.yaml"
    path.write_text(with_mass("9" * 500))
    assert cli.main(["check-config", str(path)]) == 78
    err = capsys.readouterr().err
    assert "car.geometry.mass: must be a number, got an integer too large for one" in err, err[:500]
    assert len(err) < 800
