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
  inputs. Lost = input frames played - input frames in navd's ``/can/rx``. Each boot first
  runs a control: a fresh navd with only its inputs played, at the same instants (192
  frames/s); the ratio full load / inputs only is what the bus load itself costs navd, apart
  from what any process pays under UML: each system call traps to the host (the boot measures
  one, ``getppid``, and prints its cost) and is accounted as the caller's utime. navd's CPU
  is counted from ``WARMUP_S`` into each play (its first frames load the compiled kernels);
  ``-v`` prints utime, stime, page faults and the CPU second by second;
* ``virtual``: the same workload on python-can's virtual bus on the host, ``navd.app.daemon.Daemon``
  in a thread of this process, without its log (its CPU is this process's minus the sender's,
  measured alone, counted after ``WARMUP_S`` of traffic). ``--rate 192`` sends only navd's
  inputs: on a native kernel, what navd itself does at full load, where SocketCAN's filter
  hands it only those (python-can's virtual bus deep-copies each frame navd sends, a cost a
  socket does not have).
  The virtual bus has no kernel filter: navd's python-can filters all 8,700 frames/s in
  Python, where on SocketCAN the kernel hands it only its ~200 input frames/s.
  ``--profile``: the daemon's thread under cProfile (virtual), ``strace -c -f`` attached to
  ``navd run`` during the play (vcan: inside UML the system calls are the cost; cProfile's
  start-up of navd did not finish in 6 min there); the CPU figures then include their cost.

``NAVD_NO_MMSG=1`` in the environment reaches ``navd run`` in UML: one system call per frame
sent and received, as before ``navd.io.can.rawio`` batched them (an A/B of the batching).

``--backend aot`` runs it on the kernels ``navd build-kernels`` compiled ahead of time
(``NAVD_NO_NUMBA=1``: numba's code without its JIT), as the systemd unit does where they are
built (numba's JIT cannot run under its ``MemoryDenyWriteExecute=yes``); ``--backend numpy``
on numpy (``NAVD_NO_NUMBA=1 NAVD_NO_AOT=1``), as the unit does where they are not; the
default is numba, as ``navd run`` from a shell with navd's ``fast`` extra installed.

The host counts too (vcan): the harness samples the CPU of the UML boot's processes from the
host (``harness.uml.HostCpuSampler``), and the boot plays the full bus a third time with no
navd. UML's CPU with navd minus without, over the same span of the play, is what navd costs,
the UML kernel's work for its system calls included (a car computer's kernel does that far
cheaper). It does not depend on UML's tick accounting, which gave 13.9-19.2 % for runs the
host counted at 14.1-14.4 %. And the host counts navd's own code apart: UML runs each guest
address space in a host process of its own, the guest's user code natively and its system
calls and faults trapped to UML's kernel process, so the user time of navd's host process
(``harness.uml.busiest_guest_process``: the guest process already there when the play began,
canplayer was not, that ran the most user code) is navd's work as any kernel would see it,
without the kernel's part. Run without navd, the same rule's pick is printed beside it.

Around each vcan run the host's price of waking is measured (``wake_cost``): a fixed piece of
Python, about 20 us, timed back to back and once after each 5 ms sleep. On this shared virtual
machine the second has been 2.5 to 4 times the first, varying from hour to hour; navd, with
a wake-up for each of its 192 input frames/s, pays that price each time. Printed per run, so a
run's CPU can be read beside the host it had.

Last line: ``cpu_percent_full_load: N.N``: the median over the ``--runs`` vcan runs of the
host's count when they ran, else the virtual bus's figure.

    python benchmarks/bench_busload.py [--seconds S] [--rate N] [--only virtual|vcan] [--runs N]
                                       [--backend numba|aot|numpy] [--profile] [-v]
"""

from __future__ import annotations

import argparse
import json
import math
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
#: s into a vcan play before navd's CPU is counted (see play_under_navd)
WARMUP_S = 5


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


def proc_stat(pid: int) -> tuple[float, float, int]:
    """(utime s, stime s, minor page faults) of ``pid`` from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tck = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tck, int(fields[12]) / tck, int(fields[7])


def cpu_of(pid: int) -> float:
    u, s, _ = proc_stat(pid)
    return u + s


def config_file(tmp: Path, interface: str, channel: str, name: str = "navd") -> Path:
    """``tmp/<name>.yaml``: the reference car on ``channel``, no GNSS, its log in ``tmp/<name>-log``."""
    import yaml

    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump({"car": str(REFERENCE_CAR), "can": {"interface": interface, "channel": channel},
                                 "gnss": {"sources": []}, "log": {"dir": str(tmp / f"{name}-log")},
                                 "state_dir": str(tmp / f"{name}-state")}))
    return p


def write_candump(path: Path, second: list[can.Message], seconds: float,
                  only: tuple[int, ...] | None = None) -> tuple[int, int]:
    """``second`` repeated for ``seconds`` at its even spacing, as a candump -L file for
    canplayer; with ``only``, just the frames of those ids, at the same instants; (frames,
    input frames) written."""
    n = int(round(seconds * len(second)))
    written = inputs = 0
    with open(path, "w") as f:
        for i in range(n):
            m = second[i % len(second)]
            if only is not None and m.arbitration_id not in only:
                continue
            written += 1
            inputs += m.arbitration_id in INPUT_IDS
            f.write(f"({1000.0 + i / len(second):.6f}) vcan1 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n")
    return written, inputs


def rcvlist_count(iface: str = "vcan0") -> int:
    """Receive filters on ``iface`` (/proc/net/can): navd listens when its own appear."""
    n = 0
    for name in ("rcvlist_all", "rcvlist_fil", "rcvlist_sff", "rcvlist_eff"):
        try:
            n += sum(1 for ln in Path("/proc/net/can", name).read_text().splitlines() if ln.strip().startswith(iface))
        except OSError:
            pass
    return n


def backend_env(backend: str) -> dict[str, str]:
    """The environment that puts navd's estimator on ``backend``: numba's JIT, the kernels built
    ahead of time (``navd build-kernels``, as the systemd unit runs them: no JIT), or numpy."""
    if backend == "aot":
        from navd.estimator.backends import compiled

        if compiled.load() is None:
            sys.exit("--backend aot: the kernels are not built (or are stale): run navd build-kernels")
    return {"NAVD_NO_NUMBA": "0" if backend == "numba" else "1", "NAVD_NO_AOT": "1" if backend == "numpy" else "0"}


def play_under_navd(play: Path, out: Path, name: str, profile: bool = False, backend: str = "numba") -> dict:
    """Start ``navd run`` on vcan0, play ``play`` onto vcan1 with canplayer (the gateway's rules
    already set), stop navd; its CPU over the play and the input frames its log holds."""
    from navd.log.reader import iter_can_frames

    cfg_path = config_file(Path("/tmp"), "socketcan", "vcan0", name)
    base = rcvlist_count()
    env = {**os.environ, **backend_env(backend)}
    navd = subprocess.Popen([sys.executable, "-m", "navd", "run", "--config", str(cfg_path),
                             "--status-every", "1"], stdout=open(out / f"{name}-stdout.txt", "w"),
                            stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 120  # python + numba's cache under UML's slow syscalls
    while rcvlist_count() <= base and navd.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    if rcvlist_count() <= base:
        raise SystemExit(f"bench_busload: navd did not open vcan0 (exit {navd.poll()}), see {name}-stdout.txt")
    time.sleep(1.0)
    tracer = None
    if profile:
        tracer = subprocess.Popen(["strace", "-c", "-f", "-o", str(out / f"{name}-strace.txt"), "-p", str(navd.pid)])
        time.sleep(1.0)
    before = subprocess.run(["cangw", "-L"], capture_output=True, text=True).stdout
    p0, pw = time.monotonic(), time.time()
    player = subprocess.Popen(["canplayer", "-I", str(play), "vcan1=vcan1"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    # navd's CPU from WARMUP_S into the play: its first frames load the compiled kernels and
    # open the log, a start-up cost and not the load's (plays shorter than that are refused)
    samples = [(0.0, cpu_of(navd.pid))]
    while player.poll() is None:  # 1 s samples: how steady navd's CPU is through the play
        time.sleep(1.0)
        samples.append((time.monotonic() - p0, cpu_of(navd.pid)))
        if len(samples) == 1 + WARMUP_S:
            st0, t0, w0 = proc_stat(navd.pid), time.monotonic(), time.time()
    _, perr = player.communicate()
    t1, w1 = time.monotonic(), time.time()
    st1 = proc_stat(navd.pid)
    wall, play_s = t1 - t0, t1 - p0
    rules = subprocess.run(["cangw", "-L"], capture_output=True, text=True).stdout
    handled = (sum(int(m) for m in re.findall(r"# (\d+) handled", rules))
               - sum(int(m) for m in re.findall(r"# (\d+) handled", before)))
    if tracer is not None:
        tracer.send_signal(2)  # SIGINT: strace detaches and writes its summary
        tracer.wait(timeout=60)
    navd.terminate()
    rc = navd.wait(timeout=30)
    got = sum(1 for p in sorted(Path(f"/tmp/{name}-log").glob("*.mcap")) for fr in iter_can_frames(p)
              if fr["id"] in INPUT_IDS)
    return {"wall_s": wall, "cpu_s": (st1[0] + st1[1]) - (st0[0] + st0[1]), "play_s": play_s, "rc": rc, "vcan0_frames": handled,
            "window": [w0, w1], "play_start": pw,
            "cangw": rules[-500:], "inputs_in_log": got, "canplayer_rc": player.returncode,
            "canplayer_stderr": perr[-500:],
            "utime_s": st1[0] - st0[0], "stime_s": st1[1] - st0[1], "minflt": st1[2] - st0[2],
            "cpu_pct_per_s": [round(100 * (c - cp) / (t - tp), 1) for (tp, cp), (t, c) in zip(samples, samples[1:])]}


def play_alone(play: Path) -> dict:
    """``play`` onto vcan1 with no navd running: what the bus and the gateway cost UML by
    themselves. Returns the host wall-clock window from ``WARMUP_S`` into the play to its end,
    as ``play_under_navd`` counts navd's CPU."""
    pw = time.time()
    player = subprocess.Popen(["canplayer", "-I", str(play), "vcan1=vcan1"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    time.sleep(WARMUP_S)
    w0 = time.time()
    _, perr = player.communicate()
    return {"window": [w0, time.time()], "play_start": pw, "canplayer_rc": player.returncode,
            "canplayer_stderr": perr[-500:]}


def syscall_cost_us(n: int = 20000) -> float:
    """µs of wall time per system call (getppid, which libc does not cache) in this machine:
    under UML each one traps to the host, and it is accounted as the caller's utime."""
    t0 = time.perf_counter()
    for _ in range(n):
        os.getppid()
    return (time.perf_counter() - t0) / n * 1e6


def inside_uml(out: Path, profile: bool = False, backend: str = "numba") -> None:
    # canplayer plays onto vcan1; the kernel's CAN gateway forwards every frame to vcan0 and the
    # other-id traffic (0x300-0x33F) a second time as 0x340-0x37F (see bench_vcan)
    for rule in (["-A", "-s", "vcan1", "-d", "vcan0", "-e"],
                 ["-A", "-s", "vcan1", "-d", "vcan0", "-e", "-f", "300:C00007C0", "-m", "OR:I:40.0.0000000000000000"]):
        subprocess.run(["cangw", *rule], check=True)
    # the control first, then the full bus: the same navd, the same inputs at the same cadence,
    # the one difference the other ids' traffic
    # and last the full bus with no navd: UML's host CPU with and without navd (the host's
    # count, bench_vcan) is what navd costs, the system calls UML handles for it included
    res = {"syscall_us": syscall_cost_us(),
           "inputs_only": play_under_navd(out / "inputs.log", out, "inputs-only", backend=backend),
           "full": play_under_navd(out / "load.log", out, "full", profile, backend),
           "bus_alone": play_alone(out / "load.log")}
    (out / "busload.json").write_text(json.dumps(res))


def _fixed_work() -> dict:
    """A fixed piece of Python (dict stores and loads, floats): about 20 us on this host, warm."""
    d: dict = {}
    for i in range(200):
        d[i & 31] = (i * 0.5, i)
    return d


def wake_cost(gap_s: float = 0.005, n: int = 300) -> tuple[float, float]:
    """This host's price of waking up, measured here (not in UML): the median thread CPU (us)
    of ``_fixed_work`` run back to back, and run once after each ``gap_s`` sleep, as navd runs
    its loop for a frame every 5 ms. Why: on this shared virtual machine the same code costs
    several times more after a sleep (caches, the CPU handed to others meanwhile), and by how
    much varies from hour to hour; navd's CPU at 192 input frames/s is mostly such wake-ups."""
    def one(gap: float) -> float:
        ts = []
        for _ in range(n):
            if gap:
                time.sleep(gap)
            t = time.thread_time_ns()
            _fixed_work()
            ts.append(time.thread_time_ns() - t)
        return statistics.median(ts) / 1e3

    return one(0.0), one(gap_s)


def bench_vcan(seconds: float, rate: float, profile: bool = False, backend: str = "numba") -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    from harness.uml import (busiest_guest_process, host_cpu_share, host_knobs, run_in_uml,
                             user_numba_cache, warm_numba_cache, with_numba_cache)

    with tempfile.TemporaryDirectory(prefix="navd-bench-") as d:
        out = Path(d)
        # navd's kernels compiled for UML once, kept across runs (see warm_numba_cache)
        cache = user_numba_cache()
        if backend == "numba":
            warm_numba_cache(cache, outdir=out / "warm")
        # canplayer in UML, one write (a trap to the host) per frame, sustains 6,600-7,300
        # frames/s, short of a full bus; the kernel's CAN gateway (can-gw) doubles the other-id
        # traffic on its way to vcan0, so vcan0 carries the inputs once and the rest twice:
        # 192 + 2 x (play - 192) = rate
        n_in = 192
        second, _ = traffic(n_in + (rate - n_in) / 2)
        sent, inputs = write_candump(out / "load.log", second, seconds)
        # the control: only navd's inputs, at the same instants
        _, ctl_inputs = write_candump(out / "inputs.log", second, seconds, only=INPUT_IDS)
        script = (f"exec {shlex.quote(sys.executable)} {shlex.quote(str(Path(__file__).resolve()))} "
                  f"--in-uml {shlex.quote(str(out))} --backend {backend}{' --profile' if profile else ''}\n")
        run_in_uml(script, outdir=out, timeout=360 + 6 * seconds, vcan=("vcan0", "vcan1"),
                   extra_modules=("net/can/can-gw.ko",),
                   **with_numba_cache(cache, host_knobs())).check()
        if profile:
            print((out / "full-strace.txt").read_text())
        both = json.loads((out / "busload.json").read_text())
        res = both["full"]
        res.update(sent=sent, inputs=inputs)
        res["navd_stdout_tail"] = (out / "full-stdout.txt").read_text().splitlines()[-3:]
        ctl = both["inputs_only"]
        ctl["inputs"] = ctl_inputs
        res["inputs_only"] = ctl
        res["syscall_us"] = both["syscall_us"]
        # the host's view (harness.uml.HostCpuSampler, every boot): UML's CPU over each play
        host = out / "uml-host-cpu.jsonl"
        res["host_full"] = host_cpu_share(host, *res["window"])
        res["host_alone"] = host_cpu_share(host, *both["bus_alone"]["window"])
        # navd's own process: the guest process there before the play began (canplayer was not)
        # that ran the most user code through it; without navd, what that rule finds instead
        res["navd_proc"] = busiest_guest_process(host, *res["window"], born_before=res["play_start"])
        res["alone_proc"] = busiest_guest_process(host, *both["bus_alone"]["window"],
                                                  born_before=both["bus_alone"]["play_start"])
        return res


def bench_virtual(seconds: float, rate: float, profile: bool = False) -> dict:
    from navd.config import load_config
    from navd.app.daemon import Daemon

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
        # as on vcan, WARMUP_S of traffic first: navd's first inputs load the compiled kernels
        # (0.3-0.5 s of CPU), a start-up cost and not the load's
        w_sent, w_inputs, _ = send(tx, second, WARMUP_S, rate)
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
    return {"sent": sent, "inputs": inputs, "warmup_sent": w_sent, "warmup_inputs": w_inputs, "wall_s": wall,
            "cpu_s": total - sender_per_s * wall,
            "frames_in": frames_in}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=8700.0, help="frames/s in total (default 8700)")
    ap.add_argument("--only", choices=("virtual", "vcan"))
    ap.add_argument("--profile", action="store_true", help="cProfile navd's thread (virtual bus); strace -c navd run at full load (vcan)")
    ap.add_argument("--runs", type=int, default=1, help="vcan runs; the headline is their median (default 1)")
    ap.add_argument("--backend", choices=("numba", "aot", "numpy"), default="numba",
                    help="navd's estimator backend (default numba; the systemd unit runs aot, the kernels "
                         "navd build-kernels compiled, where they are built, else numpy)")
    ap.add_argument("-v", "--verbose", action="store_true", help="print navd's CPU second by second (vcan)")
    ap.add_argument("--in-uml", metavar="OUTDIR", help=argparse.SUPPRESS)
    a = ap.parse_args()
    # the in-process daemon (virtual) picks its kernels at first use; navd run gets it in env
    os.environ.update(backend_env(a.backend))
    if a.in_uml:
        inside_uml(Path(a.in_uml), a.profile, a.backend)
        return 0
    if a.only in (None, "vcan") and a.seconds < 2 * WARMUP_S:
        ap.error(f"--seconds must be at least {2 * WARMUP_S} on vcan (navd's CPU is counted from {WARMUP_S} s in)")
    headline = None
    if a.only in (None, "virtual"):
        r = bench_virtual(a.seconds, a.rate, a.profile)
        pct = 100 * r["cpu_s"] / r["wall_s"]
        print(f"virtual bus (host, in-process, estimator on {a.backend}, no log): sent {r['sent']} frames in "
              f"{r['wall_s']:.1f} s ({r['sent'] / r['wall_s']:.0f}/s, {r['inputs']} inputs) after {r['warmup_sent']} "
              f"in {WARMUP_S} s of warm-up; navd counted {r['frames_in']} (inputs lost "
              f"{r['inputs'] + r['warmup_inputs'] - (r['frames_in'] or 0)}: navd's bus filter passes only its input "
              f"ids); navd CPU {pct:.1f} % of one core")
        headline = pct
    if a.only in (None, "vcan"):
        pcts, ctls, hosts, users, wakes = [], [], [], [], []
        for _ in range(a.runs):
            warm, cold = wake_cost()
            r = bench_vcan(a.seconds, a.rate, a.profile, a.backend)
            warm2, cold2 = wake_cost()
            wakes.append((cold + cold2) / (warm + warm2))
            pct = 100 * r["cpu_s"] / r["wall_s"]
            pcts.append(pct)
            c = r["inputs_only"]
            ctls.append(100 * c["cpu_s"] / c["wall_s"])
            hf, ha = r["host_full"], r["host_alone"]
            hosts.append(100 * (hf["uml"] - ha["uml"]))
            print(f"  run {len(pcts)}: host's count of UML's CPU: full load with navd {100 * hf['uml']:.1f} %, "
                  f"without navd {100 * ha['uml']:.1f} % -> navd {hosts[-1]:.1f} % (free for UML "
                  f"{hf['free_for_uml']:.2f} and {ha['free_for_uml']:.2f} cores)", flush=True)
            npr, apr = r["navd_proc"] or {}, r["alone_proc"] or {}
            users.append(100 * npr.get("user", math.nan))
            print(f"  run {len(pcts)}: navd's process by the host: user {users[-1]:.1f} %, system "
                  f"{100 * npr.get('system', math.nan):.1f} % (UML's traps for it) of a core; the same rule "
                  f"without navd finds user {100 * apr.get('user', math.nan):.1f} %", flush=True)
            print(f"  run {len(pcts)}: this host, before and after the boot: a fixed piece of Python took "
                  f"{warm:.0f} and {warm2:.0f} us back to back, {cold:.0f} and {cold2:.0f} us after a 5 ms sleep "
                  f"(x{wakes[-1]:.1f})", flush=True)
            print(f"  run {len(pcts)}: full load {pct:.1f} %, inputs only {ctls[-1]:.1f} %, "
                  f"a system call {r['syscall_us']:.0f} us in this boot "
                  f"(vcan0 {c['vcan0_frames'] / c['play_s']:.0f} frames/s, {c['inputs']} inputs, "
                  f"navd received {c['inputs_in_log']}, lost {c['inputs'] - c['inputs_in_log']})", flush=True)
            if a.verbose:
                for lab, x in (("full", r), ("inputs only", c)):
                    print(f"    {lab}: utime {x['utime_s']:.2f} s, stime {x['stime_s']:.2f} s, "
                          f"{x['minflt'] / x['wall_s']:.0f} minor page faults/s over {x['wall_s']:.1f} s")
                print(f"    per second, full: {r['cpu_pct_per_s']}\n    per second, inputs only: {c['cpu_pct_per_s']}")
        print(f"vcan0 in UML (canplayer on vcan1 -> can-gw -> vcan0, navd with its log, estimator on {a.backend}): vcan0 carried "
              f"{r['vcan0_frames'] / r['play_s']:.0f} frames/s of {a.rate:.0f} asked ({r['vcan0_frames']} in "
              f"{r['play_s']:.1f} s by the gateway's count; canplayer {r['sent'] / r['play_s']:.0f}/s), "
              f"{r['inputs']} inputs; navd received "
              f"{r['inputs_in_log']} (lost {r['inputs'] - r['inputs_in_log']}); navd CPU {pct:.1f} % of one "
              f"core; navd exit {r['rc']}, canplayer exit {r['canplayer_rc']} {r['canplayer_stderr']!r}; "
              f"last status: {r['navd_stdout_tail'][-1:]}")
        # UML's CPU accounting is by ticks and the host is shared: whole 60 s runs have ranged
        # 5.8-19 % on different days, 1 s samples of one run 2-47 % (-v prints them)
        if a.runs > 1:
            print(f"vcan0 runs (UML's count): {', '.join(f'{p:.1f}' for p in pcts)} % -> median "
                  f"{statistics.median(pcts):.1f} %")
        # what the bus load itself costs navd: the same boot, the same inputs, without the other
        # 8,500 frames/s (the kernel filter keeps them from navd's socket)
        ratios = [p / c for p, c in zip(pcts, ctls) if c > 0]
        print(f"inputs only (the control, same boots): {', '.join(f'{c:.1f}' for c in ctls)} % -> median "
              f"{statistics.median(ctls):.1f} %; full load / inputs only: median "
              f"{statistics.median(ratios) if ratios else float('nan'):.2f}")
        # the host's count does not depend on UML's ticks; it includes the UML kernel's work
        # for navd's system calls, which a car computer's kernel does far cheaper
        headline = statistics.median(hosts)
        # navd's own code, as on any kernel: the user time of the host process that runs it
        print(f"navd's user time by the host (its own code, no kernel work): "
              f"{', '.join(f'{u:.1f}' for u in users)} % -> median {statistics.median(users):.1f} %")
        print(f"this host's price of waking (after a 5 ms sleep / back to back, see wake_cost): "
              f"{', '.join(f'x{w:.1f}' for w in wakes)}")
        print(f"navd by the host's count (UML's CPU with navd - without, full load): "
              f"{', '.join(f'{h:.1f}' for h in hosts)} % -> median {headline:.1f} %")
    print(f"cpu_percent_full_load: {headline:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
