"""gpsfake + a private gpsd: a short NMEA log is replayed and a raw socket client that sends
``?WATCH={"enable":true,"json":true}`` gets TPV reports with the log's positions and times.

The NMEA checksums and expected values are computed here, independently of navd's code.
"""

from __future__ import annotations

import json
from functools import reduce
from pathlib import Path

import pytest

from harness.gpsd import gpsfake_shell, read_reports

pytestmark = pytest.mark.gpsd

KNOT = 1852.0 / 3600.0  # m/s
N_EPOCHS = 5


def nmea(body: str) -> str:
    """``$body*HH``: HH is the XOR of every character between ``$`` and ``*`` (NMEA 0183)."""
    return f"${body}*{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def epochs() -> list[dict]:
    """The fixes written to the log: one per second, moving north-east, 22.4 kn at 84.4 deg."""
    out = []
    for k in range(N_EPOCHS):
        lat_min = 7.038 + 0.010 * k  # minutes past 48 deg N
        lon_min = 31.000 + 0.020 * k  # minutes past 11 deg E
        out.append({
            "hhmmss": f"1235{19 + k:02d}",
            "lat_nmea": f"48{lat_min:06.3f}", "lon_nmea": f"011{lon_min:06.3f}",
            "lat": 48 + lat_min / 60, "lon": 11 + lon_min / 60,
            "time": f"2026-06-12T12:35:{19 + k:02d}.000Z",
        })
    return out


def write_log(path: Path) -> Path:
    lines = []
    for e in epochs():
        t = e["hhmmss"] + ".00"
        lines.append(nmea(f"GPRMC,{t},A,{e['lat_nmea']},N,{e['lon_nmea']},E,022.4,084.4,"
                          "120626,003.1,W"))
        lines.append(nmea(f"GPGGA,{t},{e['lat_nmea']},N,{e['lon_nmea']},E,1,08,0.9,545.4,M,"
                          "46.9,M,,"))
    path.write_text("\r\n".join(lines) + "\r\n")
    return path


def test_nmea_checksum_of_a_known_sentence():
    # the classic example sentence from the NMEA 0183 literature
    assert nmea("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == (
        "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47")


def _tpvs_with_fix(reports: list[dict]) -> list[dict]:
    return [r for r in reports if r.get("class") == "TPV" and r.get("mode", 0) >= 2]


def test_gpsfake_replays_tpv_with_the_logs_positions(tmp_path, gpsfake):
    log = write_log(tmp_path / "fix.nmea")
    with gpsfake(log, cycle=0.05) as gf:
        assert gf.host == "127.0.0.1" and gf.port > 0
        reports = read_reports(
            gf.host, gf.port, timeout=20,
            until=lambda rs: any(r.get("time") == epochs()[-1]["time"] and r.get("mode") == 3
                                 for r in _tpvs_with_fix(rs)))
    classes = [r["class"] for r in reports]
    assert classes[0] == "VERSION" and "DEVICES" in classes and "WATCH" in classes
    # gpsd reports the latest fix each time a sentence completes an update: keep the last TPV
    # for each time stamp, which has both RMC's and GGA's fields
    by_time = {r["time"]: r for r in _tpvs_with_fix(reports)}
    assert sorted(by_time) == [e["time"] for e in epochs()]
    for e in epochs():
        tpv = by_time[e["time"]]
        assert tpv["mode"] == 3
        assert tpv["lat"] == pytest.approx(e["lat"], abs=1e-9)
        assert tpv["lon"] == pytest.approx(e["lon"], abs=1e-9)
        assert tpv["altMSL"] == pytest.approx(545.4, abs=1e-3)
        assert tpv["altHAE"] == pytest.approx(545.4 + 46.9, abs=1e-3)
        assert tpv["speed"] == pytest.approx(22.4 * KNOT, abs=1e-3)
        assert tpv["track"] == pytest.approx(84.4, abs=1e-4)
    # the gpsd processes are gone after the context
    with pytest.raises(OSError):
        read_reports("127.0.0.1", gf.port, until=lambda rs: True, timeout=1)


def test_gpsfake_paces_sentences_by_cycle(tmp_path, gpsfake):
    """``-c`` sleeps after every sentence: with 2 sentences per epoch, TPVs of successive
    epochs arrive about 2 * cycle apart."""
    log = write_log(tmp_path / "fix.nmea")
    cycle = 0.2
    with gpsfake(log, cycle=cycle) as gf:
        reports = read_reports(
            gf.host, gf.port, timeout=20,
            until=lambda rs: any(r.get("time") == epochs()[-1]["time"]
                                 for r in _tpvs_with_fix(rs)))
    # gpsd sends a TPV when a sentence completes an update; after the first epoch it has
    # learned which sentence ends the cycle (here GGA) and sends one TPV per epoch, so the last
    # TPV of each time stamp is the one paced by the log
    last_rx: dict[str, float] = {}
    for r in _tpvs_with_fix(reports):
        last_rx[r["time"]] = r["_t_rx"]
    times = [last_rx[e["time"]] for e in epochs()]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert len(gaps) == N_EPOCHS - 1
    for gap in gaps:
        assert gap == pytest.approx(2 * cycle, abs=0.1)


@pytest.mark.uml
@pytest.mark.slow
def test_gpsfake_inside_uml(tmp_path, uml):
    """The same replay inside User-Mode Linux (own loopback), driven by gpsfake_shell()."""
    write_log(tmp_path / "fix.nmea")
    # The client starts first and connects the moment gpsd listens: gpsfake feeds the log as
    # soon as its device is added, and a client that starts after it (python3 takes seconds
    # in UML on a loaded host) missed the first epoch once in CI.
    client = (
        "import json, socket, sys, time\n"
        "give_up = time.monotonic() + 60\n"
        "while True:\n"
        "    try: s = socket.create_connection(('127.0.0.1', 2947), 5); break\n"
        "    except OSError:\n"
        "        if time.monotonic() > give_up: raise\n"
        "        time.sleep(0.01)\n"
        "s.sendall(b'?WATCH={\"enable\":true,\"json\":true}\\n')\n"
        "s.settimeout(0.5); buf = b''; end = time.monotonic() + 20; out = []\n"
        "while time.monotonic() < end and not any(r.get('time', '').endswith('35:23.000Z') "
        "and r.get('mode') == 3 for r in out):\n"
        "    try: chunk = s.recv(65536)\n"
        "    except socket.timeout: continue\n"
        "    buf += chunk; *lines, buf = buf.split(b'\\n')\n"
        "    out += [json.loads(l) for l in lines if l.strip()]\n"
        "open('reports.json', 'w').write(json.dumps(out))\n"
    )
    (tmp_path / "client.py").write_text(client)
    script = ("python3 client.py &\nCLIENT=$!\n" + gpsfake_shell("fix.nmea", port=2947, cycle=0.05)
              + "wait $CLIENT\n")
    uml(script, outdir=tmp_path, timeout=180).check()
    reports = json.loads((tmp_path / "reports.json").read_text())
    by_time = {r["time"]: r for r in _tpvs_with_fix(reports)}
    assert sorted(by_time) == [e["time"] for e in epochs()]
    for e in epochs():
        assert by_time[e["time"]]["lat"] == pytest.approx(e["lat"], abs=1e-9)
        assert by_time[e["time"]]["lon"] == pytest.approx(e["lon"], abs=1e-9)
