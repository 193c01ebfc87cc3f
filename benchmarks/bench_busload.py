"""navd's CPU at full bus load (navd issue 5): a 1 Mbit/s bus carries about 8,700 frames/s.

The traffic: navd's two inputs (STEERING 0x120, WHEEL_SPEEDS 0x1A0, from the simulated
``paper`` drive, repeated) at 100 Hz each, the rest frames on other ids, for ``--seconds`` s
(default 60) at ``--rate`` frames/s in total (default 8,700). navd's CPU is utime+stime of its
process (``/proc/PID/stat``) over the run, as a share of one core; "lost" compares the frames
the sender sent with the frames navd counted in its final status (``frames_in`` of the
pipeline as printed in the status line is not used: the MCAP log's received-frame count is).

* ``vcan``: inside User-Mode Linux, ``navd run`` on vcan0 with its MCAP log (as deployed, on
  UML's tmpfs). The traffic: canplayer plays a candump file written beforehand onto vcan1, and
  the kernel's CAN gateway (can-gw, two ``cangw`` rules) forwards every frame to vcan0 and the
  other-id frames a second time (ids OR 0x40). A sender inside UML pays a trap to the host per
  frame: Python sustains about 3,400 frames/s, canplayer 6,600-7,300, short of a full bus;
  through the gateway canplayer plays 4,446/s and vcan0 carries the 8,700 (the rate printed is
  the gateway's own count of frames it forwarded). navd's kernel filter passes it only its
  inputs. Lost = input frames played - input frames in navd's ``/can/rx``;
* ``virtual``: the same workload on python-can's virtual bus on the host, ``navd.daemon.Daemon``
  in a thread of this process (its CPU is this process's minus the sender's, measured alone).
  The virtual bus has no kernel filter: navd's python-can filters all 8,700 frames/s in
  Python, where on SocketCAN the kernel hands it only its ~200 input frames/s.
  ``--profile``: the daemon's thread under cProfile (virtual), ``strace -c -f`` attached to
  ``navd run`` during the play (vcan: inside UML the system calls are the cost; cProfile's
  start-up of navd did not finish in 6 min there); the CPU figures then include their cost.

Last line: ``cpu_percent_full_load: N.N`` (the median of the ``--runs`` vcan runs when they
ran, else the virtual bus's).

    python benchmarks/bench_busload.py [--seconds S] [--rate N] [--only virtual|vcan] [--runs N] [--profile]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

REPO = Path(__file__).resolve().parents[1]
REFERENCE_CAR = REPO / "config" / "examples" / "reference-car.yaml"
INPUT_IDS = (0x120, 0x1A0)


def traffic(rate: float) -> tuple[list[can.Message], int]:
    """One second of traffic: 96 STEERING + 96 WHEEL_SPEEDS frames (from the sim, in order: 96
    is a multiple of the 4-bit counter's 16, so the repeated second keeps the counters valid)
    and ``rate - 192`` frames on other ids, interleaved evenly. Returns (frames, inputs/s)."""
    from navd.sim import simulate

    sim = simulate("paper", seed=0)
    inputs = [m for m in sim.can_frames if m.arbitration_id in INPUT_IDS][2000:2192]
    n_other = max(0, int(rate) - len(inputs))
    others = [can.Message(arbitration_id=0x300 + (i % 64), data=bytes([i & 0xFF] * 8), is_extended_id=False)
              for i in range(n_other)]
    out = []
    step = (n_other + len(inputs)) / max(1, len(inputs))
    k = 0
    for i in range(n_other + len(inputs)):
        if k < len(inputs) and i >= k * step:
            out.append(inputs[k])
            k += 1
        elif others:
            out.append(others.pop())
    return out, len(inputs)


def send(bus: can.BusABC, second: list[can.Message], seconds: float, rate: float) -> tuple[int, int, float]:
    """Send ``second`` repeatedly at ``rate`` frames/s for ``seconds``; (sent, inputs sent, s)."""
    sent = inputs = 0
    t0 = time.perf_counter()
    period = 1.0 / rate
    n_total = int(seconds * rate)
    for i in range(n_total):
        m = second[i % len(second)]
        target = t0 + i * period
        now = time.perf_counter()
        if target > now + 0.002:
            time.sleep(target - now)
        try:
            bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False), timeout=0.1)
        except can.CanError:
            continue
        sent += 1
        inputs += m.arbitration_id in INPUT_IDS
    return sent, inputs, time.perf_counter() - t0


def cpu_of(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def config_file(tmp: Path, interface: str, channel: str) -> Path:
    import yaml

    p = tmp / "navd.yaml"
    p.write_text(yaml.safe_dump({"car": str(REFERENCE_CAR), "can": {"interface": interface, "channel": channel},
                                 "gnss": {"sources": []}, "log": {"dir": str(tmp / "log")},
                                 "state_dir": str(tmp / "state")}))
    return p


def write_candump(path: Path, second: list[can.Message], seconds: float) -> tuple[int, int]:
    """``second`` repeated for ``seconds`` at its even spacing, as a candump -L file for
    canplayer; (frames, input frames)."""
    n = int(round(seconds * len(second)))
    inputs = 0
    with open(path, "w") as f:
        for i in range(n):
            m = second[i % len(second)]
            inputs += m.arbitration_id in INPUT_IDS
            f.write(f"({1000.0 + i / len(second):.6f}) vcan1 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n")
    return n, inputs


def rcvlist_count(iface: str = "vcan0") -> int:
    """Receive filters on ``iface`` (/proc/net/can): navd listens when its own appear."""
    n = 0
    for name in ("rcvlist_all", "rcvlist_fil", "rcvlist_sff", "rcvlist_eff"):
        try:
            n += sum(1 for ln in Path("/proc/net/can", name).read_text().splitlines() if ln.strip().startswith(iface))
        except OSError:
            pass
    return n


def inside_uml(play: Path, out: Path, profile: bool = False) -> None:
    from navd.mcaplog.reader import iter_can_frames

    cfg_path = config_file(Path("/tmp"), "socketcan", "vcan0")
    base = rcvlist_count()
    navd = subprocess.Popen([sys.executable, "-m", "navd", "run", "--config", str(cfg_path),
                             "--status-every", "1"], stdout=open(out / "navd-stdout.txt", "w"),
                            stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120  # python + numba's cache under UML's slow syscalls
    while rcvlist_count() <= base and navd.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    if rcvlist_count() <= base:
        raise SystemExit(f"bench_busload: navd did not open vcan0 (exit {navd.poll()}), see navd-stdout.txt")
    time.sleep(1.0)
    tracer = None
    if profile:
        tracer = subprocess.Popen(["strace", "-c", "-f", "-o", str(out / "strace.txt"), "-p", str(navd.pid)])
        time.sleep(1.0)
    # canplayer plays onto vcan1; the kernel's CAN gateway forwards every frame to vcan0 and the
    # other-id traffic (0x300-0x33F) a second time as 0x340-0x37F (see bench_vcan)
    for rule in (["-A", "-s", "vcan1", "-d", "vcan0", "-e"],
                 ["-A", "-s", "vcan1", "-d", "vcan0", "-e", "-f", "300:C00007C0", "-m", "OR:I:40.0.0000000000000000"]):
        subprocess.run(["cangw", *rule], check=True)
    c0, t0 = cpu_of(navd.pid), time.monotonic()
    player = subprocess.run(["canplayer", "-I", str(play), "vcan1=vcan1"], capture_output=True, text=True)
    wall = time.monotonic() - t0
    rules = subprocess.run(["cangw", "-L"], capture_output=True, text=True).stdout
    handled = sum(int(m) for m in re.findall(r"# (\d+) handled", rules))
    if tracer is not None:
        tracer.send_signal(2)  # SIGINT: strace detaches and writes its summary
        tracer.wait(timeout=60)
    time.sleep(0.5)
    c1 = cpu_of(navd.pid)
    navd.terminate()
    rc = navd.wait(timeout=30)
    got = sum(1 for p in sorted(Path("/tmp/log").glob("*.mcap")) for fr in iter_can_frames(p)
              if fr["id"] in INPUT_IDS)
    (out / "busload.json").write_text(json.dumps({"wall_s": wall, "cpu_s": c1 - c0, "rc": rc, "vcan0_frames": handled,
                                                  "cangw": rules[-500:],
                                                  "inputs_in_log": got, "canplayer_rc": player.returncode,
                                                  "canplayer_stderr": player.stderr[-500:]}))


def bench_vcan(seconds: float, rate: float, profile: bool = False) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    from harness.uml import run_in_uml

    with tempfile.TemporaryDirectory(prefix="navd-bench-") as d:
        out = Path(d)
        # canplayer in UML, one write (a trap to the host) per frame, sustains 6,600-7,300
        # frames/s, short of a full bus; the kernel's CAN gateway (can-gw) doubles the other-id
        # traffic on its way to vcan0, so vcan0 carries the inputs once and the rest twice:
        # 192 + 2 x (play - 192) = rate
        n_in = 192
        second, _ = traffic(n_in + (rate - n_in) / 2)
        sent, inputs = write_candump(out / "load.log", second, seconds)
        script = (f"exec {shlex.quote(sys.executable)} {shlex.quote(str(Path(__file__).resolve()))} "
                  f"--in-uml {shlex.quote(str(out))}{' --profile' if profile else ''}\n")
        run_in_uml(script, outdir=out, timeout=240 + 3 * seconds, vcan=("vcan0", "vcan1"),
                   extra_modules=("net/can/can-gw.ko",)).check()
        if profile:
            print((out / "strace.txt").read_text())
        res = json.loads((out / "busload.json").read_text())
        res.update(sent=sent, inputs=inputs)
        res["navd_stdout_tail"] = (out / "navd-stdout.txt").read_text().splitlines()[-3:]
        return res


def bench_virtual(seconds: float, rate: float, profile: bool = False) -> dict:
    from navd.config import load_config
    from navd.daemon import Daemon

    second, _ = traffic(rate)
    with tempfile.TemporaryDirectory() as d:
        # the sender alone first: its CPU is taken off the process's total below
        tx = can.Bus(interface="virtual", channel="navd-bench-load-alone")
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        send(tx, second, min(10.0, seconds), rate)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        tx.shutdown()
        sender_per_s = ((r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)) / min(10.0, seconds)
        cfg = load_config(config_file(Path(d), "virtual", "navd-bench-load"))
        daemon = Daemon(cfg, logging_enabled=False, quiet=True)
        prof = None
        if profile:
            import cProfile

            prof = cProfile.Profile()
            th = threading.Thread(target=prof.runcall, args=(daemon.run,), daemon=True)
        else:
            th = threading.Thread(target=daemon.run, daemon=True)
        th.start()
        time.sleep(2.0)
        tx = can.Bus(interface="virtual", channel="navd-bench-load")
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        sent, inputs, wall = send(tx, second, seconds, rate)
        time.sleep(0.5)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        frames_in = daemon.pipeline.frames_in if daemon.pipeline is not None else None
        daemon.request_stop("bench done")
        th.join(timeout=10)
        tx.shutdown()
    if prof is not None:
        import pstats

        pstats.Stats(prof).sort_stats("tottime").print_stats(18)
    total = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    return {"sent": sent, "inputs": inputs, "wall_s": wall, "cpu_s": total - sender_per_s * wall,
            "frames_in": frames_in}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=8700.0, help="frames/s in total (default 8700)")
    ap.add_argument("--only", choices=("virtual", "vcan"))
    ap.add_argument("--profile", action="store_true", help="cProfile navd's thread (virtual bus)")
    ap.add_argument("--runs", type=int, default=1, help="vcan runs; the headline is their median (default 1)")
    ap.add_argument("--in-uml", metavar="OUTDIR", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.in_uml:
        inside_uml(Path(a.in_uml) / "load.log", Path(a.in_uml), a.profile)
        return 0
    headline = None
    if a.only in (None, "virtual"):
        r = bench_virtual(a.seconds, a.rate, a.profile)
        pct = 100 * r["cpu_s"] / r["wall_s"]
        print(f"virtual bus (host, in-process): sent {r['sent']} frames in {r['wall_s']:.1f} s "
              f"({r['sent'] / r['wall_s']:.0f}/s, {r['inputs']} inputs); navd counted {r['frames_in']} "
              f"(inputs lost {r['inputs'] - (r['frames_in'] or 0)}: navd's bus filter passes only its input ids); navd CPU {pct:.1f} % of one core")
        headline = pct
    if a.only in (None, "vcan"):
        pcts = []
        for _ in range(a.runs):
            r = bench_vcan(a.seconds, a.rate, a.profile)
            pct = 100 * r["cpu_s"] / r["wall_s"]
            pcts.append(pct)
        print(f"vcan0 in UML (canplayer on vcan1 -> can-gw -> vcan0, navd with its log): vcan0 carried "
              f"{r['vcan0_frames'] / r['wall_s']:.0f} frames/s of {a.rate:.0f} asked ({r['vcan0_frames']} in "
              f"{r['wall_s']:.1f} s by the gateway's count; canplayer {r['sent'] / r['wall_s']:.0f}/s), "
              f"{r['inputs']} inputs; navd received "
              f"{r['inputs_in_log']} (lost {r['inputs'] - r['inputs_in_log']}); navd CPU {pct:.1f} % of one "
              f"core; navd exit {r['rc']}, canplayer exit {r['canplayer_rc']} {r['canplayer_stderr']!r}; "
              f"last status: {r['navd_stdout_tail'][-1:]}")
        # UML's CPU accounting is by 10 ms ticks and the host is shared: 2 s samples of one run
        # ranged 6-14 %, whole 60 s runs 8.1-9.2 %
        headline = statistics.median(pcts)
        if a.runs > 1:
            print(f"vcan0 runs: {', '.join(f'{p:.1f}' for p in pcts)} % -> median {headline:.1f} %")
    print(f"cpu_percent_full_load: {headline:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
