"""``navd review``: facts against a known truth, the report's sections and plots, a real browser.

* A synthetic log written with ``NavLog`` (exact truth: speed ramp, alert times, a GNSS gap, a
  rejected and a gated fix): every fact to its tolerance, the text summary, a log cut short by a
  kill, a log without GNSS. Seconds.
* The simulated ``paper`` drive through the real ``Pipeline`` (slow: ~15 s): duration within
  0.1 s, distance within 1 %, speed range, one SKID at the simulated lock-up; the report has
  every section with one <img> per plot; headless Chromium renders it with the plots visible.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from navd.estimator.inputs import GnssFix
from navd.log import NavLog
from navd.analysis.review import SECTIONS, load, render_html, slip_threshold_deg, summarize_drive, summary_text, write_report

T0 = 1_780_315_200.0
CHROMIUM = "/usr/bin/chromium"
N_PLOTS = sum(1 for s in SECTIONS if s[2] is not None)


# ------------------------------------------------------------------ a log with an exact truth
def speed_at(t: float) -> float:
    """The synthetic car's speed (m/s) t s after T0: 2 m/s rising 1 m/s^2 to 12 m/s at 10 s, then
    12 m/s."""
    return 2.0 + min(t, 10.0)


def true_distance(t_end: float) -> float:
    a = min(t_end, 10.0)
    return 2.0 * a + a * a / 2 + 12.0 * max(t_end - 10.0, 0.0)


def write_synthetic(path: Path, *, gnss: bool = True, seconds: float = 20.0) -> Path:
    """States at 50 Hz on a circle of radius 100 m; fixes at 10 Hz with none in [8, 11) s; fix
    at 12.0 s rejected by sanity, the one at 13.0 s gated; SLIP_FRONT from 5.0 to 7.0 s, SKID
    raised at 15.0 s and never cleared; a status each second."""
    log = NavLog(path, config_files={"config.yaml": b"filter: {}\n"}, metadata={"car": "synthetic"},
                 chunk_s=0.5)
    n = int(seconds * 50) + 1
    s = 0.0
    for i in range(n):
        t = i / 50
        if i:
            s += 0.5 * (speed_at(t) + speed_at(t - 0.02)) * 0.02
        th = s / 100.0
        log.state({"t": T0 + t, "x": 100 * math.sin(th), "y": 100 * (1 - math.cos(th)), "lat": 51.75 + 1e-5 * t,
                   "lon": -1.25, "heading": th, "course": th, "speed": speed_at(t), "yaw_rate": speed_at(t) / 100,
                   "R": 0.316, "R_rel": 1.0, "C_af": 9e4, "C_ar": 1e5, "F_yf": 0.0, "F_yr": 0.0,
                   "alpha_f": math.radians(5.0) if 5 <= t < 7 else 0.01, "alpha_r": 0.0, "std_x": 1.0,
                   "std_y": 1.0, "std_heading": 0.01, "std_speed": 0.1, "wheel_locked": t >= 15})
        if gnss and i % 5 == 0 and not (8.0 <= t < 11.0):
            log.gnss_fix(GnssFix(t=T0 + t, lat=51.75 + 1e-5 * t, lon=-1.25, alt=60.0, std_east=1.5, std_north=2.0,
                                 speed=speed_at(t), course=th, mode=3, source="nmea"))
            if abs(t - 12.0) < 1e-9:
                log.diagnostics(T0 + t, {"kind": "gnss_rejected", "reason": "jump", "source": "nmea"})
            else:
                gated = abs(t - 13.0) < 1e-9
                log.diagnostics(T0 + t, {"kind": "gnss_pos", "verdict": "gated" if gated else "accepted",
                                         "nis": 40.0 if gated else 1.0, "gate": 18.4,
                                         "innovation": [9.0 if gated else 0.5, -0.5],
                                         "innovation_std": [1.5, 1.5]})
        if abs(t - 5.0) < 1e-9:
            log.alert(T0 + t, "SLIP_FRONT", True, 2, "alpha_f 5.0 deg")
        if abs(t - 7.0) < 1e-9:
            log.alert(T0 + t, "SLIP_FRONT", False, 0)
        if abs(t - 15.0) < 1e-9:
            log.alert(T0 + t, "SKID", True, 3, "wheel locked")
        if i % 50 == 0:
            log.status(T0 + t, {"inputs": {"steering": True, "wheel_speeds": t >= 1.0},
                                "rejected_by_message": {"STEERING": {"ok": 50 * i // 50, "checksum": 2}},
                                "fixes_rejected": 1 if t >= 12 else 0, "gate_rejections": 1 if t >= 13 else 0})
    log.close()
    return path


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("review") / "synthetic.mcap")


def test_facts_of_a_synthetic_drive(synthetic):
    f = summarize_drive(load(synthetic))
    assert f.complete and f.car == "synthetic"
    assert f.duration_s == pytest.approx(20.0, abs=1e-6)
    assert f.distance_m == pytest.approx(true_distance(20.0), rel=1e-4)
    assert (f.speed_min, f.speed_max) == (pytest.approx(2.0), pytest.approx(12.0))
    assert [(a.name, a.t_on, a.t_off, a.level) for a in f.alerts] == [
        ("SLIP_FRONT", pytest.approx(5.0), pytest.approx(7.0), 2), ("SKID", pytest.approx(15.0), None, 3)]
    assert f.alerts[1].duration(f.duration_s) == pytest.approx(5.0)
    # fixes at 7.9 s then 11.0 s: one outage of 3.1 s
    assert len(f.outages) == 1
    assert f.outages[0] == (pytest.approx(7.9), pytest.approx(11.0))
    assert f.n_fixes == 201 - 30 and f.fix_rate_hz == pytest.approx(170 / 20.0)
    assert f.fix_std_median_m == pytest.approx(2.5)  # hypot(1.5, 2.0)
    assert (f.fixes_rejected, f.fixes_gated) == (1, 1)
    inn = f.innovations["gnss_pos"]
    assert inn["n"] == 170 and inn["gated"] == 1
    assert inn["outside_2sigma_pct"] == pytest.approx(100 / 340)  # 9.0 > 2 x 1.5 once, of 340 components
    assert f.inputs_valid_pct["steering"] == 100.0
    assert f.inputs_valid_pct["wheel_speeds"] == pytest.approx(100 * 20 / 21)
    assert f.validity["STEERING"] == {"ok": 1000, "checksum": 2}
    assert f.counts["/nav/state"] == 1001 and f.counts["/gnss/input"] == 171


def test_summary_text_is_greppable(synthetic):
    text = summary_text(summarize_drive(load(synthetic)))
    lines = text.splitlines()
    get = {ln.split("  ")[0]: ln for ln in lines}
    assert get["duration"].split()[-2:] == ["20.00", "s"]
    assert get["distance"].split()[-2:] == [f"{true_distance(20.0):.1f}", "m"]
    assert "speed min/mean/max" in get and "/ 12.00 m/s" in get["speed min/mean/max"]
    slip = next(ln for ln in lines if ln.startswith("SLIP_FRONT"))
    assert slip.split() == ["SLIP_FRONT", "5.00", "7.00", "2.00", "2"]
    skid = next(ln for ln in lines if ln.startswith("SKID"))
    assert skid.split()[:3] == ["SKID", "15.00", "active"]
    assert next(ln for ln in lines if ln.startswith("outage")).split() == ["outage", "7.90", "11.00", "3.10"]
    # aligned: every fact's value starts in the same column
    facts = lines[1:lines.index("")]
    col = {len(ln) - len(ln[ln.index("  "):].lstrip()) for ln in facts}
    assert len(col) == 1


def test_cli_summary_and_report(synthetic, tmp_path, capsys):
    from navd.cli import main

    assert main(["review", str(synthetic), "--summary"]) == 0
    out = capsys.readouterr().out
    assert "SLIP_FRONT" in out and "20.00 s" in out
    report = tmp_path / "r.html"
    assert main(["review", str(synthetic), "--out", str(report)]) == 0
    assert report.read_text().count("<img ") == N_PLOTS
    assert main(["review", str(tmp_path / "missing.mcap"), "--summary"]) == 74  # EX_IOERR, error: ...
    assert "missing.mcap" in capsys.readouterr().err


def test_report_sections_and_images(synthetic):
    doc = render_html(load(synthetic))
    for sid, _, _ in SECTIONS:
        assert f"<section id='{sid}'>" in doc
    assert doc.count("<img ") == N_PLOTS == 9
    assert doc.count("src='data:image/png;base64,") == N_PLOTS
    assert "/tmp" not in doc.split("<h1>")[1].split("</h1>")[0]  # the title is the file name


@pytest.mark.parametrize("files, want", [
    ({"config/navd.yaml": b"alerts:\n  slip_deg: 6.5\n", "car/car.yaml": b"alerts:\n  slip_deg: 1.0\n"}, 6.5),
    ({"navd.yaml": b"alerts: {slip_deg: 3}\n", "car.dbc": b"VERSION \"\"\n"}, 3.0),
    # the daemon's bare names: the metadata's config_name says which YAML is the config
    ({"car.yaml": b"alerts: {slip_deg: 1.0}\n", "config.yaml": b"alerts: {slip_deg: 5.5}\n"}, 5.5),
    ({"config/navd.yaml": b"alerts: {min_speed: 2.0}\n"}, 4.0),  # not configured: the default
    ({"config/navd.yaml": b"alerts: [\n"}, 4.0),  # unreadable: the default, not a crash
    ({}, 4.0),
])
def test_slip_lines_are_the_logs_configured_threshold(tmp_path, files, want):
    path = tmp_path / "cfg.mcap"
    name = "config.yaml" if "config.yaml" in files else None
    log = NavLog(path, config_files=files or None, metadata={"car": "synthetic"}, config_name=name)
    log.state({"t": T0, "x": 0.0, "y": 0.0, "alpha_f": 0.0, "alpha_r": 0.0})
    log.close()
    assert slip_threshold_deg(load(path)) == want


def test_log_cut_short_by_a_kill(synthetic, tmp_path):
    data = synthetic.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a torn chunk and no summary or footer
    d = load(cut)
    f = summarize_drive(d)
    assert not f.complete and f.stop_reason
    # chunks of 0.5 s: what is left is a whole prefix of the drive
    assert 3.0 < f.duration_s < 19.5
    assert f.distance_m == pytest.approx(true_distance(f.duration_s), rel=0.02)
    doc = render_html(d, f)
    assert "cut short" in doc and doc.count("<img ") >= 8


def test_log_without_gnss(tmp_path):
    path = write_synthetic(tmp_path / "nognss.mcap", gnss=False, seconds=6.0)
    d = load(path)
    f = summarize_drive(d)
    assert f.n_fixes == 0 and f.outages == [(0.0, pytest.approx(6.0))]
    assert f.distance_m == pytest.approx(true_distance(6.0), rel=1e-4)
    doc = render_html(d, f)
    # no GNSS plot and no innovations plot; every other plot is there
    assert doc.count("<img ") == N_PLOTS - 2
    assert "No data for this plot in this log (no GNSS)" in doc


# ------------------------------------------------------------------ the simulated drive
def write_sim_log(path: Path, scenario: str = "paper", seed: int = 0):
    """Run ``navd.sim.simulate(scenario)`` through the Pipeline (CAN + NMEA as they arrive),
    logging with NavLog as the daemon does. Returns the SimResult."""
    from navd.analysis.evaluate import _frame, reference_config
    from navd.gnss.nmea import NmeaParser
    from navd.app.pipeline import Pipeline
    from navd.sim import simulate

    sim = simulate(scenario, seed=seed)
    cfg = reference_config()
    log = NavLog(path, config_files=cfg.source_files, metadata={"car": cfg.car.name})
    pipe = Pipeline(cfg, frame=_frame(sim), gnss_expected=True)
    parser = NmeaParser(uere_m=cfg.gnss.uere_m, default_std_m=cfg.gnss.default_std_m, source="nmea")
    frames, lines = sim.can_frames, [(float(t), ln) for t, ln in sim.nmea]
    i = j = 0
    while i < len(frames) or j < len(lines):
        if j >= len(lines) or (i < len(frames) and frames[i].timestamp <= lines[j][0]):
            out = pipe.on_frame(frames[i])
            log.write((("can_rx", (frames[i],)), *out.records))  # the frame, then its step's records
            i += 1
        else:
            t, line = lines[j]
            j += 1
            for fix in parser.feed_line(line, t):
                log.write(pipe.on_fix(fix, line, t_now=t).records)
    log.close()
    return sim


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    path = tmp_path_factory.mktemp("paper") / "paper.mcap"
    sim = write_sim_log(path)
    return path, sim


@pytest.mark.slow
def test_paper_drive_facts_against_the_simulator(paper):
    path, sim = paper
    tr = sim.truth
    d = load(path)
    assert d.skipped == {}  # every message the real pipeline writes is one the review can use
    f = summarize_drive(d)
    assert f.duration_s == pytest.approx(tr["t"][-1] - tr["t"][0], abs=0.1)
    true_dist = float(np.trapezoid(tr["speed"], tr["t"]))
    assert f.distance_m == pytest.approx(true_dist, rel=0.01)
    assert f.speed_max == pytest.approx(float(tr["speed"].max()), abs=0.5)
    assert f.speed_min == pytest.approx(0.0, abs=0.3)
    lock = next(e for e in sim.events if e["kind"] == "front_lock")
    skids = [a for a in f.alerts if a.name == "SKID"]
    assert len(skids) == 1
    lag = skids[0].t_on - (lock["t_start"] - load(path).t_first)  # report times: s since the log's start
    assert 0.0 <= lag < 0.5
    assert f.n_fixes == len([1 for _, ln in sim.nmea if ln.startswith("$GPGGA")])
    assert f.outages == [] and f.fixes_rejected == 0


@pytest.mark.slow
def test_paper_report_in_headless_chromium(paper, tmp_path):
    from PIL import Image

    path, _ = paper
    report = write_report(load(path), tmp_path / "paper.html")
    doc = report.read_text()
    assert doc.count("<img ") == N_PLOTS
    assert os.access(CHROMIUM, os.X_OK), f"{CHROMIUM} is missing: ./dev setup installs it"
    shot = tmp_path / "shot.png"
    profile = tempfile.mkdtemp(prefix="navd-chromium-")
    try:
        subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                        "--disable-background-networking", "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={profile}", f"--screenshot={shot}", "--window-size=1280,4000",
                        report.resolve().as_uri()], check=True, timeout=120, capture_output=True)
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    im = Image.open(shot).convert("RGB")
    assert im.size == (1280, 4000)
    px = np.asarray(im)
    # the page is mostly white; the plots bring many colours (lines, antialiasing, fills)
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 500
    # in every 800 px band (each holds at least one plot) the plots' colours are there
    for y in range(800, 4000, 800):
        band = px[y - 800:y]
        coloured = np.abs(band.astype(int) - band.mean(axis=2, keepdims=True)).max(axis=2) > 40
        assert coloured.mean() > 0.002, f"no coloured plot between y={y - 800} and {y}"
