"""Per-frame cost of navd's Pipeline on the real RAV4 drive, and its parts, side by side.

    python benchmarks/bench_pipeline.py [DATA_DIR] [--runs 3] [--no-mcap]

The drive's 135,468 frames and 579 fixes go through ``Pipeline`` in arrival order (as fast as
it goes: a replay, not the bus's pace), each call timed with ``time.perf_counter_ns`` (~0.1 us of the figures is the timer itself). Calls are
classed by what they did:

    ignored   a frame of an id navd does not read (93 % of the bus)
    wanted    a steering or wheel-speed frame that produced no state output
    state     any call that produced a state output (the 7 state frames, 50 Hz)

for ``on_frame`` (a ``can.Message``, the daemon's path; its frame and records then written to
the log) and ``on_data`` (a candump row's fields, the replay's path; the log told the rows
received by index, then the records written), with the MCAP log on (default) and off. A second pass wraps the parts
(decoder, estimator core, encoder, log) and times each call; the wrapper's own cost (a timed
empty call) is subtracted. Every figure is the median over ``--runs`` passes of the per-pass
median, in us; the calls also get their 99th percentile (a state call's p99 is the compute part
of the input-frame-to-state-frame latency, whose goal is 2 ms). Process CPU per pass is printed
too (the machine may be shared).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "comma2k19-rav4"
CONFIG = REPO / "config" / "examples" / "toyota-rav4.yaml"


def _log(cfg, path: Path | None):
    if path is None:
        return None
    from navd.log import NavLog
    from navd.replay.run import REPLAY_CAN_BATCH_MAX, REPLAY_CAN_BATCH_S, REPLAY_CHUNK_BYTES, REPLAY_CHUNK_S

    return NavLog(path, chunk_s=REPLAY_CHUNK_S, chunk_bytes=REPLAY_CHUNK_BYTES, compression=cfg.log.compression,
                  can_batch_s=REPLAY_CAN_BATCH_S, can_batch_max=REPLAY_CAN_BATCH_MAX)


def calls(cfg, events, raw: bool, out: Path | None) -> tuple[dict[str, list[int]], float]:
    """ns per call by class (ignored, wanted, state, fix) for one pass; and its CPU s."""
    from navd.app.pipeline import Pipeline
    from navd.replay.feed import data_of

    log = _log(cfg, out)
    pipe = Pipeline(cfg, gnss_expected=True)
    wanted = pipe.decoder.wanted_ids
    ns = time.perf_counter_ns
    res: dict[str, list[int]] = defaultdict(list)
    on_frame, on_data, write = pipe.on_frame, pipe.on_data, log.write if log is not None else None
    rows = [ev[0] for kind, ev in events if kind == "frame"]
    c0 = time.process_time()
    for kind, ev in events:
        if kind == "fix":
            a = ns()
            o = pipe.on_fix(ev[1], ev[2], ev[0])
            if write is not None:
                write(o.records)
        elif raw:
            a = ns()
            o = on_data(*data_of(ev[0]))
            if write is not None and o.records:
                log.received(rows, ev[2] + 1)
                write(o.records)
        else:
            a = ns()
            o = on_frame(ev[1])
            if write is not None:
                write((("can_rx", (ev[1],)), *o.records))
        d = ns() - a
        if o.state is not None:
            res["state"].append(d)
        elif kind == "fix":
            res["fix"].append(d)
        elif ev[0][1] in wanted:
            res["wanted"].append(d)
        else:
            res["ignored"].append(d)
    if log is not None:
        log.received(rows, len(rows))
        log.close()
    return res, time.process_time() - c0


def parts(cfg, events, out: Path | None) -> dict[str, list[int]]:
    """ns per call of each part, from one pass over on_frame with the parts wrapped."""
    from navd.app.pipeline import Pipeline

    log = _log(cfg, out)
    pipe = Pipeline(cfg, gnss_expected=True)
    ns = time.perf_counter_ns
    res: dict[str, list[int]] = defaultdict(list)

    def wrap(obj, name, label):
        f = obj[name] if isinstance(obj, dict) else getattr(obj, name)

        def timed(*a, **k):
            t = ns()
            r = f(*a, **k)
            res[label].append(ns() - t)
            return r

        if isinstance(obj, dict):
            obj[name] = timed
        else:
            setattr(obj, name, timed)

    wrap(pipe.decoder, "feed_data", "decoder.feed_data (wanted frame)")
    wrap(pipe.estimator, "process", "core.process (one input)")
    wrap(pipe.estimator, "estimate", "core.estimate")
    wrap(pipe.estimator, "evaluate_alerts", "core.evaluate_alerts")
    wrap(pipe.encoder, "encode_state", "encoder.encode_state (7 frames)")
    if log is not None:  # the records' writers, as NavLog.write finds them
        wrap(log._kinds, "can_rx", "log can_rx (incl. batch flushes)")
        wrap(log._kinds, "state", "log state (3 messages)")
        wrap(log._kinds, "can_tx", "log can_tx")
    from navd.estimator.geo import LocalFrame

    plain = LocalFrame.to_wgs84  # a slotted class: wrapped on the class, restored below
    wrap(LocalFrame, "to_wgs84", "geo.to_wgs84 (scalar)")
    try:
        for kind, ev in events:
            if kind == "fix":
                o = pipe.on_fix(ev[1], ev[2], ev[0])
                if log is not None:
                    log.write(o.records)
            else:
                o = pipe.on_frame(ev[1])
                if log is not None:
                    log.write((("can_rx", (ev[1],)), *o.records))
    finally:
        LocalFrame.to_wgs84 = plain
    if log is not None:
        log.close()
    # the wrapper's own cost
    probe = type("P", (), {"f": staticmethod(lambda: None)})()
    wrap(probe, "f", "_empty")
    for _ in range(20000):
        probe.f()
    res["_overhead"] = [statistics.median(res.pop("_empty"))]
    return res


def _indexed(merged):
    """(frame index or None, (is_frame, event)) for the merged stream."""
    i = 0
    for is_frame, ev in merged:
        if is_frame:
            yield i, (True, ev)
            i += 1
        else:
            yield None, (False, ev)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-mcap", action="store_true", help="without the MCAP log")
    args = ap.parse_args(argv)
    from navd.config import load_config
    from navd.replay.inputs import merge, read_can_log, read_can_rows, read_nmea

    cfg = load_config(CONFIG)
    rows = read_can_rows(args.data / "can.log")
    msgs = read_can_log(args.data / "can.log")
    fixes = read_nmea(args.data / "gnss_ublox.nmea", cfg)
    # (kind, event) in arrival order; a frame carries both forms and its index, (row, message,
    # k), so that one list serves both paths
    pairs = [(r, m, k) for k, (r, m) in enumerate(zip(rows, msgs))]
    events = [("frame", pairs[i]) if is_frame else ("fix", ev)
              for i, (is_frame, ev) in _indexed(merge(rows, fixes))]

    with tempfile.TemporaryDirectory() as tmp:
        out = None if args.no_mcap else Path(tmp) / "bench.mcap"
        calls(cfg, events, True, None)  # warm-up: numba's kernels load on first use
        table: dict[str, dict[str, float]] = defaultdict(dict)
        cpu: dict[str, list[float]] = defaultdict(list)
        counts: dict[str, int] = {}
        for label, raw in (("on_frame", False), ("on_data", True)):
            per_run = defaultdict(list)
            p99_run = defaultdict(list)
            for _ in range(args.runs):
                res, c = calls(cfg, events, raw, out)
                cpu[label].append(c)
                for k, v in res.items():
                    per_run[k].append(statistics.median(v) / 1e3)
                    p99_run[k].append(statistics.quantiles(v, n=100)[98] / 1e3 if len(v) > 100 else math.nan)
                    counts[k] = len(v)
            for k, v in per_run.items():
                table[k][label] = statistics.median(v)
                table[k][label + " p99"] = statistics.median(p99_run[k])
        part_runs = defaultdict(list)
        for _ in range(args.runs):
            res = parts(cfg, events, out)
            over = res.pop("_overhead")[0]
            for k, v in res.items():
                part_runs[k].append(max(0.0, statistics.median(v) - over) / 1e3)
                counts[k] = len(v)

    drive = rows[-1][0] - rows[0][0]
    print(f"RAV4 drive: {len(rows)} frames, {len(fixes)} fixes, {drive:.1f} s; MCAP log {'off' if args.no_mcap else 'on'}; "
          f"median of {args.runs} passes, us per call")
    cols = ("on_frame", "on_frame p99", "on_data", "on_data p99")
    print(f"{'call':36s} {'count':>7s} " + " ".join(f"{c:>12s}" for c in cols))
    for k in ("ignored", "wanted", "fix", "state"):
        if k in table:
            print(f"{'Pipeline ' + k:36s} {counts[k]:7d} " + " ".join(f"{table[k].get(c, math.nan):12.2f}" for c in cols))
    print(f"{'part':36s} {'count':>7s} {'median':>9s}")
    for k, v in part_runs.items():
        print(f"{k:36s} {counts[k]:7d} {statistics.median(v):9.2f}")
    for label, c in cpu.items():
        c_med = statistics.median(c)
        print(f"pass CPU via {label}: {c_med:.2f} s ({drive / c_med:.0f}x real time, reading excluded)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
