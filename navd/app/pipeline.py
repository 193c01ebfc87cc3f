"""From raw inputs to navd's outputs: decoder, sanity checks, estimator core, encoder.

``Pipeline`` is what ``navd run`` wraps with sockets and ``navd replay`` with files: both hand it
each CAN frame (``on_frame``, a ``can.Message``, or ``on_data``, its fields: one path) and GNSS fix
(``on_fix``) in arrival order, and it returns what that step produced (``Outputs``): the frames
to send, the state if one was due, the alert changes, and the step's log records
(``navd.log.records``), which the caller writes after the frame it received. No sockets, no wall
clock, no log here: the time is the inputs' own (receive stamps, fix times), so a replay
reproduces a drive exactly.

Output timing (``navd.io.can.encoder.OutputSchedule``): the state at ``output.state_hz``, the
alerts on a change and at ``output.alerts_hz``, the status at ``output.status_hz``; the alerts
are evaluated at every state output. Cost: on the RAV4 log 93 % of the frames are ids navd does
not read; one that arrives before the earliest output deadline (``OutputSchedule.next_due``) is
counted and gets the shared empty ``NO_OUTPUTS``, and ``skip`` counts a run of them in one call
(the replay's bulk path).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import can

from navd.estimator.alerts import ALERT_NAMES
from navd.io.can.decoder import INPUT_BITS, CarDecoder
from navd.io.can.encoder import NavdEncoder, OutputSchedule
from navd.config import Config
from navd.estimator.core import CarModel, Estimator
from navd.gnss.sanity import FixSanity
from navd.estimator.inputs import GnssFix
from navd.log.canframes import step_frames
from navd.log.records import Record

#: GNSS_STATE values of the status message
GNSS_NONE, GNSS_LOST, GNSS_OK, GNSS_DEAD_RECKONING = 0, 1, 2, 3
HEALTH_OK, HEALTH_DEGRADED, HEALTH_FAULT = 0, 1, 2
#: the id ``on_frame`` gives ``on_data`` for a remote or error frame: no car reads it
NO_ID = -1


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
    """What one input produced: frames to send, the state if one was due, alert changes, and
    the log records of the step, in order (``navd.log.records``: ``(kind, args)``)."""

    frames: list[can.Message] = field(default_factory=list)
    state: dict | None = None
    alert_changes: list[tuple[str, bool, int]] = field(default_factory=list)
    records: list[Record] = field(default_factory=list)


#: what an input that produced nothing returns: one shared instance (a fresh one costs ~0.5 us,
#: a tenth of the per-frame budget at 100x real time). Read it, never append to it.
NO_OUTPUTS = Outputs(frames=[], state=None, alert_changes=[], records=[])


class Pipeline:
    """Decoder -> estimator -> encoder. See the module docstring.

    config: the loaded navd configuration; frame: the local ENU frame
    (``navd.estimator.geo.LocalFrame``) or None (the first good fix); learned: parameters
    persisted from an earlier run ({"R", "C_af", "C_ar"}) or None; defer_controls: the
    estimator applies the controls between two output steps in one run
    (``Estimator.defer_controls``: same outputs, less dispatch; the daemon's and replay's choice);
    encode: False makes no frames here (``Outputs.frames`` stays empty): a step's records say
    what they are made of (``can_tx_of``) for the log to make them, with this ``encoder``. A
    replay's frames only go to its log, and made in the log's process they cost the RAV4
    replay's process 0.14 s of CPU (30 %) less than made here and sent there.
    """

    def __init__(self, config: Config, *, frame: Any = None, learned: dict | None = None,
                 gnss_expected: bool | None = None, defer_controls: bool = False, encode: bool = True):
        self.config = config
        self.decoder = CarDecoder(config.car, default_std_m=config.gnss.default_std_m)
        self.estimator = Estimator(car_model(config), config.filter, config.alerts, frame=frame, learned=learned)
        self.estimator.defer_controls = defer_controls
        self.encoder = NavdEncoder(config.output)
        self.encode = encode
        self.schedule = OutputSchedule(config.output)
        self.sanity = FixSanity(config.gnss)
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

    # ------------------------------------------------------------------ inputs
    def on_frame(self, msg: can.Message) -> Outputs:
        """One received CAN frame (``can.Message``: the daemon's): ``on_data`` of its fields; a
        remote or error frame carries no data and counts as ignored."""
        if msg.is_remote_frame or msg.is_error_frame:
            return self.on_data(msg.timestamp, NO_ID, False, b"")
        can_id = msg.arbitration_id
        # the payload copied (bytes: what the checksums take) only where it will be read
        return self.on_data(msg.timestamp, can_id, msg.is_extended_id,
                            bytes(msg.data) if can_id in self._wanted else b"")

    def on_data(self, t: float, can_id: int, extended: bool, data: bytes) -> Outputs:
        """One received data frame by its fields (receive time s, id, 29-bit flag, payload):
        decoded if it is one of the car's inputs and fed to the estimator; what is due returned."""
        if not math.isfinite(t):
            self.frames_bad_time += 1
            return NO_OUTPUTS
        self.frames_in += 1
        if can_id in self._wanted:
            inp = self.decoder.feed_data(t, can_id, extended, data)
            if inp is not None:
                if isinstance(inp, GnssFix):  # a fix over CAN: logged as it came
                    records = self._fix(inp, None)
                    if self.estimator.diagnostics:
                        return self._outputs(t, records)
                    return self._due(t, records)
                self.estimator.process(inp)
                if self.estimator.diagnostics:  # to log whatever the deadline
                    return self._outputs(t)
        else:
            self.decoder.ignored += 1
        if t < self._deadline:
            self.t_last = t
            return NO_OUTPUTS
        return self._outputs(t)

    def skip(self, times: Sequence[float], i: int, j: int) -> int:
        """Frames i..j-1 of a run, all of ids navd does not read, ``times`` their receive times
        (not decreasing): count, in bulk, those that arrive before the next output deadline and
        return the index of the first that does not (``j`` if none), for the caller to give to
        ``on_data``. Exactly what ``on_data`` would do with each (only ``t_last`` moves), at a
        fraction of the cost: the replay's 126,000 ignored RAV4 frames cost 0.3 s one call each."""
        k = bisect.bisect_left(times, self._deadline, i, j)
        if k > i:
            n = k - i
            self.frames_in += n
            self.decoder.ignored += n
            self.t_last = times[k - 1]
        return k

    def on_fix(self, fix: GnssFix, raw: str | None = None, t_now: float | None = None) -> Outputs:
        """One GNSS fix from a source (gpsd, NMEA; ``raw`` its sentence, for the log). ``t_now``:
        the arrival time on navd's clock (default: the fix's ``extra['t_arrival']``, else its
        time of validity)."""
        records = self._fix(fix, raw)
        if t_now is None:
            t_now = fix.extra.get("t_arrival", fix.t) if fix.extra else fix.t
        return self._outputs(max(t_now, self.t_last or t_now), records)

    def _fix(self, fix: GnssFix, raw: str | None) -> list[Record]:
        """The fix to the estimator if it passes the sanity checks; its records."""
        records: list[Record] = [("gnss_fix", (fix, raw))]  # as the receiver gave it
        fix = self.sanity.floor(fix)  # used as it can be
        reason = self.sanity.check(fix)
        if reason is not None:
            self.fixes_rejected += 1
            records.append(("diagnostics", (fix.t, {"kind": "gnss_rejected", "reason": reason, "source": fix.source})))
        else:
            self.estimator.process(fix)
        return records

    # ------------------------------------------------------------------ outputs
    def _due(self, t: float, records: list[Record]) -> Outputs:
        """``on_data``'s end for a step with records of its own: the outputs due at t."""
        if t < self._deadline:
            self.t_last = t
            return Outputs(records=records)
        return self._outputs(t, records)

    def _outputs(self, now: float, records: list[Record] | None = None) -> Outputs:
        if self.t_start is None:
            self.t_start = now
        self.t_last = now
        est = self.estimator
        if est.t is None:
            return Outputs(records=records) if records else NO_OUTPUTS
        out = Outputs(records=records if records is not None else [])
        records = out.records
        sched = self.schedule
        if est.diagnostics:
            records.extend([("update_diagnostics", (d,)) for d in est.diagnostics])
            est.diagnostics.clear()
        made_state = made_alerts = made_status = None
        if sched.state_due(now):
            state = est.estimate()
            state["t"] = now  # the state is predicted to the latest input: stamp it with it
            out.state = made_state = state
            self.last_state = state
            out.alert_changes = est.evaluate_alerts(state)
            self._alerts_dirty = True
            records.append(("state", (state,)))
            for name, active, level in out.alert_changes:
                records.append(("alert", (now, name, active, level,
                                          _alert_text(name, active, state, est.alerts.degraded_reasons))))
        if self._alerts_dirty or not now < sched.next_alerts:
            self._alerts_dirty = False
            alerts = est.alerts.state()
            if sched.alerts_due(now, alerts):
                made_alerts = alerts
        if sched.status_due(now):
            made_status = self.status(now)
            records.append(("status", (now, made_status)))
        if made_state is not None or made_alerts is not None or made_status is not None:
            self._frames(out, made_state, made_alerts, now, made_status)
        self._deadline = -math.inf if self._alerts_dirty else sched.next_due()
        return out

    def tick(self, now: float) -> Outputs:
        """Called by the daemon when no input arrived for a while: status and timeouts still go
        out (the state does not: without inputs there is nothing new to say)."""
        out = Outputs()
        if self.schedule.status_due(now):
            status = self.status(now)
            out.records.append(("status", (now, status)))
            self._frames(out, None, None, now, status)
        if self._deadline != -math.inf:
            self._deadline = self.schedule.next_due()
        return out

    def _frames(self, out: Outputs, state: dict | None, alerts: dict | None, now: float, status: dict | None) -> None:
        """The step's frames of what is due (None: not due), and their record (``encode``)."""
        if not self.encode:
            out.records.append(("can_tx_of", (state, alerts, now, status)))
            return
        out.frames = step_frames(self.encoder, state, alerts, now, status)
        if out.frames:
            out.records.append(("can_tx", (out.frames,)))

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


__all__ = ["Pipeline", "Outputs", "NO_OUTPUTS", "NO_ID", "car_model", "INPUT_BITS"]
