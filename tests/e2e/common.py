"""Host side of the end-to-end tests: prepare a drive (log slice, NMEA, config, spec), run
``drive.py`` inside UML, and read back what navd put on vcan0.

Clocks: the simulator's logs are stamped on their own clock (UTC 2026-06-01 12:00 + t);
canplayer re-stamps frames to "now" keeping their spacing. ``Capture.offset`` is the median of
(candump receive time - log time) over the played input frames, so ``t_rx - offset`` is a
navd frame's time on the log's (and truth's) clock.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import yaml

E2E = Path(__file__).resolve().parent
REPO = E2E.parent.parent
REFERENCE_CAR = REPO / "config" / "examples" / "reference-car.yaml"
TOYOTA_CAR = REPO / "config" / "examples" / "toyota-rav4.yaml"


def navd_argv(config: Path, extra: tuple[str, ...] = ()) -> list[str]:
    """``navd run`` as the test runs it inside UML: the running Python's ``-m navd`` (the repo's
    .venv under ./dev test; navd is installed editable there). ``$NAVD_E2E_RUN`` (a shell-split
    command line) replaces ``python -m navd run`` to test another build of the daemon."""
    head = shlex.split(os.environ.get("NAVD_E2E_RUN", "")) or [sys.executable, "-m", "navd", "run"]
    return [*head, "--config", str(config), "--channel", "vcan0", "--quiet", *extra]


def write_config(path: Path, car: Path, **overrides) -> Path:
    """A test config: ``car:`` the profile's path, then the given sections."""
    doc = {"car": str(car), **overrides}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def read_candump(path: Path) -> list[can.Message]:
    """Every frame of a candump ``-L`` file (python-can's reader for that format)."""
    return list(can.CanutilsLogReader(str(path)))


def slice_log(frames: list[can.Message], t0: float, t1: float, channel: str = "vcan0") -> str:
    """candump -L text of the frames with t0 <= timestamp < t1 (log clock)."""
    lines = []
    for m in frames:
        if t0 <= m.timestamp < t1:
            lines.append(f"({m.timestamp:.6f}) {channel} {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}")
    return "\n".join(lines) + "\n"


def write_played(sim, run: Path, t_from: float, t_to: float) -> tuple[list[can.Message], float, float]:
    """The simulated frames from ``t_from`` to ``t_to`` s into the drive, written as
    ``run/play.log`` for canplayer; returns (those frames, lo, hi) with lo, hi on the log clock."""
    t0 = sim.truth["t"][0]
    lo, hi = t0 + t_from, t0 + t_to
    played = [m for m in sim.can_frames if lo <= m.timestamp < hi]
    (run / "play.log").write_text(slice_log(played, lo, hi))
    return played, lo, hi


def run_drive(uml, outdir: Path, spec: dict, timeout: float = 300):
    """Write ``spec.json`` and run drive.py inside one UML boot; returns (UmlResult, result
    dict). The boot and the script must succeed. With ``spec["gateway"]`` the run has vcan1 and
    can-gw too."""
    extra = {"vcan": ("vcan0", "vcan1"), "extra_modules": ("net/can/can-gw.ko",)} \
        if spec.get("gateway") else {}
    return _run(uml, outdir, spec, timeout, extra)


#: a drive runs again, once, when the host left UML less than this much CPU (cores, mean over
#: canplayer's play; UML needs about 0.4 for a simulated drive): navd's real-time figures (its
#: lag, its state rate, an alert's timing on the bus) would then measure the host, not navd
STARVED_BELOW_CORES = 1.0


def _run(uml, outdir: Path, spec: dict, timeout: float, extra: dict):
    from harness.uml import host_cpu_share

    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    spec = dict(spec, outdir=str(outdir))
    (outdir / "spec.json").write_text(json.dumps(spec))
    script = f"exec {shlex.quote(sys.executable)} {shlex.quote(str(E2E / 'drive.py'))} " \
             f"{shlex.quote(str(outdir / 'spec.json'))}\n"
    inputs = set(outdir.iterdir())
    for attempt in (1, 2):
        r = uml(script, outdir=outdir, timeout=timeout, **extra)
        r.check()
        res = json.loads((outdir / "result.json").read_text())
        res["host"] = host_cpu_share(outdir / "uml-host-cpu.jsonl", res["t_start"], res["t_player_end"])
        print(f"{outdir}: {host_text(res)}")
        if res["host"]["free_for_uml"] >= STARVED_BELOW_CORES or attempt == 2:
            res["starved_runs"] = attempt - 1
            return r, res
        # the starved run's files go aside (kept for a look); its inputs stay for the next
        keep = outdir / f"starved-{attempt}"
        keep.mkdir()
        for p in set(outdir.iterdir()) - inputs - {keep}:
            p.rename(keep / p.name)
        print(f"{outdir}: the host left UML under {STARVED_BELOW_CORES} core: the drive runs "
              f"once more (the starved run's files are in {keep})")


def host_text(res: dict) -> str:
    """What the host gave UML during the drive (``res["host"]``, from ``_run``), in one line."""
    h = res["host"]
    again = " (the drive's second run: the host starved the first)" if res.get("starved_runs") else ""
    return (f"during the play UML used {h['uml']:.2f} core; the host's other processes "
            f"{h['others']:.2f}, steal {h['steal']:.2f} of {h['ncores']} cores: "
            f"{h['free_for_uml']:.2f} free for UML{again}")


@dataclass
class Capture:
    """navd's frames from a candump capture, decoded (CRC checked) and put on the log clock."""

    frames: list[can.Message]
    input_ids: set[int]
    navd_ids: dict[str, int]
    offset: float  # s: candump time - log time of the played inputs
    decoded: dict[str, list] = field(default_factory=dict)  # message name -> [(t_log, values)]
    crc_errors: int = 0
    counter_errors: int = 0
    foreign: dict[int, int] = field(default_factory=dict)  # ids neither played nor navd's

    def series(self, name: str, key: str) -> tuple[np.ndarray, np.ndarray]:
        rows = self.decoded.get(name, [])
        return (np.array([t for t, _ in rows]), np.array([v[key] for _, v in rows]))


def capture(candump: Path, played: list[can.Message], output_cfg) -> Capture:
    """Decode a candump capture. ``played``: the frames canplayer played (log clock), in order;
    ``output_cfg``: navd's ``OutputConfig`` (ids, DBC)."""
    from navd.io.can.encoder import NavdDecoder
    from navd.errors import ChecksumError

    frames = read_candump(candump)
    navd_ids = dict(output_cfg.frame_ids)
    by_id = set(navd_ids.values())
    input_ids = {m.arbitration_id for m in played}
    # the played frames come back in order: match the first ones by (id, data) to get the offset
    rx_in = [m for m in frames if m.arbitration_id in input_ids and m.arbitration_id not in by_id]
    diffs = []
    j = 0
    for m in rx_in[:2000]:
        while j < len(played) and (played[j].arbitration_id != m.arbitration_id
                                   or bytes(played[j].data) != bytes(m.data)):
            j += 1
        if j >= len(played):
            break
        diffs.append(m.timestamp - played[j].timestamp)
        j += 1
    if not diffs:
        raise AssertionError(f"{candump}: none of the played frames was captured")
    # canplayer sends late, never early: the smallest gaps are the truest (the median is robust
    # to the odd scheduling stall of UML)
    offset = float(np.percentile(diffs, 10))
    cap = Capture(frames, input_ids, navd_ids, offset)
    dec = NavdDecoder(output_cfg)
    for m in frames:
        fid = m.arbitration_id
        if fid in by_id:
            try:
                f = dec.decode(m)
            except ChecksumError:
                cap.crc_errors += 1
                continue
            if f is not None:
                cap.decoded.setdefault(f.name, []).append((m.timestamp - offset, f.values))
        elif fid not in input_ids:
            cap.foreign[fid] = cap.foreign.get(fid, 0) + 1
    cap.counter_errors = dec.counter_errors
    return cap


def alert_edges(cap: Capture, name: str) -> list[tuple[float, bool]]:
    """(log time, active) at every change of alert ``name`` in NAVD_ALERTS, first frame included."""
    edges = []
    last = None
    for t, v in cap.decoded.get("NAVD_ALERTS", []):
        a = bool(v[name])
        if a != last:
            edges.append((t, a))
            last = a
    return edges


def position_errors(cap: Capture, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """(log time, |estimate - truth| in m) for every NAVD_POS_LOCAL frame in the truth's span."""
    t, x = cap.series("NAVD_POS_LOCAL", "X")
    _, y = cap.series("NAVD_POS_LOCAL", "Y")
    sel = (t >= truth["t"][0]) & (t <= truth["t"][-1])
    t, x, y = t[sel], x[sel], y[sel]
    tx = np.interp(t, truth["t"], truth["x"])
    ty = np.interp(t, truth["t"], truth["y"])
    return t, np.hypot(x - tx, y - ty)


def sim_files(scenario: str, outdir: Path, seed: int = 0):
    """simulate + write into ``outdir``; returns the SimResult."""
    from navd.sim import simulate, write

    r = simulate(scenario, seed=seed)
    write(r, outdir)
    return r


def nmea_schedule(sim, t0: float, t1: float) -> list[list]:
    """[[t_emit, sentence]] of the simulated receiver between t0 and t1 (log clock)."""
    return [[float(t), s] for t, s in sim.nmea if t0 <= t < t1]


def origin_of(sim) -> dict:
    lat, lon = sim.origin[0], sim.origin[1]
    alt = sim.origin[2] if len(sim.origin) > 2 else 0.0
    return {"lat": float(lat), "lon": float(lon), "alt": float(alt)}


def fmt(x: float) -> str:
    return "nan" if x is None or not math.isfinite(x) else f"{x:.3f}"


@dataclass
class LoggedStates:
    """navd's own record of its estimate (/nav/state of its MCAP log): ``t`` the state's time
    of validity on navd's clock (the receive stamp of the input it was computed from)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray


def logged_states(log_dir: Path) -> LoggedStates:
    """/nav/state of every MCAP file in ``log_dir`` (file order)."""
    from navd.log.reader import read_log

    t, x, y = [], [], []
    files = sorted(Path(log_dir).glob("*.mcap"))
    if not files:
        raise AssertionError(f"{log_dir}: navd wrote no MCAP log")
    for p in files:
        for _, _, m in read_log(p, topics=("/nav/state",)):
            t.append(m["t"])
            x.append(m["x"])
            y.append(m["y"])
    return LoggedStates(np.array(t), np.array(x), np.array(y))


def state_latency(cap: Capture, logged: LoggedStates) -> np.ndarray:
    """s from each state's time of validity (navd's log) to its NAVD_POS_LOCAL frame on the
    bus (candump). Frames are paired in order by their X/Y (0.01 m resolution); a logged
    state with no frame (not sent: link down) is skipped."""
    rows = cap.decoded.get("NAVD_POS_LOCAL", [])
    out = []
    j = 0
    for t_rx, v in rows:
        while j < len(logged.t) and (abs(logged.x[j] - v["X"]) > 0.006 or abs(logged.y[j] - v["Y"]) > 0.006):
            j += 1
        if j >= len(logged.t):
            break
        out.append(t_rx + cap.offset - logged.t[j])  # both on the bus clock
        j += 1
    return np.array(out)


def logged_errors(logged: LoggedStates, offset: float, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """(log time, |estimate - truth| m) of navd's logged states at their time of validity;
    ``offset``: ``Capture.offset`` (bus clock - log clock)."""
    t = logged.t - offset
    sel = (t >= truth["t"][0]) & (t <= truth["t"][-1])
    t, x, y = t[sel], logged.x[sel], logged.y[sel]
    return t, np.hypot(x - np.interp(t, truth["t"], truth["x"]), y - np.interp(t, truth["t"], truth["y"]))


def read_topic(log_dir: Path, topic: str) -> list[dict]:
    """Every message of ``topic`` in the MCAP files of ``log_dir`` (file order); /can/rx and
    /can/tx batches are expanded to one dict per frame."""
    from navd.log.reader import expand_can, read_log

    files = sorted(Path(log_dir).glob("*.mcap"))
    if not files:
        raise AssertionError(f"{log_dir}: navd wrote no MCAP log")
    out: list[dict] = []
    for p in files:
        for _, _, m in read_log(p, topics=(topic,)):
            out.extend(expand_can(m) if topic.startswith("/can/") else [m])
    return out


def nmea_file_schedule(path: Path, latency_s: float) -> list[list]:
    """[[t_emit, sentence]] of a recorded NMEA file: each sentence goes out ``latency_s`` after
    its own UTC time (the epoch time of hhmmss.ss on the date of the file's first RMC; a file
    of one drive that does not cross midnight). Sentences without a time are dropped."""
    import datetime as dt

    lines = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip().startswith("$")]
    date = None
    for ln in lines:
        f = ln.split(",")
        if f[0].endswith("RMC") and len(f) > 9 and len(f[9]) == 6:
            d = f[9]
            date = dt.datetime(2000 + int(d[4:6]), int(d[2:4]), int(d[0:2]), tzinfo=dt.timezone.utc)
            break
    if date is None:
        raise AssertionError(f"{path}: no RMC sentence with a date")
    out = []
    for ln in lines:
        f = ln.split(",")
        hms = f[1] if len(f) > 1 else ""
        if len(hms) < 6:
            continue
        t = date.timestamp() + int(hms[0:2]) * 3600 + int(hms[2:4]) * 60 + float(hms[4:])
        out.append([t + float(latency_s), ln])
    out.sort(key=lambda r: r[0])  # stable: GGA before RMC of the same fix
    return out
