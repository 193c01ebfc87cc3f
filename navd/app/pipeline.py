"""From raw inputs to navd's outputs: decoder, sanity checks, estimator core, encoder, log.

``Pipeline`` is what ``navd run`` wraps with sockets and ``navd replay`` with files: both hand
it raw CAN frames (``on_frame``) and GNSS fixes (``on_fix``) in arrival order, and it returns
the frames navd should transmit. No sockets here, no wall clock: the time is the inputs' own
(CAN receive stamps, fix times), so a replay reproduces a drive exactly. (With a log that
``encodes``, the replay's ``navd.log.LogProcess``, the frames are made by the log, which
is all they go to there, and the outputs carry none.)

Output timing (``navd.io.can.encoder.OutputSchedule``): the state at ``output.state_hz``, the
alerts on a change and at ``output.alerts_hz``, the status at ``output.status_hz``. Alerts are
evaluated at every state output.

Cost. On the RAV4 log 93 % of the frames are ids navd does not read, so ``on_frame`` has a fast
path that gives exactly what the full path would: an ignored frame (or a wanted one that left no
diagnostics) arriving before the earliest output deadline (``OutputSchedule.next_due``) is
logged and counted, and returns the shared empty ``NO_OUTPUTS``. The alerts can only change
where they are evaluated (at a state output), so their change check runs only then or when
their periodic slot is due.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import can

from navd.estimator.alerts import ALERT_NAMES
from navd.io.can.decoder import INPUT_BITS, CarDecoder
from navd.io.can.encoder import NavdEncoder, OutputSchedule
from navd.config import Config
from navd.estimator.core import CarModel, Estimator
from navd.gnss.sanity import FixSanity
from navd.estimator.inputs import GnssFix

#: GNSS_STATE values of the status message
GNSS_NONE, GNSS_LOST, GNSS_OK, GNSS_DEAD_RECKONING = 0, 1, 2, 3
HEALTH_OK, HEALTH_DEGRADED, HEALTH_FAULT = 0, 1, 2


def car_model(config: Config) -> CarModel:
    car = config.car
    return CarModel(
        a=car.geometry.a,
        b=car.geometry.b,
        mass=car.geometry.mass,
        nominal_radius=car.wheel_speeds.nominal_radius,
        antenna_forward=car.gnss_antenna.forward,
        antenna_left=car.gnss_antenna.left,
    )


@dataclass
class Outputs:
    """What one input produced: frames to send, the state if one was due, alert changes."""

    frames: list[can.Message] = field(default_factory=list)
    state: dict | None = None
    alert_changes: list[tuple[str, bool, int]] = field(default_factory=list)


def _call(fn, *args) -> None:
    """A log record written at once (the replay's way; see ``Pipeline.defer_log``)."""
    fn(*args)


#: what an input that produced nothing returns: one shared instance (a fresh one costs ~0.5 us,
#: a tenth of the per-frame budget at 100x real time). Read it, never append to it.
NO_OUTPUTS = Outputs(frames=[], state=None, alert_changes=[])


class Pipeline:
    """Decoder -> estimator -> encoder (and log). See the module docstring.

    config: the loaded navd configuration; log: a ``navd.log.NavLog`` or None; frame: the
    local ENU frame (``navd.estimator.geo.LocalFrame``) or None (the first good fix); learned: parameters
    persisted from an earlier run ({"R", "C_af", "C_ar"}) or None.
    """

    def __init__(self, config: Config, *, log: Any = None, frame: Any = None, learned: dict | None = None,
                 gnss_expected: bool | None = None, defer_log: bool = False, defer_controls: bool = False):
        self.config = config
        # defer_log: a frame's and its output step's log records (the received frame, state,
        # alerts, status, sent frames) wait in _pending_log until flush_log(), so that the
        # daemon sends the state frames first and logs after (the log is not on the
        # input-to-state-frame path). The records keep their order: a received frame's record
        # joins the queue behind them (``on_frame``), and every other entry point flushes what
        # is pending before it logs anything itself.
        self.defer_log = defer_log
        self._pending_log: list[tuple[Any, tuple]] = []
        self.decoder = CarDecoder(config.car)
        self.estimator = Estimator(car_model(config), config.filter, config.alerts, frame=frame, learned=learned)
        # defer_controls: the estimator applies the controls between two output steps in one
        # run (``Estimator.defer_controls``; the replay's and the daemon's choice: same
        # outputs, less dispatch)
        self.estimator.defer_controls = defer_controls
        # the state frames packed by the estimator's backend when it is compiled (navd.io.can.canpack)
        self.encoder = NavdEncoder(config.output, kernels=self.estimator.k)
        self.schedule = OutputSchedule(config.output)
        self.sanity = FixSanity(config.gnss)
        self.log = log
        self.gnss_expected = bool(config.gnss.sources) if gnss_expected is None else gnss_expected
        self.t_start: float | None = None
        self.t_last: float | None = None
        self.bus_state = "ok"
        #: what the status reports as ``gnss_source``: the daemon's sources change state on
        #: their own threads, so it gives a function, asked when a status is built (asking per
        #: frame read the clock once a frame: a system call each under UML)
        self.gnss_source_state: Callable[[], str] = _no_source
        self.fixes_rejected = 0
        self.frames_in = 0
        # frames whose receive time is not a finite number: no time to apply or log them at
        self.frames_bad_time = 0
        self.last_state: dict | None = None
        self._wanted = self.decoder.wanted_ids
        # before this time (input clock, s) nothing can be due: see the module docstring
        self._deadline = -math.inf
        # the alerts were evaluated since the schedule last saw them
        self._alerts_dirty = True
        # the replay's frames fed by index (attach_rows)
        self._rows: list | None = None
        self._times: list[float] = []

    # ------------------------------------------------------------------ inputs
    def on_frame(self, msg: can.Message) -> Outputs:
        """One received CAN frame (any id): log it, decode it if it is one of the car's inputs,
        feed the estimator, and return what is due. With ``defer_log`` the frame's record queues
        behind what the last output step deferred: the daemon writes them all after the
        handling of a frame that sent nothing (``Daemon._emit``), so that no frame waits for
        the log."""
        t = msg.timestamp
        if not math.isfinite(t):
            self.frames_bad_time += 1
            return NO_OUTPUTS
        self.frames_in += 1
        log = self.log
        if log is not None:
            # the frame's record too: a full batch of them is encoded, a full chunk compressed
            # and fsynced, in this call
            (self._defer if self.defer_log else _call)(log.can_rx, msg)
        if msg.arbitration_id in self._wanted:
            if self._feed(msg):
                return self._outputs(t)
        else:
            self.decoder.ignored += 1
        if t < self._deadline:
            self.t_last = t
            return NO_OUTPUTS
        return self._outputs(t)

    def on_raw(self, t: float, can_id: int, extended: bool, dlc: int, data_hex: str,
               channel: str | int | None = None, error: bool = False, remote: bool = False) -> Outputs:
        """``on_frame`` for a frame given by its fields, a ``navd.replay.run.CanRow`` (receive time
        s, id, 29-bit flag, dlc, payload as lowercase hex, bus, error and remote flags): the
        replay's path from a candump file, where building a ``can.Message`` for each of the 93 %
        of frames navd ignores cost more than the rest of their handling. Same outputs, same log
        as ``on_frame``."""
        if not math.isfinite(t):
            self.frames_bad_time += 1
            return NO_OUTPUTS
        if self._pending_log:
            self.flush_log()
        self.frames_in += 1
        if self.log is not None:
            self.log.can_rx_row(t, can_id, extended, dlc, data_hex, channel, error, remote)
        return self._row_in(t, can_id, extended, dlc, data_hex, channel, error, remote)

    def attach_rows(self, rows: list, times: list[float]) -> None:
        """The frames to come, as ``CanRow`` tuples with ``times`` their receive times (not
        decreasing), to be fed by index: ``on_row(k)`` and ``skip_rows(rows, times, i, j)``
        then log them by index too (``NavLog.can_rx_source``): no call into the log per frame.
        Same outputs, same log as ``on_raw`` for each."""
        self._rows, self._times = rows, times
        if self.log is not None:
            self.log.can_rx_source(rows, times)

    def on_row(self, k: int) -> Outputs:
        """``on_raw(*rows[k])`` for the ``attach_rows`` rows; k is past every row fed before."""
        self._row_taken(k)
        return self._row_in(*self._rows[k])

    def on_data_row(self, k: int, t: float, can_id: int, extended: bool, data: bytes) -> Outputs:
        """``on_row(k)`` for a row that is a data frame of an id navd reads, given by its time,
        id, 29-bit flag and payload (``navd.io.candump.CanRows.data_rows``: the replay makes the
        13,000 of the RAV4 log in one pass, not a row's tuple and its hex each)."""
        self._row_taken(k)
        if self._take(self.decoder.feed_data(t, can_id, extended, data)):
            return self._outputs(t)
        return self._due(t)

    def on_ignored_row(self, k: int) -> Outputs:
        """``on_row(k)`` for a row that is a data frame of an id navd does not read: the one at an
        output deadline that ``skip_rows`` stops at. Only its time is looked at."""
        self._row_taken(k)
        self.decoder.ignored += 1
        return self._due(self._times[k])

    def _row_taken(self, k: int) -> None:
        """An attached row's count and log: the log takes rows ..k by index."""
        if self._pending_log:
            self.flush_log()
        self.frames_in += 1
        if self.log is not None:
            self.log.can_rx_upto(k + 1)

    def _row_in(self, t: float, can_id: int, extended: bool, dlc: int, data_hex: str,
                channel: str | int | None, error: bool, remote: bool) -> Outputs:
        """A received frame given by its fields, once counted and logged."""
        if can_id in self._wanted and not (error or remote):
            if self._take(self.decoder.feed_data(t, can_id, extended, bytes.fromhex(data_hex))):
                return self._outputs(t)
        else:
            self.decoder.ignored += 1
        return self._due(t)

    def _due(self, t: float) -> Outputs:
        """The outputs due at input time t (none before the deadline: only ``t_last`` moves)."""
        if t < self._deadline:
            self.t_last = t
            return NO_OUTPUTS
        return self._outputs(t)

    def skip_rows(self, rows: list, times: list[float], i: int, j: int) -> int:
        """Frames ``rows[i:j]`` (``CanRow``), all of ids navd does not read and with ``times``
        (their receive times) not decreasing: log and count, in bulk, those that arrive before
        the next output deadline, and return the index of the first that does not (``j`` if
        none): the caller gives that one to ``on_raw`` (``on_ignored_row`` for attached rows).
        Exactly what ``on_raw`` would do with each (an ignored frame before the deadline only moves
        ``t_last``), at a fraction of the cost: the replay's 126,000 ignored RAV4 frames cost
        0.3 s one call each."""
        if self._pending_log:
            self.flush_log()
        k = bisect.bisect_left(times, self._deadline, i, j)
        if k > i:
            n = k - i
            self.frames_in += n
            self.decoder.ignored += n
            log = self.log
            if log is not None:
                if rows is self._rows:
                    log.can_rx_upto(k)
                else:
                    log.can_rx_rows(rows, times, i, k)
            self.t_last = times[k - 1]
        return k

    def _feed(self, msg: can.Message) -> bool:
        """Decode a frame of a wanted id and hand its input to the estimator; True when that
        left diagnostics to log (the outputs must then be looked at whatever the deadline)."""
        return self._take(self.decoder.feed(msg))

    def _take(self, inp: Any) -> bool:
        """``_feed``'s second half: the decoder's input (None: nothing) to the estimator."""
        if inp is None:
            return False
        if isinstance(inp, GnssFix):
            self._fix(inp, None)
        else:
            self.estimator.process(inp)
        return bool(self.estimator.diagnostics)

    def on_fix(self, fix: GnssFix, raw: str | None = None, t_now: float | None = None) -> Outputs:
        """One GNSS fix from a source (gpsd, NMEA). ``t_now``: the arrival time on navd's clock
        (default: the fix's ``extra['t_arrival']``, else its time of validity)."""
        self._fix(fix, raw)
        if t_now is None:
            t_now = fix.extra.get("t_arrival", fix.t) if fix.extra else fix.t
        return self._outputs(max(t_now, self.t_last or t_now))

    def _fix(self, fix: GnssFix, raw: str | None) -> None:
        if self._pending_log:
            self.flush_log()
        if self.log is not None:
            self.log.gnss_fix(fix, raw)
        fix = self.sanity.floor(fix)  # logged as the receiver gave it, used as it can be
        reason = self.sanity.check(fix)
        if reason is not None:
            self.fixes_rejected += 1
            if self.log is not None:
                self.log.diagnostics(fix.t, {"kind": "gnss_rejected", "reason": reason, "source": fix.source})
            return
        self.estimator.process(fix)

    # ------------------------------------------------------------------ outputs
    def _outputs(self, now: float) -> Outputs:
        if self.t_start is None:
            self.t_start = now
        self.t_last = now
        est = self.estimator
        if est.t is None:
            return NO_OUTPUTS
        out = Outputs()
        sched = self.schedule
        log = self.log
        put = self._defer if self.defer_log else _call
        enc = self.frame_maker()
        if log is not None and est.diagnostics:
            for d in est.diagnostics:
                put(log.update_diagnostics, d)
        est.diagnostics.clear()
        if sched.state_due(now):
            state = est.estimate()
            state["t"] = now  # the state is predicted to the latest input: stamp it with it
            out.state = state
            self.last_state = state
            out.alert_changes = est.evaluate_alerts(state)
            self._alerts_dirty = True
            if log is not None:
                put(log.state, state)
                for name, active, level in out.alert_changes:
                    put(log.alert, now, name, active, level,
                        _alert_text(name, active, state, est.alerts.degraded_reasons))
            out.frames.extend(enc.encode_state(state))
        if self._alerts_dirty or not now < sched.next_alerts:
            self._alerts_dirty = False
            alerts = est.alerts.state()
            if sched.alerts_due(now, alerts):
                out.frames.extend(enc.encode_alerts(alerts, now))
        if sched.status_due(now):
            status = self.status(now)
            if log is not None:
                put(log.status, now, status)
            out.frames.extend(enc.encode_status(status, now))
        if log is not None and (out.frames or enc is log):
            put(log.can_tx_many, out.frames)
        self._deadline = -math.inf if self._alerts_dirty else sched.next_due()
        return out

    def frame_maker(self) -> Any:
        """What makes the output frames: the encoder; or a log that ``encodes`` (the replay's
        ``navd.log.LogProcess``, whose frames only go to the log), which makes them with
        its copy of the encoder from the state and status it was just given, and returns
        none. Not while the log's records are deferred (``defer_log``): its calls would then
        come before the records they follow."""
        log = self.log
        if log is not None and not self.defer_log and getattr(log, "encodes", False):
            return log
        return self.encoder

    def _defer(self, fn, *args) -> None:
        self._pending_log.append((fn, args))

    @property
    def log_pending(self) -> int:
        """How many log records (calls into the log) deferred since the last ``flush_log()``
        wait for it (one or more output steps' and frames' worth); 0 when none."""
        return len(self._pending_log)

    def flush_log(self) -> None:
        """Write the log records deferred since the last call (``defer_log``), in their order."""
        if not self._pending_log:
            return
        calls, self._pending_log = self._pending_log, []
        for fn, args in calls:
            fn(*args)

    def tick(self, now: float) -> Outputs:
        """Called by the daemon when no input arrived for a while: status and timeouts still go
        out (the state does not: without inputs there is nothing new to say)."""
        if self._pending_log:
            self.flush_log()
        out = Outputs()
        if self.schedule.status_due(now):
            status = self.status(now)
            if self.log is not None:
                self.log.status(now, status)
            out.frames.extend(self.frame_maker().encode_status(status, now))
            if self.log is not None:
                self.log.can_tx_many(out.frames)
        if self._deadline != -math.inf:
            self._deadline = self.schedule.next_due()
        return out

    # ------------------------------------------------------------------ status
    def gnss_state(self, now: float) -> int:
        h = self.estimator.health()
        if not self.gnss_expected:
            return GNSS_DEAD_RECKONING if not h["gnss_seen"] else GNSS_OK
        if not h["gnss_seen"]:
            return GNSS_NONE
        if h["gnss_age_s"] > self.config.gnss.lost_after_s:
            return GNSS_LOST
        return GNSS_OK

    def status(self, now: float) -> dict:
        ds = self.decoder.status(now)
        h = self.estimator.health()
        bits = ds.inputs_valid
        gstate = self.gnss_state(now)
        if gstate == GNSS_OK:
            bits |= 1 << 2
        alerts = self.estimator.alerts.state()
        health = HEALTH_OK
        if alerts["ESTIMATE_DEGRADED"][0] or gstate in (GNSS_LOST, GNSS_NONE) or self.bus_state != "ok":
            health = HEALTH_DEGRADED
        if not (ds.valid.get("steering") and ds.valid.get("wheel_speeds")):
            health = HEALTH_FAULT
        return {
            "t": now,
            "health": health,
            "gnss_state": gstate,
            "inputs_valid": bits,
            "inputs": {k: bool(v) for k, v in ds.valid.items()},
            "rejected_frames": ds.rejected + self.frames_bad_time,
            "ignored_frames": ds.ignored,
            "rejected_by_message": self.decoder.counts,
            "fixes_rejected": self.fixes_rejected,
            "fix_rejections": dict(self.sanity.counts),
            "gate_rejections": h["gate_rejections"],
            "resets": h["resets"],
            "reinits": h["reinits"],
            "late_dropped": h["late_dropped"],
            "uptime": 0.0 if self.t_start is None else now - self.t_start,
            "bus": self.bus_state,
            "gnss_source": self.gnss_source_state(),
            "dead_reckoning": gstate != GNSS_OK,
            "alerts_active": [n for n in ALERT_NAMES if alerts[n][0]],
        }


def _no_source() -> str:
    return "none"


def _alert_text(name: str, active: bool, s: dict, reasons: tuple[str, ...] = ()) -> str:
    if not active:
        return f"{name} cleared"
    detail = {
        "SKID": f"R/nominal {s['R_rel']:.2f}, wheel locked {s['wheel_locked']}",
        "SLIP_FRONT": f"alpha_f {math.degrees(s['alpha_f']):.1f} deg",
        "SLIP_REAR": f"alpha_r {math.degrees(s['alpha_r']):.1f} deg",
        "TRACTION_RISK_FRONT": f"C_af {s['C_af']:.0f} N/rad",
        "TRACTION_RISK_REAR": f"C_ar {s['C_ar']:.0f} N/rad",
        "GNSS_LOST": "no accepted GNSS position",
        "ESTIMATE_DEGRADED": f"{', '.join(reasons) or 'position std'}, std {max(s['std_x'], s['std_y']):.1f} m",
    }[name]
    return f"{name}: {detail} at {s['speed']:.1f} m/s"


__all__ = ["Pipeline", "Outputs", "NO_OUTPUTS", "car_model", "INPUT_BITS"]
