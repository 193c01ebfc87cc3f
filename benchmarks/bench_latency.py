"""Latency from an input frame to the state frame computed from it (navd issue 5).

The reference car's STEERING and WHEEL_SPEEDS frames of the simulated ``paper`` drive are sent
at their own 100 Hz spacing; navd's state goes out at 50 Hz, each NAVD_MOTION computed from the
input frame just before it (inputs are 5 ms apart, far more than the latency). Latency = receive
time of NAVD_MOTION - send time of the last input frame sent before it, taken two ways (see
``measure``): at this script's receiving thread (the goal's figure and the headline), and by the
frame's bus time stamp (what a bus analyser would see, without the receiver's own wake-up).

Two buses:

* ``virtual``: python-can's in-process virtual bus, ``navd.app.daemon.Daemon`` in a thread of this
  process (no kernel);
* ``vcan``: a real vcan0 inside User-Mode Linux, ``navd run`` as its own process, this script
  re-run inside UML as the sender/receiver (python-can socketcan). UML system calls are slow
  (about 4,000 frames/s): this is an upper bound of what a real kernel gives.

Each bus runs navd twice, side by side: without its log (``--no-log``) and with its MCAP log, as
deployed (the daemon sends an output step's frames before it logs the step). The receiver takes
NAVD_MOTION alone, through a receive filter (see ``measure``); on vcan a third run, with the log,
has it take every frame, as it did before, to show the receiver's own share, and a fourth has
the receiver in a process of its own instead of a thread beside the sender
(``measure_rx_process``), to show what sharing the sender's interpreter costs. Prints p50/p99
(ms) of each; the headline (last line) is the vcan figure with the log, the real kernel path as
deployed: ``latency_p99_ms: N``. ``--only virtual`` skips UML.

``NAVD_NO_MMSG=1`` in the environment reaches ``navd run`` in UML (a frame per system call).

``--profile`` attaches ``strace -c -f`` to ``navd run`` inside UML while the frames are sent
and prints its system calls (count, time): inside UML they are where the time goes (cProfile's
start-up of navd there did not finish in 6 min). The latencies then include strace's cost.

    python benchmarks/bench_latency.py [--seconds S] [--only virtual|vcan] [--profile]
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
REFERENCE_CAR = REPO / "config" / "examples" / "reference-car.yaml"
INPUT_IDS = (0x120, 0x1A0)


def input_frames(seconds: float) -> list[can.Message]:
    from navd.sim import simulate

    sim = simulate("paper", seed=0)
    t0 = sim.can_frames[0].timestamp
    return [m for m in sim.can_frames if m.arbitration_id in INPUT_IDS and m.timestamp - t0 < seconds]


def measure(bus: can.BusABC, frames: list[can.Message], motion_id: int,
            every_frame: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Send ``frames`` at their spacing on ``bus`` and take navd's NAVD_MOTION frames from it.

    Returns two latency arrays (s), each NAVD_MOTION against the last input sent before it:
    ``rx``, as this script's receiving thread sees it (perf_counter at ``recv``'s return), and
    ``bus``, the frame's own bus time stamp (virtual: ``time.time()`` in navd's ``send``;
    socketcan: the kernel's receive stamp) against ``time.time()`` just before the input's
    ``send``: what a bus analyser sees, without this script's own wake-up (in-process, the
    receiving thread waits for the GIL while navd writes its log).

    One bus sends and receives: a second, send-only bus would be one more listener that navd's
    every frame is copied to (python-can's virtual bus deep-copies a frame for each; the
    kernel queues it to each socket), a cost of the test rig's, not of navd's.

    The receiver takes NAVD_MOTION alone (a receive filter, in the kernel on SocketCAN), as a
    consumer of navd's state would: NAVD_MOTION is the 4th of an output step's 7 state frames,
    and a receiver of all of them first reads the 3 before it, each a ``select``, a ``recvmsg``
    and an ``ioctl`` in python-can, in the thread that then stamps NAVD_MOTION's arrival.
    ``every_frame`` takes every frame, to show what that costs."""
    if not every_frame:
        bus.set_filters([{"can_id": motion_id, "can_mask": 0x7FF, "extended": False}])
    try:
        return _measure(bus, frames, motion_id)
    finally:
        bus.set_filters(None)


def _measure(bus: can.BusABC, frames: list[can.Message], motion_id: int) -> tuple[np.ndarray, np.ndarray]:
    got: list[float] = []
    got_wall: list[float] = []
    done = threading.Event()
    th = threading.Thread(target=_receive, args=(bus, motion_id, got, got_wall, lambda: not done.is_set()),
                          daemon=True)
    th.start()
    sent, sent_wall = _send_all(bus, frames)
    time.sleep(0.3)
    done.set()
    th.join()
    return _after(sent, got), _after(sent_wall, got_wall)


def _receive(bus: can.BusABC, motion_id: int, got: list[float], got_wall: list[float],
             keep_on: Callable[[], bool]) -> None:
    """While ``keep_on()``: each NAVD_MOTION's perf_counter at ``recv``'s return into ``got``,
    its bus time stamp into ``got_wall``."""
    while keep_on():
        m = bus.recv(timeout=0.1)
        if m is not None and m.arbitration_id == motion_id:
            got.append(time.perf_counter())
            got_wall.append(m.timestamp)


def _send_all(bus: can.BusABC, frames: list[can.Message]) -> tuple[list[float], list[float]]:
    """Send ``frames`` at their own spacing; returns the perf_counter and wall times taken just
    before each send."""
    sent: list[float] = []
    sent_wall: list[float] = []
    t_start = time.perf_counter() + 0.1
    t_log0 = frames[0].timestamp
    for m in frames:
        delay = t_start + (m.timestamp - t_log0) - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        msg = can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False)
        sent.append(time.perf_counter())
        sent_wall.append(time.time())
        bus.send(msg)
    return sent, sent_wall


def measure_rx_process(bus: can.BusABC, frames: list[can.Message], motion_id: int, out: Path,
                       channel: str) -> tuple[np.ndarray, np.ndarray]:
    """``measure``, with the receiver in a process of its own (``--rx-only``), as a consumer of
    navd's state would be, instead of a thread that shares this sender's interpreter lock.
    ``time.perf_counter`` is CLOCK_MONOTONIC, one clock for both processes. This process's
    socket then takes only frames of id 0, which nobody sends: it reads none of navd's."""
    rx_json = out / "rx-process.json"
    ready = rx_json.with_suffix(".ready")
    ready.unlink(missing_ok=True)
    seconds = frames[-1].timestamp - frames[0].timestamp + 1.0
    rx = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--rx-only", str(rx_json),
                           "--channel", channel, "--motion-id", str(motion_id), "--seconds", str(seconds)])
    deadline = time.monotonic() + 60
    while not ready.exists():
        if rx.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"bench_latency: the receiving process did not start (exit {rx.poll()})")
        time.sleep(0.05)
    bus.set_filters([{"can_id": 0, "can_mask": 0x7FF, "extended": False}])
    try:
        sent, sent_wall = _send_all(bus, frames)
    finally:
        bus.set_filters(None)
    if rx.wait(timeout=seconds + 60) != 0:
        raise SystemExit(f"bench_latency: the receiving process exited {rx.returncode}")
    got = json.loads(rx_json.read_text())
    return _after(sent, got["rx"]), _after(sent_wall, got["bus"])


def rx_only(out_json: Path, channel: str, motion_id: int, seconds: float) -> None:
    """The receiving process of ``measure_rx_process``: NAVD_MOTION alone (a kernel filter),
    stamped at ``recv``'s return, for ``seconds`` after it is ready."""
    bus = can.Bus(interface="socketcan", channel=channel)
    bus.set_filters([{"can_id": motion_id, "can_mask": 0x7FF, "extended": False}])
    while bus.recv(timeout=0.05) is not None:
        pass  # frames from before the run
    got: list[float] = []
    got_wall: list[float] = []
    out_json.with_suffix(".ready").touch()
    deadline = time.perf_counter() + seconds + 0.5
    _receive(bus, motion_id, got, got_wall, lambda: time.perf_counter() < deadline)
    bus.shutdown()
    out_json.write_text(json.dumps({"rx": got, "bus": got_wall}))


def _after(sent: list[float], got: list[float]) -> np.ndarray:
    """Each time of ``got`` minus the last of ``sent`` before it (times on one clock)."""
    s = np.array(sent)
    lat = []
    for t in got:
        k = np.searchsorted(s, t) - 1
        if k >= 0:
            lat.append(t - s[k])
    return np.array(lat)


def config_file(tmp: Path, interface: str, channel: str) -> Path:
    import yaml

    p = tmp / "navd.yaml"
    p.write_text(yaml.safe_dump({"car": str(REFERENCE_CAR), "can": {"interface": interface, "channel": channel},
                                 "gnss": {"sources": []}, "log": {"dir": str(tmp / "log")},
                                 "state_dir": str(tmp / "state")}))
    return p


def bench_virtual(seconds: float, with_log: bool) -> tuple[np.ndarray, np.ndarray]:
    from navd.config import load_config
    from navd.app.daemon import Daemon

    with tempfile.TemporaryDirectory() as d:
        cfg = load_config(config_file(Path(d), "virtual", "navd-bench-latency"))
        daemon = Daemon(cfg, logging_enabled=with_log, quiet=True)
        th = threading.Thread(target=daemon.run, daemon=True)
        th.start()
        bus = can.Bus(interface="virtual", channel="navd-bench-latency")
        time.sleep(2.0)  # the daemon opens its bus (and numba's cache loads)
        try:
            lat = measure(bus, input_frames(seconds), cfg.output.frame_ids["NAVD_MOTION"])
        finally:
            daemon.request_stop("bench done")
            th.join(timeout=10)
            bus.shutdown()
    return lat


def inside_uml(seconds: float, out: Path, profile: bool = False) -> None:
    """Runs inside UML: navd run as a process on vcan0, this process sends and receives."""
    from navd.config import load_config

    cfg_path = config_file(Path("/tmp"), "socketcan", "vcan0")
    cfg = load_config(cfg_path)
    bus = can.Bus(interface="socketcan", channel="vcan0")
    res = {}
    for mode in ("log", "no-log", "log-every-frame", "log-rx-process"):
        res[mode] = one_navd(cfg_path, cfg, bus, seconds, out, profile and mode == "log",
                             ["--no-log"] if mode == "no-log" else [], every_frame=mode == "log-every-frame",
                             rx_process=mode == "log-rx-process")
    (out / "latency.json").write_text(json.dumps(res))


def one_navd(cfg_path, cfg, bus, seconds: float, out: Path, profile: bool, extra: list[str],
             every_frame: bool = False, rx_process: bool = False) -> dict:
    """Start ``navd run`` (with ``extra`` options), measure (``rx_process``: the receiver in a
    process of its own, ``measure_rx_process``), stop it."""
    while bus.recv(timeout=0.2) is not None:
        pass  # an earlier navd's frames: its status must not pass for this one's
    navd = subprocess.Popen([sys.executable, "-m", "navd", "run", "--config", str(cfg_path), "--quiet", *extra])
    # navd is listening when a NAVD_STATUS shows up (it sends one a second even without inputs)
    deadline = time.monotonic() + 90
    status_id = cfg.output.frame_ids["NAVD_STATUS"]
    while time.monotonic() < deadline:
        m = bus.recv(timeout=0.5)
        if m is not None and m.arbitration_id == status_id:
            break
    tracer = None
    if profile:
        tracer = subprocess.Popen(["strace", "-c", "-f", "-o", str(out / "strace.txt"), "-p", str(navd.pid)])
        time.sleep(1.0)
    motion_id = cfg.output.frame_ids["NAVD_MOTION"]
    if rx_process:
        lat, lat_bus = measure_rx_process(bus, input_frames(seconds), motion_id, out, cfg.can.channel)
    else:
        lat, lat_bus = measure(bus, input_frames(seconds), motion_id, every_frame)
    if tracer is not None:
        tracer.send_signal(2)  # SIGINT: strace detaches and writes its summary
        tracer.wait(timeout=60)
    navd.terminate()
    navd.wait(timeout=30)
    return {"lat": lat.tolist(), "lat_bus": lat_bus.tolist(), "rc": navd.returncode}


def bench_vcan(seconds: float, profile: bool = False) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    sys.path.insert(0, str(REPO / "tests"))
    from harness.uml import host_knobs, run_in_uml, user_numba_cache, warm_numba_cache, with_numba_cache

    with tempfile.TemporaryDirectory(prefix="navd-bench-") as d:
        out = Path(d)
        # navd's kernels compiled for UML once, kept across runs (see warm_numba_cache)
        cache = user_numba_cache()
        warm_numba_cache(cache, outdir=out / "warm")
        script = (f"exec {shlex.quote(sys.executable)} {shlex.quote(str(Path(__file__).resolve()))} "
                  f"--in-uml {shlex.quote(str(out))} --seconds {seconds}{' --profile' if profile else ''}\n")
        r = run_in_uml(script, outdir=out, timeout=240 + 4 * seconds, **with_numba_cache(cache, host_knobs()))
        r.check()
        if profile:
            print((out / "strace.txt").read_text())
        res = json.loads((out / "latency.json").read_text())
        for mode, v in res.items():
            if v["rc"] != 0:
                raise SystemExit(f"bench_latency: navd run ({mode}) exited {v['rc']} in UML")
        return {mode: (np.array(v["lat"]), np.array(v["lat_bus"])) for mode, v in res.items()}


def report(name: str, lats: tuple[np.ndarray, np.ndarray]) -> None:
    rx, bus = (v * 1e3 for v in lats)
    print(f"{name}: {len(rx)} state frames, latency p50 {np.percentile(rx, 50):.3f} ms, "
          f"p99 {np.percentile(rx, 99):.3f} ms, max {rx.max():.3f} ms at the receiver; "
          f"bus-stamped p50 {np.percentile(bus, 50):.3f} ms, p99 {np.percentile(bus, 99):.3f} ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="s of the drive to send (default 20)")
    ap.add_argument("--only", choices=("virtual", "vcan"))
    ap.add_argument("--profile", action="store_true", help="strace -c navd run inside UML (with its log)")
    ap.add_argument("--in-uml", metavar="OUTDIR", help=argparse.SUPPRESS)
    ap.add_argument("--rx-only", metavar="JSON", help=argparse.SUPPRESS)
    ap.add_argument("--channel", default="vcan0", help=argparse.SUPPRESS)
    ap.add_argument("--motion-id", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.rx_only:
        rx_only(Path(a.rx_only), a.channel, a.motion_id, a.seconds)
        return 0
    if a.in_uml:
        inside_uml(a.seconds, Path(a.in_uml), a.profile)
        return 0
    headline = None
    if a.only in (None, "virtual"):
        for with_log in (False, True):
            lat = bench_virtual(a.seconds, with_log)
            report(f"python-can virtual bus, in-process, {'with its MCAP log' if with_log else 'no log'}", lat)
        headline = lat
    if a.only in (None, "vcan"):
        res = bench_vcan(a.seconds, a.profile)
        report("vcan0 in User-Mode Linux, navd run as a process, no log", res["no-log"])
        report("vcan0 in User-Mode Linux, navd run as a process, with its MCAP log, the receiver "
               "taking every frame (not only NAVD_MOTION)", res["log-every-frame"])
        report("vcan0 in User-Mode Linux, navd run as a process, with its MCAP log, the receiver "
               "in a process of its own", res["log-rx-process"])
        report("vcan0 in User-Mode Linux, navd run as a process, with its MCAP log", res["log"])
        headline = res["log"]
    print(f"latency_p99_ms: {np.percentile(headline[0] * 1e3, 99):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
