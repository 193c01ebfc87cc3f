"""``navd demo``: the daemon on a virtual bus fed by a simulated drive (or the RAV4 log).

Everything runs in one process, with the same ``navd.app.daemon.Daemon`` that ``navd run`` uses
in the main thread, because this machine (and most laptops) has no SocketCAN:

* a player thread puts the drive's CAN frames on a python-can ``virtual`` channel at
  ``--speed`` x real time, re-stamped onto the demo's clock (now at the start of the drive);
* a second thread writes the receiver's NMEA sentences, paced the same way, into a FIFO read by
  an ordinary ``nmea`` GNSS source; the NMEA keeps its recorded UTC times, so navd's GNSS clock
  (``navd.gnss.clock``) maps them onto the bus's clock, as for a canplayer + gpsfake replay;
* at ``--speed`` other than 1 the demo's clock runs that much faster than the wall clock and
  navd uses it for everything (frame stamps, ticks, GNSS arrivals), so it sees the drive at
  its own pace.

At the end it prints where the MCAP log is and, for a simulated drive, a comparison with the
simulator's truth (read back from that log): mean position error, SKID alert vs the lock-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
RAV4_DIR = REPO.parent / "shared" / "data" / "comma2k19-rav4"
RAV4_NMEA_LATENCY_S = 0.1  # s: the RAV4's u-blox sentences arrive this long after their UTC


class ScaledClock:
    """``t0 + speed * (monotonic() - m0)``: UTC epoch seconds that run ``speed`` times fast."""

    def __init__(self, speed: float = 1.0, start_in: float = 0.0):
        # the clock reads the wall clock ``start_in`` s from now at that instant, less before
        # (navd builds its pipeline and opens its sources meanwhile)
        self.speed = float(speed)
        self._base = time.time() + start_in
        self.m0 = time.monotonic() + start_in
        #: the clock's reading when the drive starts (``start_drive`` sets it once navd is up)
        self.t0 = self._base

    def __call__(self) -> float:
        return self._base + self.speed * (time.monotonic() - self.m0)

    def start_drive(self, in_s: float) -> None:
        """The drive starts ``in_s`` real seconds from now; the clock itself runs on."""
        self.t0 = self() + self.speed * in_s

    def wait_until(self, t: float, stop: threading.Event) -> bool:
        """Sleep until the clock reads ``t``; False if ``stop`` was set meanwhile."""
        delay = (t - self()) / self.speed
        if delay > 0.0005:
            return not stop.wait(delay)
        return not stop.is_set()


class CanPlayer(threading.Thread):
    """Plays ``frames`` (can.Message, drive clock, drive starting at ``drive_t0``) onto a
    virtual ``channel``, stamped ``clock.t0 + (frame time - drive_t0)``."""

    def __init__(self, frames, drive_t0: float, channel: str, clock: ScaledClock):
        super().__init__(name="navd-demo-can", daemon=True)
        self.frames, self.drive_t0, self.channel, self.clock = frames, drive_t0, channel, clock
        self.stop_event = threading.Event()
        self.sent = 0
        self.done = threading.Event()

    def run(self) -> None:
        import can

        bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        try:
            for m in self.frames:
                t = self.clock.t0 + (m.timestamp - self.drive_t0)
                if not self.clock.wait_until(t, self.stop_event):
                    break
                bus.send(can.Message(timestamp=t, arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                                     data=m.data, dlc=m.dlc))
                self.sent += 1
        finally:
            bus.shutdown()
            self.done.set()


class NmeaPlayer(threading.Thread):
    """Writes ``lines`` [(emission time on the drive clock, sentence)] into the FIFO ``path``."""

    def __init__(self, lines, drive_t0: float, path: str, clock: ScaledClock):
        super().__init__(name="navd-demo-nmea", daemon=True)
        self.lines, self.drive_t0, self.path, self.clock = lines, drive_t0, path, clock
        self.stop_event = threading.Event()
        self.written = 0

    def run(self) -> None:
        try:
            # blocks until the nmea source has the FIFO open for reading
            fd = os.open(self.path, os.O_WRONLY)
        except OSError:
            return
        try:
            for t_emit, line in self.lines:
                if not self.clock.wait_until(self.clock.t0 + (float(t_emit) - self.drive_t0), self.stop_event):
                    break
                os.write(fd, line.encode("ascii", "replace") + b"\r\n")
                self.written += 1
        except OSError:
            pass  # the reader went away: the demo is ending
        finally:
            os.close(fd)


def _rav4_drive():
    """(config path, CAN frames of can0, [(t_emit, sentence)], t0) of the RAV4 drive."""
    import can

    if not (RAV4_DIR / "can.log").is_file():
        from navd.errors import ConfigError

        raise ConfigError(f"the RAV4 drive is not there: {RAV4_DIR}", key="--rav4")

    frames = [m for m in can.LogReader(str(RAV4_DIR / "can.log")) if m.channel in ("can0", None)]
    t0 = frames[0].timestamp
    midnight = math.floor(t0 / 86400.0) * 86400.0
    lines = []
    for raw in (RAV4_DIR / "gnss_ublox.nmea").read_text(errors="replace").splitlines():
        raw = raw.strip()
        f = raw.split(",")
        if not raw.startswith("$") or len(f) < 2 or len(f[1]) < 6:
            if lines:
                lines.append((lines[-1][0], raw))  # untimed: goes out with the previous one
            continue
        try:
            tod = int(f[1][0:2]) * 3600 + int(f[1][2:4]) * 60 + float(f[1][4:])
        except ValueError:
            continue
        t = midnight + tod
        if t < t0 - 43200:
            t += 86400.0
        lines.append((t + RAV4_NMEA_LATENCY_S, raw))
    lines.sort(key=lambda x: x[0])
    return REPO / "config" / "examples" / "toyota-rav4.yaml", frames, lines, t0


def _demo_config(cfg_path: Path, fifo: str, channel: str, sim: Any, out: Path) -> Any:
    """The demo's configuration: ``cfg_path``'s, on the virtual ``channel``, GNSS from ``fifo``,
    the log and state in ``out``, and the simulator's origin (its x, y compare with the truth)."""
    from navd.config import GnssSourceConfig, OriginConfig, load_config

    cfg = load_config(cfg_path)
    gnss = dataclasses.replace(cfg.gnss, sources=(GnssSourceConfig(type="nmea", path=Path(fifo)),))
    if sim is not None:
        gnss = dataclasses.replace(gnss, origin=OriginConfig(lat=sim.origin[0], lon=sim.origin[1],
                                                             alt=sim.origin[2] if len(sim.origin) > 2 else 0.0))
    return dataclasses.replace(cfg, can=dataclasses.replace(cfg.can, interface="virtual", channel=channel),
                               gnss=gnss, log=dataclasses.replace(cfg.log, dir=out), state_dir=out / "state")


def _sim_drive(scenario: str, seed: int, sim: Any, stream: Any) -> tuple[Any, list, list]:
    """The simulated drive (``sim``, or ``scenario`` simulated now): it, its frames, its NMEA lines."""
    from navd.sim import simulate

    if sim is None:
        print(f"simulating '{scenario}' (seed {seed}) ...", file=stream, flush=True)
        sim = simulate(scenario, seed=seed)
    return sim, sim.can_frames, [(float(t), s) for t, s in sim.nmea]


def _start_players(daemon: Any, clock: Any, can_player: Any, nmea_player: Any, quit_start: threading.Event) -> None:
    """The players, started once the daemon's bus is open (or never, and the drive ends)."""
    deadline = time.monotonic() + 60.0
    while not daemon.ready_sent and daemon.stop_reason is None and time.monotonic() < deadline:
        if quit_start.wait(0.01):
            return
    if daemon.ready_sent and not quit_start.is_set():
        # the drive starts now (a short margin for the players' threads), not at a time
        # fixed before navd was up: frames and sentences then come at their own pace from
        # the first, where a late start sent the first ones in a burst and the GNSS clock,
        # which maps fix times by their least delay, took the burst's delays for its own
        clock.start_drive(0.05)
        can_player.start()
        nmea_player.start()
    else:
        can_player.done.set()  # nothing will play: let _stop_at_end finish


def _stop_at_end(daemon: Any, can_player: Any, frames: list) -> None:
    """Once the drive is played, let navd take in what is still queued on the bus (it may be
    behind on a busy machine): all the frames its filters pass, or no progress for 3 s; then stop."""
    can_player.done.wait()
    wanted = daemon.pipeline.decoder.frame_ids.values()
    expected = sum(1 for m in frames if m.arbitration_id in wanted)
    last, still = -1, 0
    while still < 30 and daemon.pipeline.frames_in < expected:
        time.sleep(0.1)
        n = daemon.pipeline.frames_in
        still = still + 1 if n == last else 0
        last = n
    time.sleep(0.2)
    daemon.request_stop("end of drive")


def run_demo(*, scenario: str = "paper", rav4: bool = False, speed: float = 1.0, out: str | os.PathLike = "out/demo",
             seed: int = 0, quiet: bool = False, status_every: float | None = None, stream=None,
             channel: str | None = None, sim=None) -> dict:
    """Run the demo; returns {log_files, states, alerts, sim, t0, drive_t0, mean_err_m, skid_t,
    lock_t (s from the drive's start), daemon}. channel: the virtual channel (default: one
    named after the process); sim: an already simulated ``SimResult`` to play."""
    from navd.app.daemon import Daemon

    stream = stream if stream is not None else sys.stdout
    out = Path(out).resolve()
    if rav4:
        sim = None
        cfg_path, frames, lines, drive_t0 = _rav4_drive()
        duration = frames[-1].timestamp - drive_t0
    else:
        sim, frames, lines = _sim_drive(scenario, seed, sim, stream)
        scenario, drive_t0 = sim.scenario, sim.t0
        cfg_path = REPO / "config" / "examples" / "reference-car.yaml"
        duration = float(sim.truth["t"][-1] - sim.t0)

    tmp = tempfile.mkdtemp(prefix="navd-demo-")
    fifo = os.path.join(tmp, "gnss.nmea")
    os.mkfifo(fifo)
    channel = channel or f"navd-demo-{os.getpid()}"
    cfg = _demo_config(cfg_path, fifo, channel, sim, out)
    clock = ScaledClock(speed, start_in=0.2)
    daemon = Daemon(cfg, clock=clock, bus_kwargs={"preserve_timestamps": True}, quiet=quiet, time_scale=speed,
                    status_every=status_every if status_every is not None else max(0.1, 1.0 / speed),
                    out=stream, max_seconds=duration / speed + 30.0)
    can_player = CanPlayer(frames, drive_t0, channel, clock)
    nmea_player = NmeaPlayer(lines, drive_t0, fifo, clock)

    print(f"playing {'the RAV4 drive' if rav4 else scenario} ({duration:.0f} s) at {speed:g}x on virtual "
          f"channel {channel}; navd's config: {cfg_path.relative_to(REPO)}", file=stream, flush=True)
    if threading.current_thread() is threading.main_thread():
        daemon.install_signal_handlers()
    # the daemon builds its pipeline and sources and opens its bus first; the players start
    # once the bus is open (a frame sent on a virtual channel before then reaches nobody: at
    # 20x real time a slow start-up lost the drive's first seconds)
    quit_start = threading.Event()
    threading.Thread(target=_stop_at_end, args=(daemon, can_player, frames), daemon=True).start()
    threading.Thread(target=_start_players, args=(daemon, clock, can_player, nmea_player, quit_start),
                     name="navd-demo-start", daemon=True).start()
    try:
        daemon.run()
    finally:
        quit_start.set()
        can_player.stop_event.set()
        nmea_player.stop_event.set()
        try:
            os.unlink(fifo)
            os.rmdir(tmp)
        except OSError:
            pass
    res = {"daemon": daemon, "log_files": list(daemon.navlog.files) if daemon.navlog else [],
           "t0": clock.t0, "drive_t0": drive_t0, "sim": sim, "frames_sent": can_player.sent,
           "nmea_written": nmea_player.written}
    res.update(_compare(res))
    _report(res, stream)
    return res


def _compare(res: dict) -> dict:
    """Read the states and alerts back from the log; compare with the truth if simulated."""
    import numpy as np

    from navd.log import read_log

    states, alerts = [], []
    for p in res["log_files"]:
        for topic, _, m in read_log(p, topics=("/nav/state", "/nav/alerts")):
            (states if topic == "/nav/state" else alerts).append(m)
    out = {"states": states, "alerts": alerts, "mean_err_m": math.nan, "skid_t": None, "lock_t": None}
    sim = res["sim"]
    shift = res["t0"] - res["drive_t0"]  # demo clock - drive clock
    skid = [a for a in alerts if a.get("name") == "SKID" and a.get("active")]
    if skid:
        out["skid_t"] = float(skid[0]["t"]) - shift - res["drive_t0"]
    if sim is None or not states:
        return out
    tr = sim.truth
    t = np.array([s["t"] for s in states], dtype=float) - shift
    x = np.array([np.nan if s["x"] is None else s["x"] for s in states], dtype=float)
    y = np.array([np.nan if s["y"] is None else s["y"] for s in states], dtype=float)
    fixes = [f for f in sim.nmea_valid] if sim.nmea_valid else []
    t_first = float(fixes[0]) if fixes else float(tr["t"][0])
    sel = (t >= t_first + 2.0) & (t <= tr["t"][-1]) & np.isfinite(x)
    err = np.hypot(x[sel] - np.interp(t[sel], tr["t"], tr["x"]), y[sel] - np.interp(t[sel], tr["t"], tr["y"]))
    out["mean_err_m"] = float(np.mean(err)) if err.size else math.nan
    out["p95_err_m"] = float(np.percentile(err, 95)) if err.size else math.nan
    out["n_compared"] = int(err.size)
    locks = [e for e in sim.events if e.get("kind", "").endswith("lock")]
    if locks:
        out["lock_t"] = float(locks[0]["t_start"]) - res["drive_t0"]
    return out


def _report(res: dict, stream) -> None:
    print("", file=stream)
    files = res["log_files"]
    print("MCAP log: " + (", ".join(str(p) for p in files) if files else "none"), file=stream)
    print(f"played {res['frames_sent']} CAN frames and {res['nmea_written']} NMEA sentences; "
          f"{len(res['states'])} states logged", file=stream)
    if res["sim"] is not None:
        print(f"position error vs the simulator's truth: mean {res['mean_err_m']:.2f} m, "
              f"p95 {res.get('p95_err_m', math.nan):.2f} m over {res.get('n_compared', 0)} states", file=stream)
        if res["lock_t"] is not None:
            skid = f"{res['skid_t']:.2f} s" if res["skid_t"] is not None else "never"
            lag = f" ({res['skid_t'] - res['lock_t']:+.2f} s)" if res["skid_t"] is not None else ""
            print(f"wheel lock-up at {res['lock_t']:.2f} s; SKID alert at {skid}{lag}", file=stream)
    print("look inside: navd review / Foxglove Studio on the MCAP file", file=stream)


def _run(args: argparse.Namespace) -> int:
    run_demo(scenario=args.scenario, rav4=args.rav4, speed=args.speed, out=args.out, quiet=args.quiet)
    return 0


def _scenarios_epilog() -> str:
    from navd.sim.scenarios import SCENARIOS

    return ("scenarios: " + "; ".join(f"{s.name} ({s.duration:.0f} s)" for s in SCENARIOS.values())
            + ". Example: navd demo --speed 10")


def add_subparser(subparsers) -> None:
    # no navd.sim import here (it imports numba): see navd.commands.sim.LazyEpilogFormatter
    from navd.commands.sim import LazyEpilogFormatter, scenario_name

    p = subparsers.add_parser(
        "demo", help="navd on a virtual bus fed by a simulated drive (start here)",
        description="Run the navd daemon (the same code as 'navd run') on a python-can virtual "
                    "bus, fed by a simulated drive of the reference car (or the recorded RAV4 "
                    "drive), with its GNSS as NMEA through a FIFO. Prints the live state and "
                    "alerts, then where the MCAP log is and how far the estimate was from the "
                    "simulator's truth.",
        epilog=_scenarios_epilog, formatter_class=LazyEpilogFormatter)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenario", default="paper", type=scenario_name, metavar="NAME",
                   help="simulated scenario (default paper, 42 s; the others are listed below)")
    g.add_argument("--rav4", action="store_true",
                   help="play the recorded Toyota RAV4 drive (../shared/data/comma2k19-rav4) instead")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="play X times faster than real time (default 1; 10 for a quick look)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="MCAP log directory (default out/demo)")
    p.add_argument("--quiet", action="store_true", help="no live status lines")
    p.set_defaults(func=_run)
