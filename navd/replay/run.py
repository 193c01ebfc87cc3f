"""Replay: navd's ``Pipeline`` driven by recorded inputs instead of sockets.

Three inputs, one loop (``run_events``, its steps in ``navd.replay.feed``): files
(``replay_files``: a CAN log python-can reads, candump ``-L`` the fastest, and an NMEA file);
a navd MCAP log (``replay_mcap``: its ``/can/rx`` frames and ``/gnss/input`` fixes, with the
configuration attached to it or one given); a directory of either (``replay_dir``). The inputs'
times are screened first (``screen_inputs``, ``navd.replay.timescreen``). Nothing here reads the
wall clock or writes a path into the log, so the same inputs give a byte-identical MCAP file,
and so does a replay of that file.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from navd.io.candump import CanRows
from navd.config import Config, load_config
from navd.errors import ConfigError, InputError, LogError, NavdError
from navd.estimator.inputs import GnssFix
from navd.app.pipeline import Pipeline
from navd.log import LogProcess, NavLog
from navd.log.canframes import rx_fields
from navd.log.records import LogSink
from navd.replay.feed import Feed
from navd.textsafe import printable
from navd.replay.timescreen import ABSURD, JUMP_S, KEPT, NON_FINITE, TimeScreen, screen
from navd.log.config_files import config_attachment_name, config_from_attachments, log_attachments
from navd.replay.inputs import CanRow, read_can_log, read_can_rows, read_mcap_inputs, read_nmea


#: metadata keys that NavLog writes itself (not passed through from a replayed log)
_NAVLOG_KEYS = frozenset({"version", "config_name", "config_sha256", "attachments_sha256",
                          "start_utc", "file_index"})

Progress = Callable[[int, int], None]

#: chunks of the replay's log: NavLog fsyncs at every chunk end, which the daemon needs (a
#: kill -9 loses one chunk) but a replay does not (it can be run again). At the daemon's 1 s,
#: 60 fsyncs took 8 of 12 s wall on the RAV4 log on a busy machine; 10 s / 4 MiB keeps 6.
REPLAY_CHUNK_S = 10.0
REPLAY_CHUNK_BYTES = 4 * 1024 * 1024
#: CAN batches of the replay's log: mcap's writer costs ~5 us per message whatever its size, so
#: 100 ms batches (~230 frames on the RAV4 bus) instead of the daemon's 10 ms take 0.1 s CPU
#: off the RAV4 replay (same navd.CanFrameBatch messages, more frames in each)
REPLAY_CAN_BATCH_S = 0.1
REPLAY_CAN_BATCH_MAX = 1024


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


@dataclass
class ReplayResult:
    """What one replay did. Times in UTC epoch s, distance in m (integrated ``speed`` of the
    state outputs), wall_s the processing time."""

    source: str
    out: str | None = None
    frames: int = 0
    fixes: int = 0
    states: int = 0
    alerts_raised: int = 0
    t_first: float = math.nan
    t_last: float = math.nan
    distance_m: float = 0.0
    wall_s: float = 0.0
    #: CPU time of the process that wrote the log (``navd.log.LogProcess``), 0 when none
    log_cpu_s: float = 0.0
    error: str | None = None
    alert_changes: list = field(default_factory=list)  # (t, name, active)
    #: what the screen of the input times found, per stream ("can", "gnss"; ``screen_inputs``)
    times: dict[str, TimeScreen] = field(default_factory=dict)
    #: lines of the CAN log that are no frame, skipped, and the first of them (number, text)
    lines_skipped: int = 0
    first_skipped: tuple[int, str] | None = None

    def notes(self) -> list[str]:
        """What the summary says beyond the counts: inputs dropped, skipped or out of order
        (empty for clean inputs)."""
        out = []
        if self.lines_skipped:
            ln, text = self.first_skipped or (0, "")
            many = self.lines_skipped > 1
            out.append(f"can: {self.lines_skipped} line{'s' if many else ''} that {'are' if many else 'is'} no "
                       f"candump frame skipped, the first line {ln}: {printable(text, 80)}")
        for kind, unit in (("can", "frames"), ("gnss", "fixes")):
            sc = self.times.get(kind)
            text = sc.describe(unit) if sc is not None else None
            if text is not None:
                out.append(text)
        return out

    @property
    def duration_s(self) -> float:
        return self.t_last - self.t_first if math.isfinite(self.t_first) else 0.0

    @property
    def speed_x(self) -> float:
        """Recorded time per processing time."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.nan


#: s: a CAN log and a GNSS file whose times are further apart than this, without overlapping,
#: are not of one drive (the estimator would integrate the gap between them)
MAX_STREAMS_APART_S = 60.0


def _frame_time_array(frames: Sequence[can.Message] | Sequence[CanRow]) -> np.ndarray:
    if isinstance(frames, CanRows):
        return frames.time_array()
    if frames and isinstance(frames[0], tuple):
        return np.array([r[0] for r in frames], dtype=np.float64)
    return np.array([m.timestamp for m in frames], dtype=np.float64)


def screen_inputs(frames: Sequence[can.Message] | Sequence[CanRow], fixes: list[tuple[float, GnssFix, Any]],
                  source: str = "") -> tuple[Sequence[Any], list[tuple[float, GnssFix, Any]], dict[str, TimeScreen]]:
    """The frames and fixes without the ones whose time is NaN, infinite or an absurd jump
    away from their stream's neighbours (``navd.replay.timescreen``: frames by receive time, fixes by
    arrival, each in the order given; a fix also when it is valid more than
    ``JUMP_S["gnss"]`` after its arrival), and what was found per stream.
    Raises InputError when what is left of the two streams is more than
    ``MAX_STREAMS_APART_S`` apart (a CAN log and an NMEA file of different drives)."""
    t_can = _frame_time_array(frames)
    keep, can_screen = screen("can", t_can)
    if keep is not None:
        frames = [frames[k] for k in keep.tolist()]
        t_can = t_can[keep]
    gnss_screen = TimeScreen(kind="gnss")
    t_fix = np.zeros(0)
    if fixes:
        t_fix = np.array([f[0] for f in fixes], dtype=np.float64)
        # a fix valid long after it arrived is from no clock of this drive (a stale one is
        # the sanity check's: rejected and counted as stale)
        t_valid = np.array([f[1].t for f in fixes], dtype=np.float64)
        with np.errstate(invalid="ignore"):
            flags = np.where(~np.isfinite(t_valid), NON_FINITE,
                             np.where(t_valid - t_fix > JUMP_S["gnss"], ABSURD, KEPT)).astype(np.int8)
        keep, gnss_screen = screen("gnss", t_fix, flags)
        if keep is not None:
            fixes = [fixes[k] for k in keep.tolist()]
            t_fix = t_fix[keep]
    if len(t_can) and len(t_fix):
        c0, c1, g0, g1 = t_can.min(), t_can.max(), t_fix.min(), t_fix.max()
        apart = max(g0 - c1, c0 - g1)
        if apart > MAX_STREAMS_APART_S:
            raise InputError(f"{source or 'replay'}: the CAN frames ({c0:.3f} .. {c1:.3f} s) and the GNSS fixes "
                             f"({g0:.3f} .. {g1:.3f} s, UTC epoch) are {apart:.6g} s apart: not of one drive")
    return frames, fixes, {"can": can_screen, "gnss": gnss_screen}


def run_events(config: Config, frames: Sequence[can.Message] | Sequence[CanRow], fixes: list[tuple[float, GnssFix, Any]],
               out: str | os.PathLike | None = None, *, attachments: Mapping[str, bytes] | None = None,
               metadata: Mapping[str, Any] | None = None, progress: Progress | None = None,
               on_state: Callable[[dict], None] | None = None, source: str = "",
               log_process: bool = True, screened: Mapping[str, TimeScreen] | None = None) -> ReplayResult:
    """Feed frames (``can.Message`` objects, or ``CanRow`` tuples from ``read_can_rows``: the
    same outputs and log) and fixes through a ``Pipeline`` in arrival order (``navd.replay.feed``),
    logging to ``out`` (an ``.mcap`` path, or None for no log). ``on_state`` sees every state
    output; ``progress(done, total)`` is called every few thousand events. ``log_process``: the
    log is written by a process of its own where one can run (``navd.log.LogProcess``: the
    same file, on another core); False keeps it in this one. The inputs' times are screened
    first (``screen_inputs``) unless ``screened`` says what a screen already found. The local
    plane's origin is the configuration's ``gnss.origin`` where there is one, as in the daemon
    (not the origin persisted in a state directory: a replay depends on its inputs only)."""
    from navd.app.origin import resolve_origin

    if screened is None:
        frames, fixes, screened = screen_inputs(frames, fixes, source)
    res = ReplayResult(source=source, out=str(out) if out is not None else None, times=dict(screened))
    # the bulk reader's rows come with their times and ids (navd.io.candump.CanRows)
    rows = bool(frames) and isinstance(frames[0], tuple)
    cols = isinstance(frames, CanRows)
    times = frames.times if cols else [r[0] for r in frames] if rows else []  # type: ignore[union-attr]
    # the received frames as the log takes them, by index: the rows, or the messages' fields
    log_rows = frames if rows or not frames else [rx_fields(m) for m in frames] if out is not None else ()
    w0 = time.perf_counter()
    # a replay sends no frames: they are made where they are logged (``Pipeline``'s encode)
    pipe = Pipeline(config, frame=resolve_origin(config.gnss.origin, None), gnss_expected=bool(fixes) or None,
                    defer_controls=True, encode=False)
    log = _open_log(config, out, attachments, metadata, log_rows, log_process, pipe.encoder) if out is not None else None
    feed = Feed(pipe, log, log_rows, fixes, len(frames) + len(fixes), progress, on_state)
    try:
        # rows in time order (a candump file almost always is) take the bulk path
        if frames.in_time_order() if cols else rows and all(a <= b for a, b in zip(times, times[1:])):  # type: ignore[union-attr]
            feed.bulk(frames, times)  # type: ignore[arg-type]
        else:
            feed.each(frames, rows)
        feed.fixes_before(None, len(frames))
        pipe.estimator.flush()  # the last controls, as if each had been applied on arrival
        if log is not None:
            log.received(log_rows, len(log_rows))
    finally:
        if log is not None:
            log.close()
    if isinstance(log, LogProcess):
        res.log_cpu_s = log.summary.get("cpu_s", 0.0)
    if progress is not None:
        progress(feed.total, feed.total)
    res.wall_s = time.perf_counter() - w0
    res.frames, res.fixes = len(frames), len(fixes)
    res.states, res.alerts_raised, res.distance_m = feed.states, feed.raised, feed.dist
    res.alert_changes = feed.alert_changes
    f_first = f_last = None
    if frames:
        f_first, f_last = (frames[0][0], frames[-1][0]) if rows else (frames[0].timestamp, frames[-1].timestamp)
    ts = [x for x in (f_first, (fixes[0][0] if fixes else None)) if x is not None]
    te = [x for x in (f_last, (fixes[-1][0] if fixes else None)) if x is not None]
    if ts:
        res.t_first, res.t_last = min(ts), max(te)
    return res


def _open_log(config: Config, out: str | os.PathLike, attachments: Mapping[str, bytes] | None,
              metadata: Mapping[str, Any] | None, rows: Sequence[tuple], log_process: bool, encoder: Any) -> LogSink:
    """The replay's log: a ``NavLog`` of ``out`` making the output frames with ``encoder``,
    written by a ``LogProcess`` (which inherits the rows of the received frames and the
    encoder) where one can run and ``log_process``."""
    md = {"car": config.car.name, **(metadata or {})}
    atts = dict(attachments) if attachments is not None else log_attachments(config)
    log = NavLog(out, config_files=atts, metadata=md, compression=config.log.compression,
                 config_name=config_attachment_name(atts), chunk_s=REPLAY_CHUNK_S, chunk_bytes=REPLAY_CHUNK_BYTES,
                 can_batch_s=REPLAY_CAN_BATCH_S, can_batch_max=REPLAY_CAN_BATCH_MAX, encoder=encoder)
    return (LogProcess.start(log, inherit=rows) if log_process else None) or log


#: the largest share of a candump file's lines that may be no frame (skipped, counted): a
#: torn last line, a line garbled in transfer; more and the file is refused
MAX_SKIPPED_FRACTION = 0.1


def _read_can_log_skipping(path: str | os.PathLike) -> tuple[list[can.Message], list[tuple[int, str]]]:
    """``read_can_log`` with the lines that are no frame skipped, and those lines; InputError
    naming the file and the first of them when they are over ``MAX_SKIPPED_FRACTION``."""
    skipped: list[tuple[int, str]] = []
    frames = read_can_log(path, skipped)
    total = len(frames) + len(skipped)
    if skipped and (not frames or len(skipped) > MAX_SKIPPED_FRACTION * total):
        ln, text = skipped[0]
        raise InputError(f"{path}: line {ln}: not a candump frame: {printable(text, 80)} "
                         f"({len(skipped)} of {total} lines are not: not a candump -L file?)")
    return frames, skipped


def replay_files(config: Config | str | os.PathLike, can_log: str | os.PathLike,
                 nmea: str | os.PathLike | None = None, out: str | os.PathLike | None = None,
                 **kw: Any) -> ReplayResult:
    """Replay a CAN log file and an NMEA file (optional) with ``config`` (a Config or a
    path); see ``run_events`` for the keywords. Lines of a candump file that are no frame are
    skipped and counted (``ReplayResult.lines_skipped``) where they are at most
    ``MAX_SKIPPED_FRACTION`` of its lines; more raise InputError naming the file and the
    first of them."""
    cfg = config if isinstance(config, Config) else load_config(config)
    frames = read_can_rows(can_log) if str(can_log).lower().endswith(".log") else None
    skipped: list[tuple[int, str]] = []
    if frames is None:
        frames, skipped = _read_can_log_skipping(can_log)
    fixes = read_nmea(nmea, cfg) if nmea is not None else []
    res = run_events(cfg, frames, fixes, out, source=str(can_log), **kw)
    res.lines_skipped = len(skipped)
    res.first_skipped = skipped[0] if skipped else None
    return res


def replay_mcap(log_path: str | os.PathLike, out: str | os.PathLike | None = None,
                config: Config | str | os.PathLike | None = None, **kw: Any) -> ReplayResult:
    """Re-run the estimator over the raw inputs of a navd MCAP log, with the configuration
    attached to it (or ``config``). The output keeps the log's attachments and metadata when
    its own configuration is used, so a replay of a replay is byte-identical."""
    from navd.log.reader import attachments as read_atts
    from navd.log.reader import metadata as read_md

    atts = read_atts(log_path)
    md = read_md(log_path).get("navd", {})
    extra = {k: v for k, v in md.items() if k not in _NAVLOG_KEYS}
    # the times are screened in log order (an absurd batch is told by its neighbours there),
    # then the inputs sorted as read_mcap_inputs sorts them
    frames, fixes = read_mcap_inputs(log_path, sort=False)
    frames, fixes, screened = screen_inputs(frames, fixes, str(log_path))
    frames.sort(key=lambda m: m.timestamp)  # type: ignore[union-attr]
    fixes.sort(key=lambda e: e[0])
    kw["screened"] = screened
    if config is not None:
        cfg = config if isinstance(config, Config) else load_config(config)
        extra.pop("car", None)
        kw.setdefault("metadata", extra)
        return run_events(cfg, frames, fixes, out, source=str(log_path), **kw)
    # the DBCs are opened again by the decoder and encoder: keep the directory for the run
    with tempfile.TemporaryDirectory(prefix="navd-replay-") as tmp:
        try:
            cfg = config_from_attachments(atts, tmp, md.get("config_name"))
        except ConfigError as exc:
            # the configuration rebuilt in tmp is the log's: say so, not where tmp was
            text = str(exc).replace(str(Path(tmp) / "config.yaml"), "its attached configuration")
            raise ConfigError(printable(text.replace(str(tmp), "(attachments)"), 400), file=str(log_path)) from None
        kw.setdefault("attachments", atts)
        kw.setdefault("metadata", extra)
        return run_events(cfg, frames, fixes, out, source=str(log_path), **kw)


# ---------------------------------------------------------------------------------------------
# To a bus
# ---------------------------------------------------------------------------------------------


def play_to_bus(frames: Iterable[can.Message], bus: can.BusABC, *, realtime: bool = False,
                sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic) -> int:
    """Send ``frames`` on ``bus`` in order; with ``realtime``, paced by their receive-time
    deltas (against ``clock``, so a slow send does not accumulate drift). Returns the count."""
    n = 0
    t0_log = t0_wall = None
    for msg in frames:
        if realtime:
            if t0_log is None:
                t0_log, t0_wall = msg.timestamp, clock()
            else:
                delay = (msg.timestamp - t0_log) - (clock() - t0_wall)
                if delay > 0:
                    sleep(delay)
        bus.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                             dlc=msg.dlc, data=msg.data, is_remote_frame=msg.is_remote_frame,
                             is_error_frame=msg.is_error_frame, check=False))
        n += 1
    return n


def frames_of(path: str | os.PathLike, notes: list[str] | None = None) -> list[can.Message]:
    """The received frames of a navd MCAP log (in time order), or of any python-can log file
    (in file order), without those of a NaN, infinite or absurd time (``screen_inputs``) and
    a candump file's lines that are no frame (``replay_files``' rule); ``notes`` gets what
    was dropped or found, as ``ReplayResult.notes`` says it."""
    mcap = str(path).endswith(".mcap")
    res = ReplayResult(source=str(path))
    if mcap:
        frames: Sequence[can.Message] = read_mcap_inputs(path, sort=False)[0]
    else:
        frames, skipped = _read_can_log_skipping(path)
        res.lines_skipped, res.first_skipped = len(skipped), (skipped[0] if skipped else None)
    frames, _, res.times = screen_inputs(frames, [], str(path))
    out = list(frames)
    if mcap:
        out.sort(key=lambda m: m.timestamp)
    if notes is not None:
        notes.extend(res.notes())
    return out


# ---------------------------------------------------------------------------------------------
# A directory
# ---------------------------------------------------------------------------------------------


def _one(args: tuple[str, str, str | None]) -> ReplayResult:
    path, out, config = args
    try:
        return replay_mcap(path, out, config)
    except (NavdError, OSError, ValueError, KeyError) as exc:
        return ReplayResult(source=path, out=out, error=f"{type(exc).__name__}: {printable(str(exc), 300)}")


def replay_dir(directory: str | os.PathLike, outdir: str | os.PathLike, *, jobs: int = 1,
               config: str | os.PathLike | None = None) -> list[ReplayResult]:
    """Replay every ``*.mcap`` of ``directory`` into ``outdir`` (same names), ``jobs``
    processes at a time; a failing file gives a result with ``error`` set and does not stop
    the others. Results in file-name order."""
    from concurrent.futures import ProcessPoolExecutor

    src = Path(directory)
    files = sorted(p for p in src.glob("*.mcap") if p.is_file())
    if not files:
        raise LogError(f"{src}: no .mcap files")
    dst = Path(outdir)
    dst.mkdir(parents=True, exist_ok=True)
    if dst.resolve() == src.resolve():
        raise LogError(f"{dst}: the output directory must not be the input directory")
    work = [(str(p), str(dst / p.name), str(config) if config is not None else None) for p in files]
    if jobs <= 1:
        return [_one(w) for w in work]
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        return list(ex.map(_one, work))


def summary_table(results: list[ReplayResult]) -> str:
    """A plain-text table: file, duration, frames, distance, alerts raised, error."""
    rows = [("file", "duration_s", "frames", "distance_m", "alerts", "error")]
    for r in results:
        rows.append((Path(r.source).name, f"{r.duration_s:.1f}", str(r.frames), f"{r.distance_m:.0f}",
                     str(r.alerts_raised), r.error or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    lines = []
    for row in rows:
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     + "  " + row[-1])
    return "\n".join(lines)


def tty_progress(stream: Any = None) -> Progress | None:
    """A one-line \\r progress bar on ``stream`` (stderr) if it is a terminal, else None."""
    stream = stream if stream is not None else sys.stderr
    if not (hasattr(stream, "isatty") and stream.isatty()):
        return None
    w0 = time.perf_counter()

    def show(done: int, total: int) -> None:
        frac = done / total if total else 1.0
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - w0
        stream.write(f"\r[{bar:<30s}] {100 * frac:5.1f} % {done}/{total} events {el:.1f} s")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return show


__all__ = [
    "ReplayResult", "run_events", "screen_inputs", "replay_files", "replay_mcap", "replay_dir", "summary_table",
    "play_to_bus", "frames_of", "tty_progress",
]
