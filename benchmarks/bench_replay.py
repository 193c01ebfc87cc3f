"""Replay speed on the real RAV4 log (60 s, 135,468 frames, 579 fixes), x real time.

    python benchmarks/bench_replay.py [DATA_DIR] [--runs 5] [--profile]

Each run reads the files as ``navd replay`` does (``navd.replay.inputs.read_can_rows``, else
``read_can_log``; ``read_nmea``) and runs the Pipeline three ways, one after the other in each
round so that the three share the host's spells: without MCAP output, with it written in this
process, and with it written by a process of its own (``navd.log.LogProcess``, the default
of ``navd replay``). Each figure is the median of ``--runs`` rounds, after one warm-up round
(numba's compiled kernels load on first use). For each: the wall time, and the CPU time of
the replay's process and of the log's.

The last line is ``replay_speed_x_realtime: N``, drive time over the median *wall* time with
the log in its own process: that log's work is on the other core, so the CPU time of the
replay's process leaves it out and the sum of the two counts it as if on the replay's path;
the wall time is what the user waits. The wall time is hostage to the other jobs on a shared
machine (it was twice the CPU time under a load of 3.6 on 2 CPUs): quote it with the load,
and beside the CPU times printed above it. ``--profile`` prints the top functions (cProfile)
of one run with the log in this process.

Side by side, for a change (each figure measured in the same spell as its baseline's):

    python benchmarks/bench_replay.py --against REV [--rounds 5] [--instructions]

``--against REV`` checks REV out in a temporary git worktree and times the two trees' replays
alternately, ``--rounds`` rounds of ``--runs`` runs each (each tree's navd imported in a
process of its own, with this script's code, each tree's ``run_events`` with its defaults),
and prints each tree's median wall time and CPU time (the log process's included) and the
medians of the paired ratios. ``--instructions`` counts the instructions of one replay with
MCAP output under valgrind's callgrind (``valgrind`` must be installed), of the replay's
process only (a forked log process's count starts from its parent's, so it cannot be told
apart): the count of two replays in one process less that of one, so start-up and first-use
costs cancel out. Unlike
a time, the count does not depend on what else the host runs (hash seed fixed, kernels on the
``aot`` backend: ``navd build-kernels`` is run for REV's tree; this tree's module must be
built and current, or the count stops). It is a
count of work, not a time: an instruction that misses the cache costs more than one that
hits, so quote it beside the times.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "comma2k19-rav4"
CONFIG = REPO / "config" / "examples" / "toyota-rav4.yaml"


def _api():
    """The replay's functions and ``get_kernels`` of the navd imported: this layout's, or the flat
    one before the packages (so that ``--against`` reaches revisions from before them)."""
    try:
        from navd.estimator.backends.select import get_kernels
        from navd.replay.inputs import read_can_log, read_can_rows, read_nmea
        from navd.replay.run import run_events
    except ImportError:
        from navd.kernels import get_kernels  # type: ignore[no-redef]
        from navd.replay import read_can_log, read_can_rows, read_nmea, run_events  # type: ignore[no-redef]
    return read_can_log, read_can_rows, read_nmea, run_events, get_kernels


def one(cfg, data: Path, out: Path | None, **kw) -> tuple[float, float, float, float]:
    """(wall s, cpu s of this process, cpu s of the log process, drive s) of reading the inputs
    and replaying them; ``kw`` to ``run_events``."""
    read_can_log, read_can_rows, read_nmea, run_events, _ = _api()

    w0, c0 = time.perf_counter(), time.process_time()
    frames = read_can_rows(data / "can.log") or read_can_log(data / "can.log")
    fixes = read_nmea(data / "gnss_ublox.nmea", cfg)
    res = run_events(cfg, frames, fixes, out, **kw)
    return (time.perf_counter() - w0, time.process_time() - c0, getattr(res, "log_cpu_s", 0.0),
            res.duration_s)


def worker(tree: Path, data: Path, runs: int, warm: bool) -> None:
    """In a process whose navd is ``tree``'s: ``runs`` replays with MCAP output (after one
    warm-up if ``warm``); prints their wall and CPU times (the log process's included) and
    the backend as one JSON line."""
    import navd
    from navd.config import load_config

    get_kernels = _api()[4]

    if Path(navd.__file__).resolve().parent != (tree / "navd").resolve():
        raise SystemExit(f"bench_replay: navd came from {navd.__file__}, not from {tree}")
    cfg = load_config(tree / "config" / "examples" / "toyota-rav4.yaml")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        if warm:
            one(cfg, data, out)
        runs_ = [one(cfg, data, out) for _ in range(runs)]
    print(json.dumps({"wall": [r[0] for r in runs_], "cpu": [r[1] + r[2] for r in runs_],
                      "backend": get_kernels("auto").name}))


def _run_worker(tree: Path, data: Path, runs: int, warm: bool, *, callgrind: bool = False) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONHASHSEED="0")
    cmd = [sys.executable, str(Path(__file__).resolve()), str(data), "--worker", str(tree), "--runs", str(runs)]
    if not warm:
        cmd.append("--cold")
    if callgrind:
        env["NAVD_NO_NUMBA"] = "1"  # the aot backend: numba's JIT under valgrind takes minutes
        cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null"] + cmd
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"bench_replay: the replay of {tree} failed:\n{res.stderr[-2000:]}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    if callgrind:
        # one count per process; the replay's is the first to start (the lowest pid): a forked
        # log process's count starts from its parent's at the fork, so it is left out
        counts = sorted((int(p), int(c)) for p, c in re.findall(r"==(\d+)== Collected : (\d+)", res.stderr))
        if not counts:
            raise SystemExit(f"bench_replay: no instruction count from callgrind:\n{res.stderr[-2000:]}")
        out["instructions"] = counts[0][1]
    return out


def instructions(tree: Path, data: Path) -> int:
    """Instructions of one replay with MCAP output, on the aot backend, of ``tree``: see the
    docstring. The two counts run at once, one process each."""
    with ThreadPoolExecutor(2) as pool:
        one_run, two_runs = pool.map(lambda n: _run_worker(tree, data, n, False, callgrind=True), (1, 2))
    if one_run["backend"] != "aot":
        raise SystemExit(f"bench_replay: {tree} ran on {one_run['backend']}, not aot (run navd build-kernels): "
                         "counts would not compare")
    return two_runs["instructions"] - one_run["instructions"]


def side_by_side(rev: str, data: Path, runs: int, rounds: int, count: bool) -> None:
    """This tree against ``rev`` (see the module docstring)."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(base), rev], check=True)
        try:
            trees = {"this tree": REPO, rev: base}
            if count:
                # cwd: "python -m" puts the working directory first on sys.path, and from a tree
                # of navd that navd would be built (its stamp, refused by REV's sources)
                built = subprocess.run([sys.executable, "-m", "navd", "build-kernels", "--out", str(base / "navd")],
                                       env=dict(os.environ, PYTHONPATH=str(base)), capture_output=True, text=True,
                                       cwd=base)
                if built.returncode != 0:
                    raise SystemExit(f"bench_replay: navd build-kernels failed in {rev}:\n{built.stderr[-2000:]}")
            got: dict[str, dict[str, list[float]]] = {k: {"wall": [], "cpu": []} for k in trees}
            for r in range(rounds):
                for name, tree in (trees.items() if r % 2 == 0 else reversed(trees.items())):
                    w = _run_worker(tree, data, runs, True)
                    for key in ("wall", "cpu"):
                        got[name][key].append(statistics.median(w.get(key, w["cpu"])))
            for key, what in (("wall", "s wall"), ("cpu", "s CPU (the log process's included)")):
                for name in trees:
                    v = got[name][key]
                    print(f"{name:>12s}: {statistics.median(v):.3f} {what} per replay with MCAP "
                          f"(median of {rounds} rounds of {runs}): {', '.join(f'{c:.3f}' for c in v)}")
                ratios = [b / a for a, b in zip(got["this tree"][key], got[rev][key])]
                print(f"paired {key} ratio {rev} / this tree: median {statistics.median(ratios):.3f} "
                      f"({', '.join(f'{q:.2f}' for q in ratios)})")
            if count:
                n = {name: instructions(tree, data) for name, tree in trees.items()}
                for name in trees:
                    print(f"{name:>12s}: {n[name] / 1e6:,.1f} M instructions per replay with MCAP "
                          "(callgrind, aot, the replay's process)")
                print(f"instructions {rev} / this tree: {n[rev] / n['this tree']:.4f}")
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], check=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--against", metavar="REV", help="time this tree against git revision REV, side by side")
    ap.add_argument("--rounds", type=int, default=5, help="with --against: rounds of alternate runs")
    ap.add_argument("--instructions", action="store_true",
                    help="count one replay's instructions under callgrind (with --against: both trees')")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--cold", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.data, args.runs, not args.cold)
        return 0
    if args.against or args.instructions:
        if args.instructions and shutil.which("valgrind") is None:
            raise SystemExit("bench_replay: --instructions needs valgrind (apt-get install valgrind)")
        if args.against:
            side_by_side(args.against, args.data, args.runs, args.rounds, args.instructions)
        else:
            print(f"{instructions(REPO, args.data) / 1e6:,.1f} M instructions per replay with MCAP, the replay's process "
                  "(callgrind, aot)")
    from navd.config import load_config

    cfg = load_config(CONFIG)
    modes = {"without MCAP": (False, {}), "MCAP, this process": (True, {"log_process": False}),
             "MCAP, log process": (True, {})}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        runs: dict[str, list] = {m: [] for m in modes}
        load = os.getloadavg()[0]
        for r in range(args.runs + 1):  # round 0: the warm-up
            for m, (logged, kw) in modes.items():
                got = one(cfg, args.data, out if logged else None, **kw)
                if r:
                    runs[m].append(got)
        res = {}
        print(f"load average (1 min) before: {load:.2f}, after: {os.getloadavg()[0]:.2f}; medians of {args.runs} rounds")
        for m, rr in runs.items():
            wall, cpu, cpu_log = (statistics.median(r[k] for r in rr) for k in range(3))
            drive = rr[0][3]
            res[m] = (wall, cpu, cpu_log, drive)
            print(f"{m:18s}: {drive:.1f} s of drive in {wall:.3f} s wall ({drive / wall:.1f}x); CPU "
                  f"{cpu:.3f} s here ({drive / cpu:.1f}x)" + (f" + {cpu_log:.3f} s the log process's" if cpu_log else ""))
        base, inline, proc = (res[m] for m in modes)
        print(f"MCAP log share, in this process: {inline[1] - base[1]:.3f} s CPU of {inline[1]:.3f} s")
        def paired(a: str, b: str) -> float:  # the median of a round's wall time of a over b's
            return statistics.median(x[0] / y[0] for x, y in zip(runs[a], runs[b]))

        print(f"the log in a process: the replay's process {proc[1] - base[1]:+.3f} s CPU against no log; "
              f"wall one process / log process {paired('MCAP, this process', 'MCAP, log process'):.3f}, "
              f"log process / no log {paired('MCAP, log process', 'without MCAP'):.3f} (paired: the host's "
              "speed, which moved by half within minutes here, cancels out)")
        if args.profile:
            import cProfile
            import pstats

            from navd.replay.inputs import read_can_log, read_can_rows, read_nmea
            from navd.replay.run import run_events

            frames = read_can_rows(args.data / "can.log") or read_can_log(args.data / "can.log")
            fixes = read_nmea(args.data / "gnss_ublox.nmea", cfg)
            pr = cProfile.Profile()
            pr.enable()
            run_events(cfg, frames, fixes, out, log_process=False)
            pr.disable()
            pstats.Stats(pr).sort_stats("tottime").print_stats(20)
    wall, _, _, drive = res["MCAP, log process"]
    print(f"replay_speed_x_realtime: {drive / wall:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
